"""System calibration: RANSAC pose fit, head track helpers, and end to end on simulated walks."""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import numpy as np
import pytest

from optincam.calibration import CalibrationConfig, calibrate, calibrate_recording
from optincam.calibration.camera_track import (
    interpolate_rows,
    smooth_track,
    walking_headings,
)
from optincam.calibration.noise import evaluate_noise
from optincam.calibration.pose import (
    PoseFitConfig,
    fit_pose_ransac,
    rotation_zyx,
    yaw_pitch_roll,
)
from optincam.geometry import AnchorPose
from optincam.io.calibration import Calibration
from optincam.io.errors import InputFileError
from optincam.io.recording import load_recording

# --------------------------------------------------------------------------- pose fit


def _synthetic_pairs(rng: np.random.Generator, n: int = 150, outlier_frac: float = 0.3,
                     heading: bool = False):
    """Pairs for a known pose: local tag points (with noise and outliers), camera q."""
    cam_c = np.array([0.1, -6.0, 2.5])
    anchor = AnchorPose.from_yaw_pitch_roll([0.8, -5.9, 2.3], math.radians(84.0),
                                            math.radians(14.0), math.radians(2.0))
    w_r, h_tag = 0.16, 1.02
    xy = np.column_stack([rng.uniform(-2.0, 2.0, n), rng.uniform(-3.0, 3.0, n)])
    head = np.column_stack([xy, np.full(n, 1.62)])
    q = (head - cam_c) / w_r
    ang = rng.uniform(-np.pi, np.pi, n)
    hd = np.column_stack([np.cos(ang), np.sin(ang)])
    tag_xy = xy.copy()
    if heading:  # a pocket 0.05 m forward, 0.2 m right of the head's vertical
        tag_xy += 0.05 * hd + 0.2 * np.column_stack([hd[:, 1], -hd[:, 0]])
    tag = np.column_stack([tag_xy, np.full(n, h_tag)])
    local = anchor.world_to_local(tag) + rng.normal(0.0, 0.05, (n, 3))
    out = rng.random(n) < outlier_frac
    local[out] += rng.normal(0.0, 1.5, (int(out.sum()), 3)) + np.sign(
        rng.normal(size=(int(out.sum()), 3)))
    return local, q, cam_c, anchor, w_r, h_tag, out, hd


def test_rotation_zyx_matches_anchor_pose():
    R = AnchorPose.from_yaw_pitch_roll(np.zeros(3), 0.7, 0.3, -0.1).rotation
    np.testing.assert_allclose(rotation_zyx(0.7, 0.3, -0.1), R, atol=1e-12)
    np.testing.assert_allclose(yaw_pitch_roll(R), [0.7, 0.3, -0.1], atol=1e-12)


def test_ransac_pose_fit_with_30_percent_outliers():
    rng = np.random.default_rng(3)
    local, q, c, anchor, w_r, h_tag, out, _ = _synthetic_pairs(rng)
    fit = fit_pose_ransac(local, q, c, PoseFitConfig(), np.random.default_rng(0),
                          tag_height_m=h_tag)
    assert np.linalg.norm(fit.anchor.position_m - anchor.position_m) < 0.1
    d_ypr = np.degrees(yaw_pitch_roll(fit.anchor.rotation) - yaw_pitch_roll(anchor.rotation))
    assert np.all(np.abs(d_ypr) < 1.0)
    assert abs(fit.head_width_m / w_r - 1) < 0.02
    assert fit.tag_height_m == h_tag  # held: the gauge
    assert np.mean(fit.inliers == ~out) > 0.95


def test_ransac_pose_fit_known_anchor_height_estimates_tag_height_and_offset():
    rng = np.random.default_rng(4)
    local, q, c, anchor, w_r, h_tag, out, hd = _synthetic_pairs(rng, heading=True)
    fit = fit_pose_ransac(local, q, c, PoseFitConfig(), np.random.default_rng(0),
                          tag_height_m=0.8, anchor_height_m=float(anchor.position_m[2]),
                          heading_xy=hd)
    assert abs(fit.tag_height_m - h_tag) < 0.03
    assert fit.anchor.position_m[2] == anchor.position_m[2]
    np.testing.assert_allclose(fit.params[8:], [0.05, 0.2], atol=0.03)
    assert np.linalg.norm(fit.anchor.position_m - anchor.position_m) < 0.1


