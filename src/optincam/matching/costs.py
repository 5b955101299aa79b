"""Tag-tracklet costs: time-averaged Mahalanobis distances (paper Sec. III-C, Eq. 6).

A *moment* is one row of a tracklet (one frame; with ``moment_period_s``, one frame of
the moment grid below) seen against one tag. The tag's filtered
state is brought to the frame time by linear interpolation, position and covariance alike,
between the two UKF outputs that bracket it; there is no extrapolation: a frame before the
tag's first output, after its last one, or between two outputs more than
``max_interp_gap_s`` apart has no tag state (a frame time equal to an output's time uses
that output). A moment is *valid* when

- the tag has a state there (above) whose covariance's largest eigenvalue is <= ``u_th``
  (the paper's T_uc: uncertain moments are excluded), and
- the tracklet row has a ground position (``xy_world_m`` finite).

Its distance is ``D = sqrt(d^T S^-1 d)`` with ``d`` the difference of the two ground
positions and ``S`` the tag's interpolated ground covariance plus the tracklet row's ground
covariance (a configurable isotropic default where the tracklet gives none). The cost of a
pair is the mean of ``D`` over its valid moments; pairs with fewer than ``min_common``
valid moments are inadmissible (too young to judge: a privacy rule, not only a statistical
one).

Moments on a time grid (beyond the paper, ``moment_period_s``; the matcher's default
0.1 s): only frames at least ``(1 - MOMENT_TOLERANCE)`` of a period after the previous
moment frame are moments (:func:`moment_frames`: one grid for the whole recording, so two
tracklets seen in the same frames share their moments). The counts the privacy rules ask
for (``min_common`` moments, evidence, leads) then mean the same time at any frame rate:
a 30 fps camera's consecutive frames see the same few tag readings, and without the grid
it reached every threshold in a third of the time (on the simulator at 30 fps, several
times more wrong boxes online than at 10 fps). Frames in between are still decided (as
their tracklet); they only add no moment. At 10 fps or less every frame is a moment
(with frame times within 12.5 ms of a regular 10 fps clock). Moments per second: 10 at
10, 20, 30 or 60 fps, 12.5 at 25 fps, between 7 and 13.3 at other rates above 10 fps
(the grid keeps whole frames), the frame rate itself below that.

Beyond the paper (``velocity_sd_mps``, the matcher's default offline): when both the tag
and the tracklet row have a ground velocity (finite differences of their positions,
:func:`finite_difference_velocity`), a moment's distance is
``sqrt((D_pos^2 + D_vel^2) / 2)``, ``D_vel`` the velocity difference over a per-axis
standard deviation: the root mean over the four dimensions keeps the cost on the
position-only scale. Moments without both velocities keep ``D_pos``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optincam.io.tables import TagTracks, Tracklets
from optincam.uwb.tracker import REFINED_COLUMNS, SMOOTH_COLUMNS

# --------------------------------------------------------------------------- kernels

MOMENT_TOLERANCE = 0.25
"""A frame is a moment when it comes at least ``1 - MOMENT_TOLERANCE`` periods after the
previous moment: at the grid's own rate (10 fps) every frame whose time is within 12.5 ms
of its slot stays a moment; a frame that comes earlier than that after the previous
moment is skipped (fewer moments: slower to reveal, never faster)."""


def moment_frames(frame_t: np.ndarray, period_s: float | None,
                  last_moment_t: float = -np.inf) -> tuple[np.ndarray, float]:
    """Which frames are matching moments: greedily, in time order, a frame at least
    ``(1 - MOMENT_TOLERANCE) * period_s`` after the previous moment frame.

    Args:
        frame_t: (F,) frame times, any order (equal times: the same frame; the result
            follows the input's order).
        period_s: The grid period; None or 0: every frame.
        last_moment_t: Time of the last moment frame before these (streaming; rows at
            that very time belong to that frame and are moments too).

    Returns:
        ``(is_moment, last)``: (F,) bool and the time of the last moment frame (for the
        next call).
    """
    t = np.asarray(frame_t, float).reshape(-1)
    if not period_s or len(t) == 0:
        return np.ones(len(t), bool), (float(t[-1]) if len(t) else last_moment_t)
    step = (1.0 - MOMENT_TOLERANCE) * float(period_s)
    u, inv = np.unique(t, return_inverse=True)
    keep = np.zeros(len(u), bool)
    last = float(last_moment_t)
    for k, tk in enumerate(u.tolist()):
        if tk >= last + step or tk == last:  # (== last: more rows of that frame)
            keep[k] = True
            last = tk
    return keep[inv], last


def max_eig_2x2(cov: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of symmetric 2x2 matrices.

    Args:
        cov: (..., 2, 2) symmetric matrices.

    Returns:
        (...,) largest eigenvalues (NaN where an entry is NaN).
    """
    a, b, c = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    return 0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b)


