"""``optincam live``: the command line of :func:`optincam.live.run.run_live`."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from dataclasses import replace

from optincam.cli.options import add_masking_options, with_masking_options

__all__ = ["add_parser", "add_record_parser"]

EPILOG = """\
examples:
  # a USB camera and a Qorvo DWM3001CDK on a serial port, with the browser view
  optincam live --camera 0 --uwb 'serial:/dev/ttyACM0?format=qorvo-cli' \\
      --calibration calibration.json --out live_out --serve 127.0.0.1:8080
  # an RTSP camera and an NXP SR150 board, half a second of output delay
  optincam live --camera rtsp://192.168.1.20/stream --uwb 'serial:/dev/ttyUSB0?format=nxp-demo' \\
      --calibration calibration.json --out live_out --delay 0.5
  # replay a recording at real rate (or as fast as it goes with --pace none)
  optincam live --camera rec --uwb rec/uwb.csv --calibration cal.json --out replay
Stop with Ctrl-C: the current segment is finished and live.json written.
"""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``optincam live``."""
    p = subparsers.add_parser(
        "live", help="cameras and UWB devices in, masked video out, in real time",
        description="Run the online pipeline on a camera (or stream, or video file) and a "
                    "UWB device (or log) as they deliver; write the masked video in "
                    "segments, identities.csv and live.json into --out.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--camera", required=True,
                   help="camera index (0), /dev/videoN, rtsp:// or http:// stream, a video "
                        "file (replayed at its own times) or a recording folder (its video "
                        "replayed at its frames.csv times)")
    p.add_argument("--uwb", required=True,
                   help="serial:PORT?format=F[&baud=B] (F: qorvo-cli, nxp-demo, fira-uci, "
                        "mapping (&mapping=FILE), uwb-csv), or a file: uwb.csv, or a device "
                        "log as FILE?format=F (replayed)")
    p.add_argument("--calibration", required=True, help="calibration.json")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--delay", type=float, default=None,
                   help="output delay in seconds: each frame is decided from the data up "
                        "to this long after it (default 0: causal)")
    p.add_argument("--serve", metavar="HOST:PORT", default=None,
                   help="serve the masked stream and a map of tags and people to a browser "
                        "(127.0.0.1:8080; 0.0.0.0 exposes it to the network)")
    p.add_argument("--detector", help="ONNX detector (default YOLOX-Nano)")
    p.add_argument("--detections", metavar="CSV", default=None,
                   help="saved detections of a replayed video (detections.csv, by frame "
                        "number) instead of a detector")
    p.add_argument("--pace", choices=("realtime", "none"), default="realtime",
                   help="replayed files: at real rate, dropping frames the pipeline cannot "
                        "keep up with (default), or every frame as fast as it goes")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds")
    p.add_argument("--config", help="run configuration JSON (see optincam.config)")
    p.add_argument("--segment", type=float, default=None, metavar="S",
                   help="segment length in seconds (default 10)")
    p.add_argument("--history", type=float, default=None, metavar="S",
                   help="how far back each decision looks, seconds (default 30)")
    p.add_argument("--tick", type=float, default=None, metavar="S",
                   help="how often the due frames are decided, seconds (default 1; "
                        "shorter: less latency, more CPU)")
    p.add_argument("--queue", type=float, default=None, metavar="S",
                   help="frames waiting for the pipeline, at most S seconds' worth "
                        "(default 0.5; the oldest are dropped beyond it)")
    add_masking_options(p)
    p.add_argument("--events", metavar="FILE|-", default=None,
                   help="every decided row as a JSON line, to FILE or standard output (-)")
    p.add_argument("--force", action="store_true",
                   help="replace an earlier session in --out (refused otherwise)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run_command)
    return p


def add_record_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``optincam record``."""
    p = subparsers.add_parser(
        "record", help="a camera and a UWB device into a recording folder (the "
                       "calibration walk)",
        description="Record a camera and a UWB device, stamped with one clock on arrival, "
                    "into a recording folder (video.mp4, frames.csv, uwb.csv, camera.json) "
                    "that optincam calibrate and run read. The video is NOT masked: record "
                    "only the calibration walk, with nobody else in view.")
    p.add_argument("--camera", required=True, help="as for optincam live")
    p.add_argument("--uwb", required=True, help="as for optincam live")
    p.add_argument("--camera-model", required=True, metavar="CAMERA_JSON",
                   help="camera.json of this camera (copied into the folder)")
    p.add_argument("--out", required=True, help="the recording folder to write")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: Ctrl-C or the input's end)")
    p.add_argument("--pace", choices=("realtime", "none"), default="realtime",
                   help="replayed files: at real rate (default) or as fast as they go")
    p.add_argument("--force", action="store_true", help="replace an existing folder")
    p.set_defaults(func=run_record)
    return p


def _with_stop(fn):  # noqa: ANN001, ANN202
    """Run ``fn(stop)`` with Ctrl-C and SIGTERM setting ``stop`` (a clean end)."""
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        return fn(stop)
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)


def run_record(args: argparse.Namespace) -> int:
    """``optincam record``."""
    from optincam.live.record import record

    print("optincam record: recording UNMASKED video (for the calibration walk only); "
          "Ctrl-C ends it", file=sys.stderr)
    info = _with_stop(lambda stop: record(
        args.camera, args.uwb, args.camera_model, args.out, duration_s=args.duration,
        pace=args.pace == "realtime", stop=stop, force=args.force))
    print(f"recorded {info['frames']} frames and {info['uwb_readings']} UWB readings over "
          f"{info['seconds']} s -> {args.out}")
    return 0


def _configs(args: argparse.Namespace):  # noqa: ANN202
    from optincam.config import LiveConfig, RunConfig

    config = RunConfig.from_json(args.config) if args.config else RunConfig()
    if args.delay is not None:
        if args.delay < 0:
            raise ValueError("--delay must be >= 0")
        config = replace(config, online=replace(config.online, delay_s=args.delay))
    config = with_masking_options(config, args)
    live = LiveConfig(**{k: v for k, v in (("segment_s", args.segment),
                                           ("history_s", args.history),
                                           ("tick_s", args.tick),
                                           ("queue_s", args.queue)) if v is not None})
    return config, live


def _serve(text: str | None) -> tuple[str, int] | None:
    if text is None:
        return None
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ValueError(f"--serve {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080")
    return host, int(port)


def run_command(args: argparse.Namespace) -> int:
    """``optincam live``: run until the input ends, ``--duration`` passes, or Ctrl-C."""
    from optincam.live.run import LiveInputs, run_live

    config, live = _configs(args)
    inputs = LiveInputs(camera=args.camera, uwb=args.uwb, calibration=args.calibration,
                        detector=args.detector, detections=args.detections,
                        pace=args.pace == "realtime", duration_s=args.duration)
    err = sys.stderr

    def say(text: str) -> None:
        if not args.quiet:
            print(f"  live: {text}", file=err, flush=True)

    s = _with_stop(lambda stop: run_live(
        inputs, args.out, config, live, serve=_serve(args.serve), events=args.events,
        stop=stop, on_view=lambda url: say(f"live view at {url}"), say=say,
        force=args.force))
    for note in s.get("warnings", []) + s.get("uwb_warnings", []):
        print(f"optincam live: warning: {note}", file=sys.stderr)
    c = s["counts"]
    print(f"live ({s['status']}): {c['frames_processed']} frames processed, "
          f"{c['frames_dropped']} dropped, {c['segments']} segments, "
          f"{s['fps_processed']} fps -> {args.out}",
          file=sys.stderr if args.events == "-" else sys.stdout)
    return 0
