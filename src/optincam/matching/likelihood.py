"""How likely a tag's positions are if a given person track carries it.

The residual between a tag's ground position and its carrier's camera ground position is
modelled, per moment, as Gaussian with covariance

    S = tag_cov_scale P_tag(t) + P_cam(t) + (white_sd_m^2 + offset_sd_m^2) I

(the tag state's covariance as the walk showed it to be, the ground position's own, the
part that changes from frame to frame, and the part that persists), with probability
``outlier_share`` an outlier (NLoS beyond the filter's model, a detector's bad box) of
``outlier_sd_m`` more spread: a heavy tail, so one bad moment cannot sink a true pair.

Residuals are correlated in time: a real tag keeps a ~0.3 m offset from its carrier for
seconds, and the smoothed tag states themselves carry a filter's memory. The moments are
therefore not independent evidence: each frame's log-likelihood is weighed by
``min(1, dt / correlation_s)`` (a composite likelihood with the effective sample size of
a process of that correlation time), so a steady offset held for ten seconds counts as
``10 / correlation_s`` pieces of evidence, not one per frame.

Co-motion is evidence too: the tag's velocity (a difference of its positions over 1 s)
against the track's (the same difference of its ground positions), Gaussian with the
variances those differences inherit from the positions' covariances
(:func:`velocity_variance`) plus ``velocity_sd_mps^2``, and the same outlier share (an
outlier's velocity residual is as wide as a walking speed, ``OUTLIER_VELOCITY_SD_MPS``).

The state "in no track" has, per frame, the log density of the tag's position and
velocity if its carrier is somewhere untracked among the people: the position uniform
over the ground area the recording's people are seen to use (:func:`people_area_m2`),
the velocity one of a person's (zero-mean, the spread of the recording's own track
velocities, :func:`walking_variance`), both causal (from the rows up to each frame) and
weighed the same way. All values are log densities (1/m^2 and 1/(m/s)^2), comparable
across states.
"""

from __future__ import annotations

import math

import numpy as np

from optincam.io.calibration import ErrorModel
from optincam.matching.costs import interpolate_states

__all__ = ["ErrorModel", "axis_variance", "evidence_weights", "none_velocity_loglik",
           "people_area_m2", "residual_loglik", "tag_states_at", "velocity_loglik",
           "velocity_variance", "walking_variance"]

_LOG_2PI = math.log(2.0 * math.pi)
#: Per-axis sd of an outlier's velocity residual: a walking speed (1.4 m/s, see
#: ``CarrierModelConfig.walk_speed_mps``): an outlier's velocity says nothing.
OUTLIER_VELOCITY_SD_MPS = 1.4
#: Least per-axis variance of people's velocities ((m/s)^2): a crowd that barely moves
#: still sways and shuffles by ~0.3 m/s.
MIN_WALK_VAR = 0.3 ** 2


