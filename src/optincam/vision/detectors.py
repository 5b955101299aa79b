"""Person and head detectors: ONNX models (YOLOX, PINTO whole-body) and recorded detections.

Every detector follows the :class:`Detector` protocol: ``detect(frame_bgr, frame=0)`` returns
an :class:`optincam.io.Detections` holding the boxes of that one frame, every row carrying
``frame`` (the caller's frame index, 0 when not given), ``class_name`` ``"person"`` or
``"head"``, the box ``x1, y1, x2, y2`` in pixels of the input image and the score.

Implementations:

- :class:`YoloxDetector`: the raw YOLOX head (``[1, N, 5 + C]``), decoded here (grids of
  strides 8, 16, 32; score = objectness x class score; NMS). Persons only.
- :class:`WholeBodyDetector`: models with post-processing (NMS) in the graph that output
  ``[N, 7]`` rows ``(batch, class, score, x1, y1, x2, y2)`` in input-image pixels, such as
  PINTO_model_zoo's YOLOv9-Wholebody28 (``*_post_*.onnx``). Persons and heads.
- :class:`SavedDetections`: replays a recording's ``detections.csv`` by frame index.

:func:`load_detector` picks the class from a path (``.csv`` -> saved detections) or the
model's output shape.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from optincam.geometry.boxes import box_iou
from optincam.io.tables import Detections

#: PINTO_model_zoo YOLOv9-Wholebody28 class ids (the paper's detector): 0 Body, 1 Adult,
#: 2 Child, 3 Male, 4 Female, 5 Body_with_Wheelchair, 6 Body_with_Crutches, 7 Head,
#: 8-15 head poses (Front, Right-Front, Right-Side, Right-Back, Back, Left-Back,
#: Left-Side, Left-Front), 16 Face, 17 Eye, 18 Nose, 19 Mouth, 20 Ear, 21 Shoulder,
#: 22 Elbow, 23 Hand, 24 Hand_Left, 25 Hand_Right, 26 Knee, 27 Foot.
WHOLEBODY28_PERSON_CLASS = 0
WHOLEBODY28_HEAD_CLASS = 7

YOLOX_STRIDES = (8, 16, 32)
LETTERBOX_PAD = 114


@runtime_checkable
class Detector(Protocol):
    """What the tracking stage needs from a detector.

    Attributes:
        needs_image: False for detectors that ignore the pixels (recorded detections), so
            that callers can run them without a video.
    """

    needs_image: bool

    def detect(self, frame_bgr: np.ndarray | None, frame: int = 0) -> Detections:
        """Detect persons (and heads) in one frame.

        Args:
            frame_bgr: (H, W, 3) uint8 BGR image (may be None where ``needs_image`` is
                False).
            frame: The frame index written into every returned row.

        Returns:
            The frame's detections, boxes in pixels of ``frame_bgr``.
        """
        ...


# --------------------------------------------------------------------------- geometry


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression.

    Args:
        boxes: (N, 4) boxes ``x1, y1, x2, y2``.
        scores: (N,) scores.
        iou_threshold: A box is dropped when its IoU with a kept, higher-scoring box
            exceeds this.

    Returns:
        (K,) indices of the kept boxes, by decreasing score.
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    if len(order) == 0:
        return order.astype(np.int64)
    iou = box_iou(boxes[order], boxes[order])
    n = len(order)
    suppressed = np.zeros(n, bool)
    keep = np.zeros(n, bool)
    for i in range(n):
        if suppressed[i]:
            continue
        keep[i] = True
        suppressed |= iou[i] > iou_threshold
    return order[keep].astype(np.int64)


def batched_nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray,
                iou_threshold: float) -> np.ndarray:
    """NMS within each class (boxes of different classes never suppress each other).

    Args:
        boxes: (N, 4) boxes.
        scores: (N,) scores.
        classes: (N,) integer class ids.
        iou_threshold: As :func:`nms`.

    Returns:
        (K,) kept indices, by decreasing score.
    """
    boxes = np.asarray(boxes, float).reshape(-1, 4)
    if len(boxes) == 0:
        return np.zeros(0, np.int64)
    # Shift each class to its own region of the plane: one NMS call, no cross-class IoU.
    span = float(np.abs(boxes).max()) + 1.0
    offset = np.asarray(classes, float)[:, None] * 2.0 * span
    return nms(boxes + offset, scores, iou_threshold)


def letterbox(image_bgr: np.ndarray, input_hw: tuple[int, int],
              pad_value: int = LETTERBOX_PAD) -> tuple[np.ndarray, float]:
    """Resize keeping the aspect ratio and pad (bottom/right) to the network input size.

    This is YOLOX's own preprocessing (bilinear resize): the resized image sits in the
    top-left corner.

    Args:
        image_bgr: (H, W, 3) uint8 image.
        input_hw: ``(height, width)`` of the network input.
        pad_value: Fill value of the padding.

    Returns:
        ``(padded, ratio)``: (h_in, w_in, 3) uint8 image and the scale factor applied
        (input pixels per image pixel). Map boxes back with :func:`unletterbox_boxes`.
    """
    import cv2

    h, w = image_bgr.shape[:2]
    hi, wi = input_hw
    r = min(hi / h, wi / w)
    nh, nw = max(1, int(round(h * r))), max(1, int(round(w * r)))
    nh, nw = min(nh, hi), min(nw, wi)
    out = np.full((hi, wi, 3), pad_value, dtype=np.uint8)
    out[:nh, :nw] = cv2.resize(image_bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
    return out, r


def yolox_preprocess(image_bgr: np.ndarray, input_hw: tuple[int, int]
                     ) -> tuple[np.ndarray, float]:
    """YOLOX's network input from an image: letterbox, HWC -> NCHW, float32 0-255 BGR.

    This is what :meth:`YoloxDetector.infer_raw` feeds the network (and what static
    quantisation calibrates on, see :mod:`optincam.vision.quantize`).

    Args:
        image_bgr: (H, W, 3) uint8 BGR image.
        input_hw: ``(height, width)`` of the network input.

    Returns:
        ``(blob, ratio)``: the (1, 3, h_in, w_in) float32 C-contiguous blob and the
        letterbox ratio (see :func:`letterbox`).
    """
    img, ratio = letterbox(_check_image(image_bgr), input_hw)
    return np.ascontiguousarray(img.transpose(2, 0, 1)[None], dtype=np.float32), ratio


def unletterbox_boxes(boxes_in: np.ndarray, ratio: float,
                      image_wh: tuple[int, int] | None = None) -> np.ndarray:
    """Map boxes from letterboxed-input pixels back to image pixels.

    Args:
        boxes_in: (N, 4) boxes in network-input pixels.
        ratio: The ``ratio`` returned by :func:`letterbox`.
        image_wh: ``(width, height)`` of the image, to clip to; None for no clipping.

    Returns:
        (N, 4) boxes in image pixels.
    """
    out = np.asarray(boxes_in, float) / ratio
    if image_wh is not None:
        w, h = image_wh
        out[:, [0, 2]] = np.clip(out[:, [0, 2]], 0.0, w)
        out[:, [1, 3]] = np.clip(out[:, [1, 3]], 0.0, h)
    return out


def yolox_grids(input_hw: tuple[int, int], strides: Sequence[int] = YOLOX_STRIDES
                ) -> tuple[np.ndarray, np.ndarray]:
    """The anchor-point grid of a YOLOX head, in the order of its output rows.

    Args:
        input_hw: ``(height, width)`` of the network input.
        strides: Feature strides.

    Returns:
        ``(grid, stride)``: (N, 2) cell ``(x, y)`` and (N,) stride per output row.
    """
    hi, wi = input_hw
    grids, strs = [], []
    for s in strides:
        gh, gw = hi // s, wi // s
        yv, xv = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
        grids.append(np.stack([xv.ravel(), yv.ravel()], 1))
        strs.append(np.full(gh * gw, s))
    return np.concatenate(grids).astype(np.float64), np.concatenate(strs).astype(np.float64)


def decode_yolox(raw: np.ndarray, input_hw: tuple[int, int], class_id: int = 0,
                 score_threshold: float = 0.3, nms_iou: float = 0.45,
                 strides: Sequence[int] = YOLOX_STRIDES) -> tuple[np.ndarray, np.ndarray]:
    """Decode a raw YOLOX output for one class.

    Args:
        raw: (N, 5 + C) or (1, N, 5 + C) rows ``dx, dy, log_w, log_h, objectness,
            class scores...`` (the model's sigmoid already applied to objectness and
            classes, as in the standard export).
        input_hw: ``(height, width)`` of the network input.
        class_id: The class to keep (0 = person in COCO).
        score_threshold: Minimum ``objectness * class_score``.
        nms_iou: NMS IoU threshold.
        strides: Feature strides.

    Returns:
        ``(boxes, scores)``: (K, 4) boxes ``x1, y1, x2, y2`` in network-input pixels and
        (K,) scores, by decreasing score.

    Raises:
        ValueError: The output's row count does not match the input size's grid.
    """
    raw = np.asarray(raw, np.float64)
    if raw.ndim == 3:
        raw = raw[0]
    grid, stride = yolox_grids(input_hw, strides)
    if raw.ndim != 2 or raw.shape[0] != grid.shape[0] or raw.shape[1] < 6:
        raise ValueError(f"YOLOX output of shape {raw.shape} does not fit input "
                         f"{input_hw[0]}x{input_hw[1]} ({grid.shape[0]} anchor points, "
                         f"5 + classes columns)")
    scores = raw[:, 4] * raw[:, 5 + class_id]
    keep = scores > score_threshold
    if not keep.any():
        return np.zeros((0, 4)), np.zeros(0)
    r, g, s, sc = raw[keep], grid[keep], stride[keep, None], scores[keep]
    xy = (r[:, :2] + g) * s
    wh = np.exp(np.clip(r[:, 2:4], -20.0, 20.0)) * s
    boxes = np.concatenate([xy - wh / 2, xy + wh / 2], 1)
    k = nms(boxes, sc, nms_iou)
    return boxes[k], sc[k]


# --------------------------------------------------------------------------- ONNX loading


def _load_onnx(path: str | Path) -> Any:
    """Load and check an ONNX model, with errors naming the file."""
    try:
        import onnx
    except ImportError:
        raise ImportError("optincam's ONNX detectors need the 'onnx' package "
                          "(pip install onnx)") from None

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: detector model file not found")
    try:
        model = onnx.load(str(path))
        onnx.checker.check_model(model)
    except Exception as e:  # protobuf DecodeError, ValidationError, ...
        raise ValueError(f"{path}: not a valid ONNX model ({type(e).__name__}: "
                         f"{str(e).strip()[:200] or 'unreadable'})") from None
    if len(model.graph.input) < 1 or len(model.graph.output) < 1:
        raise ValueError(f"{path}: ONNX model has no input or no output")
    return model


def _dims(value_info: Any) -> list[int | str]:
    """Static dims as ints, symbolic ones as their names ("?" when unnamed)."""
    out: list[int | str] = []
    for d in value_info.type.tensor_type.shape.dim:
        if d.HasField("dim_value"):
            out.append(int(d.dim_value))
        else:
            out.append(d.dim_param or "?")
    return out


def _graph_inputs(model: Any) -> list[Any]:
    """The graph inputs that are real inputs (not initializers)."""
    inits = {i.name for i in model.graph.initializer}
    return [i for i in model.graph.input if i.name not in inits]


def _set_input_hw(model: Any, input_hw: tuple[int, int]) -> bool:
    """Rewrite a fully convolutional model's input height/width in place.

    Clears the stored intermediate shapes and the outputs' dims, which no longer hold.

    Returns:
        True when the model was changed.
    """
    inp = _graph_inputs(model)[0]
    dims = inp.type.tensor_type.shape.dim
    if len(dims) != 4:
        raise ValueError(f"expected a 4-D image input, got {len(dims)} dims")
    cur = [d.dim_value if d.HasField("dim_value") else None for d in dims[2:]]
    if cur == list(input_hw):
        return False
    dims[2].dim_value = int(input_hw[0])
    dims[3].dim_value = int(input_hw[1])
    del model.graph.value_info[:]
    for out in model.graph.output:
        for i, d in enumerate(out.type.tensor_type.shape.dim):
            d.dim_param = f"out_dim{i}"
    return True


#: onnxruntime graph optimisers not to run. ``WeightBiasQuantization`` (in onnxruntime 1.32)
#: quantises, per tensor, the float weights of a convolution that sits between a
#: ``DequantizeLinear`` and a ``QuantizeLinear``, i.e. one that an int8 model keeps in float
#: on purpose (``quantize_detector(..., exclude_nodes=...)``): with YOLOX-Nano's depthwise
#: convolutions kept float that way, it dropped the best score on a PETS frame from 0.79 to
#: 0.18. It changes nothing in fp32 models (outputs identical). onnxruntime accepts names it
#: does not know (checked with 1.32), so versions without this optimiser are unaffected.
DISABLED_OPTIMIZERS = ("WeightBiasQuantization",)


def _session(model: Any, num_threads: int, path: Path) -> Any:
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(num_threads)
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        return ort.InferenceSession(model.SerializeToString(), sess_options=opts,
                                    providers=["CPUExecutionProvider"],
                                    disabled_optimizers=list(DISABLED_OPTIMIZERS))
    except Exception as e:
        raise ValueError(f"{path}: onnxruntime cannot load the model ({type(e).__name__}: "
                         f"{str(e).strip()[:200]})") from None


def _check_image(frame_bgr: np.ndarray) -> np.ndarray:
    img = np.asarray(frame_bgr)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"expected an (H, W, 3) BGR image, got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return img


def _frame_detections(frame: int, classes: list[str], boxes: list[np.ndarray],
                      scores: list[np.ndarray]) -> Detections:
    n = [len(s) for s in scores]
    total = int(sum(n))
    if total == 0:
        return Detections.empty()
    names = np.concatenate([np.full(k, c, dtype=object) for c, k in zip(classes, n, strict=True)])
    return Detections(frame=np.full(total, frame, np.int64), class_name=names,
                      xyxy=np.concatenate([np.asarray(b, float).reshape(-1, 4) for b in boxes]),
                      score=np.concatenate([np.asarray(s, float) for s in scores]))


# --------------------------------------------------------------------------- detectors


class YoloxDetector:
    """YOLOX (raw head output) person detector on onnxruntime.

    Preprocessing as YOLOX: letterbox to the input size (top-left, padding 114), BGR,
    values 0-255, NCHW float32. A different ``input_size`` than the file's is applied by
    rewriting the model's input dims in memory (the graph is fully convolutional).

    Args:
        model_path: The ``.onnx`` file (e.g. ``yolox_nano.onnx``).
        input_size: Network input ``(height, width)``, multiples of 32.
        score_threshold: Minimum ``objectness * class_score`` kept.
        nms_iou: NMS IoU threshold.
        num_threads: onnxruntime intra-op threads.
        class_id: The model class reported as ``person`` (COCO: 0).

    Raises:
        FileNotFoundError: ``model_path`` does not exist.
        ValueError: Not a loadable ONNX model, or its output is not a raw YOLOX head.
    """

    needs_image = True

    def __init__(self, model_path: str | Path, input_size: tuple[int, int] = (416, 416),
                 score_threshold: float = 0.3, nms_iou: float = 0.45, num_threads: int = 2,
                 class_id: int = 0) -> None:
        self.model_path = Path(model_path)
        self.input_size = (int(input_size[0]), int(input_size[1]))
        if min(self.input_size) < 32 or any(v % 32 for v in self.input_size):
            raise ValueError(f"input_size must be positive multiples of 32, got {input_size}")
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.class_id = int(class_id)
        model = _load_onnx(self.model_path)
        out = _dims(model.graph.output[0])
        if len(out) != 3 or not isinstance(out[2], int) or out[2] < 6:
            raise ValueError(f"{self.model_path}: output shape {out} is not a raw YOLOX head "
                             f"[1, N, 5 + classes]")
        self.num_classes = out[2] - 5
        if not 0 <= self.class_id < self.num_classes:
            raise ValueError(f"class_id {class_id} out of range for {self.num_classes} classes")
        try:
            _set_input_hw(model, self.input_size)
        except ValueError as e:
            raise ValueError(f"{self.model_path}: {e}") from None
        self._sess = _session(model, num_threads, self.model_path)
        self._input_name = self._sess.get_inputs()[0].name

    def infer_raw(self, frame_bgr: np.ndarray) -> tuple[np.ndarray, float]:
        """Run the network on one image.

        Args:
            frame_bgr: (H, W, 3) uint8 BGR image.

        Returns:
            ``(raw, ratio)``: the (N, 5 + C) raw output and the letterbox ratio.
        """
        blob, ratio = yolox_preprocess(frame_bgr, self.input_size)
        raw = self._sess.run(None, {self._input_name: blob})[0]
        return np.asarray(raw)[0], ratio

    def detect(self, frame_bgr: np.ndarray | None, frame: int = 0) -> Detections:
        """Persons in one frame (see :class:`Detector`)."""
        if frame_bgr is None:
            raise ValueError("YoloxDetector needs an image")
        img = _check_image(frame_bgr)
        raw, ratio = self.infer_raw(img)
        boxes, scores = decode_yolox(raw, self.input_size, self.class_id,
                                     self.score_threshold, self.nms_iou)
        boxes = unletterbox_boxes(boxes, ratio, (img.shape[1], img.shape[0]))
        ok = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        return _frame_detections(frame, ["person"], [boxes[ok]], [scores[ok]])


class WholeBodyDetector:
    """Detector with in-graph post-processing: output ``[N, 7]`` rows
    ``(batch, class, score, x1, y1, x2, y2)`` in network-input pixels.

    Made for PINTO_model_zoo's YOLOv9-Wholebody28 post-processed exports (the paper's
    detector: Body = class 0, Head = class 7, see ``WHOLEBODY28_*``), whose input
    ``input_bgr`` takes a BGR 0-255 image resized to the input size (no letterbox; the
    model normalises internally).

    Args:
        model_path: The ``.onnx`` file.
        person_class_id: Model class reported as ``person``.
        head_class_id: Model class reported as ``head``; None for no heads.
        input_size: Network input ``(height, width)``; None takes it from the model (an
            error if the model's dims are symbolic). A size differing from a static one
            in the file is applied by rewriting the input dims.
        score_threshold: Minimum score kept (the model's own threshold may be lower).
        nms_iou: Extra per-class NMS; None (default) trusts the model's NMS.
        letterbox_input: Letterbox (aspect kept, pad 114) instead of a plain resize.
        scale: Multiplier on pixel values fed to the model (1.0: 0-255; 1/255: 0-1).
        swap_rb: Feed RGB instead of BGR.
        num_threads: onnxruntime intra-op threads.

    Raises:
        FileNotFoundError: ``model_path`` does not exist.
        ValueError: Not a loadable ONNX model, or its output is not ``[N, 7]``.
    """

    needs_image = True

    def __init__(self, model_path: str | Path, person_class_id: int = WHOLEBODY28_PERSON_CLASS,
                 head_class_id: int | None = WHOLEBODY28_HEAD_CLASS,
                 input_size: tuple[int, int] | None = None, score_threshold: float = 0.35,
                 nms_iou: float | None = None, letterbox_input: bool = False,
                 scale: float = 1.0, swap_rb: bool = False, num_threads: int = 2) -> None:
        self.model_path = Path(model_path)
        self.person_class_id = int(person_class_id)
        self.head_class_id = None if head_class_id is None else int(head_class_id)
        self.score_threshold = float(score_threshold)
        self.nms_iou = nms_iou
        self.letterbox_input = bool(letterbox_input)
        self.scale = float(scale)
        self.swap_rb = bool(swap_rb)
        model = _load_onnx(self.model_path)
        out = _dims(model.graph.output[0])
        if len(out) != 2 or (isinstance(out[1], int) and out[1] != 7):
            raise ValueError(f"{self.model_path}: output shape {out} is not [N, 7] "
                             f"(batch, class, score, x1, y1, x2, y2)")
        in_dims = _dims(_graph_inputs(model)[0])
        if len(in_dims) != 4:
            raise ValueError(f"{self.model_path}: input shape {in_dims} is not NCHW")
        file_hw = in_dims[2:]
        if input_size is None:
            if not all(isinstance(v, int) and v > 0 for v in file_hw):
                raise ValueError(f"{self.model_path}: the model's input size is symbolic "
                                 f"({file_hw}); pass input_size=(height, width)")
            self.input_size = (int(file_hw[0]), int(file_hw[1]))
        else:
            self.input_size = (int(input_size[0]), int(input_size[1]))
            if all(isinstance(v, int) for v in file_hw):
                _set_input_hw(model, self.input_size)
        self._sess = _session(model, num_threads, self.model_path)
        self._input_name = self._sess.get_inputs()[0].name

    def _preprocess(self, img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Network blob and the (4,) factors mapping input-pixel boxes to image pixels."""
        import cv2

        hi, wi = self.input_size
        h, w = img.shape[:2]
        if self.letterbox_input:
            inp, r = letterbox(img, self.input_size)
            back = np.full(4, 1.0 / r)
        else:
            inp = cv2.resize(img, (wi, hi), interpolation=cv2.INTER_LINEAR)
            back = np.array([w / wi, h / hi, w / wi, h / hi])
        if self.swap_rb:
            inp = inp[..., ::-1]
        blob = inp.transpose(2, 0, 1)[None].astype(np.float32) * np.float32(self.scale)
        return np.ascontiguousarray(blob), back

    def detect(self, frame_bgr: np.ndarray | None, frame: int = 0) -> Detections:
        """Persons and heads in one frame (see :class:`Detector`)."""
        if frame_bgr is None:
            raise ValueError("WholeBodyDetector needs an image")
        img = _check_image(frame_bgr)
        blob, back = self._preprocess(img)
        out = np.asarray(self._sess.run(None, {self._input_name: blob})[0], float)
        out = out.reshape(-1, 7) if out.size else np.zeros((0, 7))
        cls = np.rint(out[:, 1]).astype(np.int64)
        score = out[:, 2]
        boxes = out[:, 3:7] * back
        h, w = img.shape[:2]
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0.0, w)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0.0, h)
        wanted = [(self.person_class_id, "person")]
        if self.head_class_id is not None:
            wanted.append((self.head_class_id, "head"))
        keep = ((score >= self.score_threshold) & (boxes[:, 2] > boxes[:, 0])
                & (boxes[:, 3] > boxes[:, 1]) & np.isin(cls, [c for c, _ in wanted]))
        if self.nms_iou is not None and keep.any():
            idx = np.flatnonzero(keep)
            k = batched_nms(boxes[idx], score[idx], cls[idx], float(self.nms_iou))
            keep = np.zeros_like(keep)
            keep[idx[k]] = True
        names, bs, ss = [], [], []
        for c, name in wanted:
            m = keep & (cls == c)
            names.append(name)
            bs.append(boxes[m])
            ss.append(score[m])
        return _frame_detections(frame, names, bs, ss)