def mahalanobis_2d(d: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Mahalanobis distances ``sqrt(d^T S^-1 d)`` for 2-D differences, in closed form.

    Args:
        d: (..., 2) differences.
        S: (..., 2, 2) covariances (broadcast against ``d``).

    Returns:
        (...,) distances; NaN where ``S`` is not positive definite or an input is NaN.
    """
    a, b, c = S[..., 0, 0], 0.5 * (S[..., 0, 1] + S[..., 1, 0]), S[..., 1, 1]
    det = a * c - b * b
    dx, dy = d[..., 0], d[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
        out = np.sqrt(q)
    bad = ~((det > 0) & (a > 0))
    if np.ndim(out):
        out[bad] = np.nan
    elif bad:
        out = np.float64(np.nan)
    return out


def pack_states(xy: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Positions and covariances as one (n, 5) array ``x, y, cov_xx, cov_xy, cov_yy``."""
    return np.column_stack([xy[:, 0], xy[:, 1], cov[:, 0, 0],
                            0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), cov[:, 1, 1]])


def _unpack_cov(p: np.ndarray) -> np.ndarray:
    return np.stack([np.stack([p[:, 2], p[:, 3]], -1), np.stack([p[:, 3], p[:, 4]], -1)], -2)


def interpolate_packed(t_tag: np.ndarray, p_tag: np.ndarray, t_query: np.ndarray,
                       max_gap_s: float, hold_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Tag states at query times by linear interpolation between bracketing outputs.

    Args:
        t_tag: (n,) output times of one tag, sorted (non-decreasing), finite.
        p_tag: (n, 5) packed states at those times (see :func:`pack_states`); any
            further columns are interpolated alike.
        t_query: (m,) query times (any order).
        max_gap_s: Bracketing outputs further apart than this give no state.
        hold_s: Where a query has no interpolated state, the output nearest in time is
            used as is if it lies within ``hold_s`` (0: never; used for the privacy
            checks, never for costs).

    Returns:
        ``(p, ok)``: (m, 5) packed states (NaN rows where not ok) and (m,) bool.
    """
    t_query = np.asarray(t_query, dtype=np.float64)
    m, n = len(t_query), len(t_tag)
    if n == 0 or m == 0:
        return np.full((m, p_tag.shape[1]), np.nan), np.zeros(m, bool)
    hi = np.searchsorted(t_tag, t_query, side="left")
    hi_c = np.minimum(hi, n - 1)
    lo = np.maximum(hi - 1, 0)
    t_hi, t_lo = t_tag[hi_c], t_tag[lo]
    exact = t_hi == t_query
    gap = t_hi - t_lo
    ok = exact | ((hi > 0) & (hi < n) & (gap <= max_gap_s))
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(exact, 1.0, (t_query - t_lo) / gap)
    w = np.where(ok, w, np.nan)
    p_lo = p_tag[lo]
    out = p_lo + w[:, None] * (p_tag[hi_c] - p_lo)
    if hold_s > 0:
        d_lo = np.where(hi > 0, t_query - t_lo, np.inf)
        d_hi = np.where(hi < n, t_hi - t_query, np.inf)
        held = ~ok & (np.minimum(d_lo, d_hi) <= hold_s)
        if held.any():
            near = np.where(d_lo <= d_hi, lo, hi_c)
            out[held] = p_tag[near[held]]
            ok = ok | held
    return out, ok


def interpolate_states(t_tag: np.ndarray, xy_tag: np.ndarray, cov_tag: np.ndarray,
                       t_query: np.ndarray, max_gap_s: float, hold_s: float = 0.0,
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`interpolate_packed` with positions (n, 2) and covariances (n, 2, 2).

    Returns:
        ``(xy, cov, ok)``: (m, 2) positions, (m, 2, 2) covariances (NaN where not ok),
        (m,) bool: a state exists.
    """
    p, ok = interpolate_packed(t_tag, pack_states(xy_tag, cov_tag), t_query, max_gap_s,
                               hold_s)
    return p[:, :2], _unpack_cov(p), ok


def distances_packed(t_tag: np.ndarray, p_tag: np.ndarray, t_rows: np.ndarray,
                     p_rows: np.ndarray, u_th: float, max_gap_s: float, hold_s: float = 0.0
                     ) -> np.ndarray:
    """:func:`moment_distances` on packed states (the fast path).

    Args:
        t_tag: (n,) sorted output times of one tag.
        p_tag: (n, 5) its packed states.
        t_rows: (m,) tracklet row times.
        p_rows: (m, 5) packed tracklet ground positions (NaN position: none) and
            covariances (finite).
        u_th: Largest admissible eigenvalue of the tag covariance, m^2.
        max_gap_s: See :func:`interpolate_packed`.
        hold_s: See :func:`interpolate_packed` (0 for costs).

    Returns:
        (m,) distances, NaN where the moment is not valid.
    """
    q, _ = interpolate_packed(t_tag, p_tag, t_rows, max_gap_s, hold_s)
    a, b, c = q[:, 2], q[:, 3], q[:, 4]
    half = 0.5 * (a - c)
    with np.errstate(invalid="ignore"):
        certain = 0.5 * (a + c) + np.sqrt(half * half + b * b) <= u_th
    dx = q[:, 0] - p_rows[:, 0]
    dy = q[:, 1] - p_rows[:, 1]
    a = a + p_rows[:, 2]
    b = b + p_rows[:, 3]
    c = c + p_rows[:, 4]
    det = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        d2 = (c * dx * dx - 2.0 * b * dx * dy + a * dy * dy) / det
        if p_tag.shape[1] >= 8 and p_rows.shape[1] >= 8:
            # velocities (columns 5, 6) with a per-axis variance each (column 7): the
            # distance is the root mean of the position and velocity terms per dimension
            var_v = q[:, 7] + p_rows[:, 7]
            dv2 = ((q[:, 5] - p_rows[:, 5]) ** 2 + (q[:, 6] - p_rows[:, 6]) ** 2) / var_v
            d2 = np.where(np.isfinite(dv2), 0.5 * (d2 + dv2), d2)
        d = np.sqrt(d2)
    return np.where(certain & (det > 0) & (a > 0), d, np.nan)


def finite_difference_velocity(t: np.ndarray, xy: np.ndarray, group: np.ndarray,
                               half_s: float, causal: bool = False,
                               max_gap_s: float = 1.0) -> np.ndarray:
    """Velocities of sampled tracks by a finite difference over ``+-half_s`` (or, causal,
    over the ``2 half_s`` before), NaN where the window leaves the track's samples or
    spans a gap between two samples longer than ``max_gap_s`` (no velocity across a
    dropout).

    Args:
        t: (n,) sample times.
        xy: (n, 2) positions (NaN rows are skipped).
        group: (n,) which track each sample belongs to.
        half_s: Half-width of the difference window, seconds.
        causal: Look back only.
        max_gap_s: Longest gap between samples inside a window.

    Returns:
        (n, 2) velocities.
    """
    out = np.full((len(t), 2), np.nan)
    ok = np.isfinite(xy).all(1) & np.isfinite(t)
    idx = np.flatnonzero(ok)
    if len(idx) == 0 or half_s <= 0:
        return out
    order = idx[np.lexsort((t[idx], group[idx]))]
    g = group[order]
    bounds = np.flatnonzero(np.r_[True, g[1:] != g[:-1], True])
    for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):
        r = order[lo:hi]
        tt = t[r]
        if len(r) < 2:
            continue
        t_hi = tt if causal else tt + half_s
        t_lo = tt - (2.0 * half_s if causal else half_s)
        inside = (t_lo >= tt[0]) & (t_hi <= tt[-1]) & ~spans_gap(tt, t_lo, t_hi, max_gap_s)
        if not inside.any():
            continue
        p_hi = np.column_stack([np.interp(t_hi, tt, xy[r, k]) for k in range(2)])
        p_lo = np.column_stack([np.interp(t_lo, tt, xy[r, k]) for k in range(2)])
        v = (p_hi - p_lo) / (2.0 * half_s)
        out[r[inside]] = v[inside]
    return out