def test_weighted_refinement_removes_head_width_shrinkage():
    """Noisy camera depths shrink w_r in the Euclidean fit; the whitened refit does not."""
    from optincam.calibration.pose import refine_pose_weighted
    from optincam.geometry.anchor import polar_to_local

    plain, weighted = [], []
    for seed in range(4):
        rng = np.random.default_rng(seed)
        n, s_rel = 150, 0.08
        cam_c = np.array([0.1, -6.0, 2.5])
        anchor = AnchorPose.from_yaw_pitch_roll([0.8, -5.9, 2.3], math.radians(84.0),
                                                math.radians(14.0), 0.0)
        xy = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-3, 3, n)])
        q = (np.column_stack([xy, np.full(n, 1.62)]) - cam_c) / 0.16
        q *= 1 + rng.normal(0, s_rel, (n, 1))
        pol = anchor.world_to_polar(np.column_stack([xy, np.ones(n)]))
        pol += rng.normal(0, 1, (n, 3)) * [0.05, math.radians(3), math.radians(3)]
        local = polar_to_local(pol)
        fit = fit_pose_ransac(local, q, cam_c, PoseFitConfig(), np.random.default_rng(0))
        rho = np.linalg.norm(q[:, :2], axis=1)
        a = q[:, :2] / rho[:, None]
        cq = (s_rel * rho)[:, None, None] ** 2 * a[:, :, None] * a[:, None, :]
        wfit, md, sigma = refine_pose_weighted(fit, local, q, cam_c, cq + 1e-6 * np.eye(2))
        plain.append(fit.head_width_m / 0.16 - 1)
        weighted.append(wfit.head_width_m / 0.16 - 1)
        assert md.shape == (n,) and np.all(sigma > 0)
        assert 1.5 < math.degrees(sigma[1]) < 4.0  # azimuth noise 3 degrees
    assert np.mean(plain) < -0.015
    assert abs(np.mean(weighted)) < 0.015


def test_ransac_pose_fit_rejects_garbage():
    rng = np.random.default_rng(5)
    local = rng.normal(0, 3, (40, 3))
    q = rng.normal(0, 30, (40, 3))
    with pytest.raises(ValueError, match="no hypothesis|too few"):
        fit_pose_ransac(local, q, np.zeros(3), PoseFitConfig(min_inliers=30),
                        np.random.default_rng(0))


# ----------------------------------------------------------------------- track helpers


def test_interpolate_rows_no_extrapolation_and_gaps():
    t = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    v = np.column_stack([t, 2 * t])
    out, ok = interpolate_rows(t, v, np.array([-0.1, 0.05, 0.2, 0.6, 1.05, 1.2]), 0.5)
    np.testing.assert_array_equal(ok, [False, True, True, False, True, False])
    np.testing.assert_allclose(out[ok], [[0.05, 0.1], [0.2, 0.4], [1.05, 2.1]])


def test_smooth_track_reduces_noise_and_drops_outliers():
    rng = np.random.default_rng(0)
    t = np.arange(200) / 10.0
    truth = np.column_stack([np.sin(0.3 * t), 0.5 * t, np.zeros_like(t)])
    y = truth + rng.normal(0, 0.1, truth.shape)
    y[50] += 5.0
    sm = smooth_track(t, y, 0.5)
    assert not sm.kept[50]
    inner = slice(10, 190)
    err_raw = np.sqrt(np.mean((y[inner] - truth[inner]) ** 2))
    err_s = np.sqrt(np.nanmean((sm.values[inner] - truth[inner]) ** 2))
    assert err_s < 0.5 * err_raw
    np.testing.assert_allclose(np.nanmedian(sm.slope[inner, 1]), 0.5, atol=0.02)
    assert np.nanmedian(sm.leverage) < 0.15


def test_walking_headings_hold_over_pauses():
    v = np.array([[1.0, 0.0], [0.01, 0.0], [0.0, 0.0], [0.0, 2.0], [np.nan, np.nan]])
    h = walking_headings(v, 0.3)
    np.testing.assert_allclose(h, [[1, 0], [1, 0], [1, 0], [0, 1], [0, 1]])


# ------------------------------------------------------------------- simulated walks


