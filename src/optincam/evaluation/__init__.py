"""Metrics against ground truth: identification, leaks, tag tracks, ground positions."""

from optincam.evaluation.metrics import (
    EvaluationConfig,
    evaluate_ground_positions,
    evaluate_identities,
    evaluate_run,
    evaluate_tag_tracks,
    match_boxes_per_frame,
)

__all__ = [
    "EvaluationConfig",
    "evaluate_ground_positions",
    "evaluate_identities",
    "evaluate_run",
    "evaluate_tag_tracks",
    "match_boxes_per_frame",
]
