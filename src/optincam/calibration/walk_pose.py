"""Step 1 of the calibration: the anchor pose, tag height, head width and clock offset from
the walk's position pairs, and whether the walk can fix them.

:func:`fit_walk_pose` runs RANSAC (:func:`~optincam.calibration.pose.fit_pose_ransac`) per
coarse clock offset, refines the best offset (:func:`fine_clock_offset`), refits with the
tag's offset from the body axis and with both sensors' covariances
(:func:`~optincam.calibration.pose.refine_pose_weighted`), and refuses walks whose fit
leaves the pose undetermined (:func:`pose_uncertainty`, :func:`walk_tilt_sd`). See
:mod:`optincam.calibration.calibrate` for the whole procedure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from optincam.calibration.camera_track import (
    HeadTrack,
    SmoothedTrack,
    camera_noise,
    interpolate_rows,
    smooth_track,
    unit_covariances,
    walking_headings,
)
from optincam.calibration.pose import (
    PoseFit,
    PoseFitConfig,
    estimate_uwb_sigma,
    fit_pose_ransac,
    pose_residuals,
    refine_pose_weighted,
)
from optincam.geometry.anchor import polar_to_local
from optincam.geometry.camera import CameraModel
from optincam.io.errors import InputFileError
from optincam.io.recording import Recording

if TYPE_CHECKING:
    from optincam.calibration.calibrate import CalibrationConfig

__all__ = ["PoseStep", "fine_clock_offset", "fit_walk_pose", "pose_uncertainty",
           "walk_tilt_sd"]


def _bad(recording: Recording, problem: str) -> InputFileError:
    return InputFileError(recording.folder, f"calibration recording: {problem}")


@dataclass(frozen=True)
class PoseStep:
    """Step 1's result: the fit, the clock offset, the readings it used (rows of the
    recording), the coarse scores, the weighted refinement's distances and noise, each
    reading's range excess, the fit's standard deviations, the outliers' noise."""

    fit: PoseFit
    offset: float
    rows: np.ndarray
    scores: list[tuple[float, int, float]]
    mahalanobis: np.ndarray | None
    uwb_sigma: np.ndarray | None
    range_excess_m: np.ndarray | None = None
    param_sd: np.ndarray | None = None
    nlos_sigma: np.ndarray | None = None


