"""Anchor pose, head width and tag height from UWB/camera position pairs (paper Eq. 8), RANSAC.

The pairs. For reading ``i`` of the walking tag carrier:

* ``l_i`` (3,): the tag in the anchor's local frame, ``polar_to_local(range, az, el)``;
  its world position is ``p_uwb_i = a + R l_i`` for the anchor position ``a`` and rotation
  ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (as :meth:`AnchorPose.from_yaw_pitch_roll`).
* ``q_i`` (3,): the head at unit head width: the camera puts the head at
  ``c + w_r q_i`` (``c`` the camera centre; depth ``f_x w_r / w_p`` along the ray through
  the head-box centre, so the point is linear in ``w_r``). The paper compares
  ``p_cam_i = (x, y of that head point, h_tag)`` with ``p_uwb_i``.

The residual of a reading is the 3-D difference ``p_uwb_i - p_cam_i``.

Identifiability. ``w_r`` scales the camera points about the camera centre and the UWB range
gives metric scale, so ``w_r`` and the anchor's ``x, y``, yaw, pitch and roll are fixed by a
walk that spreads over the area. The anchor height ``a_z`` and the tag height ``h_tag``
enter only as ``a_z - h_tag`` (the camera sees heads, never the tag), so one of them must
be given: by default ``h_tag`` is held at its prior value and ``a_z`` estimated; with a
measured anchor height, ``a_z`` is held and ``h_tag`` estimated.

Method (:func:`fit_pose_ransac`):

1. Hypotheses in closed form. For each pitch of a small grid (roll 0), the tilted local
   points ``m_i = Ry(pitch) l_i`` relate to the camera points by a 2-D similarity in the
   ground plane, ``m_xy = alpha q_xy + beta`` (complex numbers: ``alpha = w_r e^{-i yaw}``,
   ``beta = e^{-i yaw} (c_xy - a_xy)``), and ``a_z - h_tag = -mean(m_z)``. Each random
   sample of ``sample_size`` readings gives one hypothesis by least squares (vectorised
   over all samples); hypotheses with an implausible ``w_r`` or too little spread are
   dropped.
2. Scoring: inlier count (3-D distance below the threshold, which grows with the range),
   ties broken by the MSAC cost ``sum min(d^2 / threshold^2, 1)``.
3. Refinement: nonlinear least squares (``scipy.optimize.least_squares``, robust loss) of
   all free parameters on the inliers of the best hypothesis, then again on the new
   inliers, until the inlier set stops changing. Given walking directions, the tag's
   horizontal offset from the head in the body frame (forward, right) is estimated too.

:func:`refine_pose_weighted` then refits with every residual whitened by the two sensors'
covariances (UWB noise through the polar Jacobian, camera depth noise scaled by ``w_r``),
which removes the errors-in-variables shrinkage of ``w_r`` that noisy camera depths cause
in the Euclidean fit, and relabels inliers by Mahalanobis distance.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from optincam.geometry.anchor import AnchorPose

__all__ = [
    "PARAM_NAMES",
    "PoseFit",
    "PoseFitConfig",
    "WeightedFitConfig",
    "estimate_uwb_sigma",
    "fit_pose_ransac",
    "pose_residuals",
    "refine_pose_weighted",
    "rotation_zyx",
    "yaw_pitch_roll",
]

#: With metric camera points (:func:`fit_pose_ransac`'s ``fixed_scale``) hypotheses whose
#: camera-to-UWB scale is off by more than this factor are implausible: a camera
#: calibration and a UWB range that disagree by 25 % on distances would be broken devices,
#: while a hypothesis built on NLoS readings or a bad sample easily is.
FIXED_SCALE_TOLERANCE = 1.25

#: Order of the parameter vector of :func:`pose_residuals`.
PARAM_NAMES = ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad", "roll_rad", "head_width_m",
               "tag_height_m", "tag_forward_m", "tag_right_m")
_NP = len(PARAM_NAMES)


def rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """``Rz(yaw) Ry(pitch) Rx(roll)``, as :meth:`AnchorPose.from_yaw_pitch_roll`.

    Returns:
        (3, 3) rotation (anchor-local to world).
    """
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def yaw_pitch_roll(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_zyx`.

    Args:
        R: (3, 3) rotation.

    Returns:
        (3,) ``yaw, pitch, roll`` in radians.
    """
    R = np.asarray(R, float)
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    return np.array([math.atan2(R[1, 0], R[0, 0]), pitch, math.atan2(R[2, 1], R[2, 2])])


