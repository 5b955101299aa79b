"""Fault injection: a run completes or stops with a clear error, leaves nothing
half-written, and reveals no one the ground truth does not confirm beyond what the clean
run reveals (``benchmarks/faults.py`` runs the whole set)."""

from __future__ import annotations

import importlib.util
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.io.tables import GroundTruth
from optincam.pipeline import remove_stale_stages

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "faults.py"
OPTINCAM = str(Path(sys.executable).parent / "optincam")


def _bench():
    spec = importlib.util.spec_from_file_location("faults_bench", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "rec"
    assert main(["simulate", "--out", str(out), "--people", "8", "--tags", "2",
                 "--seconds", "15", "--seed", "5"]) == 0
    return out


@pytest.fixture(scope="module")
def clean(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "run"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(out), "--quiet",
                 "--no-video"]) == 0
    return _bench().wrong_reveals(out, GroundTruth.from_csv(recording / "gt.csv"))


@pytest.mark.parametrize("kind", ["uwb_gap", "clock_jump", "duplicated", "reordered",
                                  "nan_inf"])
def test_uwb_faults_complete_without_new_wrong_reveals(recording, clean, tmp_path, kind):
    bench = _bench()
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    bench.fault_uwb(rec, kind, np.random.default_rng(0))
    out = tmp_path / "run"
    code = main(["run", str(rec), "--calibration", str(rec / "calibration_true.json"),
                 "--out", str(out), "--quiet", "--no-video"])
    assert code == 0
    new = bench.wrong_reveals(out, GroundTruth.from_csv(rec / "gt.csv")) - clean
    assert not new, f"{kind}: revealed rows the truth does not confirm: {sorted(new)[:5]}"
    assert not list(out.glob(".optincam-run-*"))


def _interruptible():
    """SIGINT as a terminal delivers it: a process started in the background of a
    non-interactive shell (CI) inherits SIGINT ignored, and Python then keeps ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _run(rec, out, preexec=_interruptible):
    return subprocess.Popen([OPTINCAM, "run", str(rec), "--calibration",
                             str(rec / "calibration_true.json"), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=preexec)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_mid_run_leaves_no_staging_folder_and_no_outputs(recording, tmp_path, sig):
    out = tmp_path / "run"
    p = _run(recording, out)
    t0 = time.monotonic()
    while p.poll() is None and not list(out.glob(".optincam-run-*")):
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    time.sleep(0.3)
    p.send_signal(sig)
    _, err = p.communicate(timeout=120)
    assert p.returncode in (130, 143), err
    assert ("terminated" if sig == signal.SIGTERM else "interrupted") in err
    assert not out.exists() or not any(out.iterdir())


def test_a_full_disk_is_a_clear_error_and_keeps_nothing(recording, tmp_path):
    import resource

    def limit():
        _interruptible()
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    out = tmp_path / "run"
    p = _run(recording, out, limit)
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2, err
    assert "File too large" in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def test_a_killed_runs_staging_folder_is_removed_by_the_next_run(recording, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = out / f".optincam-run-{dead.pid}"
    (stale / "partial").mkdir(parents=True)
    (stale / "partial" / "tracklets.csv").write_text("frame,t_s\n1,")
    live = out / f".optincam-run-{os.getppid()}"  # a process that is alive: kept
    live.mkdir()
    assert remove_stale_stages(out) == [stale]
    assert not stale.exists() and live.exists()
    live.rmdir()
    (stale / "x").mkdir(parents=True)
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(out), "--quiet",
                 "--no-video"]) == 0
    assert not stale.exists() and (out / "run.json").is_file()


def test_runs_that_cannot_show_anyone_say_so_in_run_json(recording, tmp_path):
    """No person boxes at all, and a tag whose positions never fall inside the image (the
    anchor turned round): both named in run.json's warnings."""
    import json

    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    (rec / "detections.csv").write_text("frame,class,x1,y1,x2,y2,score\n")
    cal = json.loads((rec / "calibration_true.json").read_text())
    # turned half round about the vertical: the tags land behind the camera
    R = np.asarray(cal["anchor"]["rotation"], float)
    cal["anchor"]["rotation"] = (np.diag([-1.0, -1.0, 1.0]) @ R).tolist()
    (rec / "turned.json").write_text(json.dumps(cal))
    out = tmp_path / "run"
    assert main(["run", str(rec), "--calibration", str(rec / "turned.json"), "--out",
                 str(out), "--quiet", "--no-video"]) == 0
    notes = json.loads((out / "run.json").read_text())["warnings"]
    assert any("found almost nobody" in n for n in notes), notes
    assert any("never in the camera's view" in n for n in notes), notes
    # the clean recording has neither warning
    out2 = tmp_path / "run2"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(out2), "--quiet",
                 "--no-video"]) == 0
    notes = json.loads((out2 / "run.json").read_text())["warnings"]
    assert not any("almost nobody" in n or "never in the camera" in n for n in notes)


def test_a_detector_raising_on_one_frame_stops_the_run_naming_the_frame(
        recording, tmp_path, monkeypatch, capsys):
    """The run stops with exit 2 and a message naming the frame (a frame silently left
    without detections would lose whoever it showed), and keeps nothing."""
    from optincam.io.tables import Detections
    from optincam.vision import detectors

    class Flaky:
        def detect(self, image, frame):
            if frame == 7:
                raise RuntimeError("CUDA out of memory")
            return Detections.empty()

    monkeypatch.setattr(detectors, "load_detector", lambda *a, **k: Flaky())
    rec = tmp_path / "rec"
    shutil.copytree(recording, rec)
    (rec / "detections.csv").unlink()  # so that the run runs its detector on the video
    out = tmp_path / "run"
    assert main(["run", str(rec), "--calibration", str(rec / "calibration_true.json"),
                 "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "the detector failed on frame 7" in err and "CUDA out of memory" in err
    assert not out.exists() or not any(out.iterdir())
