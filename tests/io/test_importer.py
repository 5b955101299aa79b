"""``optincam import-video``: your own video, UWB log and camera -> a recording folder."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.io import InputFileError
from optincam.io.importer import check_frame_times, import_video, read_video_times
from optincam.io.recording import load_recording

W, H = 64, 48
#: irregular presentation times (ms) of a variable-frame-rate video: gaps of 1 to 250 ms
VFR_PTS_MS = [0, 33, 66, 100, 350, 383, 400, 401, 433, 700, 733, 766, 800, 1050, 1083,
              1116, 1117, 1150, 1400, 1650]

# a Qorvo DWM3001CDK CLI log (the fixture of tests/io/test_devices_text.py)
QORVO_LOG = (
    "FiRa Session Parameters: {\r\nSESSION_ID: 42,\r\nCHANNEL_NUMBER: 9,\r\n"
    "RANGING_DURATION [ms]: 200,\r\nSLOTS_PER_RR: 25\r\n}\r\nok\r\n"
    'SESSION_INFO_NTF: {session_handle=1, sequence_number=39, block_index=1, '
    'n_measurements=2\r\n\r [mac_address=0x0001, status="SUCCESS", distance[cm]=71, '
    'loc_az_pdoa=-3.51, loc_az=12.30, loc_el_pdoa=1.02, loc_el=-4.10, rmt_az=5.00, '
    'RSSI[dBm]=-62.5];\r\n\r [mac_address=0x000a, status="RX_TIMEOUT"]}\r\n'
    'SESSION_INFO_NTF: {session_handle=1, sequence_number=40, block_index=2, '
    'n_measurements=1 [mac_address=0x0001, status="SUCCESS", distance[cm]=250]}\r\n')


def write_vfr_video(path: Path, pts_ms: list[int] = VFR_PTS_MS) -> Path:
    """A video with the given presentation times (time base 1/1000 s), made with PyAV."""
    import av

    with av.open(str(path), "w") as out:
        s = out.add_stream("mpeg4")
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        s.time_base = s.codec_context.time_base = Fraction(1, 1000)
        for i, p in enumerate(pts_ms):
            img = np.full((H, W, 3), (7 * i) % 255, np.uint8)
            f = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuv420p")
            f.pts, f.time_base = p, Fraction(1, 1000)
            for pk in s.encode(f):
                out.mux(pk)
        for pk in s.encode():
            out.mux(pk)
    return path


def write_cfr_video(path: Path, n: int = 12, fps: float = 25.0) -> Path:
    """A constant-rate mp4, made with OpenCV."""
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (W, H))
    assert w.isOpened()
    for i in range(n):
        w.write(np.full((H, W, 3), 10 * i, np.uint8))
    w.release()
    return path


def write_camera(path: Path, size: tuple[int, int] = (W, H)) -> Path:
    path.write_text(json.dumps({
        "image_size": list(size), "K": [[50.0, 0, size[0] / 2], [0, 50.0, size[1] / 2],
                                        [0, 0, 1]],
        "dist": [0, 0, 0, 0, 0], "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "t": [0, 1.5, 0]}))
    return path


def write_uwb(path: Path, t: tuple[float, ...] = (0.0, 0.5, 1.0)) -> Path:
    path.write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg\n" + "".join(
        f"{v},A,2.0,10.0,-5.0\n" for v in t))
    return path


@pytest.fixture
def inputs(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    return {"video": write_vfr_video(src / "clip.mkv"), "uwb": write_uwb(src / "uwb.csv"),
            "camera": write_camera(src / "camera.json")}


def test_vfr_frame_times_are_the_containers_pts_times(tmp_path, inputs, capsys):
    out = tmp_path / "rec"
    assert main(["import-video", str(inputs["video"]), "--uwb", str(inputs["uwb"]),
                 "--camera", str(inputs["camera"]), "--out", str(out), "--quiet"]) == 0
    assert "imported 20 frames (64x48" in capsys.readouterr().out
    rec = load_recording(out)
    assert rec.frames.frame.tolist() == list(range(20))
    np.testing.assert_allclose(rec.frames.t_s, np.array(VFR_PTS_MS) / 1000, atol=1e-9)
    video = out / "video.mkv"
    assert video.is_symlink() and video.resolve() == inputs["video"].resolve()
    assert rec.video_path == video
    assert (out / "uwb.csv").read_bytes() == inputs["uwb"].read_bytes()
    assert (out / "camera.json").read_bytes() == inputs["camera"].read_bytes()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


@pytest.mark.parametrize("flag, value, expect", [
    ("--clock-offset", 1.25, np.array(VFR_PTS_MS) / 1000 - 1.25),  # t_camera = t_uwb + S
    ("--t0", 100.0, np.array(VFR_PTS_MS) / 1000 + 100.0),  # first frame at UWB time 100
])
def test_clock_offset_and_t0_move_the_video_onto_the_uwb_clock(tmp_path, inputs, flag,
                                                               value, expect):
    out = tmp_path / "rec"
    assert main(["import-video", str(inputs["video"]), "--uwb", str(inputs["uwb"]),
                 "--camera", str(inputs["camera"]), "--out", str(out), "--quiet", flag,
                 str(value)]) == 0
    np.testing.assert_allclose(load_recording(out).frames.t_s, expect, atol=1e-9)


def test_constant_rate_mp4_from_opencv_and_copy(tmp_path, inputs):
    video = write_cfr_video(tmp_path / "src" / "CLIP.MP4")
    r = import_video(video, inputs["uwb"], inputs["camera"], tmp_path / "rec", copy=True)
    np.testing.assert_allclose(r.recording.frames.t_s, np.arange(12) / 25.0, atol=1e-9)
    copied = tmp_path / "rec" / "video.mp4"
    assert not copied.is_symlink() and copied.read_bytes() == video.read_bytes()
    assert not r.linked and r.warnings == []


def test_camera_of_the_wrong_size_is_refused_naming_camera_json(tmp_path, inputs, capsys):
    cam = write_camera(tmp_path / "src" / "camera_hd.json", (1280, 720))
    out = tmp_path / "rec"
    with pytest.raises(InputFileError) as e:
        import_video(inputs["video"], inputs["uwb"], cam, out)
    assert e.value.path == cam and "1280x720" in str(e.value) and "64x48" in str(e.value)
    assert main(["import-video", str(inputs["video"]), "--uwb", str(inputs["uwb"]),
                 "--camera", str(cam), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{cam}: image_size is 1280x720" in err
    assert not out.exists() and list((tmp_path).glob(".rec*")) == []


def test_uwb_device_log_is_converted(tmp_path, inputs):
    log = tmp_path / "src" / "qorvo.log"
    log.write_bytes(QORVO_LOG.encode())
    out = tmp_path / "rec"
    assert main(["import-video", str(inputs["video"]), "--uwb", str(log), "--uwb-format",
                 "qorvo-cli", "--camera", str(inputs["camera"]), "--out", str(out),
                 "--quiet"]) == 0
    uwb = load_recording(out).uwb
    assert uwb.tag_id.tolist() == ["0x0001", "0x000A", "0x0001"]
    assert uwb.t_s.tolist() == pytest.approx([0.2, 0.2, 0.4])  # block_index x 200 ms
    assert uwb.failed.tolist() == [False, True, False]
    assert uwb.range_m[0] == pytest.approx(0.71)


def test_bad_device_log_leaves_nothing(tmp_path, inputs, capsys):
    log = tmp_path / "src" / "qorvo.log"
    log.write_bytes(QORVO_LOG.replace("distance[cm]=250", "distance[cm]=2x0").encode())
    assert main(["import-video", str(inputs["video"]), "--uwb", str(log), "--uwb-format",
                 "qorvo-cli", "--camera", str(inputs["camera"]), "--out",
                 str(tmp_path / "rec"), "--quiet"]) == 2
    assert str(log) in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def test_bad_uwb_csv_and_detections_are_named(tmp_path, inputs):
    bad = tmp_path / "src" / "bad_uwb.csv"
    bad.write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg\n0.1,A,-1,0,0\n")
    with pytest.raises(InputFileError, match=r"bad_uwb.csv:2: column 'range_m'"):
        import_video(inputs["video"], bad, inputs["camera"], tmp_path / "rec")
    det = tmp_path / "src" / "det.csv"
    det.write_text("frame,class,x1,y1,x2,y2,score\n20,person,1,1,10,20,0.9\n")
    with pytest.raises(InputFileError, match=r"det.csv: detections refer to frame 20"):
        import_video(inputs["video"], inputs["uwb"], inputs["camera"], tmp_path / "rec",
                     detections=det)
    assert not (tmp_path / "rec").exists()


def test_existing_folder_refused_unless_force(tmp_path, inputs):
    out = tmp_path / "rec"
    out.mkdir()
    import_video(inputs["video"], inputs["uwb"], inputs["camera"], out)  # empty: fine
    (out / "note.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty.*--force"):
        import_video(inputs["video"], inputs["uwb"], inputs["camera"], out)
    r = import_video(inputs["video"], inputs["uwb"], inputs["camera"], out, force=True,
                     t0_s=5.0)
    assert not (out / "note.txt").exists() and r.recording.frames.t_s[0] == 5.0
    assert r.warnings and "no UWB reading falls within" in r.warnings[0]
    # an input inside the folder would be deleted by replacing it: refused even with force
    with pytest.raises(ValueError, match="inside the output folder"):
        import_video(inputs["video"], out / "uwb.csv", inputs["camera"], out, force=True)
    # (its video is a link to the source, outside: importing that is fine)
    import_video(out / "video.mkv", inputs["uwb"], inputs["camera"], out, force=True)
    with pytest.raises(ValueError, match="not both"):
        import_video(inputs["video"], inputs["uwb"], inputs["camera"], tmp_path / "x",
                     t0_s=1.0, clock_offset_s=1.0)


def test_broken_or_missing_times_are_errors_naming_the_frame():
    assert check_frame_times("v.mkv", [0.0, 0.1, 0.25]).tolist() == [0.0, 0.1, 0.25]
    with pytest.raises(InputFileError, match=r"v.mkv: frame 2: presentation time 0.100000 "
                                             r"s repeats frame 1's.*--fps"):
        check_frame_times("v.mkv", [0.0, 0.1, 0.1])
    with pytest.raises(InputFileError, match=r"frame 3: .* goes back from frame 2's"):
        check_frame_times("v.mkv", [0.0, 0.1, 0.2, 0.15])
    with pytest.raises(InputFileError, match=r"frame 0 has no presentation time"):
        check_frame_times("v.mkv", [None, 0.1])


def test_fps_overrides_the_container_and_unknown_suffix_is_refused(tmp_path, inputs):
    t = read_video_times(inputs["video"], fps=10.0)
    assert t.size == (W, H) and t.t_s.tolist() == pytest.approx(np.arange(20) / 10)
    raw = tmp_path / "src" / "clip.h264"
    raw.write_bytes(b"\0\0\0\1")
    with pytest.raises(InputFileError, match=r"clip.h264: suffix '.h264'.*ffmpeg -i"):
        import_video(raw, inputs["uwb"], inputs["camera"], tmp_path / "rec")
    junk = tmp_path / "src" / "junk.mp4"
    junk.write_bytes(b"not a video")
    with pytest.raises(InputFileError, match=r"junk.mp4: PyAV cannot open"):
        import_video(junk, inputs["uwb"], inputs["camera"], tmp_path / "rec")


def test_run_on_an_imported_simulation_gives_the_same_identities(tmp_path):
    sim = tmp_path / "sim"
    assert main(["simulate", "--out", str(sim), "--people", "3", "--seconds", "5"]) == 0
    imp = tmp_path / "imported"
    assert main(["import-video", str(sim / "video.mp4"), "--uwb", str(sim / "uwb.csv"),
                 "--camera", str(sim / "camera.json"), "--detections",
                 str(sim / "detections.csv"), "--out", str(imp), "--quiet"]) == 0
    np.testing.assert_allclose(load_recording(imp).frames.t_s,
                               load_recording(sim).frames.t_s, atol=1e-9)
    calib = str(sim / "calibration_true.json")
    for rec, run in ((sim, tmp_path / "run_sim"), (imp, tmp_path / "run_imp")):
        assert main(["run", str(rec), "--calibration", calib, "--out", str(run),
                     "--no-video", "--quiet"]) == 0
    a = (tmp_path / "run_sim" / "identities.csv").read_text()
    b = (tmp_path / "run_imp" / "identities.csv").read_text()
    assert a == b and len(a.splitlines()) > 1
