"""Int8 YOLOX-Nano against fp32 on PETS 2009 S2.L1: detection quality and speed.

Three models of the same network at 416x416: the shipped fp32 ``yolox_nano.onnx``, int8
static (``quantize_detector(..., method="static")``: QDQ, per-channel weights, percentile
calibration, the head's output tail in float) and int8 dynamic (``method="dynamic"``).

- Calibration (static): ``--calib-frames`` frames evenly spaced over the FIRST half of the
  video (frames 0-396); evaluation on the SECOND half (frames 397-794, every ``--eval-step``-th
  frame). The two sets share no frame.
- Quality against ``gt.txt`` (flag-1 boxes; flag-0 boxes are ignore regions, as in
  ``benchmarks/pets.py``), one-to-one matching at IoU 0.5 per frame
  (``optincam.evaluation.mot.detection_scores``): precision, recall and F1 of the boxes at the
  person tracker's score threshold (``PersonTrackerConfig.score_threshold``, 0.6: the boxes
  that drive tracking; ``f1_*``) and of every box the detector returns (its own threshold 0.3;
  ``f1_all_*``); ``agreement_*``: the share of fp32's boxes (at the tracker's threshold) that
  the model also finds at IoU 0.5. Detections come from the 2-thread sessions.
- Speed: ``YoloxDetector.detect`` (letterbox, onnxruntime, decode, NMS) per frame with 1 and
  with 2 intra-op threads (the detector's session options), over the same ``--time-frames``
  evaluation frames for every model; ``--rounds`` rounds, the models interleaved within each
  round; per round the median, reported: the fastest round's (the machine may be shared).
- Ablations (F1 only): static with the output tail quantised too, with MinMax calibration,
  and with per-tensor weights.

Usage::

    .venv/bin/python benchmarks/detector_int8.py [--calib-frames 32] [--eval-step 2]
        [--time-frames 40] [--rounds 3]

Without the PETS data or the model the script says SKIPPED and exits 0. Ends with
``name: value`` lines. About 2 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from optincam.evaluation.mot import BoxSequence, detection_scores
from optincam.io.tables import Detections
from optincam.masking.masker import decoded_frames
from optincam.sim.pets import read_gt
from optincam.vision.detectors import YoloxDetector
from optincam.vision.quantize import quantize_detector, sample_video_frames
from optincam.vision.tracking import PersonTrackerConfig

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEFAULT_DATA = SHARED / "data" / "pets2009_s2l1"
DEFAULT_MODEL = SHARED / "models" / "yolox_nano.onnx"

#: Video frames 0 .. SPLIT - 1 calibrate, SPLIT .. end are evaluated: half of PETS09-S2L1's
#: 795 frames (its README).
SPLIT = 397

#: Score threshold of the boxes that drive tracking (the person tracker's default).
TRACK_THRESHOLD = PersonTrackerConfig.score_threshold

#: IoU of a match (MOTChallenge's convention, as ``benchmarks/pets.py``).
IOU = 0.5


def boxes(dets: list[Detections], threshold: float) -> BoxSequence:
    """All frames' boxes scoring at least ``threshold``."""
    frame = np.concatenate([d.frame for d in dets])
    xyxy = np.concatenate([d.xyxy.reshape(-1, 4) for d in dets])
    keep = np.concatenate([d.score for d in dets]) >= threshold
    return BoxSequence(frame[keep], np.zeros(int(keep.sum())), xyxy[keep])


def detect_all(model: Path, frames: list[tuple[int, np.ndarray]]) -> list[Detections]:
    """Every frame's detections with a 2-thread session."""
    det = YoloxDetector(model, num_threads=2)
    return [det.detect(img, frame=f) for f, img in frames]


