"""``optincam demo``: simulate a scene, run the pipeline, evaluate, write a report."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.io.csvio import write_text_atomic

DEMO_PEOPLE = 12
DEMO_TAGS = 2
DEMO_SECONDS = 60.0
DEMO_WALK_SECONDS = 20.0


def _fmt(x: float | None, pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return f"{x:.2%}" if pct else f"{x:.3f}"


def masking_table(out: Path, rec: Path, result, ev: dict, say) -> list[str]:  # noqa: ANN001
    """The report's pixel figures: the run's masking beside the paper's box masking of the
    same identities (re-rendered into ``out/box_masking/``)."""
    if "pixels" not in ev:
        return []
    from optincam.evaluation.pixels import pixel_leaks
    from optincam.io.recording import load_recording
    from optincam.masking import BoxMasker, render_masked

    mode = result.summary["video"].get("masking_mode", "box")
    cols = {mode: ev["pixels"]}
    if mode != "box":
        say("re-rendering with box masking for comparison")
        box_dir = out / "box_masking"
        box_dir.mkdir(exist_ok=True)
        recording = load_recording(rec)
        for name in ("identities.csv", "background.png"):
            (box_dir / name).write_bytes((out / name).read_bytes())
        m = RunConfig().masking
        render_masked(recording.video_path, recording.frames, result.identities,
                      box_dir / "masked.mp4", background=box_dir / "background.png",
                      masker=BoxMasker(dilate_frac=m.dilate_frac, dilate_px=m.dilate_px))
        cols["box"] = pixel_leaks(box_dir, rec)
    names = list(cols)
    rows = [("bystanders' pixels shown (pooled)", "leak_pixel_share", True),
            ("carriers' pixels shown while revealed", "carrier_pixel_share", True)]
    lines = ["", f"Masking in pixels (`evaluation.json`'s `pixels`; `{mode}` is this run's "
             "`masked.mp4`" + (", `box` the same identities with box masking, "
                               "`box_masking/masked.mp4`" if "box" in cols and mode != "box"
                               else "") + "):", "",
             "| figure | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for label, key, pct in rows:
        lines.append(f"| {label} | " + " | ".join(_fmt(cols[n][key], pct) for n in names)
                     + " |")
    lines.append("| bystanders with a frame above 5 % shown, by masking | " +
                 " | ".join(str(len(cols[n]["people_leaked_by_masking"])) for n in names)
                 + " |")
    lines.append("| the same, by a misidentification (the matcher's) | " +
                 " | ".join(str(len(cols[n]["people_leaked_by_matcher"])) for n in names)
                 + " |")
    return lines


def run_demo(out: Path, seed: int = 7, progress=None) -> Path:  # noqa: ANN001
    """Simulate 12 people with 2 tags for 60 s plus a 20 s calibration walk, calibrate from
    the walk, run, evaluate, and write the opt-in video, the debug video and ``REPORT.md``
    into ``out``.

    Returns:
        The report's path.
    """
    from optincam.calibration import calibrate_recording
    from optincam.evaluation.metrics import evaluate_run
    from optincam.evaluation.report import write_evaluation
    from optincam.pipeline import run_recording
    from optincam.sim import SceneConfig, make_layout, simulate, simulate_calibration_walk

    say = progress.say if progress is not None else (lambda s: None)
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    cfg = SceneConfig(n_people=DEMO_PEOPLE, n_tags=DEMO_TAGS, duration_s=DEMO_SECONDS)
    say(f"simulating {DEMO_PEOPLE} people, {DEMO_TAGS} tags, {DEMO_SECONDS:.0f} s (seed {seed})")
    layout = make_layout(cfg, rng)
    scene = simulate(cfg, rng, layout=layout)
    walk = simulate_calibration_walk(cfg, rng, DEMO_WALK_SECONDS, layout=layout)
    rec = out / "recording"
    scene.write(rec, video=True)
    walk.write(rec / "calibration_walk", video=False)
    t_sim = time.perf_counter() - t0

    say(f"calibrating from the {DEMO_WALK_SECONDS:.0f} s walking demonstration")
    t1 = time.perf_counter()
    calib, calib_summary = calibrate_recording(rec / "calibration_walk", out / "calibration.json",
                                               seed=seed)
    calib_path = out / "calibration.json"
    write_text_atomic(out / "calibration_report.txt", calib_summary + "\n")
    t_cal = time.perf_counter() - t1
    truth = scene.calibration
    pos_err = float(np.linalg.norm(calib.anchor.position_m - truth.anchor.position_m))
    yaw = [np.degrees(np.arctan2(c.anchor.rotation[1, 0], c.anchor.rotation[0, 0]))
           for c in (calib, truth)]
    yaw_err = float(abs((yaw[0] - yaw[1] + 180) % 360 - 180))
    w_err = calib.head_width_m / truth.head_width_m - 1

    say("running the pipeline")
    config = RunConfig()
    config = replace(config, masking=replace(config.masking, debug_video=True))
    result = run_recording(rec, calib_path, out, config=config, progress=progress)
    say("evaluating")
    ev = evaluate_run(out, rec / "gt.csv")
    write_evaluation(ev, out)
    try:
        from optincam.masking.birdseye import plot_birdseye

        plot_birdseye(result.tag_tracks, result.tracklets, result.identities,
                      out / "birdseye.png")
        birdseye = "![bird's-eye view](birdseye.png)"
    except ImportError:
        birdseye = ""

    ident = ev["identification"]
    s = result.summary
    lines = [
        "# optincam demo report", "",
        f"Simulated scene: {DEMO_PEOPLE} people, {DEMO_TAGS} carrying tags, "
        f"{DEMO_SECONDS:.0f} s at 10 fps (seed {seed}). The system was calibrated from a "
        f"{DEMO_WALK_SECONDS:.0f} s walk of one tag carrier alone (`calibration.json`, "
        f"`calibration_nlos_model.json`; the paper's RANSAC + CMA-ES method) and run offline "
        f"with it.",
        "",
        f"Calibration against the simulator's truth (`recording/calibration_true.json`): "
        f"anchor position error {pos_err:.2f} m, anchor yaw error {yaw_err:.1f} degrees, "
        f"head width error {w_err:+.1%}; NLoS detector: "
        f"{'trained' if calib.nlos_model else 'none'}.", "",
        "| figure | value |", "| --- | --- |",
        f"| recall | {_fmt(ident['recall'])} |",
        f"| recall ceiling (carriers' frames in some track: the most any matcher could "
        f"reveal) | {_fmt(ident['recall_ceiling'])} |",
        f"| misidentification rate | {_fmt(ident['misidentification_rate'], True)} |",
        f"| leak rate (non-consenting person-frames revealed) | "
        f"{_fmt(ident['leak_rate'], True)} |",
    ]
    for tag, v in ident["per_tag"].items():
        lines.append(f"| recall of {tag} | {_fmt(v['recall'])} ({v['frames']} frames) |")
    if "tag_tracks" in ev:
        lines.append(f"| tag track RMSE (ground plane) | {_fmt(ev['tag_tracks']['rmse_m'])} m |")
    if "ground_positions" in ev:
        lines.append(f"| ground position error, median | "
                     f"{_fmt(ev['ground_positions']['median_m'])} m |")
    lines += masking_table(out, rec, result, ev, say)
    counts = s["counts"]
    lines += ["", "Why rows were masked (`run.json`'s `masked_rows_by_reason`; "
              "`identities.csv`'s `mask_reason`, defined in `optincam.matching.identify` and, "
              "for `appearance_changed`, `optincam.vision.appearance`):",
              "", "| reason | rows |", "| --- | --- |"]
    lines += [f"| {k} | {v} |" for k, v in counts["masked_rows_by_reason"].items()]
    lines += ["", "Where the carriers' frames went (`evaluation.json`'s "
              "`carrier_frames_by_outcome`: shown with their tag, in no track, masked and "
              "why, or shown with another tag):", "", "| outcome | frames |", "| --- | --- |"]
    lines += [f"| {k} | {v} |" for k, v in ident["carrier_frames_by_outcome"].items()]
    em = calib.error_model
    if em is not None:
        lines += ["", f"The matcher's error model, fitted on the walk (`calibration.json`'s "
                  f"`error_model`): residual sd {em.white_sd_m:.3f} m (changing) and "
                  f"{em.offset_sd_m:.3f} m (persisting) beyond the states' covariances, the "
                  f"tag filter's covariance x{em.tag_cov_scale:.2f}, outliers "
                  f"{em.outlier_share:.1%} (+{em.outlier_sd_m:.2f} m), velocity sd "
                  f"{em.velocity_sd_mps:.2f} m/s, correlation time {em.correlation_s:.2f} s; "
                  "a row is shown when its carrier posterior is at least "
                  f"{s['config']['identify']['reveal_posterior']}."]
    lines += ["", "Time per stage (s):", "",
              "| stage | s |", "| --- | --- |"]
    lines += [f"| {k} | {v:.3f} |" for k, v in s["timings_s"].items()]
    lines += [f"| simulation (not part of a run) | {t_sim:.3f} |",
              f"| calibration (not part of a run) | {t_cal:.3f} |", "",
              "Files: `masked.mp4` (the opt-in video), `debug.mp4` (annotated), "
              "`identities.csv`, `tracklets.csv`, `tag_tracks.csv`, `run.json`, "
              "`evaluation.json`, `calibration_report.txt`; the recording is in "
              "`recording/` (with its calibration walk in `recording/calibration_walk/`).", "",
              "![evaluation](evaluation.png)", "", birdseye, ""]
    report = write_text_atomic(out / "REPORT.md", "\n".join(lines))
    say(f"done in {time.perf_counter() - t0:.1f} s")
    return report
