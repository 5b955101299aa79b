"""Which person track carries a tag: a hidden Markov model over the video's frames.

For one tag the hidden state at frame ``f`` is the track that carries it among the tracks
with a state in that frame (a *seen* track, with a row, or a *lost* one: without a row
in this frame but one at most ``link_window_s`` ago; its carrier is untracked but may come
back in it or be re-tracked as a new track), or "in no track" (occluded, undetected,
outside the view). Transitions come from the tracks themselves:

* a carrier's track that continues keeps the tag, except that its carrier swaps into
  another track at ``occlusion_rate_per_s`` times the IoU of their boxes (trackers swap
  identities where boxes overlap), and at ``leave_rate_per_s`` the track stops being the
  carrier otherwise (to "in no track");
* a lost track keeps its carrier, who comes back with the track's next row, or enters a
  track that begins at ``x`` a gap ``dt`` after the lost track's last row at ``x_end``
  with probability ``link_share * g``,
  ``g = exp(-|x - x_end|^2 / (2 (link_sd_m^2 + (walk_speed_mps dt)^2)))`` the space-time
  kernel (where a walker could have got to); at the end of the window it is in no track;
* from "in no track" the carrier enters a track that begins in this frame with
  probability ``enter_new`` each, and an existing track at ``enter_rate_per_s`` each.

Emissions are the likelihood's weighed log-likelihoods (:mod:`optincam.matching.likelihood`),
one per state with a row; lost states and "in no track" have the untracked density.
Offline the posterior of each state is the forward-backward smoother's; online with a
delay ``d`` it is the fixed-lag smoother's over the frames up to ``t + d`` (with ``d = 0``,
the filter's). Both use the same forward recursion, whose message at a frame depends on
that frame and the frames before it only (the states, the kernels and the hazards are
made from the rows up to each frame), so truncating the input never changes an earlier
decision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CarrierModelConfig:
    """The carrier model's transition prior.

    Attributes:
        leave_rate_per_s: Rate at which a continuing track stops carrying the tag other
            than by a swap (its person is no longer the carrier, the carrier untracked).
            Default 1e-4 /s (once in ~3 hours of a track): trackers swap identities where
            boxes overlap (``occlusion_rate_per_s``); without an overlap a lost person
            ends their track rather than passing it on.
        occlusion_rate_per_s: The rate at which a carrier swaps into another track, per
            unit of their boxes' IoU. Default 0.2 /s: two coinciding boxes (IoU 1) for one
            second swap identities with probability 1 - e^-0.2 = 0.18, an
            order-of-magnitude prior (a motion-aware tracker resolves most crossings;
            an IoU-only one could not tell coinciding boxes apart at all). Not measured
            here: docs/RESULTS.md shows recall and the wrong-person share at 0, 0.2 and
            1.0 on both generators (higher: fewer wrong, fewer shown).
        enter_new: Probability that an untracked carrier is the person of a track that
            begins in this frame, per new track. Default 0.5: as likely as not; the
            emissions decide.
        enter_rate_per_s: Rate at which an untracked carrier turns out to be the person of
            an existing track, per track. Default 1e-4 /s: as ``leave_rate_per_s``.
        link_window_s: How long a track stays (lost) after its newest row. Default 2.0 s:
            twice the person tracker's ``lost_track_s`` (1 s): a person it lost for longer than it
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
            the entries when many tracks begin at once). Default 0.5: a numerical guard,
            not a measured value (it binds only where two or more tracks begin in one
            frame).
    """

    leave_rate_per_s: float = 1e-4
    occlusion_rate_per_s: float = 0.2
    enter_new: float = 0.5
    enter_rate_per_s: float = 1e-4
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

    A track has a state in every frame from its first row up to ``link_window_s`` after
    each of its rows: with a row (*seen*) or without (*lost*: the tracker has no row of
    it in that frame; whether it will come back is not known yet). Every state is known
    from the rows up to its frame: the index of a truncated recording is the full one's,
    truncated.

    Attributes:
        t_s: (F,) frame times (the distinct row times), increasing.
        start: (F + 1,) frame f's states are ``start[f]:start[f + 1]`` (by track id).
        row: (S,) the tracklet row of each state, -1 for a lost state.
        track: (S,) track id of each state.
        pending: (S,) the state is a lost one (``row == -1``).
        born: (S,) the state is its track's first.
        last_xy: (S, 2) the track's newest ground position up to this frame (NaN: none).
        last_t: (S,) the time of the track's newest row up to this frame.
        start_xy: (S, 2) for born states, their row's ground position (NaN otherwise).
        pair_a: (P,) state indices of overlapping pairs of seen states in one frame (both
            orders), ``pair_b`` the other state and ``pair_iou`` their boxes' IoU.
    """

    t_s: np.ndarray
    start: np.ndarray
    row: np.ndarray
    track: np.ndarray
    pending: np.ndarray
    born: np.ndarray
    last_xy: np.ndarray
    last_t: np.ndarray
    start_xy: np.ndarray
    pair_a: np.ndarray
    pair_b: np.ndarray
    pair_iou: np.ndarray

    @classmethod
    def build(cls, t_rows: np.ndarray, track_rows: np.ndarray, xy_rows: np.ndarray,
              link_window_s: float, pairs: np.ndarray | None = None) -> FrameIndex:
        """The index of rows at ``t_rows`` of tracks ``track_rows`` with ground positions
        ``xy_rows`` (NaN: none) and (optional) overlapping row pairs ``pairs`` (P, 3):
        ``row_a, row_b, iou`` (:func:`~optincam.matching.identify.box_pairs`)."""
        t_s, f_of = np.unique(t_rows, return_inverse=True)
        F = len(t_s)
        if F == 0:
            z = np.zeros(0, np.int64)
            return cls(t_s, np.zeros(1, np.int64), z, z, np.zeros(0, bool),
                       np.zeros(0, bool), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)),
                       z, z, np.zeros(0))
        horizon = np.searchsorted(t_s, t_s + max(link_window_s, 0.0), side="right") - 1
        has_xy = np.isfinite(xy_rows).all(1)
        fs, ks, rs, lr, lx = [], [], [], [], []
        order = np.lexsort((f_of, track_rows))
        cut = np.flatnonzero(np.r_[True, track_rows[order][1:] != track_rows[order][:-1],
                                   True])
        for a, b in zip(cut[:-1], cut[1:], strict=True):
            idx = order[a:b]  # this track's rows in frame order
            fr = f_of[idx]
            cover = np.zeros(F + 1, np.int64)
            np.add.at(cover, fr, 1)
            np.add.at(cover, horizon[fr] + 1, -1)
            frames = np.flatnonzero(np.cumsum(cover)[:F] > 0)
            row_at = np.full(F, -1, np.int64)
            row_at[fr] = idx
            # the newest row (any / with a position) up to each frame
            last_any = np.maximum.accumulate(np.where(row_at >= 0, np.arange(F), -1))
            xy_at = np.where((row_at >= 0) & has_xy[np.maximum(row_at, 0)], np.arange(F), -1)
            last_pos = np.maximum.accumulate(xy_at)
            fs.append(frames)
            ks.append(np.full(len(frames), int(track_rows[idx[0]])))
            rs.append(row_at[frames])
            lr.append(row_at[last_any[frames]])
            lx.append(np.where(last_pos[frames] >= 0, row_at[np.maximum(last_pos[frames], 0)],
                               -1))
        f_all, k_all, row = np.concatenate(fs), np.concatenate(ks), np.concatenate(rs)
        last_row, last_xy_row = np.concatenate(lr), np.concatenate(lx)
        o = np.lexsort((k_all, f_all))
        f_all, k_all, row = f_all[o], k_all[o], row[o]
        last_row, last_xy_row = last_row[o], last_xy_row[o]
        tracks, k_of = np.unique(k_all, return_inverse=True)
        first = np.full(len(tracks), F, np.int64)
        np.minimum.at(first, k_of, f_all)
        born = f_all == first[k_of]
        start = np.searchsorted(f_all, np.arange(F + 1)).astype(np.int64)
        last_xy = np.where(last_xy_row[:, None] >= 0, xy_rows[np.maximum(last_xy_row, 0)],
                           np.nan)
        last_t = t_rows[last_row]
        start_xy = np.full((len(row), 2), np.nan)
        bi = np.flatnonzero(born & (row >= 0))
        start_xy[bi] = xy_rows[row[bi]]
        z = np.zeros(0, np.int64)
        pa, pb, pi = z, z, np.zeros(0)
        if pairs is not None and len(pairs):
            state_of = np.full(len(t_rows), -1, np.int64)
            seen = np.flatnonzero(row >= 0)
            state_of[row[seen]] = seen
            pa = state_of[pairs[:, 0].astype(np.int64)]
            pb = state_of[pairs[:, 1].astype(np.int64)]
            pi = pairs[:, 2].astype(float)
            keep = (pa >= 0) & (pb >= 0)  # a row that is no state (a duplicate) pairs with none
            pa, pb, pi = pa[keep], pb[keep], pi[keep]
            o = np.argsort(pb, kind="stable")  # by the frame of the pair
            pa, pb, pi = pa[o], pb[o], pi[o]
        return cls(t_s, start, row, k_all, row < 0, born, last_xy, last_t, start_xy,
                   pa, pb, pi)

    def rows(self, f: int) -> slice:
        return slice(int(self.start[f]), int(self.start[f + 1]))


