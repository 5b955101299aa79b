"""CLEAR-MOT / IDF1 / detection metrics (optincam.evaluation.mot)."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.evaluation.mot import (
    BoxSequence,
    box_iou,
    clear_mot,
    detection_scores,
    identity_scores,
    match_boxes_per_frame,
)


def _box(x: float, y: float = 0.0) -> list[float]:
    return [x, y, x + 10, y + 20]


def test_perfect_tracking() -> None:
    gt = BoxSequence([0, 0, 1, 1], [1, 2, 1, 2], [_box(0), _box(50), _box(2), _box(52)])
    pred = BoxSequence([0, 0, 1, 1], [7, 8, 7, 8], [_box(0), _box(50), _box(2), _box(52)])
    cm = clear_mot(gt, pred)
    assert cm["mota"] == 1.0 and cm["idsw"] == 0 and cm["motp"] == pytest.approx(1.0)
    assert identity_scores(gt, pred)["idf1"] == 1.0
    assert detection_scores(gt, pred)["f1"] == 1.0


def test_identity_switch_fp_fn() -> None:
    gt = BoxSequence([0, 1, 2, 3], [1, 1, 1, 1], [_box(0)] * 4)
    pred = BoxSequence([0, 1, 2, 3], [5, 5, 6, 6], [_box(0)] * 4)
    cm = clear_mot(gt, pred)
    assert cm["idsw"] == 1 and cm["mota"] == pytest.approx(0.75)
    ids = identity_scores(gt, pred)
    assert ids["idtp"] == 2 and ids["idf1"] == pytest.approx(0.5)
    # A miss, a false positive far away, and a box below the IoU threshold.
    pred2 = BoxSequence([0, 1, 1, 3], [5, 5, 9, 5], [_box(0), _box(0), _box(200), _box(6)])
    cm2 = clear_mot(gt, pred2)
    assert (cm2["tp"], cm2["fn"], cm2["fp"], cm2["idsw"]) == (2, 2, 2, 0)
    assert cm2["mota"] == pytest.approx(0.0)
    ds = detection_scores(gt, pred2)
    assert (ds["tp"], ds["fp"], ds["fn"]) == (2, 2, 2)


def test_previous_match_is_kept() -> None:
    # Two tracks overlap the gt; the one matched before keeps it although the other fits
    # slightly better now: no identity switch.
    gt = BoxSequence([0, 1], [1, 1], [_box(0), _box(0)])
    pred = BoxSequence([0, 0, 1, 1], [5, 6, 5, 6], [_box(0), _box(30), _box(3), _box(1)])
    assert clear_mot(gt, pred)["idsw"] == 0


def test_ignore_regions_drop_false_positives() -> None:
    gt = BoxSequence([0], [1], [_box(0)])
    ign = BoxSequence([0], [99], [_box(100)])
    pred = BoxSequence([0, 0], [5, 6], [_box(0), _box(101)])
    assert clear_mot(gt, pred)["fp"] == 1
    assert clear_mot(gt, pred, ignore=ign)["fp"] == 0
    assert detection_scores(gt, pred, ignore=ign)["precision"] == 1.0
    assert identity_scores(gt, pred, ignore=ign)["idf1"] == 1.0


def _random_sequence(seed: int) -> tuple[BoxSequence, BoxSequence]:
    rng = np.random.default_rng(seed)
    n_obj, n_f = 6, 40
    rows_g, rows_p = [], []
    start = rng.uniform(0, 300, (n_obj, 2))
    vel = rng.normal(0, 3, (n_obj, 2))
    track_of = np.arange(n_obj) + 100
    for f in range(n_f):
        if rng.random() < 0.1:  # an identity swap between two tracks
            a, b = rng.choice(n_obj, 2, replace=False)
            track_of[[a, b]] = track_of[[b, a]]
        for o in range(n_obj):
            if rng.random() < 0.15:
                continue
            p = start[o] + f * vel[o]
            rows_g.append((f, o, p[0], p[1]))
            if rng.random() < 0.85:
                q = p + rng.normal(0, 4, 2)
                rows_p.append((f, track_of[o], q[0], q[1]))
        for _ in range(rng.poisson(0.5)):
            q = rng.uniform(0, 300, 2)
            rows_p.append((f, int(rng.integers(200, 210)), q[0], q[1]))
    g, p = np.array(rows_g), np.array(rows_p)

    def seq(a: np.ndarray) -> BoxSequence:
        return BoxSequence(a[:, 0], a[:, 1], np.column_stack([a[:, 2], a[:, 3],
                                                              a[:, 2] + 30, a[:, 3] + 60]))

    return seq(g), seq(p)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_agrees_with_trackers_eval(seed: int) -> None:
    ev = pytest.importorskip("trackers.eval")
    gt, pred = _random_sequence(seed)
    frames = sorted(set(gt.frame.tolist()) | set(pred.frame.tolist()))
    g_ids, p_ids, sims = [], [], []
    for f in frames:
        gi, pi = gt.frame == f, pred.frame == f
        g_ids.append(gt.obj_id[gi])
        p_ids.append(pred.obj_id[pi])
        sims.append(box_iou(gt.xyxy[gi], pred.xyxy[pi]))
    ref = ev.compute_clear_metrics(g_ids, p_ids, sims, 0.5)
    ours = clear_mot(gt, pred, 0.5)
    assert (ours["tp"], ours["fp"], ours["fn"], ours["idsw"]) == (
        ref["CLR_TP"], ref["CLR_FP"], ref["CLR_FN"], ref["IDSW"])
    assert ours["mota"] == pytest.approx(ref["MOTA"])
    assert ours["motp"] == pytest.approx(ref["MOTP"])
    ref_id = ev.compute_identity_metrics(g_ids, p_ids, sims, 0.5)
    assert identity_scores(gt, pred, 0.5)["idf1"] == pytest.approx(ref_id["IDF1"])


def test_match_boxes_per_frame() -> None:
    gt = BoxSequence([0, 0, 1], [1, 2, 1], [_box(0), _box(50), _box(0)])
    pred = BoxSequence([0, 0, 1], [5, 6, 5], [_box(51), _box(1), _box(300)])
    g, p = match_boxes_per_frame(gt, pred)
    assert sorted(zip(g.tolist(), p.tolist(), strict=True)) == [(0, 1), (1, 0)]
