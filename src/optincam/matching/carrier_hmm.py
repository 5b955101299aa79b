"""Carrier posteriors: a hidden Markov model over which tracklet carries a tag.

Why: the assignment (:mod:`~optincam.matching.assignment`) and its rules judge every
tracklet by its own accumulated evidence, with chains across the person tracker's cuts
only where a link is unique. In crowds the tracker cuts a person's track every few seconds,
and a fragment too short to gather ``min_evidence`` by itself stays masked even where the
tag makes the carrier's path plain. This model follows the carrier through the cuts
instead: for one tag, the hidden state at each matching moment is *which* tracklet present
then carries the tag, or ``U`` (the carrier is in no tracklet: untracked, occluded, out of
view). Its posterior, given all the moments of the recording (forward-backward), is the
probability that a row's person carries the tag.

Transitions between two consecutive moments ``dt`` apart (rates per second, so any frame
rate and a variable ``dt`` mean the same; ``p = 1 - exp(-rate * dt)``):

* a tracklet that continues keeps the carrier, loses it (``leave_per_s``: the track
  drifted off the carrier) or hands it to one of the other tracklets present
  (``switch_per_s``, shared equally: an identity switch of the tracker); leaving and
  switching are competing risks (``p_out = 1 - exp(-(leave + switch) dt)``, split in
  proportion to the rates);
* the mass that left and that of a tracklet that ended joins ``U``'s (and may enter a
  tracklet in the same step, as ``U``'s does);
* from ``U`` the carrier enters a tracklet present: at ``entry_young_per_s`` one that began
  less than ``young_s`` ago (a new track starts on the carrier after a cut or on entering
  the view), at ``entry_old_per_s`` an older one, over ``min(dt, age + dt0)`` (a tracklet
  can be entered only since it exists; ``dt0`` the median step); the entries of one step
  sum to at most ``max_entry``.

Links across the tracker's cuts (``link_window_s`` > 0; :func:`link_weights` gives their
weights from the tracklets' end and start positions): a tracklet that ends with the
carrier hands them to a *pending* state of its own rather than to ``U``. For up to
``link_window_s`` the pending carrier enters a young tracklet that began after the end at
``entry`` (as from ``U``) plus ``link_per_s`` times the link's weight, over
``min(dt, age + dt0)`` (at most ``max_link`` a step); then the pending state joins ``U``.
Without links a cut costs a new entry from ``U`` (``entry_young_per_s``), and a fragment
shorter than the time the tag needs to overcome that prior stays masked however plain
the carrier's path across the cut; with them the carrier's path through the cuts is
about as cheap as a continuous track beside it. Where two tracklets begin near the end,
the link shares the belief and the tag decides. A link is a prior, not evidence: where
``MatchingConfig.chain_min_lead_offline`` is set, a row sure only through a link needs
the lead over everyone present that the rules' chains need.

Emissions: each moment's distance ``d`` between the tag and a tracklet
(:func:`~optincam.matching.costs.compute_costs`' ``row_dist``) gives the log likelihood
ratio ``evidence_weight * log(p_carrier(d) / p_other(d))`` of that tracklet against ``U``
(``U`` and every other tracklet share the rest of the likelihood, which cancels). The
table (``lr_distance_knots``, ``lr_log_ratio``, interpolated linearly and held at its ends)
was measured on the development scenes of the simulator (seeds below 100, smoothed tag
states, with a harness outside the repository): ``p_carrier`` the density of the
carriers' own moment distances, ``p_other`` that of everyone else's *at the moments the
carrier had no box*: weighing a tracklet against ``U`` (the carrier untracked) is weighing
it against the people near an untracked carrier, and those are nearer the tag (who
occludes the carrier walks beside them) than everyone else at other moments (a table
against everyone would be higher at small distances, and showed more people beside an
untracked carrier). Made non-increasing (a closer moment never weighs less). It is a
setting like the rates: a deployment may measure its own.
``evidence_weight`` (< 1) discounts it for the moments' correlation (the tag's error and a
person's path change slowly), so the posterior is not over-confident. A moment without a
valid distance (tag too uncertain, no ground position) says nothing.

Doubt: the posterior used is the smallest of this model's and of two variants, one where
the tracker's cuts cost little (``doubt_entry_young_per_s``) and one where a tracklet holds
the carrier loosely (``doubt_leave_per_s``): a decision that rests on the prior (the price
of a cut, the continuity of a track) rather than on the tag is in doubt, and masked.

How it is used (:func:`~optincam.matching.matcher.match`, offline, ``MatchingConfig.
carrier_hmm``; :func:`~optincam.matching.matcher.tag_posteriors` builds the moments, a
tracklet present at every moment of its span): the matcher module's docstring lists the
conditions under which a row the rules mask as ``unassigned`` or ``tracklet_rival`` is
revealed (one tag's posterior at least ``reveal_posterior``, enough moments, the tag fresh,
the row not away, no overlap with the tag's assigned tracklet, one box of the tag a frame)
and where a row the rules show is masked (another tag sure of it);
:func:`~optincam.matching.matcher.tracklet_links` gives the links.
Online it is not used (the filter alone, without the moments after, measured below the
online rules on the development scenes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["CarrierHmmConfig", "carrier_posteriors", "fill_off_moments", "link_weights",
           "log_ratios"]

#: Moment distance (knots) and the measured log density ratio carrier / someone else near
#: an untracked carrier (module docstring).
_LR_D = (0.125, 0.375, 0.625, 0.875, 1.125, 1.375, 1.625, 1.875, 2.125, 2.375, 2.625, 2.875,
         3.125, 3.5, 4.4, 6.0)
_LR_L = (2.45, 2.45, 2.44, 1.98, 1.31, 0.68, -0.07, -0.82, -1.62, -1.92, -2.40, -2.61,
         -3.10, -3.25, -3.57, -4.01)


@dataclass(frozen=True)
class CarrierHmmConfig:
    """Settings of the carrier model (module docstring).

    Attributes:
        evidence_weight: Factor on every moment's log likelihood ratio (the moments are
            correlated). Default 0.03.
        reveal_posterior: Least posterior for a row to be revealed. Default 0.9.
        entry_young_per_s: Rate at which the carrier, in no tracklet, enters one that began
            less than ``young_s`` ago. Default 0.5 per s.
        young_s: Age below which a tracklet is young. Default 1.0 s.
        entry_old_per_s: Rate of entering an older tracklet. Default 0.01 per s.
        leave_per_s: Rate at which a continuing tracklet loses the carrier. Default 0.002.
        switch_per_s: Rate at which a continuing tracklet hands the carrier to another one
            present. Default 0.001.
        max_entry: Most probability of entering any tracklet in one step. Default 0.5.
        doubt_entry_young_per_s: The posterior used is the smaller of this model's and
            the same model's with this ``entry_young_per_s`` (cuts cheap): a decision
            that rests on the price of a cut is in doubt, and masked. Someone walking
            beside the carrier throughout, while the tracker cuts the carrier's track
            every few seconds, explains the tag nearly as well as the carrier's fragments
            do and pays for no cut: with costly cuts alone the model would be sure of
            them. Default 5 per s; None: the model alone.
        doubt_leave_per_s: Likewise a third model with this ``leave_per_s`` (a tracklet
            holds the carrier less firmly): a decision that rests on the track's
            continuity alone is in doubt. Where the person tracker switched from the
            carrier to someone walking beside them, the tag cannot tell the rows after
            the switch from the carrier's, and only the tracklet's past carries them: with
            the firm model alone, one held-out 23-person scene (seed 3247, no video)
            showed 14 boxes of that other person. Default 0.03 per s (on the development
            scenes it cost a little recall); None: off.
        link_window_s: How long a tracklet that ended stays *pending* (its carrier not
            yet found in a new tracklet) and how soon after its end a new one may be its
            link (:func:`link_weights`). Default 2.0 s; 0: no links (session 13's model).
        link_per_s: Rate at which a pending carrier enters a young linked tracklet, times
            the link's weight. Default 5 per s.
        link_sd_m: The link kernel's spread at a gap of 0 (per axis, besides the two
            positions' own covariances). Default 0.5 m: on the simulator's development
            scenes a person's ground position from the head width jumps about that much
            across the tracker's cuts (harness outside the repository).
        link_sd_per_s: Its growth per second of gap. Default 0.5 m/s.
        max_link: Most probability of a pending carrier entering tracklets in one step.
            Default 0.9.
        lr_distance_knots: Moment distances of the log-ratio table (increasing).
        lr_log_ratio: The log ratio at each knot.
    """

    evidence_weight: float = 0.03
    reveal_posterior: float = 0.9
    entry_young_per_s: float = 0.5
    young_s: float = 1.0
    entry_old_per_s: float = 0.01
    leave_per_s: float = 0.002
    switch_per_s: float = 0.001
    max_entry: float = 0.5
    doubt_entry_young_per_s: float | None = 5.0
    doubt_leave_per_s: float | None = 0.03
    link_window_s: float = 2.0
    link_per_s: float = 5.0
    link_sd_m: float = 0.5
    link_sd_per_s: float = 0.5
    max_link: float = 0.9
    lr_distance_knots: tuple[float, ...] = _LR_D
    lr_log_ratio: tuple[float, ...] = _LR_L

    def __post_init__(self) -> None:
        for name in ("evidence_weight", "entry_young_per_s", "entry_old_per_s",
                     "leave_per_s", "switch_per_s", "young_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"carrier_hmm.{name} must be finite and >= 0, got {v}")
        if not 0.5 < float(self.reveal_posterior) <= 1.0:
            raise ValueError("carrier_hmm.reveal_posterior must be in (0.5, 1] (one tracklet "
                             f"per tag at a time), got {self.reveal_posterior}")
        if self.doubt_entry_young_per_s is not None and not (
                math.isfinite(float(self.doubt_entry_young_per_s))
                and float(self.doubt_entry_young_per_s) >= 0):
            raise ValueError("carrier_hmm.doubt_entry_young_per_s must be finite and >= 0 or "
                             f"None, got {self.doubt_entry_young_per_s}")
        if self.doubt_leave_per_s is not None and not (
                math.isfinite(float(self.doubt_leave_per_s))
                and float(self.doubt_leave_per_s) >= 0):
            raise ValueError("carrier_hmm.doubt_leave_per_s must be finite and >= 0 or None, "
                             f"got {self.doubt_leave_per_s}")
        for name in ("link_window_s", "link_per_s", "link_sd_m", "link_sd_per_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"carrier_hmm.{name} must be finite and >= 0, got {v}")
        if float(self.link_window_s) > 0 and float(self.link_sd_m) <= 0:
            raise ValueError("carrier_hmm.link_sd_m must be > 0 with links")
        if not 0.0 < float(self.max_link) < 1.0:
            raise ValueError(f"carrier_hmm.max_link must be in (0, 1), got {self.max_link}")
        if not 0.0 < float(self.max_entry) < 1.0:
            raise ValueError(f"carrier_hmm.max_entry must be in (0, 1), got {self.max_entry}")
        d = np.asarray(self.lr_distance_knots, float)
        g = np.asarray(self.lr_log_ratio, float)
        if d.ndim != 1 or len(d) < 2 or d.shape != g.shape or not np.all(np.isfinite(d)) \
                or not np.all(np.isfinite(g)) or not np.all(np.diff(d) > 0):
            raise ValueError("carrier_hmm.lr_distance_knots and lr_log_ratio must be finite, "
                             "of one length >= 2, the knots increasing")


def log_ratios(dist: np.ndarray, config: CarrierHmmConfig) -> np.ndarray:
    """Weighted log likelihood ratios of moment distances.

    Args:
        dist: (...,) moment distances; NaN where the moment is not valid.
        config: The model.

    Returns:
        (...,) ``evidence_weight * log ratio``; 0 where ``dist`` is NaN.
    """
    d = np.asarray(dist, float)
    ok = np.isfinite(d)
    out = np.zeros(d.shape)
    out[ok] = float(config.evidence_weight) * np.interp(
        d[ok], np.asarray(config.lr_distance_knots, float),
        np.asarray(config.lr_log_ratio, float))
    return out


def _rate_p(rate: float | np.ndarray, dt: float) -> float | np.ndarray:
    return -np.expm1(-np.asarray(rate, float) * dt)


def link_weights(start_s: np.ndarray, end_s: np.ndarray, start_xy: np.ndarray,
                 end_xy: np.ndarray, end_v: np.ndarray, start_cov: np.ndarray,
                 end_cov: np.ndarray, config: CarrierHmmConfig
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The link kernel between tracklets that end and tracklets that begin soon after.

    A tracklet ``k`` that begins at most ``link_window_s`` after ``j`` ended (and not
    before) is a candidate to continue ``j``'s person; its weight is the Gaussian kernel
    ``exp(-d^2 / 2)`` of the Mahalanobis distance ``d`` between ``k``'s first ground
    position and ``j``'s last one moved on by ``j``'s last velocity over the gap, the
    covariance the two positions' plus ``(link_sd_m + link_sd_per_s * gap)^2`` on each
    axis (people turn, stop, start).

    Args:
        start_s, end_s: (J,) each tracklet's first and last time.
        start_xy, end_xy: (J, 2) its first and last ground position (NaN: unknown).
        end_v: (J, 2) its velocity at the end (NaN: unknown, taken as 0).
        start_cov, end_cov: (J, 2, 2) the positions' covariances (NaN: 0).
        config: The model (``link_window_s``, ``link_sd_m``, ``link_sd_per_s``).

    Returns:
        ``(j, k, weight)``: (L,) the pairs with a weight above 1e-6, ``j`` ending, ``k``
        beginning.
    """
    w = float(config.link_window_s)
    none = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0))
    if w <= 0 or len(start_s) < 2:
        return none
    start_s, end_s = np.asarray(start_s, float), np.asarray(end_s, float)
    order = np.argsort(start_s, kind="stable")
    ss = start_s[order]
    lo = np.searchsorted(ss, end_s, side="right")  # begins after the end ...
    hi = np.searchsorted(ss, end_s + w, side="right")  # ... within the window
    n = np.maximum(hi - lo, 0)
    if n.sum() == 0:
        return none
    jj = np.repeat(np.arange(len(end_s)), n)
    kk = order[np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n) + np.repeat(lo, n)]
    g = start_s[kk] - end_s[jj]
    v = np.nan_to_num(end_v[jj])
    pred = end_xy[jj] + v * g[:, None]
    diff = start_xy[kk] - pred
    sd = float(config.link_sd_m) + float(config.link_sd_per_s) * g
    cov = np.nan_to_num(start_cov[kk]) + np.nan_to_num(end_cov[jj]) \
        + (sd ** 2)[:, None, None] * np.eye(2)
    det = cov[:, 0, 0] * cov[:, 1, 1] - cov[:, 0, 1] * cov[:, 1, 0]
    d2 = (cov[:, 1, 1] * diff[:, 0] ** 2 - 2 * cov[:, 0, 1] * diff[:, 0] * diff[:, 1]
          + cov[:, 0, 0] * diff[:, 1] ** 2) / np.maximum(det, 1e-12)
    weight = np.exp(-0.5 * np.where(np.isfinite(d2), d2, np.inf))
    keep = weight > 1e-6
    return jj[keep], kk[keep], weight[keep]


