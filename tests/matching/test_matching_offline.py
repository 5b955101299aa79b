"""Offline matching: identities for every row, and the privacy rules failing closed."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.io.calibration import MatchingParams
from optincam.io.tables import Identities, TagTracks, Tracklets
from optincam.matching.carrier_hmm import CarrierHmmConfig
from optincam.matching.matcher import (
    MatchingConfig,
    alternative_lead,
    away_rows,
    chain_evidence,
    chain_labels,
    chain_link_pairs,
    chain_sums,
    match,
    match_online,
)
from optincam.matching.synthetic import synthetic_matching

PARAMS = MatchingParams(c_th=1.5, u_th=1.5)
FPS = 10.0


def walk(t, x0=0.0, y0=0.0, vx=1.0, vy=0.0):
    return np.column_stack([x0 + vx * t, y0 + vy * t])


def tag_table(tracks: dict[str, tuple[np.ndarray, np.ndarray]], sigma=0.15) -> TagTracks:
    t = np.concatenate([v[0] for v in tracks.values()])
    xy = np.concatenate([v[1] for v in tracks.values()])
    ids = np.concatenate([np.full(len(v[0]), k, object) for k, v in tracks.items()])
    n = len(t)
    return TagTracks(t_s=t, tag_id=ids, xyz_world_m=np.column_stack([xy, np.ones(n)]),
                     cov_xy_m2=np.broadcast_to(np.eye(2) * sigma**2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))


def track_table(tracks: dict[int, tuple[np.ndarray, np.ndarray]], sigma=0.2) -> Tracklets:
    t = np.concatenate([v[0] for v in tracks.values()])
    xy = np.concatenate([v[1] for v in tracks.values()])
    ids = np.concatenate([np.full(len(v[0]), k) for k, v in tracks.items()])
    n = len(t)
    return Tracklets(frame=np.round(t * FPS).astype(int), t_s=t, track_id=ids,
                     xyxy=np.tile([10.0, 10.0, 50.0, 120.0], (n, 1)), score=np.ones(n),
                     xy_world_m=xy,
                     ground_cov_m2=np.broadcast_to(np.eye(2) * sigma**2, (n, 2, 2)).copy())


def uwb_times(t0, t1, hz=5.0):
    return np.arange(t0, t1 + 1e-9, 1.0 / hz)


def frame_times(t0, t1):
    return np.round(np.arange(t0, t1 + 1e-9, 1.0 / FPS), 6)


def noisy(rng, xy, s):
    return xy + rng.normal(0, s, xy.shape)


def score(sc, ids: Identities, n_tags: int):
    person = np.array([sc.track_person[k] for k in ids.track_id.tolist()])
    true_tag = np.where(person < n_tags, np.char.add("T", person.astype(str)), "")
    rev = ids.tag_id != ""
    carrier = true_tag != ""
    recall = (rev & (ids.tag_id == true_tag)).sum() / max(carrier.sum(), 1)
    wrong = (rev & (ids.tag_id != true_tag)).sum()
    return recall, wrong


def test_synthetic_scene_rows_confidence_and_no_leak():
    sc = synthetic_matching(np.random.default_rng(0), n_people=10, n_tags=3, duration_s=30,
                            n_tracklets=40)
    # the paper's admissibility (no evidence minimum): short tracklets are revealed too
    ids = match(sc.tag_tracks, sc.tracklets, PARAMS, MatchingConfig(min_evidence=0.0))
    assert len(ids) == len(sc.tracklets)
    np.testing.assert_array_equal(ids.frame, sc.tracklets.frame)
    np.testing.assert_array_equal(ids.track_id, sc.tracklets.track_id)
    np.testing.assert_array_equal(ids.xyxy, sc.tracklets.xyxy)
    assert ((ids.confidence >= 0) & (ids.confidence <= 1)).all()
    assert (ids.confidence[ids.tag_id == ""] == 0).all()
    assert (ids.confidence[ids.tag_id != ""] > 0).all()
    recall, wrong = score(sc, ids, 3)
    assert recall > 0.85
    assert wrong == 0
    assert set(ids.extra["mask_reason"][ids.tag_id != ""]) == {""}
    # Revealed rows of one tracklet all carry the same tag.
    for k in np.unique(ids.track_id):
        assert len(set(ids.tag_id[(ids.track_id == k) & (ids.tag_id != "")])) <= 1
    # The default evidence minimum only ever masks more (never a wrong reveal).
    strict = match(sc.tag_tracks, sc.tracklets, PARAMS)
    r2, w2 = score(sc, strict, 3)
    assert w2 == 0 and 0.5 < r2 <= recall
    assert not ((strict.tag_id != "") & (strict.tag_id != ids.tag_id)).any()


def test_no_calibration_masks_everyone_and_empty_inputs():
    sc = synthetic_matching(np.random.default_rng(1), n_people=4, n_tags=2, duration_s=10,
                            n_tracklets=6)
    ids = match(sc.tag_tracks, sc.tracklets, None)
    assert (ids.tag_id == "").all()
    assert set(ids.extra["mask_reason"]) == {"no_calibration"}
    ids = match(TagTracks.empty(), sc.tracklets, PARAMS)
    assert (ids.tag_id == "").all()
    assert len(match(sc.tag_tracks, Tracklets.empty(), PARAMS)) == 0


def single_follow(rng, t_track, offset=(0.0, 0.0)):
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.1))})
    xy = noisy(rng, walk(t_track), 0.1) + np.asarray(offset)
    return tags, track_table({1: (t_track, xy)})


def test_too_young_tracklet_is_masked():
    rng = np.random.default_rng(2)
    cfg = MatchingConfig(min_common_moments=20, min_evidence=0.0)
    tags, tr = single_follow(rng, frame_times(5.0, 5.0 + 1.4))  # 15 frames
    ids = match(tags, tr, PARAMS, cfg)
    assert (ids.tag_id == "").all()
    assert set(ids.extra["mask_reason"]) == {"unassigned"}
    tags, tr = single_follow(rng, frame_times(5.0, 5.0 + 2.9))  # 30 frames
    assert (match(tags, tr, PARAMS, cfg).tag_id == "A").all()


def test_weak_evidence_is_masked_and_grows_with_the_moments():
    """The evidence ``n (c_th - c)`` must reach ``min_evidence``: a pair of cost ~1 needs
    ~60 moments for 30; a closer one fewer."""
    rng = np.random.default_rng(12)
    cfg = MatchingConfig(min_evidence=30.0)
    for secs, offset, revealed in ((3.0, 0.25, False), (9.0, 0.25, True), (4.0, 0.0, True)):
        tags, tr = single_follow(rng, frame_times(5.0, 5.0 + secs), offset=(0.0, offset))
        ids = match(tags, tr, PARAMS, cfg)
        assert (ids.tag_id == "A").all() == revealed, (secs, offset)
        assert ((ids.tag_id == "") | (ids.tag_id == "A")).all()
        if not revealed:
            assert set(ids.extra["mask_reason"]) == {"unassigned"}


def test_a_fragment_continuing_an_assigned_one_counts_its_chain_evidence():
    """One walker's track cut into a long and a short fragment: the short one alone is too
    weak, as the continuation of the long one (within ``chain_gap_s``) it is revealed;
    a fragment that starts too late is not."""
    rng = np.random.default_rng(13)
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    t1, t2 = frame_times(0.0, 10.0), frame_times(10.5, 12.5)
    xy = {k: noisy(rng, walk(t, vx=0.3), 0.1) + np.array([0.0, 0.1])
          for k, t in ((1, t1), (2, t2))}
    tr = track_table({1: (t1, xy[1]), 2: (t2, xy[2])})
    # the rules alone (the carrier model would follow the carrier across any gap)
    alone = match(tags, tr, PARAMS, MatchingConfig(chain_gap_s=0.0, carrier_hmm=None))
    chained = match(tags, tr, PARAMS, MatchingConfig(chain_gap_s=1.0, carrier_hmm=None))
    assert (alone.tag_id[tr.track_id == 1] == "A").all()
    assert (alone.tag_id[tr.track_id == 2] == "").all()
    assert (chained.tag_id == "A").all()
    late = track_table({1: (t1, xy[1]), 2: (t2 + 2.0, noisy(rng, walk(t2 + 2.0, vx=0.3), 0.1)
                                            + np.array([0.0, 0.1]))})
    ids = match(tags, late, PARAMS, MatchingConfig(chain_gap_s=1.0, carrier_hmm=None))
    assert (ids.tag_id[late.track_id == 2] == "").all()


def test_cost_above_c_th_is_masked():
    rng = np.random.default_rng(3)
    tags, tr = single_follow(rng, frame_times(2.0, 12.0), offset=(0.0, 1.0))
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id == "").all()
    tags, tr = single_follow(rng, frame_times(2.0, 12.0))
    assert (match(tags, tr, PARAMS).tag_id == "A").all()


def test_tag_whose_readings_stop_masks_its_tracklet_after_max_tag_gap():
    rng = np.random.default_rng(4)
    tu = uwb_times(0, 10)  # the tag goes silent at t = 10
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.1))})
    tf = frame_times(0, 20)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.1))})
    cfg = MatchingConfig(max_tag_gap_s=1.0)
    ids = match(tags, tr, PARAMS, cfg)
    late = tf > 10.0 + 1.0 + 1e-9
    assert (ids.tag_id[~late] == "A").all()
    assert (ids.tag_id[late] == "").all()
    assert set(ids.extra["mask_reason"][late]) == {"tag_stale"}


def test_predicted_only_rows_do_not_count_as_readings():
    rng = np.random.default_rng(5)
    tu = uwb_times(0, 20)
    xy = noisy(rng, walk(tu), 0.1)
    tags = tag_table({"A": (tu, xy)})
    used = (tu <= 10.0).astype(float)  # the tracker keeps predicting, nothing is measured
    tags = TagTracks(tags.t_s, tags.tag_id, tags.xyz_world_m, tags.cov_xy_m2, tags.nlos,
                     extra={"used": used})
    tf = frame_times(0, 20)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.1))})
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id[tf > 11.0 + 1e-9] == "").all()
    assert (ids.tag_id[tf <= 11.0] == "A").all()


def _uncertain_after(tags: TagTracks, t0: float, var_m2: float) -> TagTracks:
    cov = tags.cov_xy_m2.copy()
    cov[tags.t_s > t0] = np.eye(2) * var_m2
    return TagTracks(tags.t_s, tags.tag_id, tags.xyz_world_m, cov, tags.nlos, extra=tags.extra)


@pytest.mark.parametrize("var_m2,shown", [(2.5, True), (4.0, False)])
def test_tag_stale_counts_measured_readings_up_to_stale_u_factor_u_th(var_m2, shown):
    """Readings that go on but are uncertain (beyond u_th, so no moment counts) keep the
    tag alive up to stale_u_factor * u_th (3.0 here); beyond it the tag is stale."""
    rng = np.random.default_rng(14)
    tu = uwb_times(0, 20)
    tags = _uncertain_after(tag_table({"A": (tu, noisy(rng, walk(tu), 0.1))}), 10.0, var_m2)
    tf = frame_times(0, 20)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.1))})
    ids = match(tags, tr, PARAMS, MatchingConfig(stale_u_factor=2.0))
    late = tf > 11.0 + 1e-9
    assert (ids.tag_id[tf <= 10.0] == "A").all()
    assert (ids.tag_id[late] == "A").all() == shown
    if not shown:
        assert set(ids.extra["mask_reason"][late]) == {"tag_stale"}
    # With the moments' own threshold (factor 1) the first case is stale too.
    ids1 = match(tags, tr, PARAMS, MatchingConfig(stale_u_factor=1.0))
    assert (ids1.tag_id[late] == "").all()
    # None: any measured reading keeps the tag alive.
    assert (match(tags, tr, PARAMS, MatchingConfig(stale_u_factor=None)).tag_id[late]
            == "A").all()


def test_two_tags_equally_near_one_tracklet_is_masked():
    rng = np.random.default_rng(6)
    tu = uwb_times(0, 20)
    path = walk(tu)
    tags = tag_table({"A": (tu, noisy(rng, path, 0.05)), "B": (tu + 0.1, noisy(rng, path, 0.05))})
    tf = frame_times(1, 19)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.05))})
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id == "").all()
    assert set(ids.extra["mask_reason"]) == {"tag_rival"}


def test_someone_walking_with_the_carrier_makes_both_masked():
    rng = np.random.default_rng(7)
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))})
    tf = frame_times(1, 19)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.05)),
                      2: (tf, noisy(rng, walk(tf, y0=0.1), 0.05))})
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id == "").all()
    # The same two, but the second walks 2 m away: the carrier is revealed.
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.05)),
                      2: (tf, noisy(rng, walk(tf, y0=2.0), 0.05))})
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id[ids.track_id == 1] == "A").all()
    assert (ids.tag_id[ids.track_id == 2] == "").all()


def test_alternative_lead_counts_clear_separation_and_penalises_being_behind():
    # frame 0: tracklet 0 at 0.5, 1 at 2.0; frame 1: 0.9 and 1.0; frame 2: 0 alone at 0.2.
    f = np.array([0, 0, 1, 1, 2])
    c = np.array([0, 1, 0, 1, 0])
    d = np.array([0.5, 2.0, 0.9, 1.0, 0.2])
    lead = alternative_lead(f, c, d, 3, cap=1.5, ratio=1.25, floor=1.0)
    # 0: (1.5 - 1.25) + 0 (1.0 is not clearly behind 0.9) + (1.5 - 1.25) = 0.5
    # 1: (0.5 - 2.0) + (0.9 - 1.0) = -1.6; 2: no moment.
    np.testing.assert_allclose(lead, [0.5, -1.6, 0.0])


def test_alternative_lead_equals_a_moment_by_moment_count_with_ties_and_any_order():
    def brute(f, c, d, n, cap, ratio, floor):
        out = np.zeros(n)
        for k in range(len(d)):
            others = [d[j] for j in range(len(d)) if f[j] == f[k] and j != k]
            alt = min(min(others, default=np.inf), cap)
            gain = alt - ratio * max(d[k], floor)
            out[c[k]] += gain if gain > 0 else (alt - d[k] if alt < d[k] else 0.0)
        return out

    for seed in range(6):
        rng = np.random.default_rng(seed)
        m = 150
        f = rng.integers(0, 25, m)
        if seed % 2:
            f = np.sort(f)
        c = rng.integers(0, 12, m)
        d = np.round(rng.random(m) * 3.0, 1)  # ties
        np.testing.assert_allclose(alternative_lead(f, c, d, 12, 1.5, 1.25, 1.0),
                                   brute(f, c, d, 12, 1.5, 1.25, 1.0))


@pytest.mark.parametrize("online", [False, True])
def test_a_bystander_beside_the_carrier_for_a_while_is_no_rival_of_a_clear_lead(online):
    rng = np.random.default_rng(21)
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))})
    tf = frame_times(0, 20)
    tb = frame_times(12, 15)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.05)),
                      2: (tb, noisy(rng, walk(tb, y0=0.1), 0.05))})
    run = match_online if online else match
    beside = (tr.track_id == 1) & (tr.t_s >= 12.5) & (tr.t_s <= 15.0)
    ids = run(tags, tr, PARAMS, MatchingConfig())
    assert (ids.tag_id[beside] == "A").all()
    assert (ids.tag_id[tr.track_id == 2] == "").all()
    off = run(tags, tr, PARAMS, MatchingConfig(alternative_margin=None, carrier_hmm=None))
    assert (off.tag_id[beside] == "").all()
    assert set(off.extra["mask_reason"][beside]) == {"tracklet_rival"}


def test_moment_near_another_tag_is_masked_only_there():
    rng = np.random.default_rng(8)
    tu = uwb_times(0, 20)
    a = walk(tu)
    b = walk(tu, y0=4.0)
    close = (tu >= 9.0) & (tu <= 11.0)
    b[close] = a[close]  # B meets A for two seconds
    tags = tag_table({"A": (tu, noisy(rng, a, 0.05)), "B": (tu, noisy(rng, b, 0.05))})
    tf = frame_times(0, 20)
    tr = track_table({1: (tf, noisy(rng, walk(tf), 0.05))})
    ids = match(tags, tr, PARAMS, MatchingConfig(check_moment_ambiguity=True))
    meet = (tf >= 9.3) & (tf <= 10.7)
    assert (ids.tag_id[meet] == "").all()
    assert set(ids.extra["mask_reason"][meet]) == {"moment_ambiguous"}
    far = (tf < 8.0) | (tf > 12.0)
    assert (ids.tag_id[far] == "A").all()
    off = match(tags, tr, PARAMS)  # the rule is off by default
    assert (off.tag_id == "A").all()


def test_two_carriers_with_fragmented_tracks_and_a_bystander():
    rng = np.random.default_rng(9)
    tu = uwb_times(0, 30)
    a, b = walk(tu, vx=0.8), walk(tu, y0=3.0, vx=0.8)
    tags = tag_table({"A": (tu, noisy(rng, a, 0.1)), "B": (tu + 0.07, noisy(rng, b, 0.1))})
    parts = {}
    for k, (t0, t1, y0) in enumerate([(0, 9.5, 0.0), (10, 30, 0.0), (0, 14.5, 3.0),
                                      (15, 30, 3.0), (0, 30, 6.0)]):
        tf = frame_times(t0, t1)
        parts[k + 1] = (tf, noisy(rng, walk(tf, y0=y0, vx=0.8), 0.1))
    ids = match(tags, track_table(parts), PARAMS)
    got = {k: set(ids.tag_id[ids.track_id == k]) for k in parts}
    assert got == {1: {"A"}, 2: {"A"}, 3: {"B"}, 4: {"B"}, 5: {""}}


@pytest.mark.parametrize("solver", ["auto", "lp_first", "milp"])
def test_solvers_agree(solver):
    sc = synthetic_matching(np.random.default_rng(11), n_people=12, n_tags=4, duration_s=30,
                            n_tracklets=60)
    ref = match(sc.tag_tracks, sc.tracklets, PARAMS)
    ids = match(sc.tag_tracks, sc.tracklets, PARAMS, MatchingConfig(solver=solver))
    np.testing.assert_array_equal(ids.tag_id, ref.tag_id)


def test_a_chain_links_only_a_fragment_that_starts_where_the_last_one_ended():
    """Two fragments of the same tag, the second within ``chain_gap_s`` of the first but
    starting 3 m from where the first one's last position was (the first track's end
    drifted onto someone else): no chain, so the short second fragment alone is too weak;
    without the spatial gate it is chained."""
    rng = np.random.default_rng(21)
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    t1, t2 = frame_times(0.0, 10.0), frame_times(10.5, 12.5)
    xy1 = noisy(rng, walk(t1, vx=0.3), 0.1)
    xy1[-1] += np.array([0.0, 3.0])
    xy2 = noisy(rng, walk(t2, vx=0.3), 0.1)
    tr = track_table({1: (t1, xy1), 2: (t2, xy2)})
    gated = match(tags, tr, PARAMS, MatchingConfig(chain_gap_s=1.0, min_common_moments=10,
                                                   carrier_hmm=None))
    open_ = match(tags, tr, PARAMS, MatchingConfig(chain_gap_s=1.0, min_common_moments=10,
                                                  chain_jump_m=np.inf, carrier_hmm=None))
    assert (gated.tag_id[tr.track_id == 1] == "A").mean() > 0.9
    assert (gated.tag_id[tr.track_id == 2] == "").all()
    assert (open_.tag_id[tr.track_id == 2] == "A").all()
    # the second fragment is the carrier's (the tag follows it): the carrier model links
    # it to the first from the first one's last half second, not its last row alone
    model = {w: match(tags, tr, PARAMS, MatchingConfig(
        chain_gap_s=1.0, min_common_moments=10, carrier_hmm=CarrierHmmConfig(link_window_s=w)))
        for w in (0.0, 2.0)}
    assert (model[0.0].tag_id[tr.track_id == 2] == "").all()
    assert (model[2.0].tag_id[tr.track_id == 2] == "A").mean() > 0.3


def test_a_passer_by_far_from_the_tag_most_of_the_time_is_no_rival():
    """The carrier is seen for 3 s, while someone else walks right beside them; that one
    is seen for 20 s, far from the tag the other 17: as close as the carrier over the
    common moments, but their whole cost rules them out as the carrier
    (``rival_cost_factor``); counted as a rival, they mask the carrier."""
    rng = np.random.default_rng(9)
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))}, sigma=0.3)
    tf = frame_times(0, 20)
    tc = tf[np.abs(tf - 10.0) <= 1.5]
    away = np.where(np.abs(tf - 10.0) <= 1.5, 0.2, 4.0)
    other = walk(tf) + np.column_stack([np.zeros_like(tf), away])
    tr = track_table({1: (tc, noisy(rng, walk(tc), 0.05)), 2: (tf, noisy(rng, other, 0.05))})
    pos = MatchingConfig(velocity_sd_mps=None)  # (the passer-by's jumps aside)
    ids = match(tags, tr, PARAMS, pos)
    assert (ids.tag_id[tr.track_id == 1] == "A").all()
    assert (ids.tag_id[tr.track_id == 2] == "").all()
    strict = match(tags, tr, PARAMS, MatchingConfig(velocity_sd_mps=None,
                                                    rival_cost_factor=None, carrier_hmm=None))
    assert (strict.tag_id == "").all()
    assert set(strict.extra["mask_reason"][tr.track_id == 1]) == {"tracklet_rival"}
    with pytest.raises(ValueError, match="rival_cost_factor"):
        MatchingConfig(rival_cost_factor=0.0)


def test_offline_a_short_fragment_before_a_long_one_counts_the_chain_after_it():
    """Offline the chain runs both ways: the walker's track starts as a short fragment (too
    weak alone) and goes on as a long one; the short one is revealed as the start of the
    long one's chain. Without chains it stays masked."""
    rng = np.random.default_rng(17)
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    t1, t2 = frame_times(0.0, 2.5), frame_times(3.0, 13.0)
    tr = track_table({k: (t, noisy(rng, walk(t, vx=0.3), 0.1) + np.array([0.0, 0.1]))
                      for k, t in ((1, t1), (2, t2))})
    alone = match(tags, tr, PARAMS, MatchingConfig(chain_gap_s=0.0))
    chained = match(tags, tr, PARAMS)
    assert (alone.tag_id[tr.track_id == 1] == "").all()
    assert (alone.tag_id[tr.track_id == 2] == "A").all()
    assert (chained.tag_id == "A").all()


