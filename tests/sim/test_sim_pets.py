"""A recording from the real PETS 2009 S2.L1 video with simulated UWB tags.

Reads the data from the ``shared`` folder beside the repository and skips where it is
absent; the end-to-end run also needs the YOLOX-Nano model there.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.io.tables import GroundTruth, UwbReadings
from optincam.sim import UwbSimParams
from optincam.sim.pets import (
    IMAGE_SIZE,
    calibrate_pets_camera,
    calibration_points,
    make_pets_recording,
    read_gt,
)
from optincam.sim.scene import TagTruth
from optincam.sim.uwb_model import true_ukf_noise

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
PETS = SHARED / "data" / "pets2009_s2l1"
MODEL = SHARED / "models" / "yolox_nano.onnx"

pytestmark = pytest.mark.skipif(
    not ((PETS / "View_001.avi").is_file() and (PETS / "gt.txt").is_file()),
    reason=f"PETS 2009 S2.L1 data (View_001.avi, gt.txt) not found at {PETS}")

FPS = 7.0
P = UwbSimParams()


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    return make_pets_recording(PETS, tmp_path_factory.mktemp("pets") / "rec", 2,
                               np.random.default_rng(0))


@pytest.fixture(scope="module")
def raw() -> dict[str, np.ndarray]:
    return read_gt(PETS / "gt.txt")


def _carrier_xy(raw: dict[str, np.ndarray], person: int, t: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The carrier's gt foot point at times ``t`` (linear between frames) and whether
    ``t`` lies inside the carrier's gt span."""
    m = raw["id"] == person
    f, w = raw["frame"][m], raw["world"][m]
    o = np.argsort(f)
    f, w = f[o], w[o]
    x = t * FPS
    inside = (x >= f[0]) & (x <= f[-1])
    return np.column_stack([np.interp(x, f, w[:, 0]), np.interp(x, f, w[:, 1])]), inside


def test_recording_loads_without_detections(rec):
    r = load_recording(rec, need_video=True)
    assert r.video_path.name == "video.avi" and r.detections is None
    assert len(r.frames) == 795
    np.testing.assert_allclose(r.frames.t_s, np.arange(795) / FPS, atol=1e-6)
    assert r.frames.fps == pytest.approx(FPS, rel=1e-4)
    assert tuple(r.camera.image_size) == IMAGE_SIZE
    cap = cv2.VideoCapture(str(r.video_path))
    assert cap.isOpened() and int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == 795
    cap.release()
    cal = Calibration.from_json(rec / "calibration_true.json")
    np.testing.assert_allclose(cal.camera.K, r.camera.K)
    np.testing.assert_allclose(cal.camera.R, r.camera.R)
    nlos = true_ukf_noise(P).R_nlos
    assert cal.ukf.R_los == pytest.approx(nlos) and cal.ukf.R_nlos == pytest.approx(nlos)
    assert cal.nlos_model is None and cal.clock_offset_s == 0.0
    assert 0.9 <= cal.tag_height_m <= 1.15
    # u_th scaled from the simulator's ~6 m ranges to PETS's ~26 m (quadratically).
    info = json.loads((rec / "pets.json").read_text())
    assert 15.0 < info["median_range_m"] < 35.0
    assert cal.matching.c_th == pytest.approx(1.5)
    assert cal.matching.u_th == pytest.approx(1.5 * (info["median_range_m"] / 6.0) ** 2,
                                              rel=1e-3)
    # The anchor stands beside the camera and looks at the people.
    d = np.linalg.norm(cal.anchor.position_m - r.camera.centre_world_m)
    assert 0.3 < d < 1.0
    polar = cal.anchor.world_to_polar(np.column_stack([read_gt(PETS / "gt.txt")["world"],
                                                       np.ones(4650)]))
    assert np.abs(np.median(polar[:, 1])) < np.radians(10.0)
    assert len(info["carriers"]) == 2


def test_camera_fits_ground_truth_foot_points(raw):
    cam, rms = calibrate_pets_camera(raw)
    assert rms < 1.5
    world, px = calibration_points(raw, sorted(set(raw["frame"].tolist())))
    err = np.linalg.norm(cam.pixel_to_plane(px, 0.0)[:, :2] - world[:, :2], axis=1)
    assert np.median(err) < 0.05