def spans_gap(t: np.ndarray, t_lo: np.ndarray, t_hi: np.ndarray, max_gap_s: float
              ) -> np.ndarray:
    """(m,) bool: the interval ``[t_lo, t_hi]`` overlaps a gap between consecutive sorted
    samples ``t`` longer than ``max_gap_s``."""
    if len(t) < 2:
        return np.zeros(len(t_lo), bool)
    big = np.diff(t) > max_gap_s  # gap k lies between t[k] and t[k + 1]
    if not big.any():
        return np.zeros(len(t_lo), bool)
    cum = np.r_[0, np.cumsum(big)]
    # gaps k with t[k + 1] > t_lo and t[k] < t_hi
    k_first = np.searchsorted(t, t_lo, side="right") - 1  # the gap starting at or before
    k_last = np.searchsorted(t, t_hi, side="left")  # gaps k < k_last start before t_hi
    k_first = np.clip(k_first, 0, len(big))
    k_last = np.clip(k_last, 0, len(big))
    return cum[k_last] - cum[k_first] > 0


def with_velocity(packed: np.ndarray, velocity: np.ndarray, var_mps2: float) -> np.ndarray:
    """Packed states with velocity columns 5, 6 and their per-axis variance column 7."""
    return np.column_stack([packed, velocity, np.full(len(packed), var_mps2)])


