"""Online matching: strictly causal, never revised, incremental sums equal a fresh count."""

from __future__ import annotations

from dataclasses import replace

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
    # the paper's admissibility: the synthetic scene's tracklets are short (~8 s)
    cfg = MatchingConfig(min_evidence=0.0)
    ids = match_online(scene.tag_tracks, scene.tracklets, PARAMS, cfg)
    person = np.array([scene.track_person[k] for k in ids.track_id.tolist()])
    true_tag = np.where(person < 3, np.char.add("T", person.astype(str)), "")
    rev = ids.tag_id != ""
    assert (rev & (ids.tag_id != true_tag)).sum() == 0
    assert (rev & (ids.tag_id == true_tag)).sum() / (true_tag != "").sum() > 0.6
    # Waiting for data helps, and offline (all data) is at least as good.
    later = match_online(scene.tag_tracks, scene.tracklets, PARAMS, cfg, delay_s=2.0)
    off = match(scene.tag_tracks, scene.tracklets, PARAMS, cfg)
    assert (later.tag_id != "").sum() >= rev.sum()
    assert (off.tag_id != "").sum() >= rev.sum()
    # with the default evidence minimum: fewer reveals, still none wrong
    strict = match_online(scene.tag_tracks, scene.tracklets, PARAMS)
    assert 0 < (strict.tag_id != "").sum() <= rev.sum()
    assert ((strict.tag_id == "") | (strict.tag_id == true_tag)).all()


def _aligned_tags(var_m2: float):
    """A 20 s synthetic scene whose two tags are read at the same instants (so that at a
    reading time every moment up to now is decidable), as exact ground states with
    variance ``var_m2``: ``(scene, tags, positions (2 n, 2))``."""
    sc = synthetic_matching(np.random.default_rng(5), n_people=6, n_tags=2, duration_s=20,
                            n_tracklets=12, uwb_hz=5.0)
    t = np.round(np.arange(0.0, 20.0, 0.2), 6)
    xy = np.concatenate([np.column_stack([np.interp(t, sc.frame_t, sc.positions[:, k, d])
                                          for d in range(2)]) for k in range(2)])
    n = len(t)
    tags = TagTracks(np.tile(t, 2), np.repeat(np.array(["T0", "T1"], object), n),
                     np.column_stack([xy, np.ones(2 * n)]),
                     np.broadcast_to(np.eye(2) * var_m2, (2 * n, 2, 2)).copy(),
                     np.zeros(2 * n, np.int64))
    return sc, tags, xy


def test_running_sums_equal_costs_recomputed_on_the_window():
    sc, tags, _ = _aligned_tags(0.02)
    window = 6.0
    # (velocities: offline central differences, online causal ones; positions only here)
    om = OnlineMatcher(PARAMS, MatchingConfig(velocity_sd_mps=None), window_s=window)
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


def _tag_along_x(t: np.ndarray, cov: np.ndarray | None = None) -> TagTracks:
    """Tag "A" walking along x at 1 m/s (covariance 0.02 I unless given)."""
    if cov is None:
        cov = np.broadcast_to(np.eye(2) * 0.02, (len(t), 2, 2)).copy()
    return TagTracks(t, np.full(len(t), "A", object),
                     np.column_stack([t, np.zeros(len(t)), np.ones(len(t))]), cov,
                     np.zeros(len(t), np.int64))


def _tracks(spec: dict[int, tuple[np.ndarray, float]]) -> Tracklets:
    """Tracks walking along x at 1 m/s (ground y offset given), all with the same box."""
    t = np.concatenate([v[0] for v in spec.values()])
    ids = np.concatenate([np.full(len(v[0]), k) for k, v in spec.items()])
    y = np.concatenate([np.full(len(v[0]), v[1]) for v in spec.values()])
    order = np.argsort(t, kind="stable")
    t, ids, y = t[order], ids[order], y[order]
    n = len(t)
    return Tracklets(np.round(t * 10).astype(int), t, ids, np.tile([0.0, 0.0, 10.0, 40.0],
                     (n, 1)), np.ones(n), np.column_stack([t, y]),
                     ground_cov_m2=np.broadcast_to(np.eye(2) * 0.02, (n, 2, 2)).copy())


