"""``optincam live``: throughput, dropped frames and latency, beside ``run --online``.

Two recordings, each replayed through :func:`optincam.live.run.run_live`:

* a simulated crowd (``--people``, ``--tags``, ``--seconds``; its saved detections, so
  the figures are the pipeline's without a detector);
* PETS 2009 S2.L1 with simulated tags (``optincam.sim.pets.make_pets_recording``, as
  ``benchmarks/pets_end_to_end.py``) with YOLOX-Nano on every frame taken (skipped where
  the data or the model is absent).

For each: ``run --online`` on the same recording (frames per second of wall time, the
baseline), ``live --pace none`` (every frame, as fast as it goes: the live pipeline's
throughput, and what its bounded history costs: recall and wrong-person share of both
against the ground truth), and ``live`` at real rate (for PETS the first
``--pets-seconds``): the share of frames dropped and the latency from a frame's time to
its masked output (median and 95th percentile; the output delay is ``--delay``). ``live``
decides over ``history_s`` every ``tick_s`` (``LiveConfig``); the per-tick time of its
stages is printed.

Usage::

    .venv/bin/python benchmarks/live.py [--seconds 60] [--pets-seconds 30] [--delay 0.5]

Ends with ``name: value`` lines.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import LiveConfig, RunConfig
from optincam.evaluation.metrics import evaluate_identities
from optincam.io.tables import GroundTruth, Identities
from optincam.live.run import LiveInputs, run_live
from optincam.pipeline import run_recording
from optincam.sim import SceneConfig, simulate
from optincam.sim.pets import make_pets_recording
from optincam.vision.detectors import KNOWN_MODELS, default_models_dir

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PETS = SHARED / "data" / "pets2009_s2l1"


def _run_online(rec: Path, out: Path, config: RunConfig, detector: str | None
                ) -> tuple[float, Identities]:
    t0 = time.perf_counter()
    res = run_recording(rec, rec / "calibration_true.json", out, online=True,
                        detector_path=detector, config=config)
    return res.summary["counts"]["frames"] / (time.perf_counter() - t0), res.identities


def _scores(ids: Identities, rec: Path) -> tuple[float, float]:
    """Recall and the wrong-person share of the revealed boxes, against ``gt.csv``."""
    ev = evaluate_identities(ids, GroundTruth.from_csv(rec / "gt.csv"))
    return ev["recall"], ev["misidentification_rate"]


def _live(rec: Path, out: Path, config: RunConfig, live: LiveConfig, detector: str | None,
          pace: bool, duration: float | None = None) -> dict:
    inputs = LiveInputs(camera=str(rec), uwb=str(rec / "uwb.csv"),
                        calibration=rec / "calibration_true.json", detector=detector,
                        detections=None if detector else rec / "detections.csv",
                        pace=pace, duration_s=duration)
    t0 = time.perf_counter()
    s = run_live(inputs, out, config, live)
    s["wall_s"] = time.perf_counter() - t0
    return s


def _report(name: str, rec: Path, work: Path, config: RunConfig, live: LiveConfig,
            detector: str | None, duration: float | None) -> None:
    fps_run, ids_run = _run_online(rec, work / f"{name}_run", config, detector)
    fast = _live(rec, work / f"{name}_fast", config, live, detector, pace=False)
    c = fast["counts"]
    (r_run, w_run), (r_live, w_live) = _scores(ids_run, rec), _scores(
        Identities.from_csv(work / f"{name}_fast" / "identities.csv"), rec)
    print(f"{name}: recall run --online {r_run:.3f} (wrong {w_run:.2%}), live over its "
          f"{live.history_s:g} s history {r_live:.3f} (wrong {w_live:.2%})")
    fps_live = c["frames_processed"] / fast["wall_s"]
    ticks = max(c["ticks"], 1)
    per_tick = {k: 1000 * v / ticks for k, v in fast["timings_s"].items()}
    print(f"{name}: run --online {fps_run:.1f} fps; live --pace none {fps_live:.1f} fps "
          f"({c['frames_processed']} frames, {ticks} ticks, masking "
          f"{fast['masking_mode']}); stage ms per tick: "
          + ", ".join(f"{k} {v:.0f}" for k, v in per_tick.items()))
    real = _live(rec, work / f"{name}_real", config, live, detector, pace=True,
                 duration=duration)
    r = real["counts"]
    drop = r["frames_dropped"] / max(r["frames_captured"], 1)
    lat = real["latency_s"] or {"median": float("nan"), "p95": float("nan")}
    print(f"{name}: live at real rate: {r['frames_captured']} frames taken, "
          f"{r['frames_dropped']} dropped ({drop:.1%}), latency median {lat['median']} s, "
          f"p95 {lat['p95']} s")
    print(f"{name}_run_online_recall: {r_run:.4f}")
    print(f"{name}_live_recall: {r_live:.4f}")
    print(f"{name}_live_wrong_share: {w_live:.4f}")
    print(f"{name}_run_online_fps: {fps_run:.2f}")
    print(f"{name}_live_fps_unpaced: {fps_live:.2f}")
    print(f"{name}_live_dropped_share_realtime: {drop:.4f}")
    print(f"{name}_live_latency_median_s: {lat['median']}")
    print(f"{name}_live_latency_p95_s: {lat['p95']}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--people", type=int, default=12)
    p.add_argument("--tags", type=int, default=2)
    p.add_argument("--seconds", type=float, default=60.0, help="simulated scene length")
    p.add_argument("--pets-seconds", type=float, default=30.0,
                   help="how much of PETS the real-rate replay plays")
    p.add_argument("--delay", type=float, default=0.5, help="output delay, seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tick", type=float, default=None, help="LiveConfig.tick_s")
    p.add_argument("--history", type=float, default=None, help="LiveConfig.history_s")
    p.add_argument("--only", choices=("sim", "pets"), default=None)
    args = p.parse_args(argv)
    live = LiveConfig(**{k: v for k, v in (("tick_s", args.tick),
                                           ("history_s", args.history)) if v is not None})
    c = RunConfig()
    config = replace(c, online=replace(c.online, delay_s=args.delay))
    print(f"{os.cpu_count()} CPUs; delay {args.delay} s; {live}")
    with tempfile.TemporaryDirectory(prefix="optincam_live_bench_") as tmp:
        work = Path(tmp)
        if args.only != "pets":
            scene = simulate(SceneConfig(n_people=args.people, n_tags=args.tags,
                                         duration_s=args.seconds),
                             np.random.default_rng(args.seed))
            scene.write(work / "sim", person_ids=False)
            _report("sim", work / "sim", work, config, live, None, None)
        if args.only == "sim":
            return 0
        model = default_models_dir() / KNOWN_MODELS["yolox_nano"]
        if not ((PETS / "View_001.avi").is_file() and model.is_file()):
            print("pets: SKIPPED (PETS 2009 data or the YOLOX-Nano model not found)")
            return 0
        rec = make_pets_recording(PETS, work / "pets", 2, np.random.default_rng(args.seed))
        info = json.loads((rec / "pets.json").read_text())
        print(f"pets: {info['frames']} frames at {info['fps']} fps")
        _report("pets", rec, work, config, live, "yolox_nano", args.pets_seconds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
