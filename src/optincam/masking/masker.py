"""The opt-in video: every pixel comes from the background except the revealed people.

A :class:`Masker` composites one frame; :class:`BoxMasker` (the paper's box overlay) copies
the dilated boxes of the revealed identities from the frame onto a copy of the background.
:func:`render_masked` does it for a whole video and writes ``masked.mp4`` plus a sidecar
``masked_frames.csv`` (``frame,t_s`` of every frame written). The raw frame is never
written: each output frame is built from the background and the revealed regions only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from optincam.io.tables import Frames, Identities
from optincam.masking.background import load_background, video_background


class Masker(Protocol):
    """Composites one opt-in frame."""

    def composite(self, frame_bgr: np.ndarray, background_bgr: np.ndarray,
                  revealed_boxes: np.ndarray, hidden_boxes: np.ndarray | None = None
                  ) -> np.ndarray:
        """The opt-in frame.

        Args:
            frame_bgr: (H, W, 3) the camera frame.
            background_bgr: (H, W, 3) the background.
            revealed_boxes: (M, 4) ``x1, y1, x2, y2`` boxes of the revealed people.
            hidden_boxes: (K, 4) boxes of the people who stay masked, or None; a masker
                may use them to keep those people hidden where they overlap a revealed box.

        Returns:
            (H, W, 3) a new image: the background outside the opt-in regions.
        """
        ...


@dataclass(frozen=True)
class BoxMasker:
    """Reveal dilated boxes: each side moves out by ``dilate_px + dilate_frac * size``.

    A box covers the pixels ``floor(x1) .. ceil(x2) - 1`` (a pixel ``i`` spans
    ``[i, i + 1)``), after dilation, clipped to the image. Boxes with a NaN are ignored.

    Privacy fails closed where boxes overlap: a masked person standing *in front of* a
    revealed one (the bottom of their box lower in the image, i.e. nearer to a camera that
    looks down on a ground plane) covers part of the revealed box with their own pixels,
    so with ``hide_occluders`` that part stays background, at the cost of some of the
    revealed person. People behind a revealed person are hidden by them anyway.

    Attributes:
        dilate_px: Fixed margin in pixels per side (default 4).
        dilate_frac: Margin per side as a fraction of the box's width (horizontal) and
            height (vertical) (default 0.05).
        hide_occluders: Keep masked people in front of a revealed one hidden (default
            True).
        occluder_dilate_px: Margin added to the boxes of such occluders (default 2).
    """

    dilate_px: float = 4.0
    dilate_frac: float = 0.05
    hide_occluders: bool = True
    occluder_dilate_px: float = 2.0

    def regions(self, boxes: np.ndarray, shape: tuple[int, ...], keep_empty: bool = False
                ) -> np.ndarray:
        """(M', 4) integer pixel ranges ``x0, y0, x1, y1`` (end exclusive) of the boxes.

        Args:
            boxes: (M, 4) finite boxes (rows with a NaN are dropped).
            shape: The image shape ``(H, W, ...)``.
            keep_empty: Keep ranges that are empty after clipping (one row per finite box).
        """
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        b = b[np.isfinite(b).all(axis=1)]
        H, W = shape[0], shape[1]
        dx = self.dilate_px + self.dilate_frac * (b[:, 2] - b[:, 0])
        dy = self.dilate_px + self.dilate_frac * (b[:, 3] - b[:, 1])
        r = np.column_stack([np.floor(b[:, 0] - dx), np.floor(b[:, 1] - dy),
                             np.ceil(b[:, 2] + dx), np.ceil(b[:, 3] + dy)])
        r = np.clip(r, 0, [W, H, W, H]).astype(np.int64)
        if keep_empty:
            return r
        return r[(r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])]

    def mask(self, boxes: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
        """(H, W) bool: the revealed pixels (a 2-D difference array, no per-pixel loop)."""
        H, W = shape[0], shape[1]
        r = self.regions(boxes, shape)
        acc = np.zeros((H + 1, W + 1), np.int32)
        np.add.at(acc, (r[:, 1], r[:, 0]), 1)
        np.add.at(acc, (r[:, 1], r[:, 2]), -1)
        np.add.at(acc, (r[:, 3], r[:, 0]), -1)
        np.add.at(acc, (r[:, 3], r[:, 2]), 1)
        return acc.cumsum(0).cumsum(1)[:H, :W] > 0

    def composite(self, frame_bgr: np.ndarray, background_bgr: np.ndarray,
                  revealed_boxes: np.ndarray, hidden_boxes: np.ndarray | None = None
                  ) -> np.ndarray:
        """The background with the frame's pixels inside the dilated revealed boxes, less
        the masked people in front of them (see the class docstring)."""
        if frame_bgr.shape != background_bgr.shape:
            raise ValueError(f"frame {frame_bgr.shape} and background "
                             f"{background_bgr.shape} differ in shape")
        out = background_bgr.copy()
        rev = np.asarray(revealed_boxes, np.float64).reshape(-1, 4)
        rev = rev[np.isfinite(rev).all(axis=1)]
        hid = np.zeros((0, 4)) if hidden_boxes is None or not self.hide_occluders else \
            np.asarray(hidden_boxes, np.float64).reshape(-1, 4)
        hid = hid[np.isfinite(hid).all(axis=1)]
        regions = self.regions(rev, frame_bgr.shape, keep_empty=True)
        if len(hid) == 0:
            for x0, y0, x1, y1 in regions.tolist():
                out[y0:y1, x0:x1] = frame_bgr[y0:y1, x0:x1]
            return out
        occ = BoxMasker(self.occluder_dilate_px, 0.0, False).regions(hid, frame_bgr.shape)
        H, W = frame_bgr.shape[:2]
        show = np.zeros((H, W), bool)
        for (x0, y0, x1, y1), box in zip(regions.tolist(), rev, strict=True):
            if x1 <= x0 or y1 <= y0:
                continue
            m = np.ones((y1 - y0, x1 - x0), bool)
            front = hid[:, 3] > box[3]
            for a0, b0, a1, b1 in occ[front].tolist():
                ix0, iy0, ix1, iy1 = max(a0, x0), max(b0, y0), min(a1, x1), min(b1, y1)
                if ix1 > ix0 and iy1 > iy0:
                    m[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = False
            show[y0:y1, x0:x1] |= m
        out[show] = frame_bgr[show]
        return out


class _Background(Protocol):
    def update(self, frame_bgr: np.ndarray) -> np.ndarray: ...


def revealed_boxes_by_frame(identities: Identities, revealed: bool = True
                            ) -> Callable[[int], np.ndarray]:
    """A lookup ``frame -> (M, 4)`` of the revealed (or, with ``revealed=False``, the
    masked) identity boxes in that frame."""
    rev = identities.revealed if revealed else ~identities.revealed
    f = identities.frame[rev]
    order = np.argsort(f, kind="stable")
    f = f[order]
    boxes = identities.xyxy[rev][order]

    def lookup(frame: int) -> np.ndarray:
        a = np.searchsorted(f, frame, side="left")
        b = np.searchsorted(f, frame, side="right")
        return boxes[a:b]

    return lookup


def hidden_boxes_by_frame(identities: Identities) -> Callable[[int], np.ndarray]:
    """A lookup ``frame -> (K, 4)`` of the masked identity boxes in that frame."""
    return revealed_boxes_by_frame(identities, revealed=False)


def open_writer(out_path: str | Path, fps: float, size_wh: tuple[int, int]
                ) -> cv2.VideoWriter:
    """An ``mp4v`` writer (raises OSError if OpenCV cannot open it)."""
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fourcc = cv2.VideoWriter_fourcc(*"mp4v")
    writer = cv2.VideoWriter(str(out_path), fourcc, float(fps), size_wh)
    if not writer.isOpened():
        raise OSError(f"{out_path}: cannot open a video writer (mp4v)")
    return writer


def render_masked(video_path: str | Path, frames: Frames, identities: Identities,
                  out_path: str | Path,
                  background: np.ndarray | str | Path | _Background | None = None,
                  masker: Masker = BoxMasker(),
                  progress: Callable[[int, int], Any] | None = None) -> dict:
    """Write the opt-in video.

    Frame ``i`` of the video is row ``i`` of ``frames``; its revealed boxes are the
    identity rows with ``frame == frames.frame[i]`` and a non-empty ``tag_id``.

    Args:
        video_path: The recording's video.
        frames: Its frame times (``frames.csv``).
        identities: Who is shown.
        out_path: The output video (``masked.mp4``), written with ``mp4v`` at the median
            frame rate of ``frames``; ``masked_frames.csv`` goes beside it.
        background: A background image (array or file), an object with
            ``update(frame) -> background`` (e.g. ``RunningMedianBackground``, updated
            with every frame before it is composited: causal), or None for the median of
            up to 50 evenly spaced frames.
        masker: The compositor.
        progress: Called as ``progress(frames_done, frames_total)``.

    Returns:
        Counts and timings: ``frames_written``, ``frames_expected``, ``revealed_boxes``,
        ``background_s``, ``render_s``, ``fps``, ``video``, ``frames_csv``.

    Raises:
        OSError: The video cannot be read or written.
        ValueError: A background of the wrong size.
    """
    out_path = Path(out_path)
    n_total = len(frames)
    t0 = time.perf_counter()
    streaming: _Background | None = None
    if background is None:
        bg: np.ndarray | None = video_background(video_path, n_frames=n_total)
    elif isinstance(background, (str, Path)):
        bg = load_background(background)
    elif isinstance(background, np.ndarray):
        bg = background
    else:
        streaming, bg = background, None
    t_bg = time.perf_counter() - t0
    cap = cv2.VideoCapture(str(video_path))
    if not cap.isOpened():
        raise OSError(f"{video_path}: cannot open video")
    fps = frames.fps if n_total >= 2 else 10.0
    if not (math.isfinite(fps) and fps > 0):
        fps = 10.0
    lookup = revealed_boxes_by_frame(identities)
    hidden = hidden_boxes_by_frame(identities)
    writer: cv2.VideoWriter | None = None
    written = 0
    n_boxes = 0
    t1 = time.perf_counter()
    try:
        for i in range(n_total):
            ok, frame = cap.read()
            if not ok:
                break
            if streaming is not None:
                bg = streaming.update(frame)
            assert bg is not None
            if bg.shape != frame.shape:
                raise ValueError(f"background {bg.shape} does not match the video's frames "
                                 f"{frame.shape}")
            if writer is None:
                writer = open_writer(out_path, fps, (frame.shape[1], frame.shape[0]))
            boxes = lookup(int(frames.frame[i]))
            n_boxes += len(boxes)
            writer.write(masker.composite(frame, bg, boxes, hidden(int(frames.frame[i]))))
            written += 1
            if progress is not None:
                progress(written, n_total)
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    side = out_path.parent / "masked_frames.csv"
    Frames(frame=frames.frame[:written], t_s=frames.t_s[:written]).to_csv(side)
    return {"frames_written": written, "frames_expected": n_total, "revealed_boxes": n_boxes,
            "background_s": t_bg, "render_s": time.perf_counter() - t1, "fps": fps,
            "video": str(out_path), "frames_csv": str(side)}
