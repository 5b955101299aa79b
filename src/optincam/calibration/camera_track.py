"""The calibration walker's track from the camera: ground points from the feet, head points
at unit head width, and the head width that relates them.

A calibration recording shows one person. The person tracker may still split them into
several tracklets (occlusion by the frame border, a missed detection) or add a short
spurious one; :func:`walker_rows` keeps, per frame, the row of the longest tracklet present
(:func:`walker_heads`: the same among rows with a head box), ignoring tracklets shorter
than a minimum.

Two camera cues place the walker. The head point of a box is the point at camera-frame
depth ``d = f_x w_r / w_p`` on the ray through the head box centre (as
:func:`optincam.vision.ground.head_ground_positions`); it is linear in the unknown real
head width ``w_r``: ``c + w_r q`` with ``q`` from :func:`unit_head_points`. The foot point
(:func:`optincam.vision.ground.foot_ground_positions`: the box bottom's ray on the ground,
moved to the body's axis) is metric without any head width, and where the walk shows both,
``w_r`` is their ratio (:func:`head_width_from_feet`). :func:`walker_points` gives the pose
fit metric points wherever it can (feet, else heads at that head width).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.tables import Tracklets

__all__ = ["HeadTrack", "SmoothedTrack", "WalkerPoints", "camera_noise", "crowded_fraction",
           "cue_variance", "head_width_from_feet", "interpolate_rows", "smooth_track",
           "unit_covariances", "unit_head_points", "walker_heads", "walker_points",
           "walker_rows", "walking_headings"]


@dataclass(frozen=True)
class HeadTrack:
    """The walker's rows, one per frame where they were seen, time order.

    Attributes:
        frame: (M,) frame index.
        t_s: (M,) frame time (camera clock).
        head_xyxy: (M, 4) head box in pixels (NaN rows: no head box, only from
            :func:`walker_rows`).
        track_id: (M,) tracklet the row came from.
        xyxy: (M, 4) person box in pixels.
    """

    frame: np.ndarray
    t_s: np.ndarray
    head_xyxy: np.ndarray
    track_id: np.ndarray
    xyxy: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.xyxy is None:
            object.__setattr__(self, "xyxy", np.full((len(self.t_s), 4), np.nan))

    @property
    def has_head(self) -> np.ndarray:
        """(M,) bool: the row has a head box with a positive size."""
        h = self.head_xyxy
        return np.isfinite(h).all(1) & (h[:, 2] > h[:, 0]) & (h[:, 3] > h[:, 1])

    def __len__(self) -> int:
        return len(self.t_s)


def _empty_track() -> HeadTrack:
    return HeadTrack(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 4)),
                     np.zeros(0, np.int64), np.zeros((0, 4)))


def _longest_per_frame(tracklets: Tracklets, idx: np.ndarray, min_track_rows: int
                       ) -> HeadTrack:
    """Per frame the row of ``idx`` from the longest tracklet (counted within ``idx``)."""
    if idx.size == 0:
        return _empty_track()
    tid = tracklets.track_id[idx]
    _, inv, counts = np.unique(tid, return_inverse=True, return_counts=True)
    length = counts[inv]
    idx, length = idx[length >= min_track_rows], length[length >= min_track_rows]
    if idx.size == 0:
        return _empty_track()
    frame = tracklets.frame[idx]
    # per frame the row of the longest tracklet (ties: the higher score)
    order = np.lexsort((-tracklets.score[idx], -length, frame))
    idx, frame = idx[order], frame[order]
    first = np.r_[True, frame[1:] != frame[:-1]]
    idx = idx[first]
    order = np.argsort(tracklets.t_s[idx], kind="stable")
    idx = idx[order]
    return HeadTrack(frame=tracklets.frame[idx].astype(np.int64), t_s=tracklets.t_s[idx],
                     head_xyxy=tracklets.head_xyxy[idx], track_id=
                     tracklets.track_id[idx].astype(np.int64), xyxy=tracklets.xyxy[idx])


def _has_head(tracklets: Tracklets) -> np.ndarray:
    h = tracklets.head_xyxy
    return np.isfinite(h).all(1) & (h[:, 2] > h[:, 0]) & (h[:, 3] > h[:, 1])


def walker_heads(tracklets: Tracklets, min_track_rows: int = 5) -> HeadTrack:
    """The single walker's head per frame.

    Args:
        tracklets: Tracked people with paired heads (``head_xyxy``).
        min_track_rows: Tracklets with fewer head rows than this are ignored.

    Returns:
        The head track (possibly empty), every row with a head box.
    """
    return _longest_per_frame(tracklets, np.flatnonzero(_has_head(tracklets)), min_track_rows)


def walker_rows(tracklets: Tracklets, min_track_rows: int = 5) -> HeadTrack:
    """The single walker's row per frame, with or without a head box.

    Args:
        tracklets: Tracked people (``head_xyxy`` NaN where no head was paired).
        min_track_rows: Tracklets with fewer rows than this are ignored.

    Returns:
        The walker's track (possibly empty).
    """
    ok = np.isfinite(tracklets.xyxy).all(1)
    return _longest_per_frame(tracklets, np.flatnonzero(ok), min_track_rows)


def head_width_from_feet(camera: CameraModel, walker: HeadTrack, ground: object
                         ) -> tuple[float, int]:
    """The walker's real head width from the frames that show both their head and feet.

    In such a frame the head point ``c + w_r q`` and the foot point (moved to the body's
    axis) are on one vertical, so their horizontal distances from the camera give
    ``w_r = |foot_xy - c_xy| / |q_xy|``; the median over the frames resists wrong
    pairings and leg poses.

    Args:
        camera: The camera.
        walker: The walker's rows (:func:`walker_rows`).
        ground: A :class:`~optincam.vision.ground.GroundConfig` (border margin, offset).

    Returns:
        ``(w_r, n)``: the head width (NaN with no such frame) and the frames used.
    """
    from optincam.vision.ground import feet_in_view, foot_ground_positions

    both = walker.has_head & feet_in_view(walker.xyxy, camera.image_size, ground)
    if not both.any():
        return math.nan, 0
    q = unit_head_points(camera, walker.head_xyxy[both])
    foot, _ = foot_ground_positions(camera, walker.xyxy[both], ground)
    d_foot = np.linalg.norm(foot - camera.centre_world_m[:2], axis=1)
    d_q = np.linalg.norm(q[:, :2], axis=1)
    ratio = d_foot / d_q
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    if ratio.size == 0:
        return math.nan, 0
    return float(np.median(ratio)), int(ratio.size)


@dataclass(frozen=True)
class WalkerPoints:
    """The walker's camera points for the pose fit (:func:`walker_points`).

    Attributes:
        t_s: (M,) frame times.
        q: (M, 3) points relative to the camera centre: the camera puts the walker at
            ``c + w q`` for the fit's scale ``w``.
        metric: True: ``q`` is in metres (``w`` = 1, held: feet, fused with heads at the
            head width from the feet); False: head points at unit head width (the fit
            estimates ``w``, the head width).
        head_width_m: The head width from the feet (NaN when not measured).
        n_feet: Rows placed by their feet.
        n_heads: Rows with a head box (placed by it, alone or fused with the feet).
        n_both: Frames with both, used for the head width.
    """

    t_s: np.ndarray
    q: np.ndarray
    metric: bool
    head_width_m: float
    n_feet: int
    n_heads: int
    n_both: int


def walker_points(camera: CameraModel, walker: HeadTrack, ground: object,
                  min_feet_share: float = 0.3, min_both: int = 20) -> WalkerPoints:
    """Camera points of the walker: metric where the walk allows, unit head width otherwise.

    With at least ``min_feet_share`` of the rows showing the feet: metric points. The head
    width comes from the frames with both (:func:`head_width_from_feet`, when ``min_both``
    frames measured it); a frame with both gets the inverse-variance mean of its foot
    point and its head point at that width (:func:`cue_variance`), a frame with one cue
    that cue's point. Otherwise the head points at unit head width (the paper's model;
    the pose fit then estimates the head width).

    Args:
        camera: The camera.
        walker: The walker's rows (:func:`walker_rows`).
        ground: A :class:`~optincam.vision.ground.GroundConfig`.
        min_feet_share: Smallest share of rows with the feet in view for metric points.
        min_both: Fewest frames with head and feet for a head width.

    Returns:
        The points (rows without a usable cue are NaN).
    """
    from optincam.vision.ground import feet_in_view, foot_ground_positions

    m = len(walker)
    c = camera.centre_world_m
    heads = walker.has_head
    q = np.full((m, 3), np.nan)
    if heads.any():
        q[heads] = unit_head_points(camera, walker.head_xyxy[heads])
    feet = feet_in_view(walker.xyxy, camera.image_size, ground) if m else np.zeros(0, bool)
    w, n_both = head_width_from_feet(camera, walker, ground)
    if m == 0 or feet.mean() < min_feet_share:
        return WalkerPoints(walker.t_s, q, False, w if n_both >= min_both else math.nan, 0,
                            int(heads.sum()), n_both)
    out = np.full((m, 3), np.nan)
    foot, _ = foot_ground_positions(camera, walker.xyxy[feet], ground)
    out[feet, :2] = foot - c[:2]
    out[feet, 2] = -c[2]
    if n_both < min_both:
        return WalkerPoints(walker.t_s, out, True, math.nan, int(feet.sum()), 0, n_both)
    head = np.where(heads[:, None], w * q, np.nan)
    both = feet & heads
    if both.sum() >= min_both:
        # one position per frame from both cues, each weighed by its own noise as the walk
        # shows it (the smoothing residuals of its track): which cue is better depends on
        # the detector's boxes, not on a rule
        v_foot = cue_variance(walker.t_s, out, feet)
        v_head = cue_variance(walker.t_s, head, heads)
        wf = v_head[both] / (v_foot[both] + v_head[both])
        out[both] = wf[:, None] * out[both] + (1 - wf[:, None]) * head[both]
    use_head = heads & ~feet
    out[use_head] = head[use_head]
    return WalkerPoints(walker.t_s, out, True, w, int(feet.sum()), int(heads.sum()), n_both)


def cue_variance(t_s: np.ndarray, points: np.ndarray, rows: np.ndarray,
                 half_window_s: float = 0.5) -> np.ndarray:
    """Per-row horizontal variance of one camera cue's points, from its own track.

    The cue's rows are smoothed (:func:`smooth_track`); the residuals give its relative
    noise along the viewing direction and its absolute noise across it
    (:func:`camera_noise`), and a row at distance ``rho`` gets ``(s_rel rho)^2 +
    s_across^2``.

    Args:
        t_s: (M,) row times.
        points: (M, 3) points relative to the camera centre (metres).
        rows: (M,) bool, the rows of this cue.
        half_window_s: Half window of the smoothing.

    Returns:
        (M,) variances (m^2; inf outside ``rows`` or with too few rows to measure).
    """
    out = np.full(len(t_s), np.inf)
    idx = np.flatnonzero(rows & np.isfinite(points).all(1))
    if idx.size < 5:
        return out
    s_rel, s_across = camera_noise(smooth_track(t_s[idx], points[idx], half_window_s))
    rho = np.linalg.norm(points[idx, :2], axis=1)
    out[idx] = np.maximum((s_rel * rho) ** 2 + s_across**2, 1e-6)
    return out


def crowded_fraction(tracklets: Tracklets, min_track_rows: int = 5) -> float:
    """Fraction of frames with a tracked person in which two or more tracklets are present.

    Tracklets with fewer rows than ``min_track_rows`` are ignored (as in
    :func:`walker_rows`). A calibration walk shows one person: this should be near 0.
    """
    ok = np.isfinite(tracklets.xyxy).all(1)
    if not ok.any():
        return 0.0
    tid, frame = tracklets.track_id[ok], tracklets.frame[ok]
    _, inv, counts = np.unique(tid, return_inverse=True, return_counts=True)
    long = counts[inv] >= min_track_rows
    if not long.any():
        return 0.0
    _, per_frame = np.unique(frame[long], return_counts=True)
    return float(np.mean(per_frame >= 2))


def unit_head_points(camera: CameraModel, head_xyxy: np.ndarray, undistort_width: bool = True,
                     off_axis: bool = True) -> np.ndarray:
    """Head points at unit head width, relative to the camera centre.

    The head point for a real head width ``w_r`` is ``camera.centre_world_m + w_r * q``: on
    the ray through the box centre at camera-frame depth ``f_x w_r / w_p`` (the paper's
    model), times ``sqrt(1 + x_n^2)`` with ``off_axis``.

    Args:
        camera: The camera.
        head_xyxy: (M, 4) head boxes.
        undistort_width: Measure the width ``w_p`` between the undistorted midpoints of the
            box's left and right edges (``f_x`` times their normalised distance) instead of
            in raw pixels. Barrel distortion shrinks boxes towards the image border, which
            would otherwise overestimate their depth there (a bias that is not a scale
            and so is not absorbed by ``w_r``).
        off_axis: Correct the depth for the horizontal off-axis angle ``alpha`` of the box
            centre (``x_n = tan(alpha)``, undistorted normalised x): a ball of width ``w``
            at camera-frame depth ``Z`` projects ``f_x w / (Z cos(alpha))`` wide, so
            ``Z = f_x w sqrt(1 + x_n^2) / w_p``. Heads near the left and right image
            borders look wider than the pinhole model says (about 5 % at 17 degrees off
            axis, 15 % at 30), which biases the anchor's yaw when ignored.

    Returns:
        (M, 3) ``q``; NaN rows for boxes without width.
    """
    h = np.asarray(head_xyxy, float).reshape(-1, 4)
    yc = (h[:, 1] + h[:, 3]) / 2
    uv = np.stack([(h[:, 0] + h[:, 2]) / 2, yc], 1)
    if undistort_width and camera.dist.any():
        Kinv = np.linalg.inv(camera.K)
        edges = np.stack([np.stack([h[:, 0], yc], 1), np.stack([h[:, 2], yc], 1)], 1)
        xn = camera.undistort(edges @ Kinv[:2, :2].T + Kinv[:2, 2])
        wp = camera.fx * np.linalg.norm(xn[:, 1] - xn[:, 0], axis=1)
        wp = np.where(h[:, 2] > h[:, 0], wp, 0.0)
    else:
        wp = h[:, 2] - h[:, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(wp > 0, camera.fx / wp, np.nan)
    if off_axis:
        Kinv = np.linalg.inv(camera.K)
        xn = camera.undistort(uv @ Kinv[:2, :2].T + Kinv[:2, 2])
        d = d * np.sqrt(1.0 + xn[:, 0] ** 2)
    return camera.pixel_at_depth(uv, d) - camera.centre_world_m


def interpolate_rows(t_rows: np.ndarray, values: np.ndarray, t_query: np.ndarray,
                     max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of per-row values at query times, without extrapolation.

    Args:
        t_rows: (M,) increasing row times.
        values: (M, ...) values at those times.
        t_query: (Q,) query times.
        max_gap_s: Rows further apart than this do not bracket a query.

    Returns:
        ``(out, ok)``: (Q, ...) interpolated values (NaN where not ok) and (Q,) bool.
    """
    t_rows = np.asarray(t_rows, float)
    values = np.asarray(values, float)
    t_query = np.asarray(t_query, float)
    m = len(t_rows)
    out = np.full((len(t_query),) + values.shape[1:], np.nan)
    if m == 0 or len(t_query) == 0:
        return out, np.zeros(len(t_query), bool)
    hi = np.clip(np.searchsorted(t_rows, t_query, side="left"), 0, m - 1)
    exact = t_rows[hi] == t_query
    lo = np.maximum(hi - 1, 0)
    gap = t_rows[hi] - t_rows[lo]
    inside = (t_query > t_rows[0]) & (t_query < t_rows[-1]) & (gap <= max_gap_s) & (gap > 0)
    ok = (exact | inside) & np.isfinite(t_query)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(exact, 1.0, (t_query - t_rows[lo]) / np.where(gap > 0, gap, 1.0))
    shape = (-1,) + (1,) * (values.ndim - 1)
    w = w.reshape(shape)
    val = (1.0 - w) * values[lo] + w * values[hi]
    val = np.where(np.reshape(exact, shape), values[hi], val)
    ok &= np.isfinite(val.reshape(len(t_query), -1)).all(1)
    out[ok] = val[ok]
    return out, ok