def test_stopped_tag_masks_online_after_max_tag_gap():
    tags = _tag_along_x(np.arange(0.0, 10.0 + 1e-9, 0.2))
    tf = np.round(np.arange(0.0, 20.0, 0.1), 6)
    tr = _tracks({1: (tf, 0.0)})
    ids = match_online(tags, tr, PARAMS, MatchingConfig(max_tag_gap_s=1.0))
    assert (ids.tag_id[tf > 11.0 + 1e-9] == "").all()
    assert (ids.tag_id[(tf > 4.0) & (tf <= 10.0)] == "A").all()
    assert (ids.tag_id[tf < 1.5] == "").all()  # too young at the start


@pytest.mark.parametrize("var_m2,shown", [(2.5, True), (4.0, False)])
def test_uncertain_readings_keep_the_tag_alive_online_up_to_the_stale_bound(var_m2, shown):
    """Online, readings that go on with filtered states beyond u_th (no moment counts)
    keep the carrier shown while within stale_u_factor * u_th (3.0 here)."""
    t = np.arange(0.0, 20.0 + 1e-9, 0.2)
    cov = np.broadcast_to(np.eye(2) * 0.02, (len(t), 2, 2)).copy()
    cov[t > 10.0] = np.eye(2) * var_m2
    tags = _tag_along_x(t, cov)
    tf = np.round(np.arange(0.0, 20.0, 0.1), 6)
    tr = _tracks({1: (tf, 0.0)})
    ids = match_online(tags, tr, PARAMS, MatchingConfig(stale_u_factor=2.0,
                                                        isolated_unverified_s=None))
    late = tf > 11.0 + 1e-9
    assert (ids.tag_id[(tf > 4.0) & (tf <= 10.0)] == "A").all()
    assert (ids.tag_id[late] == "A").all() == shown
    assert (ids.tag_id[late] == "").all() == (not shown)


@pytest.mark.parametrize("contact_at", [None, 11.5])
def test_an_isolated_track_stays_revealed_while_its_tag_is_uncertain_until_a_contact(
        contact_at):
    """After t = 10 the tag's states are too uncertain for any moment (its readings go
    on): the lone carrier stays revealed for isolated_unverified_s after its last valid
    moment, unless another person's head comes near its own (then tag_stale at once)."""
    t = np.arange(0.0, 20.0 + 1e-9, 0.2)
    cov = np.broadcast_to(np.eye(2) * 0.02, (len(t), 2, 2)).copy()
    cov[t > 10.0] = np.eye(2) * 4.0
    tags = _tag_along_x(t, cov)
    tf = np.round(np.arange(0.0, 20.0, 0.1), 6)
    spec = {1: (tf, 0.0)}
    if contact_at is not None:  # far away on the ground, but its box on the carrier's
        spec[2] = (tf[tf >= contact_at - 1e-9], 5.0)
    tr = _tracks(spec)
    ids = match_online(tags, tr, PARAMS, MatchingConfig(isolated_unverified_s=3.0))
    one = tr.track_id == 1
    shown_until = 13.0 if contact_at is None else contact_at
    assert (ids.tag_id[one & (tr.t_s > 4.0) & (tr.t_s < shown_until - 1e-9)] == "A").all()
    late = one & (tr.t_s > shown_until + 0.15)
    assert (ids.tag_id[late] == "").all()
    assert set(ids.extra["mask_reason"][late]) == {"tag_stale"}
    # Off: masked as soon as the tag has no valid reading for max_tag_gap_s.
    off = match_online(tags, tr, PARAMS, MatchingConfig(isolated_unverified_s=None))
    assert (off.tag_id[one & (tr.t_s > 11.0 + 1e-9)] == "").all()