def _chain_case():
    # fragments 0 -> {1, 2} (two could continue 0), 3 -> 4 (one each way); all plausible
    start = np.array([0.0, 10.5, 10.6, 20.0, 30.5])
    end = np.array([10.0, 13.0, 13.0, 30.0, 33.0])
    ev = np.array([[50.0, 10.0, 12.0, 40.0, 8.0]])
    return ev, np.ones_like(ev, bool), start, end


def test_chain_evidence_unique_links_only():
    """With ``unique`` a link counts only where neither side has another plausible
    candidate: 1 and 2 could both continue 0, so neither gets 0's evidence; 4 continues 3
    alone. Without it the best predecessor always counts."""
    ev, ok, start, end = _chain_case()
    loose = chain_evidence(ev, ok, start, end, 1.0)
    strict = chain_evidence(ev, ok, start, end, 1.0, unique=True)
    np.testing.assert_allclose(loose[0], [50, 60, 62, 40, 48])
    np.testing.assert_allclose(strict[0], [50, 10, 12, 40, 48])
    # a fragment that is not plausible takes no part: 2 out, so 0 -> 1 is unique again
    ok2 = ok.copy()
    ok2[0, 2] = False
    strict2 = chain_evidence(ev, ok2, start, end, 1.0, unique=True)
    np.testing.assert_allclose(strict2[0, :2], [50, 60])
    assert strict2[0, 2] == ev[0, 2]


