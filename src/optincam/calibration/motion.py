"""How people move, measured on the walk: the tag filter's process noise (issue 24).

The UKF's ground velocity follows filterpy's piecewise white-noise acceleration model,
``Q = velocity_var * [[dt^4/4, dt^3/2], [dt^3/2, dt^2]]`` per axis and step ``dt``: the
velocity takes a random step of variance ``velocity_var * dt^2`` per step, i.e. diffuses at
``velocity_var * dt`` m^2/s^2 per second. The paper takes ``velocity_var = 4`` (filterpy's
example); how much a walking person's velocity wanders is a property of people and
places, and the calibration walk shows one person walking there.

:func:`walker_process_noise` fits it by maximum likelihood on the walker's camera ground
track (the ground positions a run makes, with their covariances): a constant-velocity
Kalman filter over the track's own frame intervals, its innovations' Gaussian
log-likelihood maximised over the diffusion rate and, jointly, a scale of the positions'
covariances (so a track noisier or steadier than its covariances say is not mistaken for
motion); a grid in log space, then a parabola through the best point. The rate is then
expressed at the UWB readings' median interval (the same diffusion per second).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ProcessNoiseFit", "walker_process_noise"]

#: Diffusion rates searched, m^2/s^3 (log-spaced): from a person gliding at constant
#: speed (0.001: 0.03 m/s of velocity change per second) to one stopping and starting
#: every second (10: 3 m/s per second).
RATE_GRID = np.geomspace(1e-3, 10.0, 41)

#: Scales of the camera positions' covariances searched (0.25-4: their standard deviations
#: half to twice what the ground model says).
SCALE_GRID = np.geomspace(0.25, 4.0, 13)

#: Least camera positions for a fit (about 5 s of a 10 fps track).
MIN_POINTS = 50


@dataclass(frozen=True)
class ProcessNoiseFit:
    """The walk's motion model.

    Attributes:
        rate_m2_s3: Velocity diffusion per second (``velocity_var * dt``).
        velocity_var: ``rate / dt_uwb_s``: the UKF's ``velocity_var`` at the UWB interval.
        dt_uwb_s: The UWB readings' median interval used.
        cov_scale: The fitted scale of the camera positions' covariances.
        n_points: Camera positions used.
        loglik: The maximised log-likelihood.
    """

    rate_m2_s3: float
    velocity_var: float
    dt_uwb_s: float
    cov_scale: float
    n_points: int
    loglik: float


def _cv_loglik(t: np.ndarray, z: np.ndarray, R: np.ndarray, rate: np.ndarray,
               scale: np.ndarray) -> np.ndarray:
    """Gaussian log-likelihoods of the innovations of G 2-D constant-velocity filters.

    Args:
        t: (N,) increasing times.
        z: (N, 2) positions.
        R: (N, 2, 2) their covariances.
        rate: (G,) velocity diffusion per second of each filter.
        scale: (G,) factor on ``R`` of each filter.

    Returns:
        (G,) log-likelihoods.
    """
    G = len(rate)
    H = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    x = np.tile(np.array([z[0, 0], 0.0, z[0, 1], 0.0]), (G, 1))
    P = np.zeros((G, 4, 4))
    P[:, 0, 0] = scale * R[0, 0, 0]
    P[:, 2, 2] = scale * R[0, 1, 1]
    P[:, 1, 1] = P[:, 3, 3] = 1.0  # a walking speed's variance (about 1 m/s)
    ll = np.zeros(G)
    for k in range(1, len(t)):
        dt = t[k] - t[k - 1]
        F = np.kron(np.eye(2), np.array([[1.0, dt], [0.0, 1.0]]))
        q1 = np.array([[dt**3 / 4, dt**2 / 2], [dt**2 / 2, dt]])  # Q_dwn(dt, 1) / dt
        Q = rate[:, None, None] * np.kron(np.eye(2), q1)[None]
        x = x @ F.T
        P = F @ P @ F.T + Q
        S = P[:, [0, 2]][:, :, [0, 2]] + scale[:, None, None] * R[k][None]
        v = z[k][None] - x[:, [0, 2]]
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        Si = np.stack([np.stack([S[:, 1, 1], -S[:, 0, 1]], -1),
                       np.stack([-S[:, 1, 0], S[:, 0, 0]], -1)], -2) / det[:, None, None]
        ll -= 0.5 * (np.einsum("gi,gij,gj->g", v, Si, v) + np.log(det) + 2 * np.log(2 * np.pi))
        K = P @ H.T @ Si  # (G, 4, 2)
        x = x + np.einsum("gij,gj->gi", K, v)
        P = P - K @ (H @ P)
    return ll


def walker_process_noise(t_s: np.ndarray, xy_m: np.ndarray, cov_m2: np.ndarray,
                         dt_uwb_s: float) -> ProcessNoiseFit | None:
    """Fit the walk's velocity diffusion (see the module docstring).

    Args:
        t_s: (N,) camera times of the walker's ground positions.
        xy_m: (N, 2) the positions.
        cov_m2: (N, 2, 2) their covariances.
        dt_uwb_s: The UWB readings' median interval.

    Returns:
        The fit, or None with fewer than :data:`MIN_POINTS` usable positions.
    """
    t = np.asarray(t_s, float)
    z = np.asarray(xy_m, float)
    R = np.asarray(cov_m2, float)
    ok = np.isfinite(t) & np.isfinite(z).all(1) & np.isfinite(R).all(axis=(1, 2))
    t, z, R = t[ok], z[ok], R[ok]
    order = np.argsort(t, kind="stable")
    t, z, R = t[order], z[order], R[order]
    keep = np.r_[True, np.diff(t) > 0]  # one position per time
    t, z, R = t[keep], z[keep], R[keep]
    if len(t) < MIN_POINTS or not (dt_uwb_s > 0):
        return None
    sg, rg = np.meshgrid(SCALE_GRID, RATE_GRID, indexing="ij")
    ll = _cv_loglik(t, z, R, rg.ravel(), sg.ravel()).reshape(sg.shape)
    i, j = np.unravel_index(int(np.argmax(ll)), ll.shape)
    log_r = np.log(RATE_GRID)
    best = log_r[j]
    if 0 < j < len(RATE_GRID) - 1:  # a parabola through the best rate and its neighbours
        y0, y1, y2 = ll[i, j - 1], ll[i, j], ll[i, j + 1]
        den = y0 - 2 * y1 + y2
        if den < 0:
            best = log_r[j] + 0.5 * (y0 - y2) / den * (log_r[1] - log_r[0])
    rate = float(np.exp(best))
    return ProcessNoiseFit(rate_m2_s3=rate, velocity_var=rate / float(dt_uwb_s),
                           dt_uwb_s=float(dt_uwb_s), cov_scale=float(SCALE_GRID[i]),
                           n_points=len(t), loglik=float(ll[i, j]))
