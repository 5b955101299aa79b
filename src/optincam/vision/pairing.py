"""Head-to-person pairing: each head box goes to at most one person box, one to one.

A head can belong to a person when its centre lies in the person box's upper region
(horizontally inside the box, widened by a margin; vertically between a little above the
box top and ``upper_fraction`` of the box height below it) and its width is a plausible
fraction of the box height. Among the feasible pairs the assignment is a maximum-cardinality,
minimum-cost matching (scipy's ``linear_sum_assignment`` on a cost matrix with a large
constant for infeasible pairs). The cost is the squared, normalised deviation of the head
from where a head is expected in that box: horizontal offset from the box centre line,
vertical offset from the expected head centre, and log ratio of head width to the expected
width.

Heads left without a body (body out of view, occluded or missed by the detector) become
persons of their own with a synthetic box extrapolated from the head (body proportions in
head units) and ``synthetic = True``.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class PairingConfig:
    """Geometry of a head inside a person box, in fractions of the box.

    Attributes:
        upper_fraction: The head centre must lie within this fraction of the box height
            from its top.
        above_fraction: ... or at most this fraction of the box height above the top
            (a box cut at the head).
        side_margin: Horizontal margin, in box widths, beyond each side of the box.
        head_centre_fraction: Expected head-centre depth below the box top, in box heights.
        head_width_fraction: Expected head width in box heights (a standing adult's head,
            about 0.16 m of 1.7 m, is ~0.1; boxes of occluded people are shorter).
        min_width_ratio: Head width / expected width below this is infeasible.
        max_width_ratio: ... above this is infeasible.
        w_horizontal: Cost weight of the horizontal offset (in box widths, squared).
        w_vertical: Cost weight of the vertical offset (in box heights, squared).
        w_size: Cost weight of the squared log width ratio.
        synthesize_bodies: Heads without a person box become persons of their own.
        body_height_heads: Synthetic box height in head heights (head top to feet).
        body_width_heads: Synthetic box width in head widths.
        learn_proportions: The trackers (:mod:`~optincam.vision.tracking`) replace the two
            proportions above by the medians over the recording's paired real person
            boxes (offline: all frames; online: the frames so far), once at least
            ``min_pairs_to_learn`` pairs were seen: the detector's own box proportions,
            whatever they are.
        min_pairs_to_learn: Pairs needed before learnt proportions are used.
    """

    upper_fraction: float = 0.35
    above_fraction: float = 0.05
    side_margin: float = 0.1
    head_centre_fraction: float = 0.07
    head_width_fraction: float = 0.1
    min_width_ratio: float = 0.3
    max_width_ratio: float = 3.5
    w_horizontal: float = 4.0
    w_vertical: float = 4.0
    w_size: float = 1.0
    synthesize_bodies: bool = True
    body_height_heads: float = 7.5
    body_width_heads: float = 2.5
    learn_proportions: bool = True
    min_pairs_to_learn: int = 30


@dataclass(frozen=True)
class PairedPersons:
    """Persons of one frame with their heads.

    Attributes:
        xyxy: (M, 4) person boxes: the P input boxes first (in input order), then one
            synthetic box per unpaired head (when enabled).
        score: (M,) person scores (the head's score for synthetic persons).
        head_xyxy: (M, 4) the paired head box; NaN rows where none.
        head_score: (M,) the head's score; NaN where none.
        synthetic: (M,) True for persons made from a head alone.
        person_index: (M,) index into the input persons; -1 for synthetic ones.
        head_index: (M,) index into the input heads; -1 where none.
    """

    xyxy: np.ndarray
    score: np.ndarray
    head_xyxy: np.ndarray
    head_score: np.ndarray
    synthetic: np.ndarray
    person_index: np.ndarray
    head_index: np.ndarray

    def __len__(self) -> int:
        return len(self.xyxy)


INFEASIBLE = 1e6


def pairing_cost(persons_xyxy: np.ndarray, heads_xyxy: np.ndarray,
                 config: PairingConfig = PairingConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Cost and feasibility of assigning each head to each person.

    Args:
        persons_xyxy: (P, 4) person boxes.
        heads_xyxy: (H, 4) head boxes.
        config: Geometry.

    Returns:
        ``(cost, feasible)``: (P, H) cost (``INFEASIBLE`` where not feasible) and (P, H) bool.
    """
    p = np.asarray(persons_xyxy, float).reshape(-1, 4)
    h = np.asarray(heads_xyxy, float).reshape(-1, 4)
    pw = np.maximum(p[:, 2] - p[:, 0], 1e-6)[:, None]
    ph = np.maximum(p[:, 3] - p[:, 1], 1e-6)[:, None]
    pcx = ((p[:, 0] + p[:, 2]) / 2)[:, None]
    hcx = ((h[:, 0] + h[:, 2]) / 2)[None, :]
    hcy = ((h[:, 1] + h[:, 3]) / 2)[None, :]
    hw = np.maximum(h[:, 2] - h[:, 0], 1e-6)[None, :]
    top = p[:, 1][:, None]
    inside_x = ((hcx >= p[:, 0][:, None] - config.side_margin * pw)
                & (hcx <= p[:, 2][:, None] + config.side_margin * pw))
    inside_y = (hcy >= top - config.above_fraction * ph) & (hcy <= top + config.upper_fraction * ph)
    ratio = hw / (config.head_width_fraction * ph)
    size_ok = (ratio >= config.min_width_ratio) & (ratio <= config.max_width_ratio)
    feasible = inside_x & inside_y & size_ok
    dx = (hcx - pcx) / pw
    dy = (hcy - (top + config.head_centre_fraction * ph)) / ph
    cost = (config.w_horizontal * dx**2 + config.w_vertical * dy**2
            + config.w_size * np.log(np.clip(ratio, 1e-6, None)) ** 2)
    return np.where(feasible, cost, INFEASIBLE), feasible


def assign_heads(cost: np.ndarray, feasible: np.ndarray) -> np.ndarray:
    """Maximum-cardinality, minimum-cost one-to-one assignment of heads to persons.

    Args:
        cost: (P, H) costs.
        feasible: (P, H) bool.

    Returns:
        (H,) the person index of each head, -1 for none.
    """
    n_p, n_h = cost.shape
    out = np.full(n_h, -1, np.int64)
    if n_p == 0 or n_h == 0 or not feasible.any():
        return out
    # Only rows/columns with a feasible pair take part (smaller problem, same optimum).
    rows = np.flatnonzero(feasible.any(1))
    cols = np.flatnonzero(feasible.any(0))
    sub = np.where(feasible[np.ix_(rows, cols)], cost[np.ix_(rows, cols)], INFEASIBLE)
    r, c = linear_sum_assignment(sub)
    ok = feasible[rows[r], cols[c]]
    out[cols[c[ok]]] = rows[r[ok]]
    return out


def synthetic_person_boxes(heads_xyxy: np.ndarray, config: PairingConfig = PairingConfig()
                           ) -> np.ndarray:
    """Person boxes extrapolated from head boxes (body proportions in head units).

    Args:
        heads_xyxy: (H, 4) head boxes.
        config: ``body_height_heads`` and ``body_width_heads``.

    Returns:
        (H, 4) boxes: top at the head top, centred on the head horizontally.
    """
    h = np.asarray(heads_xyxy, float).reshape(-1, 4)
    cx = (h[:, 0] + h[:, 2]) / 2
    half_w = config.body_width_heads * (h[:, 2] - h[:, 0]) / 2
    height = config.body_height_heads * (h[:, 3] - h[:, 1])
    return np.stack([cx - half_w, h[:, 1], cx + half_w, h[:, 1] + height], 1)


class BodyProportions:
    """Running medians of the person-box / head-box height and width ratios of real pairs.

    Args:
        config: Defaults and the minimum number of pairs.
    """

    def __init__(self, config: PairingConfig = PairingConfig()) -> None:
        self.config = config
        self._h: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._n = 0
        self._cached: tuple[float, float] | None = None

    def add(self, pairs: PairedPersons) -> None:
        """Learn from one frame's real (not synthetic) person boxes with a head."""
        m = ~pairs.synthetic & np.isfinite(pairs.head_xyxy).all(1)
        if not m.any():
            return
        b, h = pairs.xyxy[m], pairs.head_xyxy[m]
        hh, hw = h[:, 3] - h[:, 1], h[:, 2] - h[:, 0]
        ok = (hh > 0) & (hw > 0)
        if not ok.any():
            return
        self._h.append((b[ok, 3] - b[ok, 1]) / hh[ok])
        self._w.append((b[ok, 2] - b[ok, 0]) / hw[ok])
        self._n += int(ok.sum())
        self._cached = None

    def ratios(self) -> tuple[float, float]:
        """(height, width) ratios: the medians, or the config's until enough pairs."""
        c = self.config
        if self._n < c.min_pairs_to_learn:
            return c.body_height_heads, c.body_width_heads
        if self._cached is None:
            self._cached = (float(np.median(np.concatenate(self._h))),
                            float(np.median(np.concatenate(self._w))))
        return self._cached

    def resynthesise(self, pairs: PairedPersons) -> PairedPersons:
        """``pairs`` with its synthetic boxes rebuilt with the current ratios."""
        if not pairs.synthetic.any():
            return pairs
        hr, wr = self.ratios()
        cfg = replace(self.config, body_height_heads=hr, body_width_heads=wr)
        xyxy = pairs.xyxy.copy()
        xyxy[pairs.synthetic] = synthetic_person_boxes(pairs.head_xyxy[pairs.synthetic], cfg)
        return replace(pairs, xyxy=xyxy)


def pair_heads(persons_xyxy: np.ndarray, person_scores: np.ndarray, heads_xyxy: np.ndarray,
               head_scores: np.ndarray | None = None,
               config: PairingConfig = PairingConfig()) -> PairedPersons:
    """Pair the head boxes of one frame with its person boxes.

    Args:
        persons_xyxy: (P, 4) person boxes.
        person_scores: (P,) their scores.
        heads_xyxy: (H, 4) head boxes.
        head_scores: (H,) their scores (1.0 when None).
        config: Geometry and synthetic-body options.

    Returns:
        The persons with their heads (see :class:`PairedPersons`).
    """
    p = np.asarray(persons_xyxy, float).reshape(-1, 4)
    ps = np.asarray(person_scores, float).reshape(-1)
    h = np.asarray(heads_xyxy, float).reshape(-1, 4)
    hs = np.ones(len(h)) if head_scores is None else np.asarray(head_scores, float).reshape(-1)
    if len(ps) != len(p) or len(hs) != len(h):
        raise ValueError("scores must have one value per box")
    cost, feasible = pairing_cost(p, h, config)
    owner = assign_heads(cost, feasible)
    head_of = np.full(len(p), -1, np.int64)
    paired = owner >= 0
    head_of[owner[paired]] = np.flatnonzero(paired)
    lone = np.flatnonzero(~paired) if config.synthesize_bodies else np.zeros(0, np.int64)
    head_index = np.concatenate([head_of, lone])
    has = head_index >= 0
    head_xyxy = np.full((len(head_index), 4), np.nan)
    head_xyxy[has] = h[head_index[has]]
    head_score = np.full(len(head_index), np.nan)
    head_score[has] = hs[head_index[has]]
    return PairedPersons(
        xyxy=np.concatenate([p, synthetic_person_boxes(h[lone], config)]),
        score=np.concatenate([ps, hs[lone]]),
        head_xyxy=head_xyxy, head_score=head_score,
        synthetic=np.concatenate([np.zeros(len(p), bool), np.ones(len(lone), bool)]),
        person_index=np.concatenate([np.arange(len(p)), np.full(len(lone), -1)]).astype(
            np.int64),
        head_index=head_index,
    )
