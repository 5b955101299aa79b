"""``optincam live`` end to end: a recording replayed as fast as it goes decides as
``run --online``; a video played at real rate with a Qorvo board's lines arriving on a
pseudo-terminal runs in real time, drops what it cannot keep up with, logs the raw lines
and serves its state to the live view."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import urllib.request
from dataclasses import replace

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.config import RunConfig
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.io.tables import Identities
from optincam.live.segments import segment_files
from optincam.pipeline import run_recording
from optincam.sim import SceneConfig, simulate


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("live_cli") / "scene"
    sc = simulate(SceneConfig(n_people=5, n_tags=2, duration_s=8.0),
                  np.random.default_rng(11))
    sc.write(folder, person_ids=False)
    return folder


def _args(scene, out, *more):
    return ["live", "--camera", str(scene / "video.mp4"), "--detections",
            str(scene / "detections.csv"), "--calibration",
            str(scene / "calibration_true.json"), "--out", str(out), "--masking", "box",
            "--style", "fill", "--quiet", *more]


def test_replay_as_fast_as_it_goes_decides_as_run_online(scene, tmp_path):
    out = tmp_path / "live"
    assert main(_args(scene, out, "--uwb", str(scene / "uwb.csv"), "--pace", "none",
                      "--delay", "0.5", "--segment", "3", "--events",
                      str(tmp_path / "ev.jsonl"))) == 0
    c = RunConfig()
    c = replace(c, online=replace(c.online, delay_s=0.5))
    ref = run_recording(scene, Calibration.from_json(scene / "calibration_true.json"),
                        tmp_path / "run", online=True, config=c, write_video=False)
    got = Identities.from_csv(out / "identities.csv")
    key = lambda ids: sorted(zip(ids.frame.tolist(), ids.track_id.tolist(),  # noqa: E731
                                 ids.tag_id.tolist(), strict=True))
    assert key(got) == key(ref.identities)
    s = json.loads((out / "live.json").read_text())
    n = len(load_recording(scene).frames)
    assert s["status"] == "ended"
    assert s["counts"]["frames_processed"] == s["counts"]["frames_written"] == n
    assert s["counts"]["frames_dropped"] == 0
    assert len(segment_files(out)) == s["counts"]["segments"] == 3  # 8 s in 3 s segments
    assert s["config"]["online"]["delay_s"] == 0.5 and s["live"]["segment_s"] == 3.0
    events = [json.loads(line) for line in (tmp_path / "ev.jsonl").read_text().splitlines()]
    assert len(events) == len(got)
    assert sum(e["revealed"] for e in events) == int(got.revealed.sum())


def _qorvo_block(seq: int, tag: str, r_m: float, az: float, el: float) -> str:
    mac = f"0x{int(tag.removeprefix('tag')) + 1:04X}"
    if not np.isfinite(r_m):  # a failed round
        return (f"SESSION_INFO_NTF: {{session_handle=1, sequence_number={seq}, "
                f"block_index={seq}, n_measurements=1 [mac_address={mac}, "
                f'status="RX_TIMEOUT"]}}\r\n')
    # the firmware prints an angle only where its figure of merit is above 0
    angles = "".join(f" {k}={v:.2f}," for k, v in (("loc_az", az), ("loc_el", el))
                     if np.isfinite(v))
    return (f"SESSION_INFO_NTF: {{session_handle=1, sequence_number={seq}, "
            f"block_index={seq}, n_measurements=1\r\n\r [mac_address={mac}, "
            f'status="SUCCESS", distance[cm]={round(r_m * 100)},{angles} '
            f"RSSI[dBm]=-70.0]}}\r\n")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_real_time_with_a_device_on_a_pseudo_terminal(scene, tmp_path):
    rec = load_recording(scene)
    uwb = rec.uwb
    master, slave = os.openpty()
    name = os.ttyname(slave)
    stop = threading.Event()
    t0 = [time.monotonic()]

    def device() -> None:  # the board prints each round when it happens
        for i in range(len(uwb)):
            while time.monotonic() - t0[0] < uwb.t_s[i] and not stop.is_set():
                time.sleep(0.005)
            if stop.is_set():
                return
            os.write(master, _qorvo_block(i, str(uwb.tag_id[i]), uwb.range_m[i],
                                          np.rad2deg(uwb.azimuth_rad[i]),
                                          np.rad2deg(uwb.elevation_rad[i])).encode())

    port = _free_port()
    states: list[dict] = []

    def watch() -> None:  # a client of the live view
        while not stop.is_set():
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/state.json",
                                            timeout=1) as r:
                    states.append(json.loads(r.read()))
            except OSError:
                pass
            time.sleep(0.3)

    threads = [threading.Thread(target=f, daemon=True) for f in (device, watch)]
    out = tmp_path / "live"
    try:
        for th in threads:
            th.start()
        t0[0] = time.monotonic()
        code = main(_args(scene, out, "--uwb", f"serial:{name}?format=qorvo-cli",
                          "--delay", "1.0", "--serve", f"127.0.0.1:{port}"))
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=2)
        os.close(master)
        os.close(slave)
    assert code == 0
    s = json.loads((out / "live.json").read_text())
    c = s["counts"]
    assert s["status"] == "ended"
    assert c["frames_captured"] == len(rec.frames)
    assert c["frames_processed"] + c["frames_dropped"] == c["frames_captured"]
    assert c["frames_written"] == c["frames_processed"]
    # each frame left delay_s after it was taken or later, but never far behind: stale
    # frames are dropped rather than queued
    lat = s["latency_s"]
    assert lat["median"] >= 1.0 - 1e-3 and lat["p95"] < 1.0 + 3.0
    assert c["uwb_measurements"] >= 0.8 * len(uwb) and c["uwb_skipped_lines"] == 0
    raw = (out / "uwb_raw.log").read_text().splitlines()
    assert sum("SESSION_INFO_NTF" in line for line in raw) == c["uwb_measurements"]
    ids = Identities.from_csv(out / "identities.csv")
    assert set(ids.extra["likely_tag_id"].tolist()) - {""} <= {"0x0001", "0x0002"}
    assert set(ids.extra["likely_tag_id"].tolist()) & {"0x0001", "0x0002"}
    seen = {t["tag_id"] for st in states for t in st.get("tags", [])}
    assert seen & {"0x0001", "0x0002"}  # the view's map had the device's tags
    assert any(st.get("people") for st in states)


def test_bad_arguments_are_clear_errors(scene, tmp_path, capsys):
    assert main(_args(scene, tmp_path / "o", "--uwb", "serial:/dev/ttyS99?format=qorvo-cli",
                      "--pace", "none")) == 2
    assert "--pace none" in capsys.readouterr().err
    assert main(_args(scene, tmp_path / "o", "--uwb", str(scene / "uwb.csv"),
                      "--serve", "localhost")) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    assert main(_args(scene, tmp_path / "o", "--uwb", "serial:?format=qorvo-cli")) == 2
    assert "port" in capsys.readouterr().err
    # saved boxes cannot stand for a live camera's people
    live_cam = ["live", "--camera", "/dev/video9", "--detections",
                str(scene / "detections.csv"), "--uwb", str(scene / "uwb.csv"),
                "--calibration", str(scene / "calibration_true.json"), "--out",
                str(tmp_path / "o")]
    assert main(live_cam) == 2
    assert "live camera" in capsys.readouterr().err
    # a history too short for the delay would leave frames undecided
    assert main(_args(scene, tmp_path / "o", "--uwb", str(scene / "uwb.csv"),
                      "--history", "2", "--delay", "1.5")) == 2
    assert "history" in capsys.readouterr().err
    # an earlier session is never overwritten without --force
    done = tmp_path / "done"
    (done / "segments").mkdir(parents=True)
    (done / "live.json").write_text("{}")
    assert main(_args(scene, done, "--uwb", str(scene / "uwb.csv"), "--pace", "none",
                      "--duration", "1")) == 2
    assert "--force" in capsys.readouterr().err
    assert (done / "live.json").read_text() == "{}"
    assert main(_args(scene, done, "--uwb", str(scene / "uwb.csv"), "--pace", "none",
                      "--duration", "1", "--force")) == 0
    assert json.loads((done / "live.json").read_text())["status"] == "ended"
