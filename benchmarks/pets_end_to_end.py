"""End to end on real video: PETS 2009 S2.L1 with two simulated UWB tags.

A recording is built from the PETS video (``optincam.sim.pets.make_pets_recording``: the
real video, a camera calibrated from the ground truth's foot points, two simulated tags
carried by long-lived people chosen with a fixed seed, an anchor beside the camera) in a
temporary folder, and ``optincam run --online --detector yolox_nano`` is run on it
(``run_recording(..., online=True, detector_path="yolox_nano")``): decode, YOLOX-Nano at
416x416 (onnxruntime, 2 threads), OC-SORT tracking, ground positions, UWB tracking,
causal matching, masking and encoding ``masked.mp4``. Then the same offline.

Figures:

- ``pets_end_to_end_fps``: frames / wall time of the whole online ``run_recording`` call
  (loading, every stage, writing every output including ``masked.mp4``); the stage times
  come from ``run.json``. ``--repeat`` runs it several times and keeps the fastest (the
  machine may be shared).
- Identification against the ground truth (``evaluate_identities``: recall,
  misidentification and leak rates), online and offline. The anchor is 10-40 m from the
  people here (the camera is high above a large square), so the UWB angle noise alone is
  0.6-1.7 m across the line of sight: much harder than the paper's 2-9 m room. The
  recording's ``calibration_true.json`` scales ``u_th`` with the squared median range
  (about 29 m^2 instead of 1.5 m^2; see ``optincam.sim.pets``); ``c_th`` is the default.

Usage::

    .venv/bin/python benchmarks/pets_end_to_end.py [--seed 0] [--tags 2] [--repeat 1]
        [--detector yolox_nano|PATH.onnx]   (e.g. an int8 model: optincam quantize-detector)

Without the PETS data or the model the script says SKIPPED and exits 0. Ends with
``name: value`` lines. Goal (issue 5): at least 15 fps end to end on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.metrics import evaluate_identities
from optincam.io.tables import GroundTruth
from optincam.pipeline import RunResult, run_recording
from optincam.sim.pets import make_pets_recording
from optincam.vision.detectors import KNOWN_MODELS, default_models_dir

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEFAULT_DATA = SHARED / "data" / "pets2009_s2l1"
STAGES = ("load", "uwb_tracking", "person_tracking", "matching", "masking")


def timed_run(rec: Path, out: Path, online: bool, detector: str, write_video: bool = True,
              config: RunConfig | None = None) -> tuple[RunResult, float]:
    """One ``run_recording`` call and its wall time."""
    t0 = time.perf_counter()
    res = run_recording(rec, rec / "calibration_true.json", out, online=online,
                        detector_path=detector, write_video=write_video, config=config)
    return res, time.perf_counter() - t0


def describe(name: str, res: RunResult, wall: float) -> str:
    """One line: wall time, fps, stage times and sub-stage times."""
    s = res.summary
    t = s["timings_s"]
    n = s["counts"]["frames"]
    stages = ", ".join(f"{k} {t[k]:.2f} s" for k in STAGES if k in t)
    sub = {**s.get("stage_details_s", {}),
           **{k: v for k, v in s.get("video", {}).items() if k.endswith("_s")}}
    subs = ", ".join(f"{k} {v:.2f}" for k, v in sub.items())
    return (f"{name}: {n} frames in {wall:.2f} s = {n / wall:.1f} fps end to end; {stages}; "
            f"details (s): {subs}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="PETS S2.L1 folder")
    p.add_argument("--detector", default="yolox_nano", help="detector model or name")
    p.add_argument("--seed", type=int, default=0, help="seed of the tags (default 0)")
    p.add_argument("--tags", type=int, default=2, help="number of tags (default 2)")
    p.add_argument("--repeat", type=int, default=1, help="online runs, fastest kept")
    p.add_argument("--config", type=Path, default=None,
                   help="a run configuration file (as for optincam run --config)")
    p.add_argument("--detect-every", type=int, default=1, metavar="K",
                   help="run the detector on every K-th frame (RunConfig.detect_every); "
                        "K > 1 also runs every frame online in the same invocation, as "
                        "the baseline")
    p.add_argument("--keep", type=Path, default=None,
                   help="write the recording and runs here instead of a temporary folder")
    args = p.parse_args(argv)
    if not ((args.data / "View_001.avi").is_file() and (args.data / "gt.txt").is_file()):
        print(f"SKIPPED: PETS 2009 S2.L1 data not found at {args.data}")
        return 0
    model = Path(args.detector)
    if not model.is_file() and args.detector in KNOWN_MODELS:
        model = default_models_dir() / KNOWN_MODELS[args.detector]
    if not model.is_file():
        print(f"SKIPPED: detector model not found at {model}")
        return 0

    config = RunConfig.from_json(args.config) if args.config else None
    baseline_config = config
    if args.detect_every > 1:
        from dataclasses import replace

        config = replace(config or RunConfig(), detect_every=args.detect_every)
    with tempfile.TemporaryDirectory(prefix="optincam_pets_e2e_") as tmp:
        work = args.keep or Path(tmp)
        t0 = time.perf_counter()
        rec = make_pets_recording(args.data, work / "rec", args.tags,
                                  np.random.default_rng(args.seed))
        info = json.loads((rec / "pets.json").read_text())
        print(f"recording: {info['frames']} frames at {info['fps']} fps, camera rms "
              f"{info['camera_rms_px']} px, carriers {info['carriers']}, "
              f"{info['uwb_readings']} UWB readings ({info['uwb_failed_rounds']} failed, "
              f"NLoS {info['nlos_fraction']:.1%}); built in {time.perf_counter() - t0:.1f} s; "
              f"{os.cpu_count()} CPUs")
        gt = GroundTruth.from_csv(rec / "gt.csv")
        runs: list[tuple[RunResult, float]] = []
        for k in range(max(1, args.repeat)):
            runs.append(timed_run(rec, work / f"online_{k}", True, args.detector,
                                  config=config))
            print(describe(f"online run {k}", *runs[-1]))
        online, wall = min(runs, key=lambda r: r[1])
        offline, wall_off = timed_run(rec, work / "offline", False, args.detector,
                                      config=config)
        print(describe("offline run", offline, wall_off))
        results = {}
        for mode, res in (("online", online), ("offline", offline)):
            ev = evaluate_identities(res.identities, gt, tracklets=res.tracklets)
            results[mode] = ev
            per_tag = ", ".join(f"{t} {v['recall']:.3f} ({v['frames']} frames)"
                                for t, v in ev["per_tag"].items())
            c = ev["counts"]
            print(f"{mode}: recall {ev['recall']:.3f} (per tag: {per_tag}), "
                  f"misidentification {ev['misidentification_rate']:.3%} of "
                  f"{c['revealed_boxes']} revealed boxes, leak {ev['leak_rate']:.3%}; "
                  f"{res.summary['counts']['tracklets']} tracklets")

        if args.detect_every > 1:  # the baseline, every frame, on the same machine now
            base, wall_base = timed_run(rec, work / "online_every_frame", True,
                                        args.detector, config=baseline_config)
            print(describe("online run, every frame", base, wall_base))
            ev = evaluate_identities(base.identities, gt, tracklets=base.tracklets)
            nb = base.summary["counts"]["frames"]
            print(f"e2e_fps_online_every_frame: {nb / wall_base:.2f}")
            print(f"pets_recall_online_every_frame: {ev['recall']:.4f}")
            print(f"pets_mis_online_every_frame: {ev['misidentification_rate']:.4f}")

    n = online.summary["counts"]["frames"]
    t = online.summary["timings_s"]
    print(f"pets_end_to_end_fps: {n / wall:.2f}")
    print(f"e2e_fps_online: {n / wall:.2f}")  # issue 26's name for the same figure
    for k in STAGES:
        if k in t:
            print(f"pets_online_{k}_s: {t[k]:.3f}")
    print(f"pets_online_fps_total: {online.summary['fps_total']}")
    for mode in ("online", "offline"):
        ev = results[mode]
        print(f"pets_recall_{mode}: {ev['recall']:.4f}")
        print(f"pets_mis_{mode}: {ev['misidentification_rate']:.4f}")
        print(f"pets_leak_{mode}: {ev['leak_rate']:.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
