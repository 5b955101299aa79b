"""Fragment linking by appearance and motion, offline and online."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.io.tables import Tracklets
from optincam.vision.appearance import AppearanceConfig, row_histograms
from optincam.vision.linking import link_fragments, link_fragments_online, relabel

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


def _meeting(colour_a, colour_b, bounce: bool, resume: int = 25):
    """Two people walk towards each other (a from the left, b from the right), are cut
    where they meet (no rows from frame 20 to ``resume``), and go on: ``bounce`` turns
    both back where they stopped; otherwise two new fragments start symmetrically
    between where they stopped."""
    f1 = np.arange(0, 20)
    f2 = np.arange(resume, resume + 20)
    a1 = (1, f1, 60 + 4.0 * f1, colour_a)    # ends at 136, moving right
    b1 = (2, f1, 260 - 4.0 * f1, colour_b)   # ends at 184, moving left
    if bounce:
        a2 = (3, f2, 136 - 4.0 * (f2 - resume), colour_a)   # a back to the left
        b2 = (4, f2, 184 + 4.0 * (f2 - resume), colour_b)   # b back to the right
    else:
        a2 = (3, f2, np.full(len(f2), 150.0), colour_a)
        b2 = (4, f2, np.full(len(f2), 170.0), colour_b)
    return _scene([a1, b1, a2, b2])


def _hist(trk: Tracklets, images) -> np.ndarray:
    return row_histograms(trk, images)


def test_appearance_links_the_right_continuations_where_motion_cannot_tell():
    trk, images = _meeting(RED, BLUE, bounce=True)
    # motion alone (everyone looks the same): each continuation is as likely as the other
    same = np.full((len(trk), 128), 1.0 / 128)
    assert len(link_fragments(trk, same).links) == 0
    res = link_fragments(trk, _hist(trk, images))
    assert {tuple(x) for x in res.links.tolist()} == {(1, 3), (2, 4)}
    ids = res.tracklets.track_id
    frag = res.tracklets.extra["fragment_id"]
    assert np.array_equal(frag, trk.track_id)
    assert set(ids[frag == 3]) == {1} and set(ids[frag == 4]) == {2}


def test_clothes_refuse_the_link_that_motion_would_make():
    # cut for 0.3 s; each continuation starts where the *other* person's motion leads
    f1, f2 = np.arange(0, 20), np.arange(22, 42)
    frags = [(1, f1, 60 + 4.0 * f1, RED),            # ends at 136 moving right
             (2, f1, 260 - 4.0 * f1, BLUE),          # ends at 184 moving left
             (3, f2, 148 + 4.0 * (f2 - 22), BLUE),   # where 1 was heading, but blue
             (4, f2, 172 - 4.0 * (f2 - 22), RED)]    # where 2 was heading, but red
    trk, images = _scene(frags)
    same = np.full((len(trk), 128), 1.0 / 128)
    assert {tuple(x) for x in link_fragments(trk, same).links.tolist()} == {(1, 3), (2, 4)}
    assert len(link_fragments(trk, _hist(trk, images)).links) == 0


def test_same_clothes_and_symmetric_motion_link_nothing():
    trk, images = _meeting(GREY, GREY, bounce=False)
    assert len(link_fragments(trk, _hist(trk, images)).links) == 0
    # the same geometry with different clothes is resolved
    trk, images = _meeting(RED, BLUE, bounce=False)
    links = link_fragments(trk, _hist(trk, images)).links
    assert {tuple(x) for x in links.tolist()} == {(1, 3), (2, 4)}


def test_no_appearance_or_a_long_gap_links_nothing():
    trk, images = _meeting(RED, BLUE, bounce=False)
    # no usable image at the fragments' ends: fail closed
    blank = [(f, img) for f, img in images if not 10 <= f <= 35]
    assert len(link_fragments(trk, _hist(trk, blank)).links) == 0
    # a gap longer than max_gap_s (0.5 s here; the cut lasts 0.6 s)
    hist = _hist(trk, images)
    assert len(link_fragments(trk, hist, AppearanceConfig(max_gap_s=0.5)).links) == 0
    assert len(link_fragments(trk, hist, AppearanceConfig(max_gap_s=0.6)).links) == 2


def test_relabel_follows_chains_and_keeps_fragment_ids():
    trk, _ = _scene([(5, np.arange(3), np.full(3, 50.0), RED),
                     (7, np.arange(4, 7), np.full(3, 50.0), RED),
                     (9, np.arange(8, 10), np.full(2, 50.0), RED),
                     (2, np.arange(10), np.full(10, 200.0), BLUE)])
    out = relabel(trk, np.array([[7, 9], [5, 7]]))
    frag = out.extra["fragment_id"]
    assert set(out.track_id[np.isin(frag, [5, 7, 9])]) == {5}
    assert set(out.track_id[frag == 2]) == {2}


def test_online_linking_relabels_only_after_the_decision_and_is_causal():
    trk, images = _meeting(RED, BLUE, bounce=True)
    hist = _hist(trk, images)
    # the boxes grow after the decision: nothing decided before may depend on it
    grow = trk.frame > 36
    trk.xyxy[grow, 3] += 0.5 * (trk.frame[grow] - 36)
    res = link_fragments_online(trk, hist, AppearanceConfig(), lost_track_s=1.0)
    assert {tuple(x) for x in res.links.tolist()} == {(1, 3), (2, 4)}
    # decided at the first frame after 1.5 s (max(lost_track_s, max_gap_s)) from frame 19:
    # frame 35; relabelled from frame 36 on
    frag, ids, f = res.tracklets.extra["fragment_id"], res.tracklets.track_id, trk.frame
    assert set(ids[(frag == 3) & (f < 36)]) == {3} and set(ids[(frag == 3) & (f >= 36)]) == {1}
    assert set(ids[(frag == 4) & (f < 36)]) == {4} and set(ids[(frag == 4) & (f >= 36)]) == {2}
    # the rows up to any frame come out the same from the recording cut there
    for cut in (30, 35, 36, 40):
        keep = trk.frame <= cut
        part = Tracklets(frame=trk.frame[keep], t_s=trk.t_s[keep], track_id=trk.track_id[keep],
                         xyxy=trk.xyxy[keep], score=trk.score[keep],
                         xy_world_m=trk.xy_world_m[keep])
        cut_res = link_fragments_online(part, hist[keep], AppearanceConfig(),
                                        lost_track_s=1.0)
        np.testing.assert_array_equal(cut_res.tracklets.track_id, ids[keep])


def test_online_linking_needs_the_successor_seen_long_enough():
    # the continuation starts 1.4 s after the cut: by the decision (1.5 s) it has one row
    f1, f2 = np.arange(0, 20), np.arange(33, 50)
    trk, images = _scene([(1, f1, 60 + 4.0 * f1, RED), (2, f2, 140 + 4.0 * (f2 - 33), RED)])
    hist = _hist(trk, images)
    assert len(link_fragments_online(trk, hist, AppearanceConfig()).links) == 0
    assert len(link_fragments(trk, hist).links) == 1  # offline sees all of it


def test_a_tie_links_nothing_and_no_frame_gets_one_id_twice():
    # one fragment ends; two continue it from the same place, dressed alike: a tie
    f1, f2 = np.arange(0, 20), np.arange(22, 40)
    trk, images = _scene([(1, f1, np.full(20, 100.0), RED), (2, f2, np.full(18, 100.0), RED),
                          (3, f2, np.full(18, 100.0), RED)])
    hist = _hist(trk, images)
    for res in (link_fragments(trk, hist),
                link_fragments_online(trk, hist, AppearanceConfig(), lost_track_s=1.0)):
        assert len(res.links) == 0
        key = res.tracklets.frame * 1000 + res.tracklets.track_id
        assert len(np.unique(key)) == len(key)
    with pytest.raises(ValueError, match="margin"):
        AppearanceConfig(margin=0.0)
