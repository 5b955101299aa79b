"""camera.json, calibration.json and recording folders."""

from __future__ import annotations

import json

import numpy as np
import pytest

from optincam.geometry import AnchorPose, CameraModel
from optincam.io import InputFileError
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording

CAM = {"image_size": [640, 480], "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
       "dist": [0.01, 0, 0, 0, 0], "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "t": [0, 2, 5]}


def test_camera_json_round_trip(tmp_path):
    p = tmp_path / "camera.json"
    p.write_text(json.dumps(CAM))
    cam = CameraModel.from_json(p)
    assert cam.image_size == (640, 480) and cam.fx == 500
    cam2 = CameraModel.from_json(cam.to_json(tmp_path / "c2.json"))
    np.testing.assert_allclose(cam2.R, cam.R)


@pytest.mark.parametrize("change, fragment", [
    ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, 2]]}, "'R' is not a rotation matrix"),
    ({"R": [[1, 0, 0], [0, 1, 0], [0, 0, -1]]}, "reflection"),
    ({"K": [[500, 0], [0, 500]]}, "'K' must have shape"),
    ({"t": [0, "a", 1]}, "must hold numbers only"),
    ({"dist": [0, 0, 0]}, "'dist' must have 4 or 5 values"),
])
def test_camera_json_rejects_bad_values(tmp_path, change, fragment):
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({**CAM, **change}))
    with pytest.raises(InputFileError) as e:
        CameraModel.from_json(p)
    assert fragment in str(e.value) and str(p) in str(e.value)


def test_camera_json_missing_key_and_bad_json(tmp_path):
    p = tmp_path / "camera.json"
    p.write_text(json.dumps({k: v for k, v in CAM.items() if k != "t"}))
    with pytest.raises(InputFileError, match="missing key 't'"):
        CameraModel.from_json(p)
    p.write_text('{"K": [1,\n 2,,]}')
    with pytest.raises(InputFileError) as e:
        CameraModel.from_json(p)
    assert e.value.line == 2


def calibration_dict() -> dict:
    return {"version": 1, "camera": CAM,
            "anchor": {"position_m": [0.5, -3, 2.5], "rotation": np.eye(3).tolist()}}


def test_calibration_defaults_and_round_trip(tmp_path):
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(calibration_dict()))
    c = Calibration.from_json(p)
    assert c.matching.c_th == 1.5 and c.ukf.velocity_var == 4.0 and c.nlos_model is None
    (tmp_path / "models").mkdir()
    c2 = c.with_(nlos_model=tmp_path / "models" / "nlos.json", tag_height_m=1.17)
    out = c2.to_json(tmp_path / "calibration2.json")
    raw = json.loads(out.read_text())
    assert raw["nlos_model"] == "models/nlos.json"  # relative to the calibration file
    c3 = Calibration.from_json(out)
    assert c3.nlos_model == (tmp_path / "models" / "nlos.json").resolve()
    assert c3.tag_height_m == 1.17
    np.testing.assert_allclose(c3.anchor.position_m, [0.5, -3, 2.5])


@pytest.mark.parametrize("change, fragment", [
    ({"version": 2}, "unsupported calibration version"),
    ({"anchor": {"position_m": [0, 0], "rotation": np.eye(3).tolist()}}, "position_m"),
    ({"anchor": {"position_m": [0, 0, 0], "rotation": (2 * np.eye(3)).tolist()}},
     "not a rotation"),
    ({"tag_height_m": -1}, "tag_height_m"),
    ({"ukf": {"R_los": [1, 2]}}, "R_los"),
    ({"matching": {"c_th": 0}}, "c_th"),
    ({"nlos_model": 5}, "nlos_model"),
])
def test_calibration_rejects_bad_values(tmp_path, change, fragment):
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps({**calibration_dict(), **change}))
    with pytest.raises(InputFileError) as e:
        Calibration.from_json(p)
    assert fragment in str(e.value) and str(p) in str(e.value)


def test_calibration_missing_anchor(tmp_path):
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps({"camera": CAM}))
    with pytest.raises(InputFileError, match="missing key 'anchor'"):
        Calibration.from_json(p)


def test_recording_needs_video_or_detections(tmp_path):
    (tmp_path / "uwb.csv").write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg\n0,a,1,0,0\n")
    (tmp_path / "frames.csv").write_text("frame,t_s\n0,0\n1,0.1\n")
    (tmp_path / "camera.json").write_text(json.dumps(CAM))
    with pytest.raises(InputFileError, match="neither a video"):
        load_recording(tmp_path)
    (tmp_path / "detections.csv").write_text("frame,class,x1,y1,x2,y2,score\n"
                                             "5,person,1,1,2,2,0.5\n")
    with pytest.raises(InputFileError, match="beyond the last frame"):
        load_recording(tmp_path)
    (tmp_path / "detections.csv").write_text("frame,class,x1,y1,x2,y2,score\n"
                                             "1,person,1,1,2,2,0.5\n")
    rec = load_recording(tmp_path)
    assert rec.video_path is None and len(rec.detections) == 1 and rec.gt_path is None
    with pytest.raises(InputFileError, match="no video"):
        load_recording(tmp_path, need_video=True)


def test_anchor_pose_rejects_non_rotation():
    with pytest.raises(ValueError, match="rotation"):
        AnchorPose(np.zeros(3), np.diag([1.0, 1.0, -1.0]))



def test_the_nlos_range_bias_key_round_trips_and_is_checked(tmp_path):
    # optional: absent means 0 (the paper's filter) and is not written; a negative bias
    # (an NLoS path arriving early) is an error naming the key and the file
    from optincam.io.calibration import UkfNoise

    p = tmp_path / "calibration.json"
    p.write_text(json.dumps(calibration_dict()))
    c = Calibration.from_json(p)
    assert c.ukf.nlos_range_bias_m == 0.0
    assert "nlos_range_bias_m" not in json.loads(c.to_json(tmp_path / "a.json").read_text())["ukf"]
    out = c.with_(ukf=UkfNoise(nlos_range_bias_m=0.34)).to_json(tmp_path / "b.json")
    assert Calibration.from_json(out).ukf.nlos_range_bias_m == 0.34
    p.write_text(json.dumps({**calibration_dict(), "ukf": {"nlos_range_bias_m": -0.1}}))
    with pytest.raises(InputFileError) as e:
        Calibration.from_json(p)
    assert "nlos_range_bias_m" in str(e.value) and str(p) in str(e.value)
