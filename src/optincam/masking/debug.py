"""An annotated debug video like the paper's Fig. 7 (NOT privacy-safe: it shows everyone).

Per frame: the person and head boxes of identified carriers in red with their tag id, the
other tracked people in grey, every tag's estimated position at the frame time projected
into the image as a magenta point (``(x, y, tag z)`` through ``CameraModel.project``), and
an orange line from each tag's point to its carrier's head box (or the top of the person
box when there is no head box), and a legend of these colours in the top-left corner.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.tables import Frames, Identities, TagTracks, Tracklets
from optincam.masking.masker import open_writer
from optincam.matching.costs import interpolate_packed, pack_states

RED = (0, 0, 255)
GREY = (150, 150, 150)
MAGENTA = (255, 0, 255)
ORANGE = (0, 165, 255)


def tag_points(tag_tracks: TagTracks, t_frames: np.ndarray, camera: CameraModel,
               max_gap_s: float = 1.0) -> tuple[list[str], np.ndarray]:
    """Image positions of every tag at the frame times.

    Args:
        tag_tracks: Tag states.
        t_frames: (F,) frame times.
        camera: The camera.
        max_gap_s: Interpolate across output gaps up to this; else hold the nearest output
            within it; else no point.

    Returns:
        ``(tag_ids, uv)``: the K tags and (K, F, 2) pixels (NaN where none).
    """
    tags = tag_tracks.tag_ids
    uv = np.full((len(tags), len(t_frames), 2), np.nan)
    for k, tid in enumerate(tags):
        sel = (tag_tracks.tag_id == tid) & np.isfinite(tag_tracks.xyz_world_m).all(1)
        order = np.argsort(tag_tracks.t_s[sel], kind="stable")
        t = tag_tracks.t_s[sel][order]
        xyz = tag_tracks.xyz_world_m[sel][order]
        cov = np.broadcast_to(np.eye(2), (len(t), 2, 2))
        p, ok = interpolate_packed(t, np.column_stack([pack_states(xyz[:, :2], cov), xyz[:, 2]]),
                                   t_frames, max_gap_s, hold_s=max_gap_s)
        if ok.any():
            pts = np.column_stack([p[ok, 0], p[ok, 1], p[ok, 5]])
            uv_k, _ = camera.project(pts)
            w, h = camera.image_size
            far = (np.abs(uv_k[:, 0] - w / 2) > 2 * w) | (np.abs(uv_k[:, 1] - h / 2) > 2 * h)
            uv_k[far] = np.nan
            uv[k, ok] = uv_k
    return tags, uv


def _key(frame: np.ndarray, track_id: np.ndarray) -> np.ndarray:
    return (frame.astype(np.int64) << 32) + (track_id.astype(np.int64) & 0xFFFFFFFF)


def _pt(x: float, y: float) -> tuple[int, int]:
    return int(round(x)), int(round(y))


#: The legend drawn in the top-left corner of every debug frame: (colour, text).
LEGEND = ((RED, "shown: carrier of the tag named"), (GREY, "masked person"),
          (MAGENTA, "tag position (UWB)"), (ORANGE, "tag -> its carrier's head"),
          ((255, 255, 255), "NOT privacy-safe: everyone is visible"))


#: Narrowest image (pixels) that gets a legend: the panel is about 250 px wide.
LEGEND_MIN_WIDTH = 480


def draw_legend(img: np.ndarray) -> None:
    """Draw :data:`LEGEND` on ``img`` (in place): a dark panel, a swatch and a line of
    text per entry, scaled to the image height; nothing on images narrower than
    :data:`LEGEND_MIN_WIDTH` (the panel would cover them)."""
    if img.shape[1] < LEGEND_MIN_WIDTH:
        return
    font = cv2.FONT_HERSHEY_SIMPLEX
    scale = max(0.35, img.shape[0] / 1400)
    line = int(round(22 * scale / 0.45))
    w = int(round(330 * scale / 0.45))
    y0 = 6
    panel = img[y0:y0 + line * len(LEGEND) + 8, 6:6 + w]
    panel[:] = (0.35 * panel).astype(img.dtype)
    for k, (colour, text) in enumerate(LEGEND):
        y = y0 + 6 + k * line
        cv2.rectangle(img, (12, y + 2), (12 + line - 8, y + line - 6), colour, -1)
        cv2.putText(img, text, (12 + line, y + line - 8), font, scale, (255, 255, 255), 1,
                    cv2.LINE_AA)


def render_debug(video_path: str | Path, frames: Frames, identities: Identities,
                 tracklets: Tracklets, tag_tracks: TagTracks, camera: CameraModel,
                 out_path: str | Path, progress: Callable[[int, int], Any] | None = None
                 ) -> dict:
    """Write the annotated debug video (``mp4v``, the frames' median rate).

    Args:
        video_path: The recording's video (frame ``i`` = row ``i`` of ``frames``).
        frames: Frame times.
        identities: Who is identified.
        tracklets: For the head boxes (matched on frame and track id).
        tag_tracks: Tag states.
        camera: The camera model.
        out_path: The output video.
        progress: Called as ``progress(frames_done, frames_total)``.

    Returns:
        ``frames_written`` and ``video``.
    """
    cap = cv2.VideoCapture(str(video_path))
    if not cap.isOpened():
        raise OSError(f"{video_path}: cannot open video")
    tags, uv = tag_points(tag_tracks, frames.t_s, camera)
    tag_row = {t: k for k, t in enumerate(tags)}
    # Head boxes of the identity rows.
    tk = _key(tracklets.frame, tracklets.track_id)
    order = np.argsort(tk, kind="stable")
    ik = _key(identities.frame, identities.track_id)
    pos = np.clip(np.searchsorted(tk[order], ik), 0, max(len(tk) - 1, 0))
    head = np.full((len(identities), 4), np.nan)
    if len(tk):
        hit = tk[order][pos] == ik
        head[hit] = tracklets.head_xyxy[order][pos[hit]]
    id_order = np.argsort(identities.frame, kind="stable")
    id_frames = identities.frame[id_order]
    writer = None
    written = 0
    font = cv2.FONT_HERSHEY_SIMPLEX
    try:
        for i in range(len(frames)):
            ok, img = cap.read()
            if not ok:
                break
            if writer is None:
                writer = open_writer(out_path, frames.fps, (img.shape[1], img.shape[0]))
            draw_legend(img)  # first: the annotations stay on top of it
            a = np.searchsorted(id_frames, frames.frame[i], side="left")
            b = np.searchsorted(id_frames, frames.frame[i], side="right")
            rows = id_order[a:b]
            for r in sorted(rows.tolist(), key=lambda r: identities.tag_id[r] != ""):
                tid = identities.tag_id[r]
                colour = RED if tid else GREY
                x1, y1, x2, y2 = identities.xyxy[r]
                if not np.isfinite([x1, y1, x2, y2]).all():
                    continue
                cv2.rectangle(img, _pt(x1, y1), _pt(x2, y2), colour, 2 if tid else 1)
                h = head[r]
                has_head = bool(np.isfinite(h).all())
                if has_head:
                    cv2.rectangle(img, _pt(h[0], h[1]), _pt(h[2], h[3]), colour, 2 if tid else 1)
                if tid:
                    cv2.putText(img, tid, _pt(x1, y1 - 4), font, 0.5, RED, 1, cv2.LINE_AA)
                    k = tag_row.get(tid)
                    if k is not None and np.isfinite(uv[k, i]).all():
                        end = (_pt(0.5 * (h[0] + h[2]), 0.5 * (h[1] + h[3])) if has_head
                               else _pt(0.5 * (x1 + x2), y1))
                        cv2.line(img, _pt(*uv[k, i]), end, ORANGE, 2, cv2.LINE_AA)
            for k, tid in enumerate(tags):
                if np.isfinite(uv[k, i]).all():
                    p = _pt(*uv[k, i])
                    cv2.circle(img, p, 5, MAGENTA, -1, cv2.LINE_AA)
                    cv2.putText(img, tid, (p[0] + 6, p[1] - 6), font, 0.45, MAGENTA, 1,
                                cv2.LINE_AA)
            writer.write(img)
            written += 1
            if progress is not None:
                progress(written, len(frames))
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    return {"frames_written": written, "video": str(out_path)}