def test_a_track_that_misses_a_frame_is_no_longer_isolated():
    """A missed frame counts as a contact (the track may have been picked up again on
    someone else): the isolation rule stops there."""
    t = np.arange(0.0, 20.0 + 1e-9, 0.2)
    cov = np.broadcast_to(np.eye(2) * 0.02, (len(t), 2, 2)).copy()
    cov[t > 10.0] = np.eye(2) * 4.0
    tf = np.round(np.arange(0.0, 20.0, 0.1), 6)
    tf = tf[np.abs(tf - 11.5) > 1e-6]  # the track misses the frame at 11.5 s
    tr = _tracks({1: (tf, 0.0)})
    ids = match_online(_tag_along_x(t, cov), tr, PARAMS,
                       MatchingConfig(isolated_unverified_s=3.0))
    assert (ids.tag_id[(tf > 11.0 + 1e-9) & (tf < 11.45)] == "A").all()
    assert (ids.tag_id[tf > 11.55] == "").all()


def _with_lagged_smoothing(tt: TagTracks, lag: float, shift: np.ndarray | None = None
                           ) -> TagTracks:
    """Tag tracks with 'smoothed' columns (the filtered states, optionally shifted) that
    claim to be fixed-lag smoothed with ``lag``."""
    xy = tt.xyz_world_m[:, :2] + (0.0 if shift is None else shift)
    extra = {"x_smooth_m": xy[:, 0], "y_smooth_m": xy[:, 1],
             "cov_smooth_xx": tt.cov_xy_m2[:, 0, 0], "cov_smooth_xy": tt.cov_xy_m2[:, 0, 1],
             "cov_smooth_yy": tt.cov_xy_m2[:, 1, 1], "smooth_lag_s": np.full(len(tt), lag)}
    return TagTracks(tt.t_s, tt.tag_id, tt.xyz_world_m, tt.cov_xy_m2, tt.nlos, extra=extra)


@pytest.mark.parametrize("delay,lag", [(1.0, 1.0), (1.0, 0.4)])
def test_fixed_lag_tag_states_are_used_causally(scene, delay, lag):
    """A smoothed tag row is known ``lag`` after its time: changing the rows a decision
    could not have seen changes nothing; the smoothed (not the filtered) states are used."""
    cfg = MatchingConfig(online_window_s=10.0, min_evidence=0.0)
    tt = scene.tag_tracks
    base = _with_lagged_smoothing(tt, lag)
    full = match_online(base, scene.tracklets, PARAMS, cfg, delay_s=delay)
    # the same as the filtered states (the columns are equal), only later
    plain = match_online(tt, scene.tracklets, PARAMS, cfg, delay_s=delay)
    assert (full.tag_id != "").sum() > 0.5 * (plain.tag_id != "").sum()
    rng = np.random.default_rng(3)
    for T in (8.0, 17.3):
        unseen = tt.t_s + lag > T
        shift = np.where(unseen[:, None], rng.normal(0, 3.0, (len(tt), 2)), 0.0)
        other = match_online(_with_lagged_smoothing(tt, lag, shift), scene.tracklets, PARAMS,
                             cfg, delay_s=delay)
        keep = scene.tracklets.t_s + delay <= T
        np.testing.assert_array_equal(other.tag_id[keep], full.tag_id[keep])
    # moving the smoothed states (filtered ones untouched) does change the decisions
    moved = match_online(_with_lagged_smoothing(tt, lag, rng.normal(0, 3.0, (len(tt), 2))),
                         scene.tracklets, PARAMS, cfg, delay_s=delay)
    assert (moved.tag_id != full.tag_id).any()
    # infinite lag (offline-smoothed tables): online falls back to the filtered states
    off = match_online(_with_lagged_smoothing(tt, np.inf, rng.normal(0, 3.0, (len(tt), 2))),
                       scene.tracklets, PARAMS, cfg, delay_s=delay)
    np.testing.assert_array_equal(off.tag_id, plain.tag_id)


