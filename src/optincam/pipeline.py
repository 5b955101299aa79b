"""``optincam run``: the stages in order, with their outputs, timings and counts.

Every stage reads the previous stage's validated type and can also start from the saved
files (``tag_tracks.csv``, ``tracklets.csv``, ``identities.csv``) of an earlier run.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from optincam import __version__
from optincam.config import RunConfig, to_dict
from optincam.io.calibration import Calibration
from optincam.io.csvio import write_text_atomic
from optincam.io.errors import InputFileError
from optincam.io.recording import Recording, file_sha256, load_recording
from optincam.io.tables import Identities, TagTracks, Tracklets, UwbReadings
from optincam.vision.video import (  # noqa: F401 (re-exported: callers import them here)
    FRAME_CACHE_MAX_BYTES,
    FrameStore,
    decode_into,
    detect_video_frames,
    prefetched,
)

if TYPE_CHECKING:
    from optincam.geometry.camera import CameraModel
    from optincam.uwb.tracker import UwbTrackerConfig
    from optincam.vision.linking import LinkResult
    from optincam.vision.tracking import PersonTrackerConfig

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
                    nlos=None, online: bool = False) -> TagTracks:  # noqa: ANN001
    """Stage 1: UWB readings -> filtered tag tracks (camera clock). Online, the smoothed
    extra columns are fixed-lag, over the output delay only (causal with that delay), and
    the refined ones over ``config.online.refine_lag_s`` (used by the matcher only once
    that lag has passed)."""
    return track_readings(recording.uwb, calibration, config, nlos, online)


def track_readings(readings: UwbReadings, calibration: Calibration, config: RunConfig,
                   nlos=None, online: bool = False) -> TagTracks:  # noqa: ANN001
    """:func:`make_tag_tracks` of a table of readings."""
    from optincam.uwb import track_tags

    return track_tags(readings, calibration, online_uwb_config(config) if online
                      else config.uwb, nlos)


def online_uwb_config(config: RunConfig) -> UwbTrackerConfig:
    """The tag filter's settings online: smoothed over the output delay, refined over
    ``config.online.refine_lag_s`` where that is longer."""
    delay, refine = config.online.delay_s, config.online.refine_lag_s
    return replace(config.uwb, smoother_lag_s=delay,
                   refine_lag_s=refine if refine is not None and refine > delay else None)


def person_tracker_config(config: RunConfig, online: bool) -> PersonTrackerConfig:
    """The person tracker's settings for a run: online, no backfill beyond the output
    delay, the online contest margin and rescue gate (``config.online.contest_margin``,
    ``config.online.rescue_gate_chi2``)."""
    tc = config.person_tracking
    if not online:
        return tc
    return replace(tc, backfill=False, causal_delay_s=config.online.delay_s,
                   kalman=replace(tc.kalman, contest_margin=config.online.contest_margin,
                                  rescue_gate_chi2=config.online.rescue_gate_chi2))


def tracker_uses_looks(recording: Recording, config: RunConfig, online: bool) -> bool:
    """Whether the person tracker adds the detections' body histograms to its association
    (``config.appearance.track`` offline, ``track_online`` online; a video; the Kalman
    tracker with an ``appearance_weight``)."""
    tc = person_tracker_config(config, online)
    want = config.appearance.track_online if online else config.appearance.track
    return (recording.video_path is not None and want
            and tc.method == "kalman" and tc.kalman.appearance_weight is not None)


def make_tracklets(recording: Recording, calibration: Calibration, config: RunConfig,
                   detector_path: str | Path | None = None,
                   progress: Progress | None = None, online: bool = False, *,
                   frame_store: FrameStore | None = None,
                   details: dict[str, float] | None = None) -> Tracklets:
    """Stage 2: detections (saved, or from a detector over the video) -> tracklets with
    ground positions. Online, track ids are never relabelled after the fact (no
    backfill of a track's unconfirmed first rows).

    An image detector runs over the video with decoding in a reader thread
    (:func:`detect_video_frames`); ``frame_store`` keeps the decoded frames for masking.
    ``details`` gets the sub-stage times (``detect_s``, ``decode_wait_s``, ``track_s``,
    ``ground_s``) where they apply. Where :func:`tracker_uses_looks`, the tracker gets
    each frame's image (from ``frame_store`` where it holds them all, else decoded, filling
    an empty ``frame_store``); ``track_s`` then includes the decoding and histograms."""
    from optincam.vision.detectors import load_detector
    from optincam.vision.ground import ground_positions
    from optincam.vision.tracking import track_detections, track_people

    details = {} if details is None else details

    tracker_config = person_tracker_config(config, online)
    ground_config = config.ground
    if online:
        ground_config = replace(ground_config, smooth_lag_s=config.online.delay_s)
    looks = tracker_uses_looks(recording, config, online)
    if detector_path is None and recording.detections is not None:
        t0 = time.perf_counter()
        tracklets = track_detections(
            recording.detections, recording.frames, tracker_config,
            video_images(recording, frame_store) if looks else None, config.appearance)
        details["track_s"] = time.perf_counter() - t0
    else:
        if recording.video_path is None:
            raise InputFileError(recording.folder, "a detector needs the recording's video")
        detector = load_detector(detector_path or "yolox_nano")
        if getattr(detector, "needs_image", True):
            every = int(config.detect_every)
            dets = detect_video_frames(detector, recording.video_path, recording.frames,
                                       frame_store, progress, details, every)
            detected = None if every == 1 else np.arange(len(recording.frames)) % every == 0
            t0 = time.perf_counter()
            tracklets = track_detections(
                dets, recording.frames, tracker_config,
                video_images(recording, frame_store) if looks else None, config.appearance,
                detected)
            details["track_s"] = time.perf_counter() - t0
        else:
            tracklets = track_people(detector, recording.frames,
                                     video_path=recording.video_path, config=tracker_config)
    t0 = time.perf_counter()
    out = ground_positions(tracklets, calibration.camera, calibration.tag_height_m,
                           calibration.head_width_m, ground_config)
    details["ground_s"] = time.perf_counter() - t0
    return out


def make_identities(tag_tracks: TagTracks, tracklets: Tracklets, calibration: Calibration,
                    config: RunConfig, online: bool) -> Identities:
    """Stage 3: tag tracks + tracklets -> identities (offline, or causal online), by the
    matcher ``config.matcher`` names."""
    from optincam.matching.matcher import match, match_online

    if config.matcher == "model":
        from optincam.matching.identify import identify
        from optincam.matching.likelihood import ErrorModel

        model = calibration.error_model or ErrorModel()
        return identify(tag_tracks, tracklets, model, config.identify,
                        lag_s=config.online.delay_s if online else None)
    if config.matcher == "paper":
        from optincam.matching.paper import match_paper

        return match_paper(tag_tracks, tracklets, calibration.matching,
                           online_delay_s=config.online.delay_s if online else None)
    if online:
        return match_online(tag_tracks, tracklets, calibration.matching, config.matching,
                            delay_s=config.online.delay_s, window_s=config.online.window_s)
    return match(tag_tracks, tracklets, calibration.matching, config.matching,
                 camera_xy_m=calibration.camera.centre_world_m[:2])


def video_row_histograms(recording: Recording, tracklets: Tracklets, config: RunConfig,
                         store: FrameStore | None = None) -> np.ndarray:
    """(N, D) body histograms of every tracklet row from the recording's video
    (:func:`~optincam.vision.appearance.row_histograms`).

    Frames already all kept in ``store`` (by detection) are used as they are; an empty
    ``store`` is filled in the same decoding pass (masking then reuses what it kept);
    otherwise the video is decoded for this alone.
    """
    from optincam.vision.appearance import row_histograms

    if recording.video_path is None:
        raise InputFileError(recording.folder, "the appearance stages need the video")
    return row_histograms(tracklets, video_images(recording, store), config.appearance)


def video_images(recording: Recording, store: FrameStore | None = None
                 ) -> Iterator[tuple[int, np.ndarray]]:
    """``(frame index, image)`` of the recording's video, in the order of its frames: from
    ``store`` where it holds them all; else decoded in a reader thread, filling ``store``
    where it is still empty (so masking reuses the frames)."""
    from optincam.vision.tracking import read_video_frames

    assert recording.video_path is not None
    frame_index = recording.frames.frame
    if store is not None and store.complete:
        assert store.frames is not None
        yield from ((int(frame_index[i]), img) for i, img in enumerate(store.frames))
        return
    fill = store if store is not None and store.rows_seen == 0 else None
    for row, f, img in prefetched(read_video_frames(recording.video_path, recording.frames)):
        if fill is not None:
            fill.add(row, img)
        yield int(f), img


def link_tracklets(tracklets: Tracklets, hist: np.ndarray, config: RunConfig,
                   online: bool) -> LinkResult:
    """Re-link the tracker's fragments by appearance and motion
    (:mod:`optincam.vision.linking`; online, the causal form)."""
    from optincam.vision.linking import link_fragments, link_fragments_online

    if online:
        return link_fragments_online(tracklets, hist, config.appearance,
                                     config.person_tracking.kalman,
                                     config.person_tracking.lost_track_s)
    return link_fragments(tracklets, hist, config.appearance, config.person_tracking.kalman)


def mask_reason_counts(identities: Identities) -> dict[str, int]:
    """Masked identity rows per ``mask_reason`` (rows without that column: ``unknown``)."""
    reason = identities.extra.get("mask_reason")
    masked = ~identities.revealed
    if reason is None:
        return {"unknown": int(masked.sum())} if masked.any() else {}
    names, counts = np.unique(np.asarray(reason, object)[masked].astype(str),
                              return_counts=True)
    return {str(k): int(v) for k, v in zip(names, counts, strict=True)}


def uncertain_fractions(tag_tracks: TagTracks, u_th: float,
                        smoothed: bool | str = True) -> dict[str, float | None]:
    """Per tag, the fraction of its states too uncertain to count as moments: largest
    covariance eigenvalue above ``u_th`` (None for a tag without a usable state).

    The states are those the matcher uses (:func:`~optincam.matching.costs.tag_arrays`:
    ``smoothed`` as ``MatchingConfig.smoothed_tags``, smoothed where the table has them;
    rows with a finite time, position and covariance). A tag that is uncertain most of
    the time cannot reveal its carrier for long: the first thing to check when a carrier
    stays masked.
    """
    from optincam.matching.costs import max_eig_2x2, tag_arrays

    out: dict[str, float | None] = {}
    for tag_id in tag_tracks.tag_ids:
        _, _, cov, _ = tag_arrays(tag_tracks, tag_id, smoothed)
        out[str(tag_id)] = (round(float(np.mean(max_eig_2x2(cov) > u_th)), 4)
                            if len(cov) else None)
    return out


def run_recording(recording_dir: str | Path, calibration: Calibration | str | Path,
                  out_dir: str | Path, *, online: bool = False,
                  detector_path: str | Path | None = None,
                  config: RunConfig | None = None, write_video: bool = True,
                  progress: Progress | None = None,
                  uwb: str | Path | None = None) -> RunResult:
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
        uwb: The UWB readings from this instead of the folder's ``uwb.csv``: a device log
            as ``FILE?format=F`` (:func:`optincam.io.recording.load_recording`).

    Returns:
        The run's products and summary.
    """
    config = config or RunConfig()
    timer = StageTimer()
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputFileError(out_dir, "the output folder is a file")
    with timer.stage("load"):
        calib = calibration if isinstance(calibration, Calibration) else \
            Calibration.from_json(calibration)
        recording = load_recording(recording_dir, uwb=uwb)
        nlos = load_nlos_detector(calib)
        if recording.video_path is not None:
            check_video(recording.video_path, calib.camera.image_size)
        notes = list(calib.warnings)  # the defaults taken for keys calibration.json lacks
        differ = camera_differences(recording.camera, calib.camera)
        if differ:
            notes.append(f"{Path(recording_dir) / 'camera.json'}: differs from the "
                         f"calibration's camera in {', '.join(differ)}; the calibration's "
                         "camera is used (its anchor pose and head width belong to it: "
                         "recalibrate if the camera has moved)")
    # Outputs are written into a staging folder inside ``out_dir`` and moved in when the
    # run has succeeded: a failed run leaves the folder as it was, and a run leaves no
    # output of an earlier run beside its own (a masked video of an earlier consent).
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    stage = out_dir / f".optincam-run-{os.getpid()}"
    remove_stale_stages(out_dir)
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        inputs = list(recording.input_files)
        if not isinstance(calibration, Calibration):
            inputs.append(Path(calibration))
        if calib.nlos_model is not None and Path(calib.nlos_model).is_file():
            inputs.append(Path(calib.nlos_model))
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            result = _run_stages(recording, calib, nlos, stage, online, detector_path,
                                 config, write_video, progress, timer, recording_dir, inputs)
        package_dir = str(Path(__file__).resolve().parent)
        for w in caught:
            if str(Path(w.filename).resolve()).startswith(package_dir):
                notes.append(str(w.message))  # optincam's own: into run.json
            else:  # those of other packages are shown as they would have been
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        result.summary["warnings"] = notes
        write_text_atomic(stage / "run.json", json.dumps(result.summary, indent=2) + "\n")
        for name in RUN_OUTPUTS + EVALUATION_OUTPUTS:
            if (out_dir / name).exists() and not (stage / name).exists():
                (out_dir / name).unlink()
        for f in sorted(stage.iterdir(), key=lambda q: q.name == "run.json"):
            os.replace(f, out_dir / f.name)  # run.json last: it says the run is complete
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        if created and not any(out_dir.iterdir()):
            out_dir.rmdir()  # a failed run into a new folder leaves no folder
        raise
    shutil.rmtree(stage, ignore_errors=True)
    return replace(result, out_dir=out_dir)


