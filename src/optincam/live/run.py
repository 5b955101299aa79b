"""``optincam live``: capture, the online pipeline, segments, events and the live view, in
one loop (:func:`run_live`).

The main thread takes the newest frame (:class:`~optincam.live.frames.FrameSource`, detected
in a thread of its own: :class:`~optincam.live.frames.DetectingSource`),
the readings that arrived (:class:`~optincam.live.uwb_source.UwbSource`), and gives them
to the :class:`~optincam.live.session.LiveSession`; each frame it decides is written to
the current segment, sent to the live view and, as JSON lines, to the events stream.
``live.json`` (the resolved configuration, counts, the time per stage) is rewritten at
each segment's end and when the session stops, so a crash leaves it as of the last
complete segment.
"""

from __future__ import annotations

import json
import math
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np

from optincam.config import LiveConfig, RunConfig, to_dict
from optincam.io.calibration import Calibration
from optincam.io.csvio import write_text_atomic
from optincam.io.errors import InputFileError
from optincam.live.frames import DetectingSource, FrameSource, SessionClock, is_device

__all__ = ["LiveInputs", "run_live"]


@dataclass(frozen=True)
class LiveInputs:
    """What ``optincam live`` reads.

    Attributes:
        camera: ``0`` / ``/dev/videoN`` / ``rtsp://...`` / a video file.
        uwb: ``serial:PORT?format=F[&baud=B]`` / ``FILE[?format=F]``
            (:func:`optincam.live.uwb_source.parse_uwb_spec`).
        calibration: ``calibration.json``.
        detector: ONNX detector (None: the default YOLOX-Nano).
        detections: Saved detections of a replayed video (``detections.csv``, by frame
            number) instead of a detector.
        pace: Replay files at real rate (True) or as fast as the pipeline goes (False;
            every input must then be a file).
        duration_s: Stop after this much session time (None: at the end of the input or
            when stopped).
    """

    camera: str
    uwb: str
    calibration: str | Path
    detector: str | Path | None = None
    detections: str | Path | None = None
    pace: bool = True
    duration_s: float | None = None


#: Memory for the frames waiting for their decision above which ``live`` warns, bytes
#: (2 GiB: a quarter of a small 8-GB machine; a 1080p camera at 30 fps with a 10-s delay
#: needs about 2 GB).
WAITING_WARN_BYTES = 2 * 2**30


def _waiting_bytes(calib: Calibration, config: RunConfig, live: LiveConfig,
                   fps: float) -> float:
    """Bytes of the frames that wait for their decision (delay + tick + queue)."""
    w, h = calib.camera.image_size
    seconds = float(config.online.delay_s) + live.tick_s + live.queue_s
    return seconds * fps * w * h * 3


def _check_inputs(inputs: LiveInputs, config: RunConfig, live: LiveConfig, out: Path,
                  force: bool) -> None:
    """Refuse what would silently give wrong output (``ValueError``)."""
    import shutil

    camera_live = is_device(inputs.camera)
    if not inputs.pace and (camera_live or inputs.uwb.startswith("serial:")):
        raise ValueError("--pace none replays files as fast as the pipeline goes: the "
                         "camera and the UWB input must both be files")
    if inputs.detections is not None and camera_live:
        raise ValueError("--detections are a replayed video's saved boxes, by frame "
                         "number: they cannot stand for a live camera's people")
    need = float(config.online.delay_s) + live.tick_s
    if live.history_s < need + 1.0:
        raise ValueError(f"live.history_s ({live.history_s:g} s) must be at least the "
                         f"delay plus the tick plus 1 s ({need + 1.0:g} s): a frame is "
                         "decided from the history that ends delay_s after it")
    earlier = [out / "live.json", out / "identities.csv", out / "segments"]
    if any(p.exists() for p in earlier):
        if not force:
            raise ValueError(f"{out}: holds an earlier session (live.json, segments/); "
                             "give another --out, or --force to replace it")
        for p in earlier + [out / "uwb_raw.log"]:
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()


def _detector(inputs: LiveInputs):  # noqa: ANN202 (a Detector)
    from optincam.io.tables import Detections
    from optincam.vision.detectors import SavedDetections, load_detector

    if inputs.detections is not None:
        return SavedDetections(Detections.from_csv(inputs.detections))
    return load_detector(inputs.detector or "yolox_nano")