@dataclass(frozen=True)
class SmoothedTrack:
    """Result of :func:`smooth_track`.

    Attributes:
        values: (M, D) smoothed values at the row times (NaN where too few neighbours).
        leverage: (M,) variance factor of each smoothed value: ``var(smoothed) =
            leverage * var(raw noise)`` (about ``1 / n`` for ``n`` rows in the window).
        kept: (M,) bool, rows not rejected as outliers (and used by the fit).
        residual: (M, D) raw minus smoothed values.
        slope: (M, D) the local lines' slopes (time derivative of the values, per second).
    """

    values: np.ndarray
    leverage: np.ndarray
    kept: np.ndarray
    residual: np.ndarray
    slope: np.ndarray


def _window_sums(t: np.ndarray, y: np.ndarray, w: np.ndarray, half: float
                 ) -> tuple[np.ndarray, ...]:
    """Weighted sums over ``|t_j - t_i| <= half`` for every i, by cumulative sums."""
    lo = np.searchsorted(t, t - half, side="left")
    hi = np.searchsorted(t, t + half, side="right")

    def wsum(a: np.ndarray) -> np.ndarray:
        c = np.concatenate([np.zeros((1,) + a.shape[1:]), np.cumsum(a, axis=0)])
        return c[hi] - c[lo]

    return wsum(w), wsum(w * t), wsum(w * t * t), wsum(w[:, None] * y), \
        wsum((w * t)[:, None] * y)