@dataclass(frozen=True)
class _Step:
    """The transition f -> f + 1 as index arrays into the two frames' states (the last
    entry of each frame's vector is "in no track")."""

    cont_from: np.ndarray   # a track's state in f whose track has a row in f + 1
    cont_to: np.ndarray
    stay: np.ndarray        # per cont_from: probability of still carrying
    leave: np.ndarray       # per cont_from: probability of going to "in no track"
    swap_from: np.ndarray   # identity swaps: a continuing state in f ...
    swap_to: np.ndarray     # ... into an overlapping seen state in f + 1
    swap_p: np.ndarray
    lost_from: np.ndarray   # a track's state in f whose track is lost in f + 1
    lost_to: np.ndarray
    lost_stay: np.ndarray   # per lost_from: probability of not being re-tracked elsewhere
    drop_from: np.ndarray   # a track's state in f with none in f + 1 (window over)
    drop_stay: np.ndarray   # per drop_from: probability of going to "in no track"
    link: np.ndarray        # (len(lost_from) + len(drop_from), n_new) link probabilities
    new_to: np.ndarray      # born states of f + 1
    p_new: float
    old_to: np.ndarray      # seen states of f + 1 that are not born (entries from none)
    p_old: np.ndarray       # per old_to
    p_none: float


def _step(ix: FrameIndex, f: int, cfg: CarrierModelConfig) -> _Step:
    a, b = ix.rows(f), ix.rows(f + 1)
    tf, tn = ix.track[a], ix.track[b]
    seen_n = ~ix.pending[b]
    dt = float(ix.t_s[f + 1] - ix.t_s[f])
    at_n = {int(t): j for j, t in enumerate(tn.tolist())}
    cont_from, cont_to, lost_from, lost_to, drop_from = [], [], [], [], []
    for i, t in enumerate(tf.tolist()):
        j = at_n.get(t)
        if j is None:
            drop_from.append(i)
        elif seen_n[j]:
            cont_from.append(i)
            cont_to.append(j)
        else:
            lost_from.append(i)
            lost_to.append(j)
    new_to = np.flatnonzero(ix.born[b])
    src = np.asarray(lost_from + drop_from, np.int64)
    link = np.zeros((len(src), len(new_to)))
    if len(src) and len(new_to) and cfg.link_window_s > 0:
        sxy = ix.start_xy[b][new_to]
        t_new = float(ix.t_s[f + 1])
        exy = ix.last_xy[a][src]
        gap = np.maximum(t_new - ix.last_t[a][src], 0.0)
        var = cfg.link_sd_m ** 2 + (cfg.walk_speed_mps * gap) ** 2
        d2 = ((sxy[None, :, :] - exy[:, None, :]) ** 2).sum(-1)
        g = np.exp(-0.5 * d2 / var[:, None])
        g = np.where(np.isfinite(g) & (gap[:, None] <= cfg.link_window_s), g, 0.0)
        link = cfg.link_share * g
        tot = link.sum(1, keepdims=True)  # several new tracks near: at most link_share
        link = np.where(tot > cfg.link_share, link * cfg.link_share / np.maximum(tot, 1e-12),
                        link)
    unlinked = 1.0 - link.sum(1)
    n_lost = len(lost_from)
    cont_to_a = np.asarray(cont_to, np.int64)
    cont_from_a = np.asarray(cont_from, np.int64)
    # identity swaps between continuing tracks whose boxes overlap in f + 1
    lo, hi = np.searchsorted(ix.pair_b, [b.start, b.stop])
    src_of = np.full(len(tn), -1, np.int64)
    src_of[cont_to_a] = cont_from_a
    pa, pb = ix.pair_a[lo:hi] - b.start, ix.pair_b[lo:hi] - b.start
    keep = src_of[pa] >= 0
    swap_to, swap_src = pb[keep], pa[keep]
    swap_p = 1.0 - np.exp(-cfg.occlusion_rate_per_s * ix.pair_iou[lo:hi][keep] * dt)
    out_sw = np.zeros(len(tn))
    np.add.at(out_sw, swap_src, swap_p)
    over = out_sw > 0.5  # at most half a carrier's mass swaps in one frame (a guard)
    scale = np.where(over, 0.5 / np.maximum(out_sw, 1e-12), 1.0)
    swap_p = swap_p * scale[swap_src]
    out_sw = np.minimum(out_sw, 0.5)
    keep_p = 1.0 - out_sw[cont_to_a]
    e_leave = math.exp(-cfg.leave_rate_per_s * dt)
    stay = keep_p * e_leave
    leave = keep_p * (1.0 - e_leave)
    swap_from = src_of[swap_src]
    old_to = np.flatnonzero(seen_n & ~ix.born[b])
    p_new = cfg.enter_new
    p_old = np.full(len(old_to), 1.0 - math.exp(-cfg.enter_rate_per_s * dt))
    total = p_new * len(new_to) + p_old.sum()
    cap = 1.0 - cfg.min_stay_none
    if total > cap and total > 0:
        p_new, p_old, total = p_new * cap / total, p_old * cap / total, cap
    return _Step(cont_from_a, cont_to_a, stay, leave, swap_from, swap_to, swap_p,
                 np.asarray(lost_from, np.int64), np.asarray(lost_to, np.int64),
                 unlinked[:n_lost], np.asarray(drop_from, np.int64), unlinked[n_lost:],
                 link, new_to, p_new, old_to, p_old, 1.0 - total)


