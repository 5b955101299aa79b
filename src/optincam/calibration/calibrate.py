"""The paper's system calibration (Sec. IV) from a walking demonstration.

A calibration recording shows one person carrying one tag, walking alone in view. With the
camera known (``camera.json``), :func:`calibrate` estimates, in order:

1. **Anchor pose, tag height, head width, clock offset** (Eq. 8,
   :mod:`optincam.calibration.pose`): the walker's track (person tracker on the
   detections, per frame the longest tracklet; more than ``max_crowded_fraction`` of
   frames with two tracked people is an error) gives camera points
   (:func:`~optincam.calibration.camera_track.walker_points`): where the walk shows the
   feet (``min_feet_share`` of its frames), metric ground points from the box bottoms,
   the head width then measured from the frames with head and feet; otherwise the paper's
   head points at unit head width (depth from the undistorted box width, corrected for the
   off-axis angle), the head width then a parameter of the fit. Head-width depth is
   several times noisier than the foot point and its errors grow with the distance, which
   the fit turned into anchor yaw errors of 3-6 degrees on walks of another generator.
   The points are smoothed over time (robust local-linear, ``smooth_half_window_s``) and
   interpolated to the UWB reading times (``t_uwb + clock_offset_s``; bracketing frames at
   most ``max_interp_gap_s`` apart); every full polar reading gives the tag in the anchor
   frame. RANSAC over closed-form
   hypotheses, then robust least squares on the inliers; a second fit adds the tag's
   offset from the head in the body frame (walking directions from the head track), and a
   last one whitens the residuals by both sensors' covariances (Deming-style, against the
   head-width shrinkage of noisy camera depths) and relabels inliers by Mahalanobis
   distance. The anchor height and the tag height are not separately observable (only
   their difference): the tag height is held at ``tag_height_m`` unless
   ``anchor_height_m`` is given (then that is held and the tag height estimated).
   The clock offset is searched: a coarse grid (``clock_offset_grid_s``, default -2 to 2 s
   by 0.2 s), the offset whose RANSAC fit has the most inliers (then the smallest mean
   inlier distance) winning, then a fine fit (``fine_clock_offset``) minimising the robust
   refinement cost over the offset within one coarse step, so that a lag is not absorbed
   into the pose. Range-only readings are not used in the fit (the UKF of step 3 uses
   them). Degenerate walks are errors, not calibrations that look valid: where the fit's
   own standard deviations (``walk_pose.pose_uncertainty``, Gauss-Newton on the inliers) leave
   the yaw or the tilt undetermined (the walker barely moving, walking a line, too few
   readings); the report gives those standard deviations.
2. **NLoS labels and detector** (Sec. IV-B): readings the fit calls outliers (the final
   fit's: Mahalanobis distance above ``weighted.mahalanobis_threshold``, or with the
   weighted refinement off, 3-D distance above the RANSAC threshold) are labelled NLoS
   (1), inliers LoS (0); a
   :class:`~optincam.uwb.nlos.LightGbmNlosDetector` is trained on the recording's
   signal-quality feature columns. Without feature columns, or with fewer than
   ``min_nlos_class_size`` readings in either class, there is no detector (noted in the
   report; the calibration then has no NLoS switching).
3. **R_LoS / R_NLoS** (Eq. 9, :mod:`optincam.calibration.noise`): CMA-ES on the
   log-variances minimising the traces plus a penalty on the moments whose Mahalanobis
   distance between the camera position and the UKF track (with the detector's switching)
   exceeds ``d_th``. The moments are the walker's raw per-frame head positions with the
   covariances of :func:`optincam.vision.ground.head_ground_positions`, as the matcher
   sees tracklets.
4. **The matcher's error model** (:mod:`optincam.calibration.error_model`): the walk's
   tag, tracked as ``optincam run`` tracks it with the calibration of steps 1-3, against
   the walker's ground positions: the residual spread beyond the states' covariances,
   its outliers and its correlation time (``calibration.json``'s ``error_model``).

:func:`calibrate_recording` reads a recording folder, calibrates and writes
``calibration.json`` with ``calibration_nlos_model.json`` next to it.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from optincam.calibration.camera_track import (
    HeadTrack,
    SmoothedTrack,
    WalkerPoints,
    crowded_fraction,
    interpolate_rows,
    smooth_track,
    unit_head_points,
    walker_points,
    walker_rows,
)
from optincam.calibration.error_model import fit_error_model
from optincam.calibration.motion import ProcessNoiseFit, walker_process_noise
from optincam.calibration.noise import NoiseTuningConfig, NoiseTuningResult, tune_noise
from optincam.calibration.pose import (
    PoseFit,
    PoseFitConfig,
    WeightedFitConfig,
    yaw_pitch_roll,
)
from optincam.calibration.walk_pose import PoseStep, _bad, fit_walk_pose
from optincam.geometry.anchor import polar_to_local
from optincam.geometry.camera import CameraModel
from optincam.io.calibration import Calibration, ErrorModel, MatchingParams, UkfNoise
from optincam.io.errors import InputFileError
from optincam.io.recording import Recording, load_recording
from optincam.io.tables import Tracklets
from optincam.uwb.tracker import UwbTrackerConfig
from optincam.vision.ground import GroundConfig
from optincam.vision.tracking import PersonTrackerConfig

__all__ = ["CalibrationConfig", "CalibrationReport", "calibrate", "calibrate_recording"]

#: File name of the trained NLoS detector, next to ``calibration.json``.
NLOS_MODEL_NAME = "nlos_model.json"


def nlos_model_path(calibration_path: str | Path) -> Path:
    """Where ``optincam calibrate`` writes the NLoS detector of ``calibration_path``:
    beside it, named after it (``calibration.json`` -> ``calibration_nlos_model.json``),
    so that two calibrations in one folder never share or overwrite one detector, and
    a calibration written as ``nlos_model.json`` does not overwrite its own."""
    p = Path(calibration_path)
    return p.with_name(f"{p.stem}_{NLOS_MODEL_NAME}")


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of the system calibration.

    Attributes:
        pose: RANSAC / least-squares settings of the pose fit (inlier threshold
            ``pose.threshold_m + pose.threshold_per_m * range``, default 0.4 m + 0.05 m/m;
            ``pose.iterations`` samples per pitch).
        noise: CMA-ES settings of the R tuning (``noise.d_th`` = 1.0 as the paper,
            ``noise.budget`` evaluations, the penalty).
        tag_height_m: Tag height: held fixed (default 1.0 m, a trouser pocket) unless
            ``anchor_height_m`` is given, then the starting value of its estimate.
        anchor_height_m: Measured anchor height (fixes the height gauge; the tag height is
            then estimated), or None (default) to estimate the anchor height.
        clock_offset_grid_s: Coarse grid of clock offsets ``t_camera - t_uwb`` to try
            (default -2 to 2 s by 0.2 s: devices that are not synchronised, or a host that
            stamps readings on arrival, are off by up to a second or two; ``(0.0,)`` with
            ``fine_clock_offset`` False holds a known synchronisation).
        fine_clock_offset: Refine the best coarse offset within one grid step (default
            True): a 1-D search of the robust refinement cost, on a grid of
            ``fine_clock_step_s`` and a parabola through its minimum.
        fine_clock_step_s: Step of that search (default 0.02 s: a walker moves 3 cm in it).
        max_rotation_sd_deg: Largest standard deviation of the anchor's yaw that the walk
            may leave (default 5 degrees; the fit's own, ``walk_pose.pose_uncertainty``): at 5
            degrees a person 6 m from the anchor is put 0.5 m off, more than a person's
            width. Walks standing still or too short are refused with that figure.
        max_position_sd_m: The same for the anchor's horizontal position (default 0.25 m,
            half a person's shoulder breadth, 0.46 m in the ANSUR II survey: beyond it the
            tag may be put on a neighbour).
        max_tilt_sd_deg: The same for the anchor's pitch and roll (default 10 degrees: a
            tilt moves ground positions only at second order, but the tag's predicted
            height 3 m off the walk by 0.5 m, the standard deviation of the UKF's height
            prior). Walks along a line or over too small an area are refused.
        min_feet_share: Smallest share of the walker's frames with the feet in view for
            metric foot points (default 0.3; fewer: the paper's head points).
        max_interp_gap_s: Camera frames bracketing a reading time may be at most this far
            apart (default 0.5 s).
        smooth_half_window_s: Half window of the robust local-linear smoothing of the head
            track (default 0.5 s; 0 for none). Head-width depth is noisy (a few percent of
            the box width per frame); smoothing over about ten frames cuts the noise about
            threefold, so RANSAC residuals are dominated by the UWB errors it is meant to
            find.
        estimate_tag_offset: Also estimate the tag's horizontal offset from the head's
            vertical in the walker's body frame (forward, right; a trouser pocket sits
            about 0.2 m to the side), a nuisance parameter of a second pose fit (default
            True). Without it an off-centre tag biases the anchor pose by a rotation about
            the walking area (in simulation 0.3-0.5 m and 2-5 degrees).
        heading_half_window_s: Half window of the smoothing whose slope gives the walking
            direction (default 1.0 s).
        heading_min_speed_mps: Slower than this the walking direction is held from before
            (default 0.5 m/s).
        weighted_refinement: Refine the fit with residuals whitened by both sensors'
            covariances and relabel inliers by Mahalanobis distance (default True;
            :func:`~optincam.calibration.pose.refine_pose_weighted`): removes the head-width
            shrinkage that noisy camera depths cause in a plain least-squares fit.
        weighted: Settings of that refinement.
        min_track_rows: Tracklets with fewer head rows are ignored (default 5).
        min_readings: Fewest full readings matched to the camera track (default 20).
        max_crowded_fraction: Largest fraction of frames with two or more tracked
            people (default 0.2; more means the recording is not a walk alone: error).
        min_inlier_fraction: Smallest fraction of matched readings the pose fit must
            explain (default 0.3; fewer: no consistent fit, error).
        min_nlos_class_size: Fewest readings of each class to train a detector (default 5).
        train_nlos: Train the NLoS detector (default True).
        tune_noise: Tune R_LoS / R_NLoS (default True; else the defaults are written).
        fit_process_noise: Fit the tag filter's process noise (``ukf.velocity_var``) on
            the walker's camera track (:mod:`optincam.calibration.motion`). Default False
            (the paper's 4.0): on validation_crowds the fitted value (0.48-0.89) brings the
            filtered tag track from 1.02 to 0.90 of a running median's error, but the
            carrier model, more confident with the filter's smaller covariances, shows
            the wrong person more often offline (worst scene 7.5 % -> 10.7 %,
            ``benchmarks/validation_crowds.py --calibrations self,fitted_q``); privacy
            decides.
        c_th: Matching cost threshold to write (paper: 1.5).
        u_th: Matching uncertainty threshold to write (paper: 1.5).
        tracker: UWB tracker settings of the tuning passes.
        person_tracker: Person tracker settings.
        ground: Camera ground-position model of the Eq. 9 moments and of the error
            model's residuals (default :class:`~optincam.vision.ground.GroundConfig`, as
            ``optincam run`` uses): both compare the walker's per-frame ground positions
            and covariances, as the matcher will, with the UKF track.
    """

    pose: PoseFitConfig = field(default_factory=PoseFitConfig)
    noise: NoiseTuningConfig = field(default_factory=NoiseTuningConfig)
    tag_height_m: float = 1.0
    anchor_height_m: float | None = None
    clock_offset_grid_s: tuple[float, ...] = tuple(round(-2.0 + 0.2 * k, 1) for k in range(21))
    fine_clock_offset: bool = True
    fine_clock_step_s: float = 0.02
    min_feet_share: float = 0.3
    max_rotation_sd_deg: float = 5.0
    max_tilt_sd_deg: float = 10.0
    max_position_sd_m: float = 0.25
    max_interp_gap_s: float = 0.5
    smooth_half_window_s: float = 0.5
    estimate_tag_offset: bool = True
    heading_half_window_s: float = 1.0
    heading_min_speed_mps: float = 0.5
    weighted_refinement: bool = True
    weighted: WeightedFitConfig = field(default_factory=WeightedFitConfig)
    min_track_rows: int = 5
    min_readings: int = 20
    max_crowded_fraction: float = 0.2
    min_inlier_fraction: float = 0.3
    min_nlos_class_size: int = 5
    train_nlos: bool = True
    tune_noise: bool = True
    fit_process_noise: bool = False
    c_th: float = 1.5
    u_th: float = 1.5
    tracker: UwbTrackerConfig = field(default_factory=UwbTrackerConfig)
    person_tracker: PersonTrackerConfig = field(default_factory=PersonTrackerConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)

    def __post_init__(self) -> None:
        if not self.tag_height_m > 0:
            raise ValueError(f"tag_height_m must be positive, got {self.tag_height_m}")
        if not self.clock_offset_grid_s:
            raise ValueError("clock_offset_grid_s must not be empty")
        object.__setattr__(self, "clock_offset_grid_s",
                           tuple(sorted(float(v) + 0.0 for v in self.clock_offset_grid_s)))
        if not self.fine_clock_step_s > 0:
            raise ValueError(f"fine_clock_step_s must be positive, got "
                             f"{self.fine_clock_step_s}")
        if self.min_readings < 3:
            raise ValueError("min_readings must be >= 3")


