"""The assignment program: optimality against brute force, feasibility, formulations."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from optincam.matching.assignment import (
    build_constraints,
    interval_schedule,
    is_feasible,
    lagrangian_bound,
    maximal_cliques,
    objective_value,
    overlaps,
    solve_assignment,
)

C_TH = 1.5


def random_instance(rng, K, J, p_inf=0.2):
    start = np.round(rng.uniform(0, 10, J), 1)
    end = start + np.round(rng.uniform(0, 4, J), 1)
    cost = rng.uniform(0.3, 2.5, (K, J))
    cost[rng.random((K, J)) < p_inf] = np.inf
    return cost, start, end


def brute_force(cost, start, end, c_th=C_TH):
    """Best objective over all (K + 1)^J assignments, vectorised."""
    K, J = cost.shape
    combos = np.array(list(itertools.product(range(-1, K), repeat=J)), dtype=np.int64)
    ok = np.ones(len(combos), bool)
    w = np.zeros(len(combos))
    ov = np.triu(overlaps(start, end), k=1)
    for j in range(J):
        t = combos[:, j]
        c = np.where(t >= 0, cost[np.maximum(t, 0), j], 0.0)
        ok &= (t < 0) | (np.isfinite(c) & (c <= c_th))
        w += np.where(t >= 0, 1.0 / np.maximum(c, 1e-3), 0.0)
    for a, b in zip(*np.nonzero(ov), strict=True):
        ok &= ~((combos[:, a] >= 0) & (combos[:, a] == combos[:, b]))
    return float(w[ok].max())


@pytest.mark.parametrize("seed", range(40))
def test_optimal_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    K, J = int(rng.integers(1, 4)), int(rng.integers(1, 9))
    cost, start, end = random_instance(rng, K, J)
    best = brute_force(cost, start, end)
    for method in ("auto", "lp_first", "milp"):
        for form in ("clique", "pairwise"):
            res = solve_assignment(cost, start, end, C_TH, method=method, formulation=form)
            assert is_feasible(cost, start, end, C_TH, res.tag_of)
            assert res.objective == pytest.approx(best, rel=1e-9, abs=1e-12)
            assert objective_value(cost, res.tag_of) == pytest.approx(res.objective)
    bound, lam = lagrangian_bound(cost, start, end, C_TH)
    assert bound >= best - 1e-9
    assert (lam >= 0).all()


def test_lagrangian_bound_is_close_on_larger_instances():
    rng = np.random.default_rng(7)
    cost, start, end = random_instance(rng, 4, 40)
    res = solve_assignment(cost, start, end, C_TH)
    bound, _ = lagrangian_bound(cost, start, end, C_TH, iters=400)
    assert res.objective - 1e-9 <= bound <= 1.05 * res.objective


def test_overlapping_tracklets_never_share_a_tag_and_c_th_respected():
    # Tracklets 0 and 1 overlap and both fit tag 0 well; 2 is far from it (cost > c_th).
    cost = np.array([[1.0, 1.1, 1.6]])
    start = np.array([0.0, 5.0, 20.0])
    end = np.array([10.0, 15.0, 30.0])
    res = solve_assignment(cost, start, end, C_TH)
    assert res.tag_of.tolist() == [0, -1, -1]
    # Touching at one point counts as overlapping (closed intervals).
    res = solve_assignment(np.array([[1.0, 1.0]]), np.array([0.0, 10.0]),
                           np.array([10.0, 20.0]), C_TH)
    assert (res.tag_of >= 0).sum() == 1
    # Non-overlapping: both assigned to the one tag.
    res = solve_assignment(np.array([[1.0, 1.0]]), np.array([0.0, 10.1]),
                           np.array([10.0, 20.0]), C_TH)
    assert res.tag_of.tolist() == [0, 0]


@pytest.mark.parametrize("seed", range(20))
def test_random_instances_always_feasible_and_below_c_th(seed):
    rng = np.random.default_rng(100 + seed)
    cost, start, end = random_instance(rng, 5, 60, p_inf=0.1)
    res = solve_assignment(cost, start, end, C_TH)
    assert is_feasible(cost, start, end, C_TH, res.tag_of)
    j = np.nonzero(res.tag_of >= 0)[0]
    assert (cost[res.tag_of[j], j] <= C_TH).all()
    ref = solve_assignment(cost, start, end, C_TH, method="milp", formulation="pairwise")
    assert res.objective == pytest.approx(ref.objective, rel=1e-9)


def brute_maximal_cliques(start, end):
    n = len(start)
    ov = overlaps(start, end)
    cliques = []
    for r in range(1, n + 1):
        for c in itertools.combinations(range(n), r):
            if ov[np.ix_(c, c)].all():
                cliques.append(frozenset(c))
    return {c for c in cliques if not any(c < d for d in cliques)}


@pytest.mark.parametrize("seed", range(15))
def test_maximal_cliques_against_enumeration(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 9))
    start = np.round(rng.uniform(0, 10, n))
    end = start + np.round(rng.uniform(0, 4, n))
    M = maximal_cliques(start, end)
    got = {frozenset(np.nonzero(row)[0].tolist()) for row in M}
    assert len(got) == len(M)
    assert got == brute_maximal_cliques(start, end)


@pytest.mark.parametrize("seed", range(15))
def test_clique_and_pairwise_formulations_have_the_same_integer_points(seed):
    rng = np.random.default_rng(seed)
    K, J = 2, 7
    cost, start, end = random_instance(rng, K, J, p_inf=0.0)
    cost[:] = 1.0
    vi, vj = np.nonzero(np.isfinite(cost))
    A_c = build_constraints(vi, vj, start, end, "clique").toarray()
    A_p = build_constraints(vi, vj, start, end, "pairwise").toarray()
    X = np.array(list(itertools.product([0, 1], repeat=len(vi))), dtype=float)
    feas_c = ((X @ A_c.T) <= 1).all(axis=1) if len(A_c) else np.ones(len(X), bool)
    feas_p = ((X @ A_p.T) <= 1).all(axis=1) if len(A_p) else np.ones(len(X), bool)
    np.testing.assert_array_equal(feas_c, feas_p)
    assert A_c.shape[0] <= A_p.shape[0]


@pytest.mark.parametrize("seed", range(10))
def test_interval_schedule_against_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 11))
    start = np.round(rng.uniform(0, 10, n), 1)
    end = start + np.round(rng.uniform(0, 3, n), 1)
    w = rng.uniform(-0.5, 2.0, n)
    chosen, value = interval_schedule(w, start, end)
    ov = np.triu(overlaps(start, end), k=1)
    best = 0.0
    for r in range(n + 1):
        for c in itertools.combinations(range(n), r):
            c = list(c)
            if not ov[np.ix_(c, c)].any():
                best = max(best, w[c].sum())
    assert value == pytest.approx(best)
    assert w[chosen].sum() == pytest.approx(value)
    assert not ov[np.ix_(chosen, chosen)].any()


def test_empty_and_all_inadmissible():
    res = solve_assignment(np.zeros((0, 0)), np.zeros(0), np.zeros(0), C_TH)
    assert res.method == "empty" and len(res.tag_of) == 0
    res = solve_assignment(np.full((2, 3), 2.0), np.zeros(3), np.ones(3), C_TH)
    assert (res.tag_of == -1).all() and res.objective == 0.0