def test_chain_evidence_both_ways_counts_what_follows():
    """``both_ways``: the best chain through each fragment, so 3 also gets 4's evidence;
    a negative part beyond the fragment itself counts as 0."""
    ev, ok, start, end = _chain_case()
    both = chain_evidence(ev, ok, start, end, 1.0, unique=True, both_ways=True)
    np.testing.assert_allclose(both[0], [50, 10, 12, 48, 48])
    ev2 = ev.copy()
    ev2[0, 4] = -5.0
    both2 = chain_evidence(ev2, ok, start, end, 1.0, unique=True, both_ways=True)
    np.testing.assert_allclose(both2[0, 3:], [40, 35])


def test_chain_sums_add_up_each_unambiguous_chain():
    """0 -> {1, 2} is ambiguous (no link), 3 -> 4 -> 5 a chain of three: its fragments
    share one sum, negative values included; a fragment that is not plausible keeps its
    own value and cuts the chain; the other fragments stay alone."""
    start = np.array([0.0, 10.5, 10.6, 20.0, 30.5, 40.2])
    end = np.array([10.0, 13.0, 13.0, 30.0, 40.0, 50.0])
    val = np.array([[5.0, -1.0, 2.0, 3.0, -4.0, 6.0]])
    ok = np.ones_like(val, bool)
    np.testing.assert_allclose(chain_sums(val, chain_labels(ok, start, end, 1.0))[0],
                               [5, -1, 2, 5, 5, 5])
    ok2 = ok.copy()
    ok2[0, 4] = False
    np.testing.assert_allclose(chain_sums(val, chain_labels(ok2, start, end, 1.0))[0],
                               [5, -1, 2, 3, -4, 6])
    # per tag: a second tag for which only 1 could continue 0
    val2 = np.vstack([val, val])
    ok3 = np.vstack([ok, ok])
    ok3[1, 2] = False
    got = chain_sums(val2, chain_labels(ok3, start, end, 1.0))
    np.testing.assert_allclose(got[1, :3], [4, 4, 2])
    np.testing.assert_allclose(got[0], [5, -1, 2, 5, 5, 5])