def smooth_track(t_s: np.ndarray, values: np.ndarray, half_window_s: float = 0.5,
                 outlier_k: float = 4.0, min_rows: int = 3) -> SmoothedTrack:
    """Robust local-linear smoothing of a time series (uniform window, one reweighting).

    Each row's value is replaced by the least-squares line through the rows within
    ``half_window_s`` of it, evaluated at its time. Rows whose first-pass residual norm
    exceeds ``median + outlier_k * 1.4826 * MAD`` of the norms are then dropped and the
    smoothing repeated without them.

    Args:
        t_s: (M,) increasing times.
        values: (M, D) values.
        half_window_s: Half width of the window.
        outlier_k: Outlier threshold in robust standard deviations.
        min_rows: Fewest rows in a window for a smoothed value.

    Returns:
        The smoothed track.
    """
    t = np.asarray(t_s, float)
    y = np.asarray(values, float)
    m = len(t)
    finite = np.isfinite(y).all(1) & np.isfinite(t)
    kept = finite.copy()
    out = np.full_like(y, np.nan)
    lev = np.full(m, np.nan)
    slope = np.full_like(y, np.nan)
    if m == 0:
        return SmoothedTrack(out, lev, kept, out.copy(), slope.copy())
    t0 = float(np.nanmean(t))
    tc = t - t0
    yz = np.where(finite[:, None], y, 0.0)
    for rnd in range(2):
        w = kept.astype(float)
        s0, s1, s2, sy, sty = _window_sums(tc, yz * w[:, None], w, half_window_s)
        var_t = s2 - s1 * s1 / np.maximum(s0, 1e-12)
        with np.errstate(divide="ignore", invalid="ignore"):
            mean_t = s1 / s0
            mean_y = sy / s0[:, None]
            slope = np.where(var_t[:, None] > 1e-12,
                             (sty - s1[:, None] * mean_y) / var_t[:, None], 0.0)
            out = mean_y + slope * (tc - mean_t)[:, None]
            lev = 1.0 / s0 + np.where(var_t > 1e-12, (tc - mean_t) ** 2 / var_t, 0.0)
        bad = (s0 < min_rows) | ~finite
        out[bad] = np.nan
        lev[bad] = np.nan
        slope = np.where(bad[:, None], np.nan, slope)
        if rnd == 1:
            break
        r = np.linalg.norm(y - out, axis=1)
        ok = np.isfinite(r) & kept
        if ok.sum() < min_rows:
            break
        med = float(np.median(r[ok]))
        scale = 1.4826 * float(np.median(np.abs(r[ok] - med))) + 1e-12
        kept = kept & np.isfinite(r) & (r <= med + outlier_k * scale)
    return SmoothedTrack(values=out, leverage=lev, kept=kept, residual=y - out, slope=slope)