def test_lagged_ground_positions_wait_for_their_lag(scene):
    """Tracklet rows whose ground position is smoothed with a lag are fed once known."""
    cfg = MatchingConfig(online_window_s=10.0, min_evidence=0.0)
    tr0 = scene.tracklets
    delay = 0.8
    lagged = Tracklets(tr0.frame, tr0.t_s, tr0.track_id, tr0.xyxy, tr0.score, tr0.xy_world_m,
                       ground_cov_m2=tr0.ground_cov_m2,
                       extra={"ground_lag_s": np.full(len(tr0), delay)})
    full = match_online(scene.tag_tracks, lagged, PARAMS, cfg, delay_s=delay)
    rng = np.random.default_rng(4)
    T = 15.0
    xy = tr0.xy_world_m.copy()
    late = tr0.t_s + delay > T
    xy[late] = rng.uniform(0, 10, (late.sum(), 2))
    moved = Tracklets(tr0.frame, tr0.t_s, tr0.track_id, tr0.xyxy, tr0.score, xy,
                      ground_cov_m2=tr0.ground_cov_m2, extra=dict(lagged.extra))
    other = match_online(scene.tag_tracks, moved, PARAMS, cfg, delay_s=delay)
    keep = tr0.t_s + delay <= T
    np.testing.assert_array_equal(other.tag_id[keep], full.tag_id[keep])


def test_online_chains_are_gated_by_where_the_last_fragment_ended():
    """As offline: a short fragment that starts within ``chain_gap_s`` of a matched one
    is chained only if it starts where that one ended."""
    rng = np.random.default_rng(22)
    tu = np.arange(0.0, 30.0 + 1e-9, 0.2)
    xy_tag = np.column_stack([0.3 * tu, np.zeros_like(tu)]) + rng.normal(0, 0.05, (len(tu), 2))
    n = len(tu)
    tags = TagTracks(t_s=tu, tag_id=np.full(n, "A", object),
                     xyz_world_m=np.column_stack([xy_tag, np.ones(n)]),
                     cov_xy_m2=np.broadcast_to(np.eye(2) * 0.15 ** 2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))
    t1 = np.round(np.arange(0.0, 10.0 + 1e-9, 0.1), 6)
    t2 = np.round(np.arange(10.5, 12.5 + 1e-9, 0.1), 6)

    def rows(far: float) -> Tracklets:
        xy1 = np.column_stack([0.3 * t1, np.zeros_like(t1)]) + rng.normal(0, 0.1, (len(t1), 2))
        xy1[-1] += np.array([0.0, far])
        xy2 = np.column_stack([0.3 * t2, np.zeros_like(t2)]) + rng.normal(0, 0.1, (len(t2), 2))
        t = np.concatenate([t1, t2])
        m = len(t)
        return Tracklets(frame=np.round(t * 10).astype(int), t_s=t,
                         track_id=np.r_[np.ones(len(t1), int), np.full(len(t2), 2)],
                         xyxy=np.tile([10.0, 10.0, 50.0, 120.0], (m, 1)), score=np.ones(m),
                         xy_world_m=np.vstack([xy1, xy2]),
                         ground_cov_m2=np.broadcast_to(np.eye(2) * 0.04, (m, 2, 2)).copy())

    params = MatchingParams(c_th=1.5, u_th=1.5)
    cfg = MatchingConfig(chain_gap_s=1.0, min_common_moments=10)
    near, far = rows(0.0), rows(3.0)
    ids_near = match_online(tags, near, params, cfg)
    ids_far = match_online(tags, far, params, cfg)
    late2 = (near.track_id == 2) & (near.t_s >= 11.5)  # enough own moments to be admissible
    assert (ids_near.tag_id[late2] == "A").all()
    assert (ids_far.tag_id[far.track_id == 2] == "").all()


