"""``optincam simulate``: write a synthetic recording (and a calibration walk)."""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "main", "run"]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``simulate`` command to an ``add_subparsers()`` object.

    Returns:
        The command's parser (its ``func`` default is :func:`run`).
    """
    p = subparsers.add_parser(
        "simulate", help="write a synthetic recording (with gt.csv)",
        description="Simulate the paper's experiment: people walking in a trapezoidal area "
                    "in front of a camera and a UWB anchor, some carrying tags. Writes a "
                    "recording folder (uwb.csv, frames.csv, camera.json, detections.csv, "
                    "video.mp4) with its truth (gt.csv, tags_gt.csv, "
                    "calibration_true.json, person_ids/).")
    p.add_argument("--out", required=True, help="recording folder to write")
    p.add_argument("--people", type=int, default=12, help="number of people (default 12)")
    p.add_argument("--tags", type=int, default=2, help="number of tag carriers (default 2)")
    p.add_argument("--seconds", type=float, default=60.0,
                   help="length of the recording in seconds (default 60)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--calibration-walk", type=float, default=None, metavar="S",
                   help="also write OUT/calibration_walk: S seconds of one tag carrier "
                        "walking alone in the same layout")
    p.add_argument("--clock-offset", type=float, default=0.0, metavar="S",
                   help="constant UWB clock offset, t_camera = t_uwb + S (default 0)")
    p.add_argument("--no-video", action="store_true",
                   help="skip video.mp4 (and person_ids/)")
    p.add_argument("--no-person-ids", action="store_true",
                   help="skip person_ids/ (per video frame, which person each pixel shows: "
                        "the truth of the pixel leak evaluation)")
    p.add_argument("--force", action="store_true",
                   help="overwrite a recording already in --out")
    p.set_defaults(func=run)
    return p


def _check(args: argparse.Namespace) -> str | None:
    """Why the arguments are bad, or None."""
    if args.people < 1:
        return f"--people must be at least 1, got {args.people}"
    if args.tags < 1:
        return f"--tags must be at least 1, got {args.tags}"
    if args.tags > args.people:
        return f"--tags ({args.tags}) cannot exceed --people ({args.people})"
    if not math.isfinite(args.seconds) or args.seconds <= 0:
        return f"--seconds must be positive, got {args.seconds}"
    walk = args.calibration_walk
    if walk is not None and (not math.isfinite(walk) or walk <= 0):
        return f"--calibration-walk must be positive, got {walk}"
    if not math.isfinite(args.clock_offset):
        return "--clock-offset must be finite"
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        return f"{out}: --out is a file"
    if not args.force and out.is_dir():
        found = sorted(f.name for f in out.iterdir() if f.name in RECORDING_FILES)
        if found:
            return (f"{out} already holds a recording ({', '.join(found)}); choose another "
                    "folder or pass --force to overwrite it")
    return None


#: The files of a recording folder (spec), which ``simulate`` would overwrite.
RECORDING_FILES = ("uwb.csv", "frames.csv", "camera.json", "video.mp4", "detections.csv",
                   "gt.csv", "person_ids", "calibration_walk")


def run(args: argparse.Namespace) -> int:
    """Run ``optincam simulate``.

    Returns:
        0 on success, 2 on bad arguments (with a message on stderr).
    """
    from optincam.sim.scene import SceneConfig, make_layout, simulate, simulate_calibration_walk

    why = _check(args)
    if why:
        print(f"optincam simulate: error: {why}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    out = Path(args.out)
    cfg = SceneConfig(n_people=args.people, n_tags=args.tags, duration_s=float(args.seconds),
                      clock_offset_s=float(args.clock_offset))
    rng = np.random.default_rng(args.seed)
    layout = make_layout(cfg, rng)
    scene = simulate(cfg, rng, layout=layout)
    scene.write(out, video=not args.no_video, person_ids=not args.no_person_ids)
    s = scene.summary()
    print(f"simulated {s['people']} people, {s['tags']} tags, {s['frames']} frames, "
          f"{s['uwb_readings']} UWB readings ({s['nlos_fraction']:.1%} NLoS, "
          f"{s['failed_rounds']} failed), {s['detections']} detections -> {out}")
    if args.calibration_walk is not None:
        walk = simulate_calibration_walk(cfg, rng, seconds=float(args.calibration_walk),
                                         layout=layout)
        walk_dir = walk.write(out / "calibration_walk", video=not args.no_video,
                              person_ids=not args.no_person_ids)
        w = walk.summary()
        print(f"calibration walk: 1 carrier, {w['frames']} frames, {w['uwb_readings']} UWB "
              f"readings ({w['nlos_fraction']:.1%} NLoS) -> {walk_dir}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Stand-alone entry point (``python -m optincam.sim.cli --out DIR ...``)."""
    parser = argparse.ArgumentParser(prog="optincam")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["simulate", *(sys.argv[1:] if argv is None else argv)])
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
