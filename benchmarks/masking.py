"""Box vs silhouette masking, in pixels and in time (issue 25).

Per seed this simulates a crowd with video and person-id images (``optincam.sim``; the
number of people drawn from ``--people`` (default 12-23), two tags, ``--seconds`` long,
the simulator's other settings randomised by the seed), runs the offline pipeline with the
true calibration and box masking (so the matcher's choices are the same for every masking
variant), then re-renders ``masked.mp4`` from the run's identities and background with each
masker and evaluates it (``optincam.evaluation.pixels.pixel_leaks``):

* ``box``: the paper's dilated box (``BoxMasker``);
* ``silhouette`` (the default ``SilhouetteMasker``: masked people behind a revealed one
  keep their whole silhouette, ``behind="hide"``), ``silhouette_contest``
  (``behind="contest"``) and ``silhouette_keep`` (``behind="keep"``: occluders in front
  only).

Printed per scene and variant: the bystanders' informative pixels shown (``leak``), the
carriers' informative pixels shown in the frames they are revealed (``carrier``), the
bystanders with a frame above 5 % shown by masking (not by a misidentification), the
segmenter's milliseconds per revealed person (one LiteRT thread) and the masking stage's
frames per second. Then ``name: value`` lines: the whole offline run's frames per second
with box and with silhouette masking on the first scene (``run_fps_*``), and per variant
the mean and worst scene.

Usage::

    .venv/bin/python benchmarks/masking.py [--seeds 3] [--seconds 20] [--people 12,23]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.pixels import pixel_leaks
from optincam.io.recording import load_recording
from optincam.io.tables import Identities
from optincam.masking import BoxMasker, render_masked
from optincam.masking.silhouette import SilhouetteMasker, default_segmenter
from optincam.pipeline import run_recording
from optincam.sim import SceneConfig, make_layout, simulate

VARIANTS = ("box", "silhouette", "silhouette_contest", "silhouette_keep")


class OracleSegmenter:
    """The true silhouettes (``--oracle``): for each box, the pixels of the ``gt.csv``
    person whose box overlaps it most (IoU), from the recording's ``person_ids/``. Set
    ``frame`` before each frame is composited."""

    def __init__(self, rec: Path) -> None:
        from optincam.evaluation.pixels import read_person_ids
        from optincam.io.tables import GroundTruth

        self.ids = read_person_ids(rec / "person_ids")
        self.value = dict(zip(self.ids.person_id.tolist(), self.ids.value.tolist(),
                              strict=True))
        self.gt = GroundTruth.from_csv(rec / "gt.csv")
        self.frame = 0

    def segment(self, frame_bgr, boxes):  # noqa: ANN001, ANN201
        from optincam.geometry.boxes import box_iou
        from optincam.masking.silhouette import BoxMask

        img = self.ids.image(self.frame)
        sel = self.gt.frame == self.frame
        gtb, pid = self.gt.xyxy[sel], self.gt.person_id[sel]
        H, W = img.shape
        out = []
        for b in np.asarray(boxes, float).reshape(-1, 4):
            x0, y0 = int(max(np.floor(b[0]), 0)), int(max(np.floor(b[1]), 0))
            x1, y1 = int(min(np.ceil(b[2]), W)), int(min(np.ceil(b[3]), H))
            if len(gtb) == 0 or x1 <= x0 or y1 <= y0:
                out.append(BoxMask((x0, y0, x0, y0), np.zeros((0, 0), bool)))
                continue
            k = int(np.argmax(box_iou(b[None], gtb)[0]))
            out.append(BoxMask((x0, y0, x1, y1),
                               img[y0:y1, x0:x1] == self.value[str(pid[k])]))
        return out


def _framed(images, oracle):  # noqa: ANN001, ANN202
    for i, img in enumerate(images):
        oracle.frame = i
        yield img


def masker(name: str, oracle: OracleSegmenter | None = None,  # noqa: ANN201
           model: str | None = None):
    m = RunConfig().masking
    box = BoxMasker(dilate_frac=m.dilate_frac, dilate_px=m.dilate_px)
    if name == "box":
        return box
    if name == "silhouette_oracle":
        return SilhouetteMasker(oracle, box=box)
    behind = {"silhouette": "hide", "silhouette_contest": "contest",
              "silhouette_keep": "keep"}[name]
    return SilhouetteMasker(default_segmenter(model), box=box, behind=behind)


def scene(seed: int, people: tuple[int, int], seconds: float, root: Path) -> Path:
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(people[0], people[1] + 1))
    cfg = SceneConfig(n_people=n, n_tags=2, duration_s=seconds)
    sc = simulate(cfg, rng, layout=make_layout(cfg, rng))
    return sc.write(root / f"s{seed}_p{n}", video=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--people", default="12,23", help="range of crowd sizes (inclusive)")
    ap.add_argument("--keep", help="keep the scenes and runs in this folder")
    ap.add_argument("--model", help="the segmenter's .tflite (default pose_landmark_lite)")
    ap.add_argument("--variants", default=",".join(VARIANTS),
                    help=f"masking variants to run (default {','.join(VARIANTS)})")
    ap.add_argument("--oracle", action="store_true",
                    help="also the default silhouette masker with the true silhouettes "
                         "(silhouette_oracle: the ceiling of a perfect segmenter)")
    args = ap.parse_args()
    lo, hi = (int(v) for v in args.people.split(","))
    variants = tuple(args.variants.split(",")) + (("silhouette_oracle",) if args.oracle
                                                  else ())
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="optincam_mask_"))
    root.mkdir(parents=True, exist_ok=True)
    rows = []
    run_fps: dict = {}
    config = RunConfig()
    config = replace(config, masking=replace(config.masking, mode="box"))
    try:
        print(f"{'scene':<12} {'variant':<20} {'leak':>8} {'carrier':>8} "
              f"{'leaked_by_masking':>18} {'ms/person':>10} {'fps':>7}")
        for seed in range(args.seeds):
            rec = scene(seed, (lo, hi), args.seconds, root)
            run = run_recording(rec, rec / "calibration_true.json", root / f"{rec.name}_run",
                                config=config)
            if seed == 0:  # the whole run's speed with each masking, on the first scene
                sil = run_recording(rec, rec / "calibration_true.json",
                                    root / f"{rec.name}_run_silhouette",
                                    config=replace(config, masking=replace(
                                        config.masking, mode="silhouette")))
                run_fps = {"box": run.summary["fps_total"],
                           "silhouette": sil.summary["fps_total"]}
            recording = load_recording(rec)
            ids = Identities.from_csv(run.out_dir / "identities.csv")
            for v in variants:
                out = root / f"{rec.name}_{v}"
                out.mkdir(exist_ok=True)
                shutil.copy(run.out_dir / "identities.csv", out / "identities.csv")
                shutil.copy(run.out_dir / "background.png", out / "background.png")
                t0 = time.perf_counter()
                oracle = OracleSegmenter(rec) if v == "silhouette_oracle" else None
                m = masker(v, oracle, args.model)
                if oracle is None:
                    info = render_masked(recording.video_path, recording.frames, ids,
                                         out / "masked.mp4",
                                         background=out / "background.png", masker=m)
                else:
                    import cv2

                    from optincam.masking.masker import RevealPlan, decoded_frames, write_masked

                    info = write_masked(
                        _framed(decoded_frames(recording.video_path, len(recording.frames)),
                                oracle), recording.frames, out / "masked.mp4",
                        RevealPlan(ids), m, cv2.imread(str(out / "background.png")))
                wall = time.perf_counter() - t0
                px = pixel_leaks(out, rec)
                n_rev = max(info["revealed_boxes"], 1)
                ms = 1000 * info.get("segment_s", 0.0) / n_rev
                r = {"scene": rec.name, "variant": v, "leak": px["leak_pixel_share"],
                     "carrier": px["carrier_pixel_share"],
                     "by_masking": len(px["people_leaked_by_masking"]), "ms": ms,
                     "fps": info["frames_written"] / wall}
                rows.append(r)
                print(f"{rec.name:<12} {v:<20} {r['leak']:>8.4f} {r['carrier']:>8.3f} "
                      f"{r['by_masking']:>18d} {ms:>10.1f} {r['fps']:>7.1f}", flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    for k, v in run_fps.items():
        print(f"run_fps_{k}: {v}")
    for v in variants:
        sel = [r for r in rows if r["variant"] == v]
        leak = np.array([r["leak"] for r in sel])
        car = np.array([r["carrier"] for r in sel])
        print(f"{v}_leak_mean: {leak.mean():.4f}")
        print(f"{v}_leak_worst: {leak.max():.4f}")
        car = car[np.isfinite(car)]  # scenes where the run revealed nobody have none
        print(f"{v}_carrier_mean: {car.mean() if len(car) else np.nan:.3f}")
        print(f"{v}_carrier_worst: {car.min() if len(car) else np.nan:.3f}")
        print(f"{v}_people_leaked_by_masking: {sum(r['by_masking'] for r in sel)}")
        shown = [r for r in sel if np.isfinite(r["carrier"])]  # scenes with a reveal
        print(f"{v}_ms_per_revealed_person: {np.mean([r['ms'] for r in shown]):.1f}")
        print(f"{v}_masking_fps: {np.mean([r['fps'] for r in shown]):.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
