"""Background images for the opt-in video (paper Sec. III-D).

Three sources:

- a clean frame without people, when the user has one (:func:`load_background`);
- the per-pixel median of up to ``n_samples`` evenly spaced frames of the recording
  (:func:`median_background`, :func:`video_background`): anyone who moves is gone from
  it; the median is taken band by band of image rows so memory stays bounded;
- for online use, a running per-pixel median (:class:`RunningMedianBackground`) that is
  updated with each frame and never looks ahead.

Caveat (privacy): a person who stands still at one place for more than half of the sampled
frames (or, online, long enough for the running median to converge) becomes part of a
median background. Use a clean frame where that can happen.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np


def load_background(path: str | Path) -> np.ndarray:
    """Read a clean background image (any format OpenCV reads) as (H, W, 3) uint8 BGR.

    Raises:
        FileNotFoundError: The file is missing or unreadable as an image.
    """
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(f"{path}: not found or not an image")
    return img


def sample_indices(n_frames: int, n_samples: int) -> np.ndarray:
    """Up to ``n_samples`` distinct, evenly spaced frame indices in ``[0, n_frames)``."""
    if n_frames <= 0:
        return np.zeros(0, np.int64)
    k = min(int(n_samples), int(n_frames))
    return np.unique(np.round(np.linspace(0, n_frames - 1, k)).astype(np.int64))


def median_background(frames: Sequence[np.ndarray] | np.ndarray, band_rows: int = 64
                      ) -> np.ndarray:
    """Per-pixel median of frames, computed band by band of rows.

    The median of ``n`` values is their ``n // 2``-th order statistic (the upper median
    for even ``n``), so every output pixel is a value some frame had there.

    Args:
        frames: (n, H, W, C) uint8 array or a sequence of n (H, W, C) frames.
        band_rows: Image rows per band (bounds the temporary memory to
            ``n * band_rows * W * C`` bytes).

    Returns:
        (H, W, C) background of the frames' dtype.
    """
    n = len(frames)
    if n == 0:
        raise ValueError("median_background needs at least one frame")
    first = np.asarray(frames[0])
    H = first.shape[0]
    out = np.empty_like(first)
    k = n // 2
    for y0 in range(0, H, max(int(band_rows), 1)):
        y1 = min(y0 + band_rows, H)
        band = np.stack([np.asarray(f)[y0:y1] for f in frames])
        out[y0:y1] = np.partition(band, k, axis=0)[k]
    return out


def video_background(video_path: str | Path, n_frames: int | None = None,
                     n_samples: int = 50, max_memory_mb: float = 256.0) -> np.ndarray:
    """The approximate-median background of a video.

    Decodes the video sequentially (skipped frames are only grabbed) and keeps the
    sampled frames' rows of one band at a time; if ``n_samples`` full frames do not fit in
    ``max_memory_mb`` the video is read once per band.

    Args:
        video_path: The video.
        n_frames: Its number of frames (e.g. ``len(frames)``); default: the container's.
        n_samples: Frames to take the median of (evenly spaced).
        max_memory_mb: Memory for the sampled pixels.

    Returns:
        (H, W, 3) uint8 background.

    Raises:
        OSError: The video cannot be read.
    """
    cap = cv2.VideoCapture(str(video_path))
    if not cap.isOpened():
        raise OSError(f"{video_path}: cannot open video")
    W = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
    H = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if n_frames is None:
        n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    idx = sample_indices(max(n_frames, 1), n_samples)
    per_row = max(len(idx), 1) * W * 3
    band = max(1, min(H, int(max_memory_mb * 2**20 // max(per_row, 1))))
    out: np.ndarray | None = None
    for y0 in range(0, max(H, 1), band):
        y1 = min(y0 + band, H)
        rows = _read_rows(video_path, idx, y0, y1)
        if not rows:
            raise OSError(f"{video_path}: no frame could be decoded")
        med = median_background(rows, band_rows=y1 - y0)
        if out is None:
            out = np.empty((H, rows[0].shape[1], rows[0].shape[2]), rows[0].dtype)
        out[y0:y1] = med
    assert out is not None
    return out


def _read_rows(video_path: str | Path, idx: np.ndarray, y0: int, y1: int
               ) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(video_path))
    wanted = set(idx.tolist())
    last = int(idx.max()) if len(idx) else -1
    rows: list[np.ndarray] = []
    try:
        for k in range(last + 1):
            if k in wanted:
                ok, frame = cap.read()
                if not ok:
                    break
                rows.append(frame[y0:y1].copy())
            elif not cap.grab():
                break
    finally:
        cap.release()
    return rows


class RunningMedianBackground:
    """A streaming per-pixel approximate median (for online masking).

    Each update moves every pixel of the estimate ``step`` grey levels towards the new
    frame (``b += step * sign(frame - b)``): the estimate drifts up while more than half
    of the recent frames are brighter and down while more than half are darker, so it
    settles at the running median. A change of ``L`` levels takes about ``L / step``
    frames to be absorbed; a person passing a pixel for fewer frames than that leaves
    at most a faint trace. Without ``init`` (best: a clean frame) the estimate starts
    from the first frame blurred with a box filter of ``init_blur_frac`` of the image
    width, so that nobody present at the start is recognisable in the background while
    it converges.

    Args:
        step: Grey levels per update (>= 1).
        init: Optional (H, W, 3) initial background.
        init_blur_frac: Blur kernel of the first-frame initialisation, as a fraction of
            the image width.
    """

    def __init__(self, step: int = 1, init: np.ndarray | None = None,
                 init_blur_frac: float = 0.1) -> None:
        if int(step) < 1:
            raise ValueError("step must be >= 1")
        self.step = int(step)
        self.init_blur_frac = float(init_blur_frac)
        self._b: np.ndarray | None = None if init is None else init.astype(np.int16)

    @property
    def background(self) -> np.ndarray | None:
        """The current estimate (uint8), or None before the first frame."""
        return None if self._b is None else self._b.astype(np.uint8)

    def update(self, frame_bgr: np.ndarray) -> np.ndarray:
        """Fold in one frame and return the current background (uint8)."""
        f = frame_bgr.astype(np.int16)
        if self._b is None:
            k = max(3, int(round(self.init_blur_frac * frame_bgr.shape[1])) | 1)
            self._b = cv2.blur(frame_bgr, (k, k)).astype(np.int16)
        else:
            self._b += self.step * np.sign(f - self._b).astype(np.int16)
            np.clip(self._b, 0, 255, out=self._b)
        return self._b.astype(np.uint8)
