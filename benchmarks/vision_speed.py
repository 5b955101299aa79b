"""Speed of the camera-tracking stage on CPU.

- Detector: YOLOX-Nano end to end (letterbox, onnxruntime with 2 threads, decode, NMS) per
  768x576 PETS frame at 416x416 and 640x640 input; ``--warmup`` frames first, then the
  median over ``--frames`` frames (the same frames for both sizes). Medians, because the
  machine may be shared: they resist other processes' bursts better than means.
- Tracker: :class:`PersonTracker.update` (OC-SORT plus our bookkeeping) per frame with 23
  simulated people: boxes of random size walking straight lines with box jitter, a 5 %
  chance per box of a missed detection, 300 frames at 10 fps after 20 warm-up frames
  (median per frame).

Usage::

    python benchmarks/vision_speed.py [--frames 60] [--warmup 5]

Without the PETS video or the model the detector lines say SKIPPED (exit 0).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from optincam.vision.tracking import PersonTracker, PersonTrackerConfig

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
VIDEO = SHARED / "data" / "pets2009_s2l1" / "View_001.avi"
MODEL = SHARED / "models" / "yolox_nano.onnx"


def read_frames(n: int) -> list[np.ndarray]:
    """The first ``n`` frames of the PETS video, every 7th frame."""
    import cv2

    cap = cv2.VideoCapture(str(VIDEO))
    out, i = [], 0
    while len(out) < n:
        ok, img = cap.read()
        if not ok:
            break
        if i % 7 == 0:
            out.append(img)
        i += 1
    cap.release()
    return out


def detector_ms(size: int, frames: list[np.ndarray], warmup: int) -> float:
    """Median ms per frame of ``YoloxDetector.detect`` at a square input size."""
    from optincam.vision.detectors import YoloxDetector

    det = YoloxDetector(MODEL, input_size=(size, size), num_threads=2)
    for img in frames[:warmup]:
        det.detect(img)
    times = []
    for img in frames:
        t0 = time.perf_counter()
        det.detect(img)
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def tracker_ms(people: int = 23, n_frames: int = 300, warmup: int = 20, seed: int = 0) -> float:
    """Median ms per ``PersonTracker.update`` with simulated walking people."""
    rng = np.random.default_rng(seed)
    fps = 10.0
    h = rng.uniform(60, 200, people)
    w = h * rng.uniform(0.3, 0.45, people)
    pos = np.column_stack([rng.uniform(0, 1280, people), rng.uniform(200, 700, people)])
    vel = rng.normal(0, 1, (people, 2))
    vel *= (rng.uniform(2, 8, people) / np.linalg.norm(vel, axis=1))[:, None]
    tracker = PersonTracker(PersonTrackerConfig(), frame_rate_hz=fps)
    times = []
    for f in range(warmup + n_frames):
        p = pos + f * vel
        p[:, 0] = np.mod(p[:, 0], 1280)
        p[:, 1] = 200 + np.mod(p[:, 1] - 200, 500)
        jitter = rng.normal(0, 1.5, (people, 4))
        boxes = np.column_stack([p[:, 0] - w / 2, p[:, 1] - h, p[:, 0] + w / 2, p[:, 1]]) + jitter
        seen = rng.random(people) > 0.05
        scores = rng.uniform(0.65, 0.95, people)
        t0 = time.perf_counter()
        tracker.update(f, f / fps, boxes[seen], scores[seen])
        if f >= warmup:
            times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=5)
    args = ap.parse_args(argv)
    if VIDEO.is_file() and MODEL.is_file():
        frames = read_frames(args.frames)
        d416 = detector_ms(416, frames, args.warmup)
        d640 = detector_ms(640, frames, args.warmup)
        print(f"detector on {len(frames)} PETS frames (768x576), YOLOX-Nano, 2 threads")
        print(f"detector_ms_416: {d416:.2f}")
        print(f"detector_ms_640: {d640:.2f}")
    else:
        print(f"detector_ms_416: SKIPPED (needs {VIDEO} and {MODEL})")
        print("detector_ms_640: SKIPPED")
    print(f"tracker_ms_23_people: {tracker_ms():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
