"""Speed of ``optincam run`` without a detector: 23 simulated people, 5 tags, 60 s.

A scene is simulated (``SceneConfig(n_people=23, n_tags=5, duration_s=60)``, fixed seed)
and written without a video; ``run_recording`` then runs from its ``detections.csv`` with
the true calibration, online (causal, at each ``--delays`` delay) and offline, without
writing any video.
The figure is ``run.json``'s ``fps_all_stages``: frames divided by the wall time of every
stage except loading the files (UWB tracking, person tracking with ground positions,
matching). ``--repeat`` runs each mode several times and keeps the fastest (the machine
may be shared), with the stage times of that run. ``--profile`` also prints a
pyinstrument profile of one online run.

Usage::

    .venv/bin/python benchmarks/run_speed.py [--seed 5] [--repeat 2] [--profile]

Ends with ``name: value`` lines. Goal (issue 5): at least 100 fps online on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.pipeline import run_recording
from optincam.sim import SceneConfig, simulate

STAGES = ("uwb_tracking", "person_tracking", "matching")


def best_run(rec: Path, calib: Path, out: Path, online: bool, repeat: int,
             config: RunConfig | None = None) -> dict:
    """The fastest of ``repeat`` runs (by ``fps_all_stages``): its ``run.json`` summary."""
    best: dict | None = None
    for _ in range(max(1, repeat)):
        res = run_recording(rec, calib, out, online=online, write_video=False, config=config)
        s = res.summary
        if best is None or s["fps_all_stages"] > best["fps_all_stages"]:
            best = s
    assert best is not None
    return best


def profile_run(rec: Path, calib: Path, out: Path) -> str:
    """A pyinstrument text profile of one online run (or why there is none)."""
    try:
        from pyinstrument import Profiler
    except ImportError:
        return "(pyinstrument not installed: pip install pyinstrument)"
    prof = Profiler(interval=0.001)
    prof.start()
    run_recording(rec, calib, out, online=True, write_video=False)
    prof.stop()
    return prof.output_text(unicode=False, color=False, show_all=False)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=5, help="simulation seed (default 5)")
    p.add_argument("--seconds", type=float, default=60.0, help="scene length (default 60)")
    p.add_argument("--repeat", type=int, default=2, help="runs per mode, fastest kept")
    p.add_argument("--profile", action="store_true", help="print a pyinstrument profile")
    p.add_argument("--delays", default="0,1",
                   help="online output delays to time, seconds (default 0,1)")
    args = p.parse_args(argv)
    delays = [float(d) for d in args.delays.split(",")]

    with tempfile.TemporaryDirectory(prefix="optincam_run_speed_") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        scene = simulate(SceneConfig(n_people=23, n_tags=5, duration_s=args.seconds),
                         np.random.default_rng(args.seed))
        rec = scene.write(work / "rec", video=False)
        calib = scene.calibration.to_json(rec / "calibration_true.json")
        t_sim = time.perf_counter() - t0
        s = scene.summary()
        print(f"scene: {s['people']} people, {s['tags']} tags, {s['frames']} frames, "
              f"{s['detections']} detections, {s['uwb_readings']} UWB readings "
              f"(NLoS {s['nlos_fraction']:.1%}); simulated in {t_sim:.1f} s; "
              f"{os.cpu_count()} CPUs")
        results = {}
        modes = [("online" if d == 0 else f"online_{d:g}", True, d) for d in delays]
        for mode, online, d in [*modes, ("offline", False, 0.0)]:
            rc = RunConfig()
            rc = replace(rc, online=replace(rc.online, delay_s=d))
            r = best_run(rec, calib, work / f"run_{mode}", online, args.repeat, rc)
            results[mode] = r
            t = r["timings_s"]
            stages = ", ".join(f"{k} {1000 * t.get(k, 0.0):.0f} ms" for k in ("load", *STAGES))
            print(f"{mode}: {r['fps_all_stages']} fps over all stages; {stages}; "
                  f"{r['counts']['tracklets']} tracklets, "
                  f"{r['counts']['revealed_tracklets']} revealed")
        if args.profile:
            print(profile_run(rec, calib, work / "run_profile"))

    n = results[modes[0][0]]["counts"]["frames"]
    for mode, r in results.items():
        for k in STAGES:
            print(f"run_{mode}_{k}_ms_per_frame: {1000 * r['timings_s'].get(k, 0.0) / n:.3f}")
    for mode, _, _ in modes:
        print(f"run_{mode}_fps_23_people_5_tags: {results[mode]['fps_all_stages']}")
    print(f"run_offline_fps_23_people_5_tags: {results['offline']['fps_all_stages']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
