"""The opt-in video: every pixel comes from the background except the revealed people.

A :class:`Masker` composites one frame; :class:`BoxMasker` (the paper's box overlay) copies
the dilated boxes of the revealed identities from the frame onto a copy of the background.
:func:`render_masked` does it for a whole video and writes ``masked.mp4`` plus a sidecar
``masked_frames.csv`` (``frame,t_s`` of every frame written). The raw frame is never
written: each output frame is built from the background and the revealed regions only.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from optincam.io.tables import Frames, Identities
from optincam.masking.background import load_background, video_background
from optincam.masking.styles import DEFAULT_STYLE, MaskStyle, hidden_image


class Masker(Protocol):
    """Composites one opt-in frame."""

    def composite(self, frame_bgr: np.ndarray, background_bgr: np.ndarray,
                  revealed_boxes: np.ndarray, hidden_boxes: np.ndarray | None = None,
                  revealed_ids: np.ndarray | None = None) -> np.ndarray:
        """The opt-in frame.

        Args:
            frame_bgr: (H, W, 3) the camera frame.
            background_bgr: (H, W, 3) the background.
            revealed_boxes: (M, 4) ``x1, y1, x2, y2`` boxes of the revealed people.
            hidden_boxes: (K, 4) boxes of the people who stay masked, or None; a masker
                may use them to keep those people hidden where they overlap a revealed box.
            revealed_ids: (M,) track ids of the revealed boxes, or None (a stateful masker
                may follow people across frames with them).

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
                  revealed_boxes: np.ndarray, hidden_boxes: np.ndarray | None = None,
                  revealed_ids: np.ndarray | None = None) -> np.ndarray:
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


#: An opt-out run hides every row whose carrier posterior (``identities.csv``'s
#: ``confidence``, the likeliest tag's) reaches this, revealed or not: the mirror of the
#: matcher's reveal threshold (``IdentifyConfig.reveal_posterior`` = 0.99 shows a row only
#: when the wrong person is shown with at most 1 % probability; hiding from 1 % shows a
#: tagged person with at most 1 % probability).
OPT_OUT_HIDE_POSTERIOR = 0.01


