"""Online matching: strictly causal, never revised, incremental sums equal a fresh count."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.io.calibration import MatchingParams
from optincam.io.tables import TagTracks, Tracklets
from optincam.matching.costs import compute_costs
from optincam.matching.matcher import MatchingConfig, OnlineMatcher, match, match_online
from optincam.matching.synthetic import synthetic_matching

PARAMS = MatchingParams(c_th=1.5, u_th=1.5)


@pytest.fixture(scope="module")
def scene():
    return synthetic_matching(np.random.default_rng(21), n_people=10, n_tags=3,
                              duration_s=30, n_tracklets=35)


def cut(sc, T):
    return sc.tag_tracks.select(sc.tag_tracks.t_s <= T), sc.tracklets.select(
        sc.tracklets.t_s <= T)


@pytest.mark.parametrize("delay", [0.0, 0.7])
def test_strictly_causal_truncation_and_future_changes(scene, delay):
    cfg = MatchingConfig(online_window_s=10.0)
    full = match_online(scene.tag_tracks, scene.tracklets, PARAMS, cfg, delay_s=delay)
    rng = np.random.default_rng(0)
    for T in (6.0, 13.37, 21.0):
        tags, tr = cut(scene, T)
        part = match_online(tags, tr, PARAMS, cfg, delay_s=delay)
        decided = tr.t_s + delay <= T
        ref = full.select(scene.tracklets.t_s <= T)
        np.testing.assert_array_equal(part.tag_id[decided], ref.tag_id[decided])
        np.testing.assert_array_equal(part.confidence[decided], ref.confidence[decided])
        # Changing everything after T (tags jump, tracklets move) changes nothing before.
        tt = scene.tag_tracks
        late = tt.t_s > T
        xyz = tt.xyz_world_m.copy()
        xyz[late, :2] += rng.normal(0, 3.0, (late.sum(), 2))
        tags2 = TagTracks(tt.t_s, tt.tag_id, xyz, tt.cov_xy_m2, tt.nlos)
        tr0 = scene.tracklets
        xy = tr0.xy_world_m.copy()
        xy[tr0.t_s > T] = rng.uniform(0, 10, ((tr0.t_s > T).sum(), 2))
        tr2 = Tracklets(tr0.frame, tr0.t_s, tr0.track_id, tr0.xyxy, tr0.score, xy,
                        ground_cov_m2=tr0.ground_cov_m2)
        other = match_online(tags2, tr2, PARAMS, cfg, delay_s=delay)
        keep = tr0.t_s + delay <= T
        np.testing.assert_array_equal(other.tag_id[keep], full.tag_id[keep])


def test_stepwise_decisions_are_final_and_equal_the_replay(scene):
    cfg = MatchingConfig(online_window_s=10.0)
    full = match_online(scene.tag_tracks, scene.tracklets, PARAMS, cfg)
    om = OnlineMatcher(PARAMS, cfg)
    tt, tr = scene.tag_tracks, scene.tracklets
    written: dict[int, np.ndarray] = {}
    prev = -np.inf
    for f in np.unique(tr.frame):
        rows = tr.select(tr.frame == f)
        now = float(rows.t_s[0])
        om.update(now, tt.select((tt.t_s > prev) & (tt.t_s <= now)),
                  tr.select((tr.t_s > prev) & (tr.t_s <= now)))
        prev = now
        written[int(f)] = om.decide(rows).tag_id.copy()
        # Everything written before stays as written.
        if f % 50 == 0:
            for g, tags in written.items():
                np.testing.assert_array_equal(full.tag_id[tr.frame == g], tags)
    for g, tags in written.items():
        np.testing.assert_array_equal(full.tag_id[tr.frame == g], tags)
    assert om.stats["solves"] > 0


def test_online_quality_and_no_leaks(scene):
    ids = match_online(scene.tag_tracks, scene.tracklets, PARAMS)
    person = np.array([scene.track_person[k] for k in ids.track_id.tolist()])
    true_tag = np.where(person < 3, np.char.add("T", person.astype(str)), "")
    rev = ids.tag_id != ""
    assert (rev & (ids.tag_id != true_tag)).sum() == 0
    assert (rev & (ids.tag_id == true_tag)).sum() / (true_tag != "").sum() > 0.6
    # Waiting for data helps, and offline (all data) is at least as good.
    later = match_online(scene.tag_tracks, scene.tracklets, PARAMS, delay_s=2.0)
    off = match(scene.tag_tracks, scene.tracklets, PARAMS)
    assert (later.tag_id != "").sum() >= rev.sum()
    assert (off.tag_id != "").sum() >= rev.sum()


def test_running_sums_equal_costs_recomputed_on_the_window():
    sc = synthetic_matching(np.random.default_rng(5), n_people=6, n_tags=2, duration_s=20,
                            n_tracklets=12, uwb_hz=5.0)
    # Read both tags at the same instants so that at a reading time every moment up to
    # now is decidable.
    t = np.round(np.arange(0.0, 20.0, 0.2), 6)
    xy = np.concatenate([np.column_stack([np.interp(t, sc.frame_t, sc.positions[:, k, d])
                                          for d in range(2)]) for k in range(2)])
    n = len(t)
    tags = TagTracks(np.tile(t, 2), np.repeat(np.array(["T0", "T1"], object), n),
                     np.column_stack([xy, np.ones(2 * n)]),
                     np.broadcast_to(np.eye(2) * 0.02, (2 * n, 2, 2)).copy(),
                     np.zeros(2 * n, np.int64))
    window = 6.0
    om = OnlineMatcher(PARAMS, MatchingConfig(), window_s=window)
    tr = sc.tracklets
    prev = -np.inf
    for now in (3.0, 7.4, 12.0, 16.6):
        om.update(now, tags.select((tags.t_s > prev) & (tags.t_s <= now)),
                  tr.select((tr.t_s > prev) & (tr.t_s <= now)))
        prev = now
        win = tr.select((tr.t_s >= now - window) & (tr.t_s <= now))
        pc = compute_costs(tags.select(tags.t_s <= now), win, PARAMS.u_th)
        for j, tid in enumerate(pc.track_ids.tolist()):
            s = om._slot_of[tid]
            for i, tag in enumerate(pc.tag_ids):
                k = om.tag_ids.index(tag)
                assert om._N[k, s] == pc.n_common[i, j]
                assert om._S[k, s] == pytest.approx(pc.sum_dist[i, j], abs=1e-9)


def test_rejects_future_rows_and_backwards_time_and_resets(scene):
    om = OnlineMatcher(PARAMS)
    tt = scene.tag_tracks
    om.update(5.0, tt.select(tt.t_s <= 5.0))
    with pytest.raises(ValueError):
        om.update(4.0)
    with pytest.raises(ValueError):
        om.update(6.0, tt.select(tt.t_s > 6.0))
    om.reset()
    om.update(1.0)  # fine after reset
    assert om.tag_ids == []


def test_no_calibration_masks_everyone_online(scene):
    ids = match_online(scene.tag_tracks, scene.tracklets, None)
    assert (ids.tag_id == "").all()
    om = OnlineMatcher(None)
    rows = scene.tracklets.select(scene.tracklets.frame == scene.tracklets.frame[0])
    om.update(float(rows.t_s[0]), scene.tag_tracks.select(scene.tag_tracks.t_s <= rows.t_s[0]),
              rows)
    assert (om.decide(rows).tag_id == "").all()


def test_stopped_tag_masks_online_after_max_tag_gap():
    t = np.arange(0.0, 10.0 + 1e-9, 0.2)
    tags = TagTracks(t, np.full(len(t), "A", object),
                     np.column_stack([t, np.zeros(len(t)), np.ones(len(t))]),
                     np.broadcast_to(np.eye(2) * 0.02, (len(t), 2, 2)).copy(),
                     np.zeros(len(t), np.int64))
    tf = np.round(np.arange(0.0, 20.0, 0.1), 6)
    tr = Tracklets(np.arange(len(tf)), tf, np.ones(len(tf), np.int64),
                   np.tile([0.0, 0.0, 10.0, 10.0], (len(tf), 1)), np.ones(len(tf)),
                   np.column_stack([tf, np.zeros(len(tf))]),
                   ground_cov_m2=np.broadcast_to(np.eye(2) * 0.02, (len(tf), 2, 2)).copy())
    ids = match_online(tags, tr, PARAMS, MatchingConfig(max_tag_gap_s=1.0))
    assert (ids.tag_id[tf > 11.0 + 1e-9] == "").all()
    assert (ids.tag_id[(tf > 4.0) & (tf <= 10.0)] == "A").all()
    assert (ids.tag_id[tf < 1.5] == "").all()  # too young at the start
