"""Costs: Mahalanobis distances, interpolation, u_th, missing ground positions, counts."""

from __future__ import annotations

import time

import numpy as np
import pytest

from optincam.io.tables import TagTracks, Tracklets
from optincam.matching.costs import (
    compute_costs,
    finite_difference_velocity,
    interpolate_states,
    mahalanobis_2d,
    max_eig_2x2,
    moment_distances,
    moment_frames,
)
from optincam.matching.synthetic import synthetic_matching


def tags(t, tag_id, xy, cov):
    t = np.asarray(t, float)
    n = len(t)
    xy = np.broadcast_to(np.asarray(xy, float), (n, 2))
    cov = np.broadcast_to(np.asarray(cov, float), (n, 2, 2))
    return TagTracks(t_s=t, tag_id=np.full(n, tag_id, object),
                     xyz_world_m=np.column_stack([xy, np.ones(n)]), cov_xy_m2=cov.copy(),
                     nlos=np.zeros(n, np.int64))


def tracklet(t, track_id, xy, cov=None):
    t = np.asarray(t, float)
    n = len(t)
    xy = np.broadcast_to(np.asarray(xy, float), (n, 2)).copy()
    g = None if cov is None else np.broadcast_to(np.asarray(cov, float), (n, 2, 2)).copy()
    return Tracklets(frame=np.round(t * 10).astype(int), t_s=t, track_id=np.full(n, track_id),
                     xyxy=np.tile([0, 0, 10, 20], (n, 1)), score=np.ones(n), xy_world_m=xy,
                     ground_cov_m2=g)


def test_mahalanobis_hand_computed_case():
    tg = tags([0.0, 1.0, 2.0], "A", [0.0, 0.0], np.diag([0.04, 0.09]))
    tr = tracklet([0.5, 1.5], 7, [0.3, 0.4], np.diag([0.05, 0.07]))
    pc = compute_costs(tg, tr, u_th=1.5, min_common=1)
    # S = diag(0.09, 0.16), d = (0.3, 0.4): d^T S^-1 d = 1 + 1 = 2.
    assert pc.n_common[0, 0] == 2
    assert pc.cost[0, 0] == pytest.approx(np.sqrt(2.0), rel=1e-12)
    np.testing.assert_allclose(pc.row_dist[0], np.sqrt(2.0), rtol=1e-12)


def test_mahalanobis_matches_linalg_with_correlation():
    rng = np.random.default_rng(0)
    L = rng.normal(size=(50, 2, 2))
    S = L @ np.swapaxes(L, 1, 2) + 0.1 * np.eye(2)
    d = rng.normal(size=(50, 2))
    ref = np.sqrt(np.einsum("ni,nij,nj->n", d, np.linalg.inv(S), d))
    np.testing.assert_allclose(mahalanobis_2d(d, S), ref, rtol=1e-10)
    np.testing.assert_allclose(max_eig_2x2(S), np.linalg.eigvalsh(S)[:, -1], rtol=1e-10)


def test_interpolation_of_position_and_covariance_no_extrapolation():
    t = np.array([0.0, 1.0, 3.0])
    xy = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 2.0]])
    cov = np.stack([np.eye(2) * 0.01, np.eye(2) * 0.03, np.eye(2) * 0.03])
    q = np.array([-0.1, 0.0, 0.25, 1.0, 2.0, 3.0, 3.1])
    p, c, ok = interpolate_states(t, xy, cov, q, max_gap_s=1.5)
    np.testing.assert_array_equal(ok, [False, True, True, True, False, True, False])
    np.testing.assert_allclose(p[2], [0.25, 0.5])
    np.testing.assert_allclose(c[2], np.eye(2) * 0.015)
    np.testing.assert_allclose(p[5], [3.0, 2.0])
    # A wider gap allowance interpolates across the 2 s gap.
    p, _, ok = interpolate_states(t, xy, cov, q, max_gap_s=2.0)
    assert ok[4] and np.allclose(p[4], [2.0, 2.0])
    # Holding (privacy checks only) uses the nearest output within hold_s.
    p, _, ok = interpolate_states(t, xy, cov, q, max_gap_s=1.5, hold_s=0.2)
    assert ok[0] and ok[6] and not ok[4]
    np.testing.assert_allclose(p[6], [3.0, 2.0])


