"""Head-to-person pairing."""

from __future__ import annotations

import itertools

import numpy as np

from optincam.vision.pairing import (
    INFEASIBLE,
    PairingConfig,
    assign_heads,
    pair_heads,
    pairing_cost,
)


def _person(cx: float, top: float, h: float) -> list[float]:
    return [cx - 0.2 * h, top, cx + 0.2 * h, top + h]


def _head(cx: float, cy: float, w: float) -> list[float]:
    return [cx - w / 2, cy - 0.6 * w, cx + w / 2, cy + 0.6 * w]


def test_pairs_heads_with_their_bodies_regardless_of_order() -> None:
    persons = np.array([_person(100, 50, 200), _person(300, 60, 180)])
    heads = np.array([_head(302, 73, 18), _head(98, 64, 20)])  # listed in the other order
    pp = pair_heads(persons, [0.9, 0.8], heads, [0.7, 0.6])
    assert len(pp) == 2 and not pp.synthetic.any()
    assert pp.head_index.tolist() == [1, 0]
    np.testing.assert_allclose(pp.head_xyxy, heads[[1, 0]])
    np.testing.assert_allclose(pp.head_score, [0.6, 0.7])


def test_head_outside_upper_region_makes_a_synthetic_person() -> None:
    persons = np.array([_person(100, 50, 200)])
    heads = np.array([_head(100, 200, 20),   # at the person's waist: not its head
                      _head(400, 80, 16)])   # no body at all
    pp = pair_heads(persons, [0.9], heads, [0.8, 0.7])
    assert pp.head_index.tolist() == [-1, 0, 1]
    assert np.isnan(pp.head_xyxy[0]).all()
    assert pp.synthetic.tolist() == [False, True, True]
    assert pp.person_index.tolist() == [0, -1, -1]
    # The synthetic box hangs below its head, centred on it, body-sized.
    syn = pp.xyxy[2]
    head = heads[1]
    assert syn[1] == head[1] and syn[3] > head[3] + 5 * (head[3] - head[1])
    assert abs((syn[0] + syn[2]) / 2 - (head[0] + head[2]) / 2) < 1e-9
    assert pp.score[2] == 0.7
    off = pair_heads(persons, [0.9], heads, [0.8, 0.7],
                     config=PairingConfig(synthesize_bodies=False))
    assert len(off) == 1 and off.head_index.tolist() == [-1]


def test_one_head_per_person() -> None:
    persons = np.array([_person(100, 50, 200)])
    heads = np.array([_head(100, 64, 20), _head(108, 66, 19)])  # occluded person's head too
    pp = pair_heads(persons, [0.9], heads)
    assert pp.head_index[0] == 0  # the better-placed head
    assert pp.synthetic.tolist() == [False, True] and pp.head_index[1] == 1


def test_implausible_head_size_is_infeasible() -> None:
    persons = np.array([_person(100, 50, 200)])
    cost, feasible = pairing_cost(persons, np.array([_head(100, 64, 120), _head(100, 64, 2)]))
    assert not feasible.any() and (cost == INFEASIBLE).all()


def _brute_force(cost: np.ndarray, feasible: np.ndarray) -> tuple[int, float]:
    """Best (count, cost) over all one-to-one partial assignments of feasible pairs."""
    n_p, n_h = cost.shape
    best = (0, 0.0)
    for k in range(1, min(n_p, n_h) + 1):
        for heads in itertools.permutations(range(n_h), k):
            for persons in itertools.combinations(range(n_p), k):
                pairs = list(zip(persons, heads, strict=True))
                if all(feasible[p, h] for p, h in pairs):
                    c = float(sum(cost[p, h] for p, h in pairs))
                    if k > best[0] or (k == best[0] and c < best[1] - 1e-12):
                        best = (k, c)
    return best


def test_assignment_is_optimal_against_brute_force() -> None:
    rng = np.random.default_rng(3)
    for _ in range(60):
        n_p, n_h = int(rng.integers(1, 5)), int(rng.integers(1, 5))
        cx = rng.uniform(0, 120, n_p)
        h = rng.uniform(80, 160, n_p)
        persons = np.array([_person(c, 20, hh) for c, hh in zip(cx, h, strict=True)])
        # Heads near random persons' head spots, jittered (many conflicts).
        owner = rng.integers(0, n_p, n_h)
        heads = np.array([_head(cx[o] + rng.normal(0, 8), 20 + 0.08 * h[o] + rng.normal(0, 6),
                                0.1 * h[o] * rng.uniform(0.6, 1.5)) for o in owner])
        cost, feasible = pairing_cost(persons, heads)
        got = assign_heads(cost, feasible)
        assert len(set(got[got >= 0].tolist())) == int((got >= 0).sum())  # one to one
        assert all(feasible[p, j] for j, p in enumerate(got) if p >= 0)
        count = int((got >= 0).sum())
        total = float(sum(cost[p, j] for j, p in enumerate(got) if p >= 0))
        bf = _brute_force(cost, feasible)
        assert count == bf[0]
        assert abs(total - bf[1]) < 1e-9


def test_empty_inputs() -> None:
    pp = pair_heads(np.zeros((0, 4)), np.zeros(0), np.zeros((0, 4)))
    assert len(pp) == 0 and pp.head_xyxy.shape == (0, 4)
    pp = pair_heads(np.array([_person(0, 0, 100)]), [0.5], np.zeros((0, 4)))
    assert len(pp) == 1 and np.isnan(pp.head_xyxy).all()
