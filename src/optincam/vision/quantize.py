"""Int8 quantisation of a YOLOX detector (onnxruntime's quantisation tools).

:func:`quantize_detector` writes an int8 copy of a YOLOX ``.onnx`` model that
:func:`optincam.vision.detectors.load_detector` loads like the original:

- ``method="static"`` (default): ``quantize_static`` in QDQ format, weights int8 per output
  channel, activations uint8 with ranges calibrated on frames preprocessed exactly as the
  detector preprocesses them (:func:`optincam.vision.detectors.yolox_preprocess`).
- ``method="dynamic"``: ``quantize_dynamic`` (int8 weights, activation ranges computed at run
  time; ``ConvInteger``), no calibration frames.

Steps, each measured with YOLOX-Nano at 416x416 on PETS09-S2L1 (``benchmarks/detector_int8.py``:
32 calibration frames from the video's first half, 199 evaluated frames of its second half,
F1 at IoU 0.5 of the boxes scoring at least the person tracker's 0.6; a 2-core AMD EPYC with
AVX-512 VNNI, onnxruntime 1.32):

1. The model is converted to opset 13 (``onnx.version_converter``): per-channel
   ``DequantizeLinear`` needs its ``axis`` attribute (opset 13); the shipped model is opset 11.
2. ``quant_pre_process`` (onnxruntime's recommended pre-processing, without the symbolic shape
   inference that needs sympy) folds YOLOX's Focus stem (8 ``Slice`` + ``Concat``) into
   ``SpaceToDepth`` + ``Gather``; quantised ``Slice`` nodes are not fused and cost 1-2 ms.
3. Static: per-channel weights are required: with per-tensor weights YOLOX-Nano's depthwise
   convolutions leave no detection (F1 0). F1: fp32 0.913, static 0.894 (recall 0.853 against
   0.888; precision unchanged), 95 % of fp32's boxes found. Percentile calibration (99.999 %)
   against MinMax: 0.894 against 0.891 here, 0.905 against 0.878 on another split of the
   video. The output tail (the ``Sigmoid``, ``Concat``, ``Reshape`` and ``Transpose`` nodes
   after the last convolutions, :func:`output_tail_nodes`) is kept in float by default;
   quantising it too gave 0.893 and no measurable change in time. Keeping other layers float
   (``exclude_nodes``: the stem convolution, the first 10 convolutions, the depthwise ones,
   the prediction convolutions, the whole head) did not win back the lost boxes either (88-89
   % instead of 87 % of fp32's boxes scoring >= 0.5, on 20 frames).
4. Dynamic: the depthwise (grouped) convolutions are kept in float: quantised dynamically
   (per tensor; ``ConvInteger`` has no per-channel weights) they, too, leave no detection.
   F1 0.906.

Speed (``YoloxDetector.detect`` per frame, fastest of 3 interleaved rounds of 40 frames):
static int8 was not faster than fp32: 12.6 against 11.6 ms with 1 thread, 9.7 against 6.9 ms
with 2 threads. In onnxruntime's profiler the convolutions run 1.5-3x faster in int8, but each
of the 104 SiLUs becomes ``QLinearSigmoid`` + ``QLinearMul``, which cost about twice fp32's
fused ``QuickGelu``. Dynamic: 51 and 29 ms (``ConvInteger`` is slow).

The output file is written beside ``dst_onnx`` under a temporary name, checked (it loads in
onnxruntime and keeps the raw YOLOX output shape) and renamed into place.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import os
import tempfile
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from optincam.vision.detectors import (
    KNOWN_MODELS,
    YoloxDetector,
    _dims,
    _graph_inputs,
    _load_onnx,
    _set_input_hw,
    default_models_dir,
    yolox_preprocess,
)

__all__ = ["METHODS", "add_parser", "output_tail_nodes", "quantize_detector",
           "run_quantize_detector", "sample_video_frames"]

#: Quantisation methods of :func:`quantize_detector`.
METHODS = ("static", "dynamic")

#: Calibration methods: our name -> onnxruntime's ``CalibrationMethod`` member. The default,
#: percentile (onnxruntime's default 99.999 %), was the best on PETS (module docstring,
#: step 3).
CALIBRATIONS = {"percentile": "Percentile", "minmax": "MinMax", "entropy": "Entropy"}

#: Opset the model is converted to before quantising: the first with per-axis
#: ``QuantizeLinear`` / ``DequantizeLinear`` (ONNX operator changelog).
QUANT_OPSET = 13

#: Calibration frames the command line takes from ``--calibration-video`` by default: 32
#: gave PETS F1 0.894 (``benchmarks/detector_int8.py``); 4 already find >= 90 % of fp32's
#: confident boxes (``tests/vision/test_quantize.py``). 32 take 12-22 s to calibrate on 2
#: cores.
DEFAULT_CALIBRATION_FRAMES = 32

#: Operators passed through from the last convolutions to the output in a raw YOLOX head
#: (the export's ``Sigmoid`` on objectness and classes, ``Concat`` of each level, ``Reshape``
#: and ``Transpose``): the nodes :func:`output_tail_nodes` keeps in float.
TAIL_OPS = frozenset({"Sigmoid", "Concat", "Reshape", "Transpose", "Flatten", "Squeeze",
                      "Unsqueeze", "Identity"})


def output_tail_nodes(model: Any) -> list[str]:
    """Names of the nodes between a model's last convolutions and its outputs.

    Walks back from each graph output through :data:`TAIL_OPS` nodes and stops at any other
    operator (a ``Conv`` in YOLOX).

    Args:
        model: An ``onnx.ModelProto``.

    Returns:
        The tail's node names (unnamed nodes are skipped: they cannot be excluded by name).
    """
    producer = {o: n for n in model.graph.node for o in n.output}
    names: list[str] = []
    seen: set[int] = set()
    stack = [o.name for o in model.graph.output]
    while stack:
        node = producer.get(stack.pop())
        if node is None or id(node) in seen or node.op_type not in TAIL_OPS:
            continue
        seen.add(id(node))
        if node.name:
            names.append(node.name)
        stack.extend(node.input)
    return names


def _depthwise_convs(model: Any) -> list[str]:
    """Names of the grouped (depthwise) ``Conv`` nodes."""
    return [n.name for n in model.graph.node if n.op_type == "Conv" and n.name
            and any(a.name == "group" and a.i > 1 for a in n.attribute)]


class _FrameReader:
    """onnxruntime ``CalibrationDataReader``: each image as the detector's input blob."""

    def __init__(self, images: Sequence[np.ndarray], input_name: str,
                 input_hw: tuple[int, int]) -> None:
        self.images = images
        self.input_name = input_name
        self.input_hw = input_hw
        self._it = iter(range(len(images)))

    def get_next(self) -> dict[str, np.ndarray] | None:
        i = next(self._it, None)
        if i is None:
            return None
        return {self.input_name: yolox_preprocess(self.images[i], self.input_hw)[0]}

    def rewind(self) -> None:
        self._it = iter(range(len(self.images)))


