"""Camera and anchor models: conventions of the spec and round trips."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from optincam.geometry import (
    AnchorPose,
    CameraModel,
    angle_residual,
    circular_mean,
    wrap_angle,
)
from optincam.geometry.anchor import local_to_polar, polar_to_local


def look_at_camera(centre, target, size=(960, 540), dist=(-0.08, 0.02, 0.001, -0.001, 0.0)):
    """A camera at ``centre`` looking at ``target`` (z up in the world, y down in the image)."""
    c, t = np.asarray(centre, float), np.asarray(target, float)
    zc = (t - c) / np.linalg.norm(t - c)
    xc = np.cross(zc, [0, 0, 1.0])
    xc /= np.linalg.norm(xc)
    yc = np.cross(zc, xc)
    R = np.stack([xc, yc, zc])
    K = np.array([[760.0, 0, size[0] / 2], [0, 760, size[1] / 2], [0, 0, 1]])
    return CameraModel(K=K, dist=np.array(dist), R=R, t=-R @ c, image_size=size)


@pytest.fixture
def cam():
    return look_at_camera([0, -1, 2.5], [0, 5, 0])


def test_angles_wrap_residual_mean():
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi + 0.1]),
                               [-np.pi, -np.pi, -np.pi + 0.1])
    assert angle_residual(np.deg2rad(179), np.deg2rad(-179)) == pytest.approx(np.deg2rad(-2))
    m = circular_mean(np.deg2rad([170, -170]))
    assert abs(abs(m) - np.pi) < 1e-9
    m = circular_mean(np.array([[0.1, 3.0], [0.3, -3.0]]), np.array([0.5, 0.5]), axis=0)
    np.testing.assert_allclose(m[0], 0.2)
    assert abs(abs(m[1]) - np.pi) < 1e-9


def test_project_matches_opencv(cam):
    rng = np.random.default_rng(1)
    p = np.column_stack([rng.uniform(-3, 3, 50), rng.uniform(2, 9, 50), rng.uniform(0, 2, 50)])
    uv, depth = cam.project(p)
    rvec, _ = cv2.Rodrigues(cam.R)
    ref, _ = cv2.projectPoints(p, rvec, cam.t, cam.K, cam.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
    assert (depth > 0).all()


def test_back_projection_round_trips(cam):
    rng = np.random.default_rng(2)
    ground = np.column_stack([rng.uniform(-3, 3, 100), rng.uniform(2, 9, 100), np.zeros(100)])
    uv, depth = cam.project(ground)
    back = cam.pixel_to_plane(uv, 0.0)
    np.testing.assert_allclose(back, ground, atol=1e-6)
    heads = ground + [0, 0, 1.6]
    uvh, dh = cam.project(heads)
    np.testing.assert_allclose(cam.pixel_to_plane(uvh, 1.6), heads, atol=1e-6)
    np.testing.assert_allclose(cam.pixel_at_depth(uvh, dh), heads, atol=1e-6)
    # ray directions point from the centre to the points
    d = cam.pixel_to_ray(uvh)
    v = heads - cam.centre_world_m
    np.testing.assert_allclose(d, v / np.linalg.norm(v, axis=1, keepdims=True), atol=1e-7)


def test_undistort_matches_opencv(cam):
    uv = np.array([[10.0, 10.0], [900, 500], [480, 270], [100, 400]])
    ref = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
    Kinv = np.linalg.inv(cam.K)
    mine = cam.undistort(uv @ Kinv[:2, :2].T + Kinv[:2, 2])
    np.testing.assert_allclose(mine, ref, atol=1e-5)


def test_ray_above_horizon_gives_nan(cam):
    p = cam.pixel_to_plane(np.array([[480.0, -2000.0]]), 0.0)
    assert np.isnan(p).all()


def test_anchor_polar_conventions():
    a = AnchorPose(np.zeros(3), np.eye(3))
    # boresight x, left y, up z
    np.testing.assert_allclose(a.world_to_polar([2.0, 0, 0]), [2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(a.world_to_polar([0.0, 3, 0]), [3, np.pi / 2, 0], atol=1e-12)
    np.testing.assert_allclose(a.world_to_polar([1.0, 0, 1]), [np.sqrt(2), 0, np.pi / 4])
    # a pose: x_world = position + rotation @ x_local
    yaw = np.deg2rad(90)
    b = AnchorPose.from_yaw_pitch_roll([1.0, 2.0, 2.5], yaw)
    np.testing.assert_allclose(b.local_to_world([1.0, 0, 0]), [1, 3, 2.5], atol=1e-12)
    np.testing.assert_allclose(b.world_to_polar([1, 5, 2.5]), [3, 0, 0], atol=1e-12)


def test_anchor_round_trips():
    rng = np.random.default_rng(3)
    a = AnchorPose.from_yaw_pitch_roll([0.4, -3.2, 2.5], 1.4, 0.3, -0.05)
    p = rng.normal(size=(200, 3)) * 4
    np.testing.assert_allclose(a.polar_to_world(a.world_to_polar(p)), p, atol=1e-10)
    np.testing.assert_allclose(a.local_to_world(a.world_to_local(p)), p, atol=1e-12)
    q = np.column_stack([rng.uniform(0.1, 10, 50), rng.uniform(-3, 3, 50),
                         rng.uniform(-1.5, 1.5, 50)])
    np.testing.assert_allclose(local_to_polar(polar_to_local(q)), q, atol=1e-10)


def test_range_only_to_world_meets_height():
    a = AnchorPose.from_yaw_pitch_roll([0.0, 0.0, 2.5], 0.0, 0.2)
    p = a.range_only_to_world(np.array([3.0, 6.0]), 1.0, 0.1)
    np.testing.assert_allclose(p[:, 2], 1.0, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(p - a.position_m, axis=1), [3, 6], atol=1e-9)
