"""Leaks in pixels: which people the opt-in video shows, pixel by pixel.

The truth is a recording's ``person_ids/`` folder (the simulator writes it beside
``video.mp4``; an optional extension of the recording folder, evaluation only):

- ``person_ids/{i:06d}.png``: one lossless single-channel 16-bit PNG per video frame
  ``i`` (the row of ``frames.csv``), the video's size; each pixel holds the value of the
  person drawn there (the nearest one where several overlap), 0 for nobody.
- ``person_ids/index.csv``: ``value,person_id``, mapping the values 1..65535 to the
  ``person_id`` of ``gt.csv``.

A writer builds the folder under another name and renames it into place when it is
complete, so a folder named ``person_ids`` holds every frame and its index.

:func:`pixel_leaks` compares a run's ``masked.mp4`` with the recording's video frame by
frame. A pixel of person P is *informative* where the original frame differs from the
background the run used (``background.png`` in the run folder; without one every pixel of
P is) by more than :data:`INFORMATIVE_MIN_DIFF`, and *shown* where the masked frame
equals the original within :data:`SHOWN_MAX_DIFF` (both the largest absolute difference
over the three channels).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from optincam.geometry.boxes import box_iou
from optincam.io.csvio import Column, read_csv_columns
from optincam.io.errors import InputFileError
from optincam.io.recording import find_video
from optincam.io.tables import Frames, GroundTruth, Identities

__all__ = ["INFORMATIVE_MIN_DIFF", "LEAK_FRAME_SHARE", "MIN_INFORMATIVE_PX",
           "PERSON_IDS_DIR", "PERSON_IDS_INDEX", "SHOWN_MAX_DIFF", "PersonIds",
           "person_ids_png", "pixel_leaks", "read_person_ids"]

#: The folder of a recording that holds the person-id images (this module's docstring).
PERSON_IDS_DIR = "person_ids"
#: Its value -> person_id table.
PERSON_IDS_INDEX = "index.csv"

#: A masked pixel equal to the original within this (the largest absolute difference over
#: the channels, in 8-bit levels) is *shown*. ``masked.mp4`` re-encodes decoded frames with
#: OpenCV's ``mp4v``: re-encoding the decoded videos of three simulated scenes (seeds 0-2,
#: 12 people, 10 s, 960 x 540, 32.8 M person pixels) errs by at most 8 levels at the 99th
#: percentile of the people's pixels, 13 at the 99.9th (this value), 19 at the 99.99th.
#: On a box composite like a run's (carriers' boxes over the median background), 98.9 %
#: of the informative pixels copied from the original count as shown: more than 4 px
#: inside a box the error is 16 at the 99.9th percentile, within 4 px of a box's border
#: the sharp border rings (71), so a revealed region's outermost pixels may be missed.
#: Reproduce: ``python benchmarks/pixel_thresholds.py`` (``reencode_person_p999``,
#: ``shown_recall``).
SHOWN_MAX_DIFF = 13
#: A person's pixel differing from the run's background by more than this is
#: *informative*: twice :data:`SHOWN_MAX_DIFF`, so that where the run showed the
#: background, the masked pixel (the background plus a re-encoding error of at most
#: :data:`SHOWN_MAX_DIFF`, 99.9 % of the time) still differs from the original by more
#: than :data:`SHOWN_MAX_DIFF` and is not called shown. Measured on the same composite:
#: 0.024 % of the hidden informative pixels count as shown, and 85 % of the people's
#: pixels are informative against the median background (``hidden_false_shown``,
#: ``informative_share``).
INFORMATIVE_MIN_DIFF = 2 * SHOWN_MAX_DIFF
#: A bystander's frame counts towards ``people_leaked`` only with at least this many
#: informative pixels: a judgement, not a measurement. 50 pixels is under half the face
#: (the skin half of the head's ellipse, about 110 pixels) of the farthest simulated
#: person (head boxes from 15 x 19 pixels at 960 x 540), so slivers smaller than that
#: (an elbow past a carrier's box) do not make a leak; they still count in the shares.
MIN_INFORMATIVE_PX = 50
#: A bystander is leaked in a frame where more than this share of their informative
#: pixels is shown (the issue's 5 %).
LEAK_FRAME_SHARE = 0.05

_PNG_NAME = re.compile(r"^(\d{6,})\.png$")


def person_ids_png(i: int) -> str:
    """The file name of frame ``i``'s person-id image (``000042.png``)."""
    return f"{int(i):06d}.png"