def _calibration_reader(images: Sequence[np.ndarray], input_name: str,
                        input_hw: tuple[int, int]) -> Any:
    """A ``CalibrationDataReader`` subclass instance over ``images``."""
    from onnxruntime.quantization import CalibrationDataReader

    cls = type("FrameCalibrationReader", (_FrameReader, CalibrationDataReader), {})
    return cls(images, input_name, input_hw)


@contextlib.contextmanager
def _quiet_quantizer() -> Iterator[None]:
    """Silence onnxruntime's quantiser chatter (root-logger warnings, the calibrators'
    ``print`` lines on standard output)."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        root.setLevel(level)


def _prepare(src: Path, input_size: tuple[int, int] | None, tmp: Path
             ) -> tuple[Path, str, tuple[int, int]]:
    """Check ``src`` is a raw YOLOX head, convert to :data:`QUANT_OPSET`, pre-process.

    Returns:
        ``(path, input_name, input_hw)`` of the model ready for quantisation.
    """
    import onnx
    from onnx import version_converter
    from onnxruntime.quantization import quant_pre_process

    model = _load_onnx(src)
    out = _dims(model.graph.output[0])
    if len(out) != 3 or not isinstance(out[2], int) or out[2] < 6:
        raise ValueError(f"{src}: output shape {out} is not a raw YOLOX head [1, N, 5 + "
                         f"classes] (only YOLOX models can be quantised here: the "
                         f"calibration frames get YOLOX's preprocessing)")
    inp = _graph_inputs(model)[0]
    dims = _dims(inp)
    if input_size is not None:
        hw = (int(input_size[0]), int(input_size[1]))
        if min(hw) < 32 or any(v % 32 for v in hw):
            raise ValueError(f"input_size must be positive multiples of 32, got {input_size}")
        try:
            _set_input_hw(model, hw)
        except ValueError as e:
            raise ValueError(f"{src}: {e}") from None
    elif len(dims) == 4 and all(isinstance(v, int) and v > 0 for v in dims[2:]):
        hw = (int(dims[2]), int(dims[3]))
    else:
        raise ValueError(f"{src}: the model's input size is symbolic ({dims}); pass "
                         f"input_size=(height, width)")
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")),
                default=QUANT_OPSET)
    if opset < QUANT_OPSET:
        model = version_converter.convert_version(model, QUANT_OPSET)
    converted, pre = tmp / "opset.onnx", tmp / "pre.onnx"
    onnx.save(model, str(converted))
    quant_pre_process(str(converted), str(pre), skip_symbolic_shape=True)
    return pre, inp.name, hw


def quantize_detector(src_onnx: str | Path, dst_onnx: str | Path,
                      calibration_images: Sequence[np.ndarray] | None = None, *,
                      method: str = "static", per_channel: bool = True,
                      keep_output_float: bool = True, calibration: str = "percentile",
                      input_size: tuple[int, int] | None = None,
                      exclude_nodes: Sequence[str] = ()) -> Path:
    """Write an int8-quantised copy of a YOLOX ``.onnx`` detector.

    See the module docstring for what each choice does and what it was measured to cost.

    Args:
        src_onnx: The fp32 YOLOX model (raw head output ``[1, N, 5 + C]``).
        dst_onnx: The ``.onnx`` file to write (replaced atomically if it exists).
        calibration_images: (H, W, 3) uint8 BGR frames of the scene for static quantisation
            (a few dozen, from footage like the one to be processed); unused by
            ``method="dynamic"``.
        method: ``"static"`` (QDQ, calibrated activation ranges) or ``"dynamic"``.
        per_channel: Static: one weight scale per output channel (needed by YOLOX-Nano's
            depthwise convolutions). Dynamic: passed on to ``quantize_dynamic``.
        keep_output_float: Keep the head's output tail (:func:`output_tail_nodes`) in float.
        calibration: Static: ``"percentile"`` (99.999 %), ``"minmax"`` or ``"entropy"``.
        input_size: Network input ``(height, width)`` to quantise at (multiples of 32); None
            for the model's own (an error if it is symbolic).
        exclude_nodes: Further node names to keep in float (names after onnxruntime's
            pre-processing, which keeps the original names of the nodes it does not fuse).

    Returns:
        ``dst_onnx`` as a :class:`~pathlib.Path`.

    Raises:
        FileNotFoundError: ``src_onnx`` does not exist.
        ValueError: Unknown ``method`` or ``calibration``, static without calibration
            images, an image that is not (H, W, 3), or ``src_onnx`` not a YOLOX model.
    """
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_dynamic,
        quantize_static,
    )

    src, dst = Path(src_onnx), Path(dst_onnx)
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    if calibration not in CALIBRATIONS:
        raise ValueError(f"calibration must be one of {', '.join(CALIBRATIONS)}, "
                         f"got {calibration!r}")
    images: list[np.ndarray] = []
    if method == "static":
        if not calibration_images:
            raise ValueError("static quantisation needs calibration_images (frames of the "
                             "scene); use method='dynamic' to quantise without any")
        for k, img in enumerate(calibration_images):
            a = np.asarray(img)
            if a.ndim != 3 or a.shape[2] != 3:
                raise ValueError(f"calibration image {k}: expected (H, W, 3) BGR, got shape "
                                 f"{a.shape}")
            images.append(a)
    if not src.is_file():
        raise FileNotFoundError(f"{src}: detector model file not found")
    dst.parent.mkdir(parents=True, exist_ok=True)
    # a fresh name beside dst (not mkstemp: its 0600 mode would stay on the result)
    tmp_out = dst.with_name(f".{dst.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with tempfile.TemporaryDirectory(prefix="optincam_quant_") as work, \
                _quiet_quantizer():
            model_path, input_name, hw = _prepare(src, input_size, Path(work))
            import onnx

            prepared = onnx.load(str(model_path))
            exclude = (output_tail_nodes(prepared) if keep_output_float else []) + \
                [str(n) for n in exclude_nodes]
            if method == "static":
                quantize_static(
                    str(model_path), str(tmp_out),
                    _calibration_reader(images, input_name, hw),
                    quant_format=QuantFormat.QDQ, per_channel=per_channel,
                    activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    nodes_to_exclude=exclude,
                    calibrate_method=CalibrationMethod[CALIBRATIONS[calibration]])
            else:
                quantize_dynamic(str(model_path), str(tmp_out), per_channel=per_channel,
                                 weight_type=QuantType.QInt8,
                                 nodes_to_exclude=exclude + _depthwise_convs(prepared))
        # the result must load as the detector that will use it
        YoloxDetector(tmp_out, input_size=hw, num_threads=1)
        os.replace(tmp_out, dst)
    finally:
        tmp_out.unlink(missing_ok=True)
    return dst


# --------------------------------------------------------------------------- frames


def sample_video_frames(video: str | Path, n: int, start: int = 0,
                        stop: int | None = None) -> list[np.ndarray]:
    """``n`` frames evenly spaced over frames ``[start, stop)`` of a video.

    Args:
        video: Any file OpenCV reads.
        n: Number of frames wanted (fewer if the range is shorter).
        start: First frame index of the range.
        stop: End of the range (exclusive); None for the end of the video.

    Returns:
        The (H, W, 3) uint8 BGR frames, in video order.

    Raises:
        FileNotFoundError: No such video.
        ValueError: ``n`` < 1, or the video cannot be opened or has no frame in the range.
    """
    import cv2

    from optincam.masking.masker import decoded_frames

    path = Path(video)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: video file not found")
    if n < 1:
        raise ValueError(f"the number of frames must be >= 1, got {n}")
    cap = cv2.VideoCapture(str(path))
    opened = cap.isOpened()
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if opened else 0
    cap.release()
    if not opened:
        raise ValueError(f"{path}: OpenCV cannot open this video")
    if total <= 0:  # a container without a frame count: count by decoding
        total = sum(1 for _ in decoded_frames(path))
    end = total if stop is None else min(int(stop), total)
    if end <= start:
        raise ValueError(f"{path}: no frame in [{start}, {end}) ({total} frames)")
    wanted = set(np.unique(np.linspace(start, end - 1, min(n, end - start))
                           .round().astype(int)).tolist())
    out = [img for i, img in enumerate(decoded_frames(path, end)) if i in wanted]
    if not out:
        raise ValueError(f"{path}: no frame could be decoded in [{start}, {end})")
    return out


# --------------------------------------------------------------------------- command line


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``quantize-detector`` command to an ``add_subparsers()`` object.

    Returns:
        The command's parser (its ``func`` default is :func:`run_quantize_detector`).
    """
    p = subparsers.add_parser(
        "quantize-detector", help="write an int8 copy of the YOLOX detector (onnxruntime)",
        description="Quantise a YOLOX .onnx detector to int8 with onnxruntime's tools. "
                    "static (default): QDQ, per-channel weights, activation ranges "
                    "calibrated on --frames frames of --calibration-video (preprocessed as "
                    "the detector does); dynamic: no calibration. The head's output tail "
                    "stays float. Load the result as any detector (optincam run --detector "
                    "OUT). Note: on a 2-core AVX-512 machine int8 was not faster than fp32 "
                    "for YOLOX-Nano (see optincam.vision.quantize).")
    p.add_argument("--out", required=True, metavar="PATH", help="the .onnx file to write")
    p.add_argument("--model", default="yolox_nano",
                   help="the fp32 YOLOX model or a known name (default yolox_nano)")
    p.add_argument("--method", choices=METHODS, default="static",
                   help="static (calibrated, default) or dynamic")
    p.add_argument("--calibration-video", metavar="VIDEO", default=None,
                   help="video of the scene whose frames calibrate static quantisation")
    p.add_argument("--frames", type=int, default=DEFAULT_CALIBRATION_FRAMES, metavar="N",
                   help=f"calibration frames, evenly spaced over the video (default "
                        f"{DEFAULT_CALIBRATION_FRAMES})")
    p.add_argument("--calibration", choices=tuple(CALIBRATIONS), default="percentile",
                   help="static: how activation ranges are chosen (default percentile)")
    p.set_defaults(func=run_quantize_detector)
    return p


def run_quantize_detector(args: argparse.Namespace) -> int:
    """``optincam quantize-detector``: see :func:`add_parser`."""
    model = Path(args.model)
    if not model.exists() and args.model in KNOWN_MODELS:
        model = default_models_dir() / KNOWN_MODELS[args.model]
    images: list[np.ndarray] | None = None
    if args.method == "static":
        if args.calibration_video is None:
            raise ValueError("--method static needs --calibration-video VIDEO (frames of "
                             "the scene); or use --method dynamic")
        images = sample_video_frames(args.calibration_video, args.frames)
    elif args.calibration_video is not None:
        raise ValueError("--calibration-video applies to --method static only")
    out = quantize_detector(model, args.out, images, method=args.method,
                            calibration=args.calibration)
    size = out.stat().st_size
    what = f"{len(images)} calibration frames" if images else "no calibration"
    print(f"quantize-detector ({args.method}, {what}): {model} -> {out} ({size:,} bytes)")
    return 0
