"""A scale-aware Kalman person tracker for crowds (the default of :mod:`~.tracking`).

Why not IoU alone: in a crowd seen from a low camera, people at different depths overlap
in the image. IoU-based association (SORT, OC-SORT) then hands a track from the occluded
person to the occluder and back: on the simulator's crowds about a quarter of the rows of
OC-SORT tracklets belonged to someone other than the tracklet's main person. Here the box
*scale* carries the depth: a person further away has a smaller box, and the filter tracks
the log box height with its own velocity, so two people who overlap in the image but
stand at different depths stay apart in the association.

The tracked point is the head: most people in a crowd are seen by their head alone (the
pairing synthesises their person boxes from it), heads of different people overlap far
less in the image than their bodies, and the head box's size is a direct depth cue.
Measurement per detection, ``z = (u, v, s)``:

* with a head box (paired with a person box, or alone): its horizontal centre ``u``, its
  top ``v`` and its log size ``s = log sqrt(w h)``; noise standard deviations
  ``head_pos_sigma_px + head_pos_sigma_rel * size`` and ``head_log_size_sigma``;
* a person box without a head: the box's horizontal centre and top, and the log box
  height minus the track's body-to-head log ratio (learnt per track from its paired rows,
  ``body_head_log_ratio`` until then); noise ``body_pos_sigma_rel * h`` and
  ``body_log_size_sigma``.

State ``(u, v, s, du, dv, ds)``, constant velocity; white-acceleration process noise
in person heights (``accel_rel`` times the head size times ``exp(body_head_log_ratio)``).

Association per frame, each by a minimum-cost one-to-one assignment (Hungarian) on the
negative log-likelihood ``d^2 + log det S`` (``d`` the Mahalanobis distance of the
innovation, ``S`` its covariance), pairs with ``d^2 > gate_chi2`` excluded; the log-det
term prefers a track that was seen recently over one that has coasted; where the frame's
image is given, plus ``appearance_weight`` times the Bhattacharyya distance between the
track's look and the detection's body colour histogram (ByteTrack-style stages):

1. confirmed tracks (seen or coasting) x detections with ``score >= score_threshold``;
2. the confirmed tracks left x detections with ``low_score_threshold <= score`` left;
3. tentative tracks x the high-score detections left;
4. every high-score detection still left starts a tentative track.

With ``rescue_gate_chi2`` (off by default) a confirmed track left without a detection
after stages 1-3 first gets a second chance at a wider gate, where it and the detection
are isolated (see :class:`KalmanTrackerParams`).

A tentative track is confirmed (gets the next id) after ``min_hits`` updates and dies when
it misses a frame before that; a confirmed track dies after ``lost_track_s`` without an
update. Everything is causal: :meth:`KalmanPersonTracker.step` only sees the frames so far.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from optincam.vision.appearance import bhattacharyya

_INF = 1e12


@dataclass(frozen=True)
class KalmanTrackerParams:
    """Parameters of :class:`KalmanPersonTracker`.

    The track lifetime (``lost_track_s``), ``min_hits`` and ``score_threshold`` are
    :class:`~optincam.vision.tracking.PersonTrackerConfig`'s, shared by both trackers.

    Attributes:
        low_score_threshold: Detections below ``score_threshold`` but at or above this can
            only continue confirmed tracks.
        gate_chi2: Largest squared Mahalanobis distance (3 degrees of freedom) of an
            association.
        head_pos_sigma_px: Head-box position noise, pixels (plus ``head_pos_sigma_rel``
            times the head size).
        head_pos_sigma_rel: Head-box position noise in head sizes.
        head_log_size_sigma: Noise of the log head size.
        body_pos_sigma_rel: Position noise of a person box without a head, box heights.
        body_log_size_sigma: Log-size noise of a person box without a head.
        body_head_log_ratio: Prior log ratio of a person box's height to the head size
            (``log 7.8``).
        ratio_learning_rate: Weight of each paired row in a track's running body-to-head
            log ratio.
        accel_rel: Acceleration noise, person heights per s^2.
        log_size_accel: Acceleration noise of the log size, per s^2.
        init_velocity_rel: Initial velocity standard deviation, person heights per s.
        init_log_size_velocity: Initial log-size velocity standard deviation, per s.
        max_coast_velocity_s: After coasting this long the velocity is no longer trusted:
            its variance keeps growing but the mean is held (no drifting away).
        contest_margin: An association whose *regret* (how much more the cheapest
            change of the frame's joint assignment that undoes it would cost, in the
            negative log-likelihood ``d^2 + log det S``) is below this is contested:
            its track ends there (a pure fragment rather than a possible identity
            switch). None: never. Default 4.0 (offline runs; online runs use
            ``OnlineConfig.contest_margin``, also 4.0). With 2.0 offline: held-out
            simulator recall 0.622 -> 0.660 but misidentification 0.48% -> 0.67% of the
            revealed boxes (worst case 0.92% -> 1.20%), and on the PETS video with
            simulated tags 2.6% -> 7.5% (``benchmarks/configs/
            contest_margin_2_offline.json``); online it raised misidentification too
            (``benchmarks/configs/contest_margin_2_positions_only.json``). Privacy first.
        rescue_gate_chi2: A second chance for a confirmed track that got no detection in
            a frame (after the stages above and the contest): it takes the one detection
            left (score at least ``low_score_threshold``) within this wider squared
            distance, where no other track, tentative or confirmed, and no other
            detection is within it of either (nobody else it could be). The
            detector's box for a person jumps beyond ``gate_chi2`` now and then (a
            partly occluded box): without this the detection starts a tentative track,
            which in the next frame contests the person's own detection with the
            person's track, and the track ends (a fragment). Rescued associations are
            not contested (the isolation is the stronger test). None (default): off
            (online runs use ``OnlineConfig.rescue_gate_chi2``, also off). Measured with
            16.3 (the 99.9% point of chi-square with 3 degrees of freedom): on the
            simulator offline recall rose but more of the extra revealed boxes were the
            wrong person than the 2% goal allows, online recall rose with few; on the
            real PETS video online it helped nothing and revealed more wrong boxes
            (docs/RESULTS.md at 39cc3c2).
        appearance_weight: Weight of the Bhattacharyya distance between a track's look
            (a running mean of its detections' body colour histograms) and a detection's
            in the association cost (added to ``d^2 + log det S`` inside the gate, so it
            also enters the contest's regret); used where the step is given histograms
            (``looks``), 0 where either look is unknown. Default 20, as the fragment
            linking's (:class:`~optincam.vision.appearance.AppearanceConfig`): the gap
            between one person's and two people's clothes, about 0.3, is then worth some 6
            units, more than ``contest_margin``. None: motion alone.
        appearance_memory_s: Time constant of a track's running look: each associated
            detection's histogram is weighted ``1 - exp(-dt / appearance_memory_s)``,
            ``dt`` the time since the previous frame (default 1 s: 0.095 per row at 10
            fps, 0.033 at 30 fps, the same memory in time at any frame rate).
    """

    low_score_threshold: float = 0.35
    gate_chi2: float = 11.3
    head_pos_sigma_px: float = 0.5
    head_pos_sigma_rel: float = 0.04
    head_log_size_sigma: float = 0.06
    body_pos_sigma_rel: float = 0.03
    body_log_size_sigma: float = 0.12
    body_head_log_ratio: float = 2.05
    ratio_learning_rate: float = 0.1
    accel_rel: float = 1.0
    log_size_accel: float = 0.2
    init_velocity_rel: float = 0.8
    init_log_size_velocity: float = 0.3
    max_coast_velocity_s: float = 0.5
    contest_margin: float | None = 4.0
    rescue_gate_chi2: float | None = None
    appearance_weight: float | None = 20.0
    appearance_memory_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("gate_chi2", "head_pos_sigma_px", "head_pos_sigma_rel",
                     "head_log_size_sigma", "body_pos_sigma_rel", "body_log_size_sigma",
                     "accel_rel", "log_size_accel", "init_velocity_rel",
                     "init_log_size_velocity"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.contest_margin is not None and not self.contest_margin >= 0:
            raise ValueError("contest_margin must be >= 0 or None")
        if self.appearance_weight is not None and not (
                math.isfinite(self.appearance_weight) and self.appearance_weight >= 0):
            raise ValueError("appearance_weight must be finite and >= 0, or None")
        if not (math.isfinite(self.appearance_memory_s) and self.appearance_memory_s > 0):
            raise ValueError("appearance_memory_s must be finite and > 0")
        if self.rescue_gate_chi2 is not None and not (
                float(self.rescue_gate_chi2) >= float(self.gate_chi2)):
            # a narrower one would let a rival take a detection freed by the contest
            raise ValueError(f"rescue_gate_chi2 must be >= gate_chi2 ({self.gate_chi2}) "
                             f"or None, got {self.rescue_gate_chi2}")


@dataclass
class StepOutput:
    """Per input detection of one frame: our tracklet key (-1: none) and the current id of
    its track (-1: not confirmed yet)."""

    key: np.ndarray
    track_id: np.ndarray


def measurements(xyxy: np.ndarray, head_xyxy: np.ndarray | None,
                 params: KalmanTrackerParams, ratio: np.ndarray | float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Head-space measurements ``(u, v, s)`` of detections and their noise variances.

    Args:
        xyxy: (N, 4) person boxes.
        head_xyxy: (N, 4) their head boxes (NaN rows: none), or None.
        params: Noise parameters.
        ratio: Body-to-head log ratio for person boxes without a head (scalar or (N,));
            None: the prior.

    Returns:
        ``(z (N, 3), r (N, 3))``.
    """
    p = params
    b = np.asarray(xyxy, float).reshape(-1, 4)
    n = len(b)
    hb = np.full((n, 4), np.nan) if head_xyxy is None else \
        np.asarray(head_xyxy, float).reshape(-1, 4)
    hw, hh = hb[:, 2] - hb[:, 0], hb[:, 3] - hb[:, 1]
    has = np.isfinite(hb).all(1) & (hw > 0) & (hh > 0)
    h = np.maximum(b[:, 3] - b[:, 1], 1e-3)
    k = p.body_head_log_ratio if ratio is None else ratio
    z = np.column_stack([(b[:, 0] + b[:, 2]) / 2, b[:, 1], np.log(h) - k])
    size = np.sqrt(np.where(has, hw * hh, 1.0))
    zh = np.column_stack([(hb[:, 0] + hb[:, 2]) / 2, hb[:, 1], np.log(size)])
    z = np.where(has[:, None], zh, z)
    ps = np.where(has, p.head_pos_sigma_px + p.head_pos_sigma_rel * size,
                  p.body_pos_sigma_rel * h)
    ls = np.where(has, p.head_log_size_sigma, p.body_log_size_sigma)
    return z, np.column_stack([ps, ps, ls]) ** 2


class KalmanPersonTracker:
    """Causal multi-person tracker (see the module docstring).

    Args:
        params: Parameters.
        lost_track_s: A confirmed track without update for longer than this dies.
        min_hits: Updates before a tentative track is confirmed.
        score_threshold: Detections at or above this can start tracks (and are associated
            first).
    """

    def __init__(self, params: KalmanTrackerParams = KalmanTrackerParams(),
                 lost_track_s: float = 1.0, min_hits: int = 3,
                 score_threshold: float = 0.6) -> None:
        self.params = params
        self.lost_track_s = float(lost_track_s)
        self.min_hits = int(min_hits)
        self.score_threshold = float(score_threshold)
        self.reset()

    def reset(self) -> None:
        """Forget all tracks; ids start again at 0."""
        self._x = np.zeros((0, 6))
        self._P = np.zeros((0, 6, 6))
        self._key = np.zeros(0, np.int64)
        self._id = np.zeros(0, np.int64)
        self._hits = np.zeros(0, np.int64)
        self._t_upd = np.zeros(0)
        self._ratio = np.zeros(0)
        self._look: np.ndarray | None = None
        self._t = -math.inf
        self._next_key = 0
        self._next_id = 0
        self.key_to_id: dict[int, int] = {}

    @property
    def n_tracks(self) -> int:
        """Tracks alive (tentative or confirmed)."""
        return len(self._key)

    # ---------------------------------------------------------------- filter
    def _predict(self, t: float) -> None:
        dt = t - self._t if math.isfinite(self._t) else 0.0
        self._t = t
        if dt <= 0 or len(self._x) == 0:
            return
        p = self.params
        x, P = self._x, self._P
        coast = t - self._t_upd
        moving = coast <= p.max_coast_velocity_s + 1e-9
        x[moving, :3] += dt * x[moving, 3:]
        # F P F^T with F = [[I, dt I], [0, I]]
        A, B, C = P[:, :3, :3], P[:, :3, 3:], P[:, 3:, 3:]
        m = moving[:, None, None]
        A2 = A + np.where(m, dt * (B + np.swapaxes(B, 1, 2)) + dt * dt * C, 0.0)
        B2 = B + np.where(m, dt * C, 0.0)
        h = np.exp(x[:, 2] + p.body_head_log_ratio)  # person height in pixels
        qa = np.stack([p.accel_rel * h, p.accel_rel * h, np.full(len(h), p.log_size_accel)],
                      1) ** 2
        d2, d3, d4 = dt * dt, dt ** 3, dt ** 4
        eye = np.eye(3)
        A2 = A2 + (qa * d4 / 4)[:, :, None] * eye
        B2 = B2 + (qa * d3 / 2)[:, :, None] * eye
        C2 = C + (qa * d2)[:, :, None] * eye
        P[:, :3, :3], P[:, :3, 3:], P[:, 3:, :3], P[:, 3:, 3:] = A2, B2, np.swapaxes(B2, 1, 2), C2

    def _costs(self, tracks: np.ndarray, z: np.ndarray, r: np.ndarray,
               looks: np.ndarray | None = None) -> np.ndarray:
        """(T, N) negative log-likelihood costs, ``_INF`` outside the gate; plus
        ``appearance_weight`` times the Bhattacharyya distance of the track's look and the
        detection's (``looks``: (N, D), NaN rows unknown; 0 where either is unknown)."""
        if len(tracks) == 0 or len(z) == 0:
            return np.full((len(tracks), len(z)), _INF)
        d2, S = self._innovations(tracks, z, r)
        logdet = np.log(np.maximum(np.linalg.det(S), 1e-300))
        cost = d2 + logdet
        w = self.params.appearance_weight
        if w is not None and looks is not None and self._look is not None:
            b = bhattacharyya(self._look[tracks][:, None, :], looks[None, :, :])
            cost = cost + w * np.nan_to_num(np.asarray(b, float), nan=0.0)
        return np.where(d2 <= self.params.gate_chi2, cost, _INF)

    def _update(self, tracks: np.ndarray, z: np.ndarray, r: np.ndarray, t: float) -> None:
        x, P = self._x[tracks], self._P[tracks]
        S = P[:, :3, :3] + r[:, :, None] * np.eye(3)
        K = np.swapaxes(np.linalg.solve(S, np.swapaxes(P[:, :, :3], 1, 2)), 1, 2)  # (M, 6, 3)
        y = z - x[:, :3]
        x = x + (K @ y[:, :, None])[:, :, 0]
        P = P - K @ P[:, :3, :]
        self._x[tracks] = x
        self._P[tracks] = 0.5 * (P + np.swapaxes(P, 1, 2))
        self._t_upd[tracks] = t
        self._hits[tracks] += 1

    def _spawn(self, z: np.ndarray, r: np.ndarray, t: float, ratio: np.ndarray,
               looks: np.ndarray | None = None) -> np.ndarray:
        p = self.params
        n = len(z)
        x = np.zeros((n, 6))
        x[:, :3] = z
        P = np.zeros((n, 6, 6))
        h = np.exp(z[:, 2] + p.body_head_log_ratio)
        P[:, [0, 1, 2], [0, 1, 2]] = r
        P[:, 3, 3] = P[:, 4, 4] = (p.init_velocity_rel * h) ** 2
        P[:, 5, 5] = p.init_log_size_velocity ** 2
        keys = np.arange(self._next_key, self._next_key + n, dtype=np.int64)
        self._next_key += n
        self._x = np.concatenate([self._x, x])
        self._P = np.concatenate([self._P, P])
        self._key = np.concatenate([self._key, keys])
        self._id = np.concatenate([self._id, np.full(n, -1, np.int64)])
        self._hits = np.concatenate([self._hits, np.ones(n, np.int64)])
        self._t_upd = np.concatenate([self._t_upd, np.full(n, t)])
        self._ratio = np.concatenate([self._ratio, ratio])
        if self._look is not None:
            new = np.full((n, self._look.shape[1]), np.nan) if looks is None else looks
            self._look = np.concatenate([self._look, new])
        return keys

    # ---------------------------------------------------------------- step
    def step(self, t_s: float, xyxy: np.ndarray, scores: np.ndarray,
             heads_xyxy: np.ndarray | None = None,
             synthetic: np.ndarray | None = None,
             looks: np.ndarray | None = None) -> StepOutput:
        """Track one frame.

        Args:
            t_s: Frame time (strictly increasing).
            xyxy: (N, 4) person boxes.
            scores: (N,) their scores.
            heads_xyxy: (N, 4) their head boxes, NaN rows for none (None: no heads).
            synthetic: (N,) bool, boxes synthesised from a head (person boxes of synthetic
                rows are not used to learn the body-to-head ratio).
            looks: (N, D) appearance histograms of the detections (NaN rows: unknown),
                used with ``appearance_weight``; None: motion alone.

        Returns:
            Per detection the tracklet key and the track's id (-1 where none).
        """
        p = self.params
        if not math.isfinite(t_s):
            raise ValueError(f"frame time must be finite, got {t_s}")
        if math.isfinite(self._t) and not t_s > self._t:
            raise ValueError(f"frame times must increase: {t_s} after {self._t}")
        n = len(xyxy)
        syn = np.zeros(n, bool) if synthetic is None else np.asarray(synthetic, bool)
        if p.appearance_weight is None or looks is None or n == 0:
            looks = None
        else:
            looks = np.asarray(looks, float).reshape(n, -1)
            if self._look is None:
                self._look = np.full((len(self._key), looks.shape[1]), np.nan)
        z, r = measurements(xyxy, heads_xyxy, p)
        ok = np.isfinite(z).all(1) & np.isfinite(scores)
        b = np.asarray(xyxy, float).reshape(-1, 4)
        log_h = np.log(np.maximum(b[:, 3] - b[:, 1], 1e-3))
        has_head = np.zeros(n, bool)
        if heads_xyxy is not None:
            hb = np.asarray(heads_xyxy, float).reshape(-1, 4)
            has_head = np.isfinite(hb).all(1) & (hb[:, 2] > hb[:, 0]) & (hb[:, 3] > hb[:, 1])
        frame_dt = float(t_s) - self._t if math.isfinite(self._t) else 0.0
        self._predict(float(t_s))
        det_key = np.full(n, -1, np.int64)
        confirmed = self._id >= 0
        free = np.ones(n, bool)
        high = ok & (scores >= self.score_threshold)
        low = ok & ~high & (scores >= p.low_score_threshold)
        matched_tracks: list[np.ndarray] = []
        matched_dets: list[np.ndarray] = []
        track_free = np.ones(len(self._key), bool)

        def associate(track_sel: np.ndarray, det_sel: np.ndarray) -> None:
            ti = np.flatnonzero(track_sel & track_free)
            di = np.flatnonzero(det_sel & free)
            if len(ti) == 0 or len(di) == 0:
                return
            cost = self._costs(ti, z[di], r[di], None if looks is None else looks[di])
            if not (cost < _INF).any():
                return
            a, b = linear_sum_assignment(cost)
            g = cost[a, b] < _INF
            a, b = ti[a[g]], di[b[g]]
            track_free[a] = False
            free[b] = False
            matched_tracks.append(a)
            matched_dets.append(b)

        associate(confirmed, high)
        associate(confirmed, low)
        associate(~confirmed, high)
        if matched_tracks and p.contest_margin is not None:
            mt, md = np.concatenate(matched_tracks), np.concatenate(matched_dets)
            ti = np.arange(len(self._key))
            di = np.flatnonzero(ok)
            C = np.full((len(ti), n), _INF)
            C[:, di] = self._costs(ti, z[di], r[di], None if looks is None else looks[di])
            c = C[mt, md]
            # regret of each association: the cheapest change of the joint hypothesis
            # that undoes it -- swapping partners with another associated pair, or taking
            # an unassociated detection / giving the detection to an unassociated track
            M = len(mt)
            CA = C[np.ix_(mt, md)]  # (M, M): track a with detection b
            swap = CA + CA.T - c[:, None] - c[None, :]
            swap[np.arange(M), np.arange(M)] = _INF
            alt = swap.min(1) if M > 1 else np.full(M, _INF)
            other_d = np.setdiff1d(di, md)
            if len(other_d):
                alt = np.minimum(alt, C[np.ix_(mt, other_d)].min(1) - c)
            other_t = np.setdiff1d(ti, mt)
            if len(other_t):
                alt = np.minimum(alt, C[np.ix_(other_t, md)].min(0) - c)
            alt = alt + c
            contested = alt < c + p.contest_margin
            if contested.any():
                cut = mt[contested]
                self._t_upd[cut] = -math.inf  # ends the track below
                free[md[contested]] = True
                keep = ~contested
                matched_tracks, matched_dets = [mt[keep]], [md[keep]]
        if p.rescue_gate_chi2 is not None:
            self._rescue(z, r, ok & (scores >= p.low_score_threshold), free, track_free,
                         confirmed, matched_tracks, matched_dets)
        if matched_tracks:
            mt, md = np.concatenate(matched_tracks), np.concatenate(matched_dets)
            zm = z[md].copy()
            body = ~has_head[md]  # person boxes without a head: the track's own ratio
            zm[body, 2] = log_h[md][body] - self._ratio[mt][body]
            self._update(mt, zm, r[md], float(t_s))
            learn = has_head[md] & ~syn[md]
            if learn.any():
                lr = p.ratio_learning_rate
                ti = mt[learn]
                self._ratio[ti] += lr * (log_h[md][learn] - z[md][learn, 2] - self._ratio[ti])
            det_key[md] = self._key[mt]
            if looks is not None and self._look is not None:
                lk = looks[md]
                have = np.isfinite(lk).all(1)
                old = self._look[mt]
                known = np.isfinite(old).all(1)
                a = 1.0 - math.exp(-frame_dt / p.appearance_memory_s)
                new = np.where(known[:, None], (1 - a) * old + a * lk, lk)
                self._look[mt[have]] = new[have]
        # tentative tracks that missed this frame die; confirmed ones after lost_track_s
        alive = ~(~confirmed & track_free) & (float(t_s) - self._t_upd <= self.lost_track_s + 1e-9)
        # confirm
        newly = (self._id < 0) & (self._hits >= self.min_hits) & alive
        for i in np.flatnonzero(newly):
            self._id[i] = self._next_id
            self.key_to_id[int(self._key[i])] = self._next_id
            self._next_id += 1
        self._keep(alive)
        spawn = np.flatnonzero(high & free)
        if len(spawn):
            ratio = np.where(has_head[spawn] & ~syn[spawn], log_h[spawn] - z[spawn, 2],
                             p.body_head_log_ratio)
            det_key[spawn] = self._spawn(z[spawn], r[spawn], float(t_s), ratio,
                                         None if looks is None else looks[spawn])
            if self.min_hits <= 1:
                for k in det_key[spawn]:
                    i = int(np.flatnonzero(self._key == k)[0])
                    self._id[i] = self._next_id
                    self.key_to_id[int(k)] = self._next_id
                    self._next_id += 1
        tid = np.array([self.key_to_id.get(int(k), -1) for k in det_key], np.int64)
        return StepOutput(key=det_key, track_id=tid)

    def _rescue(self, z: np.ndarray, r: np.ndarray, det_ok: np.ndarray, free: np.ndarray,
                track_free: np.ndarray, confirmed: np.ndarray,
                matched_tracks: list[np.ndarray], matched_dets: list[np.ndarray]) -> None:
        """Second chance for a confirmed track left without a detection: the one detection
        left within the wider ``rescue_gate_chi2``, where no other track and no other
        detection is within that gate of either (isolated: nobody else it could be)."""
        g = float(self.params.rescue_gate_chi2)  # type: ignore[arg-type]
        ti = np.flatnonzero(confirmed & track_free)
        if len(ti) == 0 or not (det_ok & free).any():
            return
        all_d = np.flatnonzero(det_ok)
        near = self._innovations(np.arange(len(self._key)), z[all_d], r[all_d])[0] <= g
        row = near[ti]
        k = row.argmax(axis=1)  # the one detection near each candidate track
        d = all_d[k]
        take = (row.sum(axis=1) == 1) & free[d] & (near[:, k].sum(axis=0) == 1)
        if take.any():
            a, b = ti[take], d[take]
            track_free[a] = False
            free[b] = False
            matched_tracks.append(a)
            matched_dets.append(b)

    def _innovations(self, tracks: np.ndarray, z: np.ndarray, r: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """(T, N) squared Mahalanobis distances of the innovations of tracks x detections
        and (T, N, 3, 3) their covariances."""
        S = self._P[tracks][:, None, :3, :3] + r[None, :, :, None] * np.eye(3)
        y = z[None, :, :] - self._x[tracks][:, None, :3]
        return np.einsum("tni,tnij,tnj->tn", y, np.linalg.inv(S), y), S

    def _keep(self, m: np.ndarray) -> None:
        if m.all():
            return
        self._x, self._P, self._key = self._x[m], self._P[m], self._key[m]
        self._id, self._hits, self._t_upd = self._id[m], self._hits[m], self._t_upd[m]
        self._ratio = self._ratio[m]
        if self._look is not None:
            self._look = self._look[m]
