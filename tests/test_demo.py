"""``make demo``'s job (:func:`optincam.demo.run_demo`): every output, and a report whose
figures are the evaluation's."""

from __future__ import annotations

import json

from optincam.demo import run_demo


def test_demo_writes_every_output_and_reports_the_evaluation(tmp_path):
    report = run_demo(tmp_path / "demo")
    out = report.parent
    for name in ("calibration.json", "calibration_report.txt", "run.json", "tag_tracks.csv",
                 "tracklets.csv", "identities.csv", "masked.mp4", "debug.mp4",
                 "evaluation.json", "recording/gt.csv"):
        assert (out / name).is_file(), name
    ident = json.loads((out / "evaluation.json").read_text())["identification"]
    text = report.read_text()
    assert f"| recall | {ident['recall']:.3f} |" in text
    assert f"reveal) | {ident['recall_ceiling']:.3f} |" in text
    assert f"| misidentification rate | {ident['misidentification_rate']:.2%} |" in text
    for outcome, frames in ident["carrier_frames_by_outcome"].items():
        assert f"| {outcome} | {frames} |" in text
    assert sum(ident["carrier_frames_by_outcome"].values()) == sum(
        v["frames"] for v in ident["per_tag"].values())
    # the ceiling bounds the recall: no matcher reveals a box no track covers
    assert 0.0 < ident["recall"] <= ident["recall_ceiling"] <= 1.0
    # the calibration was fitted on the walk, not copied from the truth
    fitted = json.loads((out / "calibration.json").read_text())
    truth = json.loads((out / "recording" / "calibration_true.json").read_text())
    assert fitted["anchor"] != truth["anchor"]
