"""``optincam import-video`` (your own video -> a recording folder) and ``optincam
export-mot`` (a run's tracklets -> MOTChallenge 2015)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "run_export_mot", "run_import_video"]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``import-video`` and ``export-mot`` commands to an ``add_subparsers()``
    object.

    Returns:
        The ``import-video`` parser.
    """
    from optincam.io.devices import AOA_MODES, FORMATS, TIME_SOURCES

    p = subparsers.add_parser(
        "import-video", help="build a recording folder from your own video, UWB log and "
                             "camera.json",
        description="Write a recording folder: frames.csv from the video's per-frame "
                    "presentation times (variable frame rate kept), uwb.csv (a spec "
                    "uwb.csv, validated and copied, or a device log converted with "
                    "--uwb-format), camera.json (its image_size must be the video's), "
                    "video.<ext> (a symlink, or a copy with --copy) and optionally "
                    "detections.csv. Built beside OUT and renamed into place once it "
                    "loads as a recording.")
    p.add_argument("video", metavar="VIDEO", help="the video (any container PyAV reads)")
    p.add_argument("--uwb", required=True, metavar="FILE",
                   help="uwb.csv, or a device log with --uwb-format")
    p.add_argument("--camera", required=True, metavar="camera.json",
                   help="the camera's intrinsics and extrinsics at the video's resolution")
    p.add_argument("--out", required=True, metavar="DIR", help="recording folder to write")
    p.add_argument("--detections", metavar="FILE", default=None,
                   help="detections.csv to include (to run without a detector)")
    p.add_argument("--uwb-format", choices=sorted(FORMATS), default=None,
                   help="--uwb is a device log in this format (as optincam uwb convert)")
    p.add_argument("--uwb-time", choices=TIME_SOURCES, default="auto",
                   help="device log: which clock becomes t_s (default auto)")
    p.add_argument("--uwb-aoa", choices=AOA_MODES, default="both",
                   help="device log: which angles the session reports (default both)")
    p.add_argument("--uwb-block-ms", type=float, default=None, metavar="MS",
                   help="device log (qorvo-cli): ranging block duration in ms")
    p.add_argument("--uwb-mapping", metavar="M.json", default=None,
                   help="device log: the mapping file (--uwb-format mapping)")
    p.add_argument("--uwb-anchor-id", default="0",
                   help="device log: anchor_id to write (default 0)")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--clock-offset", type=float, default=None, metavar="S",
                       help="t_camera = t_uwb + S (as simulate --clock-offset): frame "
                            "times become video time - S, on the UWB clock")
    clock.add_argument("--t0", type=float, default=None, metavar="S",
                       help="the first frame's time on the UWB clock: frame times become "
                            "video time - first frame's + S")
    p.add_argument("--fps", type=float, default=None, metavar="F",
                   help="ignore the container's times, frame i at i / F (for a raw "
                        "stream without times or a container with broken ones)")
    p.add_argument("--copy", action="store_true",
                   help="copy the video into the folder (default: a symlink)")
    p.add_argument("--force", action="store_true", help="replace a non-empty --out")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run_import_video)

    e = subparsers.add_parser(
        "export-mot", help="a run's tracklets as a MOTChallenge 2015 file",
        description="Write RUN_DIR/tracklets.csv as MOTChallenge 2015 lines: frame, id, "
                    "bb_left, bb_top, bb_width, bb_height, conf, x, y, z (frame and id "
                    "1-based: tracklets' frame + 1 and track_id + 1; x, y the ground "
                    "position in world metres, -1 where none; z -1). --identities also "
                    "writes OUT.identities.csv: frame,id,track_id,revealed,tag_id,"
                    "confidence, one row per MOT line.")
    e.add_argument("run_dir", metavar="RUN_DIR", help="output folder of optincam run")
    e.add_argument("out", metavar="OUT.txt", help="MOT file to write")
    e.add_argument("--identities", action="store_true",
                   help="also write OUT.identities.csv (who is revealed, with which tag)")
    e.set_defaults(func=run_export_mot)
    return p


def run_import_video(args: argparse.Namespace) -> int:
    """Run ``import-video``; prints a summary line (and warnings to stderr)."""
    from optincam.io.devices import ReadOptions
    from optincam.io.importer import import_video

    if args.uwb_format is None:
        given = [n for n, v in (("--uwb-mapping", args.uwb_mapping),
                                ("--uwb-block-ms", args.uwb_block_ms)) if v is not None]
        if given:
            raise ValueError(f"{', '.join(given)} apply to device logs (--uwb-format)")
    if args.uwb_block_ms is not None and not (np.isfinite(args.uwb_block_ms)
                                              and args.uwb_block_ms > 0):
        raise ValueError(f"--uwb-block-ms must be positive, got {args.uwb_block_ms}")
    if args.uwb_format == "mapping" and args.uwb_mapping is None:
        raise ValueError("--uwb-format mapping needs --uwb-mapping M.json")
    options = ReadOptions(aoa=args.uwb_aoa, block_ms=args.uwb_block_ms,
                          mapping=None if args.uwb_mapping is None else Path(args.uwb_mapping))
    progress = None
    if not args.quiet:
        from optincam.cli.main import Progress

        progress = Progress()
    r = import_video(args.video, args.uwb, args.camera, args.out,
                     uwb_format=args.uwb_format, uwb_options=options,
                     uwb_time=args.uwb_time, uwb_anchor_id=args.uwb_anchor_id,
                     detections=args.detections, clock_offset_s=args.clock_offset,
                     t0_s=args.t0, fps=args.fps, copy=args.copy, force=args.force,
                     progress=progress)
    for note in r.warnings:
        print(f"optincam import-video: warning: {note}", file=sys.stderr)
    rec, vt = r.recording, r.video_times
    t = rec.frames.t_s
    dt = np.diff(t)
    rate = (f"{1 / np.median(dt):.3g} fps median, frame gaps {dt.min():.4g} .. "
            f"{dt.max():.4g} s" if len(dt) else "one frame")
    print(f"imported {len(t)} frames ({vt.size[0]}x{vt.size[1]}, {vt.codec} in "
          f"{vt.container}; {rate}; t_s {t[0]:.3f} .. {t[-1]:.3f}), {len(rec.uwb)} UWB "
          f"readings of {len(rec.uwb.tag_ids)} tag(s)"
          f"{'' if rec.detections is None else f', {len(rec.detections)} detections'}; "
          f"video {'linked' if r.linked else 'copied'} -> {rec.folder}")
    return 0


def run_export_mot(args: argparse.Namespace) -> int:
    """Run ``export-mot``; prints one summary line."""
    from optincam.io.mot_export import export_mot

    out, side, n = export_mot(args.run_dir, args.out, identities=args.identities)
    print(f"wrote {out}: {n} MOTChallenge 2015 lines"
          + ("" if side is None else f"; identities -> {side}"))
    return 0
