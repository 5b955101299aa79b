"""Rauch-Tung-Striebel smoothing of the UWB tag tracks (offline, and fixed-lag online).

The tag UKF's motion model is linear (:mod:`optincam.uwb.ukf`: constant velocity, its
unscented prediction is exactly ``F x``, ``F P F^T + Q``), so the unscented RTS smoother
reduces to the classic linear backward pass on the filter's own stored moments: with the
filtered ``(x_k, P_k)`` of reading ``k`` and the prior ``(x_{k+1|k}, P_{k+1|k})`` the filter
predicted for the next used reading of the same track::

    C_k = P_k F_{k+1}^T P_{k+1|k}^{-1}
    xs_k = x_k + C_k (xs_{k+1} - x_{k+1|k})
    Ps_k = P_k + C_k (Ps_{k+1} - P_{k+1|k}) C_k^T

starting from ``xs_n = x_n`` at the track's last used reading. The nonlinear observation
model enters only through the filtered moments (the UKF's update), exactly as in the
unscented RTS smoother (Sarkka 2008) for additive-noise models with a linear dynamic model.

A *chain* is one track segment of one tag: its used readings (those that updated the
filter, track starts included) in time order. Rows that did not update the filter (failed
rounds, gated or late readings) are no measurement of the tag: they get no smoothed state
(NaN), and the consumers interpolate between the smoothed rows around them.

Fixed-lag smoothing (``lag_s`` finite): the state of reading ``k`` is smoothed with the
readings of its chain up to ``t_k + lag_s`` only, i.e. the backward pass starts at the last
used reading ``j`` with ``t_j <= t_k + lag_s``. The result at ``k`` is then known at time
``t_k + lag_s`` (causal with that delay); ``lag_s = 0`` returns the filtered states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from optincam.uwb.ukf import STATE_DIM, make_pd, transition_matrix

__all__ = ["FilterHistory", "SmoothedStates", "rts_gains", "smooth_history"]


@dataclass(frozen=True)
class FilterHistory:
    """What the tag filter did, one row per output row of the tracker (same order).

    Attributes:
        t_s: (n,) row times (camera clock).
        tag: (n,) tag index (the tracker's own numbering).
        segment: (n,) track segment of the tag (-1: no track).
        used: (n,) bool: the reading updated the filter (or started the track).
        x: (n, 5) the row's state (posterior where used, else prediction or held state).
        P: (n, 5, 5) its covariance.
        x_prior: (n, 5) the prior predicted for the update (NaN for track starts and for
            rows that were not updates).
        P_prior: (n, 5, 5) its covariance.
    """

    t_s: np.ndarray
    tag: np.ndarray
    segment: np.ndarray
    used: np.ndarray
    x: np.ndarray
    P: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    @classmethod
    def concat(cls, parts: list[FilterHistory]) -> FilterHistory:
        """The rows of several histories, in the given order."""
        if not parts:
            z = np.zeros(0)
            return cls(z, z.astype(np.int64), z.astype(np.int64), z.astype(bool),
                       np.zeros((0, STATE_DIM)), np.zeros((0, STATE_DIM, STATE_DIM)),
                       np.zeros((0, STATE_DIM)), np.zeros((0, STATE_DIM, STATE_DIM)))
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("t_s", "tag", "segment", "used", "x", "P", "x_prior", "P_prior")))


@dataclass(frozen=True)
class SmoothedStates:
    """Smoothed states of a :class:`FilterHistory`'s rows.

    Attributes:
        x: (n, 5) smoothed means (NaN where the row is not a used reading).
        P: (n, 5, 5) smoothed covariances (NaN likewise).
        lag_s: The lag (inf: full smoothing over the whole track).
    """

    x: np.ndarray
    P: np.ndarray
    lag_s: float


def _chains(h: FilterHistory) -> tuple[np.ndarray, np.ndarray]:
    """(rows of the chains, in chain then time order; (len,) bool: first of its chain)."""
    ok = h.used & (h.segment >= 0) & np.isfinite(h.x).all(1) & np.isfinite(h.P).all((1, 2))
    rows = np.flatnonzero(ok)
    order = np.lexsort((h.t_s[rows], h.segment[rows], h.tag[rows]))
    rows = rows[order]
    key_t, key_s = h.tag[rows], h.segment[rows]
    first = np.r_[True, (key_t[1:] != key_t[:-1]) | (key_s[1:] != key_s[:-1])]
    return rows, first


def rts_gains(P: np.ndarray, P_prior_next: np.ndarray, dt_next: np.ndarray) -> np.ndarray:
    """Smoother gains ``C = P F^T P_prior_next^-1`` (batched).

    Args:
        P: (m, 5, 5) filtered covariances at step k.
        P_prior_next: (m, 5, 5) priors predicted for step k + 1.
        dt_next: (m,) time from step k to k + 1.

    Returns:
        (m, 5, 5) gains (NaN where the prior is singular or not finite).
    """
    F = transition_matrix(dt_next)
    FP = F @ P  # (F P)^T = P F^T
    try:
        CT = np.linalg.solve(P_prior_next, FP)
    except np.linalg.LinAlgError:
        CT = np.empty_like(FP)
        for i in range(len(FP)):
            try:
                CT[i] = np.linalg.solve(P_prior_next[i], FP[i])
            except np.linalg.LinAlgError:
                CT[i] = np.nan
    return np.swapaxes(CT, 1, 2)


def smooth_history(h: FilterHistory, lag_s: float = math.inf) -> SmoothedStates:
    """RTS-smoothed states of every used reading (see the module docstring).

    Args:
        h: The filter's history.
        lag_s: Fixed lag in seconds (inf: full smoothing; 0: the filtered states).

    Returns:
        The smoothed states, row-aligned with ``h``.
    """
    if not lag_s >= 0:
        raise ValueError(f"lag_s must be >= 0, got {lag_s}")
    n = len(h)
    xs = np.full((n, STATE_DIM), np.nan)
    Ps = np.full((n, STATE_DIM, STATE_DIM), np.nan)
    rows, first = _chains(h)
    m = len(rows)
    if m == 0:
        return SmoothedStates(xs, Ps, float(lag_s))
    x, P = h.x[rows], h.P[rows]
    t = h.t_s[rows]
    chain = np.cumsum(first) - 1
    last = np.r_[first[1:], True]
    # gains of every row with a successor in its chain
    has_next = ~last
    k = np.flatnonzero(has_next)
    C = np.full((m, STATE_DIM, STATE_DIM), np.nan)
    xpn = np.full((m, STATE_DIM), np.nan)
    Ppn = np.full((m, STATE_DIM, STATE_DIM), np.nan)
    if len(k):
        nxt = rows[k + 1]
        xpn[k], Ppn[k] = h.x_prior[nxt], h.P_prior[nxt]
        C[k] = rts_gains(P[k], Ppn[k], t[k + 1] - t[k])
    bad = has_next & ~(np.isfinite(C).all((1, 2)) & np.isfinite(xpn).all(1))
    if bad.any():  # a successor without a usable prior: treat as the chain's end
        C[bad] = 0.0
        xpn[bad] = 0.0
        Ppn[bad] = 0.0

    sx, sP = rts_backward(t, chain, x, P, C, xpn, Ppn, lag_s)
    xs[rows] = sx
    Ps[rows] = make_pd(sP)
    return SmoothedStates(xs, Ps, float(lag_s))


def rts_backward(t: np.ndarray, chain: np.ndarray, x: np.ndarray, P: np.ndarray,
                 C: np.ndarray, x_prior_next: np.ndarray, P_prior_next: np.ndarray,
                 lag_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Batched Rauch-Tung-Striebel backward pass, full or fixed-lag, for any state size.

    Rows are sorted by chain (one filter run each), then by time; row ``k`` and ``k + 1``
    of one chain are consecutive filter steps.

    Args:
        t: (m,) row times.
        chain: (m,) chain index of each row: 0, 1, ... in row order.
        x: (m, d) filtered states.
        P: (m, d, d) their covariances.
        C: (m, d, d) smoother gains of rows with a successor in their chain.
        x_prior_next: (m, d) the prior predicted for the next row of the chain.
        P_prior_next: (m, d, d) its covariance.
        lag_s: inf: every row smoothed with its whole chain (one pass, by distance from
            the chain's end); a number: with the rows up to ``lag_s`` after it.

    Returns:
        ``(xs, Ps)``: smoothed states and (symmetric) covariances.
    """
    m = len(t)
    last = np.r_[chain[1:] != chain[:-1], True] if m else np.zeros(0, bool)
    chain_end = np.flatnonzero(last)[chain]  # (m,) index of the last row of the chain
    if math.isinf(lag_s):
        dist = chain_end - np.arange(m)
        sx, sP = x.copy(), P.copy()
        for d in range(1, int(dist.max(initial=0)) + 1):
            i = np.flatnonzero(dist == d)
            sx[i], sP[i] = _back_step(x[i], P[i], C[i], x_prior_next[i], P_prior_next[i],
                                      sx[i + 1], sP[i + 1])
        return sx, sP
    # from the last row j of the chain with t_j <= t_k + lag, backwards to k
    cur = np.minimum(_last_within(t, chain, lag_s), chain_end)
    sx, sP = x[cur].copy(), P[cur].copy()
    ar = np.arange(m)
    while True:
        sel = np.flatnonzero(cur > ar)
        if len(sel) == 0:
            break
        i = cur[sel] - 1
        sx[sel], sP[sel] = _back_step(x[i], P[i], C[i], x_prior_next[i], P_prior_next[i],
                                      sx[sel], sP[sel])
        cur[sel] = i
    return sx, sP


def _last_within(t: np.ndarray, chain: np.ndarray, lag_s: float) -> np.ndarray:
    """(m,) for every row the last row of its chain with time <= its time + lag."""
    # rows are sorted by chain then time: search in (chain, time) lexicographic order
    span = float(np.ptp(t)) + lag_s + 1.0 if len(t) else 1.0
    key = chain * span + (t - (t.min() if len(t) else 0.0))
    return np.searchsorted(key, key + lag_s, side="right") - 1


def _back_step(x: np.ndarray, P: np.ndarray, C: np.ndarray, xpn: np.ndarray, Ppn: np.ndarray,
               sx_next: np.ndarray, sP_next: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One RTS backward step for a batch."""
    sx = x + (C @ (sx_next - xpn)[:, :, None])[:, :, 0]
    sP = P + C @ (sP_next - Ppn) @ np.swapaxes(C, 1, 2)
    return sx, 0.5 * (sP + np.swapaxes(sP, 1, 2))
