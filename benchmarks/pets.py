"""Camera tracking on real video: PETS 2009 S2.L1 View 001 (795 frames, 768x576).

Steps:

1. Camera calibration from ground points taken from the ground truth
   (``optincam.sim.pets.calibrate_from_points``): in a handful of frames
   (``--calib-frames``, default 8 frames 100 apart), the bottom centres of the
   flag-1 boxes whose feet are inside the image are paired with the boxes' world foot
   points (z = 0). K has square pixels and the principal point at the image centre; the
   focal length and k1 are found by a small Nelder-Mead search minimising the RMS
   reprojection error of ``estimate_pose_points`` (solvePnP) at each candidate.
2. YOLOX-Nano (416x416) on every frame, person tracking (``track_detections``; the
   default Kalman tracker with each frame's colour histograms as online runs use them
   where a recording has a video, ``--no-looks`` for motion alone as offline runs track;
   ``--method ocsort``), foot-point
   ground positions (``ground_positions``).
   Frame times are ``frame / 7`` s: PETS was recorded at about 7 fps although the
   container says 10 (field notes).
3. Metrics against ``gt.txt`` (boxes flag 1; flag-0 boxes are ignore regions): detection
   F1 of the tracker's input detections (score >= the tracker's threshold), MOTA and IDF1
   at IoU 0.5 (``optincam.evaluation.mot``), and the median distance between the ground
   position of each tracked box matched to a gt box (IoU >= 0.5) and that gt box's world
   position.

Ground-truth boxes are 1-based (MOTChallenge): 1 is subtracted from x and y.

Usage::

    python benchmarks/pets.py [--data DIR] [--model yolox_nano.onnx] [--input 416]

Without ``--data`` the data is looked for in the ``shared`` folder beside the repository;
if absent the script says so and exits 0 (skipped).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from optincam.evaluation.mot import (
    BoxSequence,
    clear_mot,
    detection_scores,
    identity_scores,
    match_boxes_per_frame,
)
from optincam.io.tables import Frames
from optincam.sim.pets import calibrate_from_points, calibration_points, read_gt
from optincam.vision.detectors import YoloxDetector
from optincam.vision.ground import GroundConfig, ground_positions
from optincam.vision.kalman_tracker import KalmanTrackerParams
from optincam.vision.tracking import (
    PersonTrackerConfig,
    detect_video,
    read_video_frames,
    track_detections,
)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEFAULT_DATA = SHARED / "data" / "pets2009_s2l1"
DEFAULT_MODEL = SHARED / "models" / "yolox_nano.onnx"
FPS = 7.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--input", type=int, default=416, help="square network input size")
    ap.add_argument("--det-threshold", type=float, default=0.3)
    ap.add_argument("--track-threshold", type=float,
                    default=PersonTrackerConfig.score_threshold)
    ap.add_argument("--lost-track-s", type=float, default=PersonTrackerConfig.lost_track_s)
    ap.add_argument("--method", choices=("kalman", "ocsort"),
                    default=PersonTrackerConfig.method, help="person tracker")
    ap.add_argument("--contest-margin", type=float,
                    default=KalmanTrackerParams.contest_margin,
                    help="the Kalman tracker's contest margin (see vision/kalman_tracker.py)")
    ap.add_argument("--no-looks", action="store_true",
                    help="the Kalman tracker without the frames' colour histograms (motion "
                         "alone, as offline runs and recordings without a video)")
    ap.add_argument("--calib-frames", type=int, nargs="+",
                    default=[0, 100, 200, 300, 400, 500, 600, 700])
    args = ap.parse_args(argv)
    data = args.data or DEFAULT_DATA
    video, gt_path = data / "View_001.avi", data / "gt.txt"
    if not (video.is_file() and gt_path.is_file()):
        if args.data is not None:
            print(f"error: {data} lacks View_001.avi or gt.txt", file=sys.stderr)
            return 2
        print(f"SKIPPED: PETS 2009 S2.L1 data not found at {data}")
        return 0
    if not args.model.is_file():
        print(f"SKIPPED: detector model not found at {args.model}")
        return 0

    gt = read_gt(gt_path)
    world, px = calibration_points(gt, args.calib_frames)
    cam, rms = calibrate_from_points(world, px)
    # Camera-only floor: back-project every gt foot point (flag 1, feet in view).
    all_w, all_px = calibration_points(gt, sorted(set(gt["frame"].tolist())))
    back = cam.pixel_to_plane(all_px, 0.0)[:, :2]
    cam_err = np.linalg.norm(back - all_w[:, :2], axis=1)
    print(f"calibration: {len(world)} ground points from {len(args.calib_frames)} frames, "
          f"fx={cam.fx:.1f} k1={cam.dist[0]:.4f} rms={rms:.2f} px; "
          f"camera centre {np.round(cam.centre_world_m, 2).tolist()} m; "
          f"back-projected gt foot points: median {np.median(cam_err):.3f} m "
          f"(p90 {np.percentile(cam_err, 90):.3f} m, n={len(cam_err)})")

    n_frames = int(gt["frame"].max()) + 1
    frames = Frames(frame=np.arange(n_frames), t_s=np.arange(n_frames) / FPS)
    det = YoloxDetector(args.model, input_size=(args.input, args.input),
                        score_threshold=args.det_threshold)
    t0 = time.perf_counter()
    dets = detect_video(det, frames, video)
    t_det = time.perf_counter() - t0
    cfg = PersonTrackerConfig(score_threshold=args.track_threshold,
                              lost_track_s=args.lost_track_s, frame_rate_hz=FPS,
                              method=args.method,
                              kalman=KalmanTrackerParams(contest_margin=args.contest_margin))
    images = None if args.no_looks else (
        (f, img) for _, f, img in read_video_frames(video, frames))
    t0 = time.perf_counter()
    tracks = track_detections(dets, frames, cfg, images=images)
    t_trk = time.perf_counter() - t0
    tracks = ground_positions(tracks, cam, config=GroundConfig())
    print(f"{n_frames} frames: detector {1000 * t_det / n_frames:.1f} ms/frame "
          f"({len(dets)} boxes >= {args.det_threshold}), tracker"
          f"{'' if args.no_looks else ' (decoding and histograms included)'} "
          f"{1000 * t_trk / n_frames:.2f} ms/frame, {len(np.unique(tracks.track_id))} tracks, "
          f"{len(tracks)} rows")

    valid = gt["flag"] == 1
    gts = BoxSequence(gt["frame"][valid], gt["id"][valid], gt["xyxy"][valid])
    ign = BoxSequence(gt["frame"][~valid], gt["id"][~valid], gt["xyxy"][~valid])
    keep = dets.score >= args.track_threshold
    dseq = BoxSequence(dets.frame[keep], np.zeros(int(keep.sum())), dets.xyxy[keep])
    tseq = BoxSequence(tracks.frame, tracks.track_id, tracks.xyxy)
    ds = detection_scores(gts, dseq, 0.5, ign)
    cm = clear_mot(gts, tseq, 0.5, ign)
    ids = identity_scores(gts, tseq, 0.5, ign)
    gi, ti = match_boxes_per_frame(gts, tseq, 0.5)
    gw = gt["world"][valid][gi]
    tw = tracks.xy_world_m[ti]
    ok = np.isfinite(tw).all(1)
    err = np.linalg.norm(tw[ok] - gw[ok], axis=1)
    print(f"detections: P {ds['precision']:.3f} R {ds['recall']:.3f} "
          f"(tp {ds['tp']}, fp {ds['fp']}, fn {ds['fn']})")
    print(f"tracking: tp {cm['tp']} fp {cm['fp']} fn {cm['fn']} idsw {cm['idsw']} "
          f"frag {cm['frag']} MT {cm['mostly_tracked']} ML {cm['mostly_lost']} "
          f"motp {cm['motp']:.3f}; idp {ids['idp']:.3f} idr {ids['idr']:.3f}")
    methods, counts = np.unique(tracks.ground_method, return_counts=True)
    by_method = ", ".join(f"{m} {c}" for m, c in zip(methods.tolist(), counts.tolist(),
                                                     strict=True))
    print(f"ground: {ok.sum()} of {len(ti)} matched tracked boxes with a position; "
          f"p90 {np.percentile(err, 90):.3f} m; rows by method: {by_method}")
    print(f"detection_f1: {ds['f1']:.4f}")
    print(f"mota: {cm['mota']:.4f}")
    print(f"idf1: {ids['idf1']:.4f}")
    print(f"ground_err_median_m: {float(np.median(err)):.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