def test_moving_tag_interpolated_exactly():
    t = np.arange(0.0, 10.0, 0.2)
    tg = TagTracks(t_s=t, tag_id=np.full(len(t), "A", object),
                   xyz_world_m=np.column_stack([t, 2 * t, np.ones(len(t))]),
                   cov_xy_m2=np.broadcast_to(np.eye(2) * 0.01, (len(t), 2, 2)).copy(),
                   nlos=np.zeros(len(t), np.int64))
    tf = np.arange(0.05, 9.7, 0.1)
    tr = tracklet(tf, 1, np.column_stack([tf, 2 * tf]), np.eye(2) * 0.01)
    pc = compute_costs(tg, tr, u_th=1.5, min_common=1)
    assert pc.n_common[0, 0] == len(tf)
    assert pc.cost[0, 0] == pytest.approx(0.0, abs=1e-9)


def test_u_th_excludes_uncertain_moments():
    t = np.arange(0.0, 4.01, 0.5)
    cov = np.broadcast_to(np.eye(2) * 0.05, (len(t), 2, 2)).copy()
    cov[(t >= 1.5) & (t <= 2.5)] = np.eye(2) * 3.0  # eigenvalue 3 > u_th
    tg = tags(t, "A", [0.0, 0.0], cov)
    tf = np.arange(0.0, 4.01, 0.25)
    tr = tracklet(tf, 1, [0.3, 0.0], np.eye(2) * 0.04)
    pc = compute_costs(tg, tr, u_th=1.5, min_common=1)
    d = pc.row_dist[0]
    # Moments whose interpolated covariance exceeds u_th are NaN, the rest are counted.
    c_interp = np.interp(tf, t, cov[:, 0, 0])
    expect_valid = c_interp <= 1.5
    np.testing.assert_array_equal(np.isfinite(d), expect_valid)
    assert pc.n_common[0, 0] == expect_valid.sum()
    ref = 0.3 / np.sqrt(c_interp[expect_valid] + 0.04)
    assert pc.cost[0, 0] == pytest.approx(ref.mean())
    # A larger u_th keeps them all.
    assert compute_costs(tg, tr, u_th=5.0, min_common=1).n_common[0, 0] == len(tf)


def test_rows_without_ground_position_excluded_and_default_covariance():
    tg = tags([0.0, 1.0, 2.0], "A", [0.0, 0.0], np.eye(2) * 0.06)
    xy = np.array([[0.2, 0.0], [np.nan, np.nan], [0.2, 0.0]])
    tr = tracklet([0.5, 1.0, 1.5], 3, xy)  # no ground covariance: default
    pc = compute_costs(tg, tr, u_th=1.5, min_common=1, default_ground_var_m2=0.1)
    assert pc.n_common[0, 0] == 2
    assert np.isnan(pc.row_dist[0, 1])
    assert pc.cost[0, 0] == pytest.approx(0.2 / np.sqrt(0.16))


def test_min_common_and_spans_and_gap():
    tg = tags([0.0, 0.2, 0.4, 5.0, 5.2], "A", [0.0, 0.0], np.eye(2) * 0.01)
    tr = Tracklets.concat([tracklet(np.arange(0.0, 0.41, 0.1), 1, [0.0, 0.0]),
                           tracklet(np.arange(1.0, 4.0, 0.1), 2, [0.0, 0.0])])
    pc = compute_costs(tg, tr, u_th=1.5, min_common=5, max_interp_gap_s=1.0)
    np.testing.assert_array_equal(pc.track_ids, [1, 2])
    assert pc.n_common[0].tolist() == [5, 0]  # the 4.6 s gap gives tracklet 2 no state
    assert pc.admissible[0].tolist() == [True, False]
    assert np.isinf(pc.cost[0, 1])
    np.testing.assert_allclose(pc.start_s, [0.0, 1.0])
    np.testing.assert_allclose(pc.end_s, [0.4, 3.9], atol=1e-9)
    assert pc.gated(1.5)[0, 0] == 0.0 and np.isinf(pc.gated(1.5)[0, 1])


