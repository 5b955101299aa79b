"""``optincam record``: a camera and a UWB device into a recording folder (the spec's
layout), for the calibration walk.

Frames and readings are taken as ``optincam live`` takes them (:mod:`optincam.live.frames`,
:mod:`optincam.live.uwb_source`: stamped with one session clock on arrival), so the
folder's two clocks agree up to each side's latency, which ``optincam calibrate`` then
estimates. The video is written unmasked: it is meant for the walk, with only the walker
in view. Nothing is dropped while the writer keeps up (each frame taken is written);
``frames.csv`` holds each written frame's time, so a camera's uneven rate is kept.

The folder is built as ``OUT.partial`` and renamed to ``OUT`` when the recording ends
(the input's end, ``duration_s``, or ``stop``). Where the camera or the device fails
mid-walk, the partial folder keeps what was taken (video, ``frames.csv``, ``uwb.csv``).
"""

from __future__ import annotations

import json
import shutil
import threading
import time
from pathlib import Path

import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.errors import InputFileError
from optincam.io.jsonio import read_camera
from optincam.io.recording import load_recording
from optincam.io.tables import Frames, UwbReadings
from optincam.live.frames import FrameSource, SessionClock, is_device

__all__ = ["record"]


def record(camera: str, uwb: str, camera_model: str | Path, out_dir: str | Path, *,
           duration_s: float | None = None, pace: bool = True,
           stop: threading.Event | None = None, force: bool = False) -> dict:
    """Record ``camera`` and ``uwb`` into the recording folder ``out_dir``.

    Args:
        camera: As ``optincam live --camera``.
        uwb: As ``optincam live --uwb``.
        camera_model: ``camera.json`` (copied; its ``image_size`` must be the frames').
        out_dir: The recording folder to write.
        duration_s: Stop after this much time (None: at the input's end or ``stop``).
        pace: Replay files at real rate (False: as fast as they go; files only).
        stop: Set it to end the recording (Ctrl-C in the CLI).
        force: Replace an existing ``out_dir``.

    Returns:
        Counts: ``frames``, ``uwb_readings``, ``seconds``, and the UWB source's stats.

    Raises:
        InputFileError: ``camera.json`` unreadable or of another image size, or nothing
            recorded.
        FileExistsError: ``out_dir`` exists and ``force`` is False.
    """
    from optincam.live.uwb_source import UwbSource
    from optincam.masking.masker import open_writer

    out = Path(out_dir)
    if out.exists() and not force:
        raise FileExistsError(f"{out}: already exists (use --force to replace it)")
    if not pace and (is_device(camera) or uwb.startswith("serial:")):
        raise ValueError("--pace none needs file inputs (camera and UWB)")
    cam = read_camera(camera_model)
    stop = stop or threading.Event()
    part = out.with_name(out.name + ".partial")
    shutil.rmtree(part, ignore_errors=True)
    part.mkdir(parents=True)
    clock = SessionClock(follow_frames=not pace)
    frames = FrameSource(camera, clock, pace=pace)
    source = UwbSource(uwb, clock, raw_log=part / "uwb_raw.log"
                       if uwb.startswith("serial:") else None)
    writer, times, chunks = None, [], []
    try:
        source.start()
        frames.start()
        clock.t0 = time.monotonic()
        while not stop.is_set() and (duration_s is None or clock() < duration_s):
            fr = frames.read(timeout_s=0.2)
            if fr is None:
                if frames.finished:
                    break
                continue
            if writer is None:
                h, w = fr.image.shape[:2]
                if (w, h) != tuple(cam.image_size):
                    raise InputFileError(camera_model, f"image_size {list(cam.image_size)} "
                                         f"but the camera gives {w}x{h} frames")
                writer = open_writer(part / "video.mp4", frames.nominal_fps or 10.0, (w, h))
            if not pace:
                clock.frame_t = fr.t_s
            writer.write(fr.image)
            times.append(fr.t_s)
            if (r := source.poll()) is not None:
                chunks.append(r)
        if (r := source.poll()) is not None:
            chunks.append(r)
    except BaseException:
        # the camera or the device failed mid-walk: what was taken stays usable in the
        # partial folder (video, frames.csv, uwb.csv), which the error names
        if writer is not None:
            writer.release()
            writer = None
        _write_tables(part, times, chunks)
        raise
    finally:
        frames.stop()
        source.stop()
        if writer is not None:
            writer.release()
    return _finish(part, out, cam, camera_model, times, chunks, source, force)


def _write_tables(part: Path, times: list[float], chunks: list[UwbReadings]) -> None:
    """``frames.csv`` and ``uwb.csv`` of what was recorded, where there is any."""
    from optincam.live.uwb_source import concat_readings

    if times:
        t = np.asarray(times)
        Frames(frame=np.arange(len(t)), t_s=t).to_csv(part / "frames.csv")
    if chunks:
        concat_readings(chunks).to_csv(part / "uwb.csv")


def _finish(part: Path, out: Path, cam: CameraModel, camera_model: str | Path,
            times: list[float], chunks: list[UwbReadings], source, force: bool  # noqa: ANN001
            ) -> dict:
    """Write ``frames.csv``, ``uwb.csv`` and ``camera.json``, check the folder loads, and
    rename it into place."""
    if not times:
        raise InputFileError(part, "no frame was recorded")
    if not chunks:
        raise InputFileError(part, "no UWB reading was recorded (is the device sending?)")
    _write_tables(part, times, chunks)
    t = np.asarray(times)
    readings = UwbReadings.from_csv(part / "uwb.csv")
    shutil.copyfile(camera_model, part / "camera.json")
    load_recording(part, need_video=True)  # what calibrate will read
    if out.exists() and force:
        shutil.rmtree(out)
    part.replace(out)
    info = {"frames": len(t), "uwb_readings": len(readings),
            "seconds": round(float(t[-1] - t[0]), 3) if len(t) > 1 else 0.0,
            **{f"uwb_{k}": v for k, v in source.stats.items()}}
    (out / "record.json").write_text(json.dumps(info, indent=2), encoding="utf-8")
    return info