def test_gt_rows_align_with_frames(rec, raw):
    gt = GroundTruth.from_csv(rec / "gt.csv")
    assert len(gt) == len(raw["frame"]) == 4650
    assert gt.frame.min() == 0 and gt.frame.max() == 794
    # Rows sorted by frame; each frame has the rows of gt.txt's frame + 1.
    assert (np.diff(gt.frame) >= 0).all()
    np.testing.assert_array_equal(np.bincount(gt.frame, minlength=795),
                                  np.bincount(raw["frame"], minlength=795))
    txt = np.loadtxt(PETS / "gt.txt", delimiter=",")
    first = txt[(txt[:, 0] == 1) & (txt[:, 1] == 9)][0]
    row = np.flatnonzero((gt.frame == 0) & (gt.person_id == "9"))[0]
    np.testing.assert_allclose(gt.xyxy[row], [first[2] - 1, first[3] - 1,
                                              first[2] - 1 + first[4], first[3] - 1 + first[5]],
                               atol=0.01)
    np.testing.assert_allclose(gt.xy_world_m[row], first[7:9], atol=1e-4)
    assert (gt.visible == 1.0).all()
    assert set(np.unique(gt.extra["flag"]).tolist()) == {0.0, 1.0}
    # One carrier per tag, long-lived and never flagged 0.
    info = json.loads((rec / "pets.json").read_text())
    for tag, person in info["carriers"].items():
        assert set(gt.tag_id[gt.person_id == person].tolist()) == {tag}
        assert (gt.person_id[gt.tag_id == tag] == person).all()
        m = raw["id"] == int(person)
        assert m.sum() >= 250 and (raw["flag"][m] == 1).all()
    assert set(gt.tag_id.tolist()) == {"", "tag0", "tag1"}


def test_tags_follow_their_carriers(rec, raw):
    truth = TagTruth.from_csv(rec / "tags_gt.csv")
    uwb = UwbReadings.from_csv(rec / "uwb.csv")
    assert len(truth) == len(uwb) and (truth.tag_id == uwb.tag_id).all()
    np.testing.assert_allclose(truth.t_s, uwb.t_s, atol=1e-5)
    info = json.loads((rec / "pets.json").read_text())
    for tag, person in info["carriers"].items():
        m = truth.tag_id == tag
        t = truth.t_s[m]
        # About 5 Hz over the whole video.
        assert np.median(np.diff(t)) == pytest.approx(1.0 / P.rate_hz, abs=0.02)
        xy, inside = _carrier_xy(raw, int(person), t)
        off = np.linalg.norm(truth.xyz_world_m[m, :2] - xy, axis=1)[inside]
        assert inside.sum() > 50
        assert off.max() < 0.26 and np.median(off) > 0.14  # in the pocket, beside the body
        z = truth.xyz_world_m[m, 2][inside]
        assert (z > 0.8).all() and (z < 1.2).all()
        # Outside the carrier's span the tag's rounds fail; inside most succeed.
        rng_m = uwb.range_m[m]
        assert np.isnan(rng_m[~inside]).all()
        assert np.isfinite(rng_m[inside]).mean() > 0.7


def test_uwb_readings_match_the_anchor_in_los(rec):
    cal = Calibration.from_json(rec / "calibration_true.json")
    truth = TagTruth.from_csv(rec / "tags_gt.csv")
    uwb = UwbReadings.from_csv(rec / "uwb.csv")
    polar = cal.anchor.world_to_polar(truth.xyz_world_m)
    ok = np.isfinite(uwb.range_m)
    los = ok & (uwb.nlos_true == 0)
    nlos = ok & (uwb.nlos_true == 1)
    assert los.sum() > 200 and 0.05 < nlos.sum() / ok.sum() < 0.8
    fov = (np.abs(polar[:, 1]) < np.radians(P.fov_azimuth_deg)) & \
        (np.abs(polar[:, 2]) < np.radians(P.fov_elevation_deg))
    sel = los & fov & np.isfinite(uwb.azimuth_rad)
    dr = uwb.range_m[sel] - polar[sel, 0] - P.los_range_bias_m
    assert np.abs(dr).max() < 5 * P.los_range_sigma_m
    assert np.std(dr) == pytest.approx(P.los_range_sigma_m, rel=0.25)
    daz = np.degrees(np.angle(np.exp(1j * (uwb.azimuth_rad[sel] - polar[sel, 1]))))
    del_ = np.degrees(uwb.elevation_rad[sel] - polar[sel, 2])
    assert np.abs(daz).max() < 5 * P.los_azimuth_sigma_deg
    assert np.abs(del_).max() < 5 * P.los_elevation_sigma_deg
    assert abs(np.median(daz)) < 0.5 and abs(np.median(del_)) < 0.6
    # NLoS readings run long.
    assert np.median(uwb.range_m[nlos] - polar[nlos, 0]) > P.nlos_bias_min_m