def _forward(alpha: np.ndarray, s: _Step, n_next: int) -> np.ndarray:
    """Prior over frame f + 1's states (its states, then "none") from f's posterior."""
    out = np.zeros(n_next + 1)
    carried = alpha[s.cont_from]
    out[s.cont_to] += s.stay * carried
    np.add.at(out, s.swap_to, s.swap_p * alpha[s.swap_from])
    to_none = alpha[-1] + (s.leave * carried).sum()
    out[s.lost_to] += s.lost_stay * alpha[s.lost_from]
    to_none += (s.drop_stay * alpha[s.drop_from]).sum()
    if s.link.size:
        out[s.new_to] += np.r_[alpha[s.lost_from], alpha[s.drop_from]] @ s.link
    out[s.new_to] += s.p_new * to_none
    out[s.old_to] += s.p_old * to_none
    out[-1] += s.p_none * to_none
    return out


def _backward(be: np.ndarray, s: _Step, n_this: int) -> np.ndarray:
    """Backward message of frame f from ``be`` = beta * emission of frame f + 1."""
    b_none = s.p_none * be[-1] + s.p_new * be[s.new_to].sum() + (s.p_old * be[s.old_to]).sum()
    out = np.full(n_this + 1, b_none)
    out[s.cont_from] = s.stay * be[s.cont_to] + s.leave * b_none
    np.add.at(out, s.swap_from, s.swap_p * be[s.swap_to])
    n_lost = len(s.lost_from)
    linked = s.link @ be[s.new_to] if s.link.size else np.zeros(n_lost + len(s.drop_from))
    out[s.lost_from] = s.lost_stay * be[s.lost_to] + linked[:n_lost]
    out[s.drop_from] = s.drop_stay * b_none + linked[n_lost:]
    return out


