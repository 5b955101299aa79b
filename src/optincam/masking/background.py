"""Background images for the opt-in video (paper Sec. III-D).

Four sources:

- a clean frame without people, when the user has one (:func:`load_background`);
- the per-pixel median of up to ``n_samples`` evenly spaced frames of the recording
  (:func:`median_background`, :func:`video_background`): anyone who moves is gone from
  it; the median is taken band by band of image rows so memory stays bounded;
- the occupancy median (:func:`occupancy_median_background`): the per-pixel median of
  only the samples in which no detected person (box grown by a margin) covers the
  pixel. In a crowd, where the plain median keeps a smeared "ghost crowd" of the people
  who happened to stand at a pixel in half the samples, it keeps the floor; pixels that
  are free in too few samples (someone stood there the whole time) are inpainted from the
  free background around them and reported, never filled from the occupied samples;
- for online use, a running per-pixel median (:class:`RunningMedianBackground`) that is
  updated with each frame and never looks ahead; given the frame's person boxes it
  updates only the pixels outside them.

Caveat (privacy): a person who stands still at one place for more than half of the sampled
frames (or, online, long enough for the running median to converge) becomes part of a
plain median background. The occupancy median and the box-aware running median avoid
that as long as the detector finds the person (in all but a few of the samples: see
:data:`MIN_FREE_FRAC`); use a clean frame where even that cannot be relied on.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal, NamedTuple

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


MARGIN_FRAC: float = 0.05
"""Default growth of each person box edge, as a fraction of the box's width (left and
right edges) or height (top and bottom edges). Twice the size-proportional part of the
simulated detector's box-edge noise (``DetectionSimParams.person_box_noise``: std 1 px +
2.5 % of the size per edge), so an edge that the detector placed 2 sigma inside the person
still covers them."""

MARGIN_PX: float = 2.0
"""Default growth of each person box edge in pixels, on top of :data:`MARGIN_FRAC`: twice
the fixed part (1 px) of the simulated detector's box-edge noise; it also covers the
rounding of box edges to whole pixels."""

MIN_FREE_ABS: int = 3
"""Fewest free samples whose median :func:`occupancy_median_background` trusts: the
median of 3 values lies between the other two, so one bad free sample (a frame in which
the detector missed a person standing on the pixel) cannot become the background."""

MIN_FREE_FRAC: float = 0.15
"""Fewest free samples for a trusted median, as a fraction of the number of samples.
At a pixel that a person covers in every sample, every "free" sample is a frame in which
the detector missed them, and the median of those shows the person; the more free
samples are required, the more misses it takes to leak someone, and the more of the
crowd's area is inpainted instead. Measured on simulated 20-person crowds (60 s, 4
seeds, the simulated detector's person boxes), the share of the walking area more than
40 levels off the empty room is smallest near ``0.16 n``: with 30 samples 9.4 % at 5
free samples against 12.2 % at 3 and 10.9 % at 8; with 50 samples 7.4 % at 8 against
10.2 % at 5 and 9.9 % at 12; the wrong share among the trusted pixels falls steadily
(50 samples: 7.1 % at 3, 4.6 % at 5, 3.0 % at 8, 2.0 % at 12). With error-free boxes
(the simulator's truth) every free sample is clean and ``min_free=1`` is best (30
samples: 0.9 % against 7.6 % at the default 5; 50 samples: 0.4 % against 8.5 % at 8)."""

INPAINT_RADIUS_PX: int = 3
"""Neighbourhood radius of :func:`cv2.inpaint` (Telea) when filling the pixels without
enough free samples. Measured on simulated 20-person crowds (60 s, 30 samples, 4 seeds,
the default ``min_free``), the share of wrong pixels in the walking area for radii of
3, 5, 9 and 15 px: true boxes 7.6 / 7.4 / 7.2 / 7.0 %, detector boxes 9.4 / 9.3 / 8.9 /
8.2 % (Navier-Stokes within 0.6 points of these), while the time grows with the radius
(0.07 / 0.19 / 0.54 / 1.6 s for the ~38 % of the area to fill): 3 px, the fastest,
costs at most 1.2 points."""

FILL_GREY: int = 128
"""The value of every pixel when no pixel at all has enough free samples (nothing to
inpaint from): a flat mid grey, rather than any frame's content."""