def _errors(est: Calibration, true: Calibration) -> dict[str, float]:
    dyaw = yaw_pitch_roll(est.anchor.rotation)[0] - yaw_pitch_roll(true.anchor.rotation)[0]
    return {
        "pos": float(np.linalg.norm(est.anchor.position_m - true.anchor.position_m)),
        "xy": float(np.linalg.norm(est.anchor.position_m[:2] - true.anchor.position_m[:2])),
        "yaw_deg": abs(math.degrees((dyaw + math.pi) % (2 * math.pi) - math.pi)),
        "h": abs(est.tag_height_m - true.tag_height_m),
        "w_rel": abs(est.head_width_m / true.head_width_m - 1),
    }


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    """A 20 s simulated calibration walk, written, calibrated by the command's function."""
    from optincam.sim import SceneConfig, make_layout, simulate_calibration_walk

    rng = np.random.default_rng(9)
    cfg = SceneConfig()
    layout = make_layout(cfg, rng)
    scene = simulate_calibration_walk(cfg, rng, 20.0, layout=layout)
    folder = tmp_path_factory.mktemp("walk") / "rec"
    scene.write(folder, video=False)
    out = tmp_path_factory.mktemp("cal") / "calibration.json"
    calib, summary = calibrate_recording(folder, out, seed=0)
    return {"scene": scene, "folder": folder, "out": out, "calib": calib, "summary": summary}


def test_walk_recovers_the_truth(walk):
    e = _errors(walk["calib"], walk["scene"].calibration)
    assert e["xy"] < 0.25, e
    assert e["pos"] < 0.3, e
    assert e["yaw_deg"] < 3.0, e
    assert e["h"] < 0.1, e
    assert e["w_rel"] < 0.1, e


def test_written_calibration_reads_back_with_detector(walk):
    from optincam.uwb.nlos import LightGbmNlosDetector

    text = walk["out"].read_text()
    name = f"{walk['out'].stem}_nlos_model.json"  # named after the calibration
    assert f'"nlos_model": "{name}"' in text
    cal = Calibration.from_json(walk["out"])
    assert cal.nlos_model is not None and cal.nlos_model.is_file()
    assert cal.nlos_model == (walk["out"].parent / name).resolve()
    det = LightGbmNlosDetector.load(cal.nlos_model)
    assert det.feature_names
    assert (cal.matching.c_th, cal.matching.u_th) == (1.5, 1.5)
    np.testing.assert_allclose(cal.anchor.position_m, walk["calib"].anchor.position_m)
    for word in ("anchor position", "head width", "inliers", "R_LoS", "CMA-ES"):
        assert word in walk["summary"]


@pytest.fixture(scope="module")
def second_walk(tmp_path_factory):
    """Another walk, calibrated in memory (report kept)."""
    from optincam.sim import SceneConfig, make_layout, simulate_calibration_walk

    rng = np.random.default_rng(3)
    cfg = SceneConfig()
    layout = make_layout(cfg, rng)
    scene = simulate_calibration_walk(cfg, rng, 20.0, layout=layout)
    folder = tmp_path_factory.mktemp("walk2") / "rec"
    scene.write(folder, video=False)
    rec = load_recording(folder)
    calib, report = calibrate(rec, rng=np.random.default_rng(1))
    return {"scene": scene, "rec": rec, "calib": calib, "report": report, "folder": folder}


def test_second_walk_recovers_the_truth(second_walk):
    e = _errors(second_walk["calib"], second_walk["scene"].calibration)
    assert e["pos"] < 0.35, e
    assert e["yaw_deg"] < 3.0, e
    assert e["h"] < 0.1, e
    assert e["w_rel"] < 0.1, e


def test_ransac_outliers_are_mostly_true_nlos(second_walk):
    rep, rec = second_walk["report"], second_walk["rec"]
    used = rep.labels >= 0
    assert used.sum() >= 0.8 * rep.n_full
    nl = rec.uwb.nlos_true[used] == 1
    out = rep.labels[used] == 1
    assert out.sum() >= 5
    precision = nl[out].mean()
    recall = out[nl].mean()
    assert precision > 3 * nl.mean(), (precision, nl.mean())  # far above chance
    assert recall > 0.7
    # the detector learned something: it ranks the labelled outliers above the inliers
    det = rep.nlos_detector
    X, _ = rec.uwb.feature_matrix(det.feature_names)
    p = det.predict_proba(X)
    assert p[rep.labels == 1].mean() > p[rep.labels == 0].mean() + 0.3


