"""The simulated scene as a whole: determinism, files, calibration walk, clock offset."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from optincam.io import Detections, Frames, GroundTruth, UwbReadings
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.sim import (
    SceneConfig,
    TagTruth,
    make_layout,
    simulate,
    simulate_calibration_walk,
)

CFG = SceneConfig(n_people=9, n_tags=2, duration_s=8.0)
CSV_FILES = ("uwb.csv", "frames.csv", "camera.json", "detections.csv", "gt.csv",
             "tags_gt.csv", "calibration_true.json")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    scene = simulate(CFG, np.random.default_rng(42))
    folder = scene.write(tmp_path_factory.mktemp("rec") / "rec", video=True)
    return scene, folder


def test_same_seed_same_files_other_seed_differs(written, tmp_path):
    _, folder = written
    again = simulate(CFG, np.random.default_rng(42)).write(tmp_path / "a", video=False)
    for name in CSV_FILES:
        assert (folder / name).read_bytes() == (again / name).read_bytes(), name
    other = simulate(CFG, np.random.default_rng(43)).write(tmp_path / "b", video=False)
    for name in ("uwb.csv", "detections.csv", "gt.csv", "camera.json"):
        assert (folder / name).read_bytes() != (other / name).read_bytes(), name


def test_recording_reads_back(written):
    scene, folder = written
    for name in (*CSV_FILES, "video.mp4"):
        assert (folder / name).is_file(), name
    rec = load_recording(folder, need_video=True)
    assert len(rec.frames) == len(scene.frames) == 80
    assert rec.video_path.name == "video.mp4"
    assert rec.gt_path is not None
    np.testing.assert_allclose(rec.camera.K, scene.camera.K)
    uwb = UwbReadings.from_csv(folder / "uwb.csv")
    assert len(uwb) == len(scene.uwb)
    np.testing.assert_allclose(uwb.t_s, scene.uwb.t_s, atol=1e-6)
    np.testing.assert_allclose(uwb.range_m, scene.uwb.range_m, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(uwb.azimuth_rad, scene.uwb.azimuth_rad, atol=1e-4,
                               equal_nan=True)
    np.testing.assert_array_equal(uwb.nlos_true, scene.uwb.nlos_true)
    assert set(uwb.features) == {"snr_db", "rssi_dbm", "fp_power_dbm", "cir_peak"}
    frames = Frames.from_csv(folder / "frames.csv")
    assert frames.fps == pytest.approx(10.0)
    assert frames.t_s[0] == 0.0
    det = Detections.from_csv(folder / "detections.csv")
    assert len(det) == len(scene.detections)
    gt = GroundTruth.from_csv(folder / "gt.csv")
    assert len(gt) == len(scene.gt)
    np.testing.assert_allclose(gt.visible, scene.gt.visible, atol=1e-3)
    truth = TagTruth.from_csv(folder / "tags_gt.csv")
    assert len(truth) == len(uwb)
    assert (truth.tag_id == uwb.tag_id).all()
    np.testing.assert_allclose(truth.xyz_world_m, scene.tag_truth.xyz_world_m, atol=1e-4)
    cal = Calibration.from_json(folder / "calibration_true.json")
    np.testing.assert_allclose(cal.anchor.rotation, scene.calibration.anchor.rotation)
    assert cal.head_width_m == pytest.approx(scene.calibration.head_width_m)
    assert cal.ukf.R_nlos == pytest.approx(scene.calibration.ukf.R_nlos)
    info = json.loads((folder / "scene.json").read_text())
    assert info["config"]["n_people"] == 9


def test_calibration_walk_shares_layout():
    rng = np.random.default_rng(7)
    layout = make_layout(CFG, rng)
    scene = simulate(CFG, rng, layout=layout)
    walk = simulate_calibration_walk(CFG, rng, seconds=10.0, layout=layout)
    assert len(walk.people) == 1
    assert walk.uwb.tag_ids == ["tag0"]
    assert set(walk.gt.person_id.tolist()) == {"p0"}
    assert set(walk.gt.tag_id.tolist()) == {"tag0"}
    assert len(walk.frames) == 100
    np.testing.assert_array_equal(walk.camera.R, scene.camera.R)
    np.testing.assert_array_equal(walk.calibration.anchor.position_m,
                                  scene.calibration.anchor.position_m)
    # Without an explicit layout: the same seed gives the same layout too.
    a = simulate(CFG, np.random.default_rng(8))
    b = simulate_calibration_walk(CFG, np.random.default_rng(8), seconds=5.0)
    np.testing.assert_array_equal(a.camera.t, b.camera.t)
    np.testing.assert_array_equal(a.layout.anchor.rotation, b.layout.anchor.rotation)
    with pytest.raises(ValueError):
        simulate_calibration_walk(CFG, rng, seconds=0.0, layout=layout)


def test_clock_offset():
    cfg = replace(CFG, clock_offset_s=0.35)
    s = simulate(cfg, np.random.default_rng(3))
    np.testing.assert_allclose(s.uwb.t_s, s.tag_truth.t_s - 0.35)
    assert s.calibration.clock_offset_s == 0.35
    assert s.tag_truth.t_s.min() >= 0.0
    assert s.tag_truth.t_s.max() < cfg.duration_s


@pytest.mark.parametrize("kwargs", [
    {"n_people": 0}, {"n_tags": 0}, {"n_people": 3, "n_tags": 4}, {"duration_s": 0.0},
    {"duration_s": -1.0}, {"fps": 0.0}, {"dt_s": 0.2},
])
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        SceneConfig(**kwargs)