def test_moment_distances_kernel_matches_table_path():
    sc = synthetic_matching(np.random.default_rng(3), n_people=4, n_tags=2, duration_s=10,
                            n_tracklets=6)
    pc = compute_costs(sc.tag_tracks, sc.tracklets, u_th=1.5)
    tt = sc.tag_tracks.of_tag("T1")
    cov = sc.tracklets.ground_cov_m2.copy()
    cov[~np.isfinite(cov).all(axis=(1, 2))] = np.eye(2) * 0.1
    d = moment_distances(tt.t_s, tt.xyz_world_m[:, :2], tt.cov_xy_m2, sc.tracklets.t_s,
                         sc.tracklets.xy_world_m, cov, 1.5, 1.0)
    np.testing.assert_allclose(d, pc.row_dist[1], equal_nan=True)


def test_typical_size_is_fast():
    sc = synthetic_matching(np.random.default_rng(0), n_people=23, n_tags=5, duration_s=60,
                            n_tracklets=200)
    t0 = time.perf_counter()
    pc = compute_costs(sc.tag_tracks, sc.tracklets, u_th=1.5)
    assert time.perf_counter() - t0 < 1.0
    assert pc.cost.shape == (5, 200)
    assert pc.row_dist.shape == (5, len(sc.tracklets))


def test_depth_scale_fit_removes_a_constant_head_width_bias():
    """A person whose head is 10% narrower than the calibrated average is placed 10%
    too far along every viewing ray: a fitted per-pair scale removes that bias (and
    only for head-width rows), with the prior keeping it near 1 when evidence is thin."""
    rng = np.random.default_rng(5)
    t = np.round(np.arange(0.0, 20.0, 0.1), 6)
    cam = np.array([0.0, -4.0])
    true = np.column_stack([np.sin(0.3 * t) * 2.0, 3.0 + 0.1 * t])
    tt = tags(t, "A", true + rng.normal(0, 0.05, true.shape), np.eye(2) * 0.05 ** 2)
    biased = cam + 1.1 * (true - cam)
    tr = tracklet(t, 1, biased, np.eye(2) * 0.05 ** 2)
    tr = Tracklets(frame=tr.frame, t_s=tr.t_s, track_id=tr.track_id, xyxy=tr.xyxy,
                   score=tr.score, xy_world_m=tr.xy_world_m, ground_cov_m2=tr.ground_cov_m2,
                   ground_method=np.full(len(t), "head", object))
    plain = compute_costs(tt, tr, 1.5)
    fitted = compute_costs(tt, tr, 1.5, camera_xy_m=cam, scale_sd=0.1)
    assert plain.cost[0, 0] > 5.0
    assert fitted.cost[0, 0] < 1.5
    # No camera, or no prior width: the paper's costs.
    np.testing.assert_allclose(compute_costs(tt, tr, 1.5, scale_sd=0.1).cost, plain.cost)
    np.testing.assert_allclose(compute_costs(tt, tr, 1.5, camera_xy_m=cam).cost, plain.cost)
    # Foot-point rows are not depth-scaled.
    foot = Tracklets(frame=tr.frame, t_s=tr.t_s, track_id=tr.track_id, xyxy=tr.xyxy,
                     score=tr.score, xy_world_m=tr.xy_world_m, ground_cov_m2=tr.ground_cov_m2,
                     ground_method=np.full(len(t), "foot", object))
    np.testing.assert_allclose(
        compute_costs(tt, foot, 1.5, camera_xy_m=cam, scale_sd=0.1).cost, plain.cost)
    # A tight prior keeps the scale near 1.
    tight = compute_costs(tt, tr, 1.5, camera_xy_m=cam, scale_sd=0.005)
    assert tight.cost[0, 0] > 0.8 * plain.cost[0, 0]