def moment_terms(t_tag: np.ndarray, p_tag: np.ndarray, t_rows: np.ndarray,
                 p_rows: np.ndarray, o_rows: np.ndarray, v_rows: np.ndarray, u_th: float,
                 max_gap_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quadratic terms of the squared Mahalanobis distance under a depth scale.

    A row's ground position at depth scale ``s`` is ``o + s v`` (a head-width position:
    ``o`` the camera centre's ground point, ``v`` the row's position minus it; any other
    row: ``o`` its position, ``v = 0``). With ``x`` the tag's interpolated position and
    ``W`` the inverse of the summed covariances, ``D^2(s) = c - 2 s b + s^2 a``.

    Args:
        t_tag, p_tag: The tag's sorted output times (n,) and packed states (n, 5).
        t_rows: (m,) row times.
        p_rows: (m, 5) packed row positions and covariances (NaN position: none).
        o_rows: (m, 2) offsets ``o``.
        v_rows: (m, 2) scale directions ``v``.
        u_th: Largest admissible eigenvalue of the tag covariance, m^2.
        max_gap_s: See :func:`interpolate_packed`.

    Returns:
        ``(a, b, c)``: (m,) each, NaN where the moment is not valid.
    """
    q, _ = interpolate_packed(t_tag, p_tag, t_rows, max_gap_s)
    a, b, c = q[:, 2], q[:, 3], q[:, 4]
    half = 0.5 * (a - c)
    with np.errstate(invalid="ignore"):
        certain = 0.5 * (a + c) + np.sqrt(half * half + b * b) <= u_th
    a = a + p_rows[:, 2]
    b = b + p_rows[:, 3]
    c = c + p_rows[:, 4]
    det = a * c - b * b
    ok = certain & (det > 0) & (a > 0) & np.isfinite(p_rows[:, :2]).all(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        w11, w12, w22 = c / det, -b / det, a / det
    ex = q[:, 0] - o_rows[:, 0]
    ey = q[:, 1] - o_rows[:, 1]
    vx, vy = v_rows[:, 0], v_rows[:, 1]
    with np.errstate(invalid="ignore"):
        ta = w11 * vx * vx + 2 * w12 * vx * vy + w22 * vy * vy
        tb = w11 * vx * ex + w12 * (vx * ey + vy * ex) + w22 * vy * ey
        tc = w11 * ex * ex + 2 * w12 * ex * ey + w22 * ey * ey
    nan = np.nan
    return np.where(ok, ta, nan), np.where(ok, tb, nan), np.where(ok, tc, nan)


def scale_rows(tracklets: Tracklets, camera_xy_m: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """``(o, v)`` of :func:`moment_terms` for every row: head-width rows scale about the
    camera centre's ground point, all others (and all rows without a camera) do not."""
    xy = tracklets.xy_world_m
    o = np.array(xy, dtype=np.float64, copy=True)
    v = np.zeros_like(o)
    if camera_xy_m is not None and tracklets.ground_method is not None:
        head = np.asarray(tracklets.ground_method == "head", bool)
        o[head] = np.asarray(camera_xy_m, float)[:2]
        v[head] = xy[head] - o[head]
    return o, v


