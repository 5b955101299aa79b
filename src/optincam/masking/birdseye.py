"""A bird's-eye plot of a matching: tag tracks and tracklet ground positions by tag.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend change).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from optincam.io.tables import Identities, TagTracks, Tracklets


def _key(frame: np.ndarray, track_id: np.ndarray) -> np.ndarray:
    return (frame.astype(np.int64) << 32) + (track_id.astype(np.int64) & 0xFFFFFFFF)


def row_tags(tracklets: Tracklets, identities: Identities) -> np.ndarray:
    """(N,) the identity tag of every tracklet row (matched on frame and track id; '' none)."""
    ik = _key(identities.frame, identities.track_id)
    order = np.argsort(ik, kind="stable")
    tk = _key(tracklets.frame, tracklets.track_id)
    out = np.full(len(tracklets), "", object)
    if len(ik) == 0:
        return out
    pos = np.clip(np.searchsorted(ik[order], tk), 0, len(ik) - 1)
    hit = ik[order][pos] == tk
    out[hit] = identities.tag_id[order][pos[hit]]
    return out


def plot_birdseye(tag_tracks: TagTracks, tracklets: Tracklets, identities: Identities,
                  out_png: str | Path, title: str | None = None) -> Path:
    """Plot tag tracks (lines) and tracklet ground positions (dots) coloured by tag.

    Tracklet rows shown for a tag take that tag's colour; masked rows are small grey dots.

    Args:
        tag_tracks: Tag states.
        tracklets: Tracklets with ground positions.
        identities: The matching result.
        out_png: The image to write.
        title: Optional title.

    Returns:
        The path written.
    """
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(7, 6), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    tag_tracks = tag_tracks.with_state()  # a reading without a state has no position
    tags = tag_tracks.tag_ids
    colours = {t: f"C{k % 10}" for k, t in enumerate(tags)}
    xy = tracklets.xy_world_m
    good = np.isfinite(xy).all(axis=1)
    rt = row_tags(tracklets, identities)
    masked = good & (rt == "")
    ax.scatter(xy[masked, 0], xy[masked, 1], s=2, c="0.75", label="masked", zorder=1)
    for t in tags:
        sel = tag_tracks.tag_id == t
        order = np.argsort(tag_tracks.t_s[sel], kind="stable")
        p = tag_tracks.xyz_world_m[sel][order]
        ax.plot(p[:, 0], p[:, 1], "-", color=colours[t], lw=1.2, alpha=0.9,
                label=f"tag {t}", zorder=3)
        shown = good & (rt == t)
        if shown.any():
            ax.scatter(xy[shown, 0], xy[shown, 1], s=5, color=colours[t], alpha=0.6,
                       zorder=2)
    other = good & (rt != "") & ~np.isin(rt, tags)
    if other.any():
        ax.scatter(xy[other, 0], xy[other, 1], s=5, c="k", zorder=2, label="other tag")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    if title:
        ax.set_title(title)
    ax.legend(loc="best", fontsize=7, markerscale=3)
    fig.savefig(out_png)
    return out_png
