"""RTS smoothing of the tag filter: exactness on a linear-Gaussian model, accuracy on UWB
walks, fixed-lag causality, track segments."""

from __future__ import annotations

import math

import numpy as np
import pytest

from optincam.uwb import UwbTrackerConfig, track_tags
from optincam.uwb.smoother import FilterHistory, smooth_history
from optincam.uwb.tracker import TagTracker, add_smoothed_columns
from optincam.uwb.ukf import process_noise, transition_matrix

from .test_tracker import make_calibration, rmse_xy, walk_readings


def _linear_kf(rng: np.random.Generator, n: int = 60, var: float = 4.0
               ) -> tuple[FilterHistory, dict[str, np.ndarray]]:
    """A linear Kalman filter on the tracker's motion model with position measurements.

    Returns its history (as the tracker records it) and everything a reference RTS
    needs."""
    dt = rng.uniform(0.1, 0.3, n)
    dt[0] = 0.0
    t = np.cumsum(dt)
    H = np.zeros((3, 5))
    H[0, 0] = H[1, 2] = H[2, 4] = 1.0
    R = np.diag([0.3, 0.5, 0.1]) ** 2
    x_true = np.array([1.0, 0.5, 2.0, -0.3, 1.0])
    x = np.array([0.0, 0.0, 0.0, 0.0, 1.0])
    P = np.diag([4.0, 1.0, 4.0, 1.0, 0.5])
    xs, Ps, xp_all, Pp_all, Fs = [], [], [], [], []
    truth = []
    for k in range(n):
        F = transition_matrix(np.array([dt[k]]))[0]
        Q = process_noise(np.array([dt[k]]), var, 0.25)[0]
        if k > 0:
            x_true = F @ x_true + rng.multivariate_normal(np.zeros(5), Q + 1e-12 * np.eye(5))
            xp, Pp = F @ x, F @ P @ F.T + Q
        else:
            xp, Pp = np.full(5, np.nan), np.full((5, 5), np.nan)
        truth.append(x_true.copy())
        z = H @ x_true + rng.multivariate_normal(np.zeros(3), R)
        xa, Pa = (x, P) if k == 0 else (xp, Pp)
        S = H @ Pa @ H.T + R
        K = Pa @ H.T @ np.linalg.inv(S)
        x = xa + K @ (z - H @ xa)
        P = (np.eye(5) - K @ H) @ Pa
        P = 0.5 * (P + P.T)
        xs.append(x.copy())
        Ps.append(P.copy())
        xp_all.append(xp)
        Pp_all.append(Pp)
        Fs.append(F)
    h = FilterHistory(t_s=t, tag=np.zeros(n, np.int64), segment=np.zeros(n, np.int64),
                      used=np.ones(n, bool), x=np.array(xs), P=np.array(Ps),
                      x_prior=np.array(xp_all), P_prior=np.array(Pp_all))
    return h, {"F": np.array(Fs), "truth": np.array(truth)}