@dataclass(frozen=True)
class CalibrationReport:
    """What the calibration did and how well it fits.

    Attributes:
        recording: The recording folder.
        tag_id: The walker's tag.
        n_readings: UWB readings in the recording.
        n_full: Readings with range and angles.
        n_head_frames: Frames with the walker's head.
        n_matched: Full readings with a camera position (used by the pose fit).
        labels: (N,) per reading of the recording: 1 = RANSAC outlier (NLoS label),
            0 = inlier (LoS), -1 = not used (failed, range-only, or outside the camera
            track).
        distance_m: (N,) per reading ``|p_uwb - p_cam|`` under the fit (NaN if not used).
        pose: The pose fit.
        clock_offset_s: The clock offset used (``t_camera - t_uwb``).
        clock_offset_scores: Per offset tried: ``(offset, inliers, mean inlier distance)``
            of its first RANSAC fit.
        mahalanobis: (M,) per used reading (``labels >= 0``, in row order) the Mahalanobis
            distance under the weighted refinement, or None without it.
        uwb_sigma: (3,) the UWB noise ``(range m, azimuth rad, elevation rad)`` estimated
            by the weighted refinement, or None.
        height_gauge: Which of tag height / anchor height was held fixed.
        camera_cue: How the camera placed the walker (feet, heads).
        pose_sd: (10,) the fit's standard deviations (``walk_pose.pose_uncertainty``).
        head_width_note: Where the head width came from.
        nlos_detector: The trained detector, or None.
        nlos_note: Why there is no detector, or a short description of it.
        nlos_model_path: Where the detector was saved, or None.
        noise: The R tuning result, or None when not tuned.
        seconds: Wall time of the whole calibration.
        timings_s: Wall time per step.
    """

    recording: str
    tag_id: str
    n_readings: int
    n_full: int
    n_head_frames: int
    n_matched: int
    labels: np.ndarray
    distance_m: np.ndarray
    pose: PoseFit
    clock_offset_s: float
    clock_offset_scores: list[tuple[float, int, float]]
    height_gauge: str
    camera_cue: str
    head_width_note: str
    pose_sd: np.ndarray
    mahalanobis: np.ndarray | None
    uwb_sigma: np.ndarray | None
    nlos_detector: object | None
    nlos_note: str
    nlos_model_path: Path | None
    noise: NoiseTuningResult | None
    seconds: float
    timings_s: dict[str, float]

    head_width_m: float = math.nan
    process_noise: ProcessNoiseFit | None = None

    @property
    def n_inliers(self) -> int:
        """Readings labelled LoS."""
        return int((self.labels == 0).sum())

    @property
    def n_outliers(self) -> int:
        """Readings labelled NLoS."""
        return int((self.labels == 1).sum())

    def residual_stats(self) -> dict[str, float]:
        """Median, mean and 90th percentile of the inliers' distances, metres."""
        d = self.distance_m[self.labels == 0]
        if d.size == 0:
            return {"median_m": math.nan, "mean_m": math.nan, "p90_m": math.nan}
        return {"median_m": float(np.median(d)), "mean_m": float(np.mean(d)),
                "p90_m": float(np.percentile(d, 90))}

    def _inlier_rule(self) -> str:
        th = self.pose.threshold_m
        rule = f"threshold {np.nanmin(th):.2f}-{np.nanmax(th):.2f} m"
        if self.mahalanobis is not None:
            rule += ", then Mahalanobis after the weighted refinement"
        return rule

    def summary(self) -> str:
        """A short human-readable summary."""
        p = self.pose
        ypr = np.degrees(yaw_pitch_roll(p.anchor.rotation))
        pos = p.anchor.position_m
        st = self.residual_stats()
        lines = [
            f"calibration from {self.recording} (tag {self.tag_id!r}): {self.n_readings} "
            f"readings, {self.n_full} with angles, {self.n_matched} matched to "
            f"{self.n_head_frames} head frames",
            f"  RANSAC ({self._inlier_rule()}): {self.n_inliers} inliers, {self.n_outliers} "
            f"outliers (labelled NLoS); inlier distance median {st['median_m']:.3f} m, "
            f"mean {st['mean_m']:.3f} m, p90 {st['p90_m']:.3f} m",
            f"  anchor position ({pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f}) m, yaw "
            f"{ypr[0]:.2f} deg, pitch {ypr[1]:.2f} deg, roll {ypr[2]:.2f} deg",
            f"  its standard deviations: position {self.pose_sd[0]:.3f}, "
            f"{self.pose_sd[1]:.3f}, {self.pose_sd[2]:.3f} m; yaw "
            f"{math.degrees(self.pose_sd[3]):.2f}, pitch {math.degrees(self.pose_sd[4]):.2f}, "
            f"roll {math.degrees(self.pose_sd[5]):.2f} deg (from the inliers' residuals)",
            f"  camera: {self.camera_cue}",
            f"  tag height {p.tag_height_m:.3f} m ({self.height_gauge}); head width "
            f"{self.head_width_m:.4f} m ({self.head_width_note}); clock offset "
            f"{self.clock_offset_s:+.3f} s (t_camera - t_uwb; searched "
            f"{self.clock_offset_scores[0][0]:+.1f} to {self.clock_offset_scores[-1][0]:+.1f} s)",
            f"  tag offset from the head: {p.params[8]:+.3f} m forward, {p.params[9]:+.3f} m "
            f"right (nuisance parameter, not written)",
            f"  NLoS detector: {self.nlos_note}",
        ]
        if self.uwb_sigma is not None:
            sg = self.uwb_sigma
            lines.append(f"  UWB LoS noise seen by the pose fit: range {sg[0]:.3f} m, azimuth "
                         f"{math.degrees(sg[1]):.2f} deg, elevation {math.degrees(sg[2]):.2f} "
                         f"deg")
        if self.noise is not None:
            u = self.noise.ukf
            sd = np.sqrt(np.r_[u.R_los, u.R_nlos])
            lines.append(
                f"  R_LoS sd: range {sd[0]:.3f} m, azimuth {math.degrees(sd[1]):.2f} deg, "
                f"elevation {math.degrees(sd[2]):.2f} deg"
                + (f"; R_NLoS sd: range {sd[3]:.3f} m, azimuth {math.degrees(sd[4]):.2f} "
                   f"deg, elevation {math.degrees(sd[5]):.2f} deg" if self.noise.tuned_nlos
                   else " (R_NLoS not tuned: no detector)"))
            d = self.noise.distances
            med = float(np.median(d)) if d.size else math.nan
            lines.append(
                f"  CMA-ES: {self.noise.n_evaluations} UKF passes, objective "
                f"{self.noise.initial_objective:.4g} -> {self.noise.objective:.4g}; "
                f"Mahalanobis D median {med:.3f}, {self.noise.violation_fraction:.1%} of "
                f"{d.size} moments above d_th")
        else:
            lines.append("  R_LoS / R_NLoS: defaults (not tuned)")
        lines.append(f"  took {self.seconds:.1f} s")
        return "\n".join(lines)


