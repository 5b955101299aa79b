"""The command line end to end on a small simulated scene: simulate, run, evaluate."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from optincam.cli.main import main
from optincam.config import RunConfig
from optincam.io.recording import load_recording
from optincam.io.tables import Identities, TagTracks, Tracklets
from optincam.pipeline import person_tracker_config, tracker_uses_looks
from optincam.vision.tracking import track_detections


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    assert main(["simulate", "--out", str(out), "--people", "6", "--tags", "2",
                 "--seconds", "12", "--seed", "3"]) == 0
    return out


def _smoothed_max_eig(tags: TagTracks) -> np.ndarray:
    """(N,) largest eigenvalue of each row's smoothed ground covariance (NaN: none)."""
    xx, xy, yy = (np.asarray(tags.extra[k], float)
                  for k in ("cov_smooth_xx", "cov_smooth_xy", "cov_smooth_yy"))
    return 0.5 * (xx + yy) + np.sqrt(0.25 * (xx - yy) ** 2 + xy**2)


def test_run_and_evaluate_write_every_output(recording, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(run), "--quiet"]) == 0
    for name in ("tag_tracks.csv", "tracklets.csv", "identities.csv", "masked.mp4", "run.json"):
        assert (run / name).is_file(), name
    summary = json.loads((run / "run.json").read_text())
    assert set(summary["timings_s"]) >= {"uwb_tracking", "person_tracking", "matching",
                                         "masking", "total"}
    assert summary["config"]["online"]["delay_s"] == 0.0
    import numpy  # the versions of the packages the figures depend on
    assert summary["packages"]["numpy"] == numpy.__version__
    assert set(summary["inputs_sha256"]) >= {"uwb.csv", "frames.csv", "camera.json",
                                            "calibration_true.json"}
    ids = Identities.from_csv(run / "identities.csv")
    tracklets = Tracklets.from_csv(run / "tracklets.csv")
    tags = TagTracks.from_csv(run / "tag_tracks.csv")
    assert len(ids) == len(tracklets) and tags.tag_ids == ["tag0", "tag1"]
    # identities name only real tags
    assert set(ids.tag_id.tolist()) <= {"", "tag0", "tag1"}
    # run.json says why rows were masked and how often each tag was too uncertain
    reasons, counts = np.unique(ids.extra["mask_reason"][ids.tag_id == ""].astype(str),
                                return_counts=True)
    assert summary["counts"]["masked_rows_by_reason"] == dict(
        zip(reasons.tolist(), counts.tolist(), strict=True))
    eig = _smoothed_max_eig(tags)
    u_th = summary["calibration"]["matching"]["u_th"]
    for tag_id, frac in summary["counts"]["tag_states_uncertain_fraction"].items():
        e = eig[(tags.tag_id == tag_id) & np.isfinite(eig)]
        assert frac == pytest.approx(np.mean(e > u_th), abs=1e-4)
    # offline with a video: the tracker's fragments were re-linked by appearance; every
    # fragment lies under one track, and a track's fragments follow one another
    assert isinstance(summary["counts"]["fragment_links"], int)
    assert summary["counts"]["tracker_looks"] is False  # offline: off by default
    assert {"appearance", "linking", "appearance_check"} <= set(summary["timings_s"])
    frag = np.asarray(tracklets.extra["fragment_id"], float).astype(int)
    assert summary["counts"]["fragment_links"] == len(np.unique(frag)) - len(
        tracklets.track_ids)
    for f in np.unique(frag):
        assert len(np.unique(tracklets.track_id[frag == f])) == 1
    for tid in tracklets.track_ids:
        r = tracklets.track_id == tid
        frames = tracklets.frame[r]
        assert len(np.unique(frames)) == len(frames)  # no two rows in one frame
        fr = frag[r][np.argsort(frames, kind="stable")]
        assert len(np.unique(fr)) == 1 + int(np.count_nonzero(np.diff(fr)))  # contiguous
    cap = cv2.VideoCapture(str(run / "masked.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert n == summary["counts"]["frames"]

    assert main(["evaluate", str(run), "--gt", str(recording / "gt.csv")]) == 0
    ev = json.loads((run / "evaluation.json").read_text())
    ident = ev["identification"]
    assert 0.0 <= ident["recall"] <= ident["recall_ceiling"] <= 1.0
    assert set(ident["per_tag"]) == {"tag0", "tag1"}
    assert (run / "evaluation.png").is_file()
    out = capsys.readouterr().out
    assert f"recall {ident['recall']:.3f}" in out
    assert f"the most any matcher could reveal: {ident['recall_ceiling']:.3f}" in out


def test_run_json_counts_a_tag_too_uncertain_to_check_anyone(recording, tmp_path):
    # the same recording with a tiny u_th: the tag states are mostly "too uncertain",
    # nobody can be checked against them by the assignment with its rules (u_th is its
    # and the paper's threshold), and run.json says so
    cal = json.loads((recording / "calibration_true.json").read_text())
    cal["matching"]["u_th"] = 0.01
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(cal))
    assert cal["nlos_model"] is None  # nothing to copy beside the new file
    run = tmp_path / "run"
    assert main(["run", str(recording), "--calibration", str(path), "--out", str(run),
                 "--no-video", "--quiet", "--matcher", "rules"]) == 0
    counts = json.loads((run / "run.json").read_text())["counts"]
    tags = TagTracks.from_csv(run / "tag_tracks.csv")
    eig = _smoothed_max_eig(tags)
    for tag_id in ("tag0", "tag1"):
        e = eig[(tags.tag_id == tag_id) & np.isfinite(eig)]
        assert counts["tag_states_uncertain_fraction"][tag_id] == pytest.approx(
            np.mean(e > 0.01), abs=1e-4)
        assert counts["tag_states_uncertain_fraction"][tag_id] > 0.5
    assert counts["revealed_rows"] == 0
    assert counts["masked_rows_by_reason"] == {"unassigned": counts["identity_rows"]}


def test_online_run_is_causal_and_writes_outputs(recording, tmp_path):
    run = tmp_path / "online"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(run), "--online",
                 "--no-video", "--quiet"]) == 0
    summary = json.loads((run / "run.json").read_text())
    assert summary["mode"] == "online" and not (run / "masked.mp4").exists()
    # the video is there (not written): the causal linking and appearance check run
    assert isinstance(summary["counts"]["fragment_links"], int)
    assert {"linking", "appearance_check"} <= set(summary["timings_s"])