def test_tuned_noise_beats_misscaled_noise(second_walk):
    from optincam.calibration.camera_track import walker_heads
    from optincam.matching.costs import interpolate_states, tag_arrays
    from optincam.uwb.tracker import track_tags
    from optincam.vision.ground import GroundConfig, head_ground_positions
    from optincam.vision.tracking import track_people

    rec, cal, rep = second_walk["rec"], second_walk["calib"], second_walk["report"]
    heads = walker_heads(track_people(rec.detections, rec.frames))
    p, cov = head_ground_positions(cal.camera, heads.head_xyxy, cal.head_width_m,
                                   GroundConfig())
    det = rep.nlos_detector

    def scaled(k: float):
        u = cal.ukf
        return replace(u, R_los=tuple(np.array(u.R_los) * k),
                       R_nlos=tuple(np.array(u.R_nlos) * k))

    def objective(k: float) -> float:
        return evaluate_noise(scaled(k), rec.uwb, cal, heads.t_s, p[:, :2], cov, det)[0]

    def track_error(k: float) -> float:
        tt = track_tags(rec.uwb, cal.with_(ukf=scaled(k)), nlos=det)
        t, xy, c, _ = tag_arrays(tt, tt.tag_ids[0])
        xyi, _, ok = interpolate_states(t, xy, c, heads.t_s, 1.0)
        return float(np.mean(np.linalg.norm(xyi[ok] - p[ok, :2], axis=1)))

    j = objective(1.0)
    assert j < objective(100.0) and j < objective(0.01)
    assert track_error(1.0) < 0.5 * track_error(100.0)
    assert rep.noise is not None and rep.noise.objective <= rep.noise.initial_objective


# ------------------------------------------------------------------------ bad input


def test_two_tags_is_an_error(tmp_path):
    from optincam.sim import SceneConfig, simulate

    scene = simulate(SceneConfig(n_people=2, n_tags=2, duration_s=4.0),
                     np.random.default_rng(0))
    scene.write(tmp_path / "two", video=False)
    with pytest.raises(InputFileError, match=r"2 tags .*exactly one") as e:
        calibrate_recording(tmp_path / "two", tmp_path / "c.json")
    assert "two" in str(e.value)


def test_no_detections_is_an_error(walk, tmp_path):
    folder = tmp_path / "nodet"
    shutil.copytree(walk["folder"], folder)
    (folder / "detections.csv").write_text("frame,class,x1,y1,x2,y2,score\n")
    with pytest.raises(InputFileError, match="no head boxes") as e:
        calibrate_recording(folder, tmp_path / "c.json")
    assert "nodet" in str(e.value)


def test_too_few_and_failed_readings_are_errors(walk):
    rec = load_recording(walk["folder"])
    u = rec.uwb
    failed = replace(u, range_m=np.full(len(u), np.nan))
    with pytest.raises(InputFileError, match="all .* failed"):
        calibrate(replace(rec, uwb=failed))
    few = u.select(np.arange(10))
    with pytest.raises(InputFileError, match="only .* readings"):
        calibrate(replace(rec, uwb=few))


def test_config_validation():
    with pytest.raises(ValueError):
        CalibrationConfig(clock_offset_grid_s=())
    with pytest.raises(ValueError):
        PoseFitConfig(sample_size=1)


def test_clock_offset_grid_finds_the_offset(tmp_path):
    from optincam.sim import SceneConfig, make_layout, simulate_calibration_walk

    rng = np.random.default_rng(0)
    cfg = SceneConfig(clock_offset_s=0.3)
    layout = make_layout(cfg, rng)
    scene = simulate_calibration_walk(cfg, rng, 20.0, layout=layout)
    scene.write(tmp_path / "rec", video=False)
    grid = tuple(np.round(np.arange(-0.5, 0.51, 0.1), 2))
    config = CalibrationConfig(clock_offset_grid_s=grid, tune_noise=False, train_nlos=False)
    cal, rep = calibrate(load_recording(tmp_path / "rec"), config=config,
                         rng=np.random.default_rng(0))
    assert abs(cal.clock_offset_s - 0.3) <= 0.15
    assert len(rep.clock_offset_scores) == len(grid)
    assert "none (disabled" in rep.nlos_note and rep.noise is None


def test_crowded_recording_is_an_error(tmp_path):
    from optincam.sim import SceneConfig, simulate

    scene = simulate(SceneConfig(n_people=6, n_tags=1, duration_s=8.0),
                     np.random.default_rng(1))
    scene.write(tmp_path / "crowd", video=False)
    with pytest.raises(InputFileError, match="two or more people"):
        calibrate_recording(tmp_path / "crowd", tmp_path / "c.json")


def test_no_feature_columns_means_no_detector(second_walk, tmp_path):
    rec = second_walk["rec"]
    bare = replace(rec, uwb=replace(rec.uwb, features={}))
    cal, rep = calibrate(bare, config=CalibrationConfig(tune_noise=False),
                         rng=np.random.default_rng(0), nlos_model_path=tmp_path / "m.json")
    assert rep.nlos_detector is None and cal.nlos_model is None
    assert "no signal-quality feature columns" in rep.nlos_note
    assert not (tmp_path / "m.json").exists()
    assert "R_LoS / R_NLoS: defaults" in rep.summary()
