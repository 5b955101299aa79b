"""optincam: demo, simulate, calibrate, run, evaluate, camera, uwb, live, record.

Each command is a thin wrapper over library functions; bad input ends with a one-line
message naming the file, line and problem, and exit code 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from optincam import __version__
from optincam.io.errors import DetectorError, InputFileError


class Progress:
    """Prints stage progress to stderr, at most a few times per second per stage."""

    def __init__(self, quiet: bool = False, tty: bool | None = None) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty() if tty is None else tty
        self._last: dict[str, float] = {}
        self._t0 = time.perf_counter()

    def __call__(self, stage: str, fraction: float) -> None:
        if self.quiet:
            return
        now = time.perf_counter()
        # on a terminal the line is rewritten twice a second; in a log (not a terminal)
        # a stage gets a line every 10 s and one when it ends, each a line of its own
        every = 0.5 if self.tty else 10.0
        if fraction < 1.0 and now - self._last.get(stage, float("-inf")) < every:
            return
        self._last[stage] = now
        end = "\n" if fraction >= 1.0 or not self.tty else "\r"
        print(f"  [{now - self._t0:6.1f} s] {stage}: {100 * fraction:5.1f}%", end=end,
              file=sys.stderr, flush=True)

    def say(self, text: str) -> None:
        """A line of progress text."""
        if not self.quiet:
            print(f"  [{time.perf_counter() - self._t0:6.1f} s] {text}", file=sys.stderr,
                  flush=True)


def _cmd_run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from optincam.cli.options import with_masking_options
    from optincam.config import RunConfig
    from optincam.pipeline import run_recording

    config = RunConfig.from_json(args.config) if args.config else RunConfig()
    if args.delay is not None:
        if args.delay < 0:
            raise ValueError("--delay must be >= 0")
        if not args.online:
            raise ValueError("--delay applies to --online runs (offline decides from the "
                             "whole recording)")
        config = replace(config, online=replace(config.online, delay_s=args.delay))
    if args.matcher is not None:
        config = replace(config, matcher=args.matcher)
    if args.debug_video:
        config = replace(config, masking=replace(config.masking, debug_video=True))
    config = with_masking_options(config, args)
    result = run_recording(args.recording, args.calibration, args.out, online=args.online,
                           detector_path=args.detector, config=config,
                           write_video=not args.no_video, progress=Progress(args.quiet),
                           uwb=args.uwb)
    if args.events:
        from optincam.io.events import write_events

        write_events(result.identities, args.events)
    s = result.summary
    for note in s.get("warnings", []):
        print(f"optincam run: warning: {note}", file=sys.stderr)
    c = s["counts"]
    links = "" if c.get("fragment_links") is None else \
        f" ({c['fragment_links']} fragments re-linked)"
    print(f"run ({s['mode']}): {c['frames']} frames, {c['tags']} tags, {c['tracklets']} "
          f"tracklets{links}, {c['revealed_tracklets']} revealed; "
          f"{s['timings_s']['total']:.2f} s "
          f"({s['fps_total']} fps) -> {result.out_dir}",
          file=sys.stderr if args.events == "-" else sys.stdout)  # stdout: the events
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from optincam.evaluation.metrics import evaluate_run
    from optincam.evaluation.report import write_evaluation

    result = evaluate_run(args.run_dir, args.gt)
    files = write_evaluation(result, args.out or args.run_dir)
    ident = result["identification"]
    line = (f"recall {ident['recall']:.3f} (carriers' boxes tracked, the most any "
            f"matcher could reveal: {ident['recall_ceiling']:.3f}), misidentification "
            f"{ident['misidentification_rate']:.3%}, leak rate {ident['leak_rate']:.3%}")
    if "tag_tracks" in result:
        line += f", tag track RMSE {result['tag_tracks']['rmse_m']:.3f} m"
    if "ground_positions" in result:
        line += f", ground error median {result['ground_positions']['median_m']:.3f} m"
    print(f"{line} -> {files['json']}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from optincam.calibration import calibrate_recording

    calib, report = calibrate_recording(args.recording, args.out, camera_path=args.camera,
                                        uwb=args.uwb)
    print(report)
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from optincam.demo import run_demo

    report = run_demo(Path(args.out), seed=args.seed, progress=Progress(args.quiet))
    print(f"demo written to {args.out}/ (report: {report})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of all commands."""
    p = argparse.ArgumentParser(prog="optincam", description=__doc__.splitlines()[0])
    p.add_argument("--version", action="version", version=f"optincam {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="simulate a scene, run, evaluate, write video and report")
    d.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    d.add_argument("--seed", type=int, default=7, help="simulation seed (default 7)")
    d.add_argument("--quiet", action="store_true", help="no progress lines")
    d.set_defaults(func=_cmd_demo)

    from optincam.sim import cli as sim_cli

    sim_cli.add_parser(sub)

    c = sub.add_parser("calibrate", help="system calibration from a walking demonstration")
    c.add_argument("recording", help="the calibration-walk recording folder")
    c.add_argument("--out", required=True, help="calibration.json to write")
    c.add_argument("--camera", help="camera.json to use instead of the recording's")
    c.add_argument("--uwb", metavar="FILE[?format=F]", default=None,
                   help="the UWB readings from FILE instead of the recording's uwb.csv: "
                        "a uwb.csv, or a device log as FILE?format=F (F: fira-uci, "
                        "qorvo-cli, nxp-demo, mapping with &mapping=M.json), on the "
                        "recording's UWB clock")
    c.set_defaults(func=_cmd_calibrate)

    from optincam.cli.options import add_masking_options

    r = sub.add_parser("run", help="the pipeline: tag tracks, tracklets, identities, video")
    r.add_argument("recording", help="recording folder")
    r.add_argument("--calibration", required=True, help="calibration.json")
    r.add_argument("--out", required=True, help="output folder")
    r.add_argument("--online", action="store_true", help="decide each frame causally")
    r.add_argument("--delay", type=float, default=None,
                   help="online output delay in seconds (default 0: strictly causal)")
    r.add_argument("--detector", help="ONNX detector to run on the video "
                                      "(instead of detections.csv)")
    r.add_argument("--config", help="run configuration JSON (see optincam.config)")
    r.add_argument("--matcher", choices=("model", "paper", "rules"), default=None,
                   help="who decides the rows: model (the carrier model, default), paper "
                        "(the paper's program, Eq. 2-5, with the calibration's c_th/u_th) "
                        "or rules (the assignment with privacy rules)")
    r.add_argument("--debug-video", action="store_true", help="also write debug.mp4")
    add_masking_options(r)
    r.add_argument("--events", metavar="FILE|-", default=None,
                   help="also write every identity row as a JSON line (frame, t_s, "
                        "track_id, revealed, tag_id, confidence, xyxy) to FILE, or to "
                        "standard output with -")
    r.add_argument("--uwb", metavar="FILE[?format=F]", default=None,
                   help="the UWB readings from FILE instead of the recording's uwb.csv: "
                        "a uwb.csv, or a device log as FILE?format=F (F: fira-uci, "
                        "qorvo-cli, nxp-demo, mapping with &mapping=M.json), on the "
                        "recording's UWB clock")
    r.add_argument("--no-video", action="store_true", help="skip masked.mp4")
    r.add_argument("--quiet", action="store_true", help="no progress lines")
    r.set_defaults(func=_cmd_run)

    e = sub.add_parser("evaluate", help="recall, misidentifications, leaks vs ground truth")
    e.add_argument("run_dir", help="output folder of optincam run")
    e.add_argument("--gt", required=True, help="the recording's gt.csv")
    e.add_argument("--out", help="where to write evaluation.json/png (default RUN_DIR)")
    e.set_defaults(func=_cmd_evaluate)

    from optincam.vision import cli as camera_cli

    camera_cli.add_parser(sub)

    from optincam.vision import quantize as quantize_cli

    quantize_cli.add_parser(sub)

    from optincam.io.devices import cli as uwb_cli

    uwb_cli.add_parser(sub)

    from optincam.io import importer_cli

    importer_cli.add_parser(sub)

    from optincam import batch_cli

    batch_cli.add_parser(sub)

    from optincam.live import cli as live_cli

    live_cli.add_parser(sub)
    live_cli.add_record_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = _terminate_on_sigterm()
    try:
        return int(args.func(args) or 0)
    except InputFileError as e:
        print(f"optincam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as e:
        print(f"optincam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except DetectorError as e:
        print(f"optincam {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a full disk, a file over a size limit, a device gone
        where = "" if e.filename is not None or getattr(args, "out", None) is None else \
            f" (writing into {args.out}; nothing of this run was kept)" \
            if args.command not in ("live", "record") else \
            f" (in {args.out}: the segments written so far are kept)"
        print(f"optincam {args.command}: error: cannot read or write: {e}{where}",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("terminated", file=sys.stderr)
        return 143
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class Terminated(BaseException):
    """SIGTERM, raised in the main thread so that every ``finally`` and cleanup runs (a
    run's staging folder is removed, as on Ctrl-C)."""


def _terminate_on_sigterm():  # noqa: ANN202
    """Turn SIGTERM into :class:`Terminated` (main thread only); the previous handler."""
    import threading

    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum, frame):  # noqa: ANN001, ANN202, ARG001
        raise Terminated()

    return signal.signal(signal.SIGTERM, handler)


if __name__ == "__main__":
    sys.exit(main())