def test_bad_inputs_give_a_message_and_exit_2(recording, tmp_path, capsys):
    assert main(["run", str(tmp_path / "missing"), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(tmp_path / "o")]) == 2
    assert "recording folder not found" in capsys.readouterr().err
    bad = tmp_path / "calibration.json"
    bad.write_text('{"camera": {}}')
    assert main(["run", str(recording), "--calibration", str(bad), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "missing key" in err
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(tmp_path / "o"),
                 "--online", "--delay", "-1"]) == 2
    capsys.readouterr()
    # a delay beyond half the window would leave a frame little or none of its past
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(tmp_path / "o"),
                 "--online", "--delay", "15"]) == 2
    assert "window_s" in capsys.readouterr().err and not (tmp_path / "o").exists()
    assert main(["simulate", "--out", str(tmp_path / "s"), "--people", "2", "--tags", "3"]) == 2
    # a folder that already holds a recording is not overwritten without --force
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "uwb.csv").write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg\n")
    capsys.readouterr()
    assert main(["simulate", "--out", str(mine), "--people", "2", "--tags", "1",
                 "--seconds", "2", "--no-video"]) == 2
    assert "already holds a recording" in capsys.readouterr().err
    assert (mine / "uwb.csv").read_text() == "t_s,tag_id,range_m,azimuth_deg,elevation_deg\n"
    assert not (mine / "frames.csv").exists()
    assert main(["simulate", "--out", str(mine), "--people", "2", "--tags", "1",
                 "--seconds", "2", "--no-video", "--force"]) == 0
    assert (mine / "frames.csv").exists()