def test_finite_difference_velocity_central_and_causal():
    t = np.round(np.arange(0.0, 5.0, 0.1), 6)
    xy = np.column_stack([2.0 * t, np.sin(t)])
    g = np.zeros(len(t), np.int64)
    v = finite_difference_velocity(t, xy, g, 0.5)
    inside = (t >= 0.5 - 1e-9) & (t <= t[-1] - 0.5 + 1e-9)
    assert np.isnan(v[~inside]).all()
    np.testing.assert_allclose(v[inside, 0], 2.0, atol=1e-9)
    # central difference of sin over +-0.5: sin(0.5)/0.5 * cos(t)
    np.testing.assert_allclose(v[inside, 1], np.sin(0.5) / 0.5 * np.cos(t[inside]),
                               atol=1e-6)
    vc = finite_difference_velocity(t, xy, g, 0.5, causal=True)
    assert np.isnan(vc[t < 1.0 - 1e-9]).all() and np.isfinite(vc[t >= 1.0]).all()
    # two groups never mix
    g2 = (t >= 2.5).astype(np.int64)
    v2 = finite_difference_velocity(t, xy, g2, 0.5)
    assert np.isnan(v2[(t > 2.0 + 1e-9) & (t < 3.0 - 1e-9)]).all()


def test_velocity_term_tells_apart_a_person_the_biased_tag_sits_next_to():
    """The tag's position is biased 0.6 m towards a bystander walking north, while its
    carrier walks east: positions alone favour the bystander near the crossing; the
    velocity term picks the carrier."""
    t = np.round(np.arange(0.0, 6.0, 0.1), 6)
    carrier = np.column_stack([0.8 * (t - 3.0), np.zeros_like(t)])
    bystander = np.column_stack([np.full_like(t, 0.0), 0.8 * (t - 3.0) + 0.6])
    tag_xy = carrier + np.array([0.0, 0.6])  # NLoS-like bias towards the bystander's side
    tt = tags(t, "A", tag_xy, np.eye(2) * 0.3 ** 2)
    near = (t > 2.5) & (t < 3.5)
    tr = Tracklets.concat([tracklet(t[near], 1, carrier[near], np.eye(2) * 0.2 ** 2),
                           tracklet(t[near], 2, bystander[near], np.eye(2) * 0.2 ** 2)])
    # velocities need the tracks beyond the crossing window
    full = Tracklets.concat([tracklet(t, 1, carrier, np.eye(2) * 0.2 ** 2),
                             tracklet(t, 2, bystander, np.eye(2) * 0.2 ** 2)])
    pos = compute_costs(tt, tr, 5.0)
    assert pos.cost[0, 1] <= pos.cost[0, 0]  # positions alone: the bystander is as close
    vel = compute_costs(tt, full, 5.0, velocity_sd_mps=0.3, velocity_half_s=0.5)
    sel = np.isin(np.arange(len(full)), np.flatnonzero((full.t_s > 2.5) & (full.t_s < 3.5)))
    d = vel.row_dist[0]
    mean_car = np.nanmean(d[sel & (full.track_id == 1)])
    mean_by = np.nanmean(d[sel & (full.track_id == 2)])
    assert mean_car < mean_by


