"""A recording folder from the real PETS 2009 S2.L1 video with simulated UWB tags.

PETS 2009 S2.L1 View 001 (768x576, 795 frames) has ground-truth boxes and ground-plane
foot points for every person (``gt.txt``, MOTChallenge 2015), but no UWB data. This module
turns it into a recording of the interface spec whose camera side is real and whose UWB
side is simulated on the real trajectories:

* ``video.avi``: a symlink to ``View_001.avi`` (a copy where symlinks fail);
  ``frames.csv``: ``t_s = frame / fps`` (PETS was recorded at about 7 fps although the
  container says 10).
* ``camera.json``: calibrated from ground points of the ground truth
  (:func:`calibrate_pets_camera`: box bottom centres of flag-1 boxes with their feet in the
  image, paired with the boxes' world foot points; square pixels, principal point at the
  image centre, focal length and k1 by Nelder-Mead on the solvePnP reprojection RMS).
* ``uwb.csv``: ``n_tags`` tags carried by long-lived people chosen by ``rng`` (only
  flag-1 rows and at least ``min_track_frames`` frames), read at about 5 Hz by one anchor
  beside the camera, with the simulator's measurement model
  (:func:`optincam.sim.uwb_model.simulate_uwb`): every person of the ground truth gets a
  drawn body (stacked vertical cylinders, :func:`optincam.sim.crowd.draw_bodies`) at their
  ground-truth position, heading along their smoothed velocity, so that bodies (the
  carrier's own included) between anchor and tag make a reading NLoS. The tag is in the
  carrier's right trouser pocket (about 1 m high, 0.15-0.25 m to the right of the foot
  point). Outside the carrier's ground-truth span the tag's rounds fail.
* ``gt.csv``: every box of ``gt.txt`` (1-based ``x, y, w, h`` converted to 0-based
  ``x1, y1, x2, y2``), person ids as in ``gt.txt``, the carriers' tag ids, world foot
  points, ``visible`` 1 and an extra column ``flag`` (PETS: 0 marks boxes to ignore).
* ``tags_gt.csv``: the true tag position of every UWB reading; ``calibration_true.json``:
  the camera, the true anchor, the mean tag height, the default head width, and UKF noise
  ``R_los = R_nlos =`` the NLoS second moments of the simulator (no NLoS detector is
  trained for this recording, so one inflated noise must cover both), and matching
  thresholds with ``u_th`` scaled to the distances (below); ``pets.json``: what was drawn.

The people are 13-38 m from an anchor beside the PETS camera (median about 26 m), four
times the simulator's (and the paper's) room-scale ranges (median about 6 m), and the
UKF's position covariance grows with the square of the range: with the default
``u_th = 1.5 m^2`` every tag moment would count as too uncertain and nobody would ever be
revealed. So, unless ``matching`` is given, ``u_th`` is the default times
``(median range / SIM_MEDIAN_RANGE_M)^2`` (never less than the default) and ``c_th`` the
default.

No ``detections.csv`` is written: ``optincam run`` must run a detector over the video.

    from optincam.sim.pets import make_pets_recording
    rec = make_pets_recording("shared/data/pets2009_s2l1", "pets_rec", 2,
                              np.random.default_rng(0))
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import asdict
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from optincam.geometry.anchor import AnchorPose
from optincam.geometry.camera import CameraModel
from optincam.io.calibration import Calibration, MatchingParams, UkfNoise
from optincam.io.csvio import write_text_atomic
from optincam.io.tables import Frames, GroundTruth
from optincam.sim.crowd import Bodies, CrowdParams, CrowdTrajectory, draw_bodies
from optincam.sim.scene import TagTruth
from optincam.sim.uwb_model import UwbSimParams, simulate_uwb, true_ukf_noise

__all__ = ["DEFAULT_CALIB_FRAMES", "IMAGE_SIZE", "PETS_FPS", "anchor_beside_camera",
           "calibrate_from_points", "calibrate_pets_camera", "calibration_points",
           "make_pets_recording", "pets_crowd", "read_gt"]

#: Image size of PETS 2009 View 001.
IMAGE_SIZE = (768, 576)
#: The real frame rate of PETS 2009 S2.L1 (the container says 10).
PETS_FPS = 7.0
#: Frames whose ground-truth foot points calibrate the camera.
DEFAULT_CALIB_FRAMES = (0, 100, 200, 300, 400, 500, 600, 700)
#: Step length of the gait bob of the simulated tag (one bob per step).
STEP_LENGTH_M = 0.7
#: Median anchor-tag range of the simulator's scenes, for which the default ``u_th`` holds.
SIM_MEDIAN_RANGE_M = 6.0


# --------------------------------------------------------------------------- ground truth


def read_gt(path: str | Path) -> dict[str, np.ndarray]:
    """Read a MOT15 ``gt.txt``.

    Args:
        path: The file (``frame,id,x,y,w,h,flag,world_x,world_y,...``, 1-based frames and
            box corners).

    Returns:
        ``frame`` (N,) 0-based video index, ``id`` (N,), ``xyxy`` (N, 4) 0-based box,
        ``flag`` (N,), ``world`` (N, 2) foot point in metres.
    """
    a = np.loadtxt(path, delimiter=",", ndmin=2)
    x1, y1 = a[:, 2] - 1.0, a[:, 3] - 1.0
    return {"frame": a[:, 0].astype(np.int64) - 1, "id": a[:, 1].astype(np.int64),
            "xyxy": np.column_stack([x1, y1, x1 + a[:, 4], y1 + a[:, 5]]),
            "flag": a[:, 6].astype(np.int64), "world": a[:, 7:9]}


# --------------------------------------------------------------------------- camera


def calibration_points(gt: dict[str, np.ndarray], frames: list[int] | tuple[int, ...],
                       image_size: tuple[int, int] = IMAGE_SIZE
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Ground points for calibration: flag-1 boxes of ``frames`` with their feet in view.

    Args:
        gt: As :func:`read_gt`.
        frames: The 0-based frames to use.
        image_size: ``(width, height)``.

    Returns:
        ``(world, px)``: (N, 3) world foot points (z = 0) and (N, 2) box bottom centres.
    """
    w, h = image_size
    b = gt["xyxy"]
    m = (np.isin(gt["frame"], frames) & (gt["flag"] == 1) & (b[:, 3] < h - 2)
         & (b[:, 0] > 1) & (b[:, 2] < w - 2))
    px = np.column_stack([(b[m, 0] + b[m, 2]) / 2, b[m, 3]])
    world = np.column_stack([gt["world"][m], np.zeros(int(m.sum()))])
    return world, px


