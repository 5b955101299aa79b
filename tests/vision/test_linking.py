"""Fragment linking by appearance and motion (offline)."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.io.tables import Tracklets
from optincam.vision.linking import (
    LinkConfig,
    body_histograms,
    end_states,
    link_fragments,
    link_pairs,
    relabel,
)

RED, BLUE, GREY = (30, 30, 220), (220, 60, 30), (128, 128, 128)
W, H = 320, 240


def _scene(fragments: list[tuple[int, np.ndarray, np.ndarray, tuple[int, int, int]]],
           fps: float = 10.0) -> tuple[Tracklets, list[tuple[int, np.ndarray]]]:
    """Tracklets and images of people drawn as 30 x 90 px rectangles of one colour.

    Args:
        fragments: ``(track_id, frames, x_centre_px, colour)`` per fragment (y fixed).
        fps: Frame rate.
    """
    rows = [(f, tid, x, col) for tid, frames, xs, col in fragments
            for f, x in zip(frames, xs, strict=True)]
    rows.sort(key=lambda r: (r[0], r[1]))
    frame = np.array([r[0] for r in rows])
    xc = np.array([r[2] for r in rows], float)
    xyxy = np.column_stack([xc - 15, np.full(len(rows), 60.0), xc + 15,
                            np.full(len(rows), 150.0)])
    trk = Tracklets(frame=frame, t_s=frame / fps, track_id=np.array([r[1] for r in rows]),
                    xyxy=xyxy, score=np.full(len(rows), 0.9),
                    xy_world_m=np.full((len(rows), 2), np.nan))
    images = []
    for f in np.unique(frame):
        img = np.full((H, W, 3), 90, np.uint8)
        for i in np.flatnonzero(frame == f):
            x1, y1, x2, y2 = xyxy[i].astype(int)
            img[y1:y2, x1:x2] = rows[i][3]
        images.append((int(f), img))
    return trk, images


def _meeting(colour_a, colour_b, bounce: bool):
    """Two people walk towards each other (a from the left, b from the right), are cut
    where they meet (frames 20-24 have no rows), and go on: ``bounce`` turns both back
    (constant-velocity motion then prefers the wrong continuation); otherwise two new
    fragments start symmetrically between where they stopped."""
    f1 = np.arange(0, 20)
    f2 = np.arange(25, 45)
    a1 = (1, f1, 60 + 4.0 * f1, colour_a)    # ends at 136, moving right
    b1 = (2, f1, 260 - 4.0 * f1, colour_b)   # ends at 184, moving left
    if bounce:
        a2 = (3, f2, 136 - 4.0 * (f2 - 25), colour_a)   # a back to the left
        b2 = (4, f2, 184 + 4.0 * (f2 - 25), colour_b)   # b back to the right
    else:
        a2 = (3, f2, np.full(len(f2), 150.0), colour_a)
        b2 = (4, f2, np.full(len(f2), 170.0), colour_b)
    return _scene([a1, b1, a2, b2])


def test_appearance_links_the_right_continuations_where_motion_alone_errs():
    trk, images = _meeting(RED, BLUE, bounce=True)
    cfg = LinkConfig()
    # motion alone: each ended fragment's cheapest continuation is the other person's
    states = end_states(trk, cfg)
    nan = np.full((4, int(np.prod(cfg.hist_bins))), 1.0 / np.prod(cfg.hist_bins))
    motion_only, _ = link_pairs(states, nan, nan, None, cfg)
    assert {tuple(x) for x in motion_only.tolist()} <= {(1, 4), (2, 3)}
    res = link_fragments(trk, images, cfg)
    assert {tuple(x) for x in res.links.tolist()} == {(1, 3), (2, 4)}
    ids = res.tracklets.track_id
    frag = res.tracklets.extra["fragment_id"]
    assert np.array_equal(frag, trk.track_id)
    assert set(ids[frag == 3]) == {1} and set(ids[frag == 4]) == {2}


def test_same_clothes_and_symmetric_motion_link_nothing():
    trk, images = _meeting(GREY, GREY, bounce=False)
    assert len(link_fragments(trk, images).links) == 0
    # the same geometry with different clothes is resolved
    trk, images = _meeting(RED, BLUE, bounce=False)
    assert {tuple(x) for x in link_fragments(trk, images).links.tolist()} == {(1, 3), (2, 4)}


def test_no_appearance_or_a_long_gap_links_nothing():
    trk, images = _meeting(RED, BLUE, bounce=False)
    # no usable image at the fragments' ends: fail closed
    blank = [(f, img) for f, img in images if not 10 <= f <= 35]
    assert len(link_fragments(trk, blank).links) == 0
    # a gap longer than max_gap_s (0.5 s here; the cut lasts 0.6 s)
    assert len(link_fragments(trk, images, LinkConfig(max_gap_s=0.5)).links) == 0
    assert len(link_fragments(trk, images, LinkConfig(max_gap_s=0.6)).links) == 2


def test_body_histogram_leaves_out_a_nearer_person():
    img = np.full((H, W, 3), 90, np.uint8)
    far = np.array([100.0, 40, 140, 140])   # bottom at 140
    near = np.array([120.0, 60, 170, 180])  # bottom at 180: in front, covers far's right
    img[40:140, 100:140] = RED
    img[60:180, 120:170] = BLUE
    h = body_histograms(img, np.stack([far, near]))
    pure = np.full((H, W, 3), 90, np.uint8)
    pure[:, :] = RED
    ref = body_histograms(pure, far[None])[0]
    np.testing.assert_allclose(h[0], ref, atol=1e-6)  # only far's own (red) pixels
    blue = np.full((H, W, 3), 90, np.uint8)
    blue[:, :] = BLUE
    np.testing.assert_allclose(h[1], body_histograms(blue, near[None])[0], atol=1e-6)
    # a box with too few pixels of its own: no histogram
    tiny = body_histograms(img, np.array([[10.0, 10, 13, 14]]))
    assert np.isnan(tiny).all()


def test_relabel_follows_chains_and_keeps_fragment_ids():
    trk, _ = _scene([(5, np.arange(3), np.full(3, 50.0), RED),
                     (7, np.arange(4, 7), np.full(3, 50.0), RED),
                     (9, np.arange(8, 10), np.full(2, 50.0), RED),
                     (2, np.arange(10), np.full(10, 200.0), BLUE)])
    out = relabel(trk, np.array([[7, 9], [5, 7]]))
    frag = out.extra["fragment_id"]
    assert set(out.track_id[np.isin(frag, [5, 7, 9])]) == {5}
    assert set(out.track_id[frag == 2]) == {2}


def test_link_config_rejects_bad_values():
    with pytest.raises(ValueError, match="margin"):
        LinkConfig(margin=-1)
    with pytest.raises(ValueError, match="end_rows"):
        LinkConfig(end_rows=0)