class SavedDetections:
    """Replays recorded detections (``detections.csv``) frame by frame; ignores images.

    Args:
        detections: All frames' detections.
    """

    needs_image = False

    def __init__(self, detections: Detections) -> None:
        order = np.argsort(detections.frame, kind="stable")
        self.detections = detections.select(order)
        self._frames = self.detections.frame
        self._start: dict[int, tuple[int, int]] = {}
        if len(self._frames):
            uniq, first, counts = np.unique(self._frames, return_index=True,
                                            return_counts=True)
            self._start = {int(f): (int(a), int(a + c)) for f, a, c in
                           zip(uniq, first, counts, strict=True)}

    @classmethod
    def from_csv(cls, path: str | Path) -> SavedDetections:
        """Read ``detections.csv`` (errors name the file and line)."""
        return cls(Detections.from_csv(path))

    def detect(self, frame_bgr: np.ndarray | None = None, frame: int = 0) -> Detections:
        """The recorded detections of frame ``frame`` (empty if it has none)."""
        span = self._start.get(int(frame))
        if span is None:
            return Detections.empty()
        return self.detections.select(slice(*span))


# --------------------------------------------------------------------------- factory

KNOWN_MODELS = {"yolox_nano": "yolox_nano.onnx", "yolox-nano": "yolox_nano.onnx"}