def test_online_velocities_are_causal_and_exact_on_straight_walks():
    """A tracklet walking at constant velocity gets exactly that velocity once it has
    ``2 velocity_half_s`` of history (NaN before), from rows up to each row only."""
    cfg = MatchingConfig(velocity_half_s=0.5, online_velocity=True)
    om = OnlineMatcher(PARAMS, cfg)
    t = np.round(np.arange(0.0, 3.0, 0.1), 6)
    xy = np.column_stack([0.8 * t + 1.0, -0.3 * t])
    v = np.vstack([om._row_velocities(t[k:k + 1], np.zeros(1, np.int64), xy[k:k + 1])
                   for k in range(len(t))])
    early = t < 1.0 - 1e-9
    assert np.isnan(v[early]).all()
    np.testing.assert_allclose(v[~early], np.tile([0.8, -0.3], ((~early).sum(), 1)),
                               atol=1e-9)

    # by default ("auto") only with tag states smoothed over at least velocity_half_s
    off = OnlineMatcher(PARAMS, MatchingConfig(velocity_half_s=0.5), tag_lag_s=0.2)
    assert np.isnan(off._row_velocities(t, np.zeros(len(t), np.int64), xy)).all()
    on = OnlineMatcher(PARAMS, MatchingConfig(velocity_half_s=0.5), tag_lag_s=0.5)
    assert np.isfinite(on._row_velocities(t, np.zeros(len(t), np.int64), xy)[-1]).all()


def test_a_rival_under_a_new_track_id_still_masks_online():
    """Someone walks beside the carrier; the carrier's track is cut (a new id starts where
    it ended). Online the new fragment is too young to be compared, and without
    ``rival_persists`` the one walking beside is revealed in that gap."""
    rng = np.random.default_rng(23)
    tu = np.arange(0.0, 20.0 + 1e-9, 0.2)
    n = len(tu)
    path = np.column_stack([0.5 * tu, np.zeros(n)])
    tags = TagTracks(t_s=tu, tag_id=np.full(n, "A", object),
                     xyz_world_m=np.column_stack([path + rng.normal(0, 0.05, (n, 2)),
                                                  np.ones(n)]),
                     cov_xy_m2=np.broadcast_to(np.eye(2) * 0.4 ** 2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))

    def seg(t0: float, t1: float, dy: float) -> tuple[np.ndarray, np.ndarray]:
        t = np.round(np.arange(t0, t1 + 1e-9, 0.1), 6)
        return t, np.column_stack([0.5 * t, np.full(len(t), dy)]) + rng.normal(
            0, 0.05, (len(t), 2))

    parts = {1: seg(5.0, 8.0, 0.0), 2: seg(0.0, 20.0, 0.4), 3: seg(8.4, 20.0, 0.0)}
    t = np.concatenate([v[0] for v in parts.values()])
    m = len(t)
    rows = Tracklets(frame=np.round(t * 10).astype(int), t_s=t,
                     track_id=np.concatenate([np.full(len(v[0]), k) for k, v in parts.items()]),
                     xyxy=np.tile([10.0, 10.0, 50.0, 120.0], (m, 1)), score=np.ones(m),
                     xy_world_m=np.vstack([v[1] for v in parts.values()]),
                     ground_cov_m2=np.broadcast_to(np.eye(2) * 0.04, (m, 2, 2)).copy())
    buddy = rows.track_id == 2
    loose = match_online(tags, rows, PARAMS, MatchingConfig(rival_persists=False))
    assert (loose.tag_id[buddy & (rows.t_s > 8.0)] == "A").any()  # the hole
    ids = match_online(tags, rows, PARAMS, MatchingConfig())
    assert (ids.tag_id[buddy] == "").all()
    assert set(ids.extra["mask_reason"][buddy & (rows.t_s > 8.0)]) <= {"tracklet_rival",
                                                                      "unassigned"}
    # Offline the whole recording compares them: the one beside is not revealed either.
    assert (match(tags, rows, PARAMS).tag_id[buddy] == "").all()


def _with_refined(tt: TagTracks, lag: float, shift: np.ndarray) -> TagTracks:
    """Tag tracks with 'refined' columns: the filtered states shifted, claiming ``lag``."""
    xy = tt.xyz_world_m[:, :2] + shift
    extra = {"x_refined_m": xy[:, 0], "y_refined_m": xy[:, 1],
             "cov_refined_xx": tt.cov_xy_m2[:, 0, 0] * 0.5,
             "cov_refined_xy": tt.cov_xy_m2[:, 0, 1] * 0.5,
             "cov_refined_yy": tt.cov_xy_m2[:, 1, 1] * 0.5,
             "refined_lag_s": np.full(len(tt), lag)}
    return TagTracks(tt.t_s, tt.tag_id, tt.xyz_world_m, tt.cov_xy_m2, tt.nlos, extra=extra)