@dataclass
class PersonIds:
    """A recording's ``person_ids/`` folder, read lazily and checked frame by frame.

    Attributes:
        folder: The folder.
        value: (K,) int64 pixel values of the people, increasing.
        person_id: (K,) their ``gt.csv`` ids (str).
        n_frames: Number of images (frames ``0 .. n_frames - 1``).
        image_size: ``(width, height)`` every image must have, or None for the first
            image's.
    """

    folder: Path
    value: np.ndarray
    person_id: np.ndarray
    n_frames: int
    image_size: tuple[int, int] | None = None

    def image(self, i: int) -> np.ndarray:
        """Frame ``i``'s ids.

        Returns:
            (H, W) uint16 pixel values (0: nobody).

        Raises:
            InputFileError: The file is missing or unreadable, not single-channel 16-bit,
                of the wrong size, or holds a value not in ``index.csv``.
        """
        path = self.folder / person_ids_png(i)
        if not 0 <= i < self.n_frames or not path.is_file():
            raise InputFileError(path, "person-id image not found")
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputFileError(path, "not a readable image")
        if img.ndim != 2 or img.dtype != np.uint16:
            raise InputFileError(path, f"expected a single-channel 16-bit image, got shape "
                                       f"{img.shape} of {img.dtype}")
        size = (img.shape[1], img.shape[0])
        self.image_size = self.image_size or size
        if size != tuple(self.image_size):
            raise InputFileError(path, f"image is {size[0]} x {size[1]}, expected "
                                       f"{self.image_size[0]} x {self.image_size[1]}")
        found = np.flatnonzero(np.bincount(img.ravel()))
        bad = found[(found > 0) & ~np.isin(found, self.value)]
        if len(bad):
            raise InputFileError(path, f"pixel value {bad[0]} is not in {PERSON_IDS_INDEX}")
        return img

    def __iter__(self) -> Iterator[np.ndarray]:
        """The (H, W) uint16 images of frames 0, 1, ... in order."""
        for i in range(self.n_frames):
            yield self.image(i)


def read_person_ids(folder: str | Path, image_size: tuple[int, int] | None = None,
                    n_frames: int | None = None) -> PersonIds:
    """Open a ``person_ids/`` folder (format: this module's docstring).

    Args:
        folder: The folder.
        image_size: ``(width, height)`` of the video, or None to take the first image's.
        n_frames: The number of video frames (rows of ``frames.csv``) the folder must
            hold, or None.

    Returns:
        The folder's index; images are read and checked by :meth:`PersonIds.image`.

    Raises:
        InputFileError: No folder, no or a bad ``index.csv`` (a value outside 1..65535,
            a repeated value or person), a gap in the images or the wrong number of them.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(folder, "person-id folder not found")
    tab = read_csv_columns(folder / PERSON_IDS_INDEX, (Column("value", "int"),
                           Column("person_id", "str")), what="person-id index")
    value, person = tab.columns["value"], tab.columns["person_id"]
    for row, v in enumerate(value.tolist()):
        if not 1 <= v <= 65535:
            raise tab.error(row, f"value {v} outside 1..65535")
        for name, col in (("value", value), ("person_id", person)):
            if col[row] in col[:row]:
                raise tab.error(row, f"{name} {col[row]} repeated")
    numbers = sorted(int(m.group(1)) for p in folder.iterdir()
                     if (m := _PNG_NAME.match(p.name)))
    gap = next((i for i, k in enumerate(numbers) if i != k), None)
    if gap is not None:
        raise InputFileError(folder / person_ids_png(gap), "person-id image not found "
                             f"(the folder holds {len(numbers)} images up to "
                             f"{person_ids_png(numbers[-1])})")
    if n_frames is not None and len(numbers) != n_frames:
        raise InputFileError(folder, f"holds {len(numbers)} person-id images, the video "
                                     f"has {n_frames} frames")
    order = np.argsort(value)
    return PersonIds(folder=folder, value=value[order], person_id=person[order],
                     n_frames=len(numbers), image_size=image_size)


def _maxdiff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) largest absolute difference over the channels of two (H, W, 3) uint8 images."""
    c = cv2.split(cv2.absdiff(a, b))
    return cv2.max(cv2.max(c[0], c[1]), c[2])


def _share(num: np.ndarray, den: np.ndarray) -> float:
    n, d = float(np.sum(num)), float(np.sum(den))
    return n / d if d > 0 else float("nan")