def run_live(inputs: LiveInputs, out_dir: str | Path, config: RunConfig | None = None,
             live: LiveConfig | None = None, *, serve: tuple[str, int] | None = None,
             events: str | Path | None = None, stop: threading.Event | None = None,
             on_view: Callable[[str], None] | None = None,
             say: Callable[[str], None] | None = None, force: bool = False) -> dict:
    """Run a live session until the input ends, ``duration_s`` passes or ``stop`` is set.

    Args:
        inputs: The camera, the UWB device and the calibration.
        out_dir: Output folder (``segments/``, ``identities.csv``, ``live.json``,
            ``uwb_raw.log`` for a serial device).
        config: The pipeline's settings (``online.delay_s``: the output delay).
        live: The session's settings.
        serve: ``(host, port)`` of the live view (None: no view).
        events: A JSON-lines file (or ``-``: standard output) for every decided row.
        stop: Set it to end the session cleanly (the CLI sets it on Ctrl-C / SIGTERM).
        on_view: Called with the live view's address once it serves.
        say: Progress lines.
        force: Write into an ``out_dir`` that holds an earlier session (its files are
            removed first; without it such a folder is refused, never overwritten).

    Returns:
        The summary written to ``live.json``.
    """
    from optincam.live.segments import SegmentWriter
    from optincam.live.session import LiveSession
    from optincam.live.uwb_source import UwbSource
    from optincam.masking.stage import make_masker
    from optincam.masking.styles import MaskStyle
    from optincam.pipeline import load_nlos_detector

    config = config or RunConfig()
    live = live or LiveConfig()
    stop = stop or threading.Event()
    out = Path(out_dir)
    _check_inputs(inputs, config, live, out, force)
    out.mkdir(parents=True, exist_ok=True)
    calib = Calibration.from_json(inputs.calibration)
    m = config.masking
    background = None
    if m.background_image is not None:
        from optincam.masking.background import load_background

        background = load_background(m.background_image)
        if (background.shape[1], background.shape[0]) != tuple(calib.camera.image_size):
            raise InputFileError(m.background_image, f"{background.shape[1]}x"
                                 f"{background.shape[0]} pixels, but the camera's image "
                                 f"size is {list(calib.camera.image_size)}")
    clock = SessionClock(follow_frames=not inputs.pace)
    camera = FrameSource(inputs.camera, clock, pace=inputs.pace)
    camera.max_queue = max(1, int(math.ceil(live.queue_s * (camera.nominal_fps or 10.0))))
    detector = _detector(inputs)
    frames = DetectingSource(camera, detector)
    uwb = UwbSource(inputs.uwb, clock, raw_log=out / "uwb_raw.log"
                    if inputs.uwb.startswith("serial:") else None,
                    clock_offset_s=calib.clock_offset_s)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        masker = make_masker(config)  # box masking where silhouettes are unavailable
    notes = [str(w.message) for w in caught] + camera.notes
    waiting = _waiting_bytes(calib, config, live, camera.nominal_fps or 30.0)
    if waiting > WAITING_WARN_BYTES:
        notes.append(f"frames wait {config.online.delay_s + live.tick_s:g} s for their "
                     f"decision at full resolution: about {waiting / 2**30:.1f} GiB of "
                     "memory (a shorter --delay or a smaller camera resolution needs less)")
    if config.detect_every != 1:
        notes.append(f"detect_every {config.detect_every} is a setting of run; live "
                     "detects every frame it takes (a slow machine drops frames instead)")
    for note in notes:  # at the start, not only in live.json at the end
        if say is not None:
            say(f"warning: {note}")
    session = LiveSession(calib, detector, masker, MaskStyle(m.style),
                          config, live, camera.nominal_fps, background,
                          load_nlos_detector(calib))
    writer = SegmentWriter(out, live.segment_s, camera.nominal_fps or 10.0)
    view = None
    if serve is not None:
        from optincam.live.view import LiveView

        view = LiveView(*serve)
    summary: dict = {}
    outs = _Outputs(writer, view, _open_events(events), session, camera, clock,
                    timed=inputs.pace)

    def write_summary(status: str) -> None:
        summary.clear()
        summary.update(_summary(status, inputs, config, live, calib, camera, uwb, session,
                                writer, clock))
        summary["timings_s"]["detection"] = round(frames.seconds, 4)
        summary["latency_s"] = outs.latency()
        summary["masking_mode"] = "silhouette" if hasattr(masker, "segmenter") else "box"
        summary["warnings"] = notes
        write_text_atomic(out / "live.json", json.dumps(summary, indent=2, default=str))

    status = "running"
    try:
        uwb.start()
        clock.t0 = time.monotonic()
        frames.start()
        if view is not None:
            view.start()
            if on_view is not None:
                on_view(view.url)
        segments_done = 0
        while not stop.is_set():
            if inputs.duration_s is not None and clock() >= inputs.duration_s:
                break
            fr = frames.read(timeout_s=0.2)  # raises what stopped the camera or detector
            if fr is None:
                if frames.finished:
                    break
                continue
            if not inputs.pace:
                clock.frame_t = fr.t_s
            session.add_readings(uwb.poll())
            outs.deliver(session.add_frame(fr.index, fr.t_s, fr.image, fr.detections))
            if writer.n_segments > segments_done:
                segments_done = writer.n_segments
                write_summary("running")
                if say is not None:
                    say(f"segment {segments_done} written ({writer.frames_written} frames, "
                        f"{camera.dropped} dropped)")
        status = "stopped" if stop.is_set() else "ended"
        session.add_readings(uwb.poll())
        outs.deliver(session.finish())
    except BaseException:
        status = "failed"
        raise
    finally:
        frames.stop()
        uwb.stop()
        if outs.player is not None:
            outs.player.close()
        if view is not None:
            view.stop()
        if outs.ev is not None and outs.ev.name != "<stdout>":
            outs.ev.close()
        if status != "failed":
            writer.close(out)
        else:
            writer.close_segment()  # the frames decided so far are kept
        write_summary(status)
    return summary


