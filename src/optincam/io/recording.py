"""A recording folder: ``uwb.csv``, ``frames.csv``, ``camera.json``, video and/or
``detections.csv``, and optionally ``gt.csv``."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from optincam.geometry.camera import CameraModel
from optincam.io.errors import InputFileError
from optincam.io.jsonio import read_camera
from optincam.io.tables import Detections, Frames, UwbReadings

VIDEO_SUFFIXES = (".mp4", ".avi", ".mkv", ".mov", ".webm", ".m4v", ".mpg", ".mpeg")


@dataclass(frozen=True)
class Recording:
    """The contents of a recording folder (ground truth excluded: ``gt_path`` only).

    Attributes:
        folder: The folder.
        uwb: The UWB readings.
        frames: The frame times.
        camera: The camera model from ``camera.json``.
        video_path: The video file, or None.
        detections: Saved detections, or None.
        gt_path: ``gt.csv`` if present (never read by ``run``).
        uwb_path: Where ``uwb`` was read from (the folder's ``uwb.csv``, or the log given
            instead).
    """

    folder: Path
    uwb: UwbReadings
    frames: Frames
    camera: CameraModel
    video_path: Path | None
    detections: Detections | None
    gt_path: Path | None
    uwb_path: Path | None = None

    @property
    def input_files(self) -> list[Path]:
        """The files the recording was read from."""
        files = [self.uwb_path or self.folder / "uwb.csv"] + \
            [self.folder / n for n in ("frames.csv", "camera.json")]
        if self.video_path:
            files.append(self.video_path)
        if self.detections is not None:
            files.append(self.folder / "detections.csv")
        return files


def find_video(folder: Path) -> Path | None:
    """The recording's ``video.*`` file, or None."""
    for suffix in VIDEO_SUFFIXES:
        p = folder / f"video{suffix}"
        if p.is_file():
            return p
    return None


def load_recording(folder: str | Path, *, need_video: bool = False,
                   uwb: str | Path | None = None) -> Recording:
    """Read and validate a recording folder.

    Args:
        folder: The recording folder.
        need_video: Require a video (e.g. to write ``masked.mp4`` or run a detector).
        uwb: Read the UWB readings from this instead of the folder's ``uwb.csv``: a
            ``uwb.csv`` elsewhere, or a device log as ``FILE?format=F`` (``F`` a format of
            :mod:`optincam.io.devices`; ``&mapping=M.json`` for ``mapping``), its times on
            the recording's UWB clock.

    Raises:
        InputFileError: A file is missing or malformed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError(folder, "recording folder not found")
    uwb_path = folder / "uwb.csv" if uwb is None else _uwb_log_path(str(uwb))
    readings = UwbReadings.from_csv(uwb_path) if uwb is None else _read_uwb_log(str(uwb))
    frames = Frames.from_csv(folder / "frames.csv")
    camera = read_camera(folder / "camera.json")
    video = find_video(folder)
    det_path = folder / "detections.csv"
    detections = Detections.from_csv(det_path) if det_path.is_file() else None
    if video is None and detections is None:
        raise InputFileError(folder, "recording has neither a video.* file nor "
                                     "detections.csv (one of the two is required)")
    if need_video and video is None:
        raise InputFileError(folder, "recording has no video.* file")
    if detections is not None and len(detections):
        unknown = ~(detections.frame <= frames.frame[-1])
        if unknown.any():
            raise InputFileError(det_path, f"detections refer to frame "
                                           f"{int(detections.frame[unknown][0])}, beyond the "
                                           f"last frame {int(frames.frame[-1])} of frames.csv")
    gt = folder / "gt.csv"
    return Recording(folder=folder, uwb=readings, frames=frames, camera=camera,
                     video_path=video, detections=detections,
                     gt_path=gt if gt.is_file() else None, uwb_path=uwb_path)


def _split_uwb_spec(spec: str) -> tuple[Path, dict[str, str]]:
    """``FILE?format=F&mapping=M`` -> (FILE, options)."""
    path, _, query = spec.partition("?")
    opts: dict[str, str] = {}
    for item in filter(None, query.split("&")):
        key, sep, value = item.partition("=")
        if not sep or key not in ("format", "mapping"):
            raise ValueError(f"--uwb {spec!r}: {item!r} is not format=F or mapping=FILE")
        opts[key] = value
    return Path(path), opts


def _uwb_log_path(spec: str) -> Path:
    return _split_uwb_spec(spec)[0]


def _read_uwb_log(spec: str) -> UwbReadings:
    from optincam.io.devices import ReadOptions, read_readings

    path, opts = _split_uwb_spec(spec)
    if not path.is_file():
        raise InputFileError(path, "UWB file not found")
    mapping = opts.get("mapping")
    return read_readings(path, opts.get("format"),
                         ReadOptions(mapping=Path(mapping) if mapping else None))


def file_sha256(path: str | Path, chunk: int = 1 << 20) -> str:
    """The SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()
