"""Reveal the person, not the box: per-person silhouettes (issue 25).

A :class:`Segmenter` gives, for each person box of a frame, the silhouette of the one
person centred in it (:class:`BoxMask`: a boolean mask over a pixel region of the frame).
:class:`PoseLiteSegmenter` runs MediaPipe's BlazePose GHUM *lite* landmark model
(``pose_landmark_lite.tflite``, Apache-2.0, in ``shared/models``) with Google's LiteRT
runtime (``ai-edge-litert``): a square crop centred on the box, side ``crop_scale`` times
the box's longer side, resized to the model's 256 x 256 input; its segmentation logits are
warped back into the frame (bilinearly, then thresholded at 0).

:class:`SilhouetteMasker` composites the opt-in frame from them: a revealed person's
pixels are their dilated box AND their silhouette, slightly dilated; the silhouettes of
masked people standing in front of a revealed one (their box's bottom lower in the image)
are removed from it, so an occluder stays hidden pixel by pixel rather than by cutting the
revealed box, and the pixels a masked person behind claims more strongly than the
revealed one are hidden too. A silhouette the model drops (its area falls below
``drop_ratio`` of the track's last one) is replaced by that last silhouette, scaled to
the new box, for at most ``carry_frames`` frames, and is never widened to the box:
privacy fails closed, a person whose silhouette is lost is shown less, never a bystander
more.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from optincam.masking.masker import BoxMasker

__all__ = ["BoxMask", "PoseLiteSegmenter", "Segmenter", "SilhouetteMasker",
           "default_segmenter", "segmenter_unavailable_reason"]

#: The model file looked for in :func:`optincam.vision.detectors.default_models_dir`.
POSE_LITE_MODEL = "pose_landmark_lite.tflite"


@dataclass(frozen=True)
class BoxMask:
    """A silhouette over a pixel region of the frame.

    Attributes:
        region: ``x0, y0, x1, y1`` integer pixel range in the frame (end exclusive).
        mask: (y1 - y0, x1 - x0) bool, True on the person.
        logit: (y1 - y0, x1 - x0) float32 confidence (``mask == logit > 0``), or None;
            where two people's silhouettes overlap the higher logit claims the pixel.
    """

    region: tuple[int, int, int, int]
    mask: np.ndarray
    logit: np.ndarray | None = None

    def paste(self, out: np.ndarray, value: bool = True) -> None:
        """Set ``out`` (H, W) bool to ``value`` where the silhouette is True."""
        x0, y0, x1, y1 = self.region
        if x1 > x0 and y1 > y0:
            sub = out[y0:y1, x0:x1]
            sub[self.mask] = value


class Segmenter(Protocol):
    """Segments the person centred in each box."""

    def segment(self, frame_bgr: np.ndarray, boxes: np.ndarray) -> list[BoxMask]:
        """One silhouette per box.

        Args:
            frame_bgr: (H, W, 3) uint8 frame.
            boxes: (M, 4) finite ``x1, y1, x2, y2`` person boxes.

        Returns:
            M masks, in the order of ``boxes``.
        """
        ...


@contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Send the process's standard error (file descriptor 2, where native libraries
    write) to the null device for the block; Python's ``sys.stderr`` is flushed first."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real descriptor 2 (e.g. captured): leave it
        yield
        return
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(null, 2)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(null)
    finally:
        os.close(saved)


def _cut(src: np.ndarray, src_region: tuple[int, int, int, int], region: np.ndarray,
         fill: object) -> np.ndarray:
    """``src`` (covering ``src_region`` of the frame) cut to ``region`` (its shape, ``x0,
    y0, x1, y1`` end exclusive), ``fill`` where ``src`` does not reach."""
    x0, y0, x1, y1 = region.tolist()
    out = np.full((max(y1 - y0, 0), max(x1 - x0, 0)), fill, src.dtype)
    mx0, my0, mx1, my1 = src_region
    ix0, iy0, ix1, iy1 = max(x0, mx0), max(y0, my0), min(x1, mx1), min(y1, my1)
    if ix1 > ix0 and iy1 > iy0 and src.size:
        out[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = src[iy0 - my0:iy1 - my0, ix0 - mx0:ix1 - mx0]
    return out


def crop_transform(box: np.ndarray, crop_scale: float, size: int) -> tuple[np.ndarray, float]:
    """The (2, 3) affine map from frame pixels to the model's square crop of ``box``.

    The crop is centred on the box with side ``crop_scale * max(w, h)`` pixels.

    Returns:
        ``(M, side)``: the map and the crop's side in frame pixels.
    """
    x1, y1, x2, y2 = (float(v) for v in box)
    side = max(crop_scale * max(x2 - x1, y2 - y1), 1.0)
    k = size / side
    cx, cy = 0.5 * (x1 + x2), 0.5 * (y1 + y2)
    return np.array([[k, 0.0, 0.5 * size - k * cx], [0.0, k, 0.5 * size - k * cy]]), side


class PoseLiteSegmenter:
    """MediaPipe pose-landmark *lite* silhouettes with LiteRT (see the module docstring).

    Args:
        model_path: The ``.tflite`` file (default: ``pose_landmark_lite.tflite`` in
            :func:`optincam.vision.detectors.default_models_dir`).
        num_threads: LiteRT threads (default 1: the issue's budget is per core).
        crop_scale: Crop side over the box's longer side (1.25: the value the model's
            README gives as working; MediaPipe's own pose pipeline pads its region of
            interest by the same 25 %).

    Raises:
        FileNotFoundError: No model file.
        ImportError: ``ai-edge-litert`` is not installed.
        ValueError: The model has no (1, S, S, 1) segmentation output.
    """

    def __init__(self, model_path: str | Path | None = None, num_threads: int = 1,
                 crop_scale: float = 1.25) -> None:
        from ai_edge_litert.interpreter import Interpreter

        if model_path is None:
            from optincam.vision.detectors import default_models_dir

            model_path = default_models_dir() / POSE_LITE_MODEL
        p = Path(model_path)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: silhouette model not found")
        self.model_path = p
        self.crop_scale = float(crop_scale)
        self._it = Interpreter(model_path=str(p), num_threads=int(num_threads))
        with _quiet_stderr():  # LiteRT's C++ "INFO: Created ... delegate" line
            self._it.allocate_tensors()
        inp = self._it.get_input_details()[0]
        shape = tuple(int(v) for v in inp["shape"])
        if len(shape) != 4 or shape[0] != 1 or shape[1] != shape[2] or shape[3] != 3:
            raise ValueError(f"{p}: input {shape}, expected (1, S, S, 3)")
        self.size = shape[1]
        self._in = inp["index"]
        seg = [d for d in self._it.get_output_details()
               if tuple(int(v) for v in d["shape"]) == (1, self.size, self.size, 1)]
        if not seg:
            raise ValueError(f"{p}: no (1, {self.size}, {self.size}, 1) segmentation output")
        self._out = seg[0]["index"]

    def logits(self, frame_bgr: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The model's (S, S) segmentation logits for ``box`` and the crop map (2, 3)."""
        M, _ = crop_transform(box, self.crop_scale, self.size)
        crop = cv2.warpAffine(frame_bgr, M, (self.size, self.size), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
        x = cv2.cvtColor(crop, cv2.COLOR_BGR2RGB).astype(np.float32) * np.float32(1 / 255)
        self._it.set_tensor(self._in, x[None])
        self._it.invoke()
        return np.array(self._it.get_tensor(self._out)[0, :, :, 0], np.float32), M

    def segment(self, frame_bgr: np.ndarray, boxes: np.ndarray) -> list[BoxMask]:
        """See :class:`Segmenter`: the crop's area of the frame, person where logit > 0."""
        H, W = frame_bgr.shape[:2]
        out = []
        for box in np.asarray(boxes, np.float64).reshape(-1, 4):
            seg, M = self.logits(frame_bgr, box)
            k = M[0, 0]
            # the crop's pixels in the frame, clipped to it
            x0 = int(np.clip(np.floor(-M[0, 2] / k), 0, W))
            y0 = int(np.clip(np.floor(-M[1, 2] / k), 0, H))
            x1 = int(np.clip(np.ceil((self.size - M[0, 2]) / k), 0, W))
            y1 = int(np.clip(np.ceil((self.size - M[1, 2]) / k), 0, H))
            if x1 <= x0 or y1 <= y0:
                out.append(BoxMask((x0, y0, x0, y0), np.zeros((0, 0), bool)))
                continue
            # region pixel (u, v) -> crop: M @ (u + x0, v + y0, 1)
            A = M.copy()
            A[:, 2] += M[:, :2] @ np.array([x0, y0], float)
            back = cv2.warpAffine(seg, A, (x1 - x0, y1 - y0),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
            out.append(BoxMask((x0, y0, x1, y1), back > 0, back))
        return out


def segmenter_unavailable_reason(model_path: str | Path | None = None) -> str | None:
    """Why :class:`PoseLiteSegmenter` cannot be built here (None: it can)."""
    try:
        import ai_edge_litert.interpreter  # noqa: F401
    except ImportError:
        return "the ai-edge-litert package is not installed (pip install ai-edge-litert)"
    if model_path is None:
        from optincam.vision.detectors import default_models_dir

        model_path = default_models_dir() / POSE_LITE_MODEL
    if not Path(model_path).is_file():
        return (f"{model_path}: silhouette model not found (set OPTINCAM_MODELS_DIR or "
                f"masking.silhouette_model)")
    return None


def default_segmenter(model_path: str | Path | None = None) -> PoseLiteSegmenter:
    """The default segmenter, with one LiteRT thread (``OPTINCAM_SEGMENTER_THREADS``)."""
    threads = int(os.environ.get("OPTINCAM_SEGMENTER_THREADS", "1"))
    return PoseLiteSegmenter(model_path, num_threads=threads)


@dataclass
class _Carried:
    mask: np.ndarray
    area_per_px: float
    age: int


@dataclass
class SilhouetteMasker:
    """Reveal box AND silhouette (see the module docstring); stateful per track id.

    Attributes:
        segmenter: Where the silhouettes come from.
        box: The box dilation (the revealed region is never larger than its dilated box);
            also the fallback where no track ids are given for the carry.
        dilate_px: The silhouette grows by this many pixels (default 2: about one cell of
            the model's 256-pixel mask at the crop sides of 300-500 px typical of people
            near the camera, so the warped mask's boundary uncertainty is covered).
        occluder_dilate_px: Growth of a masked occluder's silhouette before it is removed
            (default 3: one pixel more than a revealed one's, so their boundary goes to
            the hidden side).
        carry_frames: Frames a dropped silhouette may be carried (default 2, the issue's
            "a frame or two").
        drop_ratio: A silhouette whose share of its box falls below this fraction of the
            track's last accepted share counts as dropped (default 0.5: the model's
            masks of one walking person vary by far less between frames 0.1 s apart; a
            drop to half is a failure, not a pose).
        hide_occluders: Keep masked people who overlap a revealed one hidden by their own
            silhouettes (default True; see :meth:`reveal_mask`).
        behind: What a masked person *behind* an overlapping revealed one takes: ``hide``
            (default) their whole dilated silhouette, as one in front does (fail closed:
            a pixel both silhouettes claim is hidden); ``contest`` the pixels where their
            logit is positive and at least the revealed person's; ``keep`` nothing (they
            are not segmented). Chosen by the privacy goal on every simulated crowd
            (``benchmarks/masking.py``: only ``hide`` keeps the bystanders' pixels shown
            under 0.5 %), at a cost in the carriers' pixels and in time.
    """

    segmenter: Segmenter
    box: BoxMasker = field(default_factory=BoxMasker)
    dilate_px: int = 2
    occluder_dilate_px: int = 3
    carry_frames: int = 2
    drop_ratio: float = 0.5
    hide_occluders: bool = True
    behind: str = "hide"
    segment_s: float = 0.0
    boxes_segmented: int = 0
    silhouettes_carried: int = 0
    _last: dict[int, _Carried] = field(default_factory=dict, repr=False)

    def reset(self) -> None:
        """Forget the carried silhouettes and the timings."""
        self._last.clear()
        self.segment_s, self.boxes_segmented, self.silhouettes_carried = 0.0, 0, 0

    def reveal_mask(self, frame_bgr: np.ndarray, revealed_boxes: np.ndarray,
                    hidden_boxes: np.ndarray | None = None,
                    revealed_ids: np.ndarray | None = None) -> np.ndarray:
        """(H, W) bool: the pixels to show (see :meth:`composite` for the arguments).

        A pixel is shown where it is in a revealed person's dilated box and (dilated)
        silhouette, in no dilated silhouette of a masked person standing in front of one
        they overlap, and, for masked people behind, as ``behind`` says: the model's
        silhouette of a person spills onto a neighbour's body, whose own silhouette
        claims those pixels (with more confidence, for ``contest``).
        """
        H, W = frame_bgr.shape[:2]
        show = np.zeros((H, W), bool)
        rev = np.asarray(revealed_boxes, np.float64).reshape(-1, 4)
        keep = np.isfinite(rev).all(axis=1)
        ids = None if revealed_ids is None else np.asarray(revealed_ids).reshape(-1)[keep]
        rev = rev[keep]
        if len(rev) == 0:
            return show
        hid = np.zeros((0, 4)) if hidden_boxes is None or not self.hide_occluders else \
            np.asarray(hidden_boxes, np.float64).reshape(-1, 4)
        hid = hid[np.isfinite(hid).all(axis=1)]
        regions = self.box.regions(rev, frame_bgr.shape, keep_empty=True)
        near, front = self._overlapping(rev, regions, hid)
        if self.behind == "keep":
            near = front
        t0 = time.perf_counter()
        masks = self.segmenter.segment(frame_bgr, rev)
        self.segment_s += time.perf_counter() - t0
        self.boxes_segmented += len(masks)
        rev_logit = np.full((H, W), -np.inf, np.float32)
        seen = set()
        for k, (r, m) in enumerate(zip(regions, masks, strict=True)):
            sil = self._in_region(m, r, self.dilate_px)
            logit = self._logit_in_region(m, r)
            if ids is not None:
                carried = self._carry(int(ids[k]), r, sil)
                if carried is not sil:
                    logit = np.where(carried, np.float32(np.inf), logit)
                sil = carried
                seen.add(int(ids[k]))
            x0, y0, x1, y1 = r.tolist()
            if x1 > x0 and y1 > y0:
                show[y0:y1, x0:x1] |= sil
                np.maximum(rev_logit[y0:y1, x0:x1], logit, out=rev_logit[y0:y1, x0:x1])
        if ids is not None:
            for t in set(self._last) - seen:
                del self._last[t]
        # a masked person matters only where their region meets a shown pixel: only
        # those are segmented (the same result, fewer model calls)
        others = self.box.regions(hid, frame_bgr.shape, keep_empty=True)
        touch = near & np.array([r[2] > r[0] and r[3] > r[1] and
                                 bool(show[r[1]:r[3], r[0]:r[2]].any()) for r in others],
                                bool)
        t0 = time.perf_counter()
        hmasks = self.segmenter.segment(frame_bgr, hid[touch]) if touch.any() else []
        self.segment_s += time.perf_counter() - t0
        self.boxes_segmented += len(hmasks)
        for r, m, ahead in zip(others[touch], hmasks, front[touch], strict=True):
            x0, y0, x1, y1 = r.tolist()
            if ahead or self.behind == "hide":
                show[y0:y1, x0:x1] &= ~self._in_region(m, r, self.occluder_dilate_px)
            else:
                lg = self._logit_in_region(m, r)
                show[y0:y1, x0:x1] &= ~((lg > 0) & (lg >= rev_logit[y0:y1, x0:x1]))
        return show

    def composite(self, frame_bgr: np.ndarray, background_bgr: np.ndarray,
                  revealed_boxes: np.ndarray, hidden_boxes: np.ndarray | None = None,
                  revealed_ids: np.ndarray | None = None) -> np.ndarray:
        """The background with the revealed people's silhouettes from the frame.

        Args:
            frame_bgr: (H, W, 3) the camera frame.
            background_bgr: (H, W, 3) what the hidden pixels show.
            revealed_boxes: (M, 4) boxes of the revealed people.
            hidden_boxes: (K, 4) boxes of the masked people (occluders are taken from
                them), or None.
            revealed_ids: (M,) track ids of the revealed boxes (for the carry of dropped
                silhouettes; None: no carry).

        Returns:
            (H, W, 3) a new image.
        """
        if frame_bgr.shape != background_bgr.shape:
            raise ValueError(f"frame {frame_bgr.shape} and background "
                             f"{background_bgr.shape} differ in shape")
        out = background_bgr.copy()
        show = self.reveal_mask(frame_bgr, revealed_boxes, hidden_boxes, revealed_ids)
        out[show] = frame_bgr[show]
        return out

    @staticmethod
    def _overlapping(rev: np.ndarray, regions: np.ndarray, hid: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """(K,) bool twice: hidden boxes overlapping a revealed region, and those among
        them in front of (their bottom lower than) a revealed box they overlap."""
        if len(hid) == 0:
            return np.zeros(0, bool), np.zeros(0, bool)
        ox = (hid[:, None, 0] < regions[None, :, 2]) & (hid[:, None, 2] > regions[None, :, 0])
        oy = (hid[:, None, 1] < regions[None, :, 3]) & (hid[:, None, 3] > regions[None, :, 1])
        ahead = hid[:, None, 3] > rev[None, :, 3]
        return (ox & oy).any(axis=1), (ox & oy & ahead).any(axis=1)

    @staticmethod
    def _logit_in_region(m: BoxMask, r: np.ndarray) -> np.ndarray:
        """The silhouette's logits (``+1 / -1`` for a mask without) cut to region ``r``;
        ``-inf`` where the mask's region does not reach."""
        src = m.logit if m.logit is not None else \
            np.where(m.mask, np.float32(1), np.float32(-1))
        return _cut(src, m.region, r, np.float32(-np.inf))

    @staticmethod
    def _in_region(m: BoxMask, r: np.ndarray, grow: int) -> np.ndarray:
        """The silhouette ``m`` dilated by ``grow`` px, cut to region ``r`` (its shape)."""
        src, (mx0, my0, mx1, my1) = m.mask, m.region
        if grow > 0 and src.size:
            src = np.pad(src, grow)
            k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * grow + 1, 2 * grow + 1))
            src = cv2.dilate(src.view(np.uint8), k).astype(bool)
            mx0, my0, mx1, my1 = mx0 - grow, my0 - grow, mx1 + grow, my1 + grow
        return _cut(src, (mx0, my0, mx1, my1), r, False)

    def _carry(self, track: int, r: np.ndarray, sil: np.ndarray) -> np.ndarray:
        """The track's silhouette for this frame: ``sil``, or the last accepted one scaled
        to region ``r`` where ``sil`` dropped (see the class docstring)."""
        share = float(sil.mean()) if sil.size else 0.0
        last = self._last.get(track)
        if last is not None and share < self.drop_ratio * last.area_per_px:
            if last.age < self.carry_frames and sil.size:
                last.age += 1
                self.silhouettes_carried += 1
                return cv2.resize(last.mask.view(np.uint8), (sil.shape[1], sil.shape[0]),
                                  interpolation=cv2.INTER_NEAREST).astype(bool)
            return sil
        if sil.size:
            self._last[track] = _Carried(sil.copy(), share, 0)
        return sil
