"""``optincam batch``: run the rows of a manifest (see :mod:`optincam.batch`)."""

from __future__ import annotations

import argparse

__all__ = ["add_parser", "run"]


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``batch`` command to an ``add_subparsers()`` object.

    Returns:
        The command's parser (its ``func`` default is :func:`run`).
    """
    p = subparsers.add_parser(
        "batch", help="run many recordings from a manifest (optionally on Ray)",
        description="Run every row of MANIFEST: a CSV with header recording,calibration,out "
                    "(and optionally walk, gt, online, delay) or JSON lines with the same "
                    "keys; relative paths are the manifest folder's. A row with a walk and "
                    "no calibration file is calibrated first; a row with gt is evaluated "
                    "after its run; a row whose out/run.json is of a run on the same inputs "
                    "(inputs_sha256), mode and delay is skipped. Rows run as Ray tasks "
                    "where Ray is installed (pip install 'optincam[ray]'), else one after "
                    "another. Writes batch_summary.csv beside the manifest; exit code 1 "
                    "when any row failed.")
    p.add_argument("manifest", metavar="MANIFEST", help="the manifest (.csv or .jsonl)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="a Ray cluster to run on (e.g. auto or ray://HOST:10001; its "
                        "workers must see the manifest's paths); default: a local Ray")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="rows at once: the local Ray's CPUs (default: all), on a cluster "
                        "the most tasks in flight (default: no limit)")
    p.add_argument("--no-ray", action="store_true",
                   help="run the rows one after another in this process, even where Ray "
                        "is installed")
    p.add_argument("--no-video", action="store_true", help="skip each run's masked.mp4")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run the command; 0 when every row succeeded, 1 when any failed."""
    from optincam.batch import _stderr, format_summary, run_batch

    if args.no_ray and args.ray is not None:
        raise ValueError("--no-ray and --ray exclude each other")
    result = run_batch(args.manifest, workers=args.workers, ray_address=args.ray,
                       use_ray=False if args.no_ray else None,
                       write_video=not args.no_video, say=None if args.quiet else _stderr)
    print(format_summary(result))
    return result.exit_code