def test_same_seed_same_files(tmp_path):
    a = make_pets_recording(PETS, tmp_path / "a", 1, np.random.default_rng(3), max_frames=60)
    b = make_pets_recording(PETS, tmp_path / "b", 1, np.random.default_rng(3), max_frames=60)
    c = make_pets_recording(PETS, tmp_path / "c", 1, np.random.default_rng(4), max_frames=60)
    for name in ("uwb.csv", "gt.csv", "tags_gt.csv", "camera.json", "frames.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    assert (a / "uwb.csv").read_bytes() != (c / "uwb.csv").read_bytes()
    assert len(load_recording(a).frames) == 60
    assert GroundTruth.from_csv(a / "gt.csv").frame.max() == 59
    with pytest.raises(ValueError, match="n_tags"):
        make_pets_recording(PETS, tmp_path / "d", 9, np.random.default_rng(0))
    with pytest.raises(FileNotFoundError):
        make_pets_recording(tmp_path, tmp_path / "e", 1, np.random.default_rng(0))


def _decoded(path: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img)
    cap.release()
    return out


@pytest.mark.skipif(not MODEL.is_file(), reason=f"YOLOX-Nano model not found at {MODEL}")
def test_short_clip_runs_end_to_end_with_the_detector(tmp_path, monkeypatch):
    """The pipeline's single-decode video path (frames kept in memory) writes the same
    masked video as ``masking.render_masked`` with the same masker and the background the
    run wrote, and so does its fallback (over budget)."""
    from optincam import pipeline
    from optincam.config import RunConfig
    from optincam.masking import render_masked
    from optincam.masking.stage import make_masker

    rec = make_pets_recording(PETS, tmp_path / "rec", 2, np.random.default_rng(0),
                              max_frames=30)
    res = pipeline.run_recording(rec, rec / "calibration_true.json", tmp_path / "run",
                                 online=True, detector_path="yolox_nano")
    s = res.summary
    assert s["counts"]["frames"] == 30 and s["counts"]["tracklets"] > 0
    assert set(s["timings_s"]) >= {"uwb_tracking", "person_tracking", "matching", "masking"}
    assert set(s["stage_details_s"]) >= {"detect_s", "decode_wait_s", "track_s", "ground_s"}
    assert s["video"]["frames_in_memory"] == 1 and s["video"]["frames_written"] == 30
    ours = _decoded(tmp_path / "run" / "masked.mp4")
    assert len(ours) == 30
    render_masked(rec / "video.avi", load_recording(rec).frames,
                  res.identities, tmp_path / "ref" / "masked.mp4",
                  background=tmp_path / "run" / "background.png",
                  masker=make_masker(RunConfig()))
    ref = _decoded(tmp_path / "ref" / "masked.mp4")
    assert all(np.array_equal(a, b) for a, b in zip(ours, ref, strict=True))
    assert (tmp_path / "run" / "masked_frames.csv").read_text() == \
        (tmp_path / "ref" / "masked_frames.csv").read_text()

    from optincam.vision import video

    monkeypatch.setattr(video, "FRAME_CACHE_MAX_BYTES", 0)
    res2 = pipeline.run_recording(rec, rec / "calibration_true.json", tmp_path / "run2",
                                  online=True, detector_path="yolox_nano")
    assert res2.summary["video"]["frames_in_memory"] == 0
    again = _decoded(tmp_path / "run2" / "masked.mp4")
    assert all(np.array_equal(a, b) for a, b in zip(again, ref, strict=True))