def test_a_bystander_beside_a_fragment_of_a_clear_carrier_is_no_rival_of_its_chain():
    """The carrier's track is cut at 14 s; a bystander walks beside them from 15 to 18 s.
    The second fragment alone has too little lead to outweigh the bystander (masked as
    ``tracklet_rival`` with ``chain_lead`` off), but with the first fragment it continues
    (one person's track, cut) the carrier stayed clearly closest to the tag: revealed."""
    rng = np.random.default_rng(23)
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))})
    t1, t2, tb = frame_times(0, 13.9), frame_times(14, 20), frame_times(15, 18)
    tr = track_table({1: (t1, noisy(rng, walk(t1), 0.05)),
                      2: (t2, noisy(rng, walk(t2), 0.05)),
                      3: (tb, noisy(rng, walk(tb, y0=0.1), 0.05))})
    beside = (tr.track_id == 2) & (tr.t_s >= 15.0) & (tr.t_s <= 18.0)
    off = match(tags, tr, PARAMS, MatchingConfig(chain_lead=False, carrier_hmm=None))
    assert set(off.extra["mask_reason"][beside]) == {"tracklet_rival"}
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id[(tr.track_id == 1) | (tr.track_id == 2)] == "A").all()
    assert (ids.tag_id[tr.track_id == 3] == "").all()
    # no chain without the link (a gap beyond chain_gap_s): the fragment is judged alone
    far = match(tags, tr, PARAMS, MatchingConfig(chain_gap_s=0.05, carrier_hmm=None))
    assert set(far.extra["mask_reason"][beside]) == {"tracklet_rival"}