class CleanBackground(NamedTuple):
    """What :func:`occupancy_median_background` returns.

    Attributes:
        image: (H, W, 3) uint8 BGR background.
        n_free: (H, W) int32: in how many of the ``n`` frames the pixel was outside every
            grown person box.
        filled: (H, W) bool: pixels with fewer than ``min_free`` free samples, whose
            value is not a median of free samples but the fallback's (inpainted from the
            free background around them). Report these: nothing clean was ever seen
            there.
        min_free: The number of free samples a pixel needed for its median to be used.
    """

    image: np.ndarray
    n_free: np.ndarray
    filled: np.ndarray
    min_free: int


def default_min_free(n: int) -> int:
    """The default ``min_free`` for ``n`` samples: ``max(MIN_FREE_ABS, ceil(MIN_FREE_FRAC
    * n))``, but at most ``n`` (so that with no boxes every pixel uses its median).

    For 50 samples it is 8; for 30 it is 5; for 10 it is 3; for one frame 1.
    """
    n = int(n)
    return max(1, min(n, max(MIN_FREE_ABS, int(np.ceil(MIN_FREE_FRAC * n - 1e-9)))))


def grow_boxes(boxes: np.ndarray | Sequence[Sequence[float]], image_size: tuple[int, int],
               margin_frac: float = MARGIN_FRAC, margin_px: float = MARGIN_PX
               ) -> np.ndarray:
    """Person boxes grown by a margin, as whole-pixel ranges clipped to the image.

    Each edge moves outwards by ``margin_frac`` times the box's width (left, right) or
    height (top, bottom) plus ``margin_px``; the covered pixels are every pixel the grown
    box touches (columns ``floor(x1) .. ceil(x2) - 1``). Rows with a NaN are dropped (no
    place to cover); infinite coordinates are clipped to the image; swapped corners are
    put in order; boxes entirely outside the image are dropped.

    Args:
        boxes: (M, 4) ``x1, y1, x2, y2`` in pixels (M may be 0).
        image_size: ``(width, height)``.
        margin_frac: Growth per edge as a fraction of the box size.
        margin_px: Growth per edge in pixels.

    Returns:
        (M', 4) int64 ``c0, r0, c1, r1``: the box covers ``[r0:r1, c0:c1]``, non-empty.
    """
    w, h = int(image_size[0]), int(image_size[1])
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    b = b[~np.isnan(b).any(axis=1)]
    if len(b) == 0:
        return np.zeros((0, 4), np.int64)
    x1, x2 = np.minimum(b[:, 0], b[:, 2]), np.maximum(b[:, 0], b[:, 2])
    y1, y2 = np.minimum(b[:, 1], b[:, 3]), np.maximum(b[:, 1], b[:, 3])
    lim = 4.0 * max(w, h)  # keeps inf - inf out of the margin arithmetic
    x1, x2, y1, y2 = (np.clip(v, -lim, lim) for v in (x1, x2, y1, y2))
    mx = margin_frac * (x2 - x1) + margin_px
    my = margin_frac * (y2 - y1) + margin_px
    c0 = np.clip(np.floor(x1 - mx), 0, w)
    c1 = np.clip(np.ceil(x2 + mx), 0, w)
    r0 = np.clip(np.floor(y1 - my), 0, h)
    r1 = np.clip(np.ceil(y2 + my), 0, h)
    out = np.stack([c0, r0, c1, r1], axis=1).astype(np.int64)
    return out[(out[:, 2] > out[:, 0]) & (out[:, 3] > out[:, 1])]


def occupancy_mask(boxes: np.ndarray | Sequence[Sequence[float]],
                   image_size: tuple[int, int], margin_frac: float = MARGIN_FRAC,
                   margin_px: float = MARGIN_PX) -> np.ndarray:
    """The pixels that the grown person boxes cover (see :func:`grow_boxes`).

    Args:
        boxes: (M, 4) ``x1, y1, x2, y2`` person boxes in pixels.
        image_size: ``(width, height)``.
        margin_frac: Growth per edge as a fraction of the box size.
        margin_px: Growth per edge in pixels.

    Returns:
        (H, W) bool, True where occupied.
    """
    w, h = int(image_size[0]), int(image_size[1])
    mask = np.zeros((h, w), bool)
    for c0, r0, c1, r1 in grow_boxes(boxes, image_size, margin_frac, margin_px):
        mask[r0:r1, c0:c1] = True
    return mask