#: Fewer tracked person rows per frame than this means the detector found (almost) nobody:
#: one person in 20 frames, where the paper's and PETS' scenes hold 3-23 people a frame.
MIN_PEOPLE_PER_FRAME = 0.05


def meaningless_run_notes(recording: Recording, calib: Calibration, tag_tracks: TagTracks,
                          tracklets: Tracklets) -> list[str]:
    """Warnings where a run's output is likely meaningless: the detector found (almost)
    nobody, or a tag's positions never fall inside the camera's image (it can never be
    revealed: the anchor pose or the clock offset is probably wrong)."""
    notes = []
    n_frames = max(len(recording.frames), 1)
    per_frame = len(tracklets) / n_frames
    if per_frame < MIN_PEOPLE_PER_FRAME:
        source = "detections.csv" if recording.detections is not None else "the detector"
        notes.append(f"{source} found almost nobody ({len(tracklets)} tracked person boxes "
                     f"in {len(recording.frames)} frames): nobody can be revealed; check the "
                     f"detector (--detector) or the recording's detections.csv")
    states = tag_tracks.with_state()
    w, h = calib.camera.image_size
    for tag in states.tag_ids:
        xyz = states.xyz_world_m[states.tag_id == tag]
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        if not len(xyz):
            continue
        uv, _ = calib.camera.project(xyz)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        if not inside.any():
            notes.append(f"tag {tag} is never in the camera's view ({len(xyz)} positions, "
                         f"none inside the image): it can never be revealed; check the "
                         f"anchor pose and clock offset in the calibration")
    return notes


