"""Tracklets of one tag that overlap a little in time (``overlap_tolerance_s``)."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.matching.matcher import (
    MatchingConfig,
    match,
    match_online,
    overlap_intervals,
    shared_rows,
)

from .test_matching_offline import (
    PARAMS,
    frame_times,
    noisy,
    tag_table,
    track_table,
    uwb_times,
    walk,
)


def test_shrunk_intervals_share_a_point_exactly_when_the_overlap_reaches_the_tolerance():
    rng = np.random.default_rng(0)
    J, tol = 300, 1.5
    start = rng.uniform(0, 60, J)
    end = start + rng.uniform(tol, 10, J)  # all longer than the tolerance
    s, e = overlap_intervals(start, end, tol)
    share = (np.maximum(s[:, None], s[None, :]) <= np.minimum(e[:, None], e[None, :]))
    overlap = np.minimum(end[:, None], end[None, :]) - np.maximum(start[:, None],
                                                                  start[None, :])
    far = np.abs(overlap - tol) > 1e-9
    np.testing.assert_array_equal(share[far], (overlap >= tol)[far])
    assert (overlap[far] >= tol).any() and ((overlap[far] > 0) & (overlap[far] < tol)).any()
    # zero tolerance: the originals (the paper's Eq. 4)
    s0, e0 = overlap_intervals(start, end, 0.0)
    np.testing.assert_array_equal(s0, start)
    np.testing.assert_array_equal(e0, end)


def test_a_short_tracklet_inside_a_long_one_still_conflicts():
    s, e = overlap_intervals(np.array([0.0, 5.0]), np.array([20.0, 5.8]), 1.5)
    assert s[1] == e[1] == pytest.approx(5.4)  # shorter than the tolerance: its midpoint
    assert max(s) <= min(e)


def test_a_weak_track_handing_over_to_the_carriers_is_not_shown_through_it():
    """A bystander's short track near the tag ends where the carrier's long track starts
    (the tracker handed the tag's surroundings over from one to the other, touching or
    overlapping a little): the overlap tolerance lets both be assigned, but the weak one
    must not borrow the strong one's evidence as its chain (it is masked), and the
    carrier's is shown outside the overlap."""
    rng = np.random.default_rng(11)
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    for t_end in (3.5, 3.8):  # touching the carrier's start, overlapping it by 0.3 s
        ta, tb = frame_times(0.0, t_end), frame_times(3.5, 25.0)
        xa = noisy(rng, walk(ta, vx=0.3), 0.05) + np.array([0.0, 0.3])
        tr = track_table({1: (ta, xa), 2: (tb, noisy(rng, walk(tb, vx=0.3), 0.1))})
        ids = match(tags, tr, PARAMS, MatchingConfig(overlap_tolerance_s=1.5))
        assert (ids.tag_id[tr.track_id == 1] == "").all()
        assert (ids.tag_id[(tr.track_id == 2) & (tr.t_s > 5.0)] == "A").all()


def _carrier_in_two_fragments(rng, cut_end: float):
    """The carrier's track ends at ``cut_end``; a new track on them starts at 10 s."""
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    t1, t2 = frame_times(0.0, cut_end), frame_times(10.0, 25.0)
    tr = track_table({1: (t1, noisy(rng, walk(t1, vx=0.3), 0.1)),
                      2: (t2, noisy(rng, walk(t2, vx=0.3), 0.1))})
    return tags, tr


def test_offline_two_overlapping_fragments_of_the_carrier_both_shown_outside_the_overlap():
    rng = np.random.default_rng(3)
    tags, tr = _carrier_in_two_fragments(rng, cut_end=10.5)  # 0.5 s overlap
    paper = match(tags, tr, PARAMS, MatchingConfig(overlap_tolerance_s=0.0, carrier_hmm=None))
    shown = [(paper.tag_id[tr.track_id == k] == "A").any() for k in (1, 2)]
    assert sum(shown) == 1  # Eq. 4: one of the two fragments is dropped
    cfg = MatchingConfig(overlap_tolerance_s=1.5, rival_span_s=0.5)
    ids = match(tags, tr, PARAMS, cfg)
    reason = ids.extra["mask_reason"]
    in_overlap = (tr.t_s >= 10.0 - 0.5) & (tr.t_s <= 10.5 + 0.5)
    assert (reason[in_overlap] == "tag_shared").all()
    assert (ids.tag_id[in_overlap] == "").all()
    assert (ids.tag_id[~in_overlap] == "A").all()
    # a longer overlap than the tolerance: still only one of them
    tags, tr = _carrier_in_two_fragments(rng, cut_end=13.0)
    ids = match(tags, tr, PARAMS, cfg)
    assert sum((ids.tag_id[tr.track_id == k] == "A").any() for k in (1, 2)) == 1