class _ViewPlayer:
    """Plays the decided frames out to the live view at their own pace: a tick decides a
    second of frames at once, and published at once the browser would see one of them
    and then a frozen picture. Each frame is published at the time of the first frame of
    the play plus its time after it (a tick later than it was decided, at most); where
    the player falls behind by more than ``slack_s`` it restarts from the newest frame.

    Args:
        view: The :class:`~optincam.live.view.LiveView`.
        slack_s: How far behind the player may fall before it skips ahead.
    """

    def __init__(self, view, slack_s: float) -> None:  # noqa: ANN001
        self.view, self.slack_s = view, float(slack_s)
        self._items: deque[tuple[float, np.ndarray, dict]] = deque()
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="optincam-view", daemon=True)
        self._thread.start()

    def put(self, t_s: float, image: np.ndarray, state: dict) -> None:
        with self._cond:
            self._items.append((t_s, image, state))
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        base: tuple[float, float] | None = None  # (wall time, frame time) of the play
        while True:
            with self._cond:
                while not self._items and not self._stop:
                    self._cond.wait(0.5)
                if self._stop:
                    return
                t, image, state = self._items.popleft()
                behind = self._items[-1][0] - t if self._items else 0.0
            now = time.monotonic()
            if base is None or behind > self.slack_s or t < base[1]:
                base = (now, t)
            wait = base[0] + (t - base[1]) - now
            if wait > 0:
                time.sleep(min(wait, self.slack_s))
            self.view.publish(image, state)


class _Outputs:
    """Where each decided frame goes: the segment, the events stream, the live view; and
    how long after it was taken it went (paced or live inputs)."""

    def __init__(self, writer, view, ev: TextIO | None, session, frames: FrameSource,  # noqa: ANN001
                 clock: SessionClock, timed: bool) -> None:
        self.writer, self.view, self.ev = writer, view, ev
        self.session, self.frames, self.clock, self.timed = session, frames, clock, timed
        self.latency_s: list[float] = []
        self.player = _ViewPlayer(view, 2.0 * session.live.tick_s + 0.5) \
            if view is not None and timed else None

    def deliver(self, emitted: list) -> None:
        from optincam.io.events import identity_events

        for e in emitted:
            self.writer.write(e.image, e.t_s, e.index, e.identities)
            if self.timed:
                self.latency_s.append(self.clock() - e.t_s)
            if self.ev is not None:
                for item in identity_events(e.identities):
                    self.ev.write(json.dumps(item, allow_nan=False) + "\n")
                self.ev.flush()
            if self.player is not None:
                self.player.put(e.t_s, e.image, self._state(e))
            elif self.view is not None:
                self.view.publish(e.image, self._state(e))

    def _state(self, e) -> dict:  # noqa: ANN001
        cal = self.session.calibration
        st = dict(e.state)
        st.update(fps=round(self.session.fps, 2), dropped_frames=self.frames.dropped,
                  delay_s=self.session.delay_s,
                  anchor_xy_m=[float(v) for v in cal.anchor.position_m[:2]],
                  camera_xy_m=[float(v) for v in cal.camera.centre_world_m[:2]])
        return st

    def latency(self) -> dict | None:
        """Median, 95th percentile and largest latency (None: unpaced, or no frame)."""
        if not self.latency_s:
            return None
        v = np.asarray(self.latency_s)
        return {"median": round(float(np.median(v)), 3),
                "p95": round(float(np.quantile(v, 0.95)), 3), "max": round(float(v.max()), 3)}


def _open_events(events: str | Path | None) -> TextIO | None:
    import sys

    if events is None:
        return None
    if str(events) == "-":
        return sys.stdout
    return open(events, "w", encoding="utf-8")  # noqa: SIM115 (closed by run_live)


def _summary(status: str, inputs: LiveInputs, config: RunConfig, live: LiveConfig,
             calib: Calibration, frames: FrameSource, uwb, session, writer,  # noqa: ANN001
             clock: SessionClock) -> dict:
    from optincam import __version__

    elapsed = clock()
    return {
        "optincam_version": __version__,
        "status": status,
        "inputs": {"camera": inputs.camera, "uwb": inputs.uwb,
                   "calibration": str(inputs.calibration),
                   "detector": str(inputs.detections or inputs.detector or "yolox_nano"),
                   "pace": "realtime" if inputs.pace else "none"},
        "config": to_dict(config), "live": to_dict(live), "calibration": calib.to_dict(),
        "counts": {"frames_captured": frames.captured, "frames_dropped": frames.dropped,
                   "frames_nonincreasing_time": frames.nonincreasing,
                   "frames_processed": session.frames_in,
                   "frames_written": writer.frames_written,
                   "segments": writer.n_segments, "ticks": session.ticks,
                   **{f"uwb_{k}": v for k, v in uwb.stats.items()}},
        "uwb_warnings": list(uwb.warnings),
        "session_s": round(elapsed, 3),
        "fps_processed": round(session.fps, 2),
        "timings_s": {k: round(v, 4) for k, v in session.seconds.items()},
    }
