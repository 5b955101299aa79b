"""Evaluation metrics on hand-made cases whose answers are known."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.evaluation.metrics import (
    EvaluationConfig,
    evaluate_ground_positions,
    evaluate_identities,
    evaluate_tag_tracks,
    iou_matrix,
    match_boxes_per_frame,
)
from optincam.io.tables import GroundTruth, Identities, TagTracks, Tracklets

A = [0.0, 0.0, 10.0, 30.0]   # carrier of tag0
B = [50.0, 0.0, 60.0, 30.0]  # non-consenting person
C = [5.0, 0.0, 15.0, 30.0]   # non-consenting person overlapping A half-way


def gt_two_frames() -> GroundTruth:
    return GroundTruth(frame=[0, 0, 1, 1], person_id=["a", "b", "a", "b"],
                       xyxy=[A, B, A, B], tag_id=["tag0", "", "tag0", ""],
                       xy_world_m=np.zeros((4, 2)))


def ids(frames, boxes, tags) -> Identities:
    n = len(frames)
    return Identities(frame=frames, t_s=np.asarray(frames) * 0.1, track_id=np.arange(n),
                      xyxy=boxes, tag_id=tags, confidence=np.ones(n))


def test_iou_and_matching():
    iou = iou_matrix(np.array([A, B]), np.array([A, C]))
    np.testing.assert_allclose(iou, [[1.0, 1 / 3], [0.0, 0.0]])
    m = match_boxes_per_frame(np.array([0, 0, 1]), np.array([A, B, A]),
                              np.array([0, 1]), np.array([B, C]), 0.3)
    assert m.tolist() == [-1, 0, 1]


def test_perfect_run():
    r = evaluate_identities(ids([0, 0, 1, 1], [A, B, A, B], ["tag0", "", "tag0", ""]),
                            gt_two_frames())
    assert r["recall"] == 1.0 and r["misidentification_rate"] == 0.0 and r["leak_rate"] == 0.0


def test_swapped_identity_is_a_misidentification_and_a_leak():
    r = evaluate_identities(ids([0, 0, 1, 1], [A, B, A, B], ["tag0", "", "", "tag0"]),
                            gt_two_frames())
    assert r["recall"] == 0.5
    assert r["misidentification_rate"] == 0.5
    assert r["leak_rate"] == 0.5
    assert r["counts"]["leaked_people"] == ["b"]


def test_everything_masked_has_zero_recall_and_no_leak():
    r = evaluate_identities(ids([0, 0, 1, 1], [A, B, A, B], [""] * 4), gt_two_frames())
    assert r["recall"] == 0.0 and r["leak_rate"] == 0.0 and r["misidentification_rate"] == 0.0


def test_recall_ceiling_counts_the_carriers_boxes_any_row_covers():
    # the carrier (A) is tracked in frame 0 only (masked there); in frame 1 only the
    # bystander has a row: no decision could have shown the carrier in frame 1
    r = evaluate_identities(ids([0, 0, 1], [A, B, B], ["", "", ""]), gt_two_frames())
    assert r["recall"] == 0.0
    assert r["recall_ceiling"] == 0.5
    assert r["counts"]["opt_in_person_frames_tracked"] == 1
    # a row far from the carrier (IoU below the threshold) does not cover it
    far = [3.0, 20.0, 13.0, 50.0]
    r = evaluate_identities(ids([0, 1], [far, A], ["tag0", "tag0"]), gt_two_frames())
    assert r["recall"] == 0.5 and r["recall_ceiling"] == 0.5


def test_carrier_frames_by_outcome_say_where_each_carrier_box_went():
    gt = GroundTruth(frame=[0, 1, 2, 3, 0], person_id=["a", "a", "a", "a", "b"],
                     xyxy=[A, A, A, A, B], tag_id=["tag0"] * 4 + [""],
                     xy_world_m=np.zeros((5, 2)))
    # frame 0 shown right, frame 1 masked as a rival, frame 2 shown as another tag,
    # frame 3 no row on the carrier (only the bystander's, elsewhere)
    run = Identities(frame=[0, 1, 2, 3], t_s=[0.0, 0.1, 0.2, 0.3], track_id=[1, 1, 1, 2],
                     xyxy=[A, A, A, B], tag_id=["tag0", "", "tag1", ""],
                     confidence=[1.0, 0.0, 1.0, 0.0],
                     extra={"mask_reason": np.array(["", "tracklet_rival", "", "unassigned"],
                                                    dtype=object)})
    r = evaluate_identities(run, gt)
    assert r["carrier_frames_by_outcome"] == {"correct": 1, "masked:tracklet_rival": 1,
                                              "other_tag": 1, "untracked": 1}
    assert sum(r["carrier_frames_by_outcome"].values()) == r["counts"]["opt_in_person_frames"]
    # identities without reasons: masked rows are just "masked"
    bare = Identities(frame=[0], t_s=[0.0], track_id=[1], xyxy=[A], tag_id=[""],
                      confidence=[0.0])
    r = evaluate_identities(bare, gt)
    assert r["carrier_frames_by_outcome"] == {"masked": 1, "untracked": 3}


def test_revealed_box_on_nobody_counts_as_misidentification():
    r = evaluate_identities(ids([0, 0], [A, [200.0, 200, 210, 230]], ["tag0", "tag0"]),
                            gt_two_frames().select(np.array([0, 1])))
    assert r["misidentification_rate"] == 0.5
    assert r["counts"]["misidentified_no_person"] == 1
    assert r["counts"]["misidentified_no_person_on_carrier"] == 0


def test_a_loose_box_on_the_carrier_is_counted_apart():
    """A revealed box that overlaps its carrier's box below the matching IoU (0.5) but at
    least ``loose_iou`` is still a misidentification, counted as on the carrier."""
    gt = gt_two_frames().select(np.array([0, 1]))
    x1, y1, x2, y2 = gt.xyxy[0]
    w = x2 - x1
    loose = [x1 + 0.45 * w, y1, x2 + 0.45 * w, y2]  # IoU about 0.38 with the carrier's
    r = evaluate_identities(ids([0], [loose], [gt.tag_id[0]]), gt)
    assert r["counts"]["misidentified_no_person"] == 1
    assert r["counts"]["misidentified_no_person_on_carrier"] == 1
    strict = evaluate_identities(ids([0], [loose], [gt.tag_id[0]]), gt,
                                 EvaluationConfig(loose_iou=0.45))
    assert strict["counts"]["misidentified_no_person_on_carrier"] == 0


def test_leak_by_coverage_of_a_neighbour():
    gt = GroundTruth(frame=[0, 0], person_id=["a", "c"], xyxy=[A, C], tag_id=["tag0", ""],
                     xy_world_m=np.zeros((2, 2)))
    # The revealed carrier box covers half of C: below 0.5 coverage after no dilation -> no
    # leak at coverage 0.6, a leak at 0.4.
    from optincam.evaluation.metrics import EvaluationConfig

    run = ids([0, 0], [A, C], ["tag0", ""])
    strict = evaluate_identities(run, gt, EvaluationConfig(leak_coverage=0.4, dilate_frac=0,
                                                           dilate_px=0))
    loose = evaluate_identities(run, gt, EvaluationConfig(leak_coverage=0.6, dilate_frac=0,
                                                          dilate_px=0))
    assert strict["leak_rate"] == 1.0 and loose["leak_rate"] == 0.0
    assert strict["leak_mean_coverage"] == pytest.approx(0.5, abs=0.05)


def test_tag_track_error_interpolates():
    t = np.array([0.0, 1.0, 2.0])
    tt = TagTracks(t_s=t, tag_id=["x"] * 3, xyz_world_m=np.column_stack([t, 0 * t, 0 * t]),
                   cov_xy_m2=np.tile(np.eye(2), (3, 1, 1)), nlos=[0, 0, 0])
    truth_t = np.array([0.5, 1.5, 5.0])  # the last is outside the track's span
    r = evaluate_tag_tracks(tt, truth_t, np.array(["x"] * 3),
                            np.column_stack([truth_t, np.full(3, 0.3), np.zeros(3)]))
    assert r["per_tag"]["x"]["n"] == 2
    assert r["rmse_m"] == pytest.approx(0.3)


def test_ground_position_error():
    tr = Tracklets(frame=[0, 0], t_s=[0, 0], track_id=[1, 2], xyxy=[A, B], score=[1, 1],
                   xy_world_m=[[1.0, 1.0], [np.nan, np.nan]])
    gt = GroundTruth(frame=[0, 0], person_id=["a", "b"], xyxy=[A, B], tag_id=["", ""],
                     xy_world_m=[[1.0, 1.2], [5.0, 5.0]])
    r = evaluate_ground_positions(tr, gt)
    assert r["n"] == 1 and r["median_m"] == pytest.approx(0.2)


def test_leak_counts_only_visible_and_revealed_pixels():
    from optincam.evaluation.metrics import EvaluationConfig

    carrier = [0.0, 0.0, 40.0, 60.0]
    front = [20.0, 20.0, 60.0, 90.0]   # non-consenting, nearer (bottom lower)
    behind = [5.0, 0.0, 35.0, 50.0]    # non-consenting, farther, almost all behind the carrier
    gt = GroundTruth(frame=[0, 0, 0], person_id=["a", "f", "b"],
                     xyxy=[carrier, front, behind], tag_id=["tag0", "", ""],
                     xy_world_m=np.zeros((3, 2)))
    run = ids([0, 0], [carrier, front], ["tag0", ""])
    cfg = EvaluationConfig(leak_coverage=0.2, dilate_frac=0, dilate_px=0)
    r = evaluate_identities(run, gt, cfg)
    # the person in front is cut out of the carrier's box; the one behind is hidden by it
    # but that part is the carrier's pixels, and the rest of their box is not revealed
    assert r["leak_rate"] == 0.0
    unsafe = evaluate_identities(run, gt, EvaluationConfig(leak_coverage=0.2, dilate_frac=0,
                                                           dilate_px=0, hide_occluders=False))
    assert unsafe["counts"]["leaked_people"] == ["f"]


def test_head_boxes_match_a_synthetic_full_body_box_to_its_person():
    # Person a is mostly hidden: its ground-truth box is the visible head and shoulders,
    # the run's box (made from the head) covers the whole body: person IoU 1/3.
    gt = GroundTruth(frame=[0, 0], person_id=["a", "b"],
                     xyxy=[[0.0, 0.0, 10.0, 10.0], B], tag_id=["tag0", ""],
                     xy_world_m=np.zeros((2, 2)),
                     extra={"head_x1": np.array([3.0, 53.0]), "head_y1": np.array([0.0, 0.0]),
                            "head_x2": np.array([7.0, 57.0]), "head_y2": np.array([4.0, 4.0]),
                            "head_visible": np.array([1.0, 1.0])})
    run = ids([0, 0], [[0.0, 0.0, 10.0, 30.0], B], ["tag0", ""])
    heads = np.array([[3.2, 0.1, 7.1, 4.0], [53.0, 0.0, 57.0, 4.0]])
    trk = Tracklets(frame=[0, 0], t_s=[0.0, 0.0], track_id=[0, 1], xyxy=run.xyxy,
                    score=np.ones(2), xy_world_m=np.zeros((2, 2)), head_xyxy=heads)
    without = evaluate_identities(run, gt)
    assert without["recall"] == 0.0
    assert without["counts"]["misidentified_no_person"] == 1
    with_heads = evaluate_identities(run, gt, tracklets=trk)
    assert with_heads["recall"] == 1.0 and with_heads["misidentification_rate"] == 0.0
    # A head that is hidden in the ground truth does not match.
    gt.extra["head_visible"][:] = 0.2
    assert evaluate_identities(run, gt, tracklets=trk)["recall"] == 0.0


def test_head_matching_does_not_pair_a_box_with_someone_elses_head():
    gt = GroundTruth(frame=[0, 0], person_id=["a", "b"], xyxy=[A, B], tag_id=["tag0", ""],
                     xy_world_m=np.zeros((2, 2)),
                     extra={"head_x1": np.array([2.0, 52.0]), "head_y1": np.array([0.0, 0.0]),
                            "head_x2": np.array([8.0, 58.0]), "head_y2": np.array([5.0, 5.0])})
    # The revealed row's box is far from a, and its head is b's head: it is b.
    run = ids([0], [[40.0, 0.0, 62.0, 30.0]], ["tag0"])
    trk = Tracklets(frame=[0], t_s=[0.0], track_id=[0], xyxy=run.xyxy, score=np.ones(1),
                    xy_world_m=np.zeros((1, 2)), head_xyxy=np.array([[52.0, 0.0, 58.0, 5.0]]))
    r = evaluate_identities(run, gt, tracklets=trk)
    assert r["recall"] == 0.0
    assert r["counts"]["misidentified_other_person"] == 1
