"""Build a recording folder from your own video, a UWB log and a ``camera.json``.

:func:`import_video` writes the folder of ``../shared/spec/interfaces.md`` (``uwb.csv``,
``frames.csv``, ``camera.json``, ``video.<ext>``, optionally ``detections.csv``);
``optincam import-video`` is its command line (:mod:`optincam.io.importer_cli`).

Decisions:

* **Frame times** come from the container, one per *decoded* frame, in decoding output
  (presentation) order: ``pts * time_base`` of each frame as PyAV decodes it, so a
  variable-frame-rate video gets its real times. Frame ``i`` of ``frames.csv`` is the
  ``i``-th decoded frame, as the pipeline's OpenCV reader counts them (both use FFmpeg's
  demuxers). A frame without a time (a raw ``.h264`` stream has none) or with a time not
  after the previous frame's (a repeated or decreasing pts: a broken container) is an
  error naming the frame; ``fps=F`` (``--fps``) then replaces the container's times by
  ``i / F``, the one documented way round a broken or timeless container.
* **Clocks**: the spec's ``t_camera = t_uwb + clock_offset_s`` (as ``optincam simulate
  --clock-offset S`` writes: UWB times are camera times minus ``S``).
  ``clock_offset_s=S`` (``--clock-offset S``) moves the video's times onto the UWB clock:
  ``t_s = t_video - S``, so the recording needs a calibration offset of 0. ``t0_s=S``
  (``--t0 S``) instead says that the first frame was taken at UWB time ``S``:
  ``t_s = t_video - t_video[0] + S``. Neither: the container's times as they are (often
  starting at 0; an MPEG-TS may start elsewhere).
* **The video** is linked (an absolute symlink to the resolved source, so the folder may
  move but the video may not) or copied (``copy=True``) as ``video.<ext>``, ``ext`` the
  source's suffix in lower case. A suffix the recording reader does not look for
  (:data:`~optincam.io.recording.VIDEO_SUFFIXES`) is refused with a remux hint: renaming
  would hide the real container from whoever reads the folder.
* **The folder** is built in a temporary folder beside ``out``, loaded with
  :func:`~optincam.io.recording.load_recording` there, and only then renamed into place;
  a failure leaves nothing behind. An existing non-empty ``out`` is refused unless
  ``force``; inputs inside ``out`` are refused even then (replacing ``out`` would delete
  them).
* **The camera** must describe the video's frames: its ``image_size`` must equal the size
  of every decoded frame and of the first frame as OpenCV (the pipeline's reader, which
  applies a phone's rotation metadata) decodes it.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path

import numpy as np

from optincam.io.csvio import _UMASK
from optincam.io.errors import InputFileError
from optincam.io.jsonio import read_camera
from optincam.io.recording import VIDEO_SUFFIXES, Recording, load_recording
from optincam.io.tables import Detections, Frames, UwbReadings

__all__ = ["ImportResult", "VideoTimes", "check_frame_times", "import_video",
           "read_video_times"]


@dataclass(frozen=True)
class VideoTimes:
    """What the container says about its frames.

    Attributes:
        t_s: (N,) presentation time of each decoded frame, seconds (container clock).
        size: ``(width, height)`` of the frames.
        codec: The video codec's name.
        container: The container format's name.
    """

    t_s: np.ndarray
    size: tuple[int, int]
    codec: str
    container: str


@dataclass(frozen=True)
class ImportResult:
    """An imported recording.

    Attributes:
        recording: The folder, as :func:`load_recording` reads it.
        video_times: The container's frame times and size.
        linked: Whether the video is a symlink (else a copy).
        warnings: Things worth a look (e.g. UWB and video times that do not overlap).
    """

    recording: Recording
    video_times: VideoTimes
    linked: bool
    warnings: list[str] = field(default_factory=list)


def check_frame_times(video: str | Path, times: Sequence[float | None]) -> np.ndarray:
    """The frame times as an array, refusing a missing, non-finite, repeated or
    decreasing one.

    Raises:
        InputFileError: Naming the video and the (0-based) frame.
    """
    hint = " (pass --fps F to use i / F instead of the container's times)"
    out = np.empty(len(times))
    for i, t in enumerate(times):
        if t is None or not math.isfinite(t):
            raise InputFileError(video, f"frame {i} has no presentation time{hint}")
        if i and t <= out[i - 1]:
            what = "repeats" if t == out[i - 1] else "goes back from"
            raise InputFileError(video, f"frame {i}: presentation time {t:.6f} s {what} "
                                        f"frame {i - 1}'s {out[i - 1]:.6f} s (the container's "
                                        f"times are broken){hint}")
        out[i] = t
    return out


def read_video_times(path: str | Path, fps: float | None = None,
                     progress: Callable[[str, float], None] | None = None) -> VideoTimes:
    """Decode every frame of the first video stream and return its times and size.

    Args:
        path: Any file PyAV reads.
        fps: If given, frame ``i`` is at ``i / fps`` (the container's times are ignored).
        progress: Optional ``(stage, fraction)`` callback.

    Raises:
        InputFileError: PyAV cannot open or decode it, it has no video stream or no frame,
            the frames change size, or (without ``fps``) a frame time is missing or not
            after the previous one.
    """
    import av

    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "video file not found")
    try:
        container = av.open(str(path))
    except av.FFmpegError as e:
        raise InputFileError(path, f"PyAV cannot open this video ({e})") from None
    times: list[float | None] = []
    size: tuple[int, int] | None = None
    try:
        if not container.streams.video:
            raise InputFileError(path, "the file has no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        n_guess = stream.frames or 0
        try:
            for frame in container.decode(stream):
                i = len(times)
                wh = (int(frame.width), int(frame.height))
                if size is None:
                    size = wh
                elif wh != size:
                    raise InputFileError(path, f"frame {i} is {wh[0]}x{wh[1]} pixels, frame 0 "
                                               f"{size[0]}x{size[1]} (frames must keep one "
                                               "size)")
                tb = frame.time_base or stream.time_base
                times.append(None if frame.pts is None or tb is None
                             else float(Fraction(frame.pts) * Fraction(tb)))
                if progress is not None and n_guess and i % 100 == 0:
                    progress("reading frame times", min(i / n_guess, 0.99))
        except av.FFmpegError as e:
            raise InputFileError(path, f"cannot decode frame {len(times)} ({e})") from None
        codec = stream.codec_context.name
        fmt = container.format.name
    finally:
        container.close()
    if size is None:
        raise InputFileError(path, "no frame can be decoded from this video")
    if progress is not None:
        progress("reading frame times", 1.0)
    if fps is not None:
        t = np.arange(len(times)) / float(fps)
    else:
        t = check_frame_times(path, times)
    return VideoTimes(t_s=t, size=size, codec=codec, container=fmt)


def _opencv_size(path: Path) -> tuple[int, int] | None:
    """The size of the first frame as OpenCV decodes it, or None if it cannot."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            return None
        ok, img = cap.read()
        return (int(img.shape[1]), int(img.shape[0])) if ok and img is not None else None
    finally:
        cap.release()


def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
    except ValueError:
        return False
    return True


def _check_out(out: Path, force: bool, inputs: Sequence[Path]) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: --out exists and is not a folder")
    for p in inputs:
        if _inside(p, out):
            raise ValueError(f"{p} is inside the output folder {out}: choose another "
                             "output folder (the import replaces it)")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise ValueError(f"{out} exists and is not empty; choose another folder or pass "
                         "--force to replace it")


def _replace_folder(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``, replacing an existing ``out`` (moved aside first)."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old."))
    os.replace(out, old / out.name)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(old / out.name, out)
        raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