def chain_links(start: np.ndarray, end: np.ndarray, *gate) -> np.ndarray:
    """(J, J) bool: ``links[p, j]`` from :func:`chain_link_pairs`."""
    links = np.zeros((len(start), len(start)), bool)
    p, j = chain_link_pairs(start, end, *gate)
    links[p, j] = True
    return links


def test_chain_links_match_their_definition():
    """The sorted search finds exactly the pairs of the definition (gap in (0, gap_s],
    jump within ``jump_m + speed * gap``, no position: no link)."""
    rng = np.random.default_rng(5)
    J = 60
    start = rng.uniform(0, 30, J)
    end = start + rng.uniform(0.1, 5, J)
    first, last = rng.uniform(0, 4, (J, 2)), rng.uniform(0, 4, (J, 2))
    first[rng.random(J) < 0.1] = np.nan
    links = chain_links(start, end, 1.0, first, last, 1.0, 1.5)
    gap = start[None, :] - end[:, None]
    d = np.linalg.norm(last[:, None] - first[None], axis=2)
    with np.errstate(invalid="ignore"):
        want = (gap > 0) & (gap <= 1.0) & (d <= 1.0 + 1.5 * gap)
    np.fill_diagonal(want, False)
    np.testing.assert_array_equal(links, want)
    assert links.any() and not links.all()


