"""Frames in for ``optincam live``: a camera, a network stream or a video file, read in a
thread and stamped on arrival.

A camera (``0``, ``1``, ... or ``/dev/videoN``) or a stream (``rtsp://``, ``http://``) is
read as fast as it delivers; each frame is stamped with the session clock when it
arrives. At most ``max_queue`` frames wait for the pipeline (a short burst of work, such
as a decision tick, passes without loss): when another arrives, the oldest waiting is
dropped and counted (``dropped``), so a slow pipeline shows fewer frames, never older
ones.

A video file is a replay: each frame keeps its presentation time in the file (seconds
from its first frame, variable frame rates included). A recording folder is a replay of
its video with the times of its ``frames.csv`` (frame ``i`` at row ``i``'s ``t_s``, on
the clock its ``uwb.csv`` shares; a container's own rate may be another, e.g. PETS 2009's
AVI): replaying a recording this way decides as ``optincam run --online`` on it.
``pace=True`` releases a frame when the session clock reaches its time (a camera played
back at real rate, dropping as a camera would); ``pace=False`` hands over every frame,
waiting for the pipeline (a recording re-run as fast as it goes, nothing dropped).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from optincam.io.errors import InputFileError

#: How long a camera or stream may deliver nothing before the source gives up, seconds
#: (a camera that is unplugged or a stream that stalls: the session ends with an error
#: rather than waiting for ever; several seconds covers a stream's reconnection).
STALL_TIMEOUT_S = 10.0


@dataclass
class SessionClock:
    """The session clock of ``live`` and ``record``: real time since ``t0`` (set when the
    capture starts), or, for an unpaced replay (``follow_frames``), the time of the latest
    frame taken (``frame_t``)."""

    follow_frames: bool
    t0: float = field(default_factory=time.monotonic)
    frame_t: float = 0.0

    def __call__(self) -> float:
        return self.frame_t if self.follow_frames else time.monotonic() - self.t0


@dataclass(frozen=True)
class CapturedFrame:
    """One frame as the pipeline receives it.

    Attributes:
        index: Frame number in arrival order (0, 1, ...; dropped frames keep theirs).
        t_s: Session-clock time (device) or presentation time (file), seconds.
        image: (H, W, 3) uint8 BGR.
        detections: Its detections, once a :class:`DetectingSource` ran the detector.
    """

    index: int
    t_s: float
    image: np.ndarray
    detections: Any = None


def is_device(spec: str) -> bool:
    """Whether ``spec`` names a camera or a stream (an index, a ``/dev/`` path such as
    ``/dev/video0`` or ``/dev/v4l/by-id/...``, a URL), else a video file or folder."""
    return spec.isdigit() or spec.startswith("/dev/") or "://" in spec


class FrameSource:
    """Frames of a camera, a stream or a video file, read in a thread (module docstring).

    Args:
        spec: ``0`` (camera index), ``/dev/videoN``, ``rtsp://...`` / ``http://...``, a
            video file, or a recording folder (its video at its ``frames.csv`` times).
        clock: The session clock, seconds (stamps device frames; paces file replays).
        pace: A file is released at its frames' times (True) or handed over frame by frame
            as the pipeline takes them (False). Devices are always live.
        max_queue: Most frames waiting for the pipeline (live and paced).
        stall_timeout_s: A camera or stream silent this long is an error.

    Raises:
        InputFileError: A video file that does not exist or cannot be opened.
        OSError: A camera or stream that cannot be opened.
    """

    def __init__(self, spec: str, clock: Callable[[], float], *, pace: bool = True,
                 max_queue: int = 1, stall_timeout_s: float = STALL_TIMEOUT_S) -> None:
        import cv2

        self.spec = spec
        self.device = is_device(spec)
        self.clock = clock
        self.pace = pace or self.device
        self._times: np.ndarray | None = None
        if not self.device and Path(spec).is_dir():
            spec, self._times = _recording_video(Path(spec))
        elif not self.device and not Path(spec).is_file():
            raise InputFileError(spec, "video file not found")
        elif not self.device and _is_recording_video(Path(spec)):
            # a recording's own video: its frames.csv holds the times its uwb.csv shares
            spec, self._times = _recording_video(Path(spec).parent)
        src: int | str = int(spec) if spec.isdigit() else spec
        self._cap = cv2.VideoCapture(src)
        if not self._cap.isOpened():
            if self.device:
                raise OSError(f"{spec}: cannot open the camera or stream")
            raise InputFileError(spec, "cannot open the video (not a video OpenCV reads)")
        fps = float(self._cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.nominal_fps = fps if 0 < fps < 1000 else None
        if self._times is not None and len(self._times) > 1:
            self.nominal_fps = float((len(self._times) - 1)
                                     / (self._times[-1] - self._times[0]))
        self.notes: list[str] = []
        self.nonincreasing = 0
        self.dropped = 0
        self.captured = 0
        self.max_queue = max(1, int(max_queue))
        self.stall_timeout_s = float(stall_timeout_s)
        self._queue: deque[CapturedFrame] = deque()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._done = False
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        """Start the reader thread."""
        self._thread = threading.Thread(target=self._run, name="optincam-frames",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and release the camera or file (idempotent)."""
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        if self._thread is None:
            self._cap.release()  # never started; else the reader thread releases it

    @property
    def finished(self) -> bool:
        """The file ended (or the source failed) and its last frame was taken."""
        with self._cond:
            return self._done and not self._queue and self._error is None

    @property
    def error(self) -> BaseException | None:
        """What stopped the reader thread, if anything went wrong."""
        return self._error

    def read(self, timeout_s: float = 0.5) -> CapturedFrame | None:
        """The oldest frame waiting, waiting up to ``timeout_s`` for one (None: none came).

        Raises:
            OSError: The camera or stream failed (stalled, unplugged).
        """
        with self._cond:
            if not self._queue and not self._done:
                self._cond.wait(timeout_s)
            fr = self._queue.popleft() if self._queue else None
            self._cond.notify_all()
        if fr is None and self._error is not None:
            raise self._error
        return fr

    # ------------------------------------------------------------------ thread
    def _put(self, fr: CapturedFrame) -> bool:
        """Hand ``fr`` over: live, dropping the oldest waiting frame where ``max_queue``
        wait; unpaced, waiting until the last was taken. False where the source is
        stopping."""
        with self._cond:
            if not self.pace:
                while self._queue and not self._stop.is_set():
                    self._cond.wait(0.1)
            elif len(self._queue) >= self.max_queue:
                self._queue.popleft()
                self.dropped += 1
            if self._stop.is_set():
                return False
            self._queue.append(fr)
            self.captured += 1
            self._cond.notify_all()
        return True

    def _wait_until(self, t_s: float) -> None:
        while not self._stop.is_set():
            left = t_s - self.clock()
            if left <= 0:
                return
            self._stop.wait(min(left, 0.05))

    def _run(self) -> None:
        import cv2

        index = 0
        last_ok = time.monotonic()
        last_t = -math.inf
        t_first: float | None = None
        try:
            while not self._stop.is_set():
                ok, image = self._cap.read()
                if not ok:
                    if not self.device:
                        break  # the end of the file
                    if time.monotonic() - last_ok > self.stall_timeout_s:
                        raise OSError(f"{self.spec}: no frame for {self.stall_timeout_s:g} s "
                                      "(camera unplugged or stream stalled)")
                    self._stop.wait(0.01)
                    continue
                last_ok = time.monotonic()
                if self.device:
                    t = self.clock()
                elif self._times is not None:
                    if index >= len(self._times):
                        break  # frames.csv ends: as run, the video's extra frames unused
                    t = float(self._times[index])
                    if self.pace:
                        self._wait_until(t)
                else:
                    pos = float(self._cap.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
                    t_first = pos if t_first is None else t_first
                    t = round(pos - t_first, 6)  # as frames.csv writes times
                    if self.pace:
                        self._wait_until(t)
                if t <= last_t:  # a repeated or earlier time (a file's pts, a coarse
                    self.nonincreasing += 1  # clock): the frame is left out, counted
                    index += 1
                    continue
                last_t = t
                if not self._put(CapturedFrame(index, float(t), image)):
                    break
                index += 1
        except BaseException as e:  # noqa: BLE001 (re-raised by read())
            self._error = e
        finally:
            self._cap.release()  # here, not in stop(): never under a read in progress
            with self._cond:
                self._done = True
                self._cond.notify_all()


def _is_recording_video(video: Path) -> bool:
    """Whether ``video`` is the video of a recording folder (beside its ``frames.csv``)."""
    from optincam.io.recording import find_video

    folder = video.parent
    return (folder / "frames.csv").is_file() and find_video(folder) == video


def _recording_video(folder: Path) -> tuple[str, np.ndarray]:
    """The video of a recording folder and its frames' times (``frames.csv``)."""
    from optincam.io.recording import find_video
    from optincam.io.tables import Frames

    video = find_video(folder)
    if video is None:
        raise InputFileError(folder, "a recording folder without a video (video.*)")
    return str(video), Frames.from_csv(folder / "frames.csv").t_s


class DetectingSource:
    """A :class:`FrameSource` whose frames are detected in a thread of their own, so that
    detecting frame ``n + 1`` overlaps the pipeline's work on frame ``n`` (the detector
    and the segmenter release the interpreter lock while they compute).

    The thread takes the newest frame, detects it and waits until the pipeline took the
    previous one: while it waits, the source keeps only the newest frame (live) or waits
    too (an unpaced file), so nothing queues up behind a slow pipeline.

    Args:
        frames: The source (started here).
        detector: A :class:`~optincam.vision.detectors.Detector`.
    """

    def __init__(self, frames: FrameSource, detector: Any) -> None:
        self.frames, self.detector = frames, detector
        self.seconds = 0.0
        self._needs_image = getattr(detector, "needs_image", True)
        self._slot: CapturedFrame | None = None
        self._cond = threading.Condition()
        self._done = False
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="optincam-detect",
                                        daemon=True)

    def start(self) -> None:
        """Start the source and the detection thread."""
        self.frames.start()
        self._thread.start()

    def stop(self) -> None:
        """Stop both (idempotent)."""
        self.frames.stop()
        with self._cond:
            self._done = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    @property
    def finished(self) -> bool:
        """The source ended and its last frame was taken."""
        with self._cond:
            return self._done and self._slot is None and self.error is None

    @property
    def error(self) -> BaseException | None:
        """What stopped the detector or the source, if anything went wrong."""
        return self._error or self.frames.error

    def read(self, timeout_s: float = 0.5) -> CapturedFrame | None:
        """The next detected frame, waiting up to ``timeout_s`` (None: none yet).

        Raises:
            Whatever stopped the source or the detector.
        """
        with self._cond:
            if self._slot is None and not self._done:
                self._cond.wait(timeout_s)
            fr, self._slot = self._slot, None
            self._cond.notify_all()
        if fr is None and self.error is not None:
            raise self.error
        return fr

    def _run(self) -> None:
        try:
            while True:
                fr = self.frames.read(timeout_s=0.2)
                if fr is None:
                    if self.frames.finished or self._done:
                        break
                    continue
                t0 = time.perf_counter()
                det = self.detector.detect(fr.image if self._needs_image else None, fr.index)
                self.seconds += time.perf_counter() - t0
                with self._cond:
                    while self._slot is not None and not self._done:
                        self._cond.wait(0.1)
                    if self._done:
                        break
                    self._slot = replace(fr, detections=det)
                    self._cond.notify_all()
        except BaseException as e:  # noqa: BLE001 (re-raised by read())
            self._error = e
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()
