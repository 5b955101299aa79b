"""Tag <-> tracklet matching (paper Sec. III-C): costs, the assignment program, privacy rules.

Entry points: :func:`match` (offline, whole recording), :class:`OnlineMatcher` and
:func:`match_online` (causal, sliding window), :func:`compute_costs`,
:func:`solve_assignment`.
"""

from optincam.matching.assignment import (
    Assignment,
    interval_schedule,
    lagrangian_bound,
    maximal_cliques,
    solve_assignment,
)
from optincam.matching.costs import PairCosts, compute_costs
from optincam.matching.matcher import MatchingConfig, OnlineMatcher, match, match_online

__all__ = [
    "Assignment",
    "MatchingConfig",
    "OnlineMatcher",
    "PairCosts",
    "compute_costs",
    "interval_schedule",
    "lagrangian_bound",
    "match",
    "match_online",
    "maximal_cliques",
    "solve_assignment",
]
