"""``optincam uwb convert``: a UWB device's output -> ``uwb.csv``."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

__all__ = ["add_parser", "run_convert"]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``uwb`` command (``uwb convert``) to an ``add_subparsers()`` object.

    Returns:
        The ``uwb`` parser.
    """
    from optincam.io.devices import AOA_MODES, FORMATS, TIME_SOURCES

    p = subparsers.add_parser("uwb", help="UWB device tools: convert a device log to uwb.csv")
    sub = p.add_subparsers(dest="uwb_command", required=True, metavar="SUBCOMMAND")
    formats = "; ".join(f"{f.name}: {f.summary}" for f in FORMATS.values())
    c = sub.add_parser(
        "convert", help="convert a UWB device's output to a spec-conformant uwb.csv",
        description="Read a UWB device's output, normalise units (cm -> m, Q9.7 -> "
                    "degrees), keep failed rounds as rows with an empty range, and write "
                    f"uwb.csv atomically. Formats: {formats}.")
    c.add_argument("--format", required=True, choices=sorted(FORMATS),
                   help="the input's format")
    c.add_argument("input", metavar="IN", help="the device's output file")
    c.add_argument("out", metavar="OUT.csv", help="uwb.csv to write")
    c.add_argument("--time", choices=TIME_SOURCES, default="auto",
                   help="which clock becomes t_s: the device's (sensor), the host's "
                        "receive time (host), or sensor where every row has it, else host "
                        "(auto, the default)")
    c.add_argument("--aoa", choices=AOA_MODES, default="both",
                   help="which angles the session reports (FiRa AOA_RESULT_REQ); the others "
                        "are written empty (default both)")
    c.add_argument("--block-ms", type=float, default=None, metavar="MS",
                   help="ranging block duration in ms (qorvo-cli: sensor time = "
                        "block_index x MS; default: the log's RANGING_DURATION)")
    c.add_argument("--mapping", metavar="M.json", default=None,
                   help="the mapping file (format mapping)")
    c.add_argument("--anchor-id", default="0", help="anchor_id to write (default 0)")
    c.set_defaults(func=run_convert)
    return p


def run_convert(args: argparse.Namespace) -> int:
    """Run ``uwb convert``; prints one summary line."""
    from optincam.io.devices import ReadOptions, convert

    if args.block_ms is not None and not (np.isfinite(args.block_ms) and args.block_ms > 0):
        raise ValueError(f"--block-ms must be positive, got {args.block_ms}")
    if args.format == "mapping" and args.mapping is None:
        raise ValueError("--format mapping needs --mapping M.json")
    options = ReadOptions(aoa=args.aoa, block_ms=args.block_ms,
                          mapping=None if args.mapping is None else Path(args.mapping))
    r = convert(args.format, args.input, args.out, options, time=args.time,
                anchor_id=args.anchor_id)
    n_fail = int(r.failed.sum())
    n_angle = int((~r.failed & ~r.range_only).sum())
    print(f"wrote {args.out}: {len(r)} readings of {len(r.tag_ids)} tag(s) "
          f"({', '.join(r.tag_ids[:5])}{', ...' if len(r.tag_ids) > 5 else ''}); "
          f"{n_fail} failed rounds, {n_angle} with angles; features: "
          f"{', '.join(sorted(r.features)) or 'none'}")
    return 0
