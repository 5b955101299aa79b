"""Offline re-linking of person-track fragments by appearance and motion.

Why: the Kalman person tracker ends a track where its association is contested (two
people's heads overlap, :class:`~optincam.vision.kalman_tracker.KalmanTrackerParams`'
``contest_margin``) rather than risk handing it to the other person, so in crowds a
person's track is cut every few seconds. Every cut costs the matcher evidence: a fragment
must gather it again before it can be shown. From the image geometry alone the cut is
ambiguous (that is why it was cut; on the simulator the mutually nearest continuation by
motion alone was the same person in only about 63% of the cuts), but the video says more:
the clothes. Offline, with the whole recording at hand, the fragments on both sides of a
cut can be compared.

A link from fragment ``a`` (ending) to fragment ``b`` (starting after it, within
``max_gap_s``) costs ``d2 + appearance_weight * dist`` where

* ``d2``: the squared Mahalanobis distance (3 degrees of freedom, the tracker's head-space
  measurement ``(u, v, log size)``, :func:`~optincam.vision.kalman_tracker.measurements`)
  between ``a``'s state at its end predicted to ``b``'s start and ``b``'s state at its
  start, each from a constant-velocity filter over ``end_rows`` rows at that end (run
  forwards over ``a``'s last rows, backwards over ``b``'s first ones) with the tracker's
  noise; a pair with ``d2 > gate_chi2`` is no candidate;
* ``dist``: the Bhattacharyya distance (0 same, 1 disjoint) between the mean HSV colour
  histograms of the two ends' body regions (the middle half of the box's width, from 20%
  to 90% of its height, where no nearer box covers it: the person's clothes, not the head,
  the floor or the occluder).

A link is made only where it is the cheapest candidate of both fragments and every other
candidate of either (another successor of ``a``, another predecessor of ``b``) costs at
least ``margin`` more: the same kind of test as the tracker's contest, over the fragments'
ends instead of one frame. Ends without a usable histogram link to nothing (fails
closed). Linked fragments take the first fragment's id; ``fragment_id`` keeps the
tracker's.

Offline only (the margin compares with fragments that start later) and only with a video.
Measured on the real PETS 2009 video with simulated tags (``benchmarks/pets_layouts.py``,
docs/RESULTS.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace

import numpy as np

from optincam.io.tables import Tracklets
from optincam.vision.kalman_tracker import KalmanTrackerParams, measurements

__all__ = ["LinkConfig", "LinkResult", "body_histograms", "end_appearance", "end_states",
           "link_fragments", "link_pairs", "relabel"]


@dataclass(frozen=True)
class LinkConfig:
    """Fragment linking (offline, with a video).

    Attributes:
        enabled: Link fragments in offline runs of recordings with a video.
        max_gap_s: Longest time from a fragment's last row to its successor's first.
        end_rows: Rows at each end of a fragment for its appearance and motion state.
        gate_chi2: Largest squared Mahalanobis distance of the motion term (the tracker's
            ``gate_chi2``, 99% for 3 degrees of freedom).
        appearance_weight: Weight of the Bhattacharyya distance in the link cost (the
            motion term is a chi-square: 20 makes the typical gap between one person's
            and two people's clothes, about 0.25 against 0.6, worth some 7 units).
        margin: Least amount every other candidate of either fragment must cost more
            (the tracker's ``contest_margin``).
        hist_bins: HSV histogram bins (hue, saturation, value).
        min_pixels: Fewest unoccluded body pixels for a row's histogram.
        whole_every: Every this many rows of a track (with its end rows) make its whole
            appearance.
    """

    enabled: bool = True
    max_gap_s: float = 1.5
    end_rows: int = 7
    gate_chi2: float = 11.3
    appearance_weight: float = 20.0
    margin: float = 4.0
    hist_bins: tuple[int, int, int] = (8, 4, 4)
    min_pixels: int = 20
    whole_every: int = 5

    def __post_init__(self) -> None:
        for name in ("max_gap_s", "gate_chi2", "appearance_weight", "margin"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"LinkConfig.{name} must be finite and >= 0, got {v}")
        if int(self.end_rows) < 1:
            raise ValueError(f"LinkConfig.end_rows must be >= 1, got {self.end_rows}")
        if len(self.hist_bins) != 3 or min(int(b) for b in self.hist_bins) < 1:
            raise ValueError(f"LinkConfig.hist_bins must be 3 positive counts, got "
                             f"{self.hist_bins}")


@dataclass
class LinkResult:
    """Linked tracklets and what was linked.

    Attributes:
        tracklets: The tracklets with linked fragments under the first one's id
            (``extra["fragment_id"]``: the tracker's id).
        links: (L, 2) ``(earlier, later)`` fragment ids linked.
        candidates: Candidate pairs considered (within the gap and the motion gate).
    """

    tracklets: Tracklets
    links: np.ndarray
    candidates: int


# ------------------------------------------------------------------------- appearance
def body_histograms(image: np.ndarray, xyxy: np.ndarray, config: LinkConfig = LinkConfig()
                    ) -> np.ndarray:
    """HSV colour histograms of the body regions of the boxes of one frame.

    The region is the middle half of the box's width from 20% to 90% of its height;
    pixels inside a nearer box (one whose bottom edge is lower in the image) are left out.

    Args:
        image: (H, W, 3) BGR uint8 frame.
        xyxy: (N, 4) all person boxes of the frame, pixels.
        config: Bins and the least pixel count.

    Returns:
        (N, prod(hist_bins)) histograms summing to 1; NaN rows where fewer than
        ``min_pixels`` pixels are left.
    """
    import cv2

    b = np.asarray(xyxy, float).reshape(-1, 4)
    bins = [int(x) for x in config.hist_bins]
    out = np.full((len(b), int(np.prod(bins))), np.nan, np.float32)
    if len(b) == 0:
        return out
    h_img, w_img = image.shape[:2]
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    w, h = b[:, 2] - b[:, 0], b[:, 3] - b[:, 1]
    x0 = np.clip(np.floor(b[:, 0] + 0.25 * w), 0, w_img).astype(int)
    x1 = np.clip(np.ceil(b[:, 2] - 0.25 * w), 0, w_img).astype(int)
    y0 = np.clip(np.floor(b[:, 1] + 0.2 * h), 0, h_img).astype(int)
    y1 = np.clip(np.ceil(b[:, 1] + 0.9 * h), 0, h_img).astype(int)
    for i in range(len(b)):
        if x1[i] - x0[i] < 2 or y1[i] - y0[i] < 2 or not np.isfinite(b[i]).all():
            continue
        mask = np.full((y1[i] - y0[i], x1[i] - x0[i]), 255, np.uint8)
        for j in np.flatnonzero(b[:, 3] > b[i, 3]):  # nearer people occlude
            xa = int(max(x0[i], np.floor(b[j, 0]))) - x0[i]
            xb = int(min(x1[i], np.ceil(b[j, 2]))) - x0[i]
            ya = int(max(y0[i], np.floor(b[j, 1]))) - y0[i]
            yb = int(min(y1[i], np.ceil(b[j, 3]))) - y0[i]
            if xb > xa and yb > ya:
                mask[ya:yb, xa:xb] = 0
        if int(np.count_nonzero(mask)) < config.min_pixels:
            continue
        hist = cv2.calcHist([hsv[y0[i]:y1[i], x0[i]:x1[i]]], [0, 1, 2], mask, bins,
                            [0, 180, 0, 256, 0, 256]).ravel()
        out[i] = hist / max(float(hist.sum()), 1e-12)
    return out


def _end_rows(tracklets: Tracklets, k: int) -> tuple[np.ndarray, list[np.ndarray],
                                                     list[np.ndarray]]:
    """Track ids and, per track, its first and last ``k`` rows (in time order)."""
    order = np.lexsort((tracklets.t_s, tracklets.track_id))
    ids, start = np.unique(tracklets.track_id[order], return_index=True)
    stop = np.append(start[1:], len(order))
    first = [order[a:min(a + k, b)] for a, b in zip(start, stop, strict=True)]
    last = [order[max(a, b - k):b] for a, b in zip(start, stop, strict=True)]
    return ids, first, last


def end_appearance(tracklets: Tracklets, images: Iterable[tuple[int, np.ndarray]],
                   config: LinkConfig = LinkConfig()
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Mean body histograms at the start and the end of every track.

    Args:
        tracklets: All tracked people.
        images: ``(frame, image)`` pairs in any order; frames without an end row are
            skipped without computing anything.
        config: Rows per end, bins.

    Returns:
        ``(track_ids (T,), start (T, D), end (T, D), whole (T, D))``: the mean over the
        ``end_rows`` rows at each end and over the whole track (its end rows and every
        ``whole_every``-th row); NaN rows where no such row had a usable histogram.
    """
    ids, first, last = _end_rows(tracklets, int(config.end_rows))
    order_t = np.lexsort((tracklets.t_s, tracklets.track_id))
    _, start = np.unique(tracklets.track_id[order_t], return_index=True)
    step = max(1, int(config.whole_every))
    pos = np.arange(len(order_t)) - np.repeat(start, np.diff(np.append(start, len(order_t))))
    sampled = order_t[pos % step == 0]
    need = np.unique(np.concatenate(first + last + [sampled])) if len(ids) else \
        np.zeros(0, int)
    frames_needed = set(tracklets.frame[need].tolist())
    by_frame: dict[int, np.ndarray] = {}
    order = np.argsort(tracklets.frame, kind="stable")
    f_sorted = tracklets.frame[order]
    hist = np.full((len(tracklets), int(np.prod(config.hist_bins))), np.nan, np.float32)
    for f, img in images:
        f = int(f)
        if f not in frames_needed:
            continue
        lo, hi = np.searchsorted(f_sorted, [f, f + 1])
        rows = by_frame.get(f, order[lo:hi])
        hist[rows] = body_histograms(img, tracklets.xyxy[rows], config)
    d = hist.shape[1]

    def mean(rows: np.ndarray) -> np.ndarray:
        h = hist[rows]
        h = h[np.isfinite(h).all(1)]
        return h.mean(0) if len(h) else np.full(d, np.nan, np.float32)

    whole = [np.concatenate([a, b, sampled[tracklets.track_id[sampled] == t]])
             for t, a, b in zip(ids, first, last, strict=True)]
    return ids, np.array([mean(r) for r in first]).reshape(-1, d), \
        np.array([mean(r) for r in last]).reshape(-1, d), \
        np.array([mean(r) for r in whole]).reshape(-1, d)


# ------------------------------------------------------------------------- motion
def _cv_filter(t: np.ndarray, z: np.ndarray, r: np.ndarray, person_h: float,
               p: KalmanTrackerParams) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity filter, one independent (position, velocity) pair per axis of
    ``z`` (the tracker's model is diagonal per axis), over rows in the given order
    (times may decrease: a backward pass). Returns the last state (3, 2) and its
    covariance (3, 2, 2), velocities in units per second of ``t``'s direction."""
    qa = np.array([(p.accel_rel * person_h) ** 2] * 2 + [p.log_size_accel ** 2])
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


def _cv_predict(x: np.ndarray, P: np.ndarray, dt: float, qa: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
    return x @ F.T, F @ P @ F.T + qa[:, None, None] * Q


def end_states(tracklets: Tracklets, config: LinkConfig = LinkConfig(),
               tracker: KalmanTrackerParams | None = None) -> dict[str, np.ndarray]:
    """Head-space motion states at both ends of every track, with the person tracker's
    noise model (``tracker``).

    Returns:
        ``track_id (T,)``, ``t_first``/``t_last (T,)``, ``start_x``/``end_x (T, 3, 2)``
        (per axis ``(value, rate per second forward in time)``), ``start_P``/``end_P
        (T, 3, 2, 2)`` and ``person_h (T,)`` (median box height, pixels).
    """
    p = KalmanTrackerParams() if tracker is None else tracker
    ids, first, last = _end_rows(tracklets, int(config.end_rows))
    z, r = measurements(tracklets.xyxy, tracklets.head_xyxy, p)
    n = len(ids)
    out = {"track_id": ids, "t_first": np.zeros(n), "t_last": np.zeros(n),
           "start_x": np.zeros((n, 3, 2)), "end_x": np.zeros((n, 3, 2)),
           "start_P": np.zeros((n, 3, 2, 2)), "end_P": np.zeros((n, 3, 2, 2)),
           "person_h": np.zeros(n)}
    h_all = tracklets.xyxy[:, 3] - tracklets.xyxy[:, 1]
    for i in range(n):
        a, b = first[i], last[i]
        h = float(np.median(h_all[np.concatenate([a, b])]))
        out["person_h"][i] = h
        out["t_first"][i], out["t_last"][i] = tracklets.t_s[a[0]], tracklets.t_s[b[-1]]
        out["end_x"][i], out["end_P"][i] = _cv_filter(tracklets.t_s[b], z[b], r[b], h, p)
        xs, ps = _cv_filter(tracklets.t_s[a][::-1], z[a][::-1], r[a][::-1], h, p)
        xs[:, 1] *= -1.0  # the backward pass's rate is per second backwards in time
        ps[:, 0, 1] *= -1.0
        ps[:, 1, 0] *= -1.0
        out["start_x"][i], out["start_P"][i] = xs, ps
    return out


# ------------------------------------------------------------------------- linking
def link_pairs(states: dict[str, np.ndarray], start_hist: np.ndarray, end_hist: np.ndarray,
               whole_hist: np.ndarray | None = None, config: LinkConfig = LinkConfig(),
               tracker: KalmanTrackerParams | None = None) -> tuple[np.ndarray, int]:
    """The links between fragment ends (see the module docstring).

    Args:
        states: From :func:`end_states`.
        start_hist: (T, D) start histograms, rows as ``states["track_id"]``.
        end_hist: (T, D) end histograms.
        whole_hist: (T, D) whole-track histograms (None: not used).
        config: Gap, gate, weight, margin.
        tracker: The person tracker's noise model (as for :func:`end_states`).

    Returns:
        ``((L, 2) (earlier, later) track ids, number of candidate pairs)``.
    """
    ids = states["track_id"]
    n = len(ids)
    if n < 2:
        return np.zeros((0, 2), np.int64), 0
    p = KalmanTrackerParams() if tracker is None else tracker
    gap = states["t_first"][None, :] - states["t_last"][:, None]  # (a ends, b starts)
    cand = (gap > 0) & (gap <= config.max_gap_s + 1e-9)
    ai, bi = np.nonzero(cand)
    cost = np.full(len(ai), np.inf)
    for k, (a, b) in enumerate(zip(ai, bi, strict=True)):
        h = states["person_h"][a]
        qa = np.array([(p.accel_rel * h) ** 2] * 2 + [p.log_size_accel ** 2])
        x, P = _cv_predict(states["end_x"][a], states["end_P"][a], float(gap[a, b]), qa)
        y = x[:, 0] - states["start_x"][b][:, 0]
        s = P[:, 0, 0] + states["start_P"][b][:, 0, 0]
        d2 = float(np.sum(y * y / s))
        if d2 > config.gate_chi2:
            continue
        dist = _bhattacharyya(end_hist[a], start_hist[b])
        if whole_hist is not None:
            dist = max(dist, _bhattacharyya(whole_hist[a], whole_hist[b]))
        if not np.isfinite(dist):
            continue  # no appearance at one of the ends: no link
        cost[k] = d2 + config.appearance_weight * dist
    ok = np.isfinite(cost)
    ai, bi, cost = ai[ok], bi[ok], cost[ok]
    links: list[tuple[int, int]] = []
    for k in range(len(ai)):
        a, b, c = ai[k], bi[k], cost[k]
        others = ((ai == a) | (bi == b))
        others[k] = False
        if (cost[ai == a] < c).any() or (cost[bi == b] < c).any():
            continue  # not the cheapest of both fragments
        if others.any() and float(cost[others].min()) - c < config.margin:
            continue  # another candidate nearly as cheap: ambiguous
        links.append((int(ids[a]), int(ids[b])))
    return np.array(links, np.int64).reshape(-1, 2), int(len(ai))


def _bhattacharyya(p: np.ndarray, q: np.ndarray) -> float:
    """Bhattacharyya distance of two histograms (0 same, 1 disjoint; NaN if either is)."""
    bc = float(np.sum(np.sqrt(np.maximum(p, 0) * np.maximum(q, 0))))
    return float(np.sqrt(max(0.0, 1.0 - bc))) if np.isfinite(bc) else math.nan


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


def link_fragments(tracklets: Tracklets, images: Iterable[tuple[int, np.ndarray]] | Iterator,
                   config: LinkConfig = LinkConfig(),
                   tracker: KalmanTrackerParams | None = None) -> LinkResult:
    """Link fragments of the same person across the tracker's cuts (module docstring).

    Args:
        tracklets: Offline tracklets of a whole recording.
        images: ``(frame, BGR image)`` of the recording's frames (only the frames with a
            fragment's end rows are used).
        config: Parameters.
        tracker: The person tracker's noise model (the motion term).

    Returns:
        The relabelled tracklets and the links.
    """
    if len(tracklets) == 0:
        return LinkResult(tracklets, np.zeros((0, 2), np.int64), 0)
    _, start_h, end_h, whole_h = end_appearance(tracklets, images, config)
    states = end_states(tracklets, config, tracker)
    links, n_cand = link_pairs(states, start_h, end_h, whole_h, config, tracker)
    return LinkResult(relabel(tracklets, links), links, n_cand)
