"""Which person track carries a tag: a hidden Markov model over the video's frames.

For one tag the hidden state at frame ``f`` is the track that carries it among the tracks
with a row in that frame, or "in no track" (occluded, undetected, outside the view).
Transitions come from the tracks themselves:

* a carrier's track that continues keeps the tag, except that at ``leave_rate_per_s`` the
  track stops being the carrier (an identity switch of the person tracker);
* a track that ends hands its carrier to "in no track";
* from "in no track" the carrier enters a track that begins in this frame with
  probability ``enter_new`` each, and a track that already existed at
  ``enter_rate_per_s`` each.

Emissions are the residual model's predictive log-likelihoods
(:mod:`optincam.matching.likelihood`), one per row, and per frame the "in no track"
density. Offline the posterior of each state is the forward-backward smoother's; online
with a delay ``d`` it is the fixed-lag smoother's over the frames up to ``t + d`` (with
``d = 0``, the filter's). Both use the same forward recursion: a frame's forward message
depends on that frame and the frames before it only, so truncating the input never
changes an earlier decision.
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
        enter_new: Probability that an untracked carrier is the person of a track
            that begins in this frame, per new track. Default 0.5: a new track is as
            likely the untracked carrier as not; the emissions decide.
        enter_rate_per_s: Rate at which an untracked carrier turns out to be the person
            of an existing track, per track. Default 0.02 /s: as ``leave_rate_per_s``
            (the same identity switches, the other way).
        min_stay_none: Least probability that "in no track" stays so over one frame
            (caps the entries when many tracks begin at once). Default 0.5.
    """

    leave_rate_per_s: float = 0.02
    enter_new: float = 0.5
    enter_rate_per_s: float = 0.02
    min_stay_none: float = 0.5

    def __post_init__(self) -> None:
        for name in ("leave_rate_per_s", "enter_rate_per_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
        for name in ("enter_new", "min_stay_none"):
            v = float(getattr(self, name))
            if not (0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be in [0, 1], got {v}")


@dataclass(frozen=True)
class FrameIndex:
    """The states of a recording grouped by frame, in time order: every track has a state
    in every frame from its first row to its last (a frame inside that span without a row
    of the track, a detection the tracker bridged, is a *virtual* state with no evidence).

    Attributes:
        t_s: (F,) frame times (the distinct row times), increasing.
        start: (F + 1,) frame f's states are ``start[f]:start[f + 1]``.
        row: (S,) the tracklet row of each state, -1 for a virtual state.
        track: (S,) track id of each state (sorted within a frame).
        born: (S,) the state is its track's first.
    """

    t_s: np.ndarray
    start: np.ndarray
    row: np.ndarray
    track: np.ndarray
    born: np.ndarray

    @classmethod
    def build(cls, t_rows: np.ndarray, track_rows: np.ndarray) -> FrameIndex:
        t_s, f_of = np.unique(t_rows, return_inverse=True)
        tracks, k_of = np.unique(track_rows, return_inverse=True)
        F, K = len(t_s), len(tracks)
        if F == 0:
            z = np.zeros(0, np.int64)
            return cls(t_s, np.zeros(1, np.int64), z, z, np.zeros(0, bool))
        first = np.full(K, F, np.int64)
        last = np.full(K, -1, np.int64)
        np.minimum.at(first, k_of, f_of)
        np.maximum.at(last, k_of, f_of)
        span = last - first + 1
        k_all = np.repeat(np.arange(K), span)
        f_all = np.concatenate([np.arange(a, b + 1) for a, b in zip(first, last, strict=True)])
        row = np.full(len(k_all), -1, np.int64)
        off = np.r_[0, np.cumsum(span)[:-1]]
        row[off[k_of] + (f_of - first[k_of])] = np.arange(len(t_rows))
        order = np.lexsort((k_all, f_all))
        f_all, k_all, row = f_all[order], k_all[order], row[order]
        born = f_all == first[k_all]
        start = np.searchsorted(f_all, np.arange(F + 1)).astype(np.int64)
        return cls(t_s, start, row, tracks[k_all], born)

    def rows(self, f: int) -> slice:
        return slice(int(self.start[f]), int(self.start[f + 1]))


def _transition_parts(ix: FrameIndex, f: int, cfg: CarrierModelConfig
                      ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, np.ndarray, float,
                                 float, float]:
    """The structure of the transition f -> f + 1 (positions within each frame's rows).

    Returns:
        ``(cont_from, cont_to, stay, new_to, old_to, p_new, p_old, p_none)``: positions of
        continuing tracks in f and in f + 1, their stay probability, positions of new and
        already existing tracks in f + 1, the probabilities from "in no track" into one
        new / one existing track, and of staying in no track.
    """
    a, b = ix.rows(f), ix.rows(f + 1)
    tf, tn = ix.track[a], ix.track[b]
    dt = float(ix.t_s[f + 1] - ix.t_s[f])
    pos = np.searchsorted(tf, tn)
    pos_c = np.minimum(pos, max(len(tf) - 1, 0))
    cont = (len(tf) > 0) & (pos < len(tf)) & (tf[pos_c] == tn) if len(tf) else \
        np.zeros(len(tn), bool)
    cont_to = np.flatnonzero(cont)
    cont_from = pos[cont_to]
    new_to = np.flatnonzero(~cont)  # a track's states are contiguous: not continuing = new
    old_to = cont_to
    stay = math.exp(-cfg.leave_rate_per_s * dt)
    p_new = cfg.enter_new
    p_old = 1.0 - math.exp(-cfg.enter_rate_per_s * dt)
    total = p_new * len(new_to) + p_old * len(old_to)
    cap = 1.0 - cfg.min_stay_none
    if total > cap and total > 0:
        p_new, p_old = p_new * cap / total, p_old * cap / total
        total = cap
    return cont_from, cont_to, stay, new_to, old_to, p_new, p_old, 1.0 - total


def _forward_step(alpha: np.ndarray, parts: tuple, n_next: int) -> np.ndarray:
    """Prior over frame f + 1's states (its rows, then "none") from f's posterior."""
    cont_from, cont_to, stay, new_to, old_to, p_new, p_old, p_none = parts
    out = np.zeros(n_next + 1)
    carried = alpha[cont_from]
    out[cont_to] += stay * carried
    to_none = alpha[-1] + alpha[:-1].sum() - stay * carried.sum()
    out[new_to] += p_new * to_none
    out[old_to] += p_old * to_none
    out[-1] = p_none * to_none
    return out


def _backward_step(be: np.ndarray, parts: tuple, n_this: int) -> np.ndarray:
    """Backward message of frame f from ``be`` = beta * emission of frame f + 1."""
    cont_from, cont_to, stay, new_to, old_to, p_new, p_old, p_none = parts
    b_none = p_none * be[-1] + p_new * be[new_to].sum() + p_old * be[old_to].sum()
    out = np.full(n_this + 1, b_none)
    out[cont_from] = stay * be[cont_to] + (1.0 - stay) * b_none
    return out


def carrier_posteriors(ix: FrameIndex, ll_rows: np.ndarray, ll_none: np.ndarray,
                       cfg: CarrierModelConfig, lag_s: float | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Posterior that each row's track carries the tag, and that no track does.

    Args:
        ix: The rows by frame.
        ll_rows: (S,) log-likelihood of each state (``ix``'s order) as the carrier; NaN:
            no evidence (scored as "in no track").
        ll_none: (F,) log density of "in no track" per frame.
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
    emis, parts = [], []
    for f in range(F):
        s = ix.rows(f)
        ll = np.r_[np.where(np.isfinite(ll_rows[s]), ll_rows[s], ll_none[f]), ll_none[f]]
        emis.append(np.exp(ll - ll.max()))
    parts = [_transition_parts(ix, f, cfg) for f in range(F - 1)]
    alphas = []
    n0 = ix.start[1] - ix.start[0]
    prior = np.r_[np.zeros(n0), 1.0]  # the first frame: the carrier in no track yet ...
    prior[:-1] = cfg.enter_new  # ... or in any of the tracks already there
    prior /= prior.sum()
    for f in range(F):
        if f > 0:
            prior = _forward_step(alphas[-1], parts[f - 1], ix.start[f + 1] - ix.start[f])
        a = prior * emis[f]
        a /= a.sum()
        alphas.append(a)
    if lag_s is None:
        beta = np.ones(len(alphas[-1]))
        for f in range(F - 1, -1, -1):
            g = alphas[f] * beta
            g /= g.sum()
            s = ix.rows(f)
            post[s], post_none[f] = g[:-1], g[-1]
            if f > 0:
                beta = _backward_step(beta * emis[f], parts[f - 1],
                                      ix.start[f] - ix.start[f - 1])
                beta /= beta.max()
        return post, post_none
    last = np.searchsorted(ix.t_s, ix.t_s + lag_s + 1e-9, side="right") - 1
    for f in range(F):
        beta = np.ones(len(alphas[last[f]]))
        for h in range(last[f], f, -1):
            beta = _backward_step(beta * emis[h], parts[h - 1], ix.start[h] - ix.start[h - 1])
            beta /= beta.max()
        g = alphas[f] * beta
        g /= g.sum()
        s = ix.rows(f)
        post[s], post_none[f] = g[:-1], g[-1]
    return post, post_none