def _walker_tracklets(recording: Recording, config: CalibrationConfig,
                      detector: object | None):  # noqa: ANN202
    from optincam.vision.tracking import track_people

    dets = recording.detections
    if dets is not None:
        if not dets.is_head.any():
            raise _bad(recording, "detections.csv has no head boxes (the calibration needs "
                                  "the walker's head boxes)")
        return track_people(dets, recording.frames, config=config.person_tracker)
    if detector is None:
        raise _bad(recording, "no detections.csv, and no detector was given to run on the "
                              "video")
    return track_people(detector, recording.frames, recording.video_path,  # type: ignore[arg-type]
                        config=config.person_tracker)


def calibrate(recording: Recording, camera: CameraModel | None = None,
              config: CalibrationConfig = CalibrationConfig(),
              rng: np.random.Generator | None = None, *, detector: object | None = None,
              nlos_model_path: str | Path | None = None
              ) -> tuple[Calibration, CalibrationReport]:
    """Calibrate the system from a walking demonstration (see the module docstring).

    Args:
        recording: The calibration recording (one tag carrier walking alone in view).
        camera: The camera (default: the recording's ``camera.json``).
        config: Settings.
        rng: Random generator (RANSAC samples, LightGBM seed, CMA-ES seed).
        detector: A person/head detector to run on the video when the recording has no
            ``detections.csv``.
        nlos_model_path: Where to save the trained NLoS detector; the returned calibration
            then refers to it. None: not saved (the calibration's ``nlos_model`` is None,
            the detector is in the report).

    Returns:
        ``(calibration, report)``.

    Raises:
        InputFileError: (a ValueError naming the recording) more or fewer than one tag, all
            readings failed, too few readings, no head boxes or no person track, or no
            consistent fit.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    rng = np.random.default_rng() if rng is None else rng
    cfg = config
    cam = recording.camera if camera is None else camera
    uwb = recording.uwb
    n = len(uwb)

    # ---- input checks
    tags = uwb.tag_ids
    if len(tags) != 1:
        raise _bad(recording, f"{len(tags)} tags ({', '.join(map(repr, tags[:5]))}); a "
                              f"calibration walk has exactly one tag carrier")
    tag = tags[0]
    if uwb.failed.all():
        raise _bad(recording, f"all {n} UWB readings are failed rounds (no range)")
    full = (~uwb.failed & np.isfinite(uwb.azimuth_rad) & np.isfinite(uwb.elevation_rad)
            & np.isfinite(uwb.t_s))
    if full.sum() < cfg.min_readings:
        raise _bad(recording, f"only {int(full.sum())} UWB readings with range and angles "
                              f"(need at least {cfg.min_readings})")

    # ---- the walker's head track
    t0 = time.perf_counter()
    tracklets = _walker_tracklets(recording, cfg, detector)
    crowd = crowded_fraction(tracklets, cfg.min_track_rows)
    if crowd > cfg.max_crowded_fraction:
        raise _bad(recording, f"two or more people are in view in {crowd:.0%} of the frames "
                              f"(a calibration walk shows the tag carrier alone)")
    heads = walker_rows(tracklets, cfg.min_track_rows)
    points = walker_points(cam, heads, cfg.ground, cfg.min_feet_share)
    n_cue = int(np.isfinite(points.q).all(1).sum())
    if n_cue < cfg.min_track_rows:
        raise _bad(recording, f"no person track that places the walker ({len(tracklets)} "
                              f"tracked rows, {len(heads)} of the walker, {n_cue} with the "
                              f"feet in view or a head box)")
    timings["camera_track"] = time.perf_counter() - t0

    # ---- step 1: pose, head width, tag height (RANSAC + refinements), once per camera
    # cue the walk offers; the UWB readings decide between them (more readings within the
    # RANSAC threshold, then the smaller median distance)
    t0 = time.perf_counter()
    candidates = [points]
    if points.metric and heads.has_head.sum() >= cfg.min_readings:
        unit = np.full((len(heads), 3), np.nan)
        unit[heads.has_head] = unit_head_points(cam, heads.head_xyxy[heads.has_head])
        candidates.append(WalkerPoints(heads.t_s, unit, False, math.nan, 0,
                                       int(heads.has_head.sum()), points.n_both))
    pose, best_key, failure = None, None, None
    for cand in candidates:
        try:
            got = fit_walk_pose(recording, cfg, cam, full, heads, cand.q,
                            _smooth(heads.t_s, cand.q, cfg), rng, cand.metric)
        except InputFileError as e:
            failure = failure or e
            continue
        d, th = got.fit.distance_m, got.fit.threshold_m
        near = np.isfinite(d) & (d < th)  # the same threshold for every cue
        key = (int(near.sum()), -float(np.median(d[near])) if near.any() else -math.inf)
        if best_key is None or key > best_key:
            pose, best_key, points = got, key, cand
    if pose is None:
        raise failure  # type: ignore[misc]
    fit, offset, used_rows = pose.fit, pose.offset, pose.rows
    head_width, head_note = _head_width(points, pose, heads, cam, uwb, cfg)
    n_matched = len(used_rows)
    labels = np.full(n, -1, np.int64)
    labels[used_rows] = np.where(fit.inliers, 0, 1)
    distance = np.full(n, np.nan)
    distance[used_rows] = fit.distance_m
    gauge = ("tag height held at the prior; anchor height estimated"
             if cfg.anchor_height_m is None else
             "anchor height held at the given value; tag height estimated")
    timings["pose"] = time.perf_counter() - t0

    # ---- step 2: NLoS detector from the RANSAC labels
    t0 = time.perf_counter()
    detector_nlos, note = _train_detector(uwb, labels, cfg, rng)
    model_path = None
    if detector_nlos is not None and nlos_model_path is not None:
        model_path = Path(nlos_model_path).resolve()
        detector_nlos.save(model_path)  # type: ignore[attr-defined]
        note += f" -> {model_path.name}"
    timings["nlos"] = time.perf_counter() - t0

    bias = _nlos_range_bias(pose, cfg) if detector_nlos is not None else 0.0
    calib = Calibration(camera=cam, anchor=fit.anchor, tag_height_m=fit.tag_height_m,
                        head_width_m=head_width, clock_offset_s=offset,
                        ukf=UkfNoise(nlos_range_bias_m=bias),
                        nlos_model=model_path,
                        matching=MatchingParams(c_th=cfg.c_th, u_th=cfg.u_th))

    # the walker's ground positions as a run makes them (steps 3 and 4)
    rows = walker_ground(tracklets, heads, calib, cfg.ground)

    # ---- step 3a: the process noise, from how the walker moves on camera
    t0 = time.perf_counter()
    tu = np.sort(uwb.t_s[np.isfinite(uwb.t_s)])
    dt_uwb = float(np.median(np.diff(tu))) if len(tu) > 1 else float("nan")
    motion = walker_process_noise(rows.t_s, rows.xy_world_m, rows.ground_cov_m2, dt_uwb)
    if motion is not None and cfg.fit_process_noise:
        calib = calib.with_(ukf=replace(calib.ukf, velocity_var=motion.velocity_var))
    timings["process_noise"] = time.perf_counter() - t0

    # ---- step 3: R_LoS / R_NLoS by CMA-ES
    t0 = time.perf_counter()
    noise = None
    if cfg.tune_noise:
        good = np.isfinite(rows.xy_world_m).all(1) & np.isfinite(rows.ground_cov_m2).all(
            axis=(1, 2))
        floor = None
        if pose.uwb_sigma is not None:
            floor = (pose.uwb_sigma, pose.nlos_sigma if pose.nlos_sigma is not None
                     else pose.uwb_sigma)
        noise = tune_noise(uwb, calib, rows.t_s[good], rows.xy_world_m[good],
                           rows.ground_cov_m2[good], detector_nlos, cfg.noise, rng,
                           cfg.tracker, floor_sd=floor)
        calib = calib.with_(ukf=noise.ukf)
    timings["noise"] = time.perf_counter() - t0

    # ---- step 4: the tag-to-carrier error model of the matcher, on the walk as a run
    # would see it (its tag states and the walker's ground positions)
    t0 = time.perf_counter()
    error_model = walk_error_model(recording, calib, rows, detector_nlos)
    if error_model is not None:
        calib = calib.with_(error_model=error_model)
    timings["error_model"] = time.perf_counter() - t0

    report = CalibrationReport(
        recording=str(recording.folder), tag_id=tag, n_readings=n, n_full=int(full.sum()),
        n_head_frames=len(heads), n_matched=n_matched, labels=labels, distance_m=distance,
        pose=fit, clock_offset_s=offset, clock_offset_scores=pose.scores, height_gauge=gauge,
        camera_cue=_cue_note(points), head_width_note=head_note, head_width_m=head_width,
        pose_sd=pose.param_sd if pose.param_sd is not None else np.full(10, np.nan),
        mahalanobis=pose.mahalanobis, uwb_sigma=pose.uwb_sigma,
        nlos_detector=detector_nlos, nlos_note=note, nlos_model_path=model_path, noise=noise,
        process_noise=motion,
        seconds=time.perf_counter() - t_start, timings_s=timings)
    return calib, report


def walk_error_model(recording: Recording, calib: Calibration, rows: Tracklets,
                     nlos: object) -> ErrorModel | None:
    """The matcher's error model fitted on the walk
    (:func:`~optincam.calibration.error_model.fit_error_model`): the tag tracked as
    ``optincam run`` tracks it (``RunConfig().uwb``, smoothed states) against the
    walker's rows with ground positions (:func:`walker_ground`). None where the walk has
    too few residuals."""
    from optincam.config import RunConfig
    from optincam.matching.costs import (
        finite_difference_velocity,
        ground_covariances,
        tag_arrays,
    )
    from optincam.matching.identify import VELOCITY_HALF_S, IdentifyConfig
    from optincam.matching.likelihood import tag_states_at
    from optincam.uwb import track_tags
    rc = RunConfig()
    tags = track_tags(recording.uwb, calib, rc.uwb, nlos).with_state()
    if not tags.tag_ids:
        return None
    t, xy, cov, _ = tag_arrays(tags, tags.tag_ids[0], smoothed=True)
    gap = IdentifyConfig().max_tag_gap_s
    xy_t, cov_t = tag_states_at(t, xy, cov, rows.t_s, gap, causal=False)
    d = xy_t - rows.xy_world_m
    cam = ground_covariances(rows, IdentifyConfig().default_ground_var_m2)
    half = VELOCITY_HALF_S
    v_rows = finite_difference_velocity(rows.t_s, rows.xy_world_m, rows.track_id, half)
    v_tag = finite_difference_velocity(t, xy, np.zeros(len(t)), half)
    v_t, _ = tag_states_at(t, v_tag, cov, rows.t_s, gap, causal=False)
    return fit_error_model(rows.t_s, d, cov_t, cam, v_t - v_rows)


def _nlos_range_bias(pose: PoseStep, cfg: CalibrationConfig) -> float:
    """The walk's NLoS range excess: the median range excess of the readings the fit
    calls outliers, less the inliers' (whatever the camera's own distance bias is), never
    negative (a delayed first path only lengthens a range); 0 with fewer than
    ``min_nlos_class_size`` of either."""
    e = pose.range_excess_m
    if e is None:
        return 0.0
    inl = pose.fit.inliers & np.isfinite(e)
    out = ~pose.fit.inliers & np.isfinite(e)
    if inl.sum() < cfg.min_nlos_class_size or out.sum() < cfg.min_nlos_class_size:
        return 0.0
    return max(0.0, float(np.median(e[out]) - np.median(e[inl])))


def _smooth(t_s: np.ndarray, q: np.ndarray, cfg: CalibrationConfig) -> SmoothedTrack:
    if cfg.smooth_half_window_s > 0:
        return smooth_track(t_s, q, cfg.smooth_half_window_s)
    return SmoothedTrack(q, np.ones(len(q)), np.ones(len(q), bool), np.zeros_like(q),
                         np.full_like(q, np.nan))


def walker_ground(tracklets: Tracklets, walker: HeadTrack, calib: Calibration,
                  ground: GroundConfig) -> Tracklets:
    """The walker's rows (time order) with ground positions as ``optincam run`` makes them
    (:func:`~optincam.vision.ground.ground_positions` at the calibration's head width and
    tag height): what the noise tuning and the error model compare the tag with."""
    from optincam.vision.ground import ground_positions

    key = {(int(f), int(k)): i for i, (f, k) in
           enumerate(zip(tracklets.frame, tracklets.track_id, strict=True))}
    idx = np.array([key[(int(f), int(k))] for f, k in
                    zip(walker.frame, walker.track_id, strict=True)], np.int64)
    return ground_positions(tracklets.select(idx), calib.camera, calib.tag_height_m,
                            calib.head_width_m, ground)


def _cue_note(points: WalkerPoints) -> str:
    if points.metric and not math.isfinite(points.head_width_m):
        return (f"feet in {points.n_feet} frames (metric ground points); heads not used "
                f"(only {points.n_both} frames show head and feet to measure the head "
                f"width)")
    if points.metric:
        return (f"feet in {points.n_feet} frames (metric ground points), fused with the "
                f"head at the measured head width in the {points.n_both} frames with "
                f"both; heads alone in {max(points.n_heads - points.n_both, 0)}")
    return "heads at unit head width (too few frames show the feet)"


def _head_width(points: WalkerPoints, pose: PoseStep, walker: HeadTrack, cam: CameraModel,
                uwb: object, cfg: CalibrationConfig) -> tuple[float, str]:
    """The head width to write, and where it came from.

    Head points at unit width: the pose fit's scale. Metric points: the frames with head
    and feet (:func:`~optincam.calibration.camera_track.head_width_from_feet`); where too
    few frames show both, the fitted tag positions of the inlier readings against the head
    points at those times (the same ratio, the tag for the feet); with no head boxes at
    all, the documented default of :class:`~optincam.io.calibration.Calibration`.
    """
    if not points.metric:
        return pose.fit.head_width_m, "fitted (scale of the head points)"
    if math.isfinite(points.head_width_m):
        return points.head_width_m, f"from {points.n_both} frames with head and feet"
    heads = walker.has_head
    if heads.sum() >= cfg.min_track_rows:
        q = unit_head_points(cam, walker.head_xyxy[heads])
        t_read = uwb.t_s[pose.rows] + pose.offset  # type: ignore[attr-defined]
        qi, ok = interpolate_rows(walker.t_s[heads], q, t_read, cfg.max_interp_gap_s)
        ok &= pose.fit.inliers
        if ok.sum() >= cfg.min_track_rows:
            local = polar_to_local(np.stack(
                [uwb.range_m[pose.rows], uwb.azimuth_rad[pose.rows],  # type: ignore[attr-defined]
                 uwb.elevation_rad[pose.rows]], -1))  # type: ignore[attr-defined]
            tag = pose.fit.anchor.local_to_world(local[ok])
            ratio = (np.linalg.norm(tag[:, :2] - cam.centre_world_m[:2], axis=1)
                     / np.linalg.norm(qi[ok, :2], axis=1))
            return float(np.median(ratio)), (f"from the tag positions of {int(ok.sum())} "
                                             f"readings (too few frames with head and feet)")
    default = Calibration.__dataclass_fields__["head_width_m"].default
    return float(default), (f"the default: {int(heads.sum())} head boxes, too few of them "
                            f"beside the feet or the readings to measure it; the run "
                            f"measures each person's own where their feet are in view")


def _train_detector(uwb: object, labels: np.ndarray, cfg: CalibrationConfig,
                    rng: np.random.Generator) -> tuple[object | None, str]:
    """(detector or None, note) from the RANSAC labels."""
    from optincam.uwb.nlos import LightGbmNlosDetector

    if not cfg.train_nlos:
        return None, "none (disabled in the configuration)"
    X, names = uwb.feature_matrix()  # type: ignore[attr-defined]
    if not names:
        return None, "none: the recording has no signal-quality feature columns"
    sel = labels >= 0
    y = labels[sel]
    n_out, n_in = int((y == 1).sum()), int((y == 0).sum())
    k = cfg.min_nlos_class_size
    if n_out < k or n_in < k:
        return None, (f"none: too few {'outliers' if n_out < k else 'inliers'} to learn from "
                      f"({n_out} outliers, {n_in} inliers; need {k} of each)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        det = LightGbmNlosDetector().fit(X[sel], y, names, rng=rng)
    return det, (f"LightGBM on {len(names)} features ({', '.join(names[:6])}"
                 f"{', ...' if len(names) > 6 else ''}), {n_in} LoS / {n_out} NLoS readings")


def calibrate_recording(recording_dir: str | Path, out_path: str | Path,
                        camera_path: str | Path | None = None,
                        config: CalibrationConfig | None = None, seed: int = 0,
                        uwb: str | Path | None = None) -> tuple[Calibration, str]:
    """``optincam calibrate``: calibrate from a recording folder and write the files.

    Writes ``out_path`` (``calibration.json``) and, when a detector was trained,
    :func:`nlos_model_path` (``calibration_nlos_model.json``) beside it (referenced
    relative to it).

    Args:
        recording_dir: The calibration-walk recording.
        out_path: The ``calibration.json`` to write.
        camera_path: A ``camera.json`` to use instead of the recording's.
        config: Settings (default :class:`CalibrationConfig`).
        seed: Seed of the random generator.
        uwb: The walk's UWB readings from this instead of its ``uwb.csv`` (a device log
            as ``FILE?format=F``: :func:`optincam.io.recording.load_recording`).

    Returns:
        ``(calibration, summary)``: the calibration (as read back from ``out_path``) and a
        short human-readable summary.

    Raises:
        InputFileError: Bad recording or camera file (names the file).
    """
    rec = load_recording(recording_dir, uwb=uwb)
    camera = CameraModel.from_json(camera_path) if camera_path is not None else None
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    calib, report = calibrate(rec, camera, config or CalibrationConfig(),
                              np.random.default_rng(seed),
                              nlos_model_path=nlos_model_path(out_path))
    calib.to_json(out_path)
    written = Calibration.from_json(out_path)
    em = written.error_model
    extra = (f"\n  error model (matcher): inlier sd {math.hypot(em.white_sd_m, em.offset_sd_m):.3f}"
             f" m beyond the states' covariances, outliers {em.outlier_share:.1%} "
             f"(+{em.outlier_sd_m:.2f} m), correlation time {em.correlation_s:.2f} s, "
             f"velocity sd {em.velocity_sd_mps:.2f} m/s, tag covariance x"
             f"{em.tag_cov_scale:.2f}"
             if em is not None else "\n  error model (matcher): too few residuals; defaults")
    extra += (f"\n  NLoS range bias {written.ukf.nlos_range_bias_m:.3f} m (the walk's outliers' "
              f"median excess range over its inliers'; subtracted from NLoS readings)")
    pn = report.process_noise
    extra += f"\n  process noise velocity_var {written.ukf.velocity_var:.3f}"
    if pn is not None:
        extra += (f" (the walker's velocity diffuses {pn.rate_m2_s3:.3f} m^2/s^3 on camera: "
                  f"{pn.velocity_var:.3f} at the UWB interval {pn.dt_uwb_s:.3f} s"
                  + ("" if (config or CalibrationConfig()).fit_process_noise else
                     ", not applied (CalibrationConfig.fit_process_noise)") + ")")
    return written, report.summary() + extra + f"\n  wrote {out_path}"
