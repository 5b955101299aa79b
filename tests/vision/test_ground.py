"""Ground positions: head-width depth, foot points, covariances."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.geometry.anchor import AnchorPose
from optincam.geometry.camera import CameraModel
from optincam.io.calibration import Calibration
from optincam.io.tables import Tracklets
from optincam.vision.ground import (
    GroundConfig,
    foot_ground_positions,
    ground_positions,
    head_ground_positions,
)

HEAD_W = 0.16


def look_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    f = (target - centre) / np.linalg.norm(target - centre)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return R, -R @ centre


def camera(dist: tuple[float, ...] = (0, 0, 0, 0, 0)) -> CameraModel:
    R, t = look_at(np.array([0.0, -6.0, 3.0]), np.array([0.0, 4.0, 0.8]))
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    return CameraModel(K=K, dist=np.array(dist), R=R, t=t, image_size=(1280, 720))


def people(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-3, 3, n), rng.uniform(0, 8, n)])


def head_boxes(cam: CameraModel, xy: np.ndarray, z: float = 1.65) -> np.ndarray:
    """Head boxes whose centre is the projected head centre and whose width is
    ``fx * w_r / depth`` (the model the head method inverts)."""
    p = np.column_stack([xy, np.full(len(xy), z)])
    uv, depth = cam.project(p)
    w = cam.fx * HEAD_W / depth
    return np.column_stack([uv[:, 0] - w / 2, uv[:, 1] - 0.6 * w,
                            uv[:, 0] + w / 2, uv[:, 1] + 0.6 * w])


def person_boxes(cam: CameraModel, xy: np.ndarray, height_px: float = 150.0) -> np.ndarray:
    uv, _ = cam.project(np.column_stack([xy, np.zeros(len(xy))]))
    return np.column_stack([uv[:, 0] - 25, uv[:, 1] - height_px, uv[:, 0] + 25, uv[:, 1]])


def tracklets(xyxy: np.ndarray, heads: np.ndarray | None = None) -> Tracklets:
    n = len(xyxy)
    return Tracklets(frame=np.zeros(n, int), t_s=np.zeros(n), track_id=np.arange(n),
                     xyxy=xyxy, score=np.ones(n), xy_world_m=np.full((n, 2), np.nan),
                     head_xyxy=heads)


def test_head_width_depth_recovers_synthetic_heads() -> None:
    cam = camera()
    xy = people(50)
    tl = ground_positions(tracklets(person_boxes(cam, xy), head_boxes(cam, xy)), cam,
                          tag_height_m=1.0, head_width_m=HEAD_W,
                          config=GroundConfig(per_track_head_width=False))
    assert (tl.ground_method == "head").all()
    np.testing.assert_allclose(tl.xy_world_m, xy, atol=1e-6)
    # A 10 % wider real head than assumed puts people 10 % deeper along the ray.
    p, _ = head_ground_positions(cam, head_boxes(cam, xy[:1]), HEAD_W * 1.1)
    c = cam.centre_world_m
    true = np.array([*xy[0], 1.65])
    np.testing.assert_allclose(np.linalg.norm(p[0] - c), 1.1 * np.linalg.norm(true - c),
                               rtol=1e-9)


def test_foot_point_ray_hits_the_ground_point() -> None:
    exact = GroundConfig(foot_to_centre_m=0.0)
    for dist in [(0, 0, 0, 0, 0), (-0.2, 0.05, 0.001, -0.001, 0.0)]:
        cam = camera(dist)
        xy = people(40, seed=1)
        tl = ground_positions(tracklets(person_boxes(cam, xy)), cam, config=exact)
        assert (tl.ground_method == "foot").all()
        np.testing.assert_allclose(tl.xy_world_m, xy, atol=1e-5)
        xy2, _ = foot_ground_positions(cam, person_boxes(cam, xy), exact)
        np.testing.assert_allclose(xy2, xy, atol=1e-5)


def test_foot_point_moves_to_the_body_axis_away_from_the_camera() -> None:
    # the box bottom is the footprint's nearest point: the axis is foot_to_centre_m behind
    cam = camera()
    xy = people(40, seed=2)
    got, _ = foot_ground_positions(cam, person_boxes(cam, xy), GroundConfig())
    step = got - xy
    away = xy - cam.centre_world_m[:2]
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    np.testing.assert_allclose(np.linalg.norm(step, axis=1), GroundConfig().foot_to_centre_m,
                               atol=1e-5)
    np.testing.assert_allclose(np.sum(step * away, 1), GroundConfig().foot_to_centre_m,
                               atol=1e-5)


def test_clipped_feet_and_synthetic_boxes_give_no_foot_point() -> None:
    cam = camera()
    boxes = np.array([[600.0, 500.0, 660.0, 720.0],   # bottom on the image border
                      [600.0, 300.0, 660.0, 500.0]])
    tl = ground_positions(tracklets(boxes), cam)
    assert tl.ground_method.tolist() == ["none", "foot"]
    assert np.isnan(tl.xy_world_m[0]).all() and np.isnan(tl.ground_cov_m2[0]).all()
    t2 = tracklets(boxes)
    t2 = Tracklets(t2.frame, t2.t_s, t2.track_id, t2.xyxy, t2.score, t2.xy_world_m,
                   extra={"synthetic": np.array([0.0, 1.0])})
    assert ground_positions(t2, cam).ground_method.tolist() == ["none", "none"]
    # Above the horizon the ray never meets the ground.
    sky = ground_positions(tracklets(np.array([[600.0, -300.0, 660.0, -100.0]])), cam)
    assert sky.ground_method.tolist() == ["none"]


def test_method_preference_and_implausible_heads() -> None:
    cam = camera()
    xy = people(3, seed=2)
    heads = head_boxes(cam, xy)
    heads[2] = [600, 300, 900, 500]  # huge head box: depth ~0.5 m, head near the camera
    t = tracklets(person_boxes(cam, xy), heads)
    tl = ground_positions(t, cam, tag_height_m=1.0, head_width_m=HEAD_W)
    assert tl.ground_method.tolist() == ["head", "head", "foot"]
    tf = ground_positions(t, cam, head_width_m=HEAD_W, config=GroundConfig(prefer="foot"))
    assert (tf.ground_method == "foot").all()
    with pytest.raises(ValueError):
        GroundConfig(prefer="feet")


def _major_axis(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w, v = np.linalg.eigh(cov)
    return v[..., :, -1], w[..., -1] / w[..., 0]


def test_covariance_is_long_along_the_viewing_direction() -> None:
    cam = camera()
    xy = people(30, seed=4)
    tl = ground_positions(tracklets(person_boxes(cam, xy), head_boxes(cam, xy)), cam,
                          head_width_m=HEAD_W)
    tf = ground_positions(tracklets(person_boxes(cam, xy)), cam)
    view = xy - cam.centre_world_m[:2]
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    for t in (tl, tf):
        axis, ratio = _major_axis(t.ground_cov_m2)
        assert (np.abs(np.sum(axis * view, axis=1)) > 0.97).all()
        assert (ratio > 4).all()
        np.testing.assert_allclose(t.ground_cov_m2, np.swapaxes(t.ground_cov_m2, 1, 2))
    # Farther people are less certain.
    far = np.linalg.norm(xy - cam.centre_world_m[:2], axis=1)
    tr = np.trace(tl.ground_cov_m2, axis1=1, axis2=2)
    assert np.corrcoef(far, tr)[0, 1] > 0.8


def test_head_covariance_matches_monte_carlo() -> None:
    cam = camera()
    cfg = GroundConfig(head_width_rel_sigma=0.1, head_pixel_sigma_px=1.0, floor_sigma_m=0.0)
    xy = np.array([[1.0, 5.0]])
    box = head_boxes(cam, xy)[0]
    _, cov = head_ground_positions(cam, box[None], HEAD_W, cfg)
    rng = np.random.default_rng(5)
    n = 20000
    # People's real head widths vary by 10 %; the detector's box width and centre carry
    # 1 px noise; the method assumes HEAD_W for everyone.
    w_true = HEAD_W * (1 + 0.1 * rng.standard_normal(n))
    _, depth = cam.project(np.array([[*xy[0], 1.65]]))
    wp = cam.fx * w_true / depth[0] + rng.standard_normal(n)
    cx = (box[0] + box[2]) / 2 + rng.standard_normal(n)
    cy = (box[1] + box[3]) / 2 + rng.standard_normal(n)
    pts = cam.pixel_at_depth(np.column_stack([cx, cy]), cam.fx * HEAD_W / wp)[:, :2]
    emp = np.cov(pts.T)
    np.testing.assert_allclose(cov[0], emp, rtol=0.15, atol=2e-4)


def test_accepts_a_calibration() -> None:
    cam = camera()
    calib = Calibration(camera=cam, anchor=AnchorPose(np.zeros(3), np.eye(3)),
                        tag_height_m=1.0, head_width_m=HEAD_W)
    xy = people(5, seed=6)
    tl = ground_positions(tracklets(person_boxes(cam, xy), head_boxes(cam, xy)), calib,
                          config=GroundConfig(per_track_head_width=False))
    np.testing.assert_allclose(tl.xy_world_m, xy, atol=1e-6)
    empty = ground_positions(tracklets(np.zeros((0, 4))), cam)
    assert len(empty) == 0


def test_each_track_gets_its_own_head_width_from_its_feet() -> None:
    # one person walking, head 20 % wider than the calibrated width; boxes whose bottom is
    # the footprint's near edge: their head rows end at their true positions, offline,
    # and online (lag 0) only from the frames seen so far
    from optincam.vision.ground import track_head_widths

    cam = camera()
    n = 60
    xy = np.column_stack([np.linspace(-2, 2, n), np.linspace(3, 6, n)])
    c = cam.centre_world_m[:2]
    away = (xy - c) / np.linalg.norm(xy - c, axis=1, keepdims=True)
    near = xy - GroundConfig().foot_to_centre_m * away
    feet = person_boxes(cam, near)
    p = np.column_stack([xy, np.full(n, 1.65)])
    uv, depth = cam.project(p)
    w = cam.fx * HEAD_W * 1.2 / depth
    heads = np.column_stack([uv[:, 0] - w / 2, uv[:, 1] - 0.6 * w, uv[:, 0] + w / 2,
                             uv[:, 1] + 0.6 * w])
    tl = Tracklets(frame=np.arange(n), t_s=0.1 * np.arange(n), track_id=np.zeros(n, int),
                   xyxy=feet, score=np.ones(n), xy_world_m=np.full((n, 2), np.nan),
                   head_xyxy=heads)
    plain = ground_positions(tl, cam, head_width_m=HEAD_W,
                             config=GroundConfig(per_track_head_width=False))
    own = ground_positions(tl, cam, head_width_m=HEAD_W)
    err_plain = np.linalg.norm(plain.xy_world_m - xy, axis=1)
    err_own = np.linalg.norm(own.xy_world_m - xy, axis=1)
    assert np.median(err_plain) > 0.5
    assert np.median(err_own) < 0.1 * np.median(err_plain)
    # causal: a row's width uses no later frame
    unit, _ = head_ground_positions(cam, heads, 1.0)
    fd = np.linalg.norm(near + GroundConfig().foot_to_centre_m * away - c, axis=1)
    ud = np.linalg.norm(unit[:, :2] - c, axis=1)
    online = GroundConfig(smooth_lag_s=0.0)
    full, _ = track_head_widths(np.zeros(n, int), tl.t_s, fd, ud, HEAD_W, online)
    cut, _ = track_head_widths(np.zeros(20, int), tl.t_s[:20], fd[:20], ud[:20], HEAD_W,
                               online)
    np.testing.assert_allclose(full[:20], cut, rtol=0, atol=0)
    assert full[0] < full[-1] <= HEAD_W * 1.2 + 1e-9
