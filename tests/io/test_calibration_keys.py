"""calibration.json's keys (issue 27, item 3): which are required, which take defaults.

Spec ("calibration.json"): the file lists ``version``, ``camera``, ``anchor``,
``tag_height_m``, ``head_width_m``, ``clock_offset_s``, ``ukf`` (``R_los``, ``R_nlos``,
``velocity_var``, ``height_var``), ``nlos_model`` and ``matching`` (``c_th``, ``u_th``);
"Missing optional keys take the documented defaults"; and optincam "must never require
more than is listed as required". So:

* ``camera`` and ``anchor`` (nothing can stand in for them): an error naming file and key;
* ``nlos_model`` (null: no NLoS switching), ``version`` (the only one) and optincam's own
  additions (``ukf.nlos_range_bias_m``, ``error_model``): silently optional;
* every other listed key: its default is taken, and named: ``Calibration.warnings``,
  which ``optincam run`` writes into ``run.json``'s ``warnings``.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from optincam.cli.main import main
from optincam.io import InputFileError
from optincam.io.calibration import Calibration

CAM = {"image_size": [640, 480], "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
       "dist": [0.01, 0, 0, 0, 0], "R": [[1, 0, 0], [0, 0, -1], [0, 1, 0]], "t": [0, 2, 5]}
FULL = {"version": 1, "camera": CAM,
        "anchor": {"position_m": [0.5, -3, 2.5], "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
        "tag_height_m": 1.17, "head_width_m": 0.30, "clock_offset_s": 0.0,
        "ukf": {"R_los": [0.01, 0.005, 0.005], "R_nlos": [0.36, 0.12, 0.12],
                "velocity_var": 4.0, "height_var": 0.25},
        "nlos_model": None, "matching": {"c_th": 1.5, "u_th": 1.5}}


def _write(path: Path, d: dict) -> Path:
    path.write_text(json.dumps(d))
    return path


def _without(d: dict, *keys: str) -> dict:
    """A deep copy of ``d`` less the dotted ``keys``."""
    d = json.loads(json.dumps(d))
    for key in keys:
        *parents, last = key.split(".")
        sub = d
        for p in parents:
            sub = sub[p]
        del sub[last]
    return d


def test_a_complete_file_takes_no_default(tmp_path):
    c = Calibration.from_json(_write(tmp_path / "calibration.json", FULL))
    assert c.warnings == () and c.head_width_m == 0.30 and c.ukf.R_los == (0.01, 0.005, 0.005)


@pytest.mark.parametrize("key", ["camera", "anchor", "anchor.rotation", "camera.K"])
def test_a_missing_required_key_is_an_error_naming_file_and_key(tmp_path, key):
    p = _write(tmp_path / "calibration.json", _without(FULL, key))
    with pytest.raises(InputFileError) as e:
        Calibration.from_json(p)
    assert e.value.path == p and str(p) in str(e.value)
    assert key.split(".")[-1] in str(e.value)


@pytest.mark.parametrize("key, default", [
    ("head_width_m", "0.16"), ("tag_height_m", "1"), ("clock_offset_s", "0"),
    ("ukf.R_los", "[0.01, 0.00487388, 0.00487388]"), ("ukf.velocity_var", "4"),
    ("ukf.height_var", "0.25"), ("matching.c_th", "1.5"), ("matching.u_th", "1.5"),
])
def test_a_missing_listed_key_takes_its_default_and_says_so(tmp_path, key, default):
    p = _write(tmp_path / "calibration.json", _without(FULL, key))
    c = Calibration.from_json(p)
    (note,) = c.warnings
    assert note == f"{p}: no '{key}': the default {default} is used"
    # a null reads like a missing key
    d = json.loads(json.dumps(FULL))
    *parents, last = key.split(".")
    (d[parents[0]] if parents else d)[last] = None
    assert Calibration.from_json(_write(p, d)).warnings == (note,)


def test_a_missing_section_names_each_default(tmp_path):
    p = _write(tmp_path / "calibration.json", _without(FULL, "ukf", "matching"))
    notes = Calibration.from_json(p).warnings
    assert [n.split("'")[1] for n in notes] == [
        "ukf.R_los", "ukf.velocity_var", "ukf.height_var", "matching.c_th", "matching.u_th"]


def test_r_nlos_is_named_only_where_an_nlos_model_would_use_it(tmp_path):
    """Spec: nlos_model null is no NLoS switching, R_los throughout: R_nlos is unused."""
    p = _write(tmp_path / "calibration.json", _without(FULL, "ukf.R_nlos"))
    assert Calibration.from_json(p).warnings == ()
    d = {**_without(FULL, "ukf.R_nlos"), "nlos_model": "nlos.json"}
    (note,) = Calibration.from_json(_write(p, d)).warnings
    assert "'ukf.R_nlos'" in note and "[0.36, 0.121847, 0.121847]" in note


def test_optional_keys_take_their_defaults_silently(tmp_path):
    p = _write(tmp_path / "calibration.json", _without(FULL, "version", "nlos_model"))
    c = Calibration.from_json(p)
    assert c.warnings == () and c.nlos_model is None and c.error_model is None
    assert c.ukf.nlos_range_bias_m == 0.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    rec = tmp_path_factory.mktemp("keys") / "rec"
    assert main(["simulate", "--out", str(rec), "--people", "4", "--seconds", "4",
                 "--no-video"]) == 0
    return rec


def test_run_records_the_defaults_taken_in_run_json(recording, tmp_path, capsys):
    cal = json.loads((recording / "calibration_true.json").read_text())
    p = _write(tmp_path / "calibration.json", _without(cal, "head_width_m", "ukf.R_los"))
    out = tmp_path / "run"
    assert main(["run", str(recording), "--calibration", str(p), "--out", str(out),
                 "--quiet", "--no-video"]) == 0
    notes = json.loads((out / "run.json").read_text())["warnings"]
    assert f"{p}: no 'head_width_m': the default 0.16 is used" in notes
    assert any(n.startswith(f"{p}: no 'ukf.R_los': the default [") for n in notes), notes
    err = capsys.readouterr().err
    assert "'head_width_m'" in err and "'ukf.R_los'" in err
    # the complete file: none of these
    out2 = tmp_path / "run2"
    assert main(["run", str(recording), "--calibration",
                 str(recording / "calibration_true.json"), "--out", str(out2), "--quiet",
                 "--no-video"]) == 0
    assert not any("the default" in n
                   for n in json.loads((out2 / "run.json").read_text())["warnings"])


def test_run_refuses_a_calibration_without_a_required_key(recording, tmp_path, capsys):
    cal = json.loads((recording / "calibration_true.json").read_text())
    p = _write(tmp_path / "calibration.json", _without(cal, "anchor"))
    out = tmp_path / "run"
    assert main(["run", str(recording), "--calibration", str(p), "--out", str(out),
                 "--quiet", "--no-video"]) == 2
    err = capsys.readouterr().err
    assert str(p) in err and "missing key 'anchor'" in err
    assert not out.exists()
