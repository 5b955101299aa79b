"""The JSON-lines identity stream (``optincam run --events``)."""

from __future__ import annotations

import json

import numpy as np

from optincam.cli.main import main
from optincam.io.events import write_events
from optincam.io.tables import Identities


def test_events_are_one_json_line_per_row_in_frame_order(tmp_path):
    ids = Identities(frame=[2, 1, 1], t_s=[0.2, 0.1, 0.1], track_id=[5, 9, 4],
                     xyxy=[[0, 0, 1, 2], [3, 4, 5, 6], [7, 8, 9, 10]],
                     tag_id=["A", "", "B"], confidence=[0.999, np.nan, 0.995])
    n = write_events(ids, tmp_path / "ev.jsonl")
    lines = (tmp_path / "ev.jsonl").read_text().splitlines()
    assert n == 3 and len(lines) == 3
    ev = [json.loads(x) for x in lines]
    assert [(e["frame"], e["track_id"]) for e in ev] == [(1, 4), (1, 9), (2, 5)]
    assert ev[0] == {"frame": 1, "t_s": 0.1, "track_id": 4, "revealed": True, "tag_id": "B",
                     "confidence": 0.995, "xyxy": [7.0, 8.0, 9.0, 10.0]}
    assert ev[1]["revealed"] is False and ev[1]["tag_id"] is None
    assert ev[1]["confidence"] is None                      # NaN is not valid JSON
    assert not list(tmp_path.glob(".*.tmp"))


def test_run_streams_events_to_stdout_matching_identities_csv(tmp_path, capsys):
    rec = tmp_path / "rec"
    assert main(["simulate", "--out", str(rec), "--people", "4", "--seconds", "4",
                 "--no-video"]) == 0
    capsys.readouterr()
    assert main(["run", str(rec), "--calibration", str(rec / "calibration_true.json"),
                 "--out", str(tmp_path / "run"), "--quiet", "--no-video",
                 "--events", "-"]) == 0
    out = capsys.readouterr().out
    ev = [json.loads(x) for x in out.splitlines()]  # nothing but events on stdout
    ids = Identities.from_csv(tmp_path / "run" / "identities.csv")
    assert len(ev) == len(ids)
    assert sum(e["revealed"] for e in ev) == int(ids.revealed.sum())