def test_run_output_does_not_clobber_inputs_on_error(recording, tmp_path):
    # A malformed uwb.csv in a copy of the recording: the run fails before writing anything.
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    lines = (rec / "uwb.csv").read_text().splitlines()
    lines[5] = lines[5].replace(lines[5].split(",")[0], "oops", 1)
    (rec / "uwb.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    out.mkdir()
    (out / "identities.csv").write_text("keep me\n")
    assert main(["run", str(rec), "--calibration", str(rec / "calibration_true.json"),
                 "--out", str(out), "--quiet"]) == 2
    assert (out / "identities.csv").read_text() == "keep me\n"


def test_a_video_of_another_size_than_the_camera_is_refused(recording, tmp_path, capsys):
    """Detections and calibration are in the camera's pixels: a video of another size
    would have its boxes mask and reveal the wrong places. Refused, nothing written."""
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    cap = cv2.VideoCapture(str(recording / "video.mp4"))
    ok, img = cap.read()
    cap.release()
    h, w = img.shape[:2]
    out_v = cv2.VideoWriter(str(rec / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10,
                            (w // 2, h // 2))
    out_v.write(cv2.resize(img, (w // 2, h // 2)))
    out_v.release()
    out = tmp_path / "out"
    assert main(["run", str(rec), "--calibration", str(rec / "calibration_true.json"),
                 "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "video.mp4" in err and f"{w // 2}x{h // 2}" in err and f"{w}x{h}" in err
    assert not out.exists()


def test_a_run_leaves_no_output_of_an_earlier_run_and_a_failed_one_changes_nothing(
        recording, tmp_path):
    """A run without the video after one with it: the earlier masked video (of an earlier
    consent) is removed, the user's own files in the folder are kept; a run that fails
    (a missing detector) leaves the folder exactly as it was."""
    out = tmp_path / "out"
    cal = str(recording / "calibration_true.json")
    assert main(["run", str(recording), "--calibration", cal, "--out", str(out),
                 "--quiet"]) == 0
    assert (out / "masked.mp4").exists()
    (out / "notes.txt").write_text("mine\n")
    assert main(["evaluate", str(out), "--gt", str(recording / "gt.csv")]) == 0
    assert (out / "evaluation.json").exists()
    assert main(["run", str(recording), "--calibration", cal, "--out", str(out),
                 "--quiet", "--no-video"]) == 0
    assert not (out / "masked.mp4").exists() and not (out / "masked_frames.csv").exists()
    assert not (out / "evaluation.json").exists()  # it was about the earlier run
    assert (out / "notes.txt").read_text() == "mine\n"
    before = {f.name: f.read_bytes() for f in out.iterdir()}
    assert main(["run", str(recording), "--calibration", cal, "--out", str(out), "--quiet",
                 "--detector", str(tmp_path / "missing.onnx")]) == 2
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    assert main(["run", str(recording), "--calibration", cal, "--out", str(tmp_path / "o3"),
                 "--quiet", "--detector", str(tmp_path / "missing.onnx")]) == 2
    assert not (tmp_path / "o3").exists()  # a failed run into a new folder leaves none
    assert main(["run", str(recording), "--calibration", cal, "--out",
                 str(out / "notes.txt"), "--quiet"]) == 2
    assert main(["run", str(recording), "--calibration", cal, "--out", str(tmp_path / "o2"),
                 "--quiet", "--delay", "0.5"]) == 2  # a delay without --online
    assert not (tmp_path / "o2").exists()


def test_masked_video_hides_unrevealed_people(recording, tmp_path):
    """Every pixel outside the revealed boxes of the opt-in video is background."""
    run = tmp_path / "run"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(run), "--quiet"]) == 0
    ids = Identities.from_csv(run / "identities.csv")
    frames = _video(run / "masked.mp4")
    bg = np.median(np.stack(frames[::3]), axis=0)
    for i in range(0, len(frames), 10):
        mask = np.ones(frames[i].shape[:2], bool)
        for b in ids.xyxy[(ids.frame == i) & ids.revealed]:
            x1, y1, x2, y2 = b
            w, h = x2 - x1, y2 - y1
            mask[max(int(y1 - 0.1 * h - 8), 0):int(y2 + 0.1 * h + 8),
                 max(int(x1 - 0.1 * w - 8), 0):int(x2 + 0.1 * w + 8)] = False
        # lossy mp4: compare with a tolerance; people would differ by far more
        diff = np.abs(frames[i] - bg)[mask]
        assert np.percentile(diff, 99.9) < 40


@pytest.mark.parametrize("online", [False, True])
def test_appearance_can_be_turned_off(recording, tmp_path, online):
    """``appearance_off.json`` turns every use of the video's colours off, online too
    (where the tracker's looks and linking are on by default): the tracks are those of
    motion alone, nothing re-linked, no appearance stage."""
    off = Path(__file__).resolve().parents[2] / "benchmarks" / "configs" / "appearance_off.json"
    run = tmp_path / "run"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(run), "--no-video",
                 "--config", str(off), "--quiet"] + (["--online"] if online else [])) == 0
    summary = json.loads((run / "run.json").read_text())
    assert summary["counts"]["fragment_links"] is None
    assert not {"appearance", "linking", "appearance_check"} & set(summary["timings_s"])
    tracklets = Tracklets.from_csv(run / "tracklets.csv")
    assert "fragment_id" not in tracklets.extra
    # the tracker used motion alone: the tracks of the detections without any video
    assert summary["counts"]["tracker_looks"] is False
    rec = load_recording(recording)
    motion = track_detections(rec.detections, rec.frames,
                              person_tracker_config(RunConfig(), online))
    order = np.lexsort((motion.track_id, motion.frame))
    np.testing.assert_array_equal(tracklets.track_id, motion.track_id[order])
    np.testing.assert_array_equal(tracklets.frame, motion.frame[order])


def test_the_tracker_uses_the_looks_online_and_offline_only_when_asked(recording):
    rec = load_recording(recording)
    assert tracker_uses_looks(rec, RunConfig(), online=True)
    assert not tracker_uses_looks(rec, RunConfig(), online=False)
    on = RunConfig.from_json(Path(__file__).resolve().parents[2] / "benchmarks" / "configs"
                             / "tracker_looks_offline.json")
    assert tracker_uses_looks(rec, on, online=False)


def _cut_recording(src, dst, n_frames: int):
    """A copy of the recording that ends before frame ``n_frames`` (frames, detections
    and UWB readings cut there; the video file kept whole: only the listed frames are
    read)."""
    import shutil

    shutil.copytree(src, dst)
    t_end = float(np.loadtxt(src / "frames.csv", delimiter=",", skiprows=1)[n_frames, 1])
    for name, keep in (("frames.csv", lambda r: int(r[0]) < n_frames),
                       ("detections.csv", lambda r: int(r[0]) < n_frames),
                       ("uwb.csv", lambda r: float(r[0]) < t_end)):
        lines = (src / name).read_text().splitlines()
        rows = [ln for ln in lines[1:] if keep(ln.split(","))]
        (dst / name).write_text("\n".join([lines[0], *rows]) + "\n")
    return dst


def test_the_whole_online_run_is_causal(tmp_path):
    """Online at delay 1 s, with the video (the tracker's looks, online linking and the
    appearance check all run): every frame of the recording cut at frame 200 that its
    data decide (up to 1 s before the cut) is decided exactly as in the whole recording,
    its revealed rows and reasons included."""
    rec = tmp_path / "rec"
    assert main(["simulate", "--out", str(rec), "--people", "3", "--tags", "1",
                 "--seconds", "30", "--seed", "1"]) == 0
    # the simulator's own noise is too confident for its heavy-tailed NLoS errors (the
    # calibration's CMA-ES inflates it likewise): wider R, so that someone is revealed
    cal = json.loads((rec / "calibration_true.json").read_text())
    for key in ("R_los", "R_nlos"):
        cal["ukf"][key] = [16.0 * v for v in cal["ukf"][key]]
    (tmp_path / "calibration.json").write_text(json.dumps(cal))
    cut = _cut_recording(rec, tmp_path / "cut", 200)
    runs = {}
    for name, folder in (("whole", rec), ("cut", cut)):
        out = tmp_path / f"run_{name}"
        assert main(["run", str(folder), "--calibration", str(tmp_path / "calibration.json"),
                     "--out", str(out), "--online", "--delay", "1", "--no-video",
                     "--quiet"]) == 0
        summary = json.loads((out / "run.json").read_text())
        assert summary["counts"]["tracker_looks"] is True
        # the refined tag stream (fixed-lag smoothed, fed 2 s late) is on by default
        assert summary["config"]["online"]["refine_lag_s"] == 2.0
        assert {"linking", "appearance_check"} <= set(summary["timings_s"])
        runs[name] = Identities.from_csv(out / "identities.csv")
    whole, part = runs["whole"], runs["cut"]
    assert part.frame.max() == 199 and (whole.frame < 200).sum() == len(part)
    early, early_part = whole.frame < 190, part.frame < 190  # 1 s (10 frames) before the cut
    for col in ("frame", "track_id", "tag_id"):
        np.testing.assert_array_equal(getattr(whole, col)[early],
                                      getattr(part, col)[early_part])
    np.testing.assert_array_equal(whole.extra["mask_reason"][early],
                                  part.extra["mask_reason"][early_part])
    # people are shown: the comparison means something
    assert (part.tag_id[early_part] != "").sum() > 20


def test_tag_tracks_csv_has_one_row_per_reading_and_stateless_ones_change_nothing(
        recording, tmp_path):
    """The spec's ``tag_tracks.csv`` holds the filtered state of every UWB reading. A
    duplicate reading, failed rounds before a tag's first state and a tag that only ever
    failed have no state of their own: their rows are there, with empty state cells, and
    the identities are those of the recording without them."""
    import csv
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    with (rec / "uwb.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    fields = list(rows[0])
    first0 = min(float(r["t_s"]) for r in rows if r["tag_id"] == "tag0")
    # a failed round: no range, no angles, no signal features
    failed = {k: "" for k in fields} | {"anchor_id": rows[0]["anchor_id"], "nlos": "0"}
    extra = [dict(rows[7]), dict(rows[40]),  # duplicates
             failed | {"t_s": f"{first0 - 0.3:.6f}", "tag_id": "tag0"},  # before its state
             failed | {"t_s": f"{first0 - 0.1:.6f}", "tag_id": "tag0"},
             failed | {"t_s": "3.0", "tag_id": "tag9"}]  # a tag that only failed
    with (rec / "uwb.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows + extra)
    cal = recording / "calibration_true.json"
    offset = json.loads(cal.read_text()).get("clock_offset_s", 0.0)
    runs = {}
    for name, src in (("plain", recording), ("more", rec)):
        runs[name] = tmp_path / name
        assert main(["run", str(src), "--calibration", str(cal), "--out", str(runs[name]),
                     "--quiet", "--no-video"]) == 0
    tags = TagTracks.from_csv(runs["more"] / "tag_tracks.csv")
    assert len(tags) == len(rows) + len(extra)
    # the same readings (time, tag) as uwb.csv, each once per reading
    want = sorted((round(float(r["t_s"]) + offset, 4), r["tag_id"]) for r in rows + extra)
    assert sorted(zip(np.round(tags.t_s, 4).tolist(), tags.tag_id.tolist(),
                      strict=True)) == want
    assert np.all(np.diff(tags.t_s) >= 0)  # in time order
    plain = TagTracks.from_csv(runs["plain"] / "tag_tracks.csv")
    none = ~tags.has_state
    assert none.sum() == (~plain.has_state).sum() + len(extra)
    assert set(tags.tag_id[none].tolist()) >= {"tag0", "tag9"}
    assert np.isnan(tags.xyz_world_m[none]).all() and np.isnan(tags.cov_xy_m2[none]).all()
    assert (tags.extra["used"][none] == 0).all()
    np.testing.assert_allclose(tags.with_state().xyz_world_m, plain.with_state().xyz_world_m)
    a = Identities.from_csv(runs["plain"] / "identities.csv")
    b = Identities.from_csv(runs["more"] / "identities.csv")
    np.testing.assert_array_equal(a.tag_id, b.tag_id)
    assert "tag9" not in b.tag_id.tolist()
    # run.json counts the tags with states, and names the one without
    counts = json.loads((runs["more"] / "run.json").read_text())["counts"]
    assert counts["tags"] == 2 and counts["tags_without_state"] == ["tag9"]
    assert counts["uwb_readings_without_state"] == none.sum()
    assert set(counts["tag_states_uncertain_fraction"]) == {"tag0", "tag1"}
    # the evaluation of the tag tracks reads the rows with a state only
    errs = {}
    for name in runs:
        assert main(["evaluate", str(runs[name]), "--gt", str(recording / "gt.csv")]) == 0
        errs[name] = json.loads((runs[name] / "evaluation.json").read_text())["tag_tracks"]
    assert np.isfinite(errs["more"]["rmse_m"])
    assert errs["more"]["rmse_m"] == pytest.approx(errs["plain"]["rmse_m"])


def test_a_recording_camera_unlike_the_calibrations_is_named_in_a_warning(
        recording, tmp_path, capsys):
    """The calibration's camera is the one used (the anchor pose was found with it); a
    recording whose ``camera.json`` says otherwise gets a warning naming the file and the
    fields, on stderr and in ``run.json``. The same camera: no warning."""
    import shutil

    cal = str(recording / "calibration_true.json")
    out = tmp_path / "same"
    assert main(["run", str(recording), "--calibration", cal, "--out", str(out), "--quiet",
                 "--no-video"]) == 0
    assert json.loads((out / "run.json").read_text())["warnings"] == []
    assert "warning" not in capsys.readouterr().err
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    cam = json.loads((rec / "camera.json").read_text())
    cam["K"][0][0] *= 1.1
    cam["t"][2] += 0.5
    (rec / "camera.json").write_text(json.dumps(cam))
    out = tmp_path / "moved"
    assert main(["run", str(rec), "--calibration", cal, "--out", str(out), "--quiet",
                 "--no-video"]) == 0
    err = capsys.readouterr().err
    (note,) = json.loads((out / "run.json").read_text())["warnings"]
    assert "camera.json" in note and "K, t" in note and "dist" not in note
    assert note in err


def test_a_video_shorter_than_frames_csv_is_named_in_run_json(recording, tmp_path, capsys):
    """The frames the video lacks are not in masked.mp4; the run says so (stderr and
    run.json's warnings) rather than only through Python's warning machinery."""
    import shutil

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    cap = cv2.VideoCapture(str(recording / "video.mp4"))
    frames = [cap.read()[1] for _ in range(5)]
    cap.release()
    h, w = frames[0].shape[:2]
    out_v = cv2.VideoWriter(str(rec / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (w, h))
    for f in frames:
        out_v.write(f)
    out_v.release()
    out = tmp_path / "out"
    assert main(["run", str(rec), "--calibration", str(rec / "calibration_true.json"),
                 "--out", str(out), "--quiet"]) == 0
    notes = json.loads((out / "run.json").read_text())["warnings"]
    assert any("video ends after 5 frames" in n for n in notes), notes
    assert "video ends after 5 frames" in capsys.readouterr().err


def _video(path):
    """Every frame of a video, as int16 (differences do not wrap)."""
    from optincam.masking.masker import decoded_frames

    return [f.astype(np.int16) for f in decoded_frames(path)]


def test_masking_options_from_the_command_line(recording, tmp_path):
    """--masking box / --style fill / --background IMAGE / --opt-out reach the run: the
    resolved configuration in run.json says so, fill paints every hidden pixel, a given
    background is what hidden pixels show, and opt-out shows the frame where nobody is
    tagged."""
    import json

    cal = str(recording / "calibration_true.json")
    base = ["run", str(recording), "--calibration", cal, "--quiet"]
    assert main(base + ["--out", str(tmp_path / "fill"), "--masking", "box",
                        "--style", "fill"]) == 0
    s = json.loads((tmp_path / "fill" / "run.json").read_text())
    assert s["config"]["masking"]["style"] == "fill" and s["video"]["masking_mode"] == "box"
    assert not (tmp_path / "fill" / "background.png").exists()
    ids = Identities.from_csv(tmp_path / "fill" / "identities.csv")
    frames = _video(tmp_path / "fill" / "masked.mp4")
    empty = [i for i in range(len(frames)) if not ids.revealed[ids.frame == i].any()]
    assert empty, "the scene has no frame without a revealed person"
    assert all(np.abs(frames[i] - 128).max() < 12 for i in empty[:5])  # mid grey, codec

    image = np.zeros_like(frames[0], np.uint8)
    image[:, :, 1] = 200
    cv2.imwrite(str(tmp_path / "green.png"), image)
    assert main(base + ["--out", str(tmp_path / "bg"), "--masking", "box",
                        "--background", str(tmp_path / "green.png")]) == 0
    f = _video(tmp_path / "bg" / "masked.mp4")[empty[0]]
    assert np.abs(f - image.astype(np.int16)).max() < 12

    assert main(base + ["--out", str(tmp_path / "out"), "--opt-out"]) == 0
    s = json.loads((tmp_path / "out" / "run.json").read_text())
    assert s["config"]["masking"]["opt_out"] is True
    original = _video(recording / "video.mp4")
    masked = _video(tmp_path / "out" / "masked.mp4")
    ids = Identities.from_csv(tmp_path / "out" / "identities.csv")
    hide = ids.revealed | (ids.confidence >= 0.01)
    assert hide.any() and not hide.all()
    for i in range(0, len(masked), 10):
        keep = np.ones(masked[i].shape[:2], bool)   # outside the hidden boxes (dilated)
        for x1, y1, x2, y2 in ids.xyxy[(ids.frame == i) & hide]:
            w, h = x2 - x1, y2 - y1
            keep[max(int(y1 - 0.1 * h - 8), 0):int(y2 + 0.1 * h + 8),
                 max(int(x1 - 0.1 * w - 8), 0):int(x2 + 0.1 * w + 8)] = False
        assert np.percentile(np.abs(masked[i] - original[i])[keep], 99.9) < 30
        inside = ~keep
        if inside.any():   # the hidden boxes show the background, not the person
            assert np.abs(masked[i] - original[i])[inside].mean() > 1


def test_progress_logs_cleanly_when_not_on_a_terminal(capsys):
    """In a log each progress report is a line of its own (no carriage returns), a stage
    gets at most one line per 10 s besides its end; on a terminal the line is rewritten."""
    from optincam.cli.main import Progress

    log = Progress(tty=False)
    for f in (0.1, 0.2, 0.3, 1.0):
        log("masking", f)
    err = capsys.readouterr().err
    assert "\r" not in err and err.count("\n") == 2 and "100.0%" in err
    term = Progress(tty=True)
    term("masking", 0.1)
    term("masking", 1.0)
    err = capsys.readouterr().err
    assert err.count("\r") == 1 and err.endswith("\n")


def test_top_level_help_is_plain_text(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "``" not in out and "optincam: demo, simulate" in out


def _qorvo_log(uwb, path: Path) -> dict[str, str]:
    """The recording's readings as a Qorvo DWM3001CDK CLI log (``qorvo_cli``'s layout),
    each block after its host time in seconds; the tag names it gives them."""
    names = {t: f"0x{i + 1:04X}" for i, t in enumerate(sorted(set(uwb.tag_id.tolist())))}
    lines = []
    for i in range(len(uwb)):
        head = (f"{uwb.t_s[i]:.6f} SESSION_INFO_NTF: {{session_handle=1, sequence_number={i},"
                f" block_index={i}, n_measurements=1 [mac_address={names[uwb.tag_id[i]]}, ")
        if not np.isfinite(uwb.range_m[i]):
            lines.append(head + 'status="RX_TIMEOUT"]}')
            continue
        ang = "".join(f" {k}={np.rad2deg(v):.2f}," for k, v in
                      (("loc_az", uwb.azimuth_rad[i]), ("loc_el", uwb.elevation_rad[i]))
                      if np.isfinite(v))
        lines.append(head + f'status="SUCCESS", distance[cm]={round(uwb.range_m[i] * 100)},'
                     f"{ang} RSSI[dBm]=-70.0]}}")
    path.write_text("\r\n".join(lines) + "\r\n")
    return names


def test_run_reads_a_device_log_in_place_of_uwb_csv(recording, tmp_path, capsys):
    rec = load_recording(recording)
    names = _qorvo_log(rec.uwb, tmp_path / "qorvo.log")
    out = tmp_path / "run"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(out), "--no-video",
                 "--uwb", f"{tmp_path / 'qorvo.log'}?format=qorvo-cli", "--quiet"]) == 0
    tags = TagTracks.from_csv(out / "tag_tracks.csv")
    assert set(tags.tag_id.tolist()) == set(names.values())  # the log's tags, not tag0..
    assert len(tags) == len(rec.uwb)  # a row per reading, failed rounds included
    run = json.loads((out / "run.json").read_text())
    assert "qorvo.log" in run["inputs_sha256"] and "uwb.csv" not in run["inputs_sha256"]
    # the same positions as from uwb.csv, within the log's cm and 0.01 degree rounding
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(tmp_path / "ref"),
                 "--no-video", "--quiet"]) == 0
    ref = TagTracks.from_csv(tmp_path / "ref" / "tag_tracks.csv")
    a, b = tags.with_state(), ref.with_state()
    assert len(a) == len(b)
    assert np.nanmax(np.abs(a.xyz_world_m[:, :2] - b.xyz_world_m[:, :2])) < 0.05
    capsys.readouterr()
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(tmp_path / "bad"),
                 "--uwb", f"{tmp_path / 'none.log'}?format=qorvo-cli", "--quiet"]) == 2
    assert "none.log" in capsys.readouterr().err