def _step_states(t: float, cols: np.ndarray, last_t: dict[int, float], window: float
                 ) -> np.ndarray:
    """The tracklets pending at a moment: absent now, last present at most ``window``
    before (their carrier not yet found in a new tracklet). Forgets the older ones in
    ``last_t`` (a long recording's tracklets are not scanned at every moment)."""
    if window <= 0:
        return np.zeros(0, np.int64)
    present = set(cols.tolist())
    for j in [j for j, tl in last_t.items() if t - tl > window]:
        del last_t[j]
    return np.array(sorted(j for j in last_t if j not in present), np.int64)


def carrier_posteriors(step: np.ndarray, t_step: np.ndarray, col: np.ndarray,
                       start_s: np.ndarray, log_ratio: np.ndarray, config: CarrierHmmConfig,
                       causal: bool = False,
                       links: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                       ) -> np.ndarray:
    """Posterior that each row's tracklet carries the tag (forward-backward).

    A tracklet is present at a moment where it has a row there; give a row with ratio 0
    where it coasts (no row within its span) to keep it present. A moment with no row at
    all is skipped.

    The states of a moment: ``U``, the pending tracklets (with ``links``: absent now,
    present at most ``link_window_s`` before; the carrier was in it when it ended and
    is in no tracklet since) and the tracklets present.

    Args:
        step: (m,) the moment index of each row (rows of one moment: the tracklets present
            then, each at most once), any order; moments in time order.
        t_step: (S,) the time of each moment, increasing.
        col: (m,) the row's tracklet (column index).
        start_s: (J,) each tracklet's first time.
        log_ratio: (m,) the row's weighted log likelihood ratio (:func:`log_ratios`).
        config: The model.
        causal: Only the moments up to each one (forward filter) instead of all.
        links: ``(j, k, weight)`` of :func:`link_weights` (None: no links).

    Returns:
        (m,) posterior in [0, 1].
    """
    m = len(step)
    post = np.zeros(m)
    if m == 0:
        return post
    order = np.lexsort((col, step))
    bounds = np.searchsorted(step[order], np.arange(len(t_step) + 1))
    cfg = config
    young_rate, old_rate = float(cfg.entry_young_per_s), float(cfg.entry_old_per_s)
    max_e = float(cfg.max_entry)
    window = float(cfg.link_window_s) if links is not None and len(links[0]) else 0.0
    n_all = int(max(int(col.max()) + 1, len(start_s)))
    if window > 0:
        lj, lk, lw = (np.asarray(a) for a in links)  # type: ignore[union-attr]
        lkey = lj.astype(np.int64) * n_all + lk
        lo = np.argsort(lkey)
        lkey, lw = lkey[lo], np.asarray(lw, float)[lo]
    link_rate, max_link = float(cfg.link_per_s), float(cfg.max_link)
    last_t: dict[int, float] = {}
    first_t: dict[int, float] = {}
    prev_states = np.array([-1], np.int64)  # -1: U; j >= 0 pending tracklet; then cols
    prev_n_pend = 0
    a_prev = np.ones(1)
    t_prev = None
    gaps = np.diff(np.asarray(t_step, float))
    dt_first = float(np.median(gaps)) if len(gaps) else 0.1  # the first moment's entry
    saved = []
    for s in range(len(t_step)):
        rows = order[bounds[s]:bounds[s + 1]]
        if len(rows) == 0:
            continue
        cols = col[rows]
        n = len(cols)
        t = float(t_step[s])
        dt = dt_first if t_prev is None else max(t - t_prev, 0.0)
        t_prev = t
        for c in cols.tolist():
            first_t.setdefault(c, t)
        pend = _step_states(t, cols, last_t, window)
        p = len(pend)
        # a tracklet can be entered only since it exists (after a stretch with no one in
        # view, the first one to appear would otherwise get the whole stretch's entry)
        age = np.maximum(t - start_s[cols], 0.0)
        span = np.minimum(dt, age + dt_first)
        entry = _rate_p(np.where(age < cfg.young_s, young_rate, old_rate), span)
        e_sum = float(entry.sum())
        if e_sum > max_e:
            entry *= max_e / e_sum
            e_sum = max_e
        # leaving and switching compete (their sum stays below 1 over any dt)
        rate_sw = float(cfg.switch_per_s) if n > 1 else 0.0
        rate_out = float(cfg.leave_per_s) + rate_sw
        p_out = float(_rate_p(rate_out, dt))
        p_leave = p_out * float(cfg.leave_per_s) / rate_out if rate_out > 0 else 0.0
        p_sw = p_out - p_leave
        sw = p_sw / (n - 1) if n > 1 else 0.0
        n_cur = 1 + p + n
        free = np.zeros(n_cur)
        free[0] = 1.0 - e_sum
        free[1 + p:] = entry
        # pending rows: stay pending, or enter (entry as U's, plus the link)
        pend_rows = np.zeros((p, n_cur))
        if p:
            keys = pend[:, None] * n_all + cols[None, :]
            pos = np.minimum(np.searchsorted(lkey, keys), len(lkey) - 1)
            g = np.where(lkey[pos] == keys, lw[pos], 0.0)
            first = np.array([first_t[c] for c in cols.tolist()])
            last = np.array([last_t[j] for j in pend.tolist()])
            cand = (first[None, :] > last[:, None]) & (age < cfg.young_s)[None, :]
            link = np.where(cand, g, 0.0) * _rate_p(link_rate, span)[None, :]
            out = entry[None, :] + link
            tot = out.sum(axis=1)
            scale = np.where(tot > max_link, max_link / np.maximum(tot, 1e-300), 1.0)
            out *= scale[:, None]
            pend_rows[np.arange(p), 1 + np.arange(p)] = 1.0 - out.sum(axis=1)
            pend_rows[:, 1 + p:] = out
        # rows: U; pending (again, or expired: as U's); tracklets that continue, that
        # ended (pending now) or ended past the window (as U's)
        T = np.tile(free, (len(prev_states), 1))
        is_col = np.arange(len(prev_states)) > prev_n_pend
        q = np.minimum(np.searchsorted(cols, prev_states), n - 1)
        cont = is_col & (cols[q] == prev_states)
        if cont.any():
            r = np.flatnonzero(cont)
            T[r] *= p_leave
            T[r, 1 + p:] += sw
            T[r, 1 + p + q[r]] += (1.0 - p_leave - p_sw) - sw
        if p:
            qp = np.minimum(np.searchsorted(pend, prev_states), p - 1)
            pending = (np.arange(len(prev_states)) > 0) & (pend[qp] == prev_states) & ~cont
            T[pending] = pend_rows[qp[pending]]
        a = a_prev @ T
        lr = log_ratio[rows]
        top = max(float(lr.max()), 0.0)
        ev = np.r_[np.full(1 + p, math.exp(-top)), np.exp(lr - top)]
        a *= ev
        total = float(a.sum())
        if total > 0:
            a = a / total
        else:
            a = np.zeros(n_cur)
            a[0] = 1.0
        if causal:
            post[rows] = np.clip(a[1 + p:], 0.0, 1.0)
        else:
            saved.append((rows, a, ev, T, p))
        for c in cols.tolist():
            last_t[c] = t
        a_prev = a
        prev_states = np.r_[np.array([-1], np.int64), pend, cols]
        prev_n_pend = p
    if causal:
        return post
    beta = np.ones(len(saved[-1][1])) if saved else np.ones(1)
    for idx in range(len(saved) - 1, -1, -1):
        rows, a, ev, T, p = saved[idx]
        g = a * beta
        g_sum = float(g.sum())
        post[rows] = g[1 + p:] / g_sum if g_sum > 0 else 0.0
        b = T @ (ev * beta)
        top = float(b.max())
        beta = b / top if top > 0 else np.ones_like(b)
    return np.clip(post, 0.0, 1.0)


