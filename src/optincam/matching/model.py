"""Which person track carries a tag: a hidden Markov model over the video's frames.

For one tag the hidden state at frame ``f`` is the track that carries it among the tracks
alive in that frame (from a track's first row to its last; a frame inside without a row
is a state without evidence), a *pending* track (one that ended at most
``link_window_s`` ago: its carrier is untracked but may be re-tracked as a new track), or
"in no track" (occluded, undetected, outside the view). Transitions come from the
tracks themselves:

* a carrier's track that continues keeps the tag, except that at ``leave_rate_per_s``,
  plus ``occlusion_rate_per_s`` times the track's largest box IoU with another track in
  the frame, the track stops being the carrier (an identity switch onto another person:
  trackers swap identities where boxes overlap);
* a track that ends hands its carrier to its pending state; a pending carrier enters a
  track that begins at ``x`` after a gap ``dt`` with probability ``link_share * g``,
  ``g = exp(-|x - x_end|^2 / (2 (link_sd_m^2 + (walk_speed_mps dt)^2)))`` the space-time
  kernel (where a walker could have got to); at the end of the window it is in no track;
* from "in no track" the carrier enters a track that begins in this frame with
  probability ``enter_new`` each, and an existing track at ``enter_rate_per_s`` each.

Emissions are the likelihood's weighed log-likelihoods (:mod:`optincam.matching.likelihood`),
one per state with a row; pending states and "in no track" have the untracked density.
Offline the posterior of each state is the forward-backward smoother's; online with a
delay ``d`` it is the fixed-lag smoother's over the frames up to ``t + d`` (with ``d = 0``,
the filter's). Both use the same forward recursion, whose message at a frame depends on
that frame and the frames before it only (a new track's kernel uses its first row's
position), so truncating the input never changes an earlier decision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CarrierModelConfig:
    """The carrier model's transition prior.

    Attributes:
        leave_rate_per_s: Rate at which a continuing track stops carrying the tag (an
            identity switch onto another person). Default 0.02 /s: about one switch in
            50 s of a track, the order of OC-SORT's identity switches per track-second
            in crowded MOT benchmarks (MOT17: ~1,000-2,000 IDSW over ~5*10^4
            track-seconds).
        occlusion_rate_per_s: The identity-switch rate added per unit of box IoU with
            another track. Default 1.0 /s: two coinciding boxes (IoU 1) for one second
            swap identities about as often as not (1 - e^-1 = 0.63); an IoU tracker
            cannot tell them apart, and motion tells little over a second of overlap.
        enter_new: Probability that an untracked carrier is the person of a track that
            begins in this frame, per new track. Default 0.5: as likely as not; the
            emissions decide.
        enter_rate_per_s: Rate at which an untracked carrier turns out to be the person of
            an existing track, per track. Default 0.02 /s: as ``leave_rate_per_s`` (the
            same identity switches, the other way).
        link_window_s: How long an ended track stays pending. Default 2.0 s: twice the
            person tracker's ``lost_track_s`` (1 s): a person it lost for longer than it
            keeps a track is re-tracked as a new one, typically within a second more.
        link_share: The probability that a pending carrier is re-tracked by a new track
            where the kernel is 1. Default 0.9: a lost carrier who reappears where they
            were lost is almost surely re-tracked there (the emissions still decide).
        link_sd_m: The kernel's spread at a zero gap. Default 0.5 m: a person's width
            plus the ground positions' own spread (~0.3 m).
        walk_speed_mps: The kernel's growth per second of gap. Default 1.4 m/s: the
            typical walking speed of pedestrians (1.2-1.5 m/s, e.g. the Highway
            Capacity Manual's 1.2 m/s design speed and measured means of ~1.4 m/s).
        min_stay_none: Least probability that "in no track" stays so over one frame (caps
            the entries when many tracks begin at once). Default 0.5.
    """

    leave_rate_per_s: float = 0.02
    occlusion_rate_per_s: float = 1.0
    enter_new: float = 0.5
    enter_rate_per_s: float = 0.02
    link_window_s: float = 2.0
    link_share: float = 0.9
    link_sd_m: float = 0.5
    walk_speed_mps: float = 1.4
    min_stay_none: float = 0.5

    def __post_init__(self) -> None:
        for name in ("leave_rate_per_s", "occlusion_rate_per_s", "enter_rate_per_s",
                     "link_window_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        for name in ("link_sd_m", "walk_speed_mps"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        for name in ("enter_new", "link_share", "min_stay_none"):
            v = float(getattr(self, name))
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v}")


@dataclass(frozen=True)
class FrameIndex:
    """The states of a recording grouped by frame, in time order.

    Every track has an *alive* state in every frame from its first row to its last (a
    frame inside that span without a row of the track is a state with no row), then a
    *pending* state in each frame up to ``link_window_s`` after its last row.

    Attributes:
        t_s: (F,) frame times (the distinct row times), increasing.
        start: (F + 1,) frame f's states are ``start[f]:start[f + 1]``; within a frame
            the alive states first (by track id), then the pending ones (by track id).
        row: (S,) the tracklet row of each state, -1 for none.
        track: (S,) track id of each state.
        pending: (S,) the state is a pending one.
        born: (S,) the state is its track's first alive one.
        link_g: (S,) for a born state, the largest kernel value to any pending track
            (diagnostics); the kernels themselves are made per transition.
        end_xy: dict track id -> (x, y) of its last row with a ground position.
        end_t: dict track id -> time of its last row.
        start_xy: (S,) for born states, the first row's ground position (NaN otherwise).
        overlap: (S,) the state's row's largest box IoU with another row of its frame (0
            without a row).
    """

    t_s: np.ndarray
    start: np.ndarray
    row: np.ndarray
    track: np.ndarray
    pending: np.ndarray
    born: np.ndarray
    end_xy: dict
    end_t: dict
    start_xy: np.ndarray
    overlap: np.ndarray

    @classmethod
    def build(cls, t_rows: np.ndarray, track_rows: np.ndarray, xy_rows: np.ndarray,
              link_window_s: float, overlap_rows: np.ndarray | None = None) -> FrameIndex:
        """The index of rows at ``t_rows`` of tracks ``track_rows`` with ground positions
        ``xy_rows`` (NaN: none) and (optional) box overlaps ``overlap_rows`` (R,)."""
        t_s, f_of = np.unique(t_rows, return_inverse=True)
        tracks, k_of = np.unique(track_rows, return_inverse=True)
        F, K = len(t_s), len(tracks)
        if F == 0:
            z = np.zeros(0, np.int64)
            return cls(t_s, np.zeros(1, np.int64), z, z, np.zeros(0, bool),
                       np.zeros(0, bool), {}, {}, np.zeros((0, 2)), np.zeros(0))
        first = np.full(K, F, np.int64)
        last = np.full(K, -1, np.int64)
        np.minimum.at(first, k_of, f_of)
        np.maximum.at(last, k_of, f_of)
        # pending frames: after the last, within the window
        pend_end = np.searchsorted(t_s, t_s[last] + link_window_s, side="right") - 1 \
            if link_window_s > 0 else last
        span = last - first + 1
        pspan = pend_end - last
        k_all = np.r_[np.repeat(np.arange(K), span), np.repeat(np.arange(K), pspan)]
        f_all = np.r_[
            np.concatenate([np.arange(a, b + 1) for a, b in zip(first, last, strict=True)]),
            np.concatenate([np.arange(a + 1, b + 1) for a, b in zip(last, pend_end,
                                                                     strict=True)]
                           or [np.zeros(0, np.int64)])].astype(np.int64)
        pend = np.r_[np.zeros(span.sum(), bool), np.ones(pspan.sum(), bool)]
        row = np.full(len(k_all), -1, np.int64)
        off = np.r_[0, np.cumsum(span)[:-1]]
        row[off[k_of] + (f_of - first[k_of])] = np.arange(len(t_rows))
        order = np.lexsort((k_all, pend, f_all))
        f_all, k_all, row, pend = f_all[order], k_all[order], row[order], pend[order]
        born = ~pend & (f_all == first[k_all])
        start = np.searchsorted(f_all, np.arange(F + 1)).astype(np.int64)
        # end and start positions (the first / last row with a ground position)
        ok = np.isfinite(xy_rows).all(1)
        end_xy, end_t = {}, {}
        by = np.lexsort((t_rows, track_rows))
        for i in by[ok[by]]:
            end_xy[int(track_rows[i])] = xy_rows[i]
        for i in by:
            end_t[int(track_rows[i])] = float(t_rows[i])
        start_xy = np.full((len(row), 2), np.nan)
        b = np.flatnonzero(born & (row >= 0))
        start_xy[b] = xy_rows[row[b]]
        overlap = np.zeros(len(row))
        if overlap_rows is not None:
            has = row >= 0
            overlap[has] = overlap_rows[row[has]]
        return cls(t_s, start, row, tracks[k_all], pend, born, end_xy, end_t, start_xy,
                   overlap)

    def rows(self, f: int) -> slice:
        return slice(int(self.start[f]), int(self.start[f + 1]))


@dataclass(frozen=True)
class _Step:
    """The transition f -> f + 1 as index arrays into the two frames' states (the last
    entry of each frame's vector is "in no track")."""

    cont_from: np.ndarray   # alive in f and f + 1
    cont_to: np.ndarray
    stay: np.ndarray        # per cont_from: probability of still carrying
    end_from: np.ndarray    # alive in f, ended: to its pending state in f + 1, or none
    end_to: np.ndarray      # -1: to none
    end_stay: np.ndarray    # per end_from: probability of not linking at once
    pend_from: np.ndarray   # pending in f, still pending in f + 1
    pend_to: np.ndarray
    pend_stay: np.ndarray   # per pend_from: probability of staying pending
    drop_from: np.ndarray   # pending in f whose window ends: to none
    link: np.ndarray        # (n_sources, n_new) link probabilities
    link_from: np.ndarray   # positions in f of link's rows: pending and ending states
    new_to: np.ndarray      # born states of f + 1
    p_new: float
    old_to: np.ndarray      # continuing alive states of f + 1 (entries from none)
    p_old: float
    p_none: float


def _step(ix: FrameIndex, f: int, cfg: CarrierModelConfig) -> _Step:
    a, b = ix.rows(f), ix.rows(f + 1)
    tf, tn = ix.track[a], ix.track[b]
    pf, pn = ix.pending[a], ix.pending[b]
    dt = float(ix.t_s[f + 1] - ix.t_s[f])
    key_f = {(int(t), bool(p)): i for i, (t, p) in enumerate(zip(tf, pf, strict=True))}
    key_n = {(int(t), bool(p)): i for i, (t, p) in enumerate(zip(tn, pn, strict=True))}
    cont_from, cont_to, end_from, end_to = [], [], [], []
    pend_from, pend_to, drop_from = [], [], []
    for (t, p), i in key_f.items():
        if not p:
            j = key_n.get((t, False))
            if j is not None:
                cont_from.append(i)
                cont_to.append(j)
            else:
                end_from.append(i)
                end_to.append(key_n.get((t, True), -1))
        else:
            j = key_n.get((t, True))
            (pend_from if j is not None else drop_from).append(i)
            if j is not None:
                pend_to.append(j)
    new_to = np.flatnonzero(ix.born[b])
    # link sources: pending states and tracks that end in this frame
    pend_all = np.r_[np.flatnonzero(pf), np.asarray(end_from, np.int64)].astype(np.int64)
    link = np.zeros((len(pend_all), len(new_to)))
    if len(pend_all) and len(new_to) and cfg.link_window_s > 0:
        sxy = ix.start_xy[b][new_to]
        t_new = float(ix.t_s[f + 1])
        for r, i in enumerate(pend_all):
            tid = int(tf[i])
            exy = ix.end_xy.get(tid)
            if exy is None:
                continue
            gap = max(t_new - ix.end_t[tid], 0.0)
            if gap > cfg.link_window_s:
                continue
            var = cfg.link_sd_m ** 2 + (cfg.walk_speed_mps * gap) ** 2
            g = np.exp(-0.5 * ((sxy - exy) ** 2).sum(1) / var)
            link[r] = cfg.link_share * np.where(np.isfinite(g), g, 0.0)
        tot = link.sum(1, keepdims=True)  # several new tracks near: at most link_share
        link = np.where(tot > cfg.link_share, link * cfg.link_share / np.maximum(tot, 1e-12),
                        link)
    pos = {int(i): r for r, i in enumerate(pend_all)}
    pend_stay = np.array([1.0 - link[pos[i]].sum() for i in pend_from]) if pend_from \
        else np.zeros(0)
    end_stay = np.array([1.0 - link[pos[i]].sum() for i in end_from]) if end_from \
        else np.zeros(0)
    cont_to_a = np.asarray(cont_to, np.int64)
    ov = ix.overlap[b][cont_to_a]
    stay = np.exp(-(cfg.leave_rate_per_s + cfg.occlusion_rate_per_s * ov) * dt)
    p_new = cfg.enter_new
    p_old = 1.0 - math.exp(-cfg.enter_rate_per_s * dt)
    total = p_new * len(new_to) + p_old * len(cont_to_a)
    cap = 1.0 - cfg.min_stay_none
    if total > cap and total > 0:
        p_new, p_old, total = p_new * cap / total, p_old * cap / total, cap
    return _Step(np.asarray(cont_from, np.int64), cont_to_a, stay,
                 np.asarray(end_from, np.int64), np.asarray(end_to, np.int64), end_stay,
                 np.asarray(pend_from, np.int64), np.asarray(pend_to, np.int64), pend_stay,
                 np.asarray(drop_from, np.int64), link, pend_all, new_to, p_new,
                 cont_to_a, p_old, 1.0 - total)


def _forward(alpha: np.ndarray, s: _Step, n_next: int) -> np.ndarray:
    """Prior over frame f + 1's states (its states, then "none") from f's posterior."""
    out = np.zeros(n_next + 1)
    carried = alpha[s.cont_from]
    out[s.cont_to] += s.stay * carried
    to_none = alpha[-1] + ((1.0 - s.stay) * carried).sum()
    e = alpha[s.end_from] * s.end_stay
    has = s.end_to >= 0
    out[s.end_to[has]] += e[has]
    to_none += e[~has].sum() + alpha[s.drop_from].sum()
    out[s.pend_to] += s.pend_stay * alpha[s.pend_from]
    if s.link.size:
        out[s.new_to] += alpha[s.link_from] @ s.link
        # a dropping pending state's linked mass does not go to none
        drop = np.isin(s.link_from, s.drop_from)
        to_none -= (alpha[s.link_from[drop]] * s.link[drop].sum(1)).sum()
    out[s.new_to] += s.p_new * to_none
    out[s.old_to] += s.p_old * to_none
    out[-1] += s.p_none * to_none
    return out


def _backward(be: np.ndarray, s: _Step, n_this: int) -> np.ndarray:
    """Backward message of frame f from ``be`` = beta * emission of frame f + 1."""
    b_none = s.p_none * be[-1] + s.p_new * be[s.new_to].sum() + s.p_old * be[s.old_to].sum()
    out = np.full(n_this + 1, b_none)
    out[s.cont_from] = s.stay * be[s.cont_to] + (1.0 - s.stay) * b_none
    linked = s.link @ be[s.new_to] if s.link.size else np.zeros(len(s.link_from))
    lk = dict(zip(s.link_from.tolist(), linked.tolist(), strict=True))
    lsum = dict(zip(s.link_from.tolist(), s.link.sum(1).tolist(), strict=True)) \
        if s.link.size else {}
    for i, j, st in zip(s.end_from.tolist(), s.end_to.tolist(), s.end_stay.tolist(),
                        strict=True):
        out[i] = st * (be[j] if j >= 0 else b_none) + lk.get(i, 0.0)
    for i, j, st in zip(s.pend_from.tolist(), s.pend_to.tolist(), s.pend_stay.tolist(),
                        strict=True):
        out[i] = st * be[j] + lk.get(i, 0.0)
    for i in s.drop_from.tolist():
        out[i] = (1.0 - lsum.get(i, 0.0)) * b_none + lk.get(i, 0.0)
    return out


def carrier_posteriors(ix: FrameIndex, ll_states: np.ndarray, ll_none: np.ndarray,
                       cfg: CarrierModelConfig, lag_s: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Posterior that each state's track carries the tag, and that no track does.

    Args:
        ix: The states by frame.
        ll_states: (S,) log-likelihood of each state (``ix``'s order) as the carrier; NaN:
            no evidence (scored as untracked, as pending states are).
        ll_none: (F,) log-likelihood of "in no track" per frame.
        cfg: Transition prior.
        lag_s: None: offline (forward-backward over the whole recording); else each
            frame's posterior from the frames up to ``t + lag_s`` (0: the filter).

    Returns:
        ``(post_states, post_none)``: (S,) in ``ix``'s order and (F,).
    """
    F = len(ix.t_s)
    post = np.zeros(len(ix.row))
    post_none = np.zeros(F)
    if F == 0:
        return post, post_none
    n = np.diff(ix.start)
    emis = []
    for f in range(F):
        s = ix.rows(f)
        ll = np.r_[np.where(np.isfinite(ll_states[s]), ll_states[s], ll_none[f]), ll_none[f]]
        emis.append(np.exp(ll - ll.max()))
    steps = [_step(ix, f, cfg) for f in range(F - 1)]
    prior = np.r_[np.where(ix.pending[ix.rows(0)], 0.0, cfg.enter_new), 1.0]
    alphas = []
    for f in range(F):
        if f > 0:
            prior = _forward(alphas[-1], steps[f - 1], n[f])
        a = prior * emis[f]
        alphas.append(a / a.sum())
    if lag_s is None:
        beta = np.ones(n[-1] + 1)
        for f in range(F - 1, -1, -1):
            g = alphas[f] * beta
            g /= g.sum()
            post[ix.rows(f)], post_none[f] = g[:-1], g[-1]
            if f > 0:
                beta = _backward(beta * emis[f], steps[f - 1], n[f - 1])
                beta /= beta.max()
        return post, post_none
    last = np.searchsorted(ix.t_s, ix.t_s + lag_s + 1e-9, side="right") - 1
    for f in range(F):
        beta = np.ones(n[last[f]] + 1)
        for h in range(last[f], f, -1):
            beta = _backward(beta * emis[h], steps[h - 1], n[h - 1])
            beta /= beta.max()
        g = alphas[f] * beta
        g /= g.sum()
        post[ix.rows(f)], post_none[f] = g[:-1], g[-1]
    return post, post_none
