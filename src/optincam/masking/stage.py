"""Stage 4 of ``optincam run``: the masker the configuration asks for, the background and
``masked.mp4`` (with ``background.png``), decoding the video at most once more.

:func:`write_masked_video` reuses the frames detection kept (``vision.video.FrameStore``);
:func:`make_masker` builds the silhouette masker where its model and runtime are
installed and falls back to boxes with a warning ``run.json`` records.
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from optincam.io.recording import Recording
from optincam.io.tables import Frames, Identities

if TYPE_CHECKING:
    from optincam.config import RunConfig
    from optincam.masking.masker import Masker
    from optincam.pipeline import Progress
    from optincam.vision.video import FrameStore

__all__ = ["clean_background", "make_masker", "write_image_atomic", "write_masked_video"]


def make_masker(config: RunConfig) -> Masker:
    """The compositor ``config.masking`` asks for (``auto`` with silhouettes unavailable:
    the box masker, with a warning that ``run.json`` records).

    Raises:
        ValueError: ``mode`` is ``silhouette`` and the segmenter cannot be built.
    """
    from optincam.masking import BoxMasker
    from optincam.masking.silhouette import (
        SilhouetteMasker,
        default_segmenter,
        segmenter_unavailable_reason,
    )

    m = config.masking
    box = BoxMasker(dilate_frac=m.dilate_frac, dilate_px=m.dilate_px)
    if m.mode == "box" or m.opt_out:
        return box
    why = segmenter_unavailable_reason(m.silhouette_model)
    if why is not None:
        if m.mode == "silhouette":
            raise ValueError(f"masking.mode silhouette: {why}")
        warnings.warn(f"silhouette masking unavailable ({why}): whole boxes are revealed",
                      stacklevel=2)
        return box
    return SilhouetteMasker(default_segmenter(m.silhouette_model), box=box)


def write_masked_video(recording: Recording, identities: Identities, out_path: Path,
                       config: RunConfig, store: FrameStore | None = None,
                       progress: Progress | None = None) -> dict:
    """Stage 4: ``masked.mp4`` (and ``background.png``), decoding the video at most once
    more.

    Frames kept by detection (``store``) are used as they are; otherwise the video is
    decoded into a new store first. All frames in memory: they are composited from
    memory; otherwise the video is decoded once more while compositing. The background
    (for the ``background`` style) is the user's image or the kept samples' median, and
    is written to ``background.png`` beside the video.

    Returns:
        :func:`optincam.masking.masker.write_masked`'s summary, ``background_s``,
        ``decode_s``, ``frames_in_memory`` and ``masking_mode``.
    """
    from optincam.masking.masker import RevealPlan, decoded_frames, write_masked
    from optincam.masking.styles import MaskStyle
    from optincam.vision.video import FrameStore, decode_into

    assert recording.video_path is not None
    m = config.masking
    masker = make_masker(config)
    style = MaskStyle(m.style)
    t0 = time.perf_counter()
    notes: dict = {}
    decoded_here = store is None or store.rows_seen == 0
    if decoded_here:
        store = FrameStore(len(recording.frames), m.background_frames)
        decode_into(store, recording.video_path, recording.frames)
    t_decode = time.perf_counter() - t0 if decoded_here else 0.0
    background = None
    if style.uses_background:
        if m.background_image is not None:
            from optincam.masking.background import load_background

            background = load_background(m.background_image)
        else:
            background, filled = clean_background(store, recording.frames, identities)
            notes["background_filled_share"] = round(filled, 4)
        write_image_atomic(out_path.parent / "background.png", background)
    t_bg = time.perf_counter() - t0
    images = store.frames if store.complete else \
        decoded_frames(recording.video_path, len(recording.frames))
    info = write_masked(images, recording.frames, out_path,
                        RevealPlan(identities, m.opt_out), masker, background, style,
                        None if progress is None else
                        (lambda done, total: progress("masking", done / max(total, 1))))
    # names within the run folder: the files are written into a staging folder first
    info.update(video=out_path.name, frames_csv=Path(info["frames_csv"]).name)
    info.update(background_s=t_bg, decode_s=t_decode, frames_in_memory=int(store.complete),
                masking_mode="silhouette" if hasattr(masker, "segmenter") else "box", **notes)
    return info


def clean_background(store: FrameStore, frames: Frames, identities: Identities
                     ) -> tuple[np.ndarray, float]:
    """The background from the kept samples' pixels no tracked person covers
    (:func:`optincam.masking.background.occupancy_median_background`; every identity
    row's box, revealed or not, is a person), and the share of its pixels that had too few
    free samples and were filled from their surroundings.
    """
    from optincam.masking.background import occupancy_median_background
    from optincam.masking.masker import RevealPlan

    rows = sorted(store.samples)
    if not rows:
        raise OSError("no video frame could be decoded")
    plan = RevealPlan(identities)
    boxes = [np.concatenate([shown, hidden]) for shown, _, hidden in
             (plan.rows(int(frames.frame[r])) for r in rows)]
    bg = occupancy_median_background([store.samples[r] for r in rows], boxes)
    return bg.image, float(bg.filled.mean())


def write_image_atomic(path: Path, image: np.ndarray) -> None:
    """Write an image (format by suffix) through a temporary file in the same folder."""
    import cv2

    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    if not cv2.imwrite(str(tmp), image):
        raise OSError(f"{path}: cannot write the image")
    tmp.replace(path)