def _reference_rts(h: FilterHistory, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The textbook RTS backward pass, one step at a time."""
    n = len(h)
    xs, Ps = h.x.copy(), h.P.copy()
    for k in range(n - 2, -1, -1):
        C = h.P[k] @ F[k + 1].T @ np.linalg.inv(h.P_prior[k + 1])
        xs[k] = h.x[k] + C @ (xs[k + 1] - h.x_prior[k + 1])
        Ps[k] = h.P[k] + C @ (Ps[k + 1] - h.P_prior[k + 1]) @ C.T
    return xs, Ps


def test_rts_equals_the_reference_on_a_linear_gaussian_model():
    h, ref = _linear_kf(np.random.default_rng(0))
    sm = smooth_history(h)
    xs, Ps = _reference_rts(h, ref["F"])
    np.testing.assert_allclose(sm.x, xs, atol=1e-9)
    np.testing.assert_allclose(sm.P, Ps, atol=1e-9)
    # smoothing never increases the variance, and the last state is the filtered one
    assert (np.trace(sm.P, axis1=1, axis2=2) <= np.trace(h.P, axis1=1, axis2=2) + 1e-12).all()
    np.testing.assert_allclose(sm.x[-1], h.x[-1])


def test_rts_reduces_the_error_of_the_linear_filter():
    errs = []
    for seed in range(5):
        h, ref = _linear_kf(np.random.default_rng(seed), n=120)
        sm = smooth_history(h)
        pos = [0, 2]
        ef = h.x[:, pos] - ref["truth"][:, pos]
        es = sm.x[:, pos] - ref["truth"][:, pos]
        errs.append((np.mean(ef**2), np.mean(es**2)))
    errs = np.array(errs)
    assert errs[:, 1].mean() < 0.8 * errs[:, 0].mean()


def test_fixed_lag_zero_is_the_filter_and_a_long_lag_is_full_smoothing():
    h, _ = _linear_kf(np.random.default_rng(3))
    np.testing.assert_allclose(smooth_history(h, 0.0).x, h.x)
    full = smooth_history(h)
    np.testing.assert_allclose(smooth_history(h, 1e3).x, full.x, atol=1e-12)
    mid = smooth_history(h, 1.0)
    # in between: closer to the full smoother than the filter is
    assert np.abs(mid.x - full.x).sum() < np.abs(h.x - full.x).sum()


def test_fixed_lag_is_causal_with_its_lag():
    """The lag-L state at t_k only depends on the filter's rows up to t_k + L."""
    h, _ = _linear_kf(np.random.default_rng(4), n=80)
    lag = 0.8
    sm = smooth_history(h, lag)
    cut = 50
    trunc = FilterHistory(*(getattr(h, f)[:cut] for f in
                            ("t_s", "tag", "segment", "used", "x", "P", "x_prior", "P_prior")))
    sm_t = smooth_history(trunc, lag)
    known = h.t_s[:cut] + lag <= h.t_s[cut - 1]
    assert known.sum() > 30
    np.testing.assert_allclose(sm_t.x[known], sm.x[:cut][known], atol=1e-12)


def test_smoothed_tag_tracks_beat_the_filter_on_uwb_walks():
    cal = make_calibration()
    rd, truth = walk_readings(cal, np.random.default_rng(5), n_tags=3, duration_s=30.0,
                              p_nlos=0.2)
    tracks = track_tags(rd, cal)
    sm = tracks.extra
    assert {"x_smooth_m", "y_smooth_m", "cov_smooth_xx", "smooth_lag_s"} <= set(sm)
    assert np.isinf(sm["smooth_lag_s"]).all()
    ok = np.isfinite(sm["x_smooth_m"])
    assert ok.mean() > 0.9
    e_f = tracks.xyz_world_m[ok, :2] - truth[tracks.extra["reading_index"][ok], :2]
    e_s = np.column_stack([sm["x_smooth_m"][ok], sm["y_smooth_m"][ok]]) - \
        truth[tracks.extra["reading_index"][ok], :2]
    assert np.sqrt(np.mean(np.sum(e_s**2, 1))) < 0.85 * np.sqrt(np.mean(np.sum(e_f**2, 1)))
    # smoothed variances are below the filtered ones
    assert (sm["cov_smooth_xx"][ok] <= tracks.cov_xy_m2[ok, 0, 0] + 1e-9).all()
    # the spec columns stay the filtered states
    plain = track_tags(rd, cal, UwbTrackerConfig(smoother="none"))
    np.testing.assert_allclose(plain.xyz_world_m, tracks.xyz_world_m)
    assert "x_smooth_m" not in plain.extra
    assert rmse_xy(plain, truth) == pytest.approx(rmse_xy(tracks, truth))


def test_smoothing_stays_within_track_segments_and_skips_unused_rows():
    cal = make_calibration()
    rd, _ = walk_readings(cal, np.random.default_rng(6), n_tags=1, duration_s=20.0)
    # a 3 s silence ends the track; one failed round leaves an unused row
    t = rd.t_s.copy()
    t[t > 10.0] += 3.0
    r = rd.range_m.copy()
    r[5] = np.nan
    rd = type(rd)(t_s=t, tag_id=rd.tag_id, range_m=r, azimuth_rad=rd.azimuth_rad,
                  elevation_rad=rd.elevation_rad)
    tracker = TagTracker(cal, record_history=True)
    tracks = tracker.update(rd)
    hist = tracker.history()
    assert len(hist) == len(tracks)
    assert set(tracks.extra["segment"].tolist()) == {0, 1}
    out = add_smoothed_columns(tracks, hist)
    unused = tracks.extra["used"] == 0
    assert unused.any() and np.isnan(out.extra["x_smooth_m"][unused]).all()
    # the smoother of segment 0 does not see segment 1: smoothing segment 0 alone agrees
    seg0 = tracks.extra["segment"] == 0
    h0 = FilterHistory(*(getattr(hist, f)[seg0] for f in
                         ("t_s", "tag", "segment", "used", "x", "P", "x_prior", "P_prior")))
    np.testing.assert_allclose(smooth_history(h0).x, smooth_history(hist).x[seg0],
                               equal_nan=True)
    last0 = np.flatnonzero(seg0 & ~unused)[-1]
    np.testing.assert_allclose(out.extra["x_smooth_m"][last0], tracks.xyz_world_m[last0, 0])


def test_history_rejects_bad_lag_and_empty_input():
    h, _ = _linear_kf(np.random.default_rng(7), n=5)
    with pytest.raises(ValueError):
        smooth_history(h, -1.0)
    empty = FilterHistory.concat([])
    assert len(smooth_history(empty).x) == 0
    with pytest.raises(ValueError):
        UwbTrackerConfig(smoother="ukf")
    assert math.isinf(smooth_history(h).lag_s)


def test_refined_columns_are_a_second_fixed_lag():
    """``refine_lag_s``: the refined columns are the fixed-lag states of that lag, beside
    the smoothed columns of ``smoother_lag_s``, and closer to the truth than those."""
    cal = make_calibration()
    rd, truth = walk_readings(cal, np.random.default_rng(8), n_tags=2, duration_s=30.0,
                              p_nlos=0.2)
    tracks = track_tags(rd, cal, UwbTrackerConfig(smoother_lag_s=0.0, refine_lag_s=2.0))
    two = track_tags(rd, cal, UwbTrackerConfig(smoother_lag_s=2.0))
    e = tracks.extra
    np.testing.assert_allclose(e["x_refined_m"], two.extra["x_smooth_m"], equal_nan=True)
    np.testing.assert_allclose(e["cov_refined_yy"], two.extra["cov_smooth_yy"], equal_nan=True)
    assert (e["refined_lag_s"] == 2.0).all() and (e["smooth_lag_s"] == 0.0).all()
    ok = np.isfinite(e["x_refined_m"])
    idx = tracks.extra["reading_index"][ok]
    err_f = np.linalg.norm(np.column_stack([e["x_smooth_m"], e["y_smooth_m"]])[ok]
                           - truth[idx, :2], axis=1)
    err_r = np.linalg.norm(np.column_stack([e["x_refined_m"], e["y_refined_m"]])[ok]
                           - truth[idx, :2], axis=1)
    assert np.sqrt(np.mean(err_r**2)) < np.sqrt(np.mean(err_f**2))
    with pytest.raises(ValueError, match="refine_lag_s"):
        UwbTrackerConfig(refine_lag_s=-1.0)
