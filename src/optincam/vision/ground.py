"""Ground-plane positions of tracked people, with covariances.

Two methods, per row, vectorised:

- ``head`` (the paper's): depth from the head box width, ``d = f_x * w_r / w_p``, then the
  point at camera-frame depth ``d`` along the ray through the head box centre
  (:meth:`CameraModel.pixel_at_depth`). That point is the head's 3-D position; its
  ``(x, y)`` is reported as the ground position (a person's head is above their feet).
  The paper's "z at tag height" gives that 3-D point the tag's height for comparison with
  tag trajectories, which leaves ``(x, y)`` unchanged. Heads whose point lies at an
  implausible height (below ``tag_height_m - head_below_tag_m`` or outside
  ``[head_z_min_m, head_z_max_m]``) are rejected (wrong depth) and the row falls back to
  the foot method.
- ``foot``: where no (plausible) head is available but the feet are in view (box bottom
  not at the image border, and the box not synthetic), the ray through the box's
  bottom-centre pixel intersected with the ground ``z = 0``, moved ``foot_to_centre_m``
  further along the horizontal viewing direction: a box's bottom is the nearest point of
  the person's footprint, not the body's vertical axis that the head and the tag are on.

Other rows get ``none`` (NaN position and covariance).

Uncertainty: ``head``: the real head width varies between people (relative sigma
``head_width_rel_sigma``) and the box width and centre carry pixel noise; the depth
variance ``d^2 (s_rel^2 + (s_px / w_p)^2)`` acts along the ray, the centre noise across
it, so the covariance is long in the viewing direction. ``foot``: pixel noise on the
bottom centre plus ``foot_height_frac_sigma`` of the box height vertically (box bottoms
jitter with the legs), through the Jacobian of ``pixel_to_plane`` (central differences).
A small isotropic ``floor_sigma_m`` is added to both.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.tables import Tracklets
from optincam.uwb.smoother import rts_backward


@dataclass(frozen=True)
class GroundConfig:
    """Ground-position options.

    Attributes:
        prefer: ``"head"`` (head method where a head box is paired, else foot) or
            ``"foot"`` (foot method where the feet are in view, else head).
        head_width_rel_sigma: Relative standard deviation of real head widths.
        head_pixel_sigma_px: Pixel noise of the head box centre and width.
        head_z_min_m: Lowest plausible head height.
        head_z_max_m: Highest plausible head height.
        head_below_tag_m: A head may be at most this far below the tag height (when a tag
            height is given).
        foot_pixel_sigma_px: Pixel noise of the bottom-centre point.
        foot_height_frac_sigma: Extra vertical sigma of the box bottom, in box heights.
        foot_to_centre_m: Horizontal distance from the box bottom's ground point to the
            body's axis, along the viewing direction (default 0.15 m). A box's lowest pixel
            is the footprint's nearest point; its distance from the axis is the
            footprint's support function, 0.154 m averaged over viewing directions for an
            ellipse with semi-axes 0.18 m (half the hip breadth, 0.36 m) and 0.125 m (half
            the chest depth, 0.25 m), the pooled means of the ANSUR II anthropometric
            survey (Gordon et al. 2014). Without it foot positions lie about that much
            too near the camera.
        border_margin_px: A box bottom within this many pixels of the image's bottom edge
            counts as clipped (feet not in view).
        require_sides_in_view: The foot method also needs both box sides off the left and
            right image borders.
        floor_sigma_m: Isotropic standard deviation added to every covariance.
        smooth_head_size: Smooth each track's log head width over time before the head
            method turns it into a depth (a constant-velocity Kalman filter on
            ``log w_p``, then a Rauch-Tung-Striebel backward pass; see
            :func:`smooth_log_head_width`). The per-frame box noise (a few percent of the
            width, i.e. of the depth) averages out; the person's own head-width
            deviation (``head_width_rel_sigma``) does not and stays in the covariance.
        head_width_noise_rel: Per-frame relative noise of a measured head width (the
            smoother's measurement noise, with ``head_pixel_sigma_px``).
        head_size_accel: Acceleration noise of ``log w_p`` (per s^2): how fast a walker's
            depth rate can change, relative to the depth.
        head_size_gate: Head widths whose innovation exceeds this many standard deviations
            are not used by the smoother (a wrongly paired head).
        smooth_lag_s: None: full smoothing over each track (offline); a number: fixed
            lag, each row smoothed with the rows up to this many seconds after it (0:
            the causal filter; online).
        per_track_head_width: Each track's own head width, where its frames show head and
            feet (:func:`track_head_widths`; default True): the calibrated ``w_r`` is one
            walker's, people's differ by about ``head_width_rel_sigma``, and a person
            10 % off is placed 10 % too near or far by every head row. The per-frame
            ratios of foot distance to unit-head distance are combined with ``w_r`` as a
            prior (Gaussian in the log, variances from the recording), using the rows up
            to ``smooth_lag_s`` after each row.
    """

    prefer: str = "head"
    head_width_rel_sigma: float = 0.10
    head_pixel_sigma_px: float = 1.0
    head_z_min_m: float = 0.3
    head_z_max_m: float = 2.6
    head_below_tag_m: float = 0.5
    foot_pixel_sigma_px: float = 1.5
    foot_height_frac_sigma: float = 0.03
    foot_to_centre_m: float = 0.15
    border_margin_px: float = 2.0
    require_sides_in_view: bool = False
    floor_sigma_m: float = 0.03
    smooth_head_size: bool = True
    head_width_noise_rel: float = 0.06
    head_size_accel: float = 0.3
    head_size_gate: float = 3.5
    smooth_lag_s: float | None = None
    per_track_head_width: bool = True

    def __post_init__(self) -> None:
        if self.prefer not in ("head", "foot"):
            raise ValueError(f"prefer must be 'head' or 'foot', got {self.prefer!r}")
        if not (self.head_width_noise_rel > 0 and self.head_size_accel > 0
                and self.head_size_gate > 0):
            raise ValueError("head_width_noise_rel, head_size_accel and head_size_gate must "
                             "be positive")
        if not (math.isfinite(self.foot_to_centre_m) and self.foot_to_centre_m >= 0):
            raise ValueError(f"foot_to_centre_m must be >= 0, got {self.foot_to_centre_m}")
        if self.smooth_lag_s is not None and not self.smooth_lag_s >= 0:
            raise ValueError("smooth_lag_s must be >= 0 or None")


def _jacobian_uv(fn: Any, uv: np.ndarray, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) derivatives of ``fn(uv)`` along u and along v (central differences)."""
    du = np.array([step, 0.0])
    dv = np.array([0.0, step])
    ju = (fn(uv + du) - fn(uv - du)) / (2 * step)
    jv = (fn(uv + dv) - fn(uv - dv)) / (2 * step)
    return ju, jv


def head_ground_positions(camera: CameraModel, head_xyxy: np.ndarray,
                          head_width_m: float | np.ndarray,
                          config: GroundConfig = GroundConfig(),
                          log_width: np.ndarray | None = None,
                          log_width_var: np.ndarray | None = None,
                          width_rel_sigma: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """3-D head points from head-box widths, and their ground-plane covariances.

    Args:
        camera: The camera.
        head_xyxy: (N, 4) head boxes (NaN rows give NaN).
        head_width_m: Real head width ``w_r``, or (N,) one per row.
        config: Noise parameters.
        log_width: (N,) smoothed ``log w_p`` to use instead of the boxes' own widths
            (NaN: the box's), with ``log_width_var`` its variance (replacing the pixel
            noise of the width).
        log_width_var: (N,) variance of ``log_width``.
        width_rel_sigma: (N,) relative standard deviation of each row's real head width
            (default ``config.head_width_rel_sigma`` for every row).

    Returns:
        ``(p_world, cov)``: (N, 3) head points and (N, 2, 2) covariance of their (x, y).
    """
    h = np.asarray(head_xyxy, float).reshape(-1, 4)
    uv = np.stack([(h[:, 0] + h[:, 2]) / 2, (h[:, 1] + h[:, 3]) / 2], 1)
    wp = h[:, 2] - h[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_var = (config.head_pixel_sigma_px / wp) ** 2
    if log_width is not None:
        lw = np.asarray(log_width, float)
        use = np.isfinite(lw) & (wp > 0)
        wp = np.where(use, np.exp(np.where(use, lw, 0.0)), wp)
        rel_var = np.where(use, np.asarray(log_width_var, float), rel_var)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(wp > 0, camera.fx * head_width_m / wp, np.nan)
    p = camera.pixel_at_depth(uv, d)
    c = camera.centre_world_m
    with np.errstate(divide="ignore", invalid="ignore"):
        a = (p - c) / d[:, None]  # dP/dd, exact: the point is linear in depth
        sw = config.head_width_rel_sigma if width_rel_sigma is None else width_rel_sigma
        var_d = d**2 * (np.square(sw) + rel_var)
    ju, jv = _jacobian_uv(lambda q: camera.pixel_at_depth(q, d), uv)
    s2 = config.head_pixel_sigma_px**2
    cov3 = (var_d[:, None, None] * a[:, :, None] * a[:, None, :]
            + s2 * (ju[:, :, None] * ju[:, None, :] + jv[:, :, None] * jv[:, None, :]))
    cov = cov3[:, :2, :2] + config.floor_sigma_m**2 * np.eye(2)
    return p, cov


def smooth_log_head_width(track_id: np.ndarray, t_s: np.ndarray, width_px: np.ndarray,
                          config: GroundConfig = GroundConfig()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per track, the smoothed log head width and its variance (see ``smooth_head_size``).

    Model per track: ``l = log w_p`` with constant velocity, white acceleration of standard
    deviation ``head_size_accel``; measurements with standard deviation
    ``hypot(head_width_noise_rel, head_pixel_sigma_px / w_p)``; the first measurement starts
    the filter with zero velocity of standard deviation ``2 head_size_accel`` (per s).
    Measurements beyond ``head_size_gate`` standard deviations of the prediction are
    skipped. Then the RTS backward pass (full, or over ``smooth_lag_s``).

    Args:
        track_id: (N,) track of each row.
        t_s: (N,) row times.
        width_px: (N,) head widths (NaN or <= 0: no measurement).
        config: Settings.

    Returns:
        ``(l, var)``: (N,) smoothed log widths and variances (NaN on rows without a head).
    """
    n = len(t_s)
    out = np.full(n, np.nan)
    var_out = np.full(n, np.nan)
    w = np.asarray(width_px, float)
    ok = np.isfinite(w) & (w > 0) & np.isfinite(t_s)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return out, var_out
    idx = idx[np.lexsort((t_s[idx], track_id[idx]))]
    tid, t = track_id[idx], np.asarray(t_s, float)[idx]
    z = np.log(w[idx])
    r = config.head_width_noise_rel**2 + (config.head_pixel_sigma_px / w[idx]) ** 2
    first = np.r_[True, tid[1:] != tid[:-1]]
    start = np.maximum.accumulate(np.where(first, np.arange(len(idx)), 0))
    rank = np.arange(len(idx)) - start
    m = len(idx)
    xf = np.zeros((m, 2))
    Pf = np.zeros((m, 2, 2))
    xp = np.zeros((m, 2))
    Pp = np.zeros((m, 2, 2))
    dt_next = np.zeros(m)
    qa = config.head_size_accel**2
    by_rank = np.argsort(rank, kind="stable")
    bounds = np.flatnonzero(np.r_[True, np.diff(rank[by_rank]) != 0, True])
    for a, b in zip(bounds[:-1], bounds[1:], strict=False):
        i = by_rank[a:b]
        if rank[i[0]] == 0:
            xp[i, 0], xp[i, 1] = z[i], 0.0
            Pp[i] = 0.0
            Pp[i, 0, 0] = 1e6
            Pp[i, 1, 1] = 4.0 * qa
        else:
            j = i - 1
            dt = t[i] - t[j]
            dt_next[j] = dt
            xp[i, 0] = xf[j, 0] + dt * xf[j, 1]
            xp[i, 1] = xf[j, 1]
            P = Pf[j]
            p00 = P[:, 0, 0] + 2 * dt * P[:, 0, 1] + dt * dt * P[:, 1, 1] + qa * dt**4 / 4
            p01 = P[:, 0, 1] + dt * P[:, 1, 1] + qa * dt**3 / 2
            p11 = P[:, 1, 1] + qa * dt * dt
            Pp[i, 0, 0], Pp[i, 0, 1], Pp[i, 1, 0], Pp[i, 1, 1] = p00, p01, p01, p11
        S = Pp[i, 0, 0] + r[i]
        y = z[i] - xp[i, 0]
        use = (y * y <= config.head_size_gate**2 * S) | (rank[i] == 0)
        k0 = np.where(use, Pp[i, 0, 0] / S, 0.0)
        k1 = np.where(use, Pp[i, 1, 0] / S, 0.0)
        xf[i, 0] = xp[i, 0] + k0 * y
        xf[i, 1] = xp[i, 1] + k1 * y
        Pf[i, 0, 0] = (1 - k0) * Pp[i, 0, 0]
        Pf[i, 0, 1] = Pf[i, 1, 0] = (1 - k0) * Pp[i, 0, 1]
        Pf[i, 1, 1] = Pp[i, 1, 1] - k1 * Pp[i, 0, 1]
    last = np.r_[first[1:], True]
    lag = math.inf if config.smooth_lag_s is None else float(config.smooth_lag_s)
    xs, Ps = xf.copy(), Pf.copy()
    if lag > 0:
        # gains C_k = Pf_k F^T Pp_{k+1}^-1 for rows with a successor
        C = np.zeros((m, 2, 2))
        xpn = np.zeros((m, 2))
        Ppn = np.zeros((m, 2, 2))
        k = np.flatnonzero(~last)
        if len(k):
            F = np.zeros((len(k), 2, 2))
            F[:, 0, 0] = F[:, 1, 1] = 1.0
            F[:, 0, 1] = dt_next[k]
            C[k] = Pf[k] @ np.swapaxes(F, 1, 2) @ np.linalg.inv(Pp[k + 1])
            xpn[k], Ppn[k] = xp[k + 1], Pp[k + 1]
        xs, Ps = rts_backward(t, np.cumsum(first) - 1, xf, Pf, C, xpn, Ppn, lag)
    out[idx] = xs[:, 0]
    var_out[idx] = np.maximum(Ps[:, 0, 0], 1e-8)
    return out, var_out


def foot_ground_positions(camera: CameraModel, xyxy: np.ndarray,
                          config: GroundConfig = GroundConfig()
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Ground points of people from the bottom centre of their boxes, and covariances.

    The ray through the bottom-centre pixel meets the ground at the footprint's nearest
    point; the body's axis is ``config.foot_to_centre_m`` further along the horizontal
    viewing direction (from the camera centre's ground point).

    Args:
        camera: The camera.
        xyxy: (N, 4) person boxes.
        config: Noise parameters.

    Returns:
        ``(xy, cov)``: (N, 2) ground points (NaN where the ray misses the ground) and
        (N, 2, 2) covariances.
    """
    b = np.asarray(xyxy, float).reshape(-1, 4)
    uv = np.stack([(b[:, 0] + b[:, 2]) / 2, b[:, 3]], 1)

    def plane(q: np.ndarray) -> np.ndarray:
        return camera.pixel_to_plane(q, 0.0)

    xy = plane(uv)[:, :2]
    away = xy - camera.centre_world_m[:2]
    with np.errstate(invalid="ignore", divide="ignore"):
        away = away / np.linalg.norm(away, axis=1, keepdims=True)
    xy = xy + config.foot_to_centre_m * np.nan_to_num(away)
    ju, jv = _jacobian_uv(plane, uv)
    ju, jv = ju[:, :2], jv[:, :2]
    var_u = np.full(len(b), config.foot_pixel_sigma_px**2)
    var_v = config.foot_pixel_sigma_px**2 + (config.foot_height_frac_sigma * (b[:, 3] - b[:, 1])
                                             ) ** 2
    cov = (var_u[:, None, None] * ju[:, :, None] * ju[:, None, :]
           + var_v[:, None, None] * jv[:, :, None] * jv[:, None, :]
           + config.floor_sigma_m**2 * np.eye(2))
    return xy, cov


def track_head_widths(track_id: np.ndarray, t_s: np.ndarray, foot_dist_m: np.ndarray,
                      unit_dist: np.ndarray, prior_m: float, config: GroundConfig
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Each row's head width from its track's frames with head and feet.

    A frame with both gives ``l = log(foot_dist / unit_dist)`` (the foot point's and the
    unit-width head point's horizontal distances from the camera, on one vertical). Per
    track, the log head width has the prior ``N(log prior_m, head_width_rel_sigma^2)``
    (people's spread about the calibrated width) and each frame's ``l`` is an observation
    with the per-frame variance ``s^2`` measured on the recording (the pooled robust
    variance of the frames' ``l`` about their track's median); frames more than
    ``log 1.5`` from the prior (an occluded foot, a wrong pairing) are left out. A row
    uses the track's frames up to ``config.smooth_lag_s`` after it (all of them when None).

    Args:
        track_id: (N,) track of each row (rows with a head box).
        t_s: (N,) row times.
        foot_dist_m: (N,) horizontal distance of the row's foot point (NaN: feet not in
            view).
        unit_dist: (N,) horizontal distance of its head point at unit head width.
        prior_m: The calibrated head width.
        config: ``head_width_rel_sigma`` and ``smooth_lag_s``.

    Returns:
        ``(width_m (N,), rel_sigma (N,))``: the posterior mean width and its relative
        standard deviation per row.
    """
    n = len(t_s)
    l0 = math.log(prior_m)
    sp2 = config.head_width_rel_sigma**2
    with np.errstate(divide="ignore", invalid="ignore"):
        obs = np.log(foot_dist_m / unit_dist)
    ok = np.isfinite(obs) & (np.abs(obs - l0) < math.log(1.5))
    width = np.full(n, prior_m)
    rel = np.full(n, config.head_width_rel_sigma)
    if ok.sum() < 3:
        return width, rel
    dev = []
    for k in np.unique(track_id[ok]):
        o = obs[ok & (track_id == k)]
        dev.append(o - np.median(o))
    dev_all = np.concatenate(dev)
    s2 = max(float((1.4826 * np.median(np.abs(dev_all))) ** 2), 1e-4)
    lag = math.inf if config.smooth_lag_s is None else float(config.smooth_lag_s)
    for k in np.unique(track_id):
        rows = np.flatnonzero(track_id == k)
        rows = rows[np.argsort(t_s[rows], kind="stable")]
        o = np.where(ok[rows], obs[rows], 0.0)
        cnt = np.cumsum(ok[rows])
        tot = np.cumsum(o)
        upto = np.searchsorted(t_s[rows], t_s[rows] + lag, side="right") - 1
        c, sm = cnt[upto], tot[upto]
        prec = 1.0 / sp2 + c / s2
        mean = (l0 / sp2 + sm / s2) / prec
        width[rows] = np.exp(mean)
        rel[rows] = np.sqrt(1.0 / prec)
    return width, rel


def feet_in_view(xyxy: np.ndarray, image_size: tuple[int, int],
                 config: GroundConfig = GroundConfig()) -> np.ndarray:
    """(N,) bool: the box bottom (and, if required, its sides) is off the image border."""
    b = np.asarray(xyxy, float).reshape(-1, 4)
    w, h = image_size
    m = config.border_margin_px
    ok = (b[:, 3] < h - m) & (b[:, 3] > b[:, 1]) & np.isfinite(b).all(1)
    if config.require_sides_in_view:
        ok &= (b[:, 0] > m) & (b[:, 2] < w - m)
    return ok


def ground_positions(tracklets: Tracklets, camera: Any, tag_height_m: float | None = None,
                     head_width_m: float | None = None,
                     config: GroundConfig = GroundConfig()) -> Tracklets:
    """Fill ``xy_world_m``, ``ground_method`` and ``ground_cov_m2`` of every row.

    Args:
        tracklets: Tracked people (with ``head_xyxy`` where heads were paired; an extra
            column ``synthetic`` marks boxes made from a head alone, never used for feet).
        camera: A :class:`CameraModel`, or a :class:`~optincam.io.calibration.Calibration`
            (whose ``tag_height_m`` and ``head_width_m`` are then the defaults).
        tag_height_m: Tag height, for the head-height plausibility check (None: no check
            against it).
        head_width_m: Real head width ``w_r`` (default: the calibration's, else 0.16 m).
        config: Options.

    Returns:
        A copy of ``tracklets`` with the ground fields filled, and the extra column
        ``ground_lag_s``: how long after a row's time its ground position is known (0:
        causal; inf: smoothed over the whole track, offline).
    """
    cam: CameraModel
    if isinstance(camera, CameraModel):
        cam = camera
    elif hasattr(camera, "camera") and isinstance(camera.camera, CameraModel):
        cam = camera.camera
        if tag_height_m is None:
            tag_height_m = float(camera.tag_height_m)
        if head_width_m is None:
            head_width_m = float(camera.head_width_m)
    else:
        raise TypeError(f"expected a CameraModel or Calibration, got {type(camera).__name__}")
    if head_width_m is None:
        head_width_m = 0.16
    n = len(tracklets)
    xy = np.full((n, 2), np.nan)
    cov = np.full((n, 2, 2), np.nan)
    method = np.full(n, "none", dtype=object)
    if n == 0:
        return dataclasses.replace(tracklets, xy_world_m=xy, ground_cov_m2=cov,
                                   ground_method=method)
    head_xy = np.full((n, 2), np.nan)
    head_cov = np.full((n, 2, 2), np.nan)
    foot_xy = np.full((n, 2), np.nan)
    foot_cov = np.full((n, 2, 2), np.nan)
    heads = tracklets.head_xyxy
    has_head = np.isfinite(heads).all(1) & (heads[:, 2] > heads[:, 0])
    synthetic = tracklets.extra.get("synthetic")
    foot_ok = feet_in_view(tracklets.xyxy, cam.image_size, config)
    if synthetic is not None:
        foot_ok &= ~(np.asarray(synthetic, float) > 0)
    if foot_ok.any():
        idx = np.flatnonzero(foot_ok)
        fxy, fcov = foot_ground_positions(cam, tracklets.xyxy[idx], config)
        good = np.isfinite(fxy).all(1)
        foot_ok[idx[~good]] = False
        foot_xy[idx] = fxy
        foot_cov[idx] = fcov
    head_ok = np.zeros(n, bool)
    if has_head.any():
        idx = np.flatnonzero(has_head)
        lw = lw_var = None
        if config.smooth_head_size:
            lw, lw_var = smooth_log_head_width(tracklets.track_id[idx], tracklets.t_s[idx],
                                               heads[idx, 2] - heads[idx, 0], config)
        w_rows: float | np.ndarray = head_width_m
        sw_rows = None
        if config.per_track_head_width and (foot_ok & has_head).any():
            unit, _ = head_ground_positions(cam, heads[idx], 1.0, config)
            w_rows, sw_rows = track_head_widths(
                tracklets.track_id[idx], tracklets.t_s[idx],
                np.linalg.norm(foot_xy[idx] - cam.centre_world_m[:2], axis=1),
                np.linalg.norm(unit[:, :2] - cam.centre_world_m[:2], axis=1),
                head_width_m, config)
        p, c = head_ground_positions(cam, heads[idx], w_rows, config, lw, lw_var, sw_rows)
        z_min = config.head_z_min_m
        if tag_height_m is not None:
            z_min = max(z_min, tag_height_m - config.head_below_tag_m)
        good = np.isfinite(p).all(1) & (p[:, 2] >= z_min) & (p[:, 2] <= config.head_z_max_m)
        head_ok[idx[good]] = True
        head_xy[idx] = p[:, :2]
        head_cov[idx] = c
    lag = 0.0
    if config.smooth_head_size:
        lag = math.inf if config.smooth_lag_s is None else float(config.smooth_lag_s)
    if config.prefer == "head":
        use_head, use_foot = head_ok, foot_ok & ~head_ok
    else:
        use_foot, use_head = foot_ok, head_ok & ~foot_ok
    if use_head.any():
        xy[use_head], cov[use_head] = head_xy[use_head], head_cov[use_head]
        method[use_head] = "head"
    if use_foot.any():
        xy[use_foot], cov[use_foot] = foot_xy[use_foot], foot_cov[use_foot]
        method[use_foot] = "foot"
    extra = dict(tracklets.extra)
    extra["ground_lag_s"] = np.full(n, lag)
    return dataclasses.replace(tracklets, xy_world_m=xy, ground_cov_m2=cov,
                               ground_method=method, extra=extra)