def test_refined_moments_replace_the_first_distances_once_known():
    """With a refined tag stream of lag L, the running sums at ``now`` equal a recount with
    the refined states for the moments up to the last refined row fed (time <= now - L)
    and the first states after it; the decisions stay causal."""
    sc, fast, xy = _aligned_tags(0.05)
    m = len(fast)
    lag = 2.0
    shift = np.random.default_rng(6).normal(0, 0.3, (m, 2))
    both = _with_refined(fast, lag, shift)
    ref = TagTracks(both.t_s, both.tag_id, np.column_stack([xy + shift, np.ones(m)]),
                    np.broadcast_to(np.eye(2) * 0.025, (m, 2, 2)).copy(),
                    np.zeros(m, np.int64))
    window = 8.0
    cfg = MatchingConfig(velocity_sd_mps=None)
    om = OnlineMatcher(PARAMS, cfg, window_s=window, refine_lag_s=lag)
    tr = sc.tracklets
    prev = -np.inf
    for now in (3.0, 7.4, 12.0, 16.6):
        om.update(now, fast.select((fast.t_s > prev) & (fast.t_s <= now)),
                  tr.select((tr.t_s > prev) & (tr.t_s <= now)),
                  refined_rows=ref.select((ref.t_s + lag > prev) & (ref.t_s + lag <= now)))
        prev = now
        bound = ref.t_s[ref.t_s + lag <= now].max()
        win = tr.select((tr.t_s >= now - window) & (tr.t_s <= now))
        old, new = win.select(win.t_s <= bound), win.select(win.t_s > bound)
        pc_old = compute_costs(ref.select(ref.t_s <= now), old, PARAMS.u_th)
        pc_new = compute_costs(fast.select(fast.t_s <= now), new, PARAMS.u_th)
        for tid in np.unique(win.track_id).tolist():
            s = om._slot_of[tid]
            for k, tag in enumerate(om.tag_ids):
                want_n = want_s = 0.0
                for pc in (pc_old, pc_new):
                    if tid in pc.track_ids.tolist():
                        j = pc.track_ids.tolist().index(tid)
                        i = pc.tag_ids.index(tag)
                        want_n += pc.n_common[i, j]
                        want_s += pc.sum_dist[i, j]
                assert om._N[k, s] == want_n
                assert om._S[k, s] == pytest.approx(want_s, abs=1e-9)
    # match_online takes the refined columns: decisions before T ignore refined rows
    # known only after T (their time + lag > T), and the refined states are used.
    full = match_online(both, tr, PARAMS, MatchingConfig(min_evidence=0.0))
    T = 12.0
    late = both.t_s + lag > T
    other = match_online(_with_refined(fast, lag, np.where(late[:, None], 3.0, shift)), tr,
                         PARAMS, MatchingConfig(min_evidence=0.0))
    keep = tr.t_s <= T
    np.testing.assert_array_equal(other.tag_id[keep], full.tag_id[keep])
    assert (other.tag_id != full.tag_id).any()