@dataclass(frozen=True)
class PoseFitConfig:
    """RANSAC and least-squares settings of the pose fit.

    Attributes:
        threshold_m: Inlier threshold on the 3-D distance between ``p_uwb`` and ``p_cam`` at
            zero range (default 0.4 m).
        threshold_per_m: Growth of the threshold with the reading's range (default
            0.05 m per metre: angle noise moves far readings more), so a reading at range
            ``r`` is an inlier when its distance is below ``threshold_m +
            threshold_per_m * r`` (0.65 m at 5 m). Line-of-sight readings of the simulator
            and of the paper's hardware stay within that; NLoS ones are off by 0.5 to a few
            metres.
        iterations: Random samples per pitch of the grid (default 300).
        sample_size: Readings per sample (default 3; 2 is the minimum).
        pitch_grid_deg: Anchor pitches tried for the hypotheses (default -40 to 40 by 10;
            positive tilts the boresight down).
        head_width_bounds_m: Plausible real head widths (default 0.05 to 0.6 m).
        loss: Robust loss of the refinement (``scipy.optimize.least_squares``'s ``loss``).
        f_scale_m: Soft margin of the robust loss (default 0.25 m).
        max_refinements: Most refit rounds on updated inliers (default 10).
        min_inliers: Fewest inliers of an acceptable fit (default 8).
        max_tag_offset_m: Bound of the tag's horizontal offsets from the head in the body
            frame, when estimated (default 0.4 m).
        z_weight: Weight of the vertical residual component (default 1.0).
    """

    threshold_m: float = 0.4
    threshold_per_m: float = 0.05
    iterations: int = 300
    sample_size: int = 3
    pitch_grid_deg: tuple[float, ...] = (-40.0, -30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0,
                                         40.0)
    head_width_bounds_m: tuple[float, float] = (0.05, 0.6)
    loss: str = "soft_l1"
    f_scale_m: float = 0.25
    max_refinements: int = 10
    min_inliers: int = 8
    max_tag_offset_m: float = 0.4
    z_weight: float = 1.0

    def __post_init__(self) -> None:
        if not self.threshold_m > 0:
            raise ValueError(f"threshold_m must be positive, got {self.threshold_m}")
        if not self.threshold_per_m >= 0:
            raise ValueError(f"threshold_per_m must be >= 0, got {self.threshold_per_m}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.sample_size < 2:
            raise ValueError(f"sample_size must be >= 2, got {self.sample_size}")
        lo, hi = self.head_width_bounds_m
        if not 0 < lo < hi:
            raise ValueError(f"head_width_bounds_m must be 0 < lo < hi, got {(lo, hi)}")
        if not self.pitch_grid_deg:
            raise ValueError("pitch_grid_deg must not be empty")


@dataclass(frozen=True)
class PoseFit:
    """Result of :func:`fit_pose_ransac`.

    Attributes:
        anchor: The anchor pose.
        head_width_m: Real head width ``w_r``.
        tag_height_m: Tag height ``h_tag``.
        params: (10,) the parameter vector (order :data:`PARAM_NAMES`; the tag offsets are
            0 when not estimated).
        inliers: (N,) bool, the final inliers.
        distance_m: (N,) 3-D distance ``|p_uwb - p_cam|`` of every pair under the fit.
        n_hypotheses: Hypotheses scored.
        n_refinements: Least-squares rounds run.
        threshold_m: (N,) the inlier threshold of every pair.
    """

    anchor: AnchorPose
    head_width_m: float
    tag_height_m: float
    params: np.ndarray
    inliers: np.ndarray
    distance_m: np.ndarray
    n_hypotheses: int
    n_refinements: int
    threshold_m: np.ndarray

    @property
    def n_inliers(self) -> int:
        """Number of inliers."""
        return int(self.inliers.sum())


def pose_residuals(params: np.ndarray, local_m: np.ndarray, cam_q: np.ndarray,
                   cam_centre_m: np.ndarray, heading_xy: np.ndarray | None = None
                   ) -> np.ndarray:
    """``p_uwb - p_cam`` of every pair.

    Args:
        params: (10,) parameters in :data:`PARAM_NAMES` order.
        local_m: (N, 3) tag positions in the anchor's local frame.
        cam_q: (N, 3) head points at unit head width, relative to the camera centre.
        cam_centre_m: (3,) camera centre in the world.
        heading_xy: (N, 2) unit walking directions, or None: the tag sits at
            ``tag_forward_m`` ahead of and ``tag_right_m`` to the right of the head's
            vertical (a pocket); None ignores the two offsets.

    Returns:
        (N, 3) residuals in metres.
    """
    p = np.asarray(params, float)
    R = rotation_zyx(p[3], p[4], p[5])
    uwb = local_m @ R.T + p[:3]
    res = np.empty_like(uwb)
    res[:, :2] = uwb[:, :2] - (cam_centre_m[:2] + p[6] * cam_q[:, :2])
    if heading_xy is not None:
        f = heading_xy
        res[:, 0] -= p[8] * f[:, 0] + p[9] * f[:, 1]
        res[:, 1] -= p[8] * f[:, 1] - p[9] * f[:, 0]
    res[:, 2] = uwb[:, 2] - p[7]
    return res


def _tilt(pitch: float) -> np.ndarray:
    return rotation_zyx(0.0, pitch, 0.0)


def _hypotheses(m: np.ndarray, q: np.ndarray, idx: np.ndarray, wr_bounds: tuple[float, float],
                min_spread_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form 2-D similarity hypotheses from samples.

    Args:
        m: (N, 3) tilted local points.
        q: (N, 3) unit-head-width camera points (relative to the camera centre).
        idx: (K, s) sample indices.
        wr_bounds: Plausible head widths.
        min_spread_m: Smallest RMS spread of a sample's points about their mean.

    Returns:
        ``(alpha (K,), beta (K,), c (K,), ok (K,))``: complex ``alpha``, ``beta``, the
        mean tilted height ``c`` and which hypotheses are plausible.
    """
    qc = q[:, 0] + 1j * q[:, 1]
    mc = m[:, 0] + 1j * m[:, 1]
    qs, ms = qc[idx], mc[idx]  # (K, s)
    qd = qs - qs.mean(1, keepdims=True)
    md = ms - ms.mean(1, keepdims=True)
    den = np.sum(np.abs(qd) ** 2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        alpha = np.sum(np.conj(qd) * md, axis=1) / den
    beta = ms.mean(1) - alpha * qs.mean(1)
    c = m[idx, 2].mean(1)
    wr = np.abs(alpha)
    spread = np.sqrt(np.mean(np.abs(md) ** 2, axis=1))
    ok = (np.isfinite(alpha) & (wr >= wr_bounds[0]) & (wr <= wr_bounds[1])
          & (spread >= min_spread_m))
    return alpha, beta, c, ok


def _score(m: np.ndarray, q: np.ndarray, alpha: np.ndarray, beta: np.ndarray, c: np.ndarray,
           threshold: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(inlier counts (K,), MSAC costs (K,)) of hypotheses over all pairs."""
    qc = q[:, 0] + 1j * q[:, 1]
    mc = m[:, 0] + 1j * m[:, 1]
    rxy = np.abs(mc[None, :] - (alpha[:, None] * qc[None, :] + beta[:, None]))
    rz = m[None, :, 2] - c[:, None]
    d2 = rxy * rxy + rz * rz
    t2 = (threshold * threshold)[None, :]
    return (d2 < t2).sum(1), (np.minimum(d2, t2) / t2).sum(1)


def _initial_params(alpha: complex, beta: complex, c: float, pitch: float,
                    cam_centre_m: np.ndarray, tag_height_m: float,
                    anchor_height_m: float | None) -> np.ndarray:
    wr = abs(alpha)
    yaw = -math.atan2(alpha.imag, alpha.real)
    a_xy = (cam_centre_m[0] + 1j * cam_centre_m[1]) - np.exp(1j * yaw) * beta
    diff = -c  # a_z - h_tag
    if anchor_height_m is None:
        h, az = tag_height_m, tag_height_m + diff
    else:
        az, h = anchor_height_m, anchor_height_m - diff
    return np.array([a_xy.real, a_xy.imag, az, yaw, pitch, 0.0, wr, h, 0.0, 0.0])


def fit_pose_ransac(local_m: np.ndarray, cam_q: np.ndarray, cam_centre_m: np.ndarray,
                    config: PoseFitConfig = PoseFitConfig(),
                    rng: np.random.Generator | None = None, *, tag_height_m: float = 1.0,
                    anchor_height_m: float | None = None,
                    heading_xy: np.ndarray | None = None,
                    fixed_scale: float | None = None) -> PoseFit:
    """Fit anchor pose, head width and tag height to position pairs (see the module doc).

    Args:
        local_m: (N, 3) tag positions in the anchor's local frame (from the polar readings).
        cam_q: (N, 3) head points at unit head width relative to the camera centre (the
            camera's head point is ``cam_centre_m + w_r * cam_q``).
        cam_centre_m: (3,) camera centre.
        config: RANSAC and least-squares settings.
        rng: Random generator for the samples.
        tag_height_m: The tag height: held fixed when ``anchor_height_m`` is None, else the
            starting value of its estimate.
        anchor_height_m: Known anchor height (fixes the gauge), or None to estimate it.
        heading_xy: (N, 2) unit walking directions of the pairs (NaN rows: unknown, the
            offset is not applied there), or None: with them, the refinement also
            estimates the tag's horizontal offset from the head in the body frame (a
            nuisance parameter that removes the bias of an off-centre pocket).
        fixed_scale: Hold ``w_r`` at this value (metric camera points: ``cam_q`` in
            metres, ``fixed_scale`` 1); hypotheses must then lie within
            ``FIXED_SCALE_TOLERANCE`` of it. None (default): ``w_r`` is the head width,
            estimated within ``config.head_width_bounds_m``.

    Returns:
        The fit.

    Raises:
        ValueError: Fewer pairs than needed, or no hypothesis reaches ``min_inliers``.
    """
    rng = np.random.default_rng() if rng is None else rng
    local_m = np.asarray(local_m, float).reshape(-1, 3)
    cam_q = np.asarray(cam_q, float).reshape(-1, 3)
    c0 = np.asarray(cam_centre_m, float).reshape(3)
    n = len(local_m)
    cfg = config
    if len(cam_q) != n:
        raise ValueError(f"{n} local points but {len(cam_q)} camera points")
    good = np.isfinite(local_m).all(1) & np.isfinite(cam_q).all(1)
    if good.sum() < max(cfg.min_inliers, cfg.sample_size + 1):
        raise ValueError(f"too few finite position pairs for the pose fit ({int(good.sum())}, "
                         f"need {max(cfg.min_inliers, cfg.sample_size + 1)})")
    gi = np.flatnonzero(good)
    L, Q = local_m[gi], cam_q[gi]
    H = None
    if heading_xy is not None:
        H = np.asarray(heading_xy, float).reshape(-1, 2)[gi]
        H = np.where(np.isfinite(H).all(1, keepdims=True), H, 0.0)
    ng = len(gi)
    thr = cfg.threshold_m + cfg.threshold_per_m * np.linalg.norm(L, axis=1)
    wr_bounds = cfg.head_width_bounds_m
    if fixed_scale is not None:
        wr_bounds = (fixed_scale / FIXED_SCALE_TOLERANCE, fixed_scale * FIXED_SCALE_TOLERANCE)

    # 1-2. closed-form hypotheses over the pitch grid, scored by inliers then MSAC
    s = min(cfg.sample_size, ng)
    best: tuple[int, float, np.ndarray] | None = None
    n_hyp = 0
    for pitch_deg in cfg.pitch_grid_deg:
        pitch = math.radians(pitch_deg)
        m = L @ _tilt(pitch).T
        idx = np.argsort(rng.random((cfg.iterations, ng)), axis=1)[:, :s]
        alpha, beta, c, ok = _hypotheses(m, Q, idx, wr_bounds, cfg.threshold_m)
        if not ok.any():
            continue
        alpha, beta, c = alpha[ok], beta[ok], c[ok]
        n_hyp += len(alpha)
        count, cost = _score(m, Q, alpha, beta, c, thr)
        k = int(np.lexsort((cost, -count))[0])
        cand = (int(count[k]), float(cost[k]),
                _initial_params(complex(alpha[k]), complex(beta[k]), float(c[k]), pitch, c0,
                                tag_height_m, anchor_height_m))
        if best is None or (cand[0], -cand[1]) > (best[0], -best[1]):
            best = cand
    if best is None or best[0] < cfg.min_inliers:
        got = 0 if best is None else best[0]
        raise ValueError(f"pose fit: no hypothesis explains {cfg.min_inliers} or more readings "
                         f"within the inlier threshold (best: {got} of {ng}); is the tag "
                         f"carrier the person tracked by the camera?")

    # 3. refinement on inliers
    params = best[2]
    free = np.ones(_NP, bool)
    free[7 if anchor_height_m is None else 2] = False
    if H is None:
        free[8:] = False
    if fixed_scale is not None:
        free[6] = False
        params[6] = fixed_scale
    lo = np.full(_NP, -np.inf)
    hi = np.full(_NP, np.inf)
    lo[6], hi[6] = wr_bounds
    lo[8:], hi[8:] = -cfg.max_tag_offset_m, cfg.max_tag_offset_m
    params[6] = float(np.clip(params[6], lo[6] * 1.0001, hi[6] * 0.9999))
    wz = np.array([1.0, 1.0, cfg.z_weight])

    def fun(x: np.ndarray, sel: np.ndarray) -> np.ndarray:
        p = params.copy()
        p[free] = x
        return (pose_residuals(p, L[sel], Q[sel], c0, None if H is None else H[sel])
                * wz).ravel()

    def dist(p: np.ndarray) -> np.ndarray:
        return np.linalg.norm(pose_residuals(p, L, Q, c0, H), axis=1)

    inl = dist(params) < thr
    rounds = 0
    for _ in range(cfg.max_refinements):
        if inl.sum() < cfg.min_inliers:
            break
        sol = least_squares(fun, params[free], args=(inl,), loss=cfg.loss,
                            f_scale=cfg.f_scale_m, bounds=(lo[free], hi[free]), x_scale="jac")
        rounds += 1
        params = params.copy()
        params[free] = sol.x
        new = dist(params) < thr
        if np.array_equal(new, inl):
            break
        inl = new
    d = dist(params)
    inl = d < thr
    if inl.sum() < cfg.min_inliers:
        raise ValueError(f"pose fit: only {int(inl.sum())} readings within the inlier threshold "
                         f"after refinement (need {cfg.min_inliers})")
    params[3:6] = (params[3:6] + np.pi) % (2 * np.pi) - np.pi
    anchor = AnchorPose(params[:3].copy(), rotation_zyx(*params[3:6]))
    inliers = np.zeros(n, bool)
    inliers[gi] = inl
    distance = np.full(n, np.nan)
    distance[gi] = d
    threshold = np.full(n, np.nan)
    threshold[gi] = thr
    return PoseFit(anchor=anchor, head_width_m=float(params[6]), tag_height_m=float(params[7]),
                   params=params, inliers=inliers, distance_m=distance, n_hypotheses=n_hyp,
                   n_refinements=rounds, threshold_m=threshold)


# --------------------------------------------------------------------- weighted refinement


@dataclass(frozen=True)
class WeightedFitConfig:
    """Settings of :func:`refine_pose_weighted`.

    Attributes:
        mahalanobis_threshold: Inlier threshold on the Mahalanobis distance of a pair's
            residual under its combined covariance (default 3.37, the 99 % quantile of a
            3-D Gaussian).
        sigma_floor: Smallest UWB standard deviations ``(range m, azimuth rad, elevation
            rad)`` the noise estimate may return (default 0.02 m, 0.5 deg, 0.5 deg).
        tag_height_sigma_m: Standard deviation of the tag's height about ``h_tag`` (gait,
            default 0.05 m).
        loss: Robust loss on the whitened residuals.
        f_scale: Its soft margin, in standard deviations (default 2.0).
        max_rounds: Most refit rounds on updated inliers (default 6).
    """

    mahalanobis_threshold: float = 3.37
    sigma_floor: tuple[float, float, float] = (0.02, math.radians(0.5), math.radians(0.5))
    tag_height_sigma_m: float = 0.05
    loss: str = "soft_l1"
    f_scale: float = 2.0
    max_rounds: int = 6


def _polar_jacobian_local(polar: np.ndarray) -> np.ndarray:
    """(N, 3, 3) d local / d (range, azimuth, elevation)."""
    r, az, el = polar[:, 0], polar[:, 1], polar[:, 2]
    ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
    J = np.zeros((len(r), 3, 3))
    J[:, 0, 0], J[:, 1, 0], J[:, 2, 0] = ce * ca, ce * sa, se
    J[:, 0, 1], J[:, 1, 1] = -r * ce * sa, r * ce * ca
    J[:, 0, 2], J[:, 1, 2], J[:, 2, 2] = -r * se * ca, -r * se * sa, r * ce
    return J


def estimate_uwb_sigma(params: np.ndarray, local_m: np.ndarray, cam_q: np.ndarray,
                       cam_centre_m: np.ndarray, heading_xy: np.ndarray | None,
                       cam_cov_q: np.ndarray, sel: np.ndarray,
                       floor: tuple[float, float, float]) -> np.ndarray:
    """Robust UWB noise ``(sd range, sd azimuth, sd elevation)`` from a fit's inliers.

    The camera point of every pair is moved into the anchor's polar coordinates and
    compared with the reading; each component's spread (1.4826 MAD) is reduced by the
    camera's own contribution (its covariance pushed through the polar Jacobian).

    Args:
        params: (10,) a fit's parameters.
        local_m, cam_q, cam_centre_m, heading_xy: As :func:`pose_residuals`.
        cam_cov_q: (N, 2, 2) covariance of the camera points' xy, unit head width.
        sel: (N,) bool, the pairs to use (inliers).
        floor: Smallest values returned.

    Returns:
        (3,) standard deviations (metres, radians, radians).
    """
    from optincam.geometry.anchor import local_to_polar

    p = np.asarray(params, float)
    R = rotation_zyx(p[3], p[4], p[5])
    res = pose_residuals(p, local_m, cam_q, cam_centre_m, heading_xy)
    uwb_w = local_m @ R.T + p[:3]
    cam_w = uwb_w - res
    cam_l = (cam_w - p[:3]) @ R
    pol_m = local_to_polar(local_m[sel])
    pol_c = local_to_polar(cam_l[sel])
    d = pol_m - pol_c
    d[:, 1:] = (d[:, 1:] + np.pi) % (2 * np.pi) - np.pi
    # camera covariance in polar: J^-1 R^T S R J^-T with J the polar Jacobian (local)
    S = np.zeros((int(sel.sum()), 3, 3))
    S[:, :2, :2] = p[6] ** 2 * cam_cov_q[sel]
    S_loc = np.einsum("ji,njk,kl->nil", R, S, R)
    Jinv = np.linalg.inv(_polar_jacobian_local(pol_c))
    cam_var = np.einsum("nij,njk,nlk->nil", Jinv, S_loc, Jinv)[:, [0, 1, 2], [0, 1, 2]]
    mad = 1.4826 * np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    var = mad**2 - np.median(cam_var, axis=0)
    return np.maximum(np.sqrt(np.maximum(var, 0.0)), np.asarray(floor, float))


def refine_pose_weighted(fit: PoseFit, local_m: np.ndarray, cam_q: np.ndarray,
                         cam_centre_m: np.ndarray, cam_cov_q: np.ndarray,
                         heading_xy: np.ndarray | None = None,
                         config: WeightedFitConfig = WeightedFitConfig(),
                         pose_config: PoseFitConfig = PoseFitConfig(),
                         fixed: tuple[int, ...] = (7,)
                         ) -> tuple[PoseFit, np.ndarray, np.ndarray]:
    """Refine a fit with residuals whitened by both sensors' covariances.

    A plain Euclidean fit treats the camera positions as exact regressors; their
    head-width depth noise then shrinks the fitted head width (the attenuation bias of
    errors in variables) and pulls the anchor along the viewing direction. Here every
    pair's residual is weighted by ``S_i = R M_i R^T + w_r^2 C_i``: ``M_i`` the UWB noise
    (:func:`estimate_uwb_sigma` on the inliers of ``fit``) through the polar Jacobian
    of the reading, ``C_i`` the camera point's covariance at unit head width (so the weight
    depends on ``w_r`` inside the optimisation, as in Deming regression), plus the tag
    height's spread in z. Inliers: Mahalanobis distance below the threshold; refit on them
    until they stop changing.

    Args:
        fit: The RANSAC fit (:func:`fit_pose_ransac`) on the same pairs.
        local_m: (N, 3) local tag positions.
        cam_q: (N, 3) unit-head-width camera points.
        cam_centre_m: (3,) camera centre.
        cam_cov_q: (N, 2, 2) covariances of the camera points' xy at unit head width.
        heading_xy: (N, 2) walking directions (as given to the fit), or None.
        config: Settings.
        pose_config: The fit's settings (head-width and offset bounds, minimum inliers).
        fixed: Indices of parameters held (7: tag height, or 2: anchor height; 6 too
            with metric camera points).

    Returns:
        ``(fit, mahalanobis (N,), uwb_sigma (3,))``; ``fit.inliers`` by Mahalanobis
        distance, ``fit.distance_m`` Euclidean. The input fit is returned unchanged (with
        its Mahalanobis distances) when the refinement leaves too few inliers.
    """
    from scipy.optimize import least_squares

    from optincam.geometry.anchor import local_to_polar

    L = np.asarray(local_m, float)
    Q = np.asarray(cam_q, float)
    c0 = np.asarray(cam_centre_m, float)
    Cq = np.asarray(cam_cov_q, float)
    H = heading_xy
    good = (np.isfinite(L).all(1) & np.isfinite(Q).all(1) & np.isfinite(Cq).all(axis=(1, 2))
            & np.isfinite(fit.distance_m))
    sigma = estimate_uwb_sigma(fit.params, L, Q, c0, H, np.where(good[:, None, None], Cq, 0),
                               fit.inliers & good, config.sigma_floor)
    Jl = _polar_jacobian_local(local_to_polar(np.where(good[:, None], L, 1.0)))
    M = np.einsum("nij,j,nkj->nik", Jl, sigma**2, Jl)  # UWB covariance, local frame
    Cq = np.where(good[:, None, None], Cq, np.eye(2))
    free = np.ones(_NP, bool)
    free[list(fixed)] = False
    if H is None:
        free[8:] = False
    lo = np.full(_NP, -np.inf)
    hi = np.full(_NP, np.inf)
    lo[6], hi[6] = pose_config.head_width_bounds_m
    lo[8:], hi[8:] = -pose_config.max_tag_offset_m, pose_config.max_tag_offset_m
    base = fit.params.copy()
    if 6 not in fixed:
        base[6] = float(np.clip(base[6], lo[6] * 1.0001, hi[6] * 0.9999))
    base[8:] = np.clip(base[8:], lo[8] * 0.9999, hi[8] * 0.9999)
    hz2 = config.tag_height_sigma_m**2

    def whitened(p: np.ndarray, sel: np.ndarray) -> np.ndarray:
        R = rotation_zyx(p[3], p[4], p[5])
        r = pose_residuals(p, L[sel], Q[sel], c0, None if H is None else H[sel])
        S = np.einsum("ij,njk,lk->nil", R, M[sel], R)
        S[:, :2, :2] += p[6] ** 2 * Cq[sel]
        S[:, 2, 2] += hz2
        Lc = np.linalg.cholesky(S)
        return np.linalg.solve(Lc, r[:, :, None])[:, :, 0]


    def fun(x: np.ndarray, sel: np.ndarray) -> np.ndarray:
        p = base.copy()
        p[free] = x
        return whitened(p, sel).ravel()

    def mahal(p: np.ndarray) -> np.ndarray:
        out = np.full(len(L), np.inf)
        out[good] = np.linalg.norm(whitened(p, good), axis=1)
        return out

    params = base.copy()
    inl = (mahal(params) < config.mahalanobis_threshold) & good
    rounds = 0
    for _ in range(config.max_rounds):
        if inl.sum() < pose_config.min_inliers:
            break
        sol = least_squares(fun, params[free], args=(inl,), loss=config.loss,
                            f_scale=config.f_scale, bounds=(lo[free], hi[free]),
                            x_scale="jac")
        rounds += 1
        params = params.copy()
        params[free] = sol.x
        new = (mahal(params) < config.mahalanobis_threshold) & good
        if np.array_equal(new, inl):
            break
        inl = new
    dm = mahal(params)
    inl = (dm < config.mahalanobis_threshold) & good
    if inl.sum() < pose_config.min_inliers:
        return fit, mahal(fit.params), sigma
    params[3:6] = (params[3:6] + np.pi) % (2 * np.pi) - np.pi
    d = np.full(len(L), np.nan)
    d[good] = np.linalg.norm(pose_residuals(params, L[good], Q[good], c0,
                                            None if H is None else H[good]), axis=1)
    out = PoseFit(anchor=AnchorPose(params[:3].copy(), rotation_zyx(*params[3:6])),
                  head_width_m=float(params[6]), tag_height_m=float(params[7]), params=params,
                  inliers=inl, distance_m=d, n_hypotheses=fit.n_hypotheses,
                  n_refinements=fit.n_refinements + rounds, threshold_m=fit.threshold_m)
    return out, dm, sigma
