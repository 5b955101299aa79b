"""The walk's camera cues (feet, heads), the clock-offset search and degenerate walks."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from optincam.calibration.calibrate import CalibrationConfig, calibrate
from optincam.calibration.camera_track import (
    HeadTrack,
    head_width_from_feet,
    walker_points,
)
from optincam.calibration.pose import PoseFit, rotation_zyx
from optincam.calibration.walk_pose import _check_walk_geometry, pose_uncertainty, walk_tilt_sd
from optincam.geometry.anchor import AnchorPose
from optincam.geometry.camera import CameraModel
from optincam.io.errors import InputFileError
from optincam.io.recording import load_recording
from optincam.vision.ground import GroundConfig

HEAD_W = 0.23


def camera() -> CameraModel:
    centre, target = np.array([0.0, -6.0, 3.0]), np.array([0.0, 4.0, 0.8])
    f = (target - centre) / np.linalg.norm(target - centre)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    R = np.stack([r, np.cross(f, r), f])
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    return CameraModel(K=K, dist=np.zeros(5), R=R, t=-R @ centre, image_size=(1280, 720))


def walker(cam: CameraModel, xy: np.ndarray, heads: bool = True) -> HeadTrack:
    """Rows of one person at ground points ``xy`` (body axis): a person box whose bottom is
    ``foot_to_centre_m`` nearer the camera than the axis, and a head box of width
    ``fx * HEAD_W / depth`` around the head centre 1.65 m above the axis."""
    n = len(xy)
    c = cam.centre_world_m[:2]
    away = (xy - c) / np.linalg.norm(xy - c, axis=1, keepdims=True)
    near = xy - GroundConfig().foot_to_centre_m * away
    foot_uv, _ = cam.project(np.column_stack([near, np.zeros(n)]))
    head_uv, depth = cam.project(np.column_stack([xy, np.full(n, 1.65)]))
    w = cam.fx * HEAD_W / depth
    box = np.column_stack([foot_uv[:, 0] - 30, head_uv[:, 1] - w, foot_uv[:, 0] + 30,
                           foot_uv[:, 1]])
    head = np.column_stack([head_uv[:, 0] - w / 2, head_uv[:, 1] - 0.6 * w,
                            head_uv[:, 0] + w / 2, head_uv[:, 1] + 0.6 * w])
    if not heads:
        head[:] = np.nan
    t = 0.1 * np.arange(n)
    return HeadTrack(frame=np.arange(n), t_s=t, head_xyxy=head, track_id=np.zeros(n, int),
                     xyxy=box)


def loop(n: int = 200) -> np.ndarray:
    a = np.linspace(0, 4 * np.pi, n)
    return np.column_stack([1.5 * np.cos(a), 4.0 + 1.2 * np.sin(a)])


def test_head_width_from_feet_recovers_the_head_width() -> None:
    cam = camera()
    w, n = head_width_from_feet(cam, walker(cam, loop()), GroundConfig())
    assert n == 200
    assert w == pytest.approx(HEAD_W, rel=0.02)


def test_walker_points_are_metric_from_the_feet_alone() -> None:
    # a walk whose head boxes are all missing (cut off at the image top) still places the
    # walker: metric points at the body axis, no head width measured
    cam = camera()
    xy = loop()
    pts = walker_points(cam, walker(cam, xy, heads=False), GroundConfig())
    assert pts.metric and pts.n_feet == len(xy) and math.isnan(pts.head_width_m)
    np.testing.assert_allclose(cam.centre_world_m[:2] + pts.q[:, :2], xy, atol=1e-3)


def test_walker_points_fuse_feet_and_heads_on_the_same_axis() -> None:
    cam = camera()
    xy = loop()
    pts = walker_points(cam, walker(cam, xy), GroundConfig())
    assert pts.metric and pts.n_both == len(xy)
    assert pts.head_width_m == pytest.approx(HEAD_W, rel=0.02)
    np.testing.assert_allclose(cam.centre_world_m[:2] + pts.q[:, :2], xy, atol=0.05)


def _fit_on(xy: np.ndarray, rng: np.random.Generator) -> tuple[PoseFit, np.ndarray, np.ndarray]:
    """A pose fit's stand-in: the true pose, readings with 0.1 m noise."""
    anchor = AnchorPose.from_yaw_pitch_roll(np.array([0.5, -6.0, 2.5]), math.pi / 2,
                                            math.radians(15), 0.0)
    tag = np.column_stack([xy, np.full(len(xy), 1.0)]) + rng.normal(0, 0.1, (len(xy), 3))
    local = anchor.world_to_local(tag)
    q = np.column_stack([xy, np.zeros(len(xy))]) - np.array([0.0, -6.0, 3.0])
    ypr = (math.pi / 2, math.radians(15), 0.0)
    np.testing.assert_allclose(rotation_zyx(*ypr), anchor.rotation, atol=1e-12)
    params = np.array([0.5, -6.0, 2.5, *ypr, 1.0, 1.0, 0.0, 0.0])
    d = np.linalg.norm(tag - np.column_stack([xy, np.ones(len(xy))]), axis=1)
    n = len(xy)
    fit = PoseFit(anchor=anchor, head_width_m=1.0, tag_height_m=1.0, params=params,
                  inliers=np.ones(n, bool), distance_m=d, n_hypotheses=1, n_refinements=1,
                  threshold_m=np.full(n, 0.5))
    return fit, local, q