def default_models_dir() -> Path:
    """Where named models are looked for: ``$OPTINCAM_MODELS_DIR``, else the ``shared/models``
    folder beside the source tree."""
    env = os.environ.get("OPTINCAM_MODELS_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3].parent / "shared" / "models"


def load_detector(path_or_name: str | Path, **kwargs: Any) -> Detector:
    """A detector from a model file, a known model name or a ``detections.csv``.

    The kind is chosen by the file: ``.csv`` -> :class:`SavedDetections`; an ONNX model
    with output ``[1, N, 5 + C]`` -> :class:`YoloxDetector`; output ``[N, 7]`` ->
    :class:`WholeBodyDetector`. Names in ``KNOWN_MODELS`` (e.g. ``yolox_nano``) are
    looked up in :func:`default_models_dir`.

    Args:
        path_or_name: File path or model name.
        **kwargs: Passed to the detector's constructor.

    Returns:
        The detector.

    Raises:
        FileNotFoundError: No such file (or named model not found).
        ValueError: Unreadable model, or an output shape no detector here understands.
    """
    p = Path(path_or_name)
    if not p.exists() and str(path_or_name) in KNOWN_MODELS:
        p = default_models_dir() / KNOWN_MODELS[str(path_or_name)]
    if not p.is_file():
        raise FileNotFoundError(f"{p}: detector model / detections file not found")
    if p.suffix.lower() == ".csv":
        return SavedDetections.from_csv(p)
    model = _load_onnx(p)
    out = _dims(model.graph.output[0])
    del model
    if len(out) == 2 and (out[1] == 7 or isinstance(out[1], str)):
        return WholeBodyDetector(p, **kwargs)
    if len(out) == 3 and isinstance(out[2], int) and out[2] >= 6:
        return YoloxDetector(p, **kwargs)
    raise ValueError(f"{p}: unsupported detector output shape {out} (expected a raw YOLOX "
                     f"head [1, N, 5 + classes] or post-processed [N, 7])")
