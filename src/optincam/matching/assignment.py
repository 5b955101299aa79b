"""The paper's assignment program (Sec. III-C, Eqs. 2-5) and exact solvers for it.

Variables ``x_ij`` in {0, 1} for the admissible pairs (finite cost ``c_ij <= c_th``; Eq. 5 is
applied by leaving the other pairs out), maximising ``sum x_ij / max(c_ij, eps)`` subject to

- each tracklet to at most one tag (Eq. 3): one row per tracklet with >= 2 admissible tags;
- tracklets overlapping in time never share a tag (Eq. 4). Tracklet ``j`` occupies the
  closed interval ``[start_j, end_j]``; two tracklets overlap when their intervals share
  a point. With ``formulation="clique"`` (default) there is one row per tag per maximal
  set of mutually overlapping admissible tracklets (found by a sweep over the points
  where the alive set changes); ``"pairwise"`` writes the paper's one row per pair. Both
  have the same integer solutions; the clique form makes each tag's block an interval
  matrix, so its LP relaxation is far more often integral.

``solve_assignment(method="auto")`` splits the program into independent components
(variables that share no row, directly or through others), solves every component that
involves one tag only by the exact weighted-interval-scheduling dynamic program, and the
rest by the LP relaxation (HiGHS), accepting it where it is integral and re-solving the
components with a fractional value as a MILP (``scipy.optimize.milp``, HiGHS, gap 0).
The result is always an exact optimum. :func:`interval_schedule` and
:func:`lagrangian_bound` are also test oracles.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, milp
from scipy.sparse.csgraph import connected_components

Formulation = Literal["clique", "pairwise"]
Method = Literal["auto", "lp_first", "milp"]

_INT_TOL = 1e-6


@dataclass(frozen=True)
class Assignment:
    """A solution of the assignment program.

    Attributes:
        tag_of: (J,) the tag index assigned to each tracklet, -1 for none.
        objective: The objective value ``sum x_ij / max(c_ij, eps)``.
        method: How it was solved: ``"empty"``, ``"dp"`` (all components by dynamic
            programming), ``"lp"`` (the LP relaxation was integral), ``"milp"``.
        n_vars: Number of variables (admissible pairs).
        n_rows: Number of constraint rows handed to HiGHS (0 when none was needed).
        lp_integral: Whether the LP relaxation was integral (None when no LP was solved).
        solve_ms: Wall time of the solve, milliseconds.
    """

    tag_of: np.ndarray
    objective: float
    method: str
    n_vars: int
    n_rows: int
    lp_integral: bool | None
    solve_ms: float

    def x(self, n_tags: int) -> np.ndarray:
        """(K, J) the binary assignment matrix."""
        out = np.zeros((n_tags, len(self.tag_of)), bool)
        j = np.nonzero(self.tag_of >= 0)[0]
        out[self.tag_of[j], j] = True
        return out


# ---------------------------------------------------------------- interval structure


def overlaps(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """(n, n) bool: closed intervals ``[start, end]`` share a point (diagonal True)."""
    return (start[:, None] <= end[None, :]) & (start[None, :] <= end[:, None])


def maximal_cliques(start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """The maximal sets of mutually overlapping closed intervals.

    Sweeps the sorted endpoints (starts before ends at equal times): the alive set just
    before each end that follows a start is a maximal clique, and every maximal clique
    arises so (intervals on a line: pairwise overlapping implies a common point).

    Args:
        start: (n,) interval starts.
        end: (n,) interval ends (>= start).

    Returns:
        (P, n) bool membership matrix, one row per maximal clique (P <= n).
    """
    start = np.asarray(start, np.float64)
    end = np.asarray(end, np.float64)
    n = len(start)
    if n == 0:
        return np.zeros((0, 0), bool)
    times = np.concatenate([start, end])
    kinds = np.concatenate([np.zeros(n, np.int8), np.ones(n, np.int8)])
    order = np.lexsort((kinds, times))
    k = kinds[order]
    points = times[order][:-1][(k[:-1] == 0) & (k[1:] == 1)]
    return (start[None, :] <= points[:, None]) & (end[None, :] >= points[:, None])


def interval_schedule(weights: np.ndarray, start: np.ndarray, end: np.ndarray
                      ) -> tuple[np.ndarray, float]:
    """Exact maximum-weight set of pairwise non-overlapping closed intervals (one tag).

    The classic O(n log n) dynamic program over intervals sorted by end; only positive
    weights are ever chosen.

    Args:
        weights: (n,) weights.
        start: (n,) interval starts.
        end: (n,) interval ends.

    Returns:
        ``(chosen, value)``: (n,) bool and the total weight of the chosen intervals.
    """
    weights = np.asarray(weights, np.float64)
    n = len(weights)
    chosen = np.zeros(n, bool)
    cand = np.nonzero(weights > 0)[0]
    if len(cand) == 0:
        return chosen, 0.0
    order = cand[np.argsort(end[cand], kind="stable")]
    e = end[order]
    s = start[order]
    w = weights[order]
    # p[k]: number of intervals (in end order) ending strictly before interval k starts.
    p = np.searchsorted(e, s, side="left")
    m = len(order)
    best = np.zeros(m + 1)
    take = np.zeros(m, bool)
    for k in range(m):
        incl = w[k] + best[p[k]]
        if incl > best[k]:
            best[k + 1] = incl
            take[k] = True
        else:
            best[k + 1] = best[k]
    k = m
    while k > 0:
        if take[k - 1]:
            chosen[order[k - 1]] = True
            k = p[k - 1]
        else:
            k -= 1
    return chosen, float(best[m])


# -------------------------------------------------------------------- the program


def _weights(cost: np.ndarray, c_th: float, eps: float, weights: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cost = np.asarray(cost, np.float64)
    ok = np.isfinite(cost) & (cost <= c_th)
    if weights is not None:
        weights = np.asarray(weights, np.float64)
        if weights.shape != cost.shape:
            raise ValueError(f"weights {weights.shape} do not match costs {cost.shape}")
        ok &= np.isfinite(weights) & (weights > 0)
    vi, vj = np.nonzero(ok)
    w = 1.0 / np.maximum(cost[vi, vj], eps) if weights is None else weights[vi, vj]
    return vi, vj, w


def build_constraints(vi: np.ndarray, vj: np.ndarray, start: np.ndarray, end: np.ndarray,
                      formulation: Formulation = "clique") -> sp.csr_matrix:
    """The constraint matrix (rows <= 1) of the program over the given variables.

    Args:
        vi: (V,) tag index of each variable.
        vj: (V,) tracklet index of each variable.
        start: (J,) tracklet starts.
        end: (J,) tracklet ends.
        formulation: ``"clique"`` or ``"pairwise"`` rows for Eq. 4.

    Returns:
        (rows, V) sparse 0/1 matrix; rows with one variable only are left out.
    """
    V = len(vi)
    rows: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    n_rows = 0
    # Eq. 3: one row per tracklet with >= 2 variables.
    if V:
        uj, inv, cnt = np.unique(vj, return_inverse=True, return_counts=True)
        multi = cnt[inv] >= 2
        if multi.any():
            _, r = np.unique(inv[multi], return_inverse=True)
            rows.append(r)
            cols.append(np.nonzero(multi)[0])
            n_rows = int(r.max()) + 1
    # Eq. 4 per tag.
    for i in np.unique(vi):
        idx = np.nonzero(vi == i)[0]
        if len(idx) < 2:
            continue
        s, e = start[vj[idx]], end[vj[idx]]
        if formulation == "clique":
            M = maximal_cliques(s, e)
            M = M[M.sum(axis=1) >= 2]
            r, c = np.nonzero(M)
        elif formulation == "pairwise":
            a, b = np.nonzero(np.triu(overlaps(s, e), k=1))
            r = np.repeat(np.arange(len(a)), 2)
            c = np.stack([a, b], axis=1).ravel()
        else:
            raise ValueError(f"unknown formulation {formulation!r}")
        if len(r):
            rows.append(r + n_rows)
            cols.append(idx[c])
            n_rows += int(r.max()) + 1
    if not rows:
        return sp.csr_matrix((0, V))
    r = np.concatenate(rows)
    c = np.concatenate(cols)
    return sp.csr_matrix((np.ones(len(r)), (r, c)), shape=(n_rows, V))


def _highs(w: np.ndarray, A: sp.csr_matrix, integer: bool) -> np.ndarray:
    n = len(w)
    cons = [LinearConstraint(A, -np.inf, 1.0)] if A.shape[0] else []
    res = milp(-w, constraints=cons, integrality=np.full(n, 1 if integer else 0),
               bounds=Bounds(0.0, 1.0), options={"mip_rel_gap": 0.0} if integer else None)
    if res.x is None:
        raise RuntimeError(f"HiGHS failed on the assignment program: {res.message}")
    return np.asarray(res.x)


def _solve_lp_first(w: np.ndarray, A: sp.csr_matrix, labels: np.ndarray | None
                    ) -> tuple[np.ndarray, bool]:
    """LP relaxation; re-solve the fractional components (all when labels is None) as MILP."""
    x = _highs(w, A, integer=False)
    frac = np.abs(x - np.round(x)) > _INT_TOL
    if not frac.any():
        return np.round(x).astype(bool), True
    if labels is None:
        redo = np.ones(len(w), bool)
    else:
        redo = np.isin(labels, np.unique(labels[frac]))
    x = np.round(x)
    idx = np.nonzero(redo)[0]
    sub = A[:, idx]
    sub = sub[np.diff(sub.indptr) > 0]
    x[idx] = np.round(_highs(w[idx], sub.tocsr(), integer=True))
    return x.astype(bool), False


def solve_assignment(cost: np.ndarray, start: np.ndarray, end: np.ndarray, c_th: float, *,
                     eps: float = 1e-3, formulation: Formulation = "clique",
                     method: Method = "auto", weights: np.ndarray | None = None
                     ) -> Assignment:
    """Solve the assignment program exactly.

    Args:
        cost: (K, J) pair costs; non-finite entries and entries above ``c_th`` are not
            variables.
        start: (J,) tracklet start times.
        end: (J,) tracklet end times.
        c_th: The cost threshold (Eq. 5).
        eps: Costs below this count as ``eps`` in the objective ``1 / c``.
        formulation: ``"clique"`` or ``"pairwise"`` rows for Eq. 4.
        method: ``"auto"`` (decompose; DP for one-tag components; LP first, MILP for
            fractional components), ``"lp_first"`` (LP on the whole program, MILP if
            fractional), ``"milp"`` (one MILP on the whole program).
        weights: (K, J) objective weights of the pairs instead of the paper's
            ``1 / max(c, eps)`` (pairs whose weight is not positive are not variables).

    Returns:
        The optimal assignment.
    """
    t0 = time.perf_counter()
    cost = np.asarray(cost, np.float64)
    K, J = cost.shape
    start = np.asarray(start, np.float64)
    end = np.asarray(end, np.float64)
    vi, vj, w = _weights(cost, c_th, eps, weights)
    V = len(vi)
    tag_of = np.full(J, -1, np.int64)
    if V == 0:
        return Assignment(tag_of, 0.0, "empty", 0, 0, None, 1e3 * (time.perf_counter() - t0))
    A = build_constraints(vi, vj, start, end, formulation)
    x = np.zeros(V, bool)
    lp_integral: bool | None = None
    n_rows = 0
    if method == "milp":
        x = np.round(_highs(w, A, integer=True)).astype(bool)
        used, n_rows = "milp", A.shape[0]
    elif method == "lp_first":
        x, lp_integral = _solve_lp_first(w, A, None)
        used, n_rows = ("lp" if lp_integral else "milp"), A.shape[0]
    elif method == "auto":
        labels = _components(A, V)
        # Components whose variables all belong to one tag: weighted interval scheduling.
        lab_min = np.full(V, K, np.int64)
        lab_max = np.full(V, -1, np.int64)
        np.minimum.at(lab_min, labels, vi)
        np.maximum.at(lab_max, labels, vi)
        easy = (lab_min == lab_max)[labels]
        for i in np.unique(vi[easy]):
            idx = np.nonzero(easy & (vi == i))[0]
            chosen, _ = interval_schedule(w[idx], start[vj[idx]], end[vj[idx]])
            x[idx] = chosen
        used = "dp"
        hard = np.nonzero(~easy)[0]
        if len(hard):
            sub = A[:, hard]
            sub = sub[np.diff(sub.indptr) > 0].tocsr()
            xh, lp_integral = _solve_lp_first(w[hard], sub, labels[hard])
            x[hard] = xh
            used, n_rows = ("lp" if lp_integral else "milp"), sub.shape[0]
    else:
        raise ValueError(f"unknown method {method!r}")
    tag_of[vj[x]] = vi[x]
    return Assignment(tag_of, float(w[x].sum()), used, V, n_rows, lp_integral,
                      1e3 * (time.perf_counter() - t0))


def _components(A: sp.csr_matrix, V: int) -> np.ndarray:
    """(V,) component label of each variable (variables linked through shared rows)."""
    if A.shape[0] == 0:
        return np.arange(V)
    coo = A.tocoo()
    n = V + A.shape[0]
    G = sp.csr_matrix((np.ones(coo.nnz), (coo.col, V + coo.row)), shape=(n, n))
    _, labels = connected_components(G, directed=False)
    return labels[:V]


def objective_value(cost: np.ndarray, tag_of: np.ndarray, eps: float = 1e-3) -> float:
    """The objective ``sum 1 / max(c_ij, eps)`` of an assignment (-1: unassigned)."""
    j = np.nonzero(tag_of >= 0)[0]
    return float((1.0 / np.maximum(cost[tag_of[j], j], eps)).sum())


def is_feasible(cost: np.ndarray, start: np.ndarray, end: np.ndarray, c_th: float,
                tag_of: np.ndarray) -> bool:
    """Whether an assignment satisfies Eqs. 3-5 (Eq. 3 holds by construction of tag_of)."""
    j = np.nonzero(tag_of >= 0)[0]
    c = cost[tag_of[j], j]
    if not (np.isfinite(c) & (c <= c_th)).all():
        return False
    for i in np.unique(tag_of[j]):
        jj = j[tag_of[j] == i]
        ov = overlaps(start[jj], end[jj])
        if np.triu(ov, k=1).any():
            return False
    return True


def lagrangian_bound(cost: np.ndarray, start: np.ndarray, end: np.ndarray, c_th: float, *,
                     eps: float = 1e-3, iters: int = 300) -> tuple[float, np.ndarray]:
    """An upper bound on the optimum by relaxing Eq. 3 with multipliers ``lambda_j >= 0``.

    ``L(lambda) = sum_j lambda_j + sum_i max_S sum_{j in S} (w_ij - lambda_j)``, where each
    tag's inner problem is weighted interval scheduling (exact DP). Every ``lambda >= 0``
    gives a valid bound; projected subgradient descent (step ``w_max / sqrt(k + 1)``)
    tightens it towards the clique LP's value.

    Args:
        cost, start, end, c_th, eps: As :func:`solve_assignment`.
        iters: Subgradient iterations.

    Returns:
        ``(bound, lambda)``: the best bound found and its (J,) multipliers.
    """
    cost = np.asarray(cost, np.float64)
    K, J = cost.shape
    vi, vj, w = _weights(cost, c_th, eps)
    lam = np.zeros(J)
    if len(w) == 0:
        return 0.0, lam
    best, best_lam = np.inf, lam.copy()
    step0 = float(w.max())
    per_tag = [np.nonzero(vi == i)[0] for i in range(K)]
    for k in range(iters):
        total = lam.sum()
        count = np.zeros(J)
        for idx in per_tag:
            if len(idx) == 0:
                continue
            chosen, val = interval_schedule(w[idx] - lam[vj[idx]], start[vj[idx]],
                                            end[vj[idx]])
            total += val
            np.add.at(count, vj[idx][chosen], 1.0)
        if total < best:
            best, best_lam = total, lam.copy()
        g = 1.0 - count
        if not (g < 0).any() and (lam[g > 0] == 0).all():
            break  # complementary slackness: the bound is tight
        lam = np.maximum(0.0, lam - step0 / np.sqrt(k + 1.0) * g)
    return float(best), best_lam