def fit_scales(a_sum: np.ndarray, b_sum: np.ndarray, scale_sd: float) -> np.ndarray:
    """Per pair, the depth scale minimising ``sum D^2(s) + (s - 1)^2 / scale_sd^2``
    (clipped to 1 +- 3 ``scale_sd``); 1 where ``scale_sd`` is 0."""
    if scale_sd <= 0:
        return np.ones_like(a_sum)
    k = 1.0 / scale_sd ** 2
    s = (b_sum + k) / (a_sum + k)
    return np.clip(s, 1.0 - 3.0 * scale_sd, 1.0 + 3.0 * scale_sd)


def scaled_distances(a: np.ndarray, b: np.ndarray, c: np.ndarray, s: np.ndarray
                     ) -> np.ndarray:
    """``D(s) = sqrt(c - 2 s b + s^2 a)`` (NaN stays NaN)."""
    return np.sqrt(np.maximum(c - 2.0 * s * b + s * s * a, 0.0))


def moment_distances(t_tag: np.ndarray, xy_tag: np.ndarray, cov_tag: np.ndarray,
                     t_rows: np.ndarray, xy_rows: np.ndarray, cov_rows: np.ndarray,
                     u_th: float, max_gap_s: float, hold_s: float = 0.0) -> np.ndarray:
    """Per-moment Mahalanobis distances of tracklet rows to one tag.

    Args:
        t_tag, xy_tag, cov_tag: The tag's outputs: (n,), (n, 2), (n, 2, 2), time-sorted.
        t_rows: (m,) tracklet row times.
        xy_rows: (m, 2) tracklet ground positions (NaN: none).
        cov_rows: (m, 2, 2) tracklet ground covariances (finite; defaults filled in).
        u_th: Largest admissible eigenvalue of the tag covariance, m^2.
        max_gap_s: See :func:`interpolate_states`.
        hold_s: See :func:`interpolate_states` (0 for costs).

    Returns:
        (m,) distances, NaN where the moment is not valid.
    """
    return distances_packed(t_tag, pack_states(xy_tag, cov_tag), t_rows,
                            pack_states(xy_rows, cov_rows), u_th, max_gap_s, hold_s)