def walking_headings(velocity_xy: np.ndarray, min_speed: float) -> np.ndarray:
    """Unit walking directions from velocities, held over pauses.

    Args:
        velocity_xy: (M, 2) ground velocities in time order (NaN: unknown).
        min_speed: Below this speed the direction is not trusted; the last trusted one is
            held (the first trusted one before it).

    Returns:
        (M, 2) unit vectors; NaN rows when no velocity reaches ``min_speed``.
    """
    v = np.asarray(velocity_xy, float)
    sp = np.linalg.norm(v, axis=1)
    good = np.isfinite(sp) & (sp >= min_speed)
    out = np.full_like(v, np.nan)
    if not good.any():
        return out
    idx = np.where(good, np.arange(len(v)), -1)
    idx = np.maximum.accumulate(idx)
    first = int(np.argmax(good))
    idx[idx < 0] = first
    return v[idx] / sp[idx, None]


def camera_noise(smooth: SmoothedTrack) -> tuple[float, float]:
    """Per-frame noise of the raw head points, from the smoothing residuals.

    Head-width depth noise is relative (it scales with the distance), pixel noise across
    the viewing direction absolute; both are estimated as ``1.4826 MAD / sqrt(1 -
    leverage)`` over the kept rows, in unit-head-width coordinates.

    Args:
        smooth: :func:`smooth_track` of the unit-head-width points.

    Returns:
        ``(s_rel, s_across)``: relative standard deviation along the horizontal viewing
        direction and absolute one across it (unit-head-width metres; multiply by ``w_r``).
    """
    ok = np.isfinite(smooth.values).all(1) & np.isfinite(smooth.leverage) & smooth.kept
    if ok.sum() < 3:
        return 0.0, 0.0
    v = smooth.values[ok, :2]
    res = smooth.residual[ok, :2]
    lev = np.clip(smooth.leverage[ok], 0.0, 0.95)
    rho = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    a = v / rho[:, None]
    scale = 1.0 / np.sqrt(1.0 - lev)
    e_along = np.sum(res * a, 1) / rho * scale
    e_across = (res[:, 0] * a[:, 1] - res[:, 1] * a[:, 0]) * scale

    def robust_sd(e: np.ndarray) -> float:
        return float(1.4826 * np.median(np.abs(e - np.median(e))))

    return robust_sd(e_along), robust_sd(e_across)


def unit_covariances(values: np.ndarray, leverage: np.ndarray, s_rel: float,
                     s_across: float) -> np.ndarray:
    """Ground-plane covariances of smoothed unit-head-width points.

    Args:
        values: (M, 3) smoothed unit-head-width points (relative to the camera centre).
        leverage: (M,) their leverages (:class:`SmoothedTrack`).
        s_rel: Relative raw noise along the viewing direction (:func:`camera_noise`).
        s_across: Absolute raw noise across it, unit-head-width metres.

    Returns:
        (M, 2, 2) covariances in unit-head-width metres squared (multiply by ``w_r^2``).
    """
    v = np.asarray(values, float)[:, :2]
    rho = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    a = v / rho[:, None]
    b = np.stack([-a[:, 1], a[:, 0]], 1)
    lev = np.clip(np.asarray(leverage, float), 0.0, 1.0)
    var_a = lev * (s_rel * rho) ** 2
    var_b = lev * s_across**2
    return (var_a[:, None, None] * a[:, :, None] * a[:, None, :]
            + var_b[:, None, None] * b[:, :, None] * b[:, None, :])
