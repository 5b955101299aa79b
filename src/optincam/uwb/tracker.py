"""UWB tag tracking (paper Sec. III-A and IV-B): readings -> filtered tag tracks.

:class:`TagTracker` is the causal, stateful tracker for online use; :func:`track_tags` runs
it once over a whole recording. Both filter every tag with the batched UKF of
:mod:`optincam.uwb.ukf`, vectorised across tags: the readings of a call are sorted by time
and the ``k``-th reading of every tag is processed in step ``k`` (tags are independent, so
this is exactly the per-tag filter, with one numpy pass per step for all tags).

Per reading (in time order, per tag):

* **failed round** (no finite range, or a range < 0 or > ``max_range_m``): no update;
  the row carries the state predicted to the reading's time (not committed), ``used=0``.
* **range-only** (range but no finite angles, or ``|elevation| > 90 deg``): 1-D update.
* **full** reading: 3-D update with the reading's own R.
* Observation noise per reading (paper Eq. 7): without a detector ``R_LoS``; with one,
  ``"hard"``: ``R_NLoS`` where the detector decides NLoS (``p >= threshold``), else
  ``R_LoS``; ``"soft"``: ``R = p R_NLoS + (1 - p) R_LoS`` with the NLoS probability p.
* **Tracks** start at a tag's first valid reading (and again after the track ended) by
  inverse polar: position ``polar_to_world(z)`` with covariance ``J R J^T`` (J the Jacobian
  of the inverse map, R the reading's noise), velocity 0 with variance
  ``init_velocity_var``. The height is then pulled toward ``calibration.tag_height_m``: the
  initial Gaussian is conditioned on the prior ``z ~ N(tag_height_m, height_var)`` (a
  Kalman update of the whole position, so x, y move consistently with the correlation).
  A range-only first reading starts on the boresight (``range_only_to_world`` at the tag
  height, azimuth 0) with an azimuth standard deviation of ``range_only_azimuth_sd_rad``.
  A track ends when no reading was used for more than ``max_silence_s``; the next valid
  reading starts a new one (``segment`` counts them per tag).
* **Gating** (optional, off by default as in the paper): with ``gate_probability`` set,
  an update whose squared innovation Mahalanobis distance exceeds the chi-square quantile
  (1 or 3 degrees of freedom) is rejected (row as a failed round, ``used=0``); after
  ``max_consecutive_gated`` rejections in a row the track restarts from the reading.

Output rows (:class:`~optincam.io.tables.TagTracks`, one per processed reading that has a
state, in time order): ``t_s`` on the camera clock (``t_uwb + clock_offset_s``),
``xyz_world_m``, ``cov_xy_m2``, ``nlos`` (detector decision, 0 without a detector) and the
extra columns ``vx_mps``, ``vy_mps``, ``nlos_prob`` (NaN without a detector), ``used``
(0/1), ``cov_max_eig_m2`` (largest eigenvalue of the xy covariance), ``cov_zz``,
``segment`` (track number of the tag, from 0), ``reading_index`` (row of the input
readings) and ``nis`` (the update's squared innovation Mahalanobis distance; NaN where
the reading was not used). :func:`track_tags` also adds the Rauch-Tung-Striebel smoothed
states (``x_smooth_m``, ``y_smooth_m``, ``cov_smooth_xx``, ``cov_smooth_xy``,
``cov_smooth_yy``, ``smooth_lag_s``; :mod:`optincam.uwb.smoother`) unless
``smoother="none"``; the spec columns are the filtered states either way.

Beyond the paper (both off by default): ``adaptive_noise`` scales each tag's R up where its
innovations say R is too small (``optincam run`` turns it on), and ``nlos_range_bias_m``
subtracts an expected NLoS excess range.

Readings of a tag without a live track (failed rounds before its first valid reading or
after its track ended) have no state: they are counted
(``n_without_track``) and dropped, or, with ``keep_stateless_rows``, returned with NaN
state and covariance, ``cov_max_eig_m2 = inf`` and ``segment = -1``; with it a duplicate
reading (a second reading of a tag at a time already seen) also gets such a row, after the
first, so that every reading has one row.

Limitation: a long run of range-only readings leaves the direction across the range
unobserved; the covariance then grows (visible in ``cov_max_eig_m2``) and the mean drifts
toward the anchor (the Gaussian mean of a spread-out ring lies inside it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from optincam.io.tables import TagTracks, UwbReadings
from optincam.uwb.smoother import FilterHistory, smooth_history
from optincam.uwb.ukf import STATE_DIM, BatchUkf, UkfUpdate, make_pd

if TYPE_CHECKING:
    from optincam.io.calibration import Calibration
    from optincam.uwb.nlos import NlosClassifier

__all__ = [
    "TagTracker",
    "TrackingReport",
    "UwbTrackerConfig",
    "add_smoothed_columns",
    "raw_inversion",
    "track_tags",
    "track_tags_with_report",
]

_POS = np.array([0, 2, 4])
_EYE3 = np.eye(3)
#: Medians of the chi-square distribution with 1 and 3 degrees of freedom.
_CHI2_MEDIAN = {1: 0.454936, 3: 2.365974}
_EXTRA_COLUMNS = ("vx_mps", "vy_mps", "nlos_prob", "used", "cov_max_eig_m2", "cov_zz",
                  "segment", "reading_index", "nis")
#: Extra columns of the smoothed states (see :func:`add_smoothed_columns`).
SMOOTH_COLUMNS = ("x_smooth_m", "y_smooth_m", "cov_smooth_xx", "cov_smooth_xy",
                  "cov_smooth_yy", "smooth_lag_s")
#: The same for the second, longer fixed lag (``UwbTrackerConfig.refine_lag_s``).
REFINED_COLUMNS = ("x_refined_m", "y_refined_m", "cov_refined_xx", "cov_refined_xy",
                   "cov_refined_yy", "refined_lag_s")


@dataclass(frozen=True)
class UwbTrackerConfig:
    """Settings of the UWB tag tracker (noise variances come from the calibration).

    Attributes:
        alpha: Merwe sigma-point spread (default 1.0; see :mod:`optincam.uwb.ukf`).
        beta: Merwe beta (default 2.0, Gaussian).
        kappa: Merwe kappa (default 0.0).
        sigma_mode: ``"redraw"`` (filterpy 2.0.0 semantics, default) or ``"propagate"``
            (filterpy 1.4.5).
        height_ref_dt_s: Period that ``calibration.ukf.height_var`` refers to (default
            0.2 s, the paper's UWB period): ``q_z = height_var * dt / height_ref_dt_s``;
            None: ``height_var`` per step whatever the step.
        max_silence_s: A track ends after this long without a used reading (default 2.0 s).
        nlos_mode: ``"hard"`` (paper Eq. 7, default) or ``"soft"`` (probability-weighted R).
        gate_probability: Innovation gate as a chi-square probability (e.g. 0.9999), or
            None (default) for no gating.
        max_consecutive_gated: Gated readings in a row after which the track restarts from
            the reading (default 5).
        max_range_m: Ranges above this are implausible and treated as failed rounds
            (default 200 m).
        init_velocity_var: Variance of each initial velocity component (default 1.0
            (m/s)^2: walking speeds).
        range_only_azimuth_sd_rad: Azimuth standard deviation of a track started from a
            range-only reading (default 45 degrees).
        pull_height: Condition the initial height on ``tag_height_m`` (default True).
        keep_stateless_rows: Also return a row, with NaN state, for every reading that
            has no state of its own: readings of tags without a live track and duplicate
            readings (a tag's second reading at a time already seen). With it the tracker
            returns one row per reading (``tag_tracks.csv``; ``optincam run`` sets it).
            Default False: such readings are counted and get no row. Online, a reading
            older than what an earlier call processed is *late* (even where it repeats
            one): no state either, a row only with this.
        smoother: ``"rts"`` (default): :func:`track_tags` also returns the
            Rauch-Tung-Striebel smoothed states as extra columns (``x_smooth_m``,
            ``y_smooth_m``, ``cov_smooth_xx``, ``cov_smooth_xy``, ``cov_smooth_yy``,
            ``smooth_lag_s``; NaN on rows that did not update the filter; see
            :mod:`optincam.uwb.smoother`); ``"none"``: filtered states only. The spec
            columns are the filtered states either way.
        smoother_lag_s: None (default): full smoothing over each track (offline); a number:
            fixed-lag smoothing, each state smoothed with the readings up to this many
            seconds after it (online with an output delay).
        refine_lag_s: None (default): nothing more; a number: also fixed-lag smoothed
            states with this lag, as the extra :data:`REFINED_COLUMNS` (online, the
            matcher replaces each moment's distance by the refined one once it is
            known; see ``OnlineMatcher``).
        adaptive_noise: Scale each tag's R_LoS and R_NLoS (separately, by the detector's
            decision) up where its innovations are larger than R says: after every update
            the scale moves by a factor ``exp(+-adaptive_rate)`` towards the point where
            the squared innovation Mahalanobis distance exceeds the chi-square median half
            of the time (a stochastic approximation of that median; causal). The scale is
            never below 1 (never more confident than the calibration) nor above
            ``adaptive_max``.
        adaptive_rate: Step of the log scale per update.
        adaptive_max: Largest scale.
        robust_probability: A heavy-tailed update: a reading whose squared innovation
            Mahalanobis distance exceeds this chi-square quantile (1 or 3 degrees of
            freedom) updates with its R scaled by the distance over the quantile (Huber's
            weight: its pull on the state then grows only as the square root of its
            distance, where a Gaussian update follows it all the way), or None (default)
            for the Gaussian update. Unlike the gate it never ignores a reading, so a
            track cannot lose its tag by rejecting it.
        nlos_range_bias_m: Expected excess range of an NLoS reading (the first path is
            delayed, never advanced), subtracted from readings the detector calls NLoS
            (weighted by the probability in ``"soft"`` mode); default None: the
            calibration's (``ukf.nlos_range_bias_m``, measured by ``optincam calibrate``);
            a number overrides it (0: none, as the paper). Needs a detector.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0
    sigma_mode: Literal["redraw", "propagate"] = "redraw"
    height_ref_dt_s: float | None = 0.2
    max_silence_s: float = 2.0
    nlos_mode: Literal["hard", "soft"] = "hard"
    gate_probability: float | None = None
    max_consecutive_gated: int = 5
    max_range_m: float = 200.0
    init_velocity_var: float = 1.0
    range_only_azimuth_sd_rad: float = math.radians(45.0)
    pull_height: bool = True
    keep_stateless_rows: bool = False
    smoother: Literal["rts", "none"] = "rts"
    smoother_lag_s: float | None = None
    refine_lag_s: float | None = None
    nlos_range_bias_m: float | None = None
    robust_probability: float | None = None
    adaptive_noise: bool = False
    adaptive_rate: float = 0.1
    adaptive_max: float = 100.0

    def __post_init__(self) -> None:
        if self.smoother not in ("rts", "none"):
            raise ValueError(f"smoother must be 'rts' or 'none', got {self.smoother!r}")
        if self.smoother_lag_s is not None and not float(self.smoother_lag_s) >= 0:
            raise ValueError(f"smoother_lag_s must be >= 0 or None, got {self.smoother_lag_s}")
        if self.refine_lag_s is not None and not (math.isfinite(float(self.refine_lag_s))
                                                  and float(self.refine_lag_s) >= 0):
            raise ValueError(f"refine_lag_s must be finite and >= 0 or None, got "
                             f"{self.refine_lag_s}")
        if self.sigma_mode not in ("redraw", "propagate"):
            raise ValueError(f"sigma_mode must be 'redraw' or 'propagate', got "
                             f"{self.sigma_mode!r}")
        if self.nlos_mode not in ("hard", "soft"):
            raise ValueError(f"nlos_mode must be 'hard' or 'soft', got {self.nlos_mode!r}")
        for name in ("max_silence_s", "max_range_m", "init_velocity_var",
                     "range_only_azimuth_sd_rad"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        if self.height_ref_dt_s is not None and not self.height_ref_dt_s > 0:
            raise ValueError(f"height_ref_dt_s must be positive or None, got "
                             f"{self.height_ref_dt_s}")
        if self.robust_probability is not None and not 0.0 < self.robust_probability < 1.0:
            raise ValueError(f"robust_probability must be in (0, 1) or None, got "
                             f"{self.robust_probability}")
        if self.gate_probability is not None and not 0.0 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1) or None, got "
                             f"{self.gate_probability}")
        if int(self.max_consecutive_gated) < 1:
            raise ValueError("max_consecutive_gated must be >= 1")
        n = 5
        if not self.alpha**2 * (n + self.kappa) > 0:
            raise ValueError("sigma-point parameters give n + lambda <= 0")