def test_a_track_that_switches_away_from_the_tag_is_masked_within_the_window():
    """A tracklet follows the carrier for 12 s, then (an identity switch) someone 3 m
    away: with ``away_window_s`` its rows are masked (``tag_away``) within a second of the
    switch; without, the tracklet's good history keeps it revealed."""
    rng = np.random.default_rng(24)
    tu = np.arange(0.0, 20.0 + 1e-9, 0.2)
    n = len(tu)
    tags = TagTracks(t_s=tu, tag_id=np.full(n, "A", object),
                     xyz_world_m=np.column_stack([0.5 * tu, rng.normal(0, 0.05, n),
                                                  np.ones(n)]),
                     cov_xy_m2=np.broadcast_to(np.eye(2) * 0.3 ** 2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))
    t = np.round(np.arange(0.0, 16.0 + 1e-9, 0.1), 6)
    y = np.where(t < 12.0, 0.0, 3.0) + rng.normal(0, 0.05, len(t))
    m = len(t)
    rows = Tracklets(frame=np.round(t * 10).astype(int), t_s=t, track_id=np.ones(m, int),
                     xyxy=np.tile([10.0, 10.0, 50.0, 120.0], (m, 1)), score=np.ones(m),
                     xy_world_m=np.column_stack([0.5 * t, y]),
                     ground_cov_m2=np.broadcast_to(np.eye(2) * 0.04, (m, 2, 2)).copy())
    cfg = MatchingConfig(velocity_sd_mps=None, away_window_s=None)
    plain = match_online(tags, rows, PARAMS, cfg)
    assert (plain.tag_id[(t > 8.0) & (t < 12.0)] == "A").all()
    assert (plain.tag_id[t >= 13.0] == "A").any()  # the switched track stays revealed
    guard = match_online(tags, rows, PARAMS, MatchingConfig(velocity_sd_mps=None,
                                                            away_window_s=1.0))
    assert (guard.tag_id[(t > 8.0) & (t < 12.0)] == "A").all()
    assert (guard.tag_id[t >= 12.6] == "").all()
    assert "tag_away" in set(guard.extra["mask_reason"][t >= 12.6])
    with pytest.raises(ValueError, match="away_window_s"):
        MatchingConfig(away_window_s=0.0)


def _lone_carrier(fps: float, seed: int = 4) -> tuple[TagTracks, Tracklets]:
    """One tag walking at 1 m/s (5 Hz states), its carrier tracked at ``fps``."""
    rng = np.random.default_rng(seed)
    tu = np.arange(0.0, 12.0, 0.2)
    n = len(tu)
    xy = np.column_stack([tu, np.zeros(n)]) + rng.normal(0, 0.05, (n, 2))
    tags = TagTracks(t_s=tu, tag_id=np.full(n, "A", object),
                     xyz_world_m=np.column_stack([xy, np.ones(n)]),
                     cov_xy_m2=np.broadcast_to(np.eye(2) * 0.15**2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))
    tf = np.round(np.arange(1.0, 12.0, 1.0 / fps), 6)
    m = len(tf)
    pxy = np.column_stack([tf, np.zeros(m)]) + rng.normal(0, 0.05, (m, 2))
    tr = Tracklets(frame=np.arange(m), t_s=tf, track_id=np.ones(m, np.int64),
                   xyxy=np.tile([0.0, 0.0, 10.0, 20.0], (m, 1)), score=np.ones(m),
                   xy_world_m=pxy,
                   ground_cov_m2=np.broadcast_to(np.eye(2) * 0.2**2, (m, 2, 2)).copy())
    return tags, tr


def test_a_young_track_is_masked_for_the_same_time_at_any_frame_rate():
    """Too young to judge means the same time at 10 and 30 fps (the moment grid): the
    lone carrier is first shown within a frame or two of the same moment; counting every
    frame, the 30 fps track was judged after a third of the time."""
    def first_shown(fps, cfg):
        tags, tr = _lone_carrier(fps)
        ids = match_online(tags, tr, PARAMS, cfg)
        return float(tr.t_s[ids.tag_id == "A"].min())

    t10 = first_shown(10.0, MatchingConfig())
    assert t10 >= 1.0 + 1.5  # min_common_moments and min_evidence: about 2 s at 10 fps
    assert abs(first_shown(30.0, MatchingConfig()) - t10) <= 0.15
    assert abs(first_shown(25.0, MatchingConfig()) - t10) <= 0.5
    every = first_shown(30.0, MatchingConfig(moment_period_s=None))
    assert every < t10 - 1.0
    assert first_shown(10.0, MatchingConfig(moment_period_s=None)) == t10