def import_video(video: str | Path, uwb: str | Path, camera: str | Path, out: str | Path,
                 *, uwb_format: str | None = None, uwb_options: object | None = None,
                 uwb_time: str = "auto", uwb_anchor_id: str = "0",
                 detections: str | Path | None = None, clock_offset_s: float | None = None,
                 t0_s: float | None = None, fps: float | None = None, copy: bool = False,
                 force: bool = False,
                 progress: Callable[[str, float], None] | None = None) -> ImportResult:
    """Build the recording folder ``out`` from a video, a UWB log and a camera.

    Args:
        video: The video (any container PyAV reads; suffix one of ``VIDEO_SUFFIXES``).
        uwb: A spec ``uwb.csv`` (``uwb_format`` None: validated, then copied) or a device
            log in ``uwb_format`` (converted by :func:`optincam.io.devices.convert`).
        camera: ``camera.json``; its ``image_size`` must be the video's frame size.
        out: The recording folder to write.
        uwb_format: A key of :data:`optincam.io.devices.FORMATS`, or None.
        uwb_options: :class:`optincam.io.devices.ReadOptions` for the device reader.
        uwb_time: ``auto``, ``sensor`` or ``host`` (device logs).
        uwb_anchor_id: ``anchor_id`` written for a device log.
        detections: A ``detections.csv`` to include, or None.
        clock_offset_s: ``t_camera = t_uwb + S``: frame times become ``t_video - S``.
        t0_s: The first frame's UWB time: frame times become ``t_video - t_video[0] + S``.
        fps: Use ``i / fps`` as frame times instead of the container's.
        copy: Copy the video instead of linking it.
        force: Replace a non-empty ``out``.
        progress: Optional ``(stage, fraction)`` callback.

    Raises:
        InputFileError: An input is unreadable or inconsistent (named in the message).
        ValueError: Bad arguments or an ``out`` that may not be replaced.
    """
    video, uwb, camera, out = Path(video), Path(uwb), Path(camera), Path(out)
    det = None if detections is None else Path(detections)
    if clock_offset_s is not None and t0_s is not None:
        raise ValueError("give --clock-offset or --t0, not both")
    for name, v in (("--clock-offset", clock_offset_s), ("--t0", t0_s)):
        if v is not None and not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v}")
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"--fps must be positive, got {fps}")
    ext = video.suffix.lower()
    if ext not in VIDEO_SUFFIXES:
        raise InputFileError(video, f"suffix {video.suffix or '(none)'!r} is not one a "
                                    f"recording's video may have ({', '.join(VIDEO_SUFFIXES)}"
                                    f"); remux it first, e.g. ffmpeg -i {video.name} -c copy "
                                    f"{video.stem}.mkv")
    for p, what in ((video, "video"), (uwb, "UWB"), (camera, "camera"), (det, "detections")):
        if p is not None and not p.is_file():
            raise InputFileError(p, f"{what} file not found")
    _check_out(out, force, [p for p in (video, uwb, camera, det) if p is not None])

    # validate everything from the user's own paths first, so errors name their files
    cam = read_camera(camera)
    times = read_video_times(video, fps=fps, progress=progress)
    want = tuple(int(v) for v in cam.image_size)
    if times.size != want:
        raise InputFileError(camera, f"image_size is {want[0]}x{want[1]} but the video "
                                     f"{video.name}'s frames are {times.size[0]}x"
                                     f"{times.size[1]} pixels (a camera.json of this camera "
                                     "at this resolution is needed)")
    cv_size = _opencv_size(video)
    if cv_size is None:
        raise InputFileError(video, "OpenCV (the pipeline's video reader) cannot decode "
                                    "this video")
    if cv_size != want:
        raise InputFileError(camera, f"image_size is {want[0]}x{want[1]} but OpenCV, the "
                                     f"pipeline's video reader, decodes {video.name} as "
                                     f"{cv_size[0]}x{cv_size[1]} (rotation metadata?)")
    t = times.t_s
    if clock_offset_s is not None:
        t = t - clock_offset_s
    elif t0_s is not None:
        t = t - t[0] + t0_s
    frames = Frames(frame=np.arange(len(t)), t_s=t)
    dets = None
    if det is not None:
        dets = Detections.from_csv(det)
        if len(dets) and int(dets.frame.max()) >= len(t):
            raise InputFileError(det, f"detections refer to frame {int(dets.frame.max())}, "
                                      f"beyond the video's last frame {len(t) - 1}")
    if uwb_format is None:
        readings = UwbReadings.from_csv(uwb)

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.import."))
    try:
        if uwb_format is None:
            shutil.copyfile(uwb, tmp / "uwb.csv")
        else:
            from optincam.io.devices import convert

            readings = convert(uwb_format, uwb, tmp / "uwb.csv", uwb_options,  # type: ignore[arg-type]
                               time=uwb_time, anchor_id=uwb_anchor_id)
        shutil.copyfile(camera, tmp / "camera.json")
        frames.to_csv(tmp / "frames.csv")
        if det is not None:
            shutil.copyfile(det, tmp / "detections.csv")
        target = tmp / f"video{ext}"
        if copy:
            shutil.copyfile(video, target)
        else:
            os.symlink(video.resolve(), target)
        load_recording(tmp)  # the proof: what optincam run will read
        os.chmod(tmp, 0o777 & ~_UMASK)  # mkdtemp makes it 0o700
        _replace_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    warnings = _time_warnings(frames.t_s, readings.t_s)
    return ImportResult(recording=load_recording(out), video_times=times, linked=not copy,
                        warnings=warnings)


def _time_warnings(t_frames: np.ndarray, t_uwb: np.ndarray) -> list[str]:
    lo, hi = float(t_frames[0]), float(t_frames[-1])
    inside = (t_uwb >= lo) & (t_uwb <= hi)
    if inside.any():
        return []
    return [f"no UWB reading falls within the video's times ({lo:.3f} .. {hi:.3f} s; UWB "
            f"{float(t_uwb.min()):.3f} .. {float(t_uwb.max()):.3f} s): the clocks differ "
            "(use --t0 or --clock-offset)"]