def test_chain_evidence_a_weak_fragment_leans_only_on_a_strong_one_after_it():
    """With ``anchor`` the fragments after a fragment count only where one of them is
    strong on its own: 3 -> 4 with 4 weak (8) gives 3 nothing from 4; with 4 strong it
    does. What came before always counts."""
    ev, ok, start, end = _chain_case()
    both = chain_evidence(ev, ok, start, end, 1.0, unique=True, both_ways=True, anchor=30.0)
    np.testing.assert_allclose(both[0], [50, 10, 12, 40, 48])
    ev2 = ev.copy()
    ev2[0, 4] = 35.0
    both2 = chain_evidence(ev2, ok, start, end, 1.0, unique=True, both_ways=True, anchor=30.0)
    np.testing.assert_allclose(both2[0, 3:], [75, 75])
    # anchored further down the chain: 5 -> 6 -> 7, only 7 strong
    start3 = np.array([0.0, 5.5, 11.0])
    end3 = np.array([5.0, 10.5, 15.0])
    ev3 = np.array([[5.0, 6.0, 40.0]])
    ok3 = np.ones_like(ev3, bool)
    got = chain_evidence(ev3, ok3, start3, end3, 1.0, unique=True, both_ways=True, anchor=30.0)
    np.testing.assert_allclose(got[0], [51, 51, 51])
    ev3[0, 2] = 20.0
    got = chain_evidence(ev3, ok3, start3, end3, 1.0, unique=True, both_ways=True, anchor=30.0)
    np.testing.assert_allclose(got[0], [5, 11, 31])


def beside_and_far(rng):
    """A tag walking for 20 s; 4 s of it (5-9 s) one person 0.25 m beside it (track 1) and
    another 1.5 m away (track 2). Returns the tag table, the tracks, their times and
    track 1's positions."""
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.5), 0.05))})
    tf = frame_times(5.0, 9.0)
    near = noisy(rng, walk(tf, vx=0.5), 0.05) + np.array([0.0, 0.25])
    far = noisy(rng, walk(tf, vx=0.5), 0.05) + np.array([0.0, 1.5])
    return tags, track_table({1: (tf, near), 2: (tf, far)}), tf, near


def test_a_short_track_far_closer_than_everyone_else_present_is_admitted_by_its_lead():
    """4 s beside the tag is too little evidence on its own (``min_evidence``), but another
    person walking 1.5 m away the whole time cannot be the carrier: the lead over them
    (``lead_admit``) admits the pair. The other person is never shown; without the rule
    the carrier stays masked; alone in the scene (no one to be told apart from) the same
    track stays masked too."""
    tags, tr, tf, near = beside_and_far(np.random.default_rng(23))
    on = match(tags, tr, PARAMS)
    off = match(tags, tr, PARAMS, MatchingConfig(lead_admit=None, carrier_hmm=None))
    assert (on.tag_id[tr.track_id == 1] == "A").all()
    assert (on.tag_id[tr.track_id == 2] == "").all()
    assert (off.tag_id == "").all()
    alone = track_table({1: (tf, near)})
    assert (match(tags, alone, PARAMS).tag_id == "").all()


def test_a_lead_without_anyone_else_in_the_frame_counts_nothing_when_asked():
    """``count_alone=False``: a moment with no other tracklet adds nothing to the lead."""
    frame = np.array([0, 1, 1, 2])
    col = np.array([0, 0, 1, 0])
    dist = np.array([0.5, 0.5, 2.5, 0.5])
    with_alone = alternative_lead(frame, col, dist, 2, 3.0, 1.25, 1.0)
    without = alternative_lead(frame, col, dist, 2, 3.0, 1.25, 1.0, count_alone=False)
    np.testing.assert_allclose(with_alone[0], 1.75 + 1.25 + 1.75)
    np.testing.assert_allclose(without[0], 1.25)


def test_online_a_young_track_far_closer_than_everyone_else_is_admitted_by_its_lead():
    """Online, 4 s beside the tag (too little evidence on its own) while another person
    walks 1.5 m away: the lead (``lead_admit``) admits the carrier before the evidence
    would; the other person is never shown."""
    tags, tr, _, _ = beside_and_far(np.random.default_rng(29))
    on = match_online(tags, tr, PARAMS)
    off = match_online(tags, tr, PARAMS, MatchingConfig(lead_admit=None))
    shown_on = on.tag_id[tr.track_id == 1] == "A"
    assert shown_on.any() and (on.tag_id[tr.track_id == 2] == "").all()
    assert (off.tag_id[tr.track_id == 1] == "A").sum() < shown_on.sum()
    assert ((off.tag_id == "") | (tr.track_id == 1)).all()


