"""Re-linking of person-track fragments by appearance and motion.

Why: the Kalman person tracker ends a track where its association is contested (two
people's heads overlap, :class:`~optincam.vision.kalman_tracker.KalmanTrackerParams`'
``contest_margin``) rather than risk handing it to the other person, so in crowds a
person's track is cut every few seconds, and every cut costs the matcher evidence: a
fragment must gather it again before it can be shown. From the boxes alone the cut is
ambiguous (that is why it was cut: ``benchmarks/linking.py`` measures how many cuts the
motion alone re-links safely, and how many the clothes do), but the video shows the
clothes (:mod:`~optincam.vision.appearance`).

A link from fragment ``a`` (ending) to fragment ``b`` (starting after it, within
``max_gap_s``) costs ``d2 + appearance_weight * dist`` where

* ``d2``: the squared Mahalanobis distance (3 degrees of freedom, in the tracker's
  head-space measurement ``(u, v, log size)``,
  :func:`~optincam.vision.kalman_tracker.measurements`) between ``a``'s state at its end
  predicted to ``b``'s start and ``b``'s state at its start, each from a constant-velocity
  filter over ``end_rows`` rows at that end (forwards over ``a``'s last rows, backwards
  over ``b``'s first ones) with the tracker's noise; beyond ``gate_chi2``: no candidate;
* ``dist``: the Bhattacharyya distance between the mean body histograms of ``a``'s last
  and ``b``'s first ``end_rows`` rows (offline, the larger of that and the distance of
  the two fragments' whole looks). An end without a usable histogram links to nothing,
  and neither do looks farther apart than ``check_threshold`` (the appearance check
  would take them for two people).

A link is made only where it is the cheapest candidate of both fragments and every other
candidate of either (another successor of ``a``, another predecessor of ``b``) costs at
least ``margin`` more: the tracker's contest test, over the fragments' ends instead of one
frame. Linked fragments take the first fragment's id; ``extra["fragment_id"]`` keeps the
tracker's. Online (:func:`link_fragments_online`) each decision uses only the rows known
when it is made and relabels only the rows after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from optincam.io.tables import Tracklets
from optincam.vision.appearance import AppearanceConfig, bhattacharyya
from optincam.vision.kalman_tracker import KalmanTrackerParams, measurements

__all__ = ["LinkResult", "link_fragments", "link_fragments_online", "relabel"]

_DEFAULT = AppearanceConfig()


@dataclass
class LinkResult:
    """Linked tracklets and what was linked.

    Attributes:
        tracklets: The tracklets with linked fragments under the first one's id
            (``extra["fragment_id"]``: the tracker's id).
        links: (L, 2) ``(earlier, later)`` fragment ids linked.
        candidates: Candidate pairs considered (within the gap and the motion gate, both
            ends with a look).
    """

    tracklets: Tracklets
    links: np.ndarray
    candidates: int


class _Tracks:
    """Per track (sorted ids): its rows in time order, first and last times, median box
    height, and the measurements of all rows."""

    def __init__(self, tracklets: Tracklets, tracker: KalmanTrackerParams) -> None:
        self.t = tracklets.t_s
        order = np.lexsort((tracklets.t_s, tracklets.track_id))
        self.ids, start = np.unique(tracklets.track_id[order], return_index=True)
        stop = np.append(start[1:], len(order))
        self.rows = [order[a:b] for a, b in zip(start, stop, strict=True)]
        self.times = [tracklets.t_s[r] for r in self.rows]
        self.t_first = tracklets.t_s[order[start]] if len(order) else np.zeros(0)
        self.t_last = tracklets.t_s[order[stop - 1]] if len(order) else np.zeros(0)
        self.box_h = tracklets.xyxy[:, 3] - tracklets.xyxy[:, 1]
        self.person_h = np.array([float(np.median(self.box_h[r])) for r in self.rows])
        self.z, self.r = measurements(tracklets.xyxy, tracklets.head_xyxy, tracker)
        self.p = tracker

    def known(self, i: int, t: float) -> np.ndarray:
        """Track ``i``'s rows up to time ``t`` (time order)."""
        return self.rows[i][:int(np.searchsorted(self.times[i], t + 1e-9, side="right"))]

    def end_state(self, person_h: float, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """State at the last of ``rows`` (time order), filtered forwards; ``person_h``
        (box height, pixels) scales the noise."""
        return _cv_filter(self.t[rows], self.z[rows], self.r[rows], person_h, self.p)

    def start_state(self, person_h: float, rows: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """State at the first of ``rows`` (time order), filtered backwards; rates per
        second forwards in time."""
        x, P = _cv_filter(self.t[rows][::-1], self.z[rows][::-1], self.r[rows][::-1],
                          person_h, self.p)
        x[:, 1] *= -1.0
        P[:, 0, 1] *= -1.0
        P[:, 1, 0] *= -1.0
        return x, P


def _cv_filter(t: np.ndarray, z: np.ndarray, r: np.ndarray, person_h: float,
               p: KalmanTrackerParams) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity filter with the tracker's noise, one independent (value, rate)
    pair per axis of ``z`` (the tracker's model is diagonal per axis), over rows in the
    given order (times may decrease: a backward pass). Returns the last state (3, 2) and
    its covariance (3, 2, 2)."""
    qa = _accel_var(person_h, p)
    x = np.zeros((3, 2))
    x[:, 0] = z[0]
    P = np.zeros((3, 2, 2))
    P[:, 0, 0] = r[0]
    P[:, 1, 1] = [(p.init_velocity_rel * person_h) ** 2] * 2 + [p.init_log_size_velocity ** 2]
    for i in range(1, len(t)):
        x, P = _cv_predict(x, P, abs(float(t[i] - t[i - 1])), qa)
        s = P[:, 0, 0] + r[i]
        k = P[:, :, 0] / s[:, None]
        x = x + k * (z[i] - x[:, 0])[:, None]
        P = P - k[:, :, None] * P[:, 0, None, :]
    return x, P


def _accel_var(person_h: float, p: KalmanTrackerParams) -> np.ndarray:
    return np.array([(p.accel_rel * person_h) ** 2] * 2 + [p.log_size_accel ** 2])


def _cv_predict(x: np.ndarray, P: np.ndarray, dt: float, qa: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
    return x @ F.T, F @ P @ F.T + qa[:, None, None] * Q


def _mean_hist(hist: np.ndarray, rows: np.ndarray) -> np.ndarray:
    h = hist[rows]
    h = h[np.isfinite(h).all(1)]
    return h.mean(0) if len(h) else np.full(hist.shape[1], np.nan)


def _link_cost(end: tuple[np.ndarray, np.ndarray], person_h: float, gap_s: float,
               start: tuple[np.ndarray, np.ndarray], dist: float, config: AppearanceConfig,
               p: KalmanTrackerParams) -> float:
    """Cost of one link: inf outside the motion gate, without a look (``dist`` NaN) or
    with looks farther apart than ``check_threshold`` (not one person, whatever else is
    near)."""
    if not (math.isfinite(dist) and dist <= config.check_threshold):
        return math.inf
    x, P = _cv_predict(end[0], end[1], gap_s, _accel_var(person_h, p))
    y = x[:, 0] - start[0][:, 0]
    d2 = float(np.sum(y * y / (P[:, 0, 0] + start[1][:, 0, 0])))
    if d2 > config.gate_chi2:
        return math.inf
    return d2 + config.appearance_weight * dist


def _decide(pairs: list[tuple[int, int]], costs: list[float], margin: float
            ) -> list[tuple[int, int]]:
    """The pairs that are the cheapest of both their fragments with every other candidate
    of either at least ``margin`` (> 0) dearer: each fragment in at most one of them."""
    inf = math.inf
    best: dict[tuple[int, int], list[float]] = {}  # (side, fragment) -> [best, second]
    for (a, b), c in zip(pairs, costs, strict=True):
        for key in ((0, a), (1, b)):
            v = best.setdefault(key, [inf, inf])
            if c < v[0]:
                v[0], v[1] = c, v[0]
            elif c < v[1]:
                v[1] = c
    out = []
    for (a, b), c in zip(pairs, costs, strict=True):
        ba, bb = best[(0, a)], best[(1, b)]
        if c == ba[0] and c == bb[0] and min(ba[1], bb[1]) - c >= margin:
            out.append((a, b))
    return out


def relabel(tracklets: Tracklets, links: np.ndarray) -> Tracklets:
    """Put each chain of linked fragments under its first fragment's id (the tracker's
    ids are kept in ``extra["fragment_id"]``)."""
    parent: dict[int, int] = {}
    for a, b in np.asarray(links, np.int64).reshape(-1, 2):
        parent[int(b)] = int(a)

    def root(x: int) -> int:
        while x in parent:
            x = parent[x]
        return x

    uniq, inv = np.unique(tracklets.track_id, return_inverse=True)
    new = np.array([root(int(x)) for x in uniq], np.int64)[inv]
    extra = dict(tracklets.extra)
    extra.setdefault("fragment_id", tracklets.track_id.copy())
    return replace(tracklets, track_id=new, extra=extra)


def link_fragments(tracklets: Tracklets, hist: np.ndarray,
                   config: AppearanceConfig = _DEFAULT,
                   tracker: KalmanTrackerParams | None = None) -> LinkResult:
    """Link fragments of the same person across the tracker's cuts, offline.

    Args:
        tracklets: Tracklets of a whole recording.
        hist: (N, D) row body histograms
            (:func:`~optincam.vision.appearance.row_histograms`; NaN rows: none).
        config: Gap, rows per end, gate, weight, margin.
        tracker: The person tracker's noise model (the motion term).

    Returns:
        The relabelled tracklets and the links.
    """
    p = KalmanTrackerParams() if tracker is None else tracker
    if len(tracklets) == 0:
        return LinkResult(tracklets, np.zeros((0, 2), np.int64), 0)
    tr = _Tracks(tracklets, p)
    k = int(config.end_rows)
    step = int(config.whole_every)
    ends = [tr.end_state(tr.person_h[i], r[-k:]) for i, r in enumerate(tr.rows)]
    starts = [tr.start_state(tr.person_h[i], r[:k]) for i, r in enumerate(tr.rows)]
    end_h = [_mean_hist(hist, r[-k:]) for r in tr.rows]
    start_h = [_mean_hist(hist, r[:k]) for r in tr.rows]
    whole_h = [_mean_hist(hist, np.concatenate([r[:k], r[::step], r[-k:]])) for r in tr.rows]
    by_start = np.argsort(tr.t_first, kind="stable")
    t_sorted = tr.t_first[by_start]
    pairs, costs = [], []
    for a in range(len(tr.ids)):
        lo, hi = np.searchsorted(t_sorted, [tr.t_last[a] + 1e-12,
                                            tr.t_last[a] + config.max_gap_s + 1e-9],
                                 side="right")
        for b in by_start[lo:hi].tolist():
            gap = float(tr.t_first[b] - tr.t_last[a])
            d_end = bhattacharyya(end_h[a], start_h[b])
            d_whole = bhattacharyya(whole_h[a], whole_h[b])
            if not (gap > 0 and math.isfinite(d_end) and math.isfinite(d_whole)):
                continue
            c = _link_cost(ends[a], tr.person_h[a], gap, starts[b], max(d_end, d_whole),
                           config, p)
            if math.isfinite(c):
                pairs.append((a, b))
                costs.append(c)
    links = np.array([(tr.ids[a], tr.ids[b]) for a, b in _decide(pairs, costs, config.margin)],
                     np.int64).reshape(-1, 2)
    return LinkResult(relabel(tracklets, links), links, len(pairs))


def link_fragments_online(tracklets: Tracklets, hist: np.ndarray,
                          config: AppearanceConfig = _DEFAULT,
                          tracker: KalmanTrackerParams | None = None,
                          lost_track_s: float = 1.0) -> LinkResult:
    """The causal form of :func:`link_fragments`, for online runs.

    Each ended fragment ``a`` is judged once, at ``t_dec``: the first frame (with rows)
    after ``t_last(a) + max(lost_track_s, max_gap_s)``, when the tracker has dropped
    ``a`` (it may still give ``a`` a detection in the first frame after
    ``lost_track_s``: it associates before it drops tracks) and every fragment that may
    continue it has started. Only the rows up to ``t_dec`` count: the candidate
    successors' first rows so far (a successor needs ``end_rows`` of them), their
    candidate predecessors' last rows so far, the box heights that scale the motion
    noise from those rows too; the same costs, mutual best and margin as
    offline, without the whole-fragment look (the successor's is not known yet). Only
    the successor's rows after ``t_dec`` take ``a``'s id: the rows up to any frame come
    out the same from the recording cut at that frame, so a matcher that decides each
    frame from the rows up to it stays causal.

    Args:
        tracklets: Online (causal) tracklets of a recording.
        hist: (N, D) row body histograms.
        config: Parameters.
        tracker: The person tracker's noise model.
        lost_track_s: The tracker's ``lost_track_s``.

    Returns:
        The relabelled tracklets and the links ``(earlier, later)`` fragment ids that
        relabelled rows (a successor that ended before the decision counts none).
    """
    p = KalmanTrackerParams() if tracker is None else tracker
    if len(tracklets) == 0:
        return LinkResult(tracklets, np.zeros((0, 2), np.int64), 0)
    tr = _Tracks(tracklets, p)
    k = int(config.end_rows)
    gap_max = float(config.max_gap_s) + 1e-9
    wait = max(float(lost_track_s), float(config.max_gap_s))
    times = np.unique(tracklets.t_s)
    by_start = np.argsort(tr.t_first, kind="stable")
    t_sorted = tr.t_first[by_start]
    taken = np.zeros(len(tr.ids), bool)
    new = tracklets.track_id.copy()
    root: dict[int, int] = {}
    links: list[tuple[int, int]] = []
    n_cand = 0
    end_cache: dict[tuple[int, int], tuple] = {}
    for a in np.argsort(tr.t_last, kind="stable").tolist():
        i_dec = int(np.searchsorted(times, tr.t_last[a] + wait + 1e-9, side="right"))
        if i_dec >= len(times):
            continue
        t_dec = float(times[i_dec])
        lo, hi = np.searchsorted(t_sorted, [tr.t_last[a] + 1e-12, tr.t_last[a] + gap_max],
                                 side="right")
        succ = by_start[lo:hi]
        if len(succ) == 0:
            continue
        # the rows known at t_dec, of the tracks that may take part; everything from them
        near = np.flatnonzero((tr.t_first <= t_dec)
                              & (tr.t_last >= float(tr.t_first[succ].min()) - gap_max))
        known = {i: tr.known(i, t_dec) for i in near.tolist()}
        start = {}
        for b in succ.tolist():
            rb = known[b][:k]
            h_b = float(np.median(tr.box_h[known[b]]))
            start[b] = (tr.start_state(h_b, rb), _mean_hist(hist, rb), len(known[b]))
        pairs, costs = [], []
        for a2, rows in known.items():
            if len(rows) == 0:
                continue
            gaps = tr.t_first[succ] - tr.t[rows[-1]]
            ok = (gaps > 0) & (gaps <= gap_max)
            if not ok.any():
                continue
            key = (a2, len(rows))
            if key not in end_cache:  # the same known rows give the same end
                h_a = float(np.median(tr.box_h[rows]))
                end_cache[key] = (tr.end_state(h_a, rows[-k:]), h_a,
                                  _mean_hist(hist, rows[-k:]))
            end, h_a, end_h = end_cache[key]
            for b, g in zip(succ[ok].tolist(), gaps[ok].tolist(), strict=True):
                st, st_h, _ = start[b]
                c = _link_cost(end, h_a, g, st, bhattacharyya(end_h, st_h), config, p)
                if math.isfinite(c):
                    pairs.append((a2, b))
                    costs.append(c)
        n_cand += sum(1 for a2, _ in pairs if a2 == a)
        for a2, b in _decide(pairs, costs, config.margin):
            if a2 != a or taken[b] or start[b][2] < k:
                continue
            taken[b] = True
            after = tr.rows[b][tr.times[b] > t_dec]
            if len(after) == 0:
                continue  # the successor ended before the decision: nothing to relabel
            r_id = root.get(int(tr.ids[a]), int(tr.ids[a]))
            root[int(tr.ids[b])] = r_id
            new[after] = r_id
            links.append((int(tr.ids[a]), int(tr.ids[b])))
    extra = dict(tracklets.extra)
    extra.setdefault("fragment_id", tracklets.track_id.copy())
    return LinkResult(replace(tracklets, track_id=new, extra=extra),
                      np.array(links, np.int64).reshape(-1, 2), n_cand)