def _revealed(gt: GroundTruth, identities: Identities, frames: np.ndarray, pid: np.ndarray,
              iou_threshold: float) -> np.ndarray:
    """(F, K) bool: person ``pid[k]``'s ``gt.csv`` box in frame ``frames[f]`` overlaps a
    revealed identity box by at least ``iou_threshold``."""
    out = np.zeros((len(frames), len(pid)), bool)
    col = {p: k for k, p in enumerate(pid.tolist())}
    rev = identities.revealed
    for j, f in enumerate(frames.tolist()):
        g = np.flatnonzero(gt.frame == f)
        boxes = identities.xyxy[rev & (identities.frame == f)]
        if len(g) and len(boxes):
            hit = (box_iou(gt.xyxy[g], boxes) >= iou_threshold).any(axis=1)
            for p, h in zip(gt.person_id[g].tolist(), hit.tolist(), strict=True):
                if p in col:
                    out[j, col[p]] |= h
    return out


def _frame_pairs(video: Path, masked: Path, rows: list[int]
                 ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(original, masked) (H, W, 3) frames: masked frame ``j`` with original row ``rows[j]``
    (increasing)."""
    caps = cv2.VideoCapture(str(video)), cv2.VideoCapture(str(masked))
    try:
        for cap, path in zip(caps, (video, masked), strict=True):
            if not cap.isOpened():
                raise InputFileError(path, "cannot open video")
        at = -1
        for j, r in enumerate(rows):
            while at < r:
                ok, orig = caps[0].read()
                at += 1
                if not ok:
                    raise InputFileError(video, f"video ends before frame row {r}")
            ok, out = caps[1].read()
            if not ok:
                raise InputFileError(masked, f"video ends after {j} frames, "
                                             f"masked_frames.csv lists {len(rows)}")
            yield orig, out
    finally:
        for cap in caps:
            cap.release()


def pixel_leaks(run_dir: str | Path, recording_dir: str | Path, *,
                shown_max_diff: float = SHOWN_MAX_DIFF,
                informative_min_diff: float = INFORMATIVE_MIN_DIFF,
                min_informative_px: int = MIN_INFORMATIVE_PX,
                leak_frame_share: float = LEAK_FRAME_SHARE,
                iou_threshold: float = 0.5) -> dict:
    """How much of whom the opt-in video shows, pixel by pixel.

    Frame ``j`` of ``masked.mp4`` is row ``j`` of ``masked_frames.csv``, whose ``frame``
    names a row of the recording's ``frames.csv`` (a video frame and its id image). Per
    frame and person it counts the informative pixels and, of those, the shown ones (the
    module's docstring). Bystanders are the people whose ``gt.csv`` rows have an empty
    ``tag_id`` (and anyone in ``index.csv`` without rows: privacy fails closed). A
    person's box is *revealed* in a frame where a revealed ``identities.csv`` row
    (non-empty ``tag_id``) overlaps their ``gt.csv`` box by at least ``iou_threshold``.
    Without ``background.png`` in the run every person pixel is informative, and hidden
    pixels the background happens to match count as shown: the figures are upper bounds.

    Args:
        run_dir: The run: ``masked.mp4``, ``masked_frames.csv``, ``identities.csv``,
            optionally ``background.png``.
        recording_dir: The recording: ``frames.csv``, ``video.*``, ``gt.csv``,
            ``person_ids/``.
        shown_max_diff: :data:`SHOWN_MAX_DIFF`.
        informative_min_diff: :data:`INFORMATIVE_MIN_DIFF`.
        min_informative_px: :data:`MIN_INFORMATIVE_PX`.
        leak_frame_share: :data:`LEAK_FRAME_SHARE`.
        iou_threshold: Least IoU of a revealed row with a person's box to reveal it.

    Returns:
        A JSON-ready dict: ``leak_pixel_share`` (the bystanders' shown informative pixels
        over their informative pixels, pooled; NaN without any),
        ``leak_pixel_share_per_person`` (per bystander with informative pixels),
        ``carrier_pixel_share`` (the same over the carriers' frames where their box is
        revealed; ``carrier_frames_revealed`` counts them), ``people_leaked``
        (bystanders with a frame where more than ``leak_frame_share`` of at least
        ``min_informative_px`` informative pixels is shown), those frames
        (``leaked_frames``) by cause: ``by_matcher`` (the bystander's own box is
        revealed: a misidentification) and ``by_masking`` (the rest: seen through a
        revealed region), with ``people_leaked_by_matcher`` / ``_by_masking``;
        ``frames_evaluated``, ``background`` (``background.png`` used) and the
        thresholds.

    Raises:
        InputFileError: A missing or malformed file, frames that do not match.
    """
    run_dir, rec = Path(run_dir), Path(recording_dir)
    frames = Frames.from_csv(rec / "frames.csv")
    gt = GroundTruth.from_csv(rec / "gt.csv")
    video = find_video(rec)
    if video is None:
        raise InputFileError(rec, "recording has no video.* file")
    mf = Frames.from_csv(run_dir / "masked_frames.csv")
    identities = Identities.from_csv(run_dir / "identities.csv")
    bg_path = run_dir / "background.png"
    bg = cv2.imread(str(bg_path), cv2.IMREAD_COLOR) if bg_path.is_file() else None
    if bg_path.is_file() and bg is None:
        raise InputFileError(bg_path, "not a readable image")
    ids = read_person_ids(rec / PERSON_IDS_DIR, n_frames=len(frames))
    row_of = {int(f): r for r, f in enumerate(frames.frame.tolist())}
    rows = [row_of.get(int(f), -1) for f in mf.frame.tolist()]
    if -1 in rows:
        raise InputFileError(run_dir / "masked_frames.csv", f"frame "
                             f"{mf.frame[rows.index(-1)]} is not in {rec / 'frames.csv'}")
    if (np.diff(rows) <= 0).any():
        raise InputFileError(run_dir / "masked_frames.csv", "frames not in video order")

    pid = ids.person_id.astype(str)
    by = ~np.isin(pid, gt.person_id[gt.tag_id != ""])  # (K,) bystanders
    n, k = len(rows), len(pid)
    inf = np.zeros((n, k), np.int64)  # informative pixels per masked frame and person
    shown = np.zeros((n, k), np.int64)  # of those, shown
    top = int(ids.value.max()) + 1 if k else 1
    for j, (orig, masked) in enumerate(_frame_pairs(video, run_dir / "masked.mp4", rows)):
        id_img = ids.image(rows[j])
        for what, img in (("masked.mp4", masked), ("background.png", bg)):
            if img is not None and img.shape != (*id_img.shape, 3):
                raise InputFileError(run_dir / what, f"{img.shape[1]} x {img.shape[0]}, "
                                     f"the person-id images {id_img.shape[1]} x "
                                     f"{id_img.shape[0]}")
        is_shown = _maxdiff(masked, orig) <= shown_max_diff
        if bg is None:
            v_inf, v_shown = id_img.ravel(), id_img[is_shown]
        else:
            is_inf = _maxdiff(orig, bg) > informative_min_diff
            v_inf, v_shown = id_img[is_inf], id_img[is_inf & is_shown]
        inf[j] = np.bincount(v_inf, minlength=top)[ids.value]
        shown[j] = np.bincount(v_shown, minlength=top)[ids.value]

    revealed = _revealed(gt, identities, frames.frame[rows], pid, iou_threshold)
    leaked = by & (inf >= min_informative_px) & (shown > leak_frame_share * inf)
    by_matcher, by_masking = leaked & revealed, leaked & ~revealed
    carrier_rev = ~by & revealed
    return {
        "leak_pixel_share": _share(shown[:, by], inf[:, by]),
        "leak_pixel_share_per_person": {
            p: float(shown[:, c].sum() / inf[:, c].sum())
            for c, p in enumerate(pid.tolist()) if by[c] and inf[:, c].sum() > 0},
        "carrier_pixel_share": _share(shown[carrier_rev], inf[carrier_rev]),
        "carrier_frames_revealed": int(carrier_rev.sum()),
        "people_leaked": pid[leaked.any(axis=0)].tolist(),
        "leaked_frames": int(leaked.sum()),
        "by_matcher": int(by_matcher.sum()),
        "by_masking": int(by_masking.sum()),
        "people_leaked_by_matcher": pid[by_matcher.any(axis=0)].tolist(),
        "people_leaked_by_masking": pid[by_masking.any(axis=0)].tolist(),
        "frames_evaluated": n,
        "background": bg is not None,
        "thresholds": {"shown_max_diff": shown_max_diff,
                       "informative_min_diff": informative_min_diff,
                       "min_informative_px": min_informative_px,
                       "leak_frame_share": leak_frame_share, "iou_threshold": iou_threshold},
    }