def test_online_a_track_picked_up_again_after_a_gap_is_masked_until_rechecked():
    """Online, a revealed track that missed more than ``reacquire_gap_s`` of frames may
    have been picked up on someone else: its rows stay masked (``tag_away``) for
    ``away_window_s`` after it is seen again, then are revealed as before. Without the
    rule they are revealed at once."""
    rng = np.random.default_rng(31)
    tu = uwb_times(0, 30)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.3), 0.05))})
    tf = frame_times(0.0, 20.0)
    tf = tf[(tf < 12.0) | (tf >= 13.0)]  # a 1 s gap
    tr = track_table({1: (tf, noisy(rng, walk(tf, vx=0.3), 0.05) + np.array([0.0, 0.1]))})
    ids = match_online(tags, tr, PARAMS)
    t = tr.t_s
    after = (t >= 13.0) & (t < 13.0 + MatchingConfig().away_window_s - 1e-6)
    assert (ids.tag_id[(t > 8.0) & (t < 12.0)] == "A").all()
    assert (ids.tag_id[after] == "").all()
    assert set(ids.extra["mask_reason"][after]) == {"tag_away"}
    assert (ids.tag_id[t >= 14.5] == "A").all()
    loose = match_online(tags, tr, PARAMS, MatchingConfig(reacquire_gap_s=None))
    assert (loose.tag_id[after] == "A").all()


def test_chain_links_are_exact_at_the_gap_on_a_frame_grid():
    """On a 30 fps clock, fragments that start 29-31 frames after another ended (around
    ``gap_s`` = 1 s) are linked exactly as ``0 < start - end <= gap_s`` says, whatever
    the rounding of ``end + gap_s`` (for some of these ``start <= end + 1.0`` and
    ``start - end <= 1.0`` disagree)."""
    t = np.round(np.arange(0, 60, 1 / 30), 6)
    n = 200
    end = np.concatenate([t[:n]] * 3)
    start = np.concatenate([t[k:k + n] for k in (29, 30, 31)])
    links = chain_links(start, end, 1.0)
    gap = start[None, :] - end[:, None]
    want = (gap > 0) & (gap <= 1.0)
    np.fill_diagonal(want, False)
    naive = (start[None, :] > end[:, None]) & (start[None, :] <= end[:, None] + 1.0)
    np.fill_diagonal(naive, False)
    assert (naive != want).any()  # the case this guards against occurs here
    np.testing.assert_array_equal(links, want)


def test_chain_evidence_unique_when_two_could_precede_one():
    """Two plausible fragments end where one starts: neither link counts with ``unique``
    (which of the two is the carrier's?); without it the better one does."""
    start = np.array([0.0, 0.2, 10.5])
    end = np.array([10.0, 10.1, 13.0])
    ev = np.array([[50.0, 40.0, 10.0]])
    ok = np.ones_like(ev, bool)
    np.testing.assert_allclose(chain_evidence(ev, ok, start, end, 1.0)[0], [50, 40, 60])
    np.testing.assert_allclose(chain_evidence(ev, ok, start, end, 1.0, unique=True)[0],
                               [50, 40, 10])


@pytest.mark.parametrize("kw", [{"lead_admit": 0.0}, {"lead_admit": float("nan")},
                                {"lead_admit_cap": 0.0}, {"reacquire_gap_s": -1.0},
                                {"reacquire_gap_s": float("nan")}, {"rival_span_s": -0.1},
                                {"rival_span_s": float("inf")}])
def test_new_matching_settings_are_validated(kw):
    with pytest.raises(ValueError):
        MatchingConfig(**kw)


@pytest.mark.parametrize("seed", range(12))
def test_away_rows_match_their_definition(seed):
    """The centred window of each row, by brute force on frame indices (exact): same
    tracklet, at most half_s away (inclusive), the valid moments' mean distance above the
    limit. Frame times k / fps are not exact in binary, so rows exactly half_s apart test
    the boundary."""
    rng = np.random.default_rng(seed)
    R, J, K = 400, 7, 2
    fps = [10.0, 20.0, 30.0, 7.0][seed % 4]
    k = rng.integers(3, int(20 * fps), R)
    t = k / fps
    track = rng.integers(0, J, R)
    tag_of_track = rng.integers(-1, K, J)
    row_tag = tag_of_track[track]
    dist = rng.exponential(1.5, (K, R))
    dist[rng.random((K, R)) < 0.3] = np.nan
    half_frames = int(0.5 * fps)
    half_s = half_frames / fps
    got = away_rows(t, track, row_tag, dist, half_s, 2.0)
    for i in range(R):
        if row_tag[i] < 0:
            assert not got[i]
            continue
        near = (track == track[i]) & (np.abs(k - k[i]) <= half_frames)
        d = dist[row_tag[i], near]
        d = d[np.isfinite(d)]
        assert got[i] == (len(d) > 0 and d.mean() > 2.0), i