@dataclass(frozen=True)
class RevealPlan:
    """Who is shown in each frame, opt-in (the paper) or opt-out.

    Opt-in shows the rows with a tag and hides everyone else (and every pixel no revealed
    person covers). Opt-out shows the frame and hides the tagged: every row whose
    ``confidence`` is at least ``hide_posterior`` or that has a tag, inside its dilated
    box (boxes, not silhouettes: a tagged person's privacy fails closed too).

    Attributes:
        identities: The matching result.
        opt_out: Mask the tagged and show everyone else.
        hide_posterior: Opt-out's threshold (see :data:`OPT_OUT_HIDE_POSTERIOR`).
        shown: (N,) bool, set from the others: which identity rows the output shows, in
            the identities' order.
    """

    identities: Identities
    opt_out: bool = False
    hide_posterior: float = OPT_OUT_HIDE_POSTERIOR

    def __post_init__(self) -> None:
        ids = self.identities
        shown = ids.revealed
        if self.opt_out:
            conf = np.nan_to_num(ids.confidence, nan=1.0)
            shown = ~(ids.revealed | (conf >= self.hide_posterior))
        object.__setattr__(self, "shown", shown)
        order = np.argsort(ids.frame, kind="stable")
        object.__setattr__(self, "_frame", ids.frame[order])
        object.__setattr__(self, "_shown", shown[order])
        object.__setattr__(self, "_xyxy", ids.xyxy[order])
        object.__setattr__(self, "_track", ids.track_id[order])

    def rows(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(shown (M, 4), shown track ids (M,), hidden (K, 4))`` boxes of a frame."""
        a = np.searchsorted(self._frame, frame, side="left")
        b = np.searchsorted(self._frame, frame, side="right")
        s = self._shown[a:b]
        xy, tr = self._xyxy[a:b], self._track[a:b]
        return xy[s], tr[s], xy[~s]

    def compose(self, frame_bgr: np.ndarray, hidden_bgr: np.ndarray, masker: Masker,
                frame: int) -> tuple[np.ndarray, int]:
        """The output frame and the number of people shown by their box or silhouette.

        Args:
            frame_bgr: (H, W, 3) the camera frame.
            hidden_bgr: (H, W, 3) what hidden pixels show (background or a style's image).
            masker: The opt-in compositor (opt-out uses its box dilation, if it has one).
            frame: The frame index.
        """
        shown, tracks, hidden = self.rows(frame)
        if not self.opt_out:
            return masker.composite(frame_bgr, hidden_bgr, shown, hidden,
                                    revealed_ids=tracks), len(shown)
        box = getattr(masker, "box", masker)
        box = box if isinstance(box, BoxMasker) else BoxMasker()
        out = frame_bgr.copy()
        m = box.mask(hidden, frame_bgr.shape)
        out[m] = hidden_bgr[m]
        return out, len(shown)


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


def decoded_frames(video_path: str | Path, n: int | None = None) -> Iterator[np.ndarray]:
    """The first ``n`` frames of a video (None: all), decoded in order (fewer if it ends
    first).

    Raises:
        OSError: The video cannot be opened.
    """
    cap = cv2.VideoCapture(str(video_path))
    if not cap.isOpened():
        raise OSError(f"{video_path}: cannot open video")
    try:
        k = 0
        while n is None or k < n:
            ok, frame = cap.read()
            if not ok:
                return
            yield frame
            k += 1
    finally:
        cap.release()


_END = object()


def write_masked(images: Iterable[np.ndarray], frames: Frames, out_path: str | Path,
                 plan: RevealPlan, masker: Masker,
                 background: np.ndarray | _Background | None,
                 style: MaskStyle = DEFAULT_STYLE,
                 progress: Callable[[int, int], Any] | None = None,
                 queue_depth: int = 8) -> dict:
    """Composite and encode the opt-in video (encoding in a writer thread).

    Image ``i`` is the frame of row ``i`` of ``frames``. ``masked_frames.csv`` (``frame,
    t_s`` of every frame written) goes beside ``out_path``.

    Args:
        images: The decoded frames, in order.
        frames: Their times (``frames.csv``).
        out_path: ``masked.mp4`` (``mp4v`` at the frames' median rate).
        plan: Who is shown.
        masker: The compositor (reset first when it has ``reset``).
        background: An image, an object with ``update(frame) -> background`` (causal,
            updated with every frame before it is composited), or None where the style
            needs none.
        style: What hidden pixels show.
        progress: Called as ``progress(frames_done, frames_total)``.
        queue_depth: Frames queued for the writer thread.

    Returns:
        ``frames_written``, ``frames_expected``, ``revealed_boxes``, ``render_s``,
        ``fps``, ``video``, ``frames_csv`` and, for a silhouette masker,
        ``segment_s``, ``boxes_segmented``, ``silhouettes_carried``.

    Raises:
        OSError: The video cannot be written.
        ValueError: A background of the wrong size.
    """
    out_path = Path(out_path)
    n_total = len(frames)
    fps = frames.fps if n_total >= 2 else 10.0
    if not (math.isfinite(fps) and fps > 0):
        fps = 10.0
    if hasattr(masker, "reset"):
        masker.reset()
    streaming = background if background is not None and hasattr(background, "update") \
        else None
    t1 = time.perf_counter()
    q: queue.Queue = queue.Queue(maxsize=queue_depth)
    errors: list[BaseException] = []
    writer: cv2.VideoWriter | None = None
    thread: threading.Thread | None = None
    written = n_boxes = 0

    def encode() -> None:
        while (img := q.get()) is not _END:
            if not errors:
                try:
                    writer.write(img)
                except BaseException as e:  # noqa: BLE001 (raised by the caller)
                    errors.append(e)

    try:
        for i, img in enumerate(images):
            if i >= n_total:
                break
            bg = streaming.update(img) if streaming is not None else background
            if bg is not None and bg.shape != img.shape:
                raise ValueError(f"background {bg.shape} does not match the video's frames "
                                 f"{img.shape}")
            if writer is None:
                writer = open_writer(out_path, fps, (img.shape[1], img.shape[0]))
                thread = threading.Thread(target=encode, name="optincam-encode", daemon=True)
                thread.start()
            out, n = plan.compose(img, hidden_image(img, bg, style), masker,
                                  int(frames.frame[i]))
            n_boxes += n
            q.put(out)
            if errors:
                raise errors[0]
            written += 1
            if progress is not None:
                progress(written, n_total)
    finally:
        if thread is not None:
            q.put(_END)
            thread.join()
        if writer is not None:
            writer.release()
    if errors:
        raise errors[0]
    side = out_path.parent / "masked_frames.csv"
    Frames(frame=frames.frame[:written], t_s=frames.t_s[:written]).to_csv(side)
    info = {"frames_written": written, "frames_expected": n_total, "revealed_boxes": n_boxes,
            "render_s": time.perf_counter() - t1, "fps": fps, "video": str(out_path),
            "frames_csv": str(side)}
    for k in ("segment_s", "boxes_segmented", "silhouettes_carried"):
        if hasattr(masker, k):
            info[k] = getattr(masker, k)
    return info


def render_masked(video_path: str | Path, frames: Frames, identities: Identities,
                  out_path: str | Path,
                  background: np.ndarray | str | Path | _Background | None = None,
                  masker: Masker | None = None,
                  progress: Callable[[int, int], Any] | None = None,
                  style: MaskStyle = DEFAULT_STYLE, opt_out: bool = False) -> dict:
    """Write the opt-in video, decoding ``video_path`` (see :func:`write_masked`).

    Frame ``i`` of the video is row ``i`` of ``frames``; its revealed boxes are the
    identity rows with ``frame == frames.frame[i]`` and a non-empty ``tag_id``.

    Args:
        video_path: The recording's video.
        frames: Its frame times (``frames.csv``).
        identities: Who is shown.
        out_path: The output video (``masked.mp4``).
        background: A background image (array or file), an object with
            ``update(frame) -> background`` (e.g. ``RunningMedianBackground``), or None
            for the median of up to 50 evenly spaced frames (for the background style).
        masker: The compositor (default :class:`BoxMasker`).
        progress: Called as ``progress(frames_done, frames_total)``.
        style: What hidden pixels show.
        opt_out: Hide the tagged, show everyone else (:class:`RevealPlan`).

    Returns:
        :func:`write_masked`'s summary and ``background_s``.

    Raises:
        OSError: The video cannot be read or written.
        ValueError: A background of the wrong size.
    """
    n_total = len(frames)
    t0 = time.perf_counter()
    if background is None and style.uses_background:
        background = video_background(video_path, n_frames=n_total)
    elif isinstance(background, (str, Path)):
        background = load_background(background)
    t_bg = time.perf_counter() - t0
    info = write_masked(decoded_frames(video_path, n_total), frames, out_path,
                        RevealPlan(identities, opt_out), masker or BoxMasker(), background,
                        style, progress)
    info["background_s"] = t_bg
    return info