def remove_stale_stages(out_dir: Path) -> list[Path]:
    """Remove the staging folders (``.optincam-run-PID``) of runs whose process is gone (a
    run killed with no chance to clean up); those of live processes stay. Returns the
    folders removed."""
    gone = []
    for d in out_dir.glob(".optincam-run-*"):
        try:
            pid = int(d.name.rsplit("-", 1)[1])
        except ValueError:
            continue
        if pid == os.getpid() or not _alive(pid):
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d)
    return gone


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: The packages whose versions ``run.json`` records (no pins: figures can move with them).
RECORDED_PACKAGES = ("numpy", "scipy", "opencv-python", "onnxruntime", "lightgbm", "cmaes",
                     "trackers", "filterpy", "av", "matplotlib")


def package_versions() -> dict[str, str | None]:
    """The installed version of each of :data:`RECORDED_PACKAGES` (None: not installed;
    OpenCV from ``cv2`` where it came from another distribution, e.g. a headless one)."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in RECORDED_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    if out["opencv-python"] is None:
        try:
            import cv2

            out["opencv-python"] = f"cv2 {cv2.__version__}"
        except ImportError:
            pass
    return out


def camera_differences(recorded: CameraModel, calibrated: CameraModel,
                       tol: float = 1e-6) -> list[str]:
    """The fields (``image_size``, ``K``, ``dist``, ``R``, ``t``) in which a recording's
    ``camera.json`` differs from the calibration's camera (relative and absolute
    tolerance ``tol``; a shorter ``dist`` counts as padded with zeros)."""
    out = []
    if tuple(recorded.image_size) != tuple(calibrated.image_size):
        out.append("image_size")
    for name in ("K", "dist", "R", "t"):
        a = np.ravel(np.asarray(getattr(recorded, name), float))
        b = np.ravel(np.asarray(getattr(calibrated, name), float))
        if name == "dist":
            n = max(a.size, b.size)
            a, b = np.pad(a, (0, n - a.size)), np.pad(b, (0, n - b.size))
        if a.shape != b.shape or not np.allclose(a, b, rtol=tol, atol=tol):
            out.append(name)
    return out


#: Every file ``run_recording`` may write; a run removes those it did not write this time.
RUN_OUTPUTS = ("tag_tracks.csv", "tracklets.csv", "identities.csv", "masked.mp4",
               "masked_frames.csv", "background.png", "debug.mp4", "run.json")
#: What ``optincam evaluate`` writes into a run folder: about an earlier run, removed too.
EVALUATION_OUTPUTS = ("evaluation.json", "evaluation.png")


def check_video(video_path: Path, image_size: tuple[int, int]) -> None:
    """Refuse a video OpenCV cannot open or whose frames are not the camera's size (the
    detections' and the calibration's pixels would not be the video's: boxes would mask
    and reveal the wrong places).

    Raises:
        InputFileError: Naming the video and the problem.
    """
    import cv2

    cap = cv2.VideoCapture(str(video_path))
    try:
        if not cap.isOpened():
            raise InputFileError(video_path, "OpenCV cannot open this video")
        ok, img = cap.read()
        if not ok or img is None:
            raise InputFileError(video_path, "no frame can be decoded from this video")
        h, w = img.shape[:2]
    finally:
        cap.release()
    want = tuple(int(v) for v in image_size)
    if (w, h) != want:
        raise InputFileError(video_path, f"frames are {w}x{h} pixels, the calibration's "
                             f"camera image_size is {want[0]}x{want[1]}")


def _run_stages(recording: Recording, calib: Calibration, nlos, out_dir: Path,  # noqa: ANN001
                online: bool, detector_path: str | Path | None, config: RunConfig,
                write_video: bool, progress: Progress | None, timer: StageTimer,
                recording_dir: str | Path, inputs: list[Path]) -> RunResult:
    """The stages of :func:`run_recording`, writing into ``out_dir`` (``inputs``: the
    files whose hashes ``run.json`` records) all but ``run.json``, whose content is the
    result's ``summary`` (its ``warnings`` added by :func:`run_recording`)."""
    with timer.stage("uwb_tracking"):
        tag_tracks = make_tag_tracks(recording, calib, config, nlos, online)
    tag_tracks.to_csv(out_dir / "tag_tracks.csv")
    want_video = write_video and recording.video_path is not None
    ap = config.appearance
    link = ap.link_online if online else ap.link
    want_hist = recording.video_path is not None and (link or ap.check)
    # keep the decoded frames where more than one stage reads them (masking, or the
    # tracker's looks and the row histograms): one decode of the video
    store = FrameStore(len(recording.frames), config.masking.background_frames) \
        if want_video or (want_hist and tracker_uses_looks(recording, config, online)) \
        else None
    details: dict[str, float] = {}
    with timer.stage("person_tracking"):
        tracklets = make_tracklets(recording, calib, config, detector_path, progress, online,
                                   frame_store=store, details=details)
    hist = None
    n_links = None
    if want_hist:
        with timer.stage("appearance"):
            hist = video_row_histograms(recording, tracklets, config, store)
        if not want_video:
            store = None  # no stage reads the frames again
        if link:
            with timer.stage("linking"):
                linked = link_tracklets(tracklets, hist, config, online)
            tracklets, n_links = linked.tracklets, len(linked.links)
    tracklets.to_csv(out_dir / "tracklets.csv")
    for note in meaningless_run_notes(recording, calib, tag_tracks, tracklets):
        warnings.warn(note, stacklevel=1)
    with timer.stage("matching"):
        identities = make_identities(tag_tracks, tracklets, calib, config, online)
    if hist is not None and ap.check:
        from optincam.vision.appearance import appearance_check

        with timer.stage("appearance_check"):
            identities = appearance_check(identities, tracklets, hist, ap, causal=online)
    identities.to_csv(out_dir / "identities.csv")

    video_info: dict = {}
    if want_video:
        with timer.stage("masking"):
            from optincam.masking.stage import write_masked_video

            video_info = write_masked_video(recording, identities, out_dir / "masked.mp4",
                                            config, store, progress)
        store = None  # the frames are no longer needed
        if config.masking.debug_video:
            from optincam.masking.debug import render_debug

            with timer.stage("debug_video"):
                render_debug(recording.video_path, recording.frames, identities, tracklets,
                             tag_tracks, calib.camera, out_dir / "debug.mp4")

    n_frames = len(recording.frames)
    states = tag_tracks.with_state()  # tag_tracks.csv has a row for every reading
    revealed = identities.revealed
    summary = {
        "optincam_version": __version__,
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "packages": package_versions(),
        "mode": "online" if online else "offline",
        "recording": str(Path(recording_dir).resolve()),
        "calibration": calib.to_dict(),
        "config": to_dict(config),
        "detector": str(detector_path) if detector_path else
        ("detections.csv" if recording.detections is not None else "default"),
        "inputs_sha256": {p.name: file_sha256(p) for p in inputs},
        "counts": {
            "frames": n_frames,
            "uwb_readings": len(recording.uwb),
            "uwb_failed_rounds": int(recording.uwb.failed.sum()),
            "uwb_range_only": int(recording.uwb.range_only.sum()),
            "tags": len(states.tag_ids),
            "tags_without_state": sorted(set(tag_tracks.tag_ids) - set(states.tag_ids)),
            "uwb_readings_without_state": int(len(tag_tracks) - len(states)),
            "nlos_decisions": int(states.nlos.sum()),
            "tracklets": int(len(tracklets.track_ids)),
            "tracker_looks": tracker_uses_looks(recording, config, online),
            "fragment_links": n_links,
            "tracklet_rows": len(tracklets),
            "identity_rows": len(identities),
            "revealed_rows": int(revealed.sum()),
            "revealed_tracklets": int(len(np.unique(identities.track_id[revealed]))),
            "masked_rows_by_reason": mask_reason_counts(identities),
            "tag_states_uncertain_fraction": uncertain_fractions(
                states, calib.matching.u_th, config.matching.smoothed_tags),
        },
        "video": {k: v for k, v in video_info.items() if isinstance(v, (int, float, str))},
        "timings_s": {k: round(v, 4) for k, v in timer.seconds.items()},
        "stage_details_s": {k: round(v, 4) for k, v in details.items()},
    }
    total = sum(timer.seconds.values())
    summary["timings_s"]["total"] = round(total, 4)
    summary["fps_total"] = round(n_frames / total, 2) if total > 0 else None
    no_det = sum(v for k, v in timer.seconds.items() if k not in ("load",))
    summary["fps_all_stages"] = round(n_frames / no_det, 2) if no_det > 0 else None
    return RunResult(out_dir, tag_tracks, tracklets, identities, summary)