def calibrate_from_points(world: np.ndarray, px: np.ndarray,
                          image_size: tuple[int, int] = IMAGE_SIZE
                          ) -> tuple[CameraModel, float]:
    """Camera from ground points: square pixels, principal point at the image centre,
    focal length and k1 by Nelder-Mead on the solvePnP reprojection RMS.

    Args:
        world: (N, 3) world points.
        px: (N, 2) their pixels.
        image_size: ``(width, height)``.

    Returns:
        ``(camera, rms_px)``.
    """
    from optincam.vision.camera_calibration import estimate_pose_points

    w, h = image_size

    def model(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f = float(np.exp(p[0]))
        K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
        return K, np.array([p[1], 0, 0, 0, 0.0])

    def cost(p: np.ndarray) -> float:
        K, d = model(p)
        try:
            return estimate_pose_points(world, px, K, d)[2]
        except ValueError:
            return 1e9

    best = min((cost(np.array([np.log(f), 0.0])), f) for f in (400, 600, 800, 1000, 1300, 1800))
    res = minimize(cost, np.array([np.log(best[1]), 0.0]), method="Nelder-Mead",
                   options={"xatol": 1e-5, "fatol": 1e-5, "maxiter": 400})
    K, d = model(res.x)
    R, t, rms = estimate_pose_points(world, px, K, d)
    return CameraModel(K=K, dist=d, R=R, t=t, image_size=tuple(image_size)), rms


def calibrate_pets_camera(gt: dict[str, np.ndarray],
                          frames: list[int] | tuple[int, ...] = DEFAULT_CALIB_FRAMES,
                          image_size: tuple[int, int] = IMAGE_SIZE
                          ) -> tuple[CameraModel, float]:
    """The PETS camera from the ground-truth foot points of ``frames`` (see
    :func:`calibration_points` and :func:`calibrate_from_points`)."""
    world, px = calibration_points(gt, list(frames), image_size)
    return calibrate_from_points(world, px, image_size)


# --------------------------------------------------------------------------- people


def _fill_missing(x: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(T, ...) values with the invalid rows replaced by the nearest valid row (earlier
    first; rows before the first valid one take it). All rows when none is valid."""
    if not valid.any():
        return x.copy()
    idx = np.where(valid, np.arange(len(valid)), -1)
    prev = np.maximum.accumulate(idx)
    first = int(np.argmax(valid))
    return x[np.where(prev >= 0, prev, first)]


def _smooth(x: np.ndarray, half: int) -> np.ndarray:
    """(T, D) moving average over ``2 * half + 1`` rows, shrinking at the ends."""
    if half <= 0 or len(x) < 2:
        return x.copy()
    k = np.ones(2 * half + 1)
    num = np.stack([np.convolve(x[:, d], k, mode="same") for d in range(x.shape[1])], 1)
    den = np.convolve(np.ones(len(x)), k, mode="same")[:, None]
    return num / den


def pets_crowd(gt: dict[str, np.ndarray], n_frames: int, fps: float,
               params: CrowdParams | None = None, smooth_frames: int = 2,
               min_speed_mps: float = 0.2) -> tuple[CrowdTrajectory, np.ndarray]:
    """The ground truth's people as a :class:`CrowdTrajectory` on the frame grid.

    Each person is present from their first to their last ground-truth frame (all flags);
    frames inside that span without a box are interpolated linearly; outside it the
    position is held (and ``present`` is False). Headings follow the velocity of the
    positions smoothed over ``2 * smooth_frames + 1`` frames, held while slower than
    ``min_speed_mps`` (the first heading before the first move). The hip bob has the
    walking model's amplitude at full speed, one cycle per ``STEP_LENGTH_M`` walked.

    Args:
        gt: As :func:`read_gt`.
        n_frames: Number of video frames (the grid).
        fps: Frame rate (grid step ``1 / fps``).
        params: Walking model (only ``gait_bob_m`` and ``speed_range_mps`` are used;
            None: defaults).
        smooth_frames: Half-width of the velocity smoothing.
        min_speed_mps: Slowest speed that still sets a heading.

    Returns:
        ``(crowd, person_ids)``: the trajectories (P people in ``person_ids`` order) and
        the (P,) ground-truth ids.
    """
    params = CrowdParams() if params is None else params
    ids = np.unique(gt["id"])
    T, P = int(n_frames), len(ids)
    t = np.arange(T) / fps
    xy = np.zeros((T, P, 2))
    heading = np.zeros((T, P))
    speed = np.zeros((T, P))
    phase = np.zeros((T, P))
    present = np.zeros((T, P), bool)
    for j, pid in enumerate(ids.tolist()):
        m = (gt["id"] == pid) & (gt["frame"] >= 0) & (gt["frame"] < T)
        f = gt["frame"][m]
        if len(f) == 0:
            continue
        order = np.argsort(f, kind="stable")
        f, w = f[order], gt["world"][m][order]
        lo, hi = int(f[0]), int(f[-1])
        span = np.arange(lo, hi + 1)
        p = np.column_stack([np.interp(span, f, w[:, 0]), np.interp(span, f, w[:, 1])])
        ps = _smooth(p, smooth_frames)
        v = np.gradient(ps, 1.0 / fps, axis=0) if len(span) > 1 else np.zeros_like(ps)
        s = np.linalg.norm(v, axis=1)
        moving = s >= min_speed_mps
        h = _fill_missing(np.arctan2(v[:, 1], v[:, 0]), moving)
        dist = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        inside = np.zeros(T, bool)
        inside[span] = True
        full = np.zeros((T, 2))
        full[span] = p
        xy[:, j] = _fill_missing(full, inside)
        hh = np.zeros(T)
        hh[span] = h
        heading[:, j] = _fill_missing(hh, inside)
        speed[span, j] = s
        phase[span, j] = 2.0 * np.pi * dist / STEP_LENGTH_M
        phase[:, j] = _fill_missing(phase[:, j], inside)
        present[span, j] = True
    top = max(params.speed_range_mps[1], 1e-6)
    bob = params.gait_bob_m * np.clip(speed / top, 0.0, 1.0)
    crowd = CrowdTrajectory(t_s=t, xy_m=xy, heading_rad=heading, speed_mps=speed,
                            gait_phase_rad=phase, bob_amp_m=bob, present=present)
    return crowd, ids


# --------------------------------------------------------------------------- anchor


def anchor_beside_camera(camera: CameraModel, target_xy_m: np.ndarray,
                         offset_right_m: float = 0.5, drop_m: float = 0.2,
                         aim_height_m: float = 1.0) -> AnchorPose:
    """An anchor mounted beside the camera, its boresight aimed at a ground point.

    Args:
        camera: The camera.
        target_xy_m: (2,) the point the boresight aims at (e.g. the centre of the walking
            area), at ``aim_height_m`` above the ground.
        offset_right_m: Horizontal offset to the camera's right (negative: left).
        drop_m: How far below the camera centre.
        aim_height_m: Height of the aim point.

    Returns:
        The anchor pose (no roll).
    """
    c = np.asarray(camera.centre_world_m, float)
    right = np.array([camera.R[0, 0], camera.R[0, 1], 0.0])
    n = float(np.linalg.norm(right))
    right = right / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    pos = c + offset_right_m * right - np.array([0.0, 0.0, drop_m])
    aim = np.array([target_xy_m[0], target_xy_m[1], aim_height_m]) - pos
    yaw = math.atan2(aim[1], aim[0])
    pitch = math.atan2(-aim[2], math.hypot(aim[0], aim[1]))
    return AnchorPose.from_yaw_pitch_roll(pos, yaw, pitch, 0.0)


# --------------------------------------------------------------------------- recording


def _video_frame_count(video: Path) -> int:
    """The container's frame count (0 when OpenCV cannot tell)."""
    try:
        import cv2
    except ImportError:
        return 0
    cap = cv2.VideoCapture(str(video))
    try:
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) if cap.isOpened() else 0
    finally:
        cap.release()


def _link_or_copy(src: Path, dst: Path) -> str:
    """Symlink ``dst`` to ``src`` (absolute), or copy where that fails; says which."""
    if dst.is_symlink() or dst.exists():
        dst.unlink()
    try:
        dst.symlink_to(src.resolve())
        return "symlink"
    except OSError:
        shutil.copyfile(src, dst)
        return "copy"


def _choose_carriers(gt: dict[str, np.ndarray], ids: np.ndarray, n_tags: int,
                     min_track_frames: int, rng: np.random.Generator) -> np.ndarray:
    """(K,) indices into ``ids`` of the carriers: people whose rows are all flag 1 and who
    have at least ``min_track_frames`` rows, drawn by ``rng`` (sorted)."""
    rows = np.array([(gt["id"] == i).sum() for i in ids])
    all_flag1 = np.array([(gt["flag"][gt["id"] == i] == 1).all() for i in ids])
    eligible = np.flatnonzero(all_flag1 & (rows >= min_track_frames))
    if n_tags > len(eligible):
        raise ValueError(f"n_tags={n_tags}, but only {len(eligible)} people have "
                         f">= {min_track_frames} flag-1 frames")
    return np.sort(rng.choice(eligible, n_tags, replace=False))


def make_pets_recording(pets_dir: str | Path, out_dir: str | Path, n_tags: int,
                        rng: np.random.Generator, fps: float = PETS_FPS,
                        anchor: AnchorPose | None = None, *,
                        uwb: UwbSimParams | None = None, min_track_frames: int = 250,
                        calib_frames: tuple[int, ...] = DEFAULT_CALIB_FRAMES,
                        anchor_offset_m: float = 0.5, max_frames: int | None = None,
                        matching: MatchingParams | None = None) -> Path:
    """Write a recording folder from PETS 2009 S2.L1 with simulated UWB tags.

    See the module docstring for the files. Every random draw (bodies, carriers, UWB
    readings) comes from ``rng``.

    Args:
        pets_dir: Folder with ``View_001.avi`` and ``gt.txt``.
        out_dir: The recording folder to write (created).
        n_tags: Number of tags (``tag0``, ``tag1``, ...), each on its own carrier.
        rng: Random generator.
        fps: Frame rate of ``frames.csv`` (PETS: about 7).
        anchor: The anchor pose; None puts it ``anchor_offset_m`` to the right of the
            camera, 0.2 m lower, aimed at the centroid of the ground-truth foot points
            (:func:`anchor_beside_camera`).
        uwb: The UWB measurement model (None: :class:`UwbSimParams` defaults).
        min_track_frames: Least number of frames of a carrier (all flag 1).
        calib_frames: Frames whose foot points calibrate the camera.
        anchor_offset_m: See ``anchor``.
        max_frames: Keep only the first this many frames (None: all): ``frames.csv``,
            ``gt.csv`` and the UWB readings stop there (the camera is still calibrated
            from ``calib_frames``; carriers are chosen from the whole ground truth).
        matching: Matching thresholds of ``calibration_true.json``; None: the defaults
            with ``u_th`` scaled to the ranges (see the module docstring).

    Returns:
        The recording folder.

    Raises:
        FileNotFoundError: ``pets_dir`` lacks ``View_001.avi`` or ``gt.txt``.
        ValueError: Bad ``n_tags`` or ``fps``, or too few eligible carriers.
    """
    uwb = UwbSimParams() if uwb is None else uwb
    pets_dir, out = Path(pets_dir), Path(out_dir)
    video, gt_path = pets_dir / "View_001.avi", pets_dir / "gt.txt"
    for p in (video, gt_path):
        if not p.is_file():
            raise FileNotFoundError(f"{p}: PETS 2009 S2.L1 file not found")
    if int(n_tags) != n_tags or n_tags < 1:
        raise ValueError(f"n_tags must be a positive integer, got {n_tags}")
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be positive, got {fps}")
    out.mkdir(parents=True, exist_ok=True)

    gt = read_gt(gt_path)
    n_frames = max(_video_frame_count(video), int(gt["frame"].max()) + 1)
    if max_frames is not None:
        if int(max_frames) < 2:
            raise ValueError(f"max_frames must be at least 2, got {max_frames}")
        n_frames = min(n_frames, int(max_frames))
    camera, rms = calibrate_pets_camera(gt, calib_frames)
    crowd, ids = pets_crowd(gt, n_frames, fps)
    bodies: Bodies = draw_bodies(rng, len(ids), CrowdParams())
    carriers = _choose_carriers(gt, ids, int(n_tags), min_track_frames, rng)
    tag_ids = [f"tag{k}" for k in range(len(carriers))]
    if anchor is None:
        anchor = anchor_beside_camera(camera, gt["world"].mean(axis=0), anchor_offset_m)
    duration = (n_frames - 1) / fps
    sim = simulate_uwb(anchor, crowd, bodies, carriers, tag_ids, duration, 0.0, uwb, rng)

    how = _link_or_copy(video, out / "video.avi")
    frames = Frames(frame=np.arange(n_frames), t_s=np.arange(n_frames) / fps)
    frames.to_csv(out / "frames.csv")
    camera.to_json(out / "camera.json")
    sim.readings.to_csv(out / "uwb.csv")
    TagTruth(t_s=sim.t_camera_s, tag_id=sim.readings.tag_id,
             xyz_world_m=sim.tag_xyz_m).to_csv(out / "tags_gt.csv")

    tag_of = {int(ids[c]): t for c, t in zip(carriers, tag_ids, strict=True)}
    order = np.lexsort((gt["id"], gt["frame"]))
    g = {k: v[order] for k, v in gt.items()}
    keep = g["frame"] < n_frames
    g = {k: v[keep] for k, v in g.items()}
    GroundTruth(frame=g["frame"], person_id=np.array([str(i) for i in g["id"]], dtype=object),
                xyxy=g["xyxy"],
                tag_id=np.array([tag_of.get(int(i), "") for i in g["id"]], dtype=object),
                xy_world_m=g["world"], visible=np.ones(len(g["frame"])),
                extra={"flag": g["flag"].astype(float)}).to_csv(out / "gt.csv")

    nlos_R = true_ukf_noise(uwb).R_nlos
    alive = np.isfinite(sim.readings.range_m)
    tag_h = float(np.mean(sim.tag_xyz_m[alive, 2])) if alive.any() else 1.0
    med_range = float(np.median(sim.polar_true[alive, 0])) if alive.any() else \
        SIM_MEDIAN_RANGE_M
    if matching is None:
        d = MatchingParams()
        scale = max(1.0, (med_range / SIM_MEDIAN_RANGE_M) ** 2)
        matching = MatchingParams(c_th=d.c_th, u_th=d.u_th * scale)
    Calibration(camera=camera, anchor=anchor, tag_height_m=tag_h, clock_offset_s=0.0,
                ukf=UkfNoise(R_los=nlos_R, R_nlos=nlos_R), nlos_model=None,
                matching=matching).to_json(out / "calibration_true.json")
    nlos = sim.readings.nlos_true[alive]
    info = {
        "source": str(pets_dir.resolve()), "video": how, "fps": fps, "frames": n_frames,
        "camera_rms_px": round(float(rms), 4), "calib_frames": list(calib_frames),
        "carriers": {t: str(ids[c]) for c, t in zip(carriers, tag_ids, strict=True)},
        "anchor": anchor.to_dict(), "uwb_params": asdict(uwb),
        "uwb_readings": len(sim.readings), "uwb_failed_rounds": int((~alive).sum()),
        "nlos_fraction": round(float(nlos.mean()), 4) if len(nlos) else 0.0,
        "gt_rows": int(len(g["frame"])), "people": int(len(ids)),
        "median_range_m": round(med_range, 3), "matching": asdict(matching),
    }
    write_text_atomic(out / "pets.json", json.dumps(info, indent=2) + "\n")
    return out