def fill_off_moments(t: np.ndarray, row_track: np.ndarray, post: np.ndarray) -> np.ndarray:
    """Posteriors for the rows between moments: the smaller of the same tracklet's nearest
    moment rows before and after (the one there is at an end; 0 with neither).

    Args:
        t: (R,) row times.
        row_track: (R,) the row's tracklet.
        post: (R,) posteriors, NaN off the moments.

    Returns:
        (R,) posteriors, finite.
    """
    R = len(t)
    out = np.asarray(post, float).copy()
    miss = ~np.isfinite(out)
    if R == 0 or not miss.any():
        return out
    order = np.lexsort((t, row_track))
    p = out[order]
    trk = row_track[order]
    ok = np.isfinite(p)
    pos = np.arange(R)
    prev_i = np.maximum.accumulate(np.where(ok, pos, -1))
    next_i = np.minimum.accumulate(np.where(ok, pos, R)[::-1])[::-1]
    has_prev = (prev_i >= 0) & (trk[np.maximum(prev_i, 0)] == trk)
    has_next = (next_i < R) & (trk[np.minimum(next_i, R - 1)] == trk)
    lo = np.where(has_prev, p[np.maximum(prev_i, 0)], np.inf)
    hi = np.where(has_next, p[np.minimum(next_i, R - 1)], np.inf)
    v = np.minimum(lo, hi)
    v[~np.isfinite(v)] = 0.0
    filled = np.where(ok, p, v)
    out[order] = filled
    return out