def test_online_the_second_of_two_overlapping_fragments_is_shown_once_judged():
    """Online the new fragment is too young to judge during the overlap (the old one may
    stay shown, alone); once it has the evidence (2 s) it is shown, where under the
    paper's Eq. 4 it waits until its evidence beats the old fragment's."""
    rng = np.random.default_rng(4)
    tags, tr = _carrier_in_two_fragments(rng, cut_end=10.5)
    cfg = MatchingConfig(overlap_tolerance_s=1.5, rival_span_s=0.5)
    ids = match_online(tags, tr, PARAMS, cfg)
    both = (tr.t_s >= 10.0) & (tr.t_s <= 10.5)
    assert (ids.tag_id[both & (tr.track_id == 2)] == "").all()
    assert (ids.tag_id[(tr.track_id == 1) & (tr.t_s < 9.0)] == "A").any()
    late2 = (tr.track_id == 2) & (tr.t_s > 13.0)
    assert (ids.tag_id[late2] == "A").all()
    paper = match_online(tags, tr, PARAMS, MatchingConfig(overlap_tolerance_s=0.0))
    assert (paper.tag_id[(tr.track_id == 2) & (tr.t_s < 15.0)] == "").all()
    assert (paper.tag_id[(tr.track_id == 1)] == ids.tag_id[(tr.track_id == 1)]).all()


@pytest.mark.parametrize("online", [False, True])
def test_never_two_boxes_of_one_tag_shown_in_one_frame(online):
    """Two fragments of the carrier overlapping by 1 s, both judged quickly enough
    (3 moments, no evidence minimum) to be assigned while both are alive: in the frames
    they share, no more than one box of the tag is shown, and the masked ones say
    ``tag_shared``."""
    rng = np.random.default_rng(8)
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    t1, t2 = frame_times(0.0, 11.0), frame_times(10.0, 25.0)
    tr = track_table({1: (t1, noisy(rng, walk(t1, vx=0.3), 0.1)),
                      2: (t2, noisy(rng, walk(t2, vx=0.3), 0.1))})
    cfg = MatchingConfig(overlap_tolerance_s=1.5, min_common_moments=3, min_evidence=0.0,
                         lead_admit=None)
    ids = (match_online if online else match)(tags, tr, PARAMS, cfg)
    rev = ids.tag_id != ""
    frames, counts = np.unique(ids.frame[rev], return_counts=True)
    assert (counts == 1).all()
    both = np.isin(ids.frame, ids.frame[tr.track_id == 1]) & np.isin(
        ids.frame, ids.frame[tr.track_id == 2])
    assert both.any() and (ids.extra["mask_reason"][both] == "tag_shared").any()
    assert (ids.tag_id[(tr.track_id == 2) & (tr.t_s > 13.0)] == "A").all()


def test_shared_rows_match_their_definition():
    rng = np.random.default_rng(7)
    R, J = 400, 12
    row_track = rng.integers(0, J, R)
    t = rng.uniform(0, 20, R)
    start = np.array([t[row_track == j].min() for j in range(J)])
    end = np.array([t[row_track == j].max() for j in range(J)])
    tag_of = rng.integers(-1, 3, J)
    row_tag = tag_of[row_track]
    got = shared_rows(t, row_track, row_tag, start, end, 0.3)
    want = np.zeros(R, bool)
    for r in range(R):
        j = row_track[r]
        for q in range(J):
            if q != j and tag_of[q] == tag_of[j] >= 0 and max(start[j], start[q]) <= min(
                    end[j], end[q]):
                lo = max(start[j], start[q]) - 0.3
                hi = min(end[j], end[q]) + 0.3
                want[r] |= lo <= t[r] <= hi
    np.testing.assert_array_equal(got, want)
    assert got.any() and not got.all()