@dataclass(frozen=True)
class TrackingReport:
    """Counts of what the tracker did (cumulative over a :class:`TagTracker`'s updates).

    Attributes:
        n_readings: Readings given.
        n_rows: Rows returned.
        n_without_track: Processed readings of tags without a live track (failed rounds
            before a track started or after it ended); dropped unless
            ``keep_stateless_rows``.
        n_used: Readings that updated a filter (including track starts).
        n_range_only: Of these, range-only updates (or starts).
        n_failed: Failed rounds (no finite range).
        n_implausible_range: Finite ranges < 0 or > ``max_range_m`` (treated as failed).
        n_invalid_time: Readings with a non-finite time (dropped: no row).
        n_duplicates: Readings of a tag at a time already seen (later ones not used; no
            row unless ``keep_stateless_rows``).
        n_out_of_order: Readings older than an earlier reading of the same tag (in the
            input, or processed by an earlier call); sorted before filtering.
        n_late: Readings older than what the tracker had already processed in an earlier
            call (online use; not used, and without a state of their own: no row unless
            ``keep_stateless_rows``).
        n_gated: Updates rejected by the innovation gate.
        n_rejected_numeric: Updates rejected because they were not finite.
        n_tracks_started: Tracks started (incl. restarts after silence or gating).
        n_tracks_ended: Tracks ended by silence.
        n_nlos: Readings the detector decided NLoS.
        n_tags: Distinct tags seen.
    """

    n_readings: int = 0
    n_rows: int = 0
    n_without_track: int = 0
    n_used: int = 0
    n_range_only: int = 0
    n_failed: int = 0
    n_implausible_range: int = 0
    n_invalid_time: int = 0
    n_duplicates: int = 0
    n_out_of_order: int = 0
    n_late: int = 0
    n_gated: int = 0
    n_rejected_numeric: int = 0
    n_tracks_started: int = 0
    n_tracks_ended: int = 0
    n_nlos: int = 0
    n_tags: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return {f.name: int(getattr(self, f.name)) for f in fields(self)}