def fit_walk_pose(recording: Recording, cfg: CalibrationConfig, cam: CameraModel,
              full: np.ndarray, heads: HeadTrack, q_raw: np.ndarray, smooth: SmoothedTrack,
              rng: np.random.Generator, metric: bool = False) -> PoseStep:
    """Step 1: RANSAC per coarse clock offset, the fine offset, then the tag-offset and
    weighted refinements; degenerate walks are errors."""
    uwb = recording.uwb
    q_ok = np.isfinite(smooth.values).all(1)
    t_rows, q_rows = heads.t_s[q_ok], smooth.values[q_ok]
    fi = np.flatnonzero(full)
    local = polar_to_local(np.stack([uwb.range_m[fi], uwb.azimuth_rad[fi],
                                     uwb.elevation_rad[fi]], -1))
    centre = cam.centre_world_m
    gauge = {"tag_height_m": cfg.tag_height_m, "anchor_height_m": cfg.anchor_height_m,
             "fixed_scale": 1.0 if metric else None}
    best: tuple[tuple[int, float], float, PoseFit, np.ndarray] | None = None
    scores: list[tuple[float, int, float]] = []
    errors: list[str] = []

    def ransac_at(off: float) -> tuple[PoseFit, np.ndarray] | str:
        q, ok = interpolate_rows(t_rows, q_rows, uwb.t_s[fi] + off, cfg.max_interp_gap_s)
        if ok.sum() < cfg.min_readings:
            return f"offset {off:+.2f} s: {int(ok.sum())} readings within the camera track"
        try:
            return fit_pose_ransac(local[ok], q[ok], centre, cfg.pose, rng, **gauge), ok
        except ValueError as e:
            return f"offset {off:+.2f} s: {e}"

    for off in cfg.clock_offset_grid_s:
        got = ransac_at(off)
        if isinstance(got, str):
            errors.append(got)
            scores.append((off, 0, math.nan))
            continue
        fit, ok = got
        mean_d = float(np.mean(fit.distance_m[fit.inliers]))
        scores.append((off, fit.n_inliers, mean_d))
        key = (fit.n_inliers, -mean_d)
        if best is None or key > best[0]:
            best = (key, off, fit, ok)
    if best is None:
        mid = errors[len(errors) // 2] if errors else ""
        raise _bad(recording, f"no consistent fit of UWB and camera positions at any clock "
                              f"offset from {cfg.clock_offset_grid_s[0]:+.1f} to "
                              f"{cfg.clock_offset_grid_s[-1]:+.1f} s (e.g. {mid})")
    _, offset, fit, ok = best
    if cfg.fine_clock_offset and len(cfg.clock_offset_grid_s) > 1:
        fine = fine_clock_offset(cfg, fit, ok, offset, local, uwb.t_s[fi], t_rows, q_rows,
                                 centre)
        if fine != offset:
            # the fine optimum was found on the coarse fit's inliers; it is taken when its
            # own RANSAC fit explains about as many readings (90 %), not where the readings
            # as a whole disagree with it
            got = ransac_at(fine)
            if not isinstance(got, str) and got[0].n_inliers >= 0.9 * fit.n_inliers:
                offset, (fit, ok) = fine, got
    if fit.n_inliers < cfg.min_inlier_fraction * ok.sum():
        raise _bad(recording, f"no consistent fit of UWB and camera positions: only "
                              f"{fit.n_inliers} of {int(ok.sum())} readings agree with the "
                              f"camera track (is the tag carrier the person in view?)")
    rows, local_used = fi[ok], local[ok]
    t_read = uwb.t_s[rows] + offset
    q, _ = interpolate_rows(t_rows, q_rows, t_read, cfg.max_interp_gap_s)

    heading = None
    if cfg.estimate_tag_offset:
        # walking directions from a wider smoothing of the camera points (speeds at the
        # fitted scale); the refit adds the tag's offset from the body axis in the body frame
        wide = smooth_track(heads.t_s, q_raw, cfg.heading_half_window_s)
        head_dir = walking_headings(fit.head_width_m * wide.slope[:, :2],
                                    cfg.heading_min_speed_mps)
        hd, ok_h = interpolate_rows(heads.t_s, head_dir, t_read, cfg.max_interp_gap_s)
        norm = np.maximum(np.linalg.norm(hd, axis=1, keepdims=True), 1e-9)
        hd = np.where(ok_h[:, None], hd / norm, 0.0)
        try:
            fit = fit_pose_ransac(local_used, q, centre, cfg.pose, rng, heading_xy=hd, **gauge)
            heading = hd
        except ValueError:
            pass  # keep the first pass
    free = np.ones(len(fit.params), bool)
    free[[7 if cfg.anchor_height_m is None else 2]] = False
    if metric:
        free[6] = False
    if heading is None:
        free[8:] = False
    sd = pose_uncertainty(fit, local_used, q, centre, heading, free)
    _check_walk_geometry(recording, sd, fit.n_inliers, cfg,
                         walk_tilt_sd(fit, local_used, q, centre))
    mahal = sigma = nlos_sigma = None
    if cfg.weighted_refinement:
        s_rel, s_across = camera_noise(smooth)
        cov_rows = unit_covariances(q_rows, smooth.leverage[q_ok], s_rel, s_across)
        cq, _ = interpolate_rows(t_rows, cov_rows, t_read, cfg.max_interp_gap_s)
        fixed = (7,) if cfg.anchor_height_m is None else (2,)
        if metric:
            fixed = (*fixed, 6)
        fit, mahal, sigma = refine_pose_weighted(fit, local_used, q, centre, cq, heading,
                                                 cfg.weighted, cfg.pose, fixed)
        out = ~fit.inliers & np.isfinite(cq).all(axis=(1, 2)) & np.isfinite(q).all(1)
        if out.sum() >= cfg.min_nlos_class_size:
            nlos_sigma = estimate_uwb_sigma(fit.params, local_used, q, centre, heading,
                                            np.where(np.isfinite(cq), cq, 0.0), out,
                                            cfg.weighted.sigma_floor)
    # each reading's range beyond the anchor's distance to the camera's point (the tag's
    # height): what NLoS adds to a range (step 2's range bias)
    res = pose_residuals(fit.params, local_used, q, centre, heading)
    cam_w = fit.anchor.local_to_world(local_used) - res
    excess = np.linalg.norm(local_used, axis=1) - np.linalg.norm(
        cam_w - fit.anchor.position_m, axis=1)
    return PoseStep(fit=fit, offset=offset, rows=rows, scores=scores, mahalanobis=mahal,
                     uwb_sigma=sigma, range_excess_m=excess, param_sd=sd,
                     nlos_sigma=nlos_sigma)


def fine_clock_offset(cfg: CalibrationConfig, fit: PoseFit, fit_rows: np.ndarray,
                      coarse: float, local: np.ndarray, t_uwb: np.ndarray,
                      t_rows: np.ndarray, q_rows: np.ndarray, centre: np.ndarray) -> float:
    """The clock offset within one coarse step of ``coarse`` that minimises the robust
    refinement cost (the fit's loss on the readings it called inliers, re-fitted at each
    offset), on a grid of ``fine_clock_step_s`` with a parabola through the minimum.

    Only readings inside the camera track at every offset of the window count, so that
    every offset is scored on the same readings."""
    grid = np.asarray(cfg.clock_offset_grid_s)
    step = float(np.min(np.diff(grid))) if len(grid) > 1 else 0.0
    if step <= cfg.fine_clock_step_s:
        return coarse
    k = int(math.ceil(step / cfg.fine_clock_step_s))
    offs = coarse + cfg.fine_clock_step_s * np.arange(-k, k + 1)
    q_at, ok_all = [], np.ones(len(t_uwb), bool)
    for off in offs:
        q, ok = interpolate_rows(t_rows, q_rows, t_uwb + off, cfg.max_interp_gap_s)
        q_at.append(q)
        ok_all &= ok
    # the coarse fit's inliers, as rows of `local` (``fit_rows``: the rows it was fitted on)
    inl = np.zeros(len(t_uwb), bool)
    inl[np.flatnonzero(fit_rows)[fit.inliers]] = True
    sel = inl & ok_all
    if sel.sum() < cfg.min_readings:
        return coarse
    free = np.ones(len(fit.params), bool)
    free[[6, 7, 8, 9]] = False  # scale and tag height as the coarse fit; no tag offsets
    cost = np.array([_pose_cost(fit.params, free, local[sel], q[sel], centre, cfg.pose)
                     for q in q_at])
    i = int(np.argmin(cost))
    if 0 < i < len(offs) - 1:
        c0, c1, c2 = cost[i - 1], cost[i], cost[i + 1]
        den = c0 - 2 * c1 + c2
        shift = 0.5 * (c0 - c2) / den if den > 0 else 0.0
        return float(offs[i] + np.clip(shift, -1, 1) * cfg.fine_clock_step_s)
    return float(offs[i])


def _pose_cost(params: np.ndarray, free: np.ndarray, local: np.ndarray, q: np.ndarray,
               centre: np.ndarray, pcfg: PoseFitConfig) -> float:
    """The pose refinement's robust cost after re-fitting the free parameters."""
    from scipy.optimize import least_squares


    def fun(x: np.ndarray) -> np.ndarray:
        p = params.copy()
        p[free] = x
        return pose_residuals(p, local, q, centre).ravel()

    sol = least_squares(fun, params[free], loss=pcfg.loss, f_scale=pcfg.f_scale_m,
                        x_scale="jac")
    return float(sol.cost)


def pose_uncertainty(fit: PoseFit, local: np.ndarray, q: np.ndarray, centre: np.ndarray,
                     heading: np.ndarray | None, free: np.ndarray) -> np.ndarray:
    """Standard deviations of the fitted parameters from the inliers' residuals.

    The Gauss-Newton covariance ``s^2 (J^T J)^-1`` of the Euclidean residuals
    (:func:`~optincam.calibration.pose.pose_residuals`) at the fit, ``J`` by central
    differences, ``s^2`` the residuals' mean square over their degrees of freedom. A walk
    that leaves a direction of the pose undetermined (standing still, a line, too few
    readings) shows it as a large standard deviation there.

    Returns:
        (10,) standard deviations in :data:`~optincam.calibration.pose.PARAM_NAMES` order
        (radians for the angles; NaN for held parameters, inf where undetermined).
    """
    inl = fit.inliers & np.isfinite(q).all(1) & np.isfinite(local).all(1)
    out = np.full(len(fit.params), np.nan)
    k = int(free.sum())
    if inl.sum() * 3 <= k:
        out[free] = np.inf
        return out
    L, Q = local[inl], q[inl]
    H = None if heading is None else heading[inl]
    r0 = pose_residuals(fit.params, L, Q, centre, H).ravel()
    J = np.zeros((r0.size, k))
    for j, i in enumerate(np.flatnonzero(free)):
        h = 1e-5 * max(1.0, abs(float(fit.params[i])))
        pp, pm = fit.params.copy(), fit.params.copy()
        pp[i] += h
        pm[i] -= h
        J[:, j] = (pose_residuals(pp, L, Q, centre, H).ravel()
                   - pose_residuals(pm, L, Q, centre, H).ravel()) / (2 * h)
    s2 = float(r0 @ r0) / max(r0.size - k, 1)
    try:
        cov = s2 * np.linalg.inv(J.T @ J)
        out[free] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        out[free] = np.inf
    return out


def walk_tilt_sd(fit: PoseFit, local: np.ndarray, q: np.ndarray, centre: np.ndarray
                 ) -> float:
    """Standard deviation of the anchor's tilt about the walk's major axis, radians.

    A tilt about that axis displaces the readings vertically by their distance across it,
    so with ``n`` inliers whose median vertical residual is ``e`` and camera points spread
    ``s`` across the axis, the tilt is known to about ``e / (s sqrt(n))``. The spread is
    the camera points' (the walk's geometry), not the readings': a line walked with noisy
    readings is still a line, which :func:`pose_uncertainty` (Gauss-Newton on the noisy
    readings) would take for a spread."""
    inl = fit.inliers & np.isfinite(q).all(1)
    if inl.sum() < 3:
        return math.inf
    pts = centre[:2] + fit.head_width_m * q[inl, :2]
    e_v = float(np.median(np.abs(pose_residuals(fit.params, local[inl], q[inl], centre)[:, 2])))
    minor = math.sqrt(max(float(np.linalg.eigvalsh(np.cov(pts.T))[0]), 1e-12))
    return e_v / (minor * math.sqrt(int(inl.sum())))


def _check_walk_geometry(recording: Recording, sd: np.ndarray, n: int,
                         cfg: CalibrationConfig, tilt_sd: float = 0.0) -> None:
    """Errors for walks that cannot fix the pose: the anchor's horizontal position or yaw
    (standing still, too short, too few readings) or its tilt (a line) more uncertain than
    the configured limits, by :func:`pose_uncertainty` and :func:`walk_tilt_sd`."""
    yaw, pitch, roll = np.degrees(sd[3:6])
    pos = float(np.hypot(sd[0], sd[1]))
    if not pos <= cfg.max_position_sd_m:
        raise _bad(recording, f"degenerate walk: its {n} agreeing readings fix the anchor's "
                              f"position to about {pos:.2f} m (limit "
                              f"{cfg.max_position_sd_m:g} m): the walker stood still or "
                              f"walked too briefly; walk around the area for longer")
    if not yaw <= cfg.max_rotation_sd_deg:
        raise _bad(recording, f"degenerate walk: its {n} agreeing readings fix the anchor's "
                              f"rotation to about {yaw:.0f} degrees (limit "
                              f"{cfg.max_rotation_sd_deg:g}): the walker stood still or "
                              f"walked too briefly; walk around the area for longer")
    tilt = max(float(pitch), float(roll), math.degrees(tilt_sd))
    if not tilt <= cfg.max_tilt_sd_deg:
        raise _bad(recording, f"degenerate walk: its {n} agreeing readings fix the anchor's "
                              f"tilt to about {tilt:.0f} degrees only (limit "
                              f"{cfg.max_tilt_sd_deg:g}): the walker went along a line or "
                              f"over too small an area; walk a loop or a zig-zag")
