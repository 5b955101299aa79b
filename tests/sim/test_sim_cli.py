"""``optincam simulate``."""

from __future__ import annotations

import argparse

import pytest

from optincam.io.recording import load_recording
from optincam.sim import cli


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    cli.add_parser(sub)
    return parser.parse_args(["simulate", *argv])


@pytest.mark.parametrize("argv, message", [
    (["--people", "0"], "--people"),
    (["--people", "3", "--tags", "4"], "cannot exceed"),
    (["--tags", "0"], "--tags"),
    (["--seconds", "0"], "--seconds"),
    (["--seconds", "-5"], "--seconds"),
    (["--calibration-walk", "0"], "--calibration-walk"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, argv, message):
    args = _parse(["--out", str(tmp_path / "rec"), *argv])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err
    assert not (tmp_path / "rec").exists()


def test_writes_recording_and_walk(tmp_path, capsys):
    out = tmp_path / "rec"
    code = cli.main(["--out", str(out), "--people", "4", "--tags", "2", "--seconds", "3",
                     "--seed", "5", "--calibration-walk", "2", "--no-video"])
    assert code == 0
    text = capsys.readouterr().out
    assert "4 people" in text and "2 tags" in text and "NLoS" in text and "30 frames" in text
    rec = load_recording(out)
    assert rec.uwb.tag_ids == ["tag0", "tag1"]
    assert not (out / "video.mp4").exists()
    walk = load_recording(out / "calibration_walk")
    assert walk.uwb.tag_ids == ["tag0"]
    assert len(walk.frames) == 20
    assert (walk.folder / "gt.csv").is_file()


def test_person_ids_beside_the_video_unless_turned_off(tmp_path):
    out = tmp_path / "rec"
    argv = ["--out", str(out), "--people", "3", "--tags", "1", "--seconds", "1"]
    assert cli.main(argv) == 0
    assert (out / "video.mp4").is_file()
    assert len(list((out / "person_ids").glob("*.png"))) == 10
    assert (out / "person_ids" / "index.csv").is_file()
    assert cli.main([*argv, "--force", "--no-person-ids"]) == 0
    assert (out / "video.mp4").is_file() and not (out / "person_ids").exists()
