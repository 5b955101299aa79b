"""The batched UKF against filterpy 2.0.0, and its numerical safeguards."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.geometry import AnchorPose, angle_residual, circular_mean
from optincam.uwb.ukf import (
    BatchUkf,
    make_pd,
    merwe_weights,
    process_noise,
    q_discrete_white_noise,
    robust_sqrt,
    sigma_points,
    transition_matrix,
)

filterpy = pytest.importorskip("filterpy")
from filterpy.common import Q_discrete_white_noise  # noqa: E402
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter  # noqa: E402
from filterpy.kalman import unscented_transform as filterpy_ut  # noqa: E402
from scipy.linalg import block_diag  # noqa: E402

VEL_VAR, HEIGHT_VAR, REF_DT = 4.0, 0.25, 0.2


# --------------------------------------------------------------------------- filterpy side


def fx(s: np.ndarray, dt: float) -> np.ndarray:
    out = s.copy()
    out[0] += dt * s[1]
    out[2] += dt * s[3]
    return out


def z_mean(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    if sigmas.shape[1] == 1:
        return Wm @ sigmas
    return np.r_[Wm @ sigmas[:, 0], circular_mean(sigmas[:, 1:], Wm, axis=0)]


def residual_z(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.asarray(a, float) - b
    if d.shape[0] == 3:
        d[1:] = angle_residual(a[1:], b[1:])
    return d


def make_filterpy(anchor: AnchorPose, x0, P0, alpha, beta, kappa) -> UnscentedKalmanFilter:
    def hx(s):
        return anchor.world_to_polar(s[[0, 2, 4]])

    pts = MerweScaledSigmaPoints(5, alpha, beta, kappa)
    f = UnscentedKalmanFilter(5, 3, 0.2, hx, fx, pts, z_mean_fn=z_mean, residual_z=residual_z)
    f.x, f.P = np.array(x0, float), np.array(P0, float)
    return f


def filterpy_Q(dt: float) -> np.ndarray:
    return block_diag(Q_discrete_white_noise(2, dt, VEL_VAR, block_size=2),
                      HEIGHT_VAR * dt / REF_DT)


def simulate_walk(anchor, rng, n, start, vel, behind=False):
    """A walk with variable dt, polar readings, mixed R, some range-only readings."""
    dts = rng.uniform(0.03, 0.6, n)
    s = np.array([start[0], vel[0], start[1], vel[1], 1.1])
    zs, Rs, kinds, truth = [], [], [], []
    for dt in dts:
        s = fx(s, dt)
        if not behind:
            s[[1, 3]] += rng.normal(size=2) * 0.2
        truth.append(s.copy())
        nlos = rng.random() < 0.3
        sd = np.array([0.6, 0.3, 0.3]) if nlos else np.array([0.05, 0.04, 0.04])
        z = anchor.world_to_polar(s[[0, 2, 4]]) + rng.normal(size=3) * sd
        z[1] = angle_residual(z[1], 0.0)
        zs.append(z)
        Rs.append(np.diag(sd**2))
        kinds.append(1 if rng.random() < 0.2 else 3)
    return dts, np.array(zs), np.array(Rs), np.array(kinds), np.array(truth)


# --------------------------------------------------------------------------- tests


def test_q_equals_filterpy_q_discrete_white_noise():
    dts = np.array([0.0, 0.013, 0.2, 0.5, 1.7, 30.0])
    for bs in (1, 2, 3):
        ours = q_discrete_white_noise(dts, 2.5, block_size=bs)
        for d, q in zip(dts, ours, strict=True):
            np.testing.assert_allclose(q, Q_discrete_white_noise(2, d, 2.5, block_size=bs),
                                       rtol=1e-14, atol=0)
    np.testing.assert_allclose(q_discrete_white_noise(0.3, 1.0),
                               Q_discrete_white_noise(2, 0.3, 1.0, block_size=2))
    Q = process_noise(dts, VEL_VAR, HEIGHT_VAR, REF_DT)
    for d, q in zip(dts, Q, strict=True):
        np.testing.assert_allclose(q, filterpy_Q(d), rtol=1e-14, atol=0)
    Qc = process_noise(dts, VEL_VAR, HEIGHT_VAR, None)
    np.testing.assert_allclose(Qc[:, 4, 4], HEIGHT_VAR)
    F = transition_matrix(np.array([0.5]))[0]
    np.testing.assert_allclose(F @ np.array([1, 2, 3, 4, 5.0]), [2, 2, 5, 4, 5])
    # the closed-form prediction is F P F^T + Q
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 5, 5))
    P = A @ np.swapaxes(A, 1, 2)
    x = rng.normal(size=(6, 5))
    ukf = BatchUkf(AnchorPose(np.zeros(3), np.eye(3)), VEL_VAR, HEIGHT_VAR, height_ref_dt_s=REF_DT)
    xp, Pp = ukf.predict_moments(x, P, dts)
    F = transition_matrix(dts)
    np.testing.assert_allclose(xp, (F @ x[:, :, None])[:, :, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(Pp, F @ P @ np.swapaxes(F, 1, 2) + Q, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 2.0, 0.0), (0.1, 2.0, -1.0),
                                              (0.5, 2.0, 3.0)])
def test_sigma_points_and_weights_equal_filterpy(alpha, beta, kappa):
    rng = np.random.default_rng(3)
    pts = MerweScaledSigmaPoints(5, alpha, beta, kappa)
    w = merwe_weights(5, alpha, beta, kappa)
    np.testing.assert_allclose(w.Wm, pts.Wm, rtol=1e-14)
    np.testing.assert_allclose(w.Wc, pts.Wc, rtol=1e-14)
    A = rng.normal(size=(4, 5, 5))
    P = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(5)
    x = rng.normal(size=(4, 5))
    ours = sigma_points(x, P, w)
    for i in range(4):
        np.testing.assert_allclose(ours[i], pts.sigma_points(x[i], P[i]), atol=1e-12)


@pytest.mark.parametrize("alpha,beta,kappa", [(1.0, 2.0, 0.0), (0.1, 2.0, -1.0)])
def test_matches_filterpy_on_simulated_walks(alpha, beta, kappa):
    """Three tags filtered in one batch, each against its own filterpy 2.0.0 filter."""
    rng = np.random.default_rng(7)
    anchor = AnchorPose.from_yaw_pitch_roll([0.5, -0.2, 2.0], 0.4, 0.15, 0.02)
    ukf = BatchUkf(anchor, VEL_VAR, HEIGHT_VAR, alpha, beta, kappa, REF_DT)
    B, n = 3, 120
    walks = [simulate_walk(anchor, rng, n, (3 + i, -1 + i), (0.6, 0.3 * i)) for i in range(B)]
    x = np.array([[3.0 + i, 0.0, -1.0 + i, 0.0, 1.0] for i in range(B)])
    P = np.stack([np.diag([0.5, 1.0, 0.5, 1.0, 0.25])] * B)
    refs = [make_filterpy(anchor, x[i], P[i], alpha, beta, kappa) for i in range(B)]
    worst_x = worst_P = 0.0
    for k in range(n):
        dt = np.array([w[0][k] for w in walks])
        xp, Pp, sig = ukf.predict(x, P, dt)
        kinds = np.array([w[3][k] for w in walks])
        x_new, P_new = xp.copy(), Pp.copy()
        m3 = kinds == 3
        if m3.any():
            z = np.array([w[1][k] for w in walks])[m3]
            R = np.array([w[2][k] for w in walks])[m3]
            u = ukf.update(xp[m3], Pp[m3], sig[m3], z, R)
            assert u.ok.all()
            x_new[m3], P_new[m3] = u.x, u.P
        if (~m3).any():
            r = np.array([w[1][k][0] for w in walks])[~m3]
            Rr = np.array([w[2][k][0, 0] for w in walks])[~m3]
            u = ukf.update_range(xp[~m3], Pp[~m3], sig[~m3], r, Rr)
            x_new[~m3], P_new[~m3] = u.x, u.P
        x, P = x_new, P_new
        for i, f in enumerate(refs):
            f.Q = filterpy_Q(dt[i])
            f.predict(dt=dt[i])
            zi, Ri = walks[i][1][k], walks[i][2][k]
            if kinds[i] == 3:
                f.update(zi, R=Ri)
            else:
                f.update(zi[:1], R=Ri[:1, :1], hx=lambda s: ukf.h_range(s))
            worst_x = max(worst_x, np.abs(f.x - x[i]).max())
            worst_P = max(worst_P, np.abs(f.P - P[i]).max())
    assert worst_x < 1e-6 and worst_P < 1e-6, (worst_x, worst_P)


def test_propagate_mode_matches_filterpy_1_4_5_semantics():
    """sigma_mode='propagate': the update uses f(sigma points of the posterior), as 1.4.5."""
    rng = np.random.default_rng(11)
    anchor = AnchorPose.from_yaw_pitch_roll([0, 0, 2.0], 0.0, 0.1)
    ukf = BatchUkf(anchor, VEL_VAR, HEIGHT_VAR, sigma_mode="propagate")
    dts, zs, Rs, _, _ = simulate_walk(anchor, rng, 80, (4, 0), (0.5, 0.5))
    x = np.array([[4.0, 0, 0, 0, 1.0]])
    P = np.diag([0.5, 1.0, 0.5, 1.0, 0.25])[None]
    f = make_filterpy(anchor, x[0], P[0], 1.0, 2.0, 0.0)
    worst = 0.0
    for dt, z, R in zip(dts, zs, Rs, strict=True):
        xp, Pp, sig = ukf.predict(x, P, np.array([dt]))
        u = ukf.update(xp, Pp, sig, z[None], R[None])
        x, P = u.x, u.P
        f.Q = filterpy_Q(dt)
        f.compute_process_sigmas(dt)  # 1.4.5's predict: no re-draw after the transform
        f.x, f.P = filterpy_ut(f.sigmas_f, f.Wm, f.Wc, f.Q)
        f.update(z, R=R)
        worst = max(worst, np.abs(f.x - x[0]).max(), np.abs(f.P - P[0]).max())
    assert worst < 1e-6
    # and it really differs from the 2.0.0 semantics
    ukf2 = BatchUkf(anchor, VEL_VAR, HEIGHT_VAR)
    x0 = np.array([[4.0, 0, 0, 0, 1.0]])
    P0 = np.diag([0.5, 1.0, 0.5, 1.0, 0.25])[None]
    a = ukf.update(*ukf.predict(x0, P0, np.array([0.5])), zs[0][None], Rs[0][None])
    b = ukf2.update(*ukf2.predict(x0, P0, np.array([0.5])), zs[0][None], Rs[0][None])
    assert np.abs(a.x - b.x).max() > 1e-4


def test_azimuth_wraparound_behind_the_anchor():
    """A tag walking behind the anchor across azimuth +-180 degrees."""
    rng = np.random.default_rng(5)
    anchor = AnchorPose.from_yaw_pitch_roll([0, 0, 1.5], 0.0)
    ukf = BatchUkf(anchor, VEL_VAR, HEIGHT_VAR)
    n = 60
    dts = np.full(n, 0.2)
    truth = np.column_stack([np.full(n, -4.0), -3.0 + 1.0 * np.cumsum(dts), np.full(n, 1.0)])
    pol = anchor.world_to_polar(truth)
    assert pol[:, 1].max() > 3.0 and pol[:, 1].min() < -3.0  # crosses the cut
    zs = pol + rng.normal(size=(n, 3)) * [0.03, 0.02, 0.02]
    zs[:, 1] = angle_residual(zs[:, 1], 0.0)
    R = np.diag([0.03, 0.02, 0.02]) ** 2
    x = np.array([[-4.0, 0.0, -3.0, 1.0, 1.0]])
    P = np.diag([0.3, 0.5, 0.3, 0.5, 0.1])[None]
    f = make_filterpy(anchor, x[0], P[0], 1.0, 2.0, 0.0)
    err = []
    for k in range(n):
        xp, Pp, sig = ukf.predict(x, P, dts[k:k + 1])
        u = ukf.update(xp, Pp, sig, zs[k][None], R[None])
        x, P = u.x, u.P
        assert abs(u.innovation[0, 1]) < 0.2  # no 2*pi jumps in the innovation
        f.Q = filterpy_Q(dts[k])
        f.predict(dt=dts[k])
        f.update(zs[k], R=R)
        np.testing.assert_allclose(x[0], f.x, atol=1e-6)
        err.append(np.linalg.norm(x[0, [0, 2]] - truth[k, :2]))
    err = np.array(err)
    assert np.sqrt(np.mean(err**2)) < 0.12 and err[10:18].max() < 0.2  # smooth at the cut


def test_covariance_symmetric_pd_under_extreme_inputs():
    anchor = AnchorPose.from_yaw_pitch_roll([0, 0, 1.5], 0.2, 0.1)
    ukf = BatchUkf(anchor, VEL_VAR, HEIGHT_VAR)
    x = np.array([[3.0, 0, 1, 0, 1.0], [0.0, 0, 0, 0, 1.5], [1e4, 5, -1e4, 5, 1.0],
                  [3.0, 0, 1, 0, 1.0], [2.0, 0, 2, 0, 1.0], [3.0, 1, 0, 1, 1.0]])
    P = np.stack([np.diag([1e-14, 1e-14, 1e-14, 1e-14, 1e-14]), np.eye(5) * 1e-3,
                  np.eye(5) * 1e6, np.diag([1e8, 1e-8, 1e8, 1e-8, 1.0]),
                  np.ones((5, 5)) + 1e-15 * np.eye(5),  # rank one
                  np.eye(5)])
    dt = np.array([1e-6, 0.2, 1e4, 0.2, 0.2, 0.0])
    z = np.array([[3.1, 0.3, 0.0], [0.0, 0.0, 0.0], [1e6, 3.1, -1.5], [1e3, -3.1, 1.5],
                  [2.8, 0.7, -0.1], [1e-9, 0.0, 1.5]])
    R = np.stack([np.diag([1e-14, 1e-14, 1e-14]), np.diag([1e-2, 1e-3, 1e-3]),
                  np.diag([1e12, 10.0, 10.0]), np.diag([1e-12, 1e-12, 1e-12]),
                  np.diag([1e-2, 1e-3, 1e-3]), np.diag([1e-2, 1e-3, 1e-3])])
    for _ in range(5):
        xp, Pp, sig = ukf.predict(x, P, dt)
        assert np.isfinite(sig).all()
        u = ukf.update(xp, Pp, sig, z, R)
        x, P = u.x, u.P
        assert np.isfinite(x).all() and np.isfinite(P).all()
        np.testing.assert_array_equal(P, np.swapaxes(P, 1, 2))
        assert (np.linalg.eigvalsh(P).min(axis=1) > 0).all()
        ur = ukf.update_range(xp, Pp, sig, z[:, 0], R[:, 0, 0])
        assert np.isfinite(ur.P).all()
        assert (np.linalg.eigvalsh(ur.P).min(axis=1) > 0).all()


def test_robust_sqrt_falls_back_and_make_pd_repairs():
    good = np.diag([1.0, 2.0, 3.0])
    indefinite = np.array([[1.0, 2.0, 0], [2.0, 1.0, 0], [0, 0, 1.0]])
    semidef = np.ones((3, 3))
    A = np.stack([good, indefinite, semidef])
    S, A_used, repaired = robust_sqrt(A)
    assert repaired.tolist() == [False, True, True]
    np.testing.assert_allclose(S @ np.swapaxes(S, 1, 2), A_used, atol=1e-9)
    np.testing.assert_allclose(A_used[0], good)
    assert (np.linalg.eigvalsh(A_used).min(axis=1) > -1e-12).all()
    np.testing.assert_allclose(A_used[2], semidef, atol=1e-5)
    Pp = make_pd(A)
    assert (np.linalg.eigvalsh(Pp).min(axis=1) > 0).all()
    np.testing.assert_allclose(Pp[0], good)
    S_nan, _, rep = robust_sqrt(np.full((1, 3, 3), np.nan))
    assert rep[0] and np.isnan(S_nan).all()


def test_range_only_update_reduces_range_uncertainty_only():
    anchor = AnchorPose.from_yaw_pitch_roll([0, 0, 1.0], 0.3)
    ukf = BatchUkf(anchor, VEL_VAR, HEIGHT_VAR)
    x = np.array([[4.0, 0.0, 2.0, 0.0, 1.0]])  # level with the anchor: radial = horizontal
    P = np.diag([0.1, 0.7, 0.1, 0.7, 0.1])[None]
    sig = sigma_points(x, P, ukf.weights)
    r_true = float(ukf.h_range(x)[0, 0])
    u = ukf.update_range(x, P, sig, np.array([r_true + 0.3]), np.array([0.01]))
    d = x[0, [0, 2, 4]] - anchor.position_m
    radial = d / np.linalg.norm(d)
    tang = np.cross(radial, [0, 0, 1.0])
    tang /= np.linalg.norm(tang)
    up = np.cross(tang, radial)
    Pp_pos = u.P[0][np.ix_([0, 2, 4], [0, 2, 4])]
    P_pos = P[0][np.ix_([0, 2, 4], [0, 2, 4])]
    assert radial @ Pp_pos @ radial < 0.25 * (radial @ P_pos @ radial)
    for v in (tang, up):
        assert v @ Pp_pos @ v == pytest.approx(v @ P_pos @ v, rel=1e-4)
    np.testing.assert_allclose(u.P[0][[1, 3], [1, 3]], P[0][[1, 3], [1, 3]], rtol=1e-9)
    # the mean moves along the radial direction
    step = u.x[0, [0, 2, 4]] - x[0, [0, 2, 4]]
    assert abs(step @ tang) < 0.01 * (step @ radial) and step @ radial > 0.2