def transition_steps(ix: FrameIndex, cfg: CarrierModelConfig) -> list[_Step]:
    """The transitions between consecutive frames of ``ix`` (the same for every tag)."""
    return [_step(ix, f, cfg) for f in range(len(ix.t_s) - 1)]


def carrier_posteriors(ix: FrameIndex, ll_states: np.ndarray, ll_none: np.ndarray,
                       cfg: CarrierModelConfig, lag_s: float | None = None,
                       steps: list[_Step] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Posterior that each state's track carries the tag, and that no track does.

    Args:
        ix: The states by frame.
        ll_states: (S,) log-likelihood of each state (``ix``'s order) as the carrier; NaN:
            no evidence (scored as untracked, as pending states are).
        ll_none: (F,) log-likelihood of "in no track" per frame.
        cfg: Transition prior.
        lag_s: None: offline (forward-backward over the whole recording); else each
            frame's posterior from the frames up to ``t + lag_s`` (0: the filter).
        steps: :func:`transition_steps` of ``ix`` and ``cfg`` (made here if None).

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
    steps = transition_steps(ix, cfg) if steps is None else steps
    first = np.where(ix.pending[ix.rows(0)], 0.0, cfg.enter_new)
    cap = 1.0 - cfg.min_stay_none  # as in the transitions: "in no track" keeps its share
    if first.sum() > cap:
        first = first * cap / first.sum()
    prior = np.r_[first, 1.0 - first.sum()]
    alphas = []
    for f in range(F):
        if f > 0:
            prior = _forward(alphas[-1], steps[f - 1], n[f])
        a = prior * emis[f] + 1e-300  # never all zero (rates of 0 and a bad moment)
        alphas.append(a / a.sum())
    if lag_s is None:
        beta = np.ones(n[-1] + 1)
        for f in range(F - 1, -1, -1):
            g = alphas[f] * beta
            g /= g.sum()
            post[ix.rows(f)], post_none[f] = g[:-1], g[-1]
            if f > 0:
                beta = _backward(beta * emis[f], steps[f - 1], n[f - 1]) + 1e-300
                beta /= beta.max()
        return post, post_none
    last = np.searchsorted(ix.t_s, ix.t_s + lag_s + 1e-9, side="right") - 1
    for f in range(F):
        beta = np.ones(n[last[f]] + 1)
        for h in range(last[f], f, -1):
            beta = _backward(beta * emis[h], steps[h - 1], n[h - 1]) + 1e-300
            beta /= beta.max()
        g = alphas[f] * beta
        g /= g.sum()
        post[ix.rows(f)], post_none[f] = g[:-1], g[-1]
    return post, post_none
