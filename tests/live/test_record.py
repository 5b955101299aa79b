"""``optincam record``: a camera and a device into a recording folder that ``calibrate``
and ``run`` read; what it took is what the folder holds."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.io.recording import load_recording
from optincam.sim import SceneConfig, simulate


@pytest.fixture(scope="module")
def walk(tmp_path_factory):
    folder = tmp_path_factory.mktemp("record") / "scene"
    sc = simulate(SceneConfig(n_people=1, n_tags=1, duration_s=4.0), np.random.default_rng(2))
    sc.write(folder, person_ids=False)
    return folder


def test_a_replayed_walk_becomes_the_same_recording(walk, tmp_path):
    out = tmp_path / "rec"
    assert main(["record", "--camera", str(walk / "video.mp4"), "--uwb",
                 str(walk / "uwb.csv"), "--camera-model", str(walk / "camera.json"),
                 "--out", str(out), "--pace", "none"]) == 0
    got, ref = load_recording(out, need_video=True), load_recording(walk)
    np.testing.assert_allclose(got.frames.t_s, ref.frames.t_s, atol=1e-6)
    # every reading up to the last frame's time, as the device delivered it
    last = ref.frames.t_s[-1]
    keep = ref.uwb.t_s <= last + 1e-9
    np.testing.assert_allclose(got.uwb.t_s, ref.uwb.t_s[keep])
    np.testing.assert_allclose(got.uwb.range_m, ref.uwb.range_m[keep], equal_nan=True)
    assert got.uwb.tag_id.tolist() == ref.uwb.tag_id[keep].tolist()
    assert not (tmp_path / "rec.partial").exists()
    # an existing folder is kept unless --force
    assert main(["record", "--camera", str(walk / "video.mp4"), "--uwb",
                 str(walk / "uwb.csv"), "--camera-model", str(walk / "camera.json"),
                 "--out", str(out), "--pace", "none"]) == 2


def test_a_camera_model_of_another_size_is_refused(walk, tmp_path, capsys):
    import json

    cam = json.loads((walk / "camera.json").read_text())
    cam["image_size"] = [640, 480]
    (tmp_path / "cam.json").write_text(json.dumps(cam))
    assert main(["record", "--camera", str(walk / "video.mp4"), "--uwb",
                 str(walk / "uwb.csv"), "--camera-model", str(tmp_path / "cam.json"),
                 "--out", str(tmp_path / "rec"), "--pace", "none"]) == 2
    assert "960x540" in capsys.readouterr().err
    assert not (tmp_path / "rec").exists()
