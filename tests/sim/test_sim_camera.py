"""Camera side of the scene simulator: true boxes, occlusion, detections, video."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from optincam.sim import SceneConfig, render_video, simulate


@pytest.fixture(scope="module")
def scene():
    return simulate(SceneConfig(n_people=14, n_tags=2, duration_s=20.0),
                    np.random.default_rng(31))


def _iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 4) x (M, 4) -> (N, M) IoU."""
    x1 = np.maximum(a[:, None, 0], b[None, :, 0])
    y1 = np.maximum(a[:, None, 1], b[None, :, 1])
    x2 = np.minimum(a[:, None, 2], b[None, :, 2])
    y2 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = lambda r: (r[:, 2] - r[:, 0]) * (r[:, 3] - r[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None, :] - inter)


def test_gt_boxes_contain_foot_point(scene):
    gt, cam = scene.gt, scene.camera
    w, h = cam.image_size
    xyz = np.column_stack([gt.xy_world_m, np.zeros(len(gt))])
    uv, depth = cam.project(xyz)
    inside_img = (uv[:, 0] >= 0) & (uv[:, 0] <= w) & (uv[:, 1] >= 0) & (uv[:, 1] <= h)
    assert inside_img.sum() > 100
    b = gt.xyxy[inside_img]
    p = uv[inside_img]
    tol = 1.0
    assert ((p[:, 0] >= b[:, 0] - tol) & (p[:, 0] <= b[:, 2] + tol) &
            (p[:, 1] >= b[:, 1] - tol) & (p[:, 1] <= b[:, 3] + tol)).all()
    # The foot point lies in the bottom part of the box.
    assert np.median((p[:, 1] - b[:, 1]) / (b[:, 3] - b[:, 1])) > 0.9
    # Boxes are clipped to the image, rows only for visible people.
    assert (gt.xyxy[:, [0, 2]] >= 0).all() and (gt.xyxy[:, [0, 2]] <= w).all()
    assert (gt.xyxy[:, [1, 3]] >= 0).all() and (gt.xyxy[:, [1, 3]] <= h).all()
    assert ((gt.visible > 0) & (gt.visible <= 1)).all()
    assert set(gt.tag_id.tolist()) == {"", "tag0", "tag1"}


def test_gt_one_row_per_visible_person_per_frame(scene):
    gt = scene.gt
    keys = gt.frame * 1000 + np.array([int(p[1:]) for p in gt.person_id])
    assert len(np.unique(keys)) == len(keys)
    carriers = {t: p for p, t in zip(scene.people.person_id, scene.people.tag_id,
                                     strict=True) if t}
    for tag, pid in carriers.items():
        assert (gt.tag_id[gt.person_id == pid] == tag).all()
    # World positions are the people's.
    t = gt.frame
    pidx = np.array([int(p[1:]) for p in gt.person_id])
    assert np.allclose(gt.xy_world_m, scene.people.xy_world_m[t, pidx])


def test_occlusion_drops_visibility_and_detections(scene):
    gt, det = scene.gt, scene.detections
    assert (gt.visible < 0.5).mean() > 0.05  # a crowd occludes
    found = np.zeros(len(gt), bool)
    persons = det.select(det.class_name == "person")
    for f in np.unique(gt.frame):
        g = np.flatnonzero(gt.frame == f)
        d = persons.xyxy[persons.frame == f]
        if len(d):
            found[g] = _iou(gt.xyxy[g], d).max(1) > 0.5
    high = gt.visible > 0.8
    low = gt.visible < 0.25
    assert found[high].mean() > 0.88
    assert found[low].mean() < 0.4
    # Scores in a realistic range, some false positives.
    assert (det.score >= 0.3).all() and (det.score <= 0.99).all()
    assert np.median(det.score[det.class_name == "person"]) > 0.8
    unmatched = 0
    for f in range(len(scene.frames)):
        d = persons.xyxy[persons.frame == f]
        g = gt.xyxy[gt.frame == f]
        if len(d) and len(g):
            unmatched += int((_iou(d, g).max(1) < 0.1).sum())
    assert unmatched > 0


def test_head_width_gives_depth(scene):
    gt, cal = scene.gt, scene.calibration
    hw_px = gt.extra["head_x2"] - gt.extra["head_x1"]
    ok = np.isfinite(hw_px)
    assert ok.mean() > 0.5
    depth = cal.camera.fx * cal.head_width_m / hw_px[ok]
    rel = depth / gt.extra["head_depth_m"][ok] - 1.0
    assert abs(np.median(rel)) < 0.05
    assert np.median(np.abs(rel)) < 0.10
    assert cal.head_width_m == pytest.approx(scene.people.head_width_m.mean())


def test_head_detections_near_true_heads(scene):
    gt, det = scene.gt, scene.detections
    heads = det.select(det.class_name == "head")
    assert len(heads) > 0.5 * np.isfinite(gt.extra["head_x1"]).sum()
    f = int(np.median(heads.frame))
    h = heads.xyxy[heads.frame == f]
    rows = (gt.frame == f) & np.isfinite(gt.extra["head_x1"])
    true = np.column_stack([gt.extra[k][rows] for k in ("head_x1", "head_y1", "head_x2",
                                                        "head_y2")])
    assert np.median(_iou(h, true).max(1)) > 0.6


def test_render_video(tmp_path):
    s = simulate(SceneConfig(n_people=5, n_tags=1, duration_s=2.0),
                 np.random.default_rng(2))
    path = render_video(s, tmp_path / "video.mp4")
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    cap.release()
    assert len(frames) == len(s.frames) == 20
    assert frames[0].shape == (540, 960, 3)
    # People are drawn: frames differ from each other where people walk.
    assert np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean() > 0.5