def tag_states_at(t_tag: np.ndarray, xy_tag: np.ndarray, cov_tag: np.ndarray,
                  t_query: np.ndarray, max_gap_s: float, causal: bool
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One tag's ground state at query times.

    Offline (``causal`` False) the two outputs around each query are interpolated
    linearly (:func:`~optincam.matching.costs.interpolate_states`: none where they lie
    more than ``max_gap_s`` apart); causally the newest
    output at or before the query is held, for at most ``max_gap_s``, its covariance
    grown by nothing (the offsets' filter sees the age through the row's dt).

    Args:
        t_tag: (n,) sorted output times. xy_tag: (n, 2). cov_tag: (n, 2, 2).
        t_query: (m,) query times.

    Returns:
        ``(xy, cov)``: (m, 2) and (m, 2, 2), NaN where there is no state.
    """
    m, n = len(t_query), len(t_tag)
    xy = np.full((m, 2), np.nan)
    cov = np.full((m, 2, 2), np.nan)
    if n == 0 or m == 0:
        return xy, cov
    if not causal:
        xy_i, cov_i, ok = interpolate_states(t_tag, xy_tag, cov_tag, t_query, max_gap_s)
        xy[ok], cov[ok] = xy_i[ok], cov_i[ok]
        return xy, cov
    lo = np.searchsorted(t_tag, t_query, side="right") - 1  # the newest output at or before
    ok = (lo >= 0) & (t_query - t_tag[np.maximum(lo, 0)] <= max_gap_s)
    xy[ok], cov[ok] = xy_tag[lo[ok]], cov_tag[lo[ok]]
    return xy, cov


def axis_variance(cov: np.ndarray) -> np.ndarray:
    """(...,) mean per-axis variance of (..., 2, 2) covariances."""
    return 0.5 * (cov[..., 0, 0] + cov[..., 1, 1])


def _inv2(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse and determinant of (..., 2, 2) symmetric matrices."""
    a, b, c = S[..., 0, 0], 0.5 * (S[..., 0, 1] + S[..., 1, 0]), S[..., 1, 1]
    det = a * c - b * b
    inv = np.stack([np.stack([c, -b], -1), np.stack([-b, a], -1)], -2) / det[..., None, None]
    return inv, det


def _gauss_loglik(v: np.ndarray, S: np.ndarray) -> np.ndarray:
    """log N(v; 0, S) for (..., 2) residuals and (..., 2, 2) covariances."""
    inv, det = _inv2(S)
    q = np.einsum("...i,...ij,...j->...", v, inv, v)
    return -0.5 * q - 0.5 * np.log(det) - _LOG_2PI


def residual_loglik(d: np.ndarray, cov_tag: np.ndarray, cov_cam: np.ndarray,
                    model: ErrorModel) -> tuple[np.ndarray, np.ndarray]:
    """Per-moment log density of residuals under the model (before weighing), and the
    probability that each moment is not an outlier.

    Args:
        d: (..., 2) residuals tag - track, m. NaN: no residual.
        cov_tag: (..., 2, 2) the tag state's covariance (scaled by ``tag_cov_scale``).
        cov_cam: (..., 2, 2) the ground position's covariance.
        model: The error model.

    Returns:
        ``(ll, inlier)``: (...) log densities, 1/m^2, NaN where ``d`` or ``cov`` is not
        finite; (...) inlier probabilities, the prior ``1 - outlier_share`` there.
    """
    S = model.tag_cov_scale * cov_tag + cov_cam + np.eye(2) * (model.white_sd_m ** 2
                                                               + model.offset_sd_m ** 2)
    with np.errstate(invalid="ignore"):
        pd = (S[..., 0, 0] > 0) & (S[..., 0, 0] * S[..., 1, 1] - S[..., 0, 1] * S[..., 1, 0]
                                   > 0)  # a covariance that is not positive definite: none
    ok = np.isfinite(d).all(-1) & np.isfinite(S).all(axis=(-1, -2)) & pd
    v = np.where(ok[..., None], d, 0.0)
    S = np.where(ok[..., None, None], S, np.eye(2))
    l_in = _gauss_loglik(v, S)
    e = model.outlier_share
    ll, inlier = l_in, np.ones(l_in.shape)
    if e > 0:
        a = math.log1p(-e) + l_in
        ll = np.logaddexp(a, math.log(e) + _gauss_loglik(v, S + np.eye(2)
                                                         * model.outlier_sd_m ** 2))
        inlier = np.exp(a - ll)
    return np.where(ok, ll, np.nan), np.where(ok, inlier, 1.0 - e)


def velocity_variance(var_tag_m2: np.ndarray, var_cam_m2: np.ndarray, model: ErrorModel,
                      half_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis variances of the tag's and of a track's velocity errors ((m/s)^2), each a
    difference of positions ``2 half_s`` apart: the tag's position errors (per-axis
    variance ``var_tag_m2``) decorrelate over ``model.correlation_s``, so the difference
    has ``2 var (1 - exp(-2 half_s / correlation_s)) / (2 half_s)^2``; a ground
    position's (``var_cam_m2``) are white, ``2 var / (2 half_s)^2``. The tag's includes
    ``velocity_sd_mps^2``, the part the walk showed beyond these.

    Returns:
        ``(var_tag_v, var_cam_v)``, shaped as the inputs.
    """
    w = 2.0 * half_s
    k_tag = 2.0 * (1.0 - math.exp(-w / model.correlation_s)) / w ** 2
    return (model.velocity_sd_mps ** 2 + k_tag * model.tag_cov_scale * np.asarray(var_tag_m2),
            2.0 * np.asarray(var_cam_m2) / w ** 2)


def velocity_loglik(dv: np.ndarray, var: np.ndarray, model: ErrorModel) -> np.ndarray:
    """Per-moment log density of (..., 2) velocity residuals with per-axis variance
    ``var`` (...), heavy-tailed as the positions' (NaN residual: NaN)."""
    ok = np.isfinite(dv).all(-1) & np.isfinite(var)
    v = np.where(ok[..., None], dv, 0.0)
    var = np.where(ok, var, 1.0)
    q = (v ** 2).sum(-1)
    l_in = -0.5 * q / var - np.log(var) - _LOG_2PI
    e = model.outlier_share
    if e > 0:
        vo = var + OUTLIER_VELOCITY_SD_MPS ** 2
        l_in = np.logaddexp(math.log1p(-e) + l_in,
                            math.log(e) - 0.5 * q / vo - np.log(vo) - _LOG_2PI)
    return np.where(ok, l_in, np.nan)


def walking_variance(t_rows: np.ndarray, v_rows: np.ndarray, t_frames: np.ndarray,
                     causal: bool) -> np.ndarray:
    """(F,) per-axis variance of people's velocities, from the tracks' own velocities
    (offline all of them; causally those up to each frame), at least ``MIN_WALK_VAR``."""
    ok = np.isfinite(v_rows).all(1)
    t, v2 = t_rows[ok], (v_rows[ok] ** 2).mean(1)
    F = len(t_frames)
    if len(t) == 0:
        return np.full(F, MIN_WALK_VAR)
    if not causal:
        return np.full(F, max(float(v2.mean()), MIN_WALK_VAR))
    order = np.argsort(t, kind="stable")
    t, v2 = t[order], v2[order]
    cum = np.cumsum(v2) / np.arange(1, len(v2) + 1)
    k = np.searchsorted(t, t_frames, side="right") - 1
    return np.maximum(np.where(k >= 0, cum[np.maximum(k, 0)], MIN_WALK_VAR), MIN_WALK_VAR)


def none_velocity_loglik(v_tag: np.ndarray, walk_var: np.ndarray, var_tag_v: np.ndarray
                         ) -> np.ndarray:
    """Log density of the tag's (..., 2) velocity if its carrier is untracked: a person's
    velocity (``walk_var`` per axis) plus the tag velocity's error (``var_tag_v``, from
    :func:`velocity_variance`; NaN velocity -> NaN)."""
    var = walk_var + var_tag_v
    q = (v_tag ** 2).sum(-1)
    return -0.5 * q / var - np.log(var) - _LOG_2PI


def evidence_weights(t_frames: np.ndarray, correlation_s: float) -> np.ndarray:
    """(F,) each frame's weight ``min(1, dt / correlation_s)``, dt to the frame before
    (the first frame: 0, no spacing known yet; causal)."""
    if len(t_frames) == 0:
        return np.zeros(0)
    return np.minimum(1.0, np.r_[0.0, np.diff(t_frames)] / correlation_s)


def people_area_m2(t_rows: np.ndarray, xy_rows: np.ndarray, t_frames: np.ndarray,
                   causal: bool, min_area_m2: float = 4.0) -> np.ndarray:
    """(F,) the ground area the people use, per frame: the bounding box of the tracklets'
    ground positions (offline all of them; causally those up to the frame), at least
    ``min_area_m2`` (4 m^2: two people abreast in a 2 m corridor)."""
    ok = np.isfinite(xy_rows).all(1)
    t, xy = t_rows[ok], xy_rows[ok]
    F = len(t_frames)
    if len(t) == 0:
        return np.full(F, min_area_m2)
    if not causal:
        ext = xy.max(0) - xy.min(0)
        return np.full(F, max(float(ext[0] * ext[1]), min_area_m2))
    order = np.argsort(t, kind="stable")
    t, xy = t[order], xy[order]
    lo = np.minimum.accumulate(xy, axis=0)
    hi = np.maximum.accumulate(xy, axis=0)
    k = np.searchsorted(t, t_frames, side="right") - 1
    kc = np.maximum(k, 0)
    ext = np.where(k[:, None] >= 0, hi[kc] - lo[kc], 0.0)
    return np.maximum(ext[:, 0] * ext[:, 1], min_area_m2)
