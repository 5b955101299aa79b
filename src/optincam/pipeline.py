"""``optincam run``: the stages in order, with their outputs, timings and counts.

Every stage reads the previous stage's validated type and can also start from the saved
files (``tag_tracks.csv``, ``tracklets.csv``, ``identities.csv``) of an earlier run.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from optincam import __version__
from optincam.config import RunConfig, to_dict
from optincam.io.calibration import Calibration
from optincam.io.csvio import write_text_atomic
from optincam.io.errors import InputFileError
from optincam.io.recording import Recording, file_sha256, load_recording
from optincam.io.tables import Identities, TagTracks, Tracklets

Progress = Callable[[str, float], None]


@dataclass
class StageTimer:
    """Wall time per stage, in seconds, in the order the stages ran."""

    seconds: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the body as stage ``name`` (times add up when a stage runs twice)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0


@dataclass(frozen=True)
class RunResult:
    """What a run produced.

    Attributes:
        out_dir: The output folder.
        tag_tracks: Filtered tag states.
        tracklets: Tracked people with ground positions.
        identities: Who is shown in each frame.
        summary: The content of ``run.json``.
    """

    out_dir: Path
    tag_tracks: TagTracks
    tracklets: Tracklets
    identities: Identities
    summary: dict


def load_nlos_detector(calibration: Calibration):  # noqa: ANN201 (protocol object)
    """The calibration's NLoS detector, or None for no switching."""
    if calibration.nlos_model is None:
        return None
    from optincam.uwb.nlos import LightGbmNlosDetector

    path = Path(calibration.nlos_model)
    if not path.is_file():
        raise InputFileError(calibration.source or "calibration.json",
                             f"'nlos_model' file not found: {path}")
    return LightGbmNlosDetector.load(path)


def make_tag_tracks(recording: Recording, calibration: Calibration, config: RunConfig,
                    nlos=None) -> TagTracks:  # noqa: ANN001
    """Stage 1: UWB readings -> filtered tag tracks (camera clock)."""
    from optincam.uwb import track_tags

    return track_tags(recording.uwb, calibration, config.uwb, nlos)


def make_tracklets(recording: Recording, calibration: Calibration, config: RunConfig,
                   detector_path: str | Path | None = None,
                   progress: Progress | None = None, online: bool = False) -> Tracklets:
    """Stage 2: detections (saved, or from a detector over the video) -> tracklets with
    ground positions. Online, track ids are never relabelled after the fact (no
    backfill of a track's unconfirmed first rows)."""
    from optincam.vision.detectors import load_detector
    from optincam.vision.ground import ground_positions
    from optincam.vision.tracking import track_people

    tracker_config = config.person_tracking
    if online:
        tracker_config = replace(tracker_config, backfill=False)
    if detector_path is None and recording.detections is not None:
        tracklets = track_people(recording.detections, recording.frames,
                                 config=tracker_config)
    else:
        if recording.video_path is None:
            raise InputFileError(recording.folder, "a detector needs the recording's video")
        detector = load_detector(detector_path or "yolox_nano")
        tracklets = track_people(detector, recording.frames, video_path=recording.video_path,
                                 config=tracker_config)
    return ground_positions(tracklets, calibration.camera, calibration.tag_height_m,
                            calibration.head_width_m, config.ground)


def make_identities(tag_tracks: TagTracks, tracklets: Tracklets, calibration: Calibration,
                    config: RunConfig, online: bool) -> Identities:
    """Stage 3: tag tracks + tracklets -> identities (offline, or causal online)."""
    from optincam.matching.matcher import match, match_online

    if online:
        return match_online(tag_tracks, tracklets, calibration.matching, config.matching,
                            delay_s=config.online.delay_s, window_s=config.online.window_s)
    return match(tag_tracks, tracklets, calibration.matching, config.matching)