def _untracked_carrier_handover(rng: np.random.Generator) -> tuple[TagTracks, Tracklets]:
    """The carrier's track (1) follows the tag for 10 s and ends: the carrier is not
    tracked again. A bystander's track (2) starts 0.3 s later where it ended and walks
    0.6 m beside the tag's path (close enough for a cost below ``c_th``, too far for
    evidence of its own); a passer-by (3), tracked only for the 0.6 s it takes to cross
    the tag's path at 11 s, is closer to the tag than the bystander then."""
    tu = np.round(np.arange(0.0, 20.0 + 1e-9, 0.1), 6)
    n = len(tu)
    tags = TagTracks(t_s=tu, tag_id=np.full(n, "A", object),
                     xyz_world_m=np.column_stack([0.5 * tu + rng.normal(0, 0.03, n),
                                                  rng.normal(0, 0.03, n), np.ones(n)]),
                     cov_xy_m2=np.broadcast_to(np.eye(2) * 0.4 ** 2, (n, 2, 2)).copy(),
                     nlos=np.zeros(n, np.int64))

    def seg(t0: float, t1: float) -> np.ndarray:
        return np.round(np.arange(t0, t1 + 1e-9, 0.1), 6)

    t1, t2, t3 = seg(0.0, 10.0), seg(10.3, 18.0), seg(10.7, 11.3)
    xy = [np.column_stack([0.5 * t1, np.zeros(len(t1))]),
          np.column_stack([0.5 * t2, np.full(len(t2), 0.6)]),
          np.column_stack([np.full(len(t3), 5.5), 2.0 * (t3 - 11.0)])]
    t = np.concatenate([t1, t2, t3])
    m = len(t)
    rows = Tracklets(frame=np.round(t * 10).astype(int), t_s=t,
                     track_id=np.concatenate([np.full(len(t1), 1), np.full(len(t2), 2),
                                              np.full(len(t3), 3)]),
                     xyxy=np.tile([10.0, 10.0, 50.0, 120.0], (m, 1)), score=np.ones(m),
                     xy_world_m=np.vstack(xy) + rng.normal(0, 0.02, (m, 2)),
                     ground_cov_m2=np.broadcast_to(np.eye(2) * 0.04, (m, 2, 2)).copy())
    return tags, rows


def test_a_chain_does_not_reveal_a_fragment_someone_else_was_closer_to_the_tag_than():
    """``chain_min_lead``: the bystander's track continues the carrier's in a unique chain
    link and reaches ``min_evidence`` only through it. Without the rule it is revealed
    online once it has its ``min_common_moments``; with it (the default), it is not: the
    passer-by was closer to the tag than it for a while. The carrier's own track is shown
    either way. Offline likewise with ``chain_min_lead_offline``."""
    tags, rows = _untracked_carrier_handover(np.random.default_rng(31))
    cfg = MatchingConfig(velocity_sd_mps=None)
    bystander, carrier = rows.track_id == 2, rows.track_id == 1
    loose = match_online(tags, rows, PARAMS, replace(cfg, chain_min_lead=None))
    assert (loose.tag_id[bystander] == "A").sum() >= 10
    ids = match_online(tags, rows, PARAMS, cfg)
    assert (ids.tag_id[bystander] == "").all()
    assert (ids.tag_id[carrier] == "A").sum() >= 50
    assert (loose.tag_id[carrier] == "A").sum() == (ids.tag_id[carrier] == "A").sum()
    # offline the same with chain_min_lead_offline (the chain through the fragment)
    off = {v: match(tags, rows, PARAMS, replace(cfg, chain_min_lead_offline=v))
           for v in (None, 0.0)}
    assert (off[None].tag_id[bystander] == "A").sum() >= 10
    assert (off[0.0].tag_id[bystander] == "").all()
    assert (off[0.0].tag_id[carrier] == "A").sum() == (off[None].tag_id[carrier] == "A").sum()
    with pytest.raises(ValueError, match="chain_min_lead"):
        MatchingConfig(chain_min_lead=float("nan"))
