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
    # masking in pixels: silhouettes beside boxes, both in the report
    assert "| bystanders' pixels shown (pooled) |" in text
    px = json.loads((out / "evaluation.json").read_text())["pixels"]
    assert f"| bystanders' pixels shown (pooled) | {px['leak_pixel_share']:.2%} |" in text
    assert (out / "box_masking" / "masked.mp4").is_file()
    _background_has_no_ghost(out)


def _background_has_no_ghost(out):
    """The demo's background.png is the empty room (rebuilt from the demo's seed: its
    layout is the first draw of the generator), but where the crowd stood too long for
    any free sample and it was inpainted: 1.4 % of its pixels are more than 40 levels off,
    against 5.7 % for the plain median of the video (the ghost crowd)."""
    import cv2
    import numpy as np

    from optincam.demo import DEMO_PEOPLE, DEMO_SECONDS, DEMO_TAGS
    from optincam.masking.background import video_background
    from optincam.sim import SceneConfig, make_layout
    from optincam.sim.render import render_background

    layout = make_layout(SceneConfig(n_people=DEMO_PEOPLE, n_tags=DEMO_TAGS,
                                     duration_s=DEMO_SECONDS), np.random.default_rng(7))
    true = render_background(layout).astype(int)
    clean = cv2.imread(str(out / "background.png")).astype(int)
    plain = video_background(out / "recording" / "video.mp4").astype(int)
    off_clean = (np.abs(clean - true).max(axis=2) > 40).mean()
    off_plain = (np.abs(plain - true).max(axis=2) > 40).mean()
    assert off_clean < 0.025 and off_clean < 0.4 * off_plain
