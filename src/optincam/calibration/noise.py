"""NLoS-aware tuning of the UKF observation noise R_LoS / R_NLoS by CMA-ES (paper Eq. 9).

The paper minimises ``tr(R_LoS) + tr(R_NLoS)`` subject to ``D(p_cam_t, p_uwb_t) < d_th`` at
every calibration moment, ``D`` the Mahalanobis distance and ``p_uwb`` the UKF's filtered
position (run with the NLoS switching of Eq. 7). Taken literally the constraint is
infeasible as soon as one moment is off (a camera glitch, a turn the constant-velocity
model lags), so it is relaxed here to a penalty, exactly:

    J(R) = tr(R_LoS) + tr(R_NLoS) + penalty_weight * P(R)
    P(R) = (1 / n) * sum over the n moments, except the ceil(allowed * n) largest,
           of max(0, D_t - d_th)

with ``allowed = allowed_violation_fraction``: a chance constraint (at most that fraction
of moments may exceed ``d_th``), with a hinge that shows the optimiser how far it is from
feasibility. The traces are in metres squared at the walk's median range ``r``
(``tr(R) = var_range + r^2 (var_azimuth + var_elevation)``), where the paper adds m^2 and
rad^2: in those mixed units an angle's variance is ``r^2`` (about 40 at 6 m) times cheaper
than the position error it causes, and the tuner inflated the azimuth noise to 12-24
degrees on walks whose pose fit measured 3.7 degrees (validation_crowds v05), after which
the matcher never became confident of the tag's carrier in 20-person crowds.

Moments: every camera frame with a head position (the walker's head point at the fitted
head width, compared in the ground plane as the matcher does) at which the UKF has a state:
the UKF outputs are interpolated to the frame time with
:func:`optincam.matching.costs.moment_distances` (position and covariance linearly; no
extrapolation), and ``D`` uses the UKF's xy covariance plus the camera position's
covariance. No moment is excluded for uncertainty (``u_th`` is not applied here: the
optimiser must not satisfy the constraint by making every moment "uncertain").

Search space: the log-variances of the diagonal of R_LoS and R_NLoS (6-D; 3-D with no NLoS
detector, when R_NLoS is never used and keeps its default), inside fixed bounds, by CMA-ES
(``cmaes.CMA``) seeded from the caller's generator, with a fixed evaluation budget. Each
evaluation is one run of :func:`optincam.uwb.tracker.track_tags` over the walk (the NLoS
detector's probabilities are computed once and replayed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from optincam.io.calibration import Calibration, UkfNoise
from optincam.io.tables import UwbReadings

__all__ = ["NoiseTuningConfig", "NoiseTuningResult", "ReplayNlos", "evaluate_noise",
           "moment_distances_for", "tune_noise"]


@dataclass(frozen=True)
class NoiseTuningConfig:
    """Settings of the R tuning.

    Attributes:
        d_th: Mahalanobis threshold of the constraint (paper: 1.0).
        penalty_weight: Weight of the hinge penalty (default 10).
        allowed_violation_fraction: Fraction of moments exempt from the penalty (the
            largest distances; default 0.05).
        budget: CMA-ES evaluations (default 160: about 18 generations of 9; the objective
            is within a few percent of a 400-evaluation run).
        sigma0: Initial CMA-ES step in natural-log units of variance (default 1.0).
        range_sd_bounds_m: Bounds of the range standard deviations (default 0.02-3 m).
        angle_sd_bounds_deg: Bounds of the angle standard deviations (default 1-60 deg; the
            trace objective pushes a variance that barely moves the ground track, such as
            the elevation's, to its lower bound, so the bound is a plausible best case).
        max_interp_gap_s: UKF outputs further apart than this do not bracket a moment.
        trace_range_m: The range at which the angles' variances are put into metres in the
            trace (default None: the median range of the walk's readings).
        no_moment_cost: Objective of a candidate that leaves no moment to compare (a large
            number, so such candidates lose).
    """

    d_th: float = 1.0
    penalty_weight: float = 10.0
    allowed_violation_fraction: float = 0.05
    budget: int = 160
    sigma0: float = 1.0
    range_sd_bounds_m: tuple[float, float] = (0.02, 3.0)
    angle_sd_bounds_deg: tuple[float, float] = (1.0, 60.0)
    max_interp_gap_s: float = 1.0
    no_moment_cost: float = 1e6
    trace_range_m: float | None = None

    def __post_init__(self) -> None:
        if not self.d_th > 0:
            raise ValueError(f"d_th must be positive, got {self.d_th}")
        if not 0.0 <= self.allowed_violation_fraction < 1.0:
            raise ValueError("allowed_violation_fraction must be in [0, 1)")
        if self.budget < 1:
            raise ValueError(f"budget must be >= 1, got {self.budget}")
        for name in ("range_sd_bounds_m", "angle_sd_bounds_deg"):
            lo, hi = getattr(self, name)
            if not 0 < lo < hi:
                raise ValueError(f"{name} must be 0 < lo < hi, got {(lo, hi)}")

    def log_bounds(self, dims: int) -> np.ndarray:
        """(dims, 2) bounds of the log-variances (range, azimuth, elevation per R)."""
        r = np.log(np.square(self.range_sd_bounds_m))
        a = np.log(np.square(np.radians(self.angle_sd_bounds_deg)))
        return np.array([r, a, a] * (dims // 3))


class ReplayNlos:
    """An NLoS "detector" that replays precomputed probabilities (one per reading).

    Lets every tuning pass reuse the real detector's output without re-running it.

    Attributes:
        proba: (N,) probabilities, in the readings' row order.
        threshold: Decision threshold (the real detector's).
        feature_names: Empty: no feature columns are needed.
    """

    def __init__(self, proba: np.ndarray, threshold: float = 0.5) -> None:
        self.proba = np.asarray(proba, float).reshape(-1)
        self.threshold = float(threshold)
        self.feature_names: list[str] = []

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """(N,) the stored probabilities (``features`` must have N rows)."""
        n = np.asarray(features).shape[0]
        if n != self.proba.shape[0]:
            raise ValueError(f"ReplayNlos holds {self.proba.shape[0]} probabilities, "
                             f"asked for {n}")
        return self.proba


@dataclass(frozen=True)
class NoiseTuningResult:
    """Outcome of :func:`tune_noise`.

    Attributes:
        ukf: The tuned noise (R_LoS, R_NLoS; process noise unchanged).
        objective: J of the tuned noise.
        trace: ``tr(R_LoS) + tr(R_NLoS)`` (only R_LoS without a detector).
        penalty: P of the tuned noise.
        distances: (n,) the moments' Mahalanobis distances under the tuned noise.
        violation_fraction: Fraction of moments with ``D > d_th``.
        n_evaluations: UKF passes run.
        initial_objective: J of the starting noise.
        tuned_nlos: Whether R_NLoS was tuned (a detector was given).
    """

    ukf: UkfNoise
    objective: float
    trace: float
    penalty: float
    distances: np.ndarray
    violation_fraction: float
    n_evaluations: int
    initial_objective: float
    tuned_nlos: bool


def moment_distances_for(readings: UwbReadings, calibration: Calibration,
                         cam_t: np.ndarray, cam_xy: np.ndarray, cam_cov: np.ndarray,
                         nlos: object | None = None, tracker_config: object | None = None,
                         max_interp_gap_s: float = 1.0) -> np.ndarray:
    """Mahalanobis distances between the camera positions and the UKF track of one tag.

    Args:
        readings: The walk's readings (one tag).
        calibration: Calibration with the noise to evaluate.
        cam_t: (M,) camera moment times (camera clock).
        cam_xy: (M, 2) camera ground positions.
        cam_cov: (M, 2, 2) their covariances.
        nlos: NLoS detector for the tracker, or None.
        tracker_config: :class:`~optincam.uwb.tracker.UwbTrackerConfig` or None.
        max_interp_gap_s: See :func:`optincam.matching.costs.interpolate_states`.

    Returns:
        (M,) distances, NaN where the UKF has no state.
    """
    from optincam.matching.costs import moment_distances, tag_arrays
    from optincam.uwb.tracker import track_tags

    tracks = track_tags(readings, calibration, tracker_config, nlos=nlos)  # type: ignore[arg-type]
    if len(tracks) == 0:
        return np.full(len(cam_t), np.nan)
    t, xy, cov, _ = tag_arrays(tracks, str(tracks.tag_id[0]))
    return moment_distances(t, xy, cov, cam_t, cam_xy, cam_cov, u_th=np.inf,
                            max_gap_s=max_interp_gap_s)


def _penalty(d: np.ndarray, cfg: NoiseTuningConfig) -> tuple[float, float]:
    """(P, violation fraction) of finite distances ``d``."""
    n = d.size
    hinge = np.sort(np.maximum(d - cfg.d_th, 0.0))
    exempt = math.ceil(cfg.allowed_violation_fraction * n)
    kept = hinge[: n - exempt] if exempt else hinge
    return float(kept.sum() / n), float(np.mean(d > cfg.d_th))


def _trace_range(readings: UwbReadings, config: NoiseTuningConfig) -> float:
    if config.trace_range_m is not None:
        return float(config.trace_range_m)
    r = readings.range_m[np.isfinite(readings.range_m)]
    return float(np.median(r)) if r.size else 1.0


def evaluate_noise(ukf: UkfNoise, readings: UwbReadings, calibration: Calibration,
                   cam_t: np.ndarray, cam_xy: np.ndarray, cam_cov: np.ndarray,
                   nlos: object | None, config: NoiseTuningConfig = NoiseTuningConfig(),
                   tracker_config: object | None = None) -> tuple[float, float, float,
                                                                  np.ndarray]:
    """The objective J of one noise setting.

    Args:
        ukf: The noise to evaluate.
        readings, calibration, cam_t, cam_xy, cam_cov, nlos, tracker_config: As
            :func:`moment_distances_for`.
        config: Tuning settings (``d_th``, penalty).

    Returns:
        ``(J, trace, P, distances)``; the distances (n,) are the finite ones.
    """
    d = moment_distances_for(readings, calibration.with_(ukf=ukf), cam_t, cam_xy, cam_cov,
                             nlos, tracker_config, config.max_interp_gap_s)
    d = d[np.isfinite(d)]
    r = _trace_range(readings, config)
    w = np.array([1.0, r * r, r * r])
    trace = float(w @ np.asarray(ukf.R_los)
                  + (w @ np.asarray(ukf.R_nlos) if nlos is not None else 0.0))
    if d.size == 0:
        return config.no_moment_cost, trace, math.inf, d
    pen, _ = _penalty(d, config)
    return trace + config.penalty_weight * pen, trace, pen, d


def tune_noise(readings: UwbReadings, calibration: Calibration, cam_t: np.ndarray,
               cam_xy: np.ndarray, cam_cov: np.ndarray, nlos: object | None,
               config: NoiseTuningConfig = NoiseTuningConfig(),
               rng: np.random.Generator | None = None,
               tracker_config: object | None = None,
               floor_sd: tuple[np.ndarray, np.ndarray] | None = None) -> NoiseTuningResult:
    """Tune R_LoS (and R_NLoS with a detector) by CMA-ES (see the module docstring).

    Args:
        readings: The walk's readings (one tag, UWB clock).
        calibration: Pose, tag height, clock offset and the starting noise
            (``calibration.ukf``).
        cam_t: (M,) camera moment times (camera clock).
        cam_xy: (M, 2) camera ground positions of the walker.
        cam_cov: (M, 2, 2) their covariances.
        nlos: The NLoS detector (its probabilities are computed once), or None.
        config: Tuning settings.
        rng: Seeds CMA-ES.
        tracker_config: Tracker settings (:class:`~optincam.uwb.tracker.UwbTrackerConfig`).
        floor_sd: ``(los (3,), nlos (3,))`` standard deviations (range m, azimuth rad,
            elevation rad) the readings themselves were measured to have (the pose fit's
            inliers and outliers): R is never tuned below them. The paper's objective
            rewards small variances wherever they barely move the ground track (the
            elevation's above all: tuned to 1.5 degrees where the walk's readings scatter
            by 5 and NLoS ones by 14, validation_crowds), which then lets those readings
            move the tag's height and through it its ground position. None: the config's
            bounds only.

    Returns:
        The tuned noise and its diagnostics.
    """
    from cmaes import CMA

    rng = np.random.default_rng() if rng is None else rng
    replay = None
    if nlos is not None:
        names = getattr(nlos, "feature_names", None)
        X, _ = readings.feature_matrix(None if names is None else list(names))
        p = np.asarray(nlos.predict_proba(X), float).reshape(-1)  # type: ignore[attr-defined]
        replay = ReplayNlos(p, float(getattr(nlos, "threshold", 0.5)))
    dims = 6 if replay is not None else 3
    base = calibration.ukf
    bounds = config.log_bounds(dims)
    if floor_sd is not None:
        lo = np.log(np.square(np.r_[floor_sd[0], floor_sd[1]][:dims]))
        bounds[:, 0] = np.minimum(np.maximum(bounds[:, 0], lo), bounds[:, 1] - 1e-3)
    x0 = np.log(np.r_[base.R_los, base.R_nlos][:dims])
    x0 = np.clip(x0, bounds[:, 0] + 1e-6, bounds[:, 1] - 1e-6)

    def noise_of(x: np.ndarray) -> UkfNoise:
        v = np.exp(np.clip(x, bounds[:, 0], bounds[:, 1]))
        if dims == 6:
            return replace(base, R_los=tuple(v[:3]), R_nlos=tuple(v[3:]))
        return replace(base, R_los=tuple(v[:3]))

    def objective(x: np.ndarray) -> float:
        return evaluate_noise(noise_of(x), readings, calibration, cam_t, cam_xy, cam_cov,
                              replay, config, tracker_config)[0]

    f0 = objective(x0)
    best_x, best_f = x0.copy(), f0
    n_eval = 1
    opt = CMA(mean=x0.copy(), sigma=config.sigma0, bounds=bounds,
              seed=int(rng.integers(0, 2**31 - 1)))
    while n_eval < config.budget:
        sols = []
        for _ in range(opt.population_size):
            x = opt.ask()
            f = objective(x)
            n_eval += 1
            sols.append((x, f))
            if f < best_f:
                best_x, best_f = x.copy(), f
        opt.tell(sols)
        if opt.should_stop():
            break
    ukf = noise_of(best_x)
    J, trace, pen, d = evaluate_noise(ukf, readings, calibration, cam_t, cam_xy, cam_cov,
                                      replay, config, tracker_config)
    viol = float(np.mean(d > config.d_th)) if d.size else math.nan
    return NoiseTuningResult(ukf=ukf, objective=J, trace=trace, penalty=pen, distances=d,
                             violation_fraction=viol, n_evaluations=n_eval + 1,
                             initial_objective=f0, tuned_nlos=dims == 6)