def run_recording(recording_dir: str | Path, calibration: Calibration | str | Path,
                  out_dir: str | Path, *, online: bool = False,
                  detector_path: str | Path | None = None,
                  config: RunConfig | None = None, write_video: bool = True,
                  progress: Progress | None = None) -> RunResult:
    """Run the whole pipeline on a recording folder and write the spec's outputs.

    Args:
        recording_dir: The recording folder.
        calibration: A calibration or the path of ``calibration.json``.
        out_dir: Output folder (created).
        online: Decide each frame causally (with ``config.online.delay_s``).
        detector_path: An ONNX model to detect people in the video instead of the
            recording's ``detections.csv``.
        config: Stage settings (defaults when None).
        write_video: Write ``masked.mp4`` (and ``debug.mp4`` when configured) when the
            recording has a video.
        progress: Called with (stage name, fraction done).

    Returns:
        The run's products and summary.
    """
    config = config or RunConfig()
    timer = StageTimer()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    with timer.stage("load"):
        calib = calibration if isinstance(calibration, Calibration) else \
            Calibration.from_json(calibration)
        recording = load_recording(recording_dir)
        nlos = load_nlos_detector(calib)
    with timer.stage("uwb_tracking"):
        tag_tracks = make_tag_tracks(recording, calib, config, nlos)
    tag_tracks.to_csv(out_dir / "tag_tracks.csv")
    with timer.stage("person_tracking"):
        tracklets = make_tracklets(recording, calib, config, detector_path, progress, online)
    tracklets.to_csv(out_dir / "tracklets.csv")
    with timer.stage("matching"):
        identities = make_identities(tag_tracks, tracklets, calib, config, online)
    identities.to_csv(out_dir / "identities.csv")

    video_info: dict = {}
    if write_video and recording.video_path is not None:
        from optincam.masking import BoxMasker, render_masked

        with timer.stage("masking"):
            video_info = render_masked(
                recording.video_path, recording.frames, identities, out_dir / "masked.mp4",
                masker=BoxMasker(dilate_frac=config.masking.dilate_frac,
                                 dilate_px=config.masking.dilate_px),
                progress=None if progress is None else
                (lambda done, total: progress("masking", done / max(total, 1))))
        if config.masking.debug_video:
            from optincam.masking.debug import render_debug

            with timer.stage("debug_video"):
                render_debug(recording.video_path, recording.frames, identities, tracklets,
                             tag_tracks, calib.camera, out_dir / "debug.mp4")

    n_frames = len(recording.frames)
    revealed = identities.revealed
    summary = {
        "optincam_version": __version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "mode": "online" if online else "offline",
        "recording": str(Path(recording_dir).resolve()),
        "calibration": calib.to_dict(),
        "config": to_dict(config),
        "detector": str(detector_path) if detector_path else
        ("detections.csv" if recording.detections is not None else "default"),
        "inputs_sha256": {p.name: file_sha256(p) for p in recording.input_files},
        "counts": {
            "frames": n_frames,
            "uwb_readings": len(recording.uwb),
            "uwb_failed_rounds": int(recording.uwb.failed.sum()),
            "uwb_range_only": int(recording.uwb.range_only.sum()),
            "tags": len(tag_tracks.tag_ids),
            "nlos_decisions": int(tag_tracks.nlos.sum()),
            "tracklets": int(len(tracklets.track_ids)),
            "tracklet_rows": len(tracklets),
            "identity_rows": len(identities),
            "revealed_rows": int(revealed.sum()),
            "revealed_tracklets": int(len(np.unique(identities.track_id[revealed]))),
        },
        "video": {k: v for k, v in video_info.items() if isinstance(v, (int, float, str))},
        "timings_s": {k: round(v, 4) for k, v in timer.seconds.items()},
    }
    total = sum(timer.seconds.values())
    summary["timings_s"]["total"] = round(total, 4)
    summary["fps_total"] = round(n_frames / total, 2) if total > 0 else None
    no_det = sum(v for k, v in timer.seconds.items() if k not in ("load",))
    summary["fps_all_stages"] = round(n_frames / no_det, 2) if no_det > 0 else None
    write_text_atomic(out_dir / "run.json", json.dumps(summary, indent=2) + "\n")
    return RunResult(out_dir, tag_tracks, tracklets, identities, summary)