# --------------------------------------------------------------------------- helpers


def _polar_jacobian_world(anchor_rot: np.ndarray, r: np.ndarray, az: np.ndarray,
                          el: np.ndarray) -> np.ndarray:
    """(B, 3, 3) d world / d (range, azimuth, elevation) at the given polar points."""
    ca, sa, ce, se = np.cos(az), np.sin(az), np.cos(el), np.sin(el)
    J = np.empty(r.shape + (3, 3))
    J[:, 0, 0], J[:, 1, 0], J[:, 2, 0] = ce * ca, ce * sa, se
    J[:, 0, 1], J[:, 1, 1], J[:, 2, 1] = -r * ce * sa, r * ce * ca, 0.0
    J[:, 0, 2], J[:, 1, 2], J[:, 2, 2] = -r * se * ca, -r * se * sa, r * ce
    return anchor_rot @ J


def _max_eig_2x2(C: np.ndarray) -> np.ndarray:
    """(N,) largest eigenvalue of (N, 2, 2) symmetric matrices (inf where not finite)."""
    a, b, c = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
    with np.errstate(invalid="ignore", over="ignore"):
        e = 0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b)
    return np.where(np.isfinite(e), e, np.inf)


def _empty_tracks() -> TagTracks:
    t = TagTracks.empty()
    return TagTracks(t.t_s, t.tag_id, t.xyz_world_m, t.cov_xy_m2, t.nlos,
                     extra={k: np.zeros(0) for k in _EXTRA_COLUMNS})