def test_walk_geometry_accepts_a_loop_and_refuses_a_point_and_a_line() -> None:
    rng = np.random.default_rng(0)
    centre = np.array([0.0, -6.0, 3.0])
    cfg = CalibrationConfig()
    rec = type("R", (), {"folder": "walk"})()
    free = np.ones(10, bool)
    free[[6, 7, 8, 9]] = False

    def check(xy: np.ndarray) -> np.ndarray:
        fit, local, q = _fit_on(xy, rng)
        sd = pose_uncertainty(fit, local, q, centre, None, free)
        tilt = walk_tilt_sd(fit, local, q, centre)
        _check_walk_geometry(rec, sd, len(xy), cfg, tilt)  # type: ignore[arg-type]
        return sd

    sd = check(loop())
    assert math.degrees(sd[3]) < 1.0 and math.degrees(max(sd[4], sd[5])) < 3.0
    still = np.array([0.3, 4.0]) + rng.normal(0, 0.03, (200, 2))
    with pytest.raises(InputFileError, match="degenerate walk: .* stood still"):
        check(still)
    line = np.column_stack([np.linspace(-2, 2, 200), 4.0 + rng.normal(0, 0.01, 200)])
    with pytest.raises(InputFileError, match="along a line"):
        check(line)
    with pytest.raises(InputFileError, match="degenerate walk"):
        check(loop(6))


def test_default_search_finds_a_clock_offset_off_the_coarse_grid(tmp_path) -> None:
    from optincam.sim import SceneConfig, make_layout, simulate_calibration_walk

    rng = np.random.default_rng(3)
    cfg = SceneConfig(clock_offset_s=0.75)
    scene = simulate_calibration_walk(cfg, rng, 30.0, layout=make_layout(cfg, rng))
    scene.write(tmp_path / "rec", video=False)
    config = CalibrationConfig(tune_noise=False, train_nlos=False)
    cal, rep = calibrate(load_recording(tmp_path / "rec"), config=config,
                         rng=np.random.default_rng(0))
    assert abs(cal.clock_offset_s - 0.75) <= 0.1, rep.clock_offset_scores
    assert rep.clock_offset_scores[0][0] == -2.0 and rep.clock_offset_scores[-1][0] == 2.0


def test_a_walk_cut_to_two_seconds_is_refused(tmp_path) -> None:
    from optincam.sim import SceneConfig, make_layout, simulate_calibration_walk

    rng = np.random.default_rng(4)
    cfg = SceneConfig()
    scene = simulate_calibration_walk(cfg, rng, 20.0, layout=make_layout(cfg, rng))
    scene.write(tmp_path / "rec", video=False)
    rec = load_recording(tmp_path / "rec")
    short = rec.uwb.select(np.flatnonzero(rec.uwb.t_s < 2.5))
    with pytest.raises(InputFileError, match="degenerate walk|only .* readings|no consistent"):
        calibrate(replace(rec, uwb=short), config=CalibrationConfig(
            tune_noise=False, train_nlos=False, min_readings=5), rng=np.random.default_rng(0))


def test_noise_trace_prices_an_angle_by_the_distance_it_moves_the_tag() -> None:
    # tr(R) in metres at the walk's median range: an azimuth standard deviation s moves a
    # tag at range r by r * s, and costs what a range standard deviation of r * s costs
    from optincam.calibration.noise import NoiseTuningConfig, evaluate_noise
    from optincam.io.calibration import Calibration, UkfNoise
    from optincam.io.tables import UwbReadings

    n = 50
    uwb = UwbReadings(t_s=0.2 * np.arange(n), tag_id=np.array(["a"] * n),
                      range_m=np.full(n, 5.0), azimuth_rad=np.zeros(n),
                      elevation_rad=np.zeros(n))
    cal = Calibration(camera=camera(), anchor=AnchorPose.from_yaw_pitch_roll(
        np.array([0.0, -6.0, 2.5]), math.pi / 2))
    t = 0.1 * np.arange(2 * n)
    xy = np.column_stack([np.zeros(2 * n), np.full(2 * n, -1.0)])
    cov = np.tile(0.01 * np.eye(2), (2 * n, 1, 1))
    s = 0.02

    def trace(r_los: tuple[float, float, float]) -> float:
        return evaluate_noise(UkfNoise(R_los=r_los), uwb, cal, t, xy, cov, None,
                              NoiseTuningConfig())[1]

    base = trace((1e-4, 1e-4, 1e-4))
    by_range = trace((1e-4 + (5.0 * s) ** 2, 1e-4, 1e-4)) - base
    by_angle = trace((1e-4, 1e-4 + s**2, 1e-4)) - base
    assert by_angle == pytest.approx(by_range, rel=1e-9)


def test_nlos_range_bias_is_the_outliers_excess_over_the_inliers() -> None:
    # the camera's own range bias (0.05 m on every reading) is not NLoS; the outliers'
    # further 0.3 m is; a walk whose outliers are shorter gives 0, never a negative bias
    from optincam.calibration.calibrate import _nlos_range_bias
    from optincam.calibration.walk_pose import PoseStep

    rng = np.random.default_rng(1)
    fit, _, _ = _fit_on(loop(), rng)
    inl = rng.random(200) < 0.7
    excess = 0.05 + rng.normal(0, 0.05, 200) + np.where(inl, 0.0, 0.3)
    step = PoseStep(fit=replace(fit, inliers=inl), offset=0.0, rows=np.arange(200), scores=[],
                    mahalanobis=None, uwb_sigma=None, range_excess_m=excess)
    assert _nlos_range_bias(step, CalibrationConfig()) == pytest.approx(0.3, abs=0.03)
    short = replace(step, range_excess_m=np.where(inl, excess, excess - 0.6))
    assert _nlos_range_bias(short, CalibrationConfig()) == 0.0