def test_no_velocity_across_a_dropout():
    """A track that stops for 3 s and resumes 5 m away: no velocity is made from windows
    that span the dropout (central or causal), and the others stay exact."""
    t = np.r_[np.round(np.arange(0.0, 3.0, 0.1), 6), np.round(np.arange(6.0, 9.0, 0.1), 6)]
    xy = np.column_stack([0.5 * t + np.where(t >= 6.0, 5.0, 0.0), np.zeros_like(t)])
    g = np.zeros(len(t), np.int64)
    for causal in (False, True):
        v = finite_difference_velocity(t, xy, g, 0.5, causal=causal, max_gap_s=1.0)
        ok = np.isfinite(v).all(1)
        assert ok.any()
        np.testing.assert_allclose(v[ok, 0], 0.5, atol=1e-9)
        # windows reaching into the dropout have no velocity
        lo = t - (1.0 if causal else 0.5)
        hi = t if causal else t + 0.5
        into = (hi > 2.9 + 1e-9) & (lo < 6.0 - 1e-9)
        assert not (ok & into).any()
        assert (ok & ~into & (lo >= 0) & (hi <= t[-1])).sum() > 20
    # without the guard the dropout leaks a 5 m jump into the velocity
    v = finite_difference_velocity(t, xy, g, 0.5, max_gap_s=np.inf)
    assert np.nanmax(v[:, 0]) > 1.0


def _greedy_moments(t, period, last=-np.inf):
    """The definition, one frame at a time."""
    out = []
    for tk in t:
        ok = tk >= last + 0.75 * period or tk == last
        if ok:
            last = tk
        out.append(ok)
    return np.array(out, bool), last


@pytest.mark.parametrize("fps,per_s", [(7.0, 7), (10.0, 10), (20.0, 10), (25.0, 12.5),
                                       (30.0, 10), (60.0, 12)])
def test_moment_grid_keeps_about_ten_moments_a_second_at_any_frame_rate(fps, per_s):
    rng = np.random.default_rng(int(fps))
    t = np.arange(0, 20, 1 / fps) + rng.uniform(-0.08, 0.08, int(round(20 * fps))) / fps
    t = np.sort(t)
    keep, last = moment_frames(t, 0.1)
    assert abs(keep.sum() / 20.0 - per_s) <= 0.6
    ref, ref_last = _greedy_moments(t, 0.1)
    np.testing.assert_array_equal(keep, ref)
    assert last == ref_last
    assert moment_frames(t, None)[0].all()


def test_moment_grid_is_the_same_streamed_and_shared_by_rows_of_one_frame():
    rng = np.random.default_rng(3)
    frames = np.cumsum(rng.uniform(0.01, 0.12, 400))
    rows = np.repeat(frames, rng.integers(1, 4, len(frames)))  # several people per frame
    whole, _ = moment_frames(rows, 0.1)
    got, last = [], -np.inf
    for chunk in np.split(rows, np.sort(rng.choice(np.arange(1, len(rows)), 30, False))):
        k, last = moment_frames(chunk, 0.1, last)
        got.append(k)
    streamed = np.concatenate(got)
    # a chunk boundary inside one frame time: the frame's flag must not change
    same = np.flatnonzero(np.diff(rows) == 0)
    np.testing.assert_array_equal(whole[same], whole[same + 1])
    np.testing.assert_array_equal(whole, _greedy_moments(rows, 0.1)[0])
    np.testing.assert_array_equal(streamed, whole)
    # a carried moment later than the first frame (rows before it are no moments)
    np.testing.assert_array_equal(moment_frames(np.array([0.5, 0.6, 0.7]), 0.1, 0.55)[0],
                                  [False, False, True])


def test_costs_count_grid_moments_only():
    tg = tags(np.arange(0, 6.01, 0.2), "A", [0.0, 0.0], np.eye(2) * 0.01)
    tr = tracklet(np.round(np.arange(0, 6.0, 1 / 30), 6), 1, [0.0, 0.0])
    every = compute_costs(tg, tr, u_th=1.5)
    grid = compute_costs(tg, tr, u_th=1.5, moment_period_s=0.1)
    assert every.n_common[0, 0] == 180
    assert grid.n_common[0, 0] == 60
    assert np.isnan(grid.row_dist[0, 1]) and np.isfinite(grid.row_dist[0, 3])