def time_models(models: dict[str, Path], frames: list[np.ndarray], threads: int,
                rounds: int) -> dict[str, list[float]]:
    """Median ms per ``detect`` call per round, the models interleaved in each round."""
    dets = {k: YoloxDetector(p, num_threads=threads) for k, p in models.items()}
    out: dict[str, list[float]] = {k: [] for k in models}
    for _ in range(rounds):
        for k, d in dets.items():
            for img in frames[:3]:  # warm-up
                d.detect(img)
            ts = []
            for img in frames:
                t0 = time.perf_counter()
                d.detect(img)
                ts.append(time.perf_counter() - t0)
            out[k].append(1000.0 * float(np.median(ts)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="PETS S2.L1 folder")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="fp32 YOLOX model")
    ap.add_argument("--calib-frames", type=int, default=32,
                    help="static calibration frames from frames 0-396 (default 32)")
    ap.add_argument("--eval-step", type=int, default=2,
                    help="evaluate every N-th frame of frames 397-794 (default 2)")
    ap.add_argument("--time-frames", type=int, default=40,
                    help="evaluation frames timed per model and round (default 40)")
    ap.add_argument("--rounds", type=int, default=3, help="timing rounds (default 3)")
    ap.add_argument("--no-ablations", action="store_true", help="skip the ablation models")
    args = ap.parse_args(argv)
    video, gt_path = args.data / "View_001.avi", args.data / "gt.txt"
    if not (video.is_file() and gt_path.is_file()):
        print(f"SKIPPED: PETS 2009 S2.L1 data not found at {args.data}")
        return 0
    if not args.model.is_file():
        print(f"SKIPPED: detector model not found at {args.model}")
        return 0

    t_start = time.perf_counter()
    calib = sample_video_frames(video, args.calib_frames, 0, SPLIT)
    frames = [(i, img) for i, img in enumerate(decoded_frames(video))
              if i >= SPLIT and (i - SPLIT) % args.eval_step == 0]
    ev_idx = np.array([f for f, _ in frames])
    print(f"calibration: {len(calib)} frames evenly spaced over video frames 0-{SPLIT - 1}; "
          f"evaluation: {len(frames)} frames {ev_idx[0]}-{ev_idx[-1]} (every "
          f"{args.eval_step}), disjoint from the calibration frames")

    gt = read_gt(gt_path)
    in_eval = np.isin(gt["frame"], ev_idx)
    valid = in_eval & (gt["flag"] == 1)
    ignored = in_eval & (gt["flag"] != 1)
    gts = BoxSequence(gt["frame"][valid], gt["id"][valid], gt["xyxy"][valid])
    ign = BoxSequence(gt["frame"][ignored], gt["id"][ignored], gt["xyxy"][ignored])
    print(f"ground truth: {len(gts)} boxes (flag 1), {len(ign)} ignored (flag 0)")

    with tempfile.TemporaryDirectory(prefix="optincam_int8_") as tmp:
        work = Path(tmp)
        models = {"fp32": args.model}
        quant_s: dict[str, float] = {}
        variants = {"int8_static": ({"method": "static"}, calib),
                    "int8_dynamic": ({"method": "dynamic"}, None)}
        if not args.no_ablations:
            variants.update({
                "int8_static_output_quantised": ({"keep_output_float": False}, calib),
                "int8_static_minmax": ({"calibration": "minmax"}, calib),
                "int8_static_per_tensor": ({"per_channel": False}, calib)})
        for name, (kw, images) in variants.items():
            t0 = time.perf_counter()
            models[name] = quantize_detector(args.model, work / f"{name}.onnx", images, **kw)
            quant_s[name] = time.perf_counter() - t0
        sizes = {k: p.stat().st_size for k, p in models.items()}

        quality: dict[str, dict] = {}
        fp32_boxes = None
        for name, path in models.items():
            dets = detect_all(path, frames)
            at_track = boxes(dets, TRACK_THRESHOLD)
            q = {"track": detection_scores(gts, at_track, IOU, ign),
                 "all": detection_scores(gts, boxes(dets, 0.0), IOU, ign)}
            if fp32_boxes is None:
                fp32_boxes = at_track
            q["agreement"] = detection_scores(fp32_boxes, at_track, IOU)["recall"]
            quality[name] = q
            s, a = q["track"], q["all"]
            print(f"{name}: at score >= {TRACK_THRESHOLD}: P {s['precision']:.3f} "
                  f"R {s['recall']:.3f} F1 {s['f1']:.3f} (tp {s['tp']}, fp {s['fp']}, "
                  f"fn {s['fn']}); all boxes (>= 0.3): P {a['precision']:.3f} "
                  f"R {a['recall']:.3f} F1 {a['f1']:.3f}; {q['agreement']:.1%} of fp32's "
                  f"boxes found; {sizes[name]:,} bytes"
                  + (f"; quantised in {quant_s[name]:.1f} s" if name in quant_s else ""))

        timed = {k: models[k] for k in ("fp32", "int8_static", "int8_dynamic")}
        t_frames = [img for _, img in frames[:args.time_frames]]
        speed: dict[tuple[str, int], float] = {}
        for threads in (1, 2):
            res = time_models(timed, t_frames, threads, max(1, args.rounds))
            for k, v in res.items():
                speed[(k, threads)] = min(v)
                print(f"{k}, {threads} thread{'s' if threads > 1 else ''}: "
                      f"{min(v):.2f} ms/frame (per-round medians "
                      f"{', '.join(f'{x:.2f}' for x in v)}; {len(t_frames)} frames)")

    print(f"total {time.perf_counter() - t_start:.0f} s")
    for name in ("fp32", "int8_static", "int8_dynamic"):
        s = quality[name]["track"]
        print(f"precision_{name}: {s['precision']:.4f}")
        print(f"recall_{name}: {s['recall']:.4f}")
        print(f"f1_{name}: {s['f1']:.4f}")
        print(f"f1_all_{name}: {quality[name]['all']['f1']:.4f}")
    for name in models:
        if name != "fp32":
            print(f"agreement_{name}: {quality[name]['agreement']:.4f}")
    for name in models:
        if name.startswith("int8_static_"):
            print(f"f1_{name}: {quality[name]['track']['f1']:.4f}")
    for name in timed:
        print(f"ms_per_frame_{name}_1thread: {speed[(name, 1)]:.2f}")
        print(f"ms_per_frame_{name}_2threads: {speed[(name, 2)]:.2f}")
    for name in ("int8_static", "int8_dynamic"):
        print(f"speedup_{name}_2threads: {speed[('fp32', 2)] / speed[(name, 2)]:.3f}")
    for name in ("int8_static", "int8_dynamic"):
        print(f"quantise_s_{name}: {quant_s[name]:.1f}")
        print(f"model_bytes_{name}: {sizes[name]}")
    print(f"eval_frames: {len(frames)}")
    print(f"calibration_frames: {len(calib)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