def _nlos_probability(readings: UwbReadings, nlos: NlosClassifier | None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(p (N,), decision (N,) bool) of the detector; NaN / False without one."""
    n = len(readings)
    if nlos is None:
        return np.full(n, np.nan), np.zeros(n, dtype=bool)
    names = getattr(nlos, "feature_names", None)
    names = sorted(readings.features) if names is None else list(names)
    missing = [k for k in names if k not in readings.features]
    if missing:
        raise ValueError(
            f"the NLoS detector needs feature column(s) {', '.join(map(repr, missing))} "
            f"that the UWB readings lack (available: "
            f"{', '.join(sorted(readings.features)) or 'none'})")
    X = (np.column_stack([readings.features[k] for k in names]) if names
         else np.zeros((n, 0)))
    if n == 0:
        return np.zeros(0), np.zeros(0, dtype=bool)
    p = np.asarray(nlos.predict_proba(X), dtype=float).reshape(-1)
    if p.shape[0] != n:
        raise ValueError(f"NLoS detector returned {p.shape[0]} probabilities for {n} readings")
    p = np.where(np.isfinite(p), np.clip(p, 0.0, 1.0), np.nan)
    threshold = float(getattr(nlos, "threshold", 0.5))
    with np.errstate(invalid="ignore"):
        g = p >= threshold
    return p, g


# --------------------------------------------------------------------------- the tracker


class TagTracker:
    """Causal, stateful multi-tag UWB tracker (see the module docstring).

    Args:
        calibration: Anchor pose, tag height, clock offset and UKF noise.
        config: Tracker settings.
        nlos: NLoS detector (``predict_proba((N, F)) -> (N,)``; ``feature_names`` and
            ``threshold`` attributes are used when present), or None for ``R_LoS``
            throughout.

    Attributes:
        ukf: The batched filter.
        report: Cumulative :class:`TrackingReport`.
    """

    def __init__(self, calibration: Calibration, config: UwbTrackerConfig | None = None,
                 nlos: NlosClassifier | None = None, record_history: bool = False) -> None:
        self.calibration = calibration
        self.record_history = bool(record_history)
        self.config = UwbTrackerConfig() if config is None else config
        self.nlos = nlos
        c, u = self.config, calibration.ukf
        self.ukf = BatchUkf(calibration.anchor, u.velocity_var, u.height_var, c.alpha, c.beta,
                            c.kappa, c.height_ref_dt_s, c.sigma_mode)
        self._R_los = np.asarray(u.R_los, dtype=float)
        self._R_nlos = np.asarray(u.R_nlos, dtype=float)
        self._gate: dict[int, float] = {}
        self._huber: dict[int, float] = {}
        from scipy.stats import chi2

        if c.gate_probability is not None:
            self._gate = {m: float(chi2.ppf(c.gate_probability, m)) for m in (1, 3)}
        if c.robust_probability is not None:
            self._huber = {m: float(chi2.ppf(c.robust_probability, m)) for m in (1, 3)}
        self.reset()

    # ----------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget all tags, tracks and counts."""
        self._index: dict[str, int] = {}
        self._x = np.zeros((0, STATE_DIM))
        self._P = np.zeros((0, STATE_DIM, STATE_DIM))
        self._t_upd = np.zeros(0)
        self._t_seen = np.zeros(0)
        self._active = np.zeros(0, dtype=bool)
        self._segment = np.zeros(0, dtype=np.int64)
        self._n_gated = np.zeros(0, dtype=np.int64)
        self._alpha = np.ones((0, 2))  # adaptive R scale per tag, (LoS, NLoS)
        self._counts = TrackingReport().as_dict()
        self._history: list[FilterHistory] = []

    @property
    def report(self) -> TrackingReport:
        """Counts so far."""
        return TrackingReport(**self._counts)

    def history(self) -> FilterHistory:
        """The recorded filter moments of all rows returned so far (in the order returned;
        empty unless ``record_history``)."""
        return FilterHistory.concat(self._history)

    def take_history(self) -> FilterHistory:
        """The moments recorded since the last call (or the start), which the tracker
        then forgets: a long-running tracker keeps no history of its own (``optincam
        live`` keeps the window it smooths over)."""
        out = FilterHistory.concat(self._history)
        self._history = []
        return out

    def state(self, tag_id: str) -> tuple[np.ndarray, np.ndarray, float] | None:
        """The current filter state of a tag: ``(x (5,), P (5, 5), t_uwb_s)`` of its last
        used reading (copies), or None when the tag has no live track."""
        i = self._index.get(str(tag_id))
        if i is None or not self._active[i]:
            return None
        return self._x[i].copy(), self._P[i].copy(), float(self._t_upd[i])

    def _tag_indices(self, tags: np.ndarray) -> np.ndarray:
        uniq, inv = np.unique(tags.astype(str), return_inverse=True)
        new = [u for u in uniq.tolist() if u not in self._index]
        if new:
            for u in new:
                self._index[u] = len(self._index)
            k = len(new)
            self._x = np.concatenate([self._x, np.full((k, STATE_DIM), np.nan)])
            self._P = np.concatenate([self._P, np.full((k, STATE_DIM, STATE_DIM), np.nan)])
            self._t_upd = np.concatenate([self._t_upd, np.full(k, -np.inf)])
            self._t_seen = np.concatenate([self._t_seen, np.full(k, -np.inf)])
            self._active = np.concatenate([self._active, np.zeros(k, bool)])
            self._segment = np.concatenate([self._segment, np.full(k, -1, np.int64)])
            self._n_gated = np.concatenate([self._n_gated, np.zeros(k, np.int64)])
            self._alpha = np.concatenate([self._alpha, np.ones((k, 2))])
            self._counts["n_tags"] = len(self._index)
        lut = np.array([self._index[u] for u in uniq.tolist()], dtype=np.int64)
        return lut[inv.reshape(-1)] if len(tags) else np.zeros(0, np.int64)

    # ----------------------------------------------------------------- init
    def _init_states(self, r: np.ndarray, az: np.ndarray, el: np.ndarray, Rd: np.ndarray,
                     full: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Initial (B, 5) states and (B, 5, 5) covariances from readings."""
        cal, c = self.calibration, self.config
        anchor = cal.anchor
        hv = cal.ukf.height_var
        h = cal.tag_height_m
        B = r.shape[0]
        pos = np.empty((B, 3))
        cov_pol = np.zeros((B, 3, 3))
        az0, el0 = az.copy(), el.copy()
        if full.any():
            pos[full] = anchor.polar_to_world(np.stack([r[full], az[full], el[full]], -1))
            cov_pol[full, 0, 0], cov_pol[full, 1, 1], cov_pol[full, 2, 2] = Rd[full].T
        ro = ~full
        if ro.any():
            p = anchor.range_only_to_world(r[ro], h, 0.0)
            pos[ro] = p
            loc = anchor.world_to_local(p)
            rho = np.hypot(loc[:, 0], loc[:, 1])
            az0[ro] = np.arctan2(loc[:, 1], loc[:, 0])
            el0[ro] = np.arctan2(loc[:, 2], rho)
            cov_pol[ro, 0, 0] = Rd[ro, 0]
            cov_pol[ro, 1, 1] = c.range_only_azimuth_sd_rad ** 2
            cov_pol[ro, 2, 2] = np.minimum(hv / np.maximum(rho, 0.1) ** 2, 1.0)
        J = _polar_jacobian_world(anchor.rotation, r, az0, el0)
        S = J @ cov_pol @ np.swapaxes(J, 1, 2)
        S = 0.5 * (S + np.swapaxes(S, 1, 2))
        if c.pull_height and full.any():
            Sf = S[full]
            k = Sf[:, :, 2] / (Sf[:, 2, 2] + hv)[:, None]  # (b, 3)
            pos[full] += k * (h - pos[full, 2])[:, None]
            S[full] = Sf - k[:, :, None] * Sf[:, 2, None, :]
        x0 = np.zeros((B, STATE_DIM))
        x0[:, _POS] = pos
        P0 = np.zeros((B, STATE_DIM, STATE_DIM))
        P0[:, _POS[:, None], _POS[None, :]] = S
        P0[:, 1, 1] = P0[:, 3, 3] = c.init_velocity_var
        return x0, make_pd(P0)

    # ----------------------------------------------------------------- update
    def update(self, readings_batch: UwbReadings) -> TagTracks:
        """Process a batch of readings causally (after everything processed before).

        The batch is sorted by time; readings of a tag at a time already seen are dropped
        (the first kept), readings older than what an earlier call processed are late (not
        used, no state of their own: the filter cannot take a reading out of order, and
        its newer state stamped with the older time would mislead anything that
        interpolates the track), and readings with a non-finite time are dropped (all
        counted in :attr:`report`; with ``keep_stateless_rows`` the duplicates and the
        late readings get rows without a state).

        Args:
            readings_batch: UWB readings (UWB clock), any order.

        Returns:
            One row per processed reading with a state, in time order (with
            ``keep_stateless_rows`` one per reading; see the module docstring).

        Raises:
            ValueError: The NLoS detector needs feature columns the readings lack.
        """
        rd = readings_batch
        n = len(rd)
        cnt = self._counts
        prob, dec = _nlos_probability(rd, self.nlos)
        cnt["n_readings"] += n
        if n == 0:
            return _empty_tracks()
        t_all = np.asarray(rd.t_s, dtype=float)
        tix_all = self._tag_indices(rd.tag_id)
        ok_t = np.isfinite(t_all)
        cnt["n_invalid_time"] += int((~ok_t).sum())
        cand = np.flatnonzero(ok_t)
        if cand.size == 0:
            return _empty_tracks()
        # order by tag, then time (both stable: input order breaks ties)
        o = cand[np.argsort(t_all[cand], kind="stable")]
        o = o[np.argsort(tix_all[o], kind="stable")]
        tg, tt = tix_all[o], t_all[o]
        new_group = np.r_[True, tg[1:] != tg[:-1]]
        dup = ~new_group & (tt == np.r_[np.nan, tt[:-1]])
        dup |= tt == self._t_seen[tg]
        cnt["n_duplicates"] += int(dup.sum())
        cnt["n_out_of_order"] += self._count_out_of_order(cand, t_all, tix_all)
        keep = o[~dup]
        # per-tag rank of each kept reading (its step)
        tg_k = tix_all[keep]
        starts = np.r_[True, tg_k[1:] != tg_k[:-1]]
        grp_start = np.maximum.accumulate(np.where(starts, np.arange(keep.size), 0))
        rank_keep = np.arange(keep.size) - grp_start
        # rows in time order
        order = np.argsort(t_all[keep], kind="stable")
        rows = keep[order]
        rank = rank_keep[order]
        m = rows.size
        t = t_all[rows]
        tix = tix_all[rows]
        r = np.asarray(rd.range_m, float)[rows]
        az = np.asarray(rd.azimuth_rad, float)[rows]
        el = np.asarray(rd.elevation_rad, float)[rows]
        p, g = prob[rows], dec[rows]
        cnt["n_nlos"] += int(g.sum())
        Rd = self._reading_R(p, g)  # (m, 3)

        finite_r = np.isfinite(r)
        with np.errstate(invalid="ignore"):
            plausible = finite_r & (r >= 0.0) & (r <= self.config.max_range_m)
            has_ang = np.isfinite(az) & np.isfinite(el) & (np.abs(el) <= 0.5 * np.pi)
        cnt["n_failed"] += int((~finite_r).sum())
        cnt["n_implausible_range"] += int((finite_r & ~plausible).sum())
        bias = (self.calibration.ukf.nlos_range_bias_m if self.config.nlos_range_bias_m is None
                else self.config.nlos_range_bias_m)
        if bias and self.nlos is not None:
            # the expected excess delay of NLoS readings (always positive)
            w = (np.where(np.isfinite(p), p, 0.0) if self.config.nlos_mode == "soft"
                 else g.astype(float))
            r = np.where(plausible, np.maximum(r - bias * w, 0.05), r)
        z = np.stack([r, az, el], -1)

        xo = np.full((m, STATE_DIM), np.nan)
        Po = np.full((m, STATE_DIM, STATE_DIM), np.nan)
        used = np.zeros(m, dtype=bool)
        seg = np.full(m, -1, dtype=np.int64)
        nis = np.full(m, np.nan)
        hist = None
        if self.record_history:
            hist = (np.full((m, STATE_DIM), np.nan), np.full((m, STATE_DIM, STATE_DIM), np.nan))

        # steps: positions (in time order) grouped by rank
        by_rank = np.argsort(rank, kind="stable")
        bounds = np.flatnonzero(np.r_[True, np.diff(rank[by_rank]) != 0, True])
        for a, b in zip(bounds[:-1], bounds[1:], strict=False):
            idx = by_rank[a:b]
            self._step(idx, t, tix, z, Rd, plausible, has_ang, xo, Po, used, seg, hist, nis,
                       g)

        stateless = seg < 0
        cnt["n_without_track"] += int(stateless.sum())
        if stateless.any() and not self.config.keep_stateless_rows:
            k = ~stateless
            rows, t, xo, Po, p, g, used, seg = (rows[k], t[k], xo[k], Po[k], p[k], g[k],
                                                used[k], seg[k])
            nis = nis[k]
            tix = tix[k]
            if hist is not None:
                hist = (hist[0][k], hist[1][k])
        if self.config.keep_stateless_rows and dup.any():
            # a duplicate reading gets a row too, right after its original (no state: not
            # used): the kept rows are ``o`` without the duplicates in a stable time
            # order, so the same order of all of ``o`` places each duplicate after them
            full = o[np.argsort(t_all[o], kind="stable")]
            kept = ~np.isin(full, o[dup])

            def spread(a: np.ndarray, fill: float | bool | int) -> np.ndarray:
                out = np.full((full.size, *a.shape[1:]), fill, a.dtype)
                out[kept] = a
                return out

            xo, Po, nis = spread(xo, np.nan), spread(Po, np.nan), spread(nis, np.nan)
            used, seg = spread(used, False), spread(seg, -1)
            if hist is not None:
                hist = (spread(hist[0], np.nan), spread(hist[1], np.nan))
            rows, t, tix, p, g = full, t_all[full], tix_all[full], prob[full], dec[full]
        cnt["n_rows"] += rows.size
        if hist is not None:
            self._history.append(FilterHistory(
                t_s=t + self.calibration.clock_offset_s, tag=tix.copy(), segment=seg.copy(),
                used=used.copy(), x=xo.copy(), P=Po.copy(), x_prior=hist[0], P_prior=hist[1]))
        out = self._rows(rows, t, rd, xo, Po, p, g, used, seg)
        out.extra["nis"] = np.where(used, nis, np.nan)
        return out

    def _count_out_of_order(self, cand: np.ndarray, t: np.ndarray, tix: np.ndarray) -> int:
        """Readings older than an earlier one (input order) of the same tag."""
        o = cand[np.argsort(tix[cand], kind="stable")]  # input order within tag
        tg, tt = tix[o], t[o]
        bounds = np.flatnonzero(np.r_[True, tg[1:] != tg[:-1], True])
        n = 0
        for a, b in zip(bounds[:-1], bounds[1:], strict=False):
            seg = tt[a:b]
            prev = np.maximum.accumulate(np.r_[self._t_seen[tg[a]], seg[:-1]])
            n += int((seg < prev).sum())
        return n

    def _reading_R(self, p: np.ndarray, g: np.ndarray) -> np.ndarray:
        """(m, 3) observation variances per reading."""
        Rl, Rn = self._R_los[None, :], self._R_nlos[None, :]
        if self.nlos is None:
            return np.repeat(Rl, p.shape[0], axis=0)
        if self.config.nlos_mode == "hard":
            return np.where(g[:, None], Rn, Rl)
        q = np.where(np.isfinite(p), p, 0.0)[:, None]
        return q * Rn + (1.0 - q) * Rl

    def _step(self, idx: np.ndarray, t: np.ndarray, tix: np.ndarray, z: np.ndarray,
              Rd: np.ndarray, plausible: np.ndarray, has_ang: np.ndarray, xo: np.ndarray,
              Po: np.ndarray, used: np.ndarray, seg: np.ndarray,
              hist: tuple[np.ndarray, np.ndarray] | None = None,
              nis: np.ndarray | None = None, nlos_class: np.ndarray | None = None) -> None:
        """Process one reading of each of several distinct tags (positions ``idx``).

        ``hist``: where given, the (x, P) priors of the updates are stored at their rows;
        ``nis``: the updates' squared innovation Mahalanobis distances.
        """
        cnt, c = self._counts, self.config
        if nis is None:
            nis = np.full(len(t), np.nan)
        if c.adaptive_noise:
            # the tag's current R scale for the reading's class (LoS / NLoS)
            cls = (np.zeros(len(idx), np.int64) if nlos_class is None
                   else nlos_class[idx].astype(np.int64))
            Rd = Rd.copy()
            Rd[idx] *= self._alpha[tix[idx], cls][:, None]
        ti = tix[idx]
        tt = t[idx]
        late = tt < self._t_seen[ti]
        self._t_seen[ti] = np.maximum(self._t_seen[ti], tt)
        cnt["n_late"] += int(late.sum())
        valid = plausible[idx] & ~late
        full = valid & has_ang[idx]
        active = self._active[ti]
        expired = active & ~late & (tt - self._t_upd[ti] > c.max_silence_s)
        if expired.any():
            self._active[ti[expired]] = False
            cnt["n_tracks_ended"] += int(expired.sum())
        alive = active & ~expired & ~late
        upd = alive & valid
        start = ~alive & ~late & valid

        # late rows (and rows of tags without a track) keep no state: NaN, segment -1

        # failed rounds of live tracks: prediction only (not committed)
        fo = alive & ~valid
        if fo.any():
            fi, ft = idx[fo], ti[fo]
            xp, Pp = self.ukf.predict_moments(self._x[ft], self._P[ft], tt[fo] - self._t_upd[ft])
            xo[fi], Po[fi], seg[fi] = xp, Pp, self._segment[ft]

        restart = np.zeros(idx.size, dtype=bool)
        if upd.any():
            ui, ut = idx[upd], ti[upd]
            xp, Pp, sig = self.ukf.predict(self._x[ut], self._P[ut], tt[upd] - self._t_upd[ut])
            if hist is not None:
                hist[0][ui], hist[1][ui] = xp, Pp
            f3 = full[upd]
            if f3.all():  # the common case: one 3-D update for all
                res = self._robust(self.ukf.update, xp, Pp, sig, z[ui],
                                   Rd[ui][:, :, None] * _EYE3, 3)
                xn, Pn, accept = self._accept(res, xp, Pp, 3)
                nis[ui] = res.mahalanobis2
            else:
                xn, Pn = xp.copy(), Pp.copy()
                accept = np.zeros(ui.size, dtype=bool)
                for mask, dims in ((f3, 3), (~f3, 1)):
                    if not mask.any():
                        continue
                    rows = ui[mask]
                    if dims == 3:
                        res = self._robust(self.ukf.update, xp[mask], Pp[mask], sig[mask],
                                           z[rows], Rd[rows][:, :, None] * _EYE3, 3)
                    else:
                        res = self._robust(self.ukf.update_range, xp[mask], Pp[mask],
                                           sig[mask], z[rows, 0], Rd[rows, 0], 1)
                    xn[mask], Pn[mask], accept[mask] = self._accept(res, xp[mask], Pp[mask],
                                                                    dims)
                    nis[rows] = res.mahalanobis2
                cnt["n_range_only"] += int((accept & ~f3).sum())
            xo[ui], Po[ui], seg[ui] = xn, Pn, self._segment[ut]
            if c.adaptive_noise:
                self._adapt(ut, cls[upd], nis[ui], f3)
            if accept.all():
                self._x[ut], self._P[ut] = xn, Pn
                self._t_upd[ut] = tt[upd]
                self._n_gated[ut] = 0
                used[ui] = True
            else:
                at = ut[accept]
                self._x[at], self._P[at] = xn[accept], Pn[accept]
                self._t_upd[at] = tt[upd][accept]
                self._n_gated[at] = 0
                used[ui[accept]] = True
                rej = ut[~accept]
                self._n_gated[rej] += 1
                again = np.zeros(ui.size, dtype=bool)
                again[~accept] = self._n_gated[rej] >= c.max_consecutive_gated
                restart[np.flatnonzero(upd)[again]] = True

        start |= restart
        if start.any():
            si, st = idx[start], ti[start]
            x0, P0 = self._init_states(z[si, 0], z[si, 1], z[si, 2], Rd[si], full[start])
            ok = np.isfinite(x0).all(axis=1) & np.isfinite(P0).all(axis=(1, 2))
            si, st, x0, P0 = si[ok], st[ok], x0[ok], P0[ok]
            cnt["n_rejected_numeric"] += int((~ok).sum())
            self._x[st], self._P[st] = x0, P0
            self._t_upd[st] = t[si]
            self._active[st] = True
            self._n_gated[st] = 0
            self._segment[st] += 1
            cnt["n_tracks_started"] += int(si.size)
            cnt["n_range_only"] += int((~has_ang[si]).sum())
            xo[si], Po[si], seg[si] = x0, P0, self._segment[st]
            used[si] = True
            if hist is not None:
                hist[0][si], hist[1][si] = np.nan, np.nan
        cnt["n_used"] += int(used[idx].sum())

    def _robust(self, update: Any, xp: np.ndarray, Pp: np.ndarray, sig: np.ndarray,
                z: np.ndarray, R: np.ndarray, dims: int) -> UkfUpdate:
        """The update, redone with R scaled by ``nis / k2`` where the squared innovation
        distance ``nis`` exceeds ``k2`` (``robust_probability``'s chi-square quantile):
        Huber's weight, one reweighting step of a heavy-tailed likelihood. The returned
        ``mahalanobis2`` is the first pass's (the reading's surprise under R)."""
        res = update(xp, Pp, sig, z, R)
        if not self._huber:
            return res
        k2 = self._huber[dims]
        far = res.ok & np.isfinite(res.mahalanobis2) & (res.mahalanobis2 > k2)
        if not far.any():
            return res
        scale = res.mahalanobis2[far] / k2
        Rf = R[far] * scale.reshape((-1,) + (1,) * (R.ndim - 1))
        again = update(xp[far], Pp[far], sig[far], z[far], Rf)
        x, P = res.x.copy(), res.P.copy()
        x[far], P[far] = again.x, again.P
        ok = res.ok.copy()
        ok[far] = again.ok
        return replace(res, x=x, P=P, ok=ok)

    def _adapt(self, tags: np.ndarray, cls: np.ndarray, nis: np.ndarray, full: np.ndarray
               ) -> None:
        """Move each tag's R scale one step towards innovation consistency (see
        ``adaptive_noise``)."""
        c = self.config
        ok = np.isfinite(nis)
        if not ok.any():
            return
        med = np.where(full, _CHI2_MEDIAN[3], _CHI2_MEDIAN[1])
        step = np.where(nis > med, c.adaptive_rate, -c.adaptive_rate)
        a = self._alpha[tags[ok], cls[ok]] * np.exp(step[ok])
        self._alpha[tags[ok], cls[ok]] = np.clip(a, 1.0, c.adaptive_max)

    def _accept(self, res: UkfUpdate, xp: np.ndarray, Pp: np.ndarray, dims: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, P, accepted) after an update: the prior where rejected (numeric or gate)."""
        cnt = self._counts
        acc = res.ok
        if not acc.all():
            cnt["n_rejected_numeric"] += int((~acc).sum())
        if self._gate:
            with np.errstate(invalid="ignore"):
                gated = acc & ~(res.mahalanobis2 <= self._gate[dims])
            cnt["n_gated"] += int(gated.sum())
            acc = acc & ~gated
        if acc.all():
            return res.x, res.P, acc
        return (np.where(acc[:, None], res.x, xp), np.where(acc[:, None, None], res.P, Pp),
                acc)

    def _rows(self, rows: np.ndarray, t: np.ndarray, rd: UwbReadings,
              xo: np.ndarray, Po: np.ndarray, p: np.ndarray, g: np.ndarray, used: np.ndarray,
              seg: np.ndarray) -> TagTracks:
        cov_xy = Po[:, [0, 2]][:, :, [0, 2]]
        extra = {
            "vx_mps": xo[:, 1], "vy_mps": xo[:, 3], "nlos_prob": p,
            "used": used.astype(np.int64), "cov_max_eig_m2": _max_eig_2x2(cov_xy),
            "cov_zz": Po[:, 4, 4], "segment": seg, "reading_index": rows.astype(np.int64),
        }
        return TagTracks(t_s=t + self.calibration.clock_offset_s, tag_id=rd.tag_id[rows],
                         xyz_world_m=xo[:, _POS], cov_xy_m2=cov_xy, nlos=g.astype(np.int64),
                         extra=extra)


# --------------------------------------------------------------------------- functions


def track_tags_with_report(readings: UwbReadings, calibration: Calibration,
                           config: UwbTrackerConfig | None = None,
                           nlos: NlosClassifier | None = None
                           ) -> tuple[TagTracks, TrackingReport]:
    """:func:`track_tags` and the counts of what it did."""
    config = UwbTrackerConfig() if config is None else config
    tracker = TagTracker(calibration, config, nlos,
                         record_history=config.smoother == "rts")
    tracks = tracker.update(readings)
    return smoothed_tracks(tracks, tracker.history(), config), tracker.report


def smoothed_tracks(tracks: TagTracks, history: FilterHistory,
                    config: UwbTrackerConfig) -> TagTracks:
    """``tracks`` with the smoothed columns ``config`` asks for (``smoother`` ``rts``:
    :data:`SMOOTH_COLUMNS` over ``smoother_lag_s``, and :data:`REFINED_COLUMNS` over
    ``refine_lag_s`` where set); ``history`` is the filter's, row-aligned with
    ``tracks``."""
    if config.smoother != "rts":
        return tracks
    lag = math.inf if config.smoother_lag_s is None else float(config.smoother_lag_s)
    tracks = add_smoothed_columns(tracks, history, lag)
    if config.refine_lag_s is not None:
        tracks = add_smoothed_columns(tracks, history, float(config.refine_lag_s),
                                      REFINED_COLUMNS)
    return tracks


def track_tags(readings: UwbReadings, calibration: Calibration,
               config: UwbTrackerConfig | None = None,
               nlos: NlosClassifier | None = None) -> TagTracks:
    """Filter all tags of a recording offline (the whole log through one tracker).

    Readings are sorted by time (out-of-order ones counted), duplicates (same tag and
    time) dropped keeping the first; see :func:`track_tags_with_report` for the counts.

    Args:
        readings: (N rows) UWB readings on the UWB clock, any order.
        calibration: The system calibration (anchor, tag height, clock offset, UKF noise).
        config: Tracker settings (default :class:`UwbTrackerConfig`).
        nlos: NLoS detector for R switching, or None for ``R_LoS`` throughout. (The
            calibration's ``nlos_model`` is not loaded here; pass
            ``optincam.uwb.nlos.load_detector(calibration.nlos_model)``.)

    Returns:
        One row per processed reading with a state (with ``keep_stateless_rows``: one per
        reading), in time order, camera clock.
    """
    return track_tags_with_report(readings, calibration, config, nlos)[0]


def add_smoothed_columns(tracks: TagTracks, history: FilterHistory, lag_s: float = math.inf,
                         columns: tuple[str, ...] = SMOOTH_COLUMNS) -> TagTracks:
    """``tracks`` with the RTS-smoothed ground states as extra columns.

    Args:
        tracks: Rows returned by a :class:`TagTracker` with ``record_history``.
        history: Its :meth:`TagTracker.history` (row-aligned with ``tracks``).
        lag_s: Smoothing lag (inf: full smoothing).
        columns: Names of the x, y, cov_xx, cov_xy, cov_yy and lag columns
            (:data:`SMOOTH_COLUMNS`, or :data:`REFINED_COLUMNS` for a second lag).

    Returns:
        A copy with those columns (NaN where a row did not update the filter).
    """
    if len(history) != len(tracks):
        raise ValueError(f"history has {len(history)} rows, tracks {len(tracks)}")
    sm = smooth_history(history, lag_s)
    extra = dict(tracks.extra)
    values = (sm.x[:, 0], sm.x[:, 2], sm.P[:, 0, 0], sm.P[:, 0, 2], sm.P[:, 2, 2],
              np.full(len(tracks), float(lag_s)))
    extra.update(dict(zip(columns, values, strict=True)))
    return TagTracks(tracks.t_s, tracks.tag_id, tracks.xyz_world_m, tracks.cov_xy_m2,
                     tracks.nlos, extra=extra)


def raw_inversion(readings: UwbReadings, calibration: Calibration) -> TagTracks:
    """The naive baseline: every full reading inverted to the world on its own.

    Range-only and failed readings give NaN positions (``used = 0``). The covariance is
    the first-order ``J R_LoS J^T``.

    Args:
        readings: (N rows) UWB readings.
        calibration: Anchor pose, clock offset and ``R_LoS``.

    Returns:
        N rows in time order (``reading_index`` gives the input row), camera clock.
    """
    order = np.argsort(readings.t_s, kind="stable")
    rd = readings.select(order)
    r, az, el = rd.range_m, rd.azimuth_rad, rd.elevation_rad
    with np.errstate(invalid="ignore"):
        ok = (np.isfinite(r) & (r >= 0) & np.isfinite(az) & np.isfinite(el)
              & (np.abs(el) <= 0.5 * np.pi) & np.isfinite(rd.t_s))
    n = len(rd)
    xyz = np.full((n, 3), np.nan)
    cov = np.full((n, 2, 2), np.nan)
    if ok.any():
        a = calibration.anchor
        xyz[ok] = a.polar_to_world(np.stack([r[ok], az[ok], el[ok]], -1))
        J = _polar_jacobian_world(a.rotation, r[ok], az[ok], el[ok])
        S = J @ np.diag(calibration.ukf.R_los) @ np.swapaxes(J, 1, 2)
        cov[ok] = S[:, :2, :2]
    extra = {"used": ok.astype(np.int64), "cov_max_eig_m2": _max_eig_2x2(cov),
             "reading_index": order.astype(np.int64)}
    return TagTracks(t_s=rd.t_s + calibration.clock_offset_s, tag_id=rd.tag_id,
                     xyz_world_m=xyz, cov_xy_m2=cov, nlos=np.zeros(n, np.int64), extra=extra)