def test_offline_a_track_that_switched_people_is_masked_after_the_switch():
    """A track follows the carrier for 30 s and then, for 3 s, a person 1 m beside: the
    tracklet as a whole still fits the tag, but the rows after the switch are masked
    (``tag_away``) offline; without ``away_factor_offline`` they would be shown."""
    rng = np.random.default_rng(8)
    tu = uwb_times(0, 34)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))})
    tf = frame_times(0.0, 33.0)
    xy = noisy(rng, walk(tf), 0.05)
    switched = tf > 30.0
    xy[switched, 1] += 1.0
    tr = track_table({1: (tf, xy)})
    ids = match(tags, tr, PARAMS, MatchingConfig())
    reason = ids.extra["mask_reason"]
    assert (ids.tag_id[tf < 29.4] == "A").all()
    assert (ids.tag_id[tf > 30.6] == "").all()
    assert set(reason[tf > 30.6]) == {"tag_away"}
    off = match(tags, tr, PARAMS, MatchingConfig(away_factor_offline=None))
    assert (off.tag_id[switched] == "A").all()
    with pytest.raises(ValueError, match="away_factor_offline"):
        MatchingConfig(away_factor_offline=0.0)


def _cut_carrier_with_bystander(t_end: float, bystander_end: float, cuts_until: float,
                                offset_m: float, coasting: int | None = None):
    """Tag A (read to ``t_end``) on a carrier whose track is cut every 1.8 s (1.4 s
    fragments, ids 10, 11, ...; fragment ``coasting`` misses 0.45-0.95 s of its rows)
    until ``cuts_until``, and a bystander (track 1) walking ``offset_m`` beside the
    carrier to ``bystander_end``."""
    rng = np.random.default_rng(5)
    tu = uwb_times(0, t_end)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))})
    tracks = {}
    for k, t0 in enumerate(np.arange(0.0, cuts_until, 1.8)):
        tf = frame_times(t0, t0 + 1.4)
        if k == coasting:
            tf = tf[(tf < t0 + 0.45) | (tf > t0 + 0.95)]
        tracks[10 + k] = (tf, noisy(rng, walk(tf), 0.05))
    tb = frame_times(0, bystander_end)
    tracks[1] = (tb, noisy(rng, walk(tb, y0=offset_m), 0.05))
    return tags, tracks, track_table(tracks)


def test_offline_a_bystander_is_not_shown_in_the_carriers_short_gaps():
    # The carrier's track is cut every 1.8 s (fragments too young to judge, 0.4 s gaps),
    # and one fragment misses 0.5 s in its middle (no rows: the track coasts); someone
    # walks 0.3 m beside the carrier throughout and gets the tag. Beside a fragment they
    # are masked as its rival; in the gaps the carrier is still there.
    tags, tracks, tr = _cut_carrier_with_bystander(24.0, 23.0, 22.0, 0.3, coasting=5)
    bystander = tr.track_id == 1
    t5 = tracks[15][0]
    missed = bystander & (tr.t_s > t5[0]) & (tr.t_s < t5[-1]) & ~np.isin(tr.t_s, t5)
    between = bystander & ~np.any([(tr.t_s >= v[0][0]) & (tr.t_s <= v[0][-1])
                                   for k, v in tracks.items() if k >= 10], axis=0)
    assert missed.sum() == 5 and between.sum() > 30
    ids = match(tags, tr, PARAMS, MatchingConfig())
    assert (ids.tag_id == "").all()
    assert set(ids.extra["mask_reason"][bystander]) == {"tracklet_rival"}
    # Rivals only at the frames where their track has a row: shown in every gap.
    old = match(tags, tr, PARAMS, MatchingConfig(rival_span_s=None))
    assert (old.tag_id[missed | between] == "A").all()
    assert (old.tag_id[bystander & ~(missed | between)] == "").all()
    # Over the rivals' spans only: the missed frames masked, the gaps between them not.
    span = match(tags, tr, PARAMS, MatchingConfig(rival_span_s=0.0))
    assert (span.tag_id[missed] == "").all() and (span.tag_id[between] == "A").all()


def test_online_a_masked_rival_stays_masked_for_rival_hold_s():
    # Someone 0.15 m beside the carrier throughout gets the tag; the carrier's track is cut
    # every 1.8 s (fragments too young to judge) until they leave the view at 15.8 s.
    tags, tracks, tr = _cut_carrier_with_bystander(20.0, 20.0, 14.5, 0.15)
    last = max(v[0][-1] for k, v in tracks.items() if k >= 10)
    bystander = tr.track_id == 1

    def first_shown(**kw):
        ids = match_online(tags, tr, PARAMS, MatchingConfig(**kw))
        shown = bystander & (ids.tag_id == "A")
        assert shown.any()
        return ids, float(tr.t_s[shown].min())

    # the last fragment counts as a rival for chain_gap_s (1 s) after it ends, and the
    # bystander stays masked for rival_hold_s (1 s) after that
    assert first_shown()[1] >= last + 1.95
    assert first_shown(rival_hold_s=None)[1] < last + 1.5
    # without rival_persists the rivals lapse in the gaps between the fragments: with the
    # hold a row is shown exactly where it was without it and no rival had counted for
    # 1 s (the frames masked as tracklet_rival without the hold)
    ids, _ = first_shown(rival_persists=False)
    old, _ = first_shown(rival_persists=False, rival_hold_s=None)
    t = tr.t_s[bystander]
    rival_t = np.where(old.extra["mask_reason"][bystander] == "tracklet_rival", t, -np.inf)
    since = t - np.maximum.accumulate(rival_t)
    old_shown = old.tag_id[bystander] == "A"
    shown = ids.tag_id[bystander] == "A"
    np.testing.assert_array_equal(shown, old_shown & (since >= 1.0 - 1e-9))
    assert 0 < shown.sum() < old_shown.sum()
    held = old_shown & ~shown
    assert set(ids.extra["mask_reason"][bystander][held]) == {"tracklet_rival"}