# ------------------------------------------------------------------- table helpers


def ground_covariances(tracklets: Tracklets, default_var_m2: float) -> np.ndarray:
    """Tracklet ground covariances with the isotropic default where none is given.

    Args:
        tracklets: N rows.
        default_var_m2: Variance (m^2) per axis used where the row's covariance has a NaN.

    Returns:
        (N, 2, 2) covariances, all finite.
    """
    cov = np.array(tracklets.ground_cov_m2, dtype=np.float64, copy=True)
    bad = ~np.isfinite(cov).all(axis=(1, 2))
    cov[bad] = np.eye(2) * default_var_m2
    return cov


def tag_arrays(tag_tracks: TagTracks, tag_id: str, smoothed: bool | str = False
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One tag's usable outputs, time-sorted: rows with finite time, position and covariance.

    Args:
        tag_tracks: All tags' states.
        tag_id: The tag.
        smoothed: Use the smoothed states (extra columns ``x_smooth_m``, ``y_smooth_m``,
            ``cov_smooth_xx``, ``cov_smooth_xy``, ``cov_smooth_yy``) where the table has
            them; rows without a smoothed state are then left out. Without those columns
            the filtered states are used.

    Returns:
        ``(t, xy, cov, measured)``: (n,), (n, 2), (n, 2, 2), and (n,) bool: the row came
        from a reading that updated the filter (``extra['used']`` when present, else True).
    """
    sel = tag_tracks.tag_id == tag_id
    t = tag_tracks.t_s[sel]
    xy, cov = tag_states(tag_tracks, smoothed)
    xy, cov = xy[sel], cov[sel]
    measured = used_mask(tag_tracks)[sel]
    good = np.isfinite(t) & np.isfinite(xy).all(1) & np.isfinite(cov).all(axis=(1, 2))
    order = np.argsort(t[good], kind="stable")
    return t[good][order], xy[good][order], cov[good][order], measured[good][order]


def has_smoothed(tag_tracks: TagTracks) -> bool:
    """Whether the table carries smoothed states (see :func:`tag_arrays`)."""
    return all(k in tag_tracks.extra for k in SMOOTH_COLUMNS[:5])


def _extra_states(extra: dict, columns: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) positions and (N, 2, 2) covariances from the x, y, cov_xx, cov_xy, cov_yy
    extra columns named by ``columns`` (:data:`~optincam.uwb.tracker.SMOOTH_COLUMNS` or
    :data:`~optincam.uwb.tracker.REFINED_COLUMNS`)."""
    x, y, a, b, c = (np.asarray(extra[k], float) for k in columns[:5])
    return np.column_stack([x, y]), np.stack([np.stack([a, b], -1), np.stack([b, c], -1)], -2)


def tag_states(tag_tracks: TagTracks, smoothed: bool | str
               ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) ground positions and (N, 2, 2) covariances of all rows: the smoothed ones when
    asked for and present, else the filtered ones.

    ``smoothed``: False (filtered), True (smoothed mean and covariance), or
    ``"filtered_cov"`` / ``"mean_cov"`` (smoothed mean with the filtered covariance / the
    average of the two covariances)."""
    if not (smoothed and has_smoothed(tag_tracks)):
        return tag_tracks.xyz_world_m[:, :2], tag_tracks.cov_xy_m2
    xy, cov = _extra_states(tag_tracks.extra, SMOOTH_COLUMNS)
    if smoothed == "filtered_cov":
        cov = np.where(np.isfinite(cov), tag_tracks.cov_xy_m2, np.nan)
    elif smoothed == "mean_cov":
        cov = 0.5 * (cov + tag_tracks.cov_xy_m2)
    return xy, cov


def refined_states(tag_tracks: TagTracks) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The second fixed-lag smoothed states (``UwbTrackerConfig.refine_lag_s``): (N, 2)
    positions, (N, 2, 2) covariances and the lag, or None where the table has none."""
    e = tag_tracks.extra
    if not all(k in e for k in REFINED_COLUMNS):
        return None
    lag = np.asarray(e[REFINED_COLUMNS[5]], float)
    if len(lag) == 0 or not np.isfinite(lag).all():
        return None
    return (*_extra_states(e, REFINED_COLUMNS), float(lag.max()))


def used_mask(tag_tracks: TagTracks) -> np.ndarray:
    """(N,) bool: the row's reading updated the filter (``extra['used']``; True if absent).

    Rows the tracker emitted without a measurement (a failed round, a prediction only) are
    states but not evidence that the tag is still being read.
    """
    used = tag_tracks.extra.get("used")
    if used is None:
        return np.ones(len(tag_tracks), bool)
    arr = np.asarray(used)
    if arr.dtype.kind in "biuf":
        with np.errstate(invalid="ignore"):
            return np.nan_to_num(arr.astype(np.float64), nan=0.0) != 0
    low = np.char.lower(arr.astype(str))
    return np.isin(low, ("1", "1.0", "true", "yes"))


# --------------------------------------------------------------------------- costs


@dataclass(frozen=True)
class PairCosts:
    """Costs of every tag-tracklet pair over a whole recording.

    Attributes:
        tag_ids: The K tags, sorted.
        track_ids: (J,) the tracklets, sorted.
        cost: (K, J) mean distance over the pair's valid moments; inf with none.
        n_common: (K, J) number of valid moments.
        sum_dist: (K, J) sum of the distances over the valid moments.
        admissible: (K, J) bool: ``n_common >= min_common`` (``c_th`` is applied by the
            assignment).
        start_s: (J,) first row time of each tracklet.
        end_s: (J,) last row time of each tracklet.
        row_track: (R,) index into ``track_ids`` of every tracklet row (input order).
        row_dist: (K, R) per-moment distances, NaN where the moment is not valid.
        min_common: The minimum number of valid moments used for ``admissible``.
    """

    tag_ids: list[str]
    track_ids: np.ndarray
    cost: np.ndarray
    n_common: np.ndarray
    sum_dist: np.ndarray
    admissible: np.ndarray
    start_s: np.ndarray
    end_s: np.ndarray
    row_track: np.ndarray
    row_dist: np.ndarray
    min_common: int

    def gated(self, c_th: float) -> np.ndarray:
        """(K, J) costs with inf where the pair is inadmissible or above ``c_th``."""
        return np.where(self.admissible & (self.cost <= c_th), self.cost, np.inf)


def compute_costs(tag_tracks: TagTracks, tracklets: Tracklets, u_th: float, *,
                  min_common: int = 20, default_ground_var_m2: float = 0.1,
                  max_interp_gap_s: float = 1.0, smoothed: bool | str = False,
                  max_moment_distance: float = np.inf, camera_xy_m: np.ndarray | None = None,
                  scale_sd: float = 0.0, velocity_sd_mps: float | None = None,
                  velocity_half_s: float = 0.5,
                  moment_period_s: float | None = None) -> PairCosts:
    """All tag-tracklet costs of a recording (vectorised over rows, one pass per tag).

    Args:
        tag_tracks: Filtered tag states (camera clock).
        tracklets: Tracked people with ground positions.
        u_th: Tag moments whose covariance's largest eigenvalue exceeds this (m^2) are
            excluded.
        min_common: Fewest valid moments for an admissible pair.
        default_ground_var_m2: Per-axis variance of a tracklet ground position without
            a covariance.
        max_interp_gap_s: Longest interval between two tag outputs across which the tag
            state is interpolated.
        smoothed: Use the tags' smoothed states where present (:func:`tag_arrays`).
        max_moment_distance: Each moment's distance counts at most this much in the
            costs (a robust mean: a few gross tag errors cannot sink a true pair).
        camera_xy_m: (2,) the camera centre's ground point; with ``scale_sd`` > 0 each
            pair fits a depth scale of its head-width positions (:func:`fit_scales`):
            a person's head is wider or narrower than the calibrated average by a
            constant factor, which moves all their positions along the viewing rays.
        scale_sd: Prior standard deviation of that scale (0: no fit, the paper's costs).
        velocity_sd_mps: Per-axis standard deviation of the velocity difference of the
            velocity term (module docstring); None: positions only. Not combined with
            the depth-scale fit (with ``scale_sd`` > 0 positions only).
        velocity_half_s: Half-width of the velocities' central differences.
        moment_period_s: Only the frames of the moment grid are moments
            (:func:`moment_frames`; None: every row).

    Returns:
        The costs (see :class:`PairCosts`).
    """
    tag_ids = tag_tracks.tag_ids
    track_ids, row_track = np.unique(tracklets.track_id, return_inverse=True)
    K, J, R = len(tag_ids), len(track_ids), len(tracklets)
    t_rows = tracklets.t_s
    p_rows = pack_states(tracklets.xy_world_m,
                         ground_covariances(tracklets, default_ground_var_m2))
    row_dist = np.full((K, R), np.nan)
    fit = camera_xy_m is not None and scale_sd > 0
    o_rows, v_rows = scale_rows(tracklets, camera_xy_m if fit else None)
    use_v = velocity_sd_mps is not None and not fit
    if use_v:
        var_half = 0.5 * float(velocity_sd_mps) ** 2
        p_rows = with_velocity(p_rows, finite_difference_velocity(
            t_rows, tracklets.xy_world_m, row_track, velocity_half_s,
            max_gap_s=max_interp_gap_s), var_half)
    for i, tid in enumerate(tag_ids):
        t, xy, cov, _ = tag_arrays(tag_tracks, tid, smoothed)
        if not fit:
            p_tag = pack_states(xy, cov)
            if use_v:
                p_tag = with_velocity(p_tag, finite_difference_velocity(
                    t, xy, np.zeros(len(t), np.int64), velocity_half_s,
                    max_gap_s=max_interp_gap_s), var_half)
            row_dist[i] = distances_packed(t, p_tag, t_rows, p_rows, u_th,
                                           max_interp_gap_s)
            continue
        a, b, c = moment_terms(t, pack_states(xy, cov), t_rows, p_rows, o_rows, v_rows,
                               u_th, max_interp_gap_s)
        ok = np.isfinite(a)
        a_sum = np.bincount(row_track[ok], weights=a[ok], minlength=J)
        b_sum = np.bincount(row_track[ok], weights=b[ok], minlength=J)
        scale = fit_scales(a_sum, b_sum, scale_sd)
        row_dist[i] = scaled_distances(a, b, c, scale[row_track])
    if np.isfinite(max_moment_distance):
        row_dist = np.minimum(row_dist, max_moment_distance)  # NaN stays NaN
    if moment_period_s:  # (the depth-scale fit above still sees every row)
        row_dist[:, ~moment_frames(t_rows, moment_period_s)[0]] = np.nan
    valid = np.isfinite(row_dist)
    flat = (np.arange(K)[:, None] * J + row_track[None, :]).ravel()
    n_common = np.bincount(flat, weights=valid.ravel(), minlength=K * J).reshape(K, J)
    sum_dist = np.bincount(flat, weights=np.where(valid, row_dist, 0.0).ravel(),
                           minlength=K * J).reshape(K, J)
    n_common = n_common.astype(np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        cost = np.where(n_common > 0, sum_dist / np.maximum(n_common, 1), np.inf)
    start = np.full(J, np.inf)
    end = np.full(J, -np.inf)
    np.minimum.at(start, row_track, t_rows)
    np.maximum.at(end, row_track, t_rows)
    return PairCosts(tag_ids=tag_ids, track_ids=track_ids, cost=cost, n_common=n_common,
                     sum_dist=sum_dist, admissible=n_common >= min_common, start_s=start,
                     end_s=end, row_track=row_track, row_dist=row_dist, min_common=min_common)
