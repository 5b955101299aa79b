"""``optincam batch``: manifests, sequential and Ray runs, resumption, failures."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

from optincam import batch
from optincam.batch import read_manifest, run_batch
from optincam.cli.main import main
from optincam.io.errors import InputFileError


@pytest.fixture(scope="module")
def recs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three small simulated recordings and one with a calibration walk."""
    root = tmp_path_factory.mktemp("recs")
    out = {}
    for i in (1, 2, 3):
        out[f"rec{i}"] = root / f"rec{i}"
        assert main(["simulate", "--out", str(out[f"rec{i}"]), "--people", "4", "--seconds",
                     "6", "--seed", str(i), "--no-video"]) == 0
    out["walked"] = root / "walked"
    assert main(["simulate", "--out", str(out["walked"]), "--people", "3", "--seconds", "4",
                 "--seed", "0", "--no-video", "--calibration-walk", "15"]) == 0
    return out


def _manifest(path: Path, rows: list[dict], header: tuple[str, ...] | None = None) -> Path:
    header = header or tuple(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        for r in rows:
            w.writerow([r.get(k, "") for k in header])
    return path


def _statuses(result: batch.BatchResult) -> list[str]:
    return [r.status for r in result.rows]


def test_sequential_batch_failure_resume_and_rerun(recs: dict[str, Path],
                                                     tmp_path: Path) -> None:
    cal3 = tmp_path / "cal3.json"
    shutil.copy(recs["rec3"] / "calibration_true.json", cal3)
    m = _manifest(tmp_path / "m.csv", [
        {"recording": str(recs["rec1"]), "calibration": str(recs["rec1"] /
                                                            "calibration_true.json"),
         "out": "out1", "gt": str(recs["rec1"] / "gt.csv")},
        {"recording": str(recs["rec2"]), "calibration": "missing/calibration.json",
         "out": "out2"},
        {"recording": str(recs["rec3"]), "calibration": "cal3.json", "out": "out3"},
    ])
    lines: list[str] = []
    res = run_batch(m, use_ray=False, say=lines.append)
    assert res.executor == "sequential"
    assert _statuses(res) == ["ok", "failed", "ok"]
    assert res.exit_code == 1
    assert "calibration.json" in res.rows[1].error and "not found" in res.rows[1].error
    assert (tmp_path / "out1" / "run.json").is_file()  # relative to the manifest's folder
    assert (tmp_path / "out1" / "evaluation.json").is_file()
    assert res.rows[0].recall is not None and res.rows[2].recall is None
    assert res.rows[0].revealed_tracklets is not None and res.rows[0].fps > 0
    assert sum("] row " in ln for ln in lines) == 3  # a line per finished row
    with open(tmp_path / "batch_summary.csv") as f:
        summary = list(csv.DictReader(f))
    assert [s["status"] for s in summary] == ["ok", "failed", "ok"]
    assert summary[1]["error"] == res.rows[1].error
    assert list(summary[0]) == list(batch.SUMMARY_COLUMNS)
    assert "2 ok, 0 skipped, 1 failed" in batch.format_summary(res)

    again = run_batch(m, use_ray=False, say=None)
    assert _statuses(again) == ["skipped", "failed", "skipped"]
    assert again.rows[0].revealed_tracklets == res.rows[0].revealed_tracklets
    stamp = (tmp_path / "out1" / "run.json").stat().st_mtime_ns

    cal3.write_text(cal3.read_text() + "\n")  # same calibration, another file: rerun
    third = run_batch(m, use_ray=False, say=None)
    assert _statuses(third) == ["skipped", "failed", "ok"]
    assert (tmp_path / "out1" / "run.json").stat().st_mtime_ns == stamp

    online = _manifest(m, [{"recording": str(recs["rec3"]), "calibration": "cal3.json",
                            "out": "out3", "online": "true", "delay": "0.5"}])
    assert _statuses(run_batch(online, use_ray=False, say=None)) == ["ok"]  # mode changed
    assert _statuses(run_batch(online, use_ray=False, say=None)) == ["skipped"]
    run_json = json.loads((tmp_path / "out3" / "run.json").read_text())
    assert run_json["mode"] == "online" and run_json["config"]["online"]["delay_s"] == 0.5


def test_cli_exit_codes_and_table(recs: dict[str, Path], tmp_path: Path,
                                  capsys: pytest.CaptureFixture) -> None:
    m = tmp_path / "m.jsonl"
    m.write_text(json.dumps({"recording": str(recs["rec1"]), "out": "o",
                             "calibration": str(recs["rec1"] / "calibration_true.json")})
                 + "\n")
    assert main(["batch", str(m), "--no-ray"]) == 0
    cap = capsys.readouterr()
    assert "row 1 rec1: ok" in cap.err
    assert "1 ok, 0 skipped, 0 failed" in cap.out and "recording" in cap.out
    assert main(["batch", str(m), "--no-ray", "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and "skipped" in cap.out
    m.write_text(m.read_text() + '{"recording": "nope", "calibration": "c.json", '
                                 '"out": "o2"}\n')
    assert main(["batch", str(m), "--no-ray", "--quiet"]) == 1
    m.write_text('{"recording": "r"}\n')
    assert main(["batch", str(m), "--no-ray"]) == 2
    assert f"{m}:1: 'calibration' is empty" in capsys.readouterr().err


def test_walk_row_calibrates_first(recs: dict[str, Path], tmp_path: Path) -> None:
    rec = recs["walked"]
    m = _manifest(tmp_path / "m.csv", [
        {"recording": str(rec), "calibration": "cal/calibration.json", "out": "run",
         "walk": str(rec / "calibration_walk"), "gt": str(rec / "gt.csv")},
        {"recording": str(rec), "calibration": "cal/calibration.json", "out": "run_online",
         "walk": str(rec / "calibration_walk"), "online": "1"},
    ])
    lines: list[str] = []
    res = run_batch(m, use_ray=False, say=lines.append)
    assert _statuses(res) == ["ok", "ok"], [r.error for r in res.rows]
    assert (tmp_path / "cal" / "calibration.json").is_file()
    assert sum(ln.startswith("  calibrate ") for ln in lines) == 1  # once for both rows
    assert res.rows[0].recall is not None
    run_json = json.loads((tmp_path / "run" / "run.json").read_text())
    assert "calibration.json" in run_json["inputs_sha256"]
    # the calibration now exists: the walk is not calibrated again, the runs are done
    lines.clear()
    assert _statuses(run_batch(m, use_ray=False, say=lines.append)) == ["skipped"] * 2
    assert not any(ln.startswith("  calibrate ") for ln in lines)


def test_failed_calibration_fails_its_rows(recs: dict[str, Path], tmp_path: Path) -> None:
    m = _manifest(tmp_path / "m.csv", [
        {"recording": str(recs["rec1"]), "calibration": "cal.json", "out": "a",
         "walk": "no_walk"},
        {"recording": str(recs["rec2"]), "calibration": "cal.json", "out": "b"},
        {"recording": str(recs["rec3"]), "out": "c",
         "calibration": str(recs["rec3"] / "calibration_true.json")},
    ])
    res = run_batch(m, use_ray=False, say=None)
    assert _statuses(res) == ["failed", "failed", "ok"]
    assert all("calibration of" in r.error and "no_walk" in r.error for r in res.rows[:2])


@pytest.mark.parametrize(("text", "line", "problem"), [
    ("recording,calibration\nr,c\n", 1, "header lacks column out"),
    ("recording,calibration,out,colour\nr,c,o,red\n", 1, "unknown column 'colour'"),
    ("recording,calibration,out\nr,c,o\nr2,,o2\n", 3, "'calibration' is empty"),
    ("recording,calibration,out\n\n# note\nr,c,o,x\n", 4, "4 fields, the header has 3"),
    ("recording,calibration,out,online\nr,c,o,maybe\n", 2, "'online' must be true or false"),
    ("recording,calibration,out,online,delay\nr,c,o,1,-1\n", 2, "'delay' must be a number"),
    ("recording,calibration,out,delay\nr,c,o,0.5\n", 2, "'delay' applies to online rows"),
    ("recording,calibration,out,online,delay\nr,c,o,yes,99\n", 2, "must be at most half"),
    ("recording,calibration,out\nr,c,o\nr2,c,./o\n", 3, "also line 2's"),
    ("recording,calibration,out,walk\nr,c,o,w1\nr2,c,o2,w2\n", 3, "made from walk"),
    ("recording,calibration,out\n", None, "no rows"),
    ("", None, "manifest is empty"),
    ('{"recording": "r", "calibration": "c", "out": "o"}\n{"recording": \n', 2,
     "invalid JSON"),
    ('{"recording": "r", "calibration": "c", "out": "o", "gt": 3}\n', 1,
     "'gt' must be a path"),
    ('{"recording": "r", "calibration": "c", "out": "o", "speed": 3}\n', 1,
     "unknown key 'speed'"),
    ('{"recording": "r", "calibration": "c", "out": "o"}\n[1, 2]\n', 2,
     "expected a JSON object"),
])
def test_manifest_errors_name_the_line(tmp_path: Path, text: str, line: int | None,
                                       problem: str) -> None:
    m = tmp_path / "manifest.txt"
    m.write_text(text)
    with pytest.raises(InputFileError) as e:
        read_manifest(m)
    assert e.value.line == line
    assert problem in e.value.problem
    assert str(e.value).startswith(f"{m}:{line}:" if line else f"{m}:")


def test_manifest_paths_and_formats(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="manifest not found"):
        read_manifest(tmp_path / "none.csv")
    m = tmp_path / "sub" / "m.jsonl"
    m.parent.mkdir()
    m.write_text('{"recording": "r", "calibration": "/abs/c.json", "out": "o", '
                 '"online": true, "delay": 0.25}\n\n'
                 '{"recording": "r", "calibration": "c.json", "out": "o2", "gt": null}\n')
    a, b = read_manifest(m)
    assert (a.row, a.line, b.row, b.line) == (1, 1, 2, 3)
    assert a.recording == m.parent.resolve() / "r" and a.calibration == Path("/abs/c.json")
    assert a.online and a.delay == 0.25 and not b.online and b.gt is None
    c = tmp_path / "m.csv"
    c.write_text("\ufeffRecording , calibration,out,online\nr , c,o, No\n")
    (row,) = read_manifest(c)
    assert row.recording == tmp_path.resolve() / "r" and row.online is False


def test_ray_absent(monkeypatch: pytest.MonkeyPatch, recs: dict[str, Path],
                    tmp_path: Path) -> None:
    monkeypatch.setattr(batch, "ray_available", lambda: False)
    m = _manifest(tmp_path / "m.csv", [{"recording": str(recs["rec1"]), "out": "o",
                  "calibration": str(recs["rec1"] / "calibration_true.json")}])
    with pytest.raises(ValueError, match="pip install 'optincam\\[ray\\]'"):
        run_batch(m, use_ray=True, say=None)
    with pytest.raises(ValueError, match="need Ray"):
        run_batch(m, workers=2, say=None)
    assert run_batch(m, say=None).executor == "sequential"  # the default without Ray


def test_ray_batch(recs: dict[str, Path], tmp_path: Path) -> None:
    try:
        import ray  # noqa: F401
    except ImportError:
        pytest.skip("ray is not installed (pip install 'optincam[ray]'): the Ray executor "
                    "is untested here; the sequential one is tested above")
    m = _manifest(tmp_path / "m.csv", [
        {"recording": str(recs[f"rec{i}"]), "out": f"out{i}",
         "calibration": "missing.json" if i == 2 else
         str(recs[f"rec{i}"] / "calibration_true.json")} for i in (1, 2, 3)])
    lines: list[str] = []
    res = run_batch(m, workers=2, use_ray=True, say=lines.append)
    assert res.executor.startswith("ray (local, 2 CPUs")
    assert _statuses(res) == ["ok", "failed", "ok"]
    assert "missing.json" in res.rows[1].error
    assert sum("] row " in ln for ln in lines) == 3
    assert (tmp_path / "out3" / "run.json").is_file()
    import ray

    assert not ray.is_initialized()  # the batch shut the Ray it started down
    # resumption is the same under Ray (checked here without starting Ray again)
    assert _statuses(run_batch(m, use_ray=False, say=None)) == ["skipped", "failed",
                                                                  "skipped"]