def _kth_smallest(band: np.ndarray, k: np.ndarray) -> np.ndarray:
    """The ``k``-th smallest (0-based) of each pixel's samples, found bit by bit.

    The answer is the largest ``v`` with at most ``k`` samples below it; samples equal to
    255 never count as below any candidate, so 255 serves as the "occupied" sentinel.

    Args:
        band: (n, R, W, C) uint8 samples.
        k: (R, W, C) or broadcastable integer ranks.

    Returns:
        (R, W, C) uint8.
    """
    count_dtype = np.uint8 if len(band) < 256 else np.uint32
    k = np.asarray(k).astype(count_dtype)
    value = np.zeros(band.shape[1:], np.uint8)
    for bit in range(7, -1, -1):
        cand = value | np.uint8(1 << bit)
        below = (band < cand).sum(axis=0, dtype=count_dtype)
        np.copyto(value, cand, where=below <= k)
    return value


def occupancy_median_background(
        frames: Sequence[np.ndarray] | np.ndarray,
        boxes: Sequence[np.ndarray | Sequence[Sequence[float]] | None],
        margin_frac: float = MARGIN_FRAC, margin_px: float = MARGIN_PX,
        min_free: int | None = None, fallback: Literal["inpaint", "median"] = "inpaint",
        band_rows: int = 64) -> CleanBackground:
    """Per-pixel median of the samples in which no detected person covers the pixel.

    Each frame's person boxes are grown by a margin (:func:`grow_boxes`); a pixel's sample
    in that frame is *free* if no grown box covers it. The background is, per pixel and
    channel, the upper median (the ``f // 2``-th order statistic, 0-based, of its ``f``
    free samples, as :func:`median_background` takes the ``n // 2``-th), so it is a value
    that some frame had there while nobody was detected on it. Computed band by band of
    rows in uint8 with eight vectorised passes of comparisons per band; the temporary
    memory is about ``2.4 * n * band_rows * W * 3`` bytes (the band, its comparison with
    a candidate value, the occupancy).

    Pixels with fewer than ``min_free`` free samples (someone stood there in nearly all
    samples) are *filled* by the fallback and reported in ``filled``:

    - ``"inpaint"`` (default): :func:`cv2.inpaint` (Telea, radius
      :data:`INPAINT_RADIUS_PX`) from the trusted pixels around them. Fails closed: the
      occupied samples are never used, so a person who stood still is not in the
      background; the hole is smeared floor instead. If no pixel at all is trusted the
      image is a flat :data:`FILL_GREY`.
    - ``"median"``: the plain median of all ``n`` samples there. Keeps texture but shows
      whoever stood still for more than half of the samples (fails open); only for
      comparison and for scenes known to have no one standing still.

    Measured on simulated 20-person crowds (60 s, 30 samples, 4 seeds; the walking area
    is every pixel a person covers in some sample, about half the image), the share of
    the walking area more than 40 levels off the empty room: plain median 33-41 %;
    occupancy median with the simulated detector's person boxes 8.4-11.2 % (with the
    ``"median"`` fallback 23-29 %); with the true boxes 5.8-9.4 %, all of it in the
    inpainted 34-41 % of the area (every trusted pixel is exactly the empty room; with
    the ``"median"`` fallback 27-33 %). Hence inpainting as the default.

    Speed, one core, 50 frames of 960 x 540 with a 20-person crowd and its true boxes:
    0.24 s (of which 0.08 s inpainting the 23 % of the image without 8 free samples);
    0.18 s without boxes, against 1.0 s for :func:`median_background`'s partition.

    Args:
        frames: (n, H, W, 3) uint8 array or a sequence of n (H, W, 3) uint8 frames.
        boxes: Length-n sequence: frame i's person boxes, (M_i, 4) float ``x1, y1, x2,
            y2`` in pixels (M_i may be 0; None means none). NaN rows are ignored; boxes
            may reach outside the image.
        margin_frac: Growth of each box edge as a fraction of the box size
            (default :data:`MARGIN_FRAC`).
        margin_px: Growth of each box edge in pixels (default :data:`MARGIN_PX`).
        min_free: Fewest free samples for a pixel's median to be used (>= 1; default
            :func:`default_min_free` of n).
        fallback: ``"inpaint"`` or ``"median"``, see above.
        band_rows: Image rows per band.

    Returns:
        The background, the per-pixel count of free samples, the filled pixels and the
        ``min_free`` used (:class:`CleanBackground`).

    Raises:
        ValueError: No frames, ``len(boxes) != n``, frames that are not (H, W, 3) uint8 of
            one shape, ``min_free < 1`` or an unknown fallback.
    """
    n = len(frames)
    if n == 0:
        raise ValueError("occupancy_median_background needs at least one frame")
    if len(boxes) != n:
        raise ValueError(f"{n} frames but {len(boxes)} box lists")
    if fallback not in ("inpaint", "median"):
        raise ValueError(f"unknown fallback {fallback!r}")
    first = np.asarray(frames[0])
    if first.ndim != 3 or first.shape[2] != 3 or first.dtype != np.uint8:
        raise ValueError(f"frames must be (H, W, 3) uint8, got {first.shape} {first.dtype}")
    if not isinstance(frames, np.ndarray) and any(np.shape(f) != first.shape
                                                  for f in frames):
        raise ValueError("frames differ in shape")
    H, W = first.shape[:2]
    min_free = default_min_free(n) if min_free is None else int(min_free)
    if min_free < 1:
        raise ValueError(f"min_free must be >= 1, got {min_free}")
    grown = [grow_boxes(np.zeros((0, 4)) if b is None else b, (W, H), margin_frac,
                        margin_px) for b in boxes]
    image = np.empty((H, W, 3), np.uint8)
    n_free = np.empty((H, W), np.int32)
    step = max(int(band_rows), 1)
    for y0 in range(0, H, step):
        y1 = min(y0 + step, H)
        band = np.stack([np.asarray(f)[y0:y1] for f in frames])
        # Whole-rectangle slices only: filling the boxes is a few memsets per box.
        occ = np.zeros(band.shape[:3], bool)
        rects = [(i, max(r0, y0) - y0, min(r1, y1) - y0, c0, c1)
                 for i, g in enumerate(grown)
                 for c0, r0, c1, r1 in g[(g[:, 1] < y1) & (g[:, 3] > y0)].tolist()]
        for i, r0, r1, c0, c1 in rects:
            occ[i, r0:r1, c0:c1] = True
        free = n - occ.sum(axis=0, dtype=np.int32)
        n_free[y0:y1] = free
        low = free < min_free
        if fallback == "median" and low.any():
            plain = _kth_smallest(band, np.full((1, 1, 1), n // 2))
        for i, r0, r1, c0, c1 in rects:
            band[i, r0:r1, c0:c1] = 255  # the sentinel: never below a candidate
        image[y0:y1] = _kth_smallest(band, (free // 2)[..., None])
        if fallback == "median" and low.any():
            image[y0:y1][low] = plain[low]
    filled = n_free < min_free
    if fallback == "inpaint" and filled.any():
        if filled.all():
            image[:] = FILL_GREY
        else:
            image = cv2.inpaint(image, filled.astype(np.uint8), INPAINT_RADIUS_PX,
                                cv2.INPAINT_TELEA)
    return CleanBackground(image, n_free, filled, min_free)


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

    Given the frame's person boxes (:meth:`update`'s ``boxes``), only the pixels outside
    every box grown by the margin (:func:`grow_boxes`) move, so that someone who stands
    still is not absorbed while the detector sees them (the streaming counterpart of
    :func:`occupancy_median_background`); in the first frame, the covered pixels are
    inpainted from the rest before the blur. :attr:`n_free` counts per pixel the
    updates in which it was free; where it is 0 the estimate holds only the
    initialisation.

    Args:
        step: Grey levels per update (>= 1).
        init: Optional (H, W, 3) initial background.
        init_blur_frac: Blur kernel of the first-frame initialisation, as a fraction of
            the image width.
        margin_frac: Growth of each person box edge as a fraction of its size (default
            :data:`MARGIN_FRAC`).
        margin_px: Growth of each person box edge in pixels (default :data:`MARGIN_PX`).
        warm_step: Grey levels per update while a pixel has been free fewer than
            ``warm_updates`` times (None: ``step``): the initialisation gives way fast,
            and later the slow ``step`` keeps a person the detector misses for a while
            from being absorbed.
        warm_updates: See ``warm_step`` (0: no warm-up).
    """

    def __init__(self, step: int = 1, init: np.ndarray | None = None,
                 init_blur_frac: float = 0.1, margin_frac: float = MARGIN_FRAC,
                 margin_px: float = MARGIN_PX, warm_step: int | None = None,
                 warm_updates: int = 0) -> None:
        if int(step) < 1:
            raise ValueError("step must be >= 1")
        self.step = int(step)
        self.warm_step = self.step if warm_step is None else int(warm_step)
        self.warm_updates = int(warm_updates)
        if self.warm_step < 1 or self.warm_updates < 0:
            raise ValueError("warm_step must be >= 1 and warm_updates >= 0")
        self.init_blur_frac = float(init_blur_frac)
        self.margin_frac = float(margin_frac)
        self.margin_px = float(margin_px)
        self._b: np.ndarray | None = None if init is None else \
            np.array(init, dtype=np.uint8, copy=True)  # updated in place: never the caller's
        self._n_free: np.ndarray | None = None

    @property
    def background(self) -> np.ndarray | None:
        """The current estimate (uint8), or None before the first frame."""
        return None if self._b is None else self._b.copy()

    @property
    def n_free(self) -> np.ndarray | None:
        """(H, W) int32: in how many updates each pixel was outside every grown box (all
        updates without boxes count as free), or None before the first frame."""
        return None if self._n_free is None else self._n_free.copy()

    def update(self, frame_bgr: np.ndarray,
               boxes: np.ndarray | Sequence[Sequence[float]] | None = None) -> np.ndarray:
        """Fold in one frame and return the current background (uint8).

        Args:
            frame_bgr: (H, W, 3) uint8 frame.
            boxes: Optional (M, 4) ``x1, y1, x2, y2`` person boxes of this frame (NaN
                rows ignored); the pixels they cover (grown by the margin) keep their
                estimate. None: every pixel is updated.

        Returns:
            (H, W, 3) uint8 background.
        """
        h, w = frame_bgr.shape[:2]
        occ = None if boxes is None else occupancy_mask(boxes, (w, h), self.margin_frac,
                                                        self.margin_px)
        if self._n_free is None:
            self._n_free = np.zeros((h, w), np.int32)
        warm = self._n_free < self.warm_updates if self.warm_updates else None
        self._n_free += 1 if occ is None else ~occ
        if self._b is None:
            first = frame_bgr
            if occ is not None and occ.all():
                first = np.full_like(frame_bgr, FILL_GREY)
            elif occ is not None and occ.any():
                first = cv2.inpaint(frame_bgr, occ.astype(np.uint8), INPAINT_RADIUS_PX,
                                    cv2.INPAINT_TELEA)
            k = max(3, int(round(self.init_blur_frac * w)) | 1)
            self._b = cv2.blur(first, (k, k))
        else:
            # b += step * sign(frame - b) on the free pixels, saturating at 0 and 255:
            # OpenCV's saturating uint8 arithmetic, a few passes over the image
            free = np.ones((h, w), bool) if occ is None else ~occ
            gt = cv2.compare(frame_bgr, self._b, cv2.CMP_GT)
            lt = cv2.compare(frame_bgr, self._b, cv2.CMP_LT)
            parts = [(free, self.step)] if warm is None or not warm.any() else \
                [(free & ~warm, self.step), (free & warm, self.warm_step)]
            for where, step in parts:
                k = (float(min(step, 255)),) * 4  # a scalar per channel
                m = where.view(np.uint8)
                cv2.add(self._b, cv2.min(gt, k), dst=self._b, mask=m)
                cv2.subtract(self._b, cv2.min(lt, k), dst=self._b, mask=m)
        return self._b.copy()
