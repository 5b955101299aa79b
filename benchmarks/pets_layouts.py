"""Identification on real video over several tag layouts: PETS 2009 S2.L1.

``pets_end_to_end.py`` measures one layout (two tags on people chosen with seed 0): its
identification figures move by a percentage point when a single track of one carrier
changes. Here YOLOX-Nano runs once over the video (416x416, onnxruntime), its boxes are
saved as ``detections.csv`` in every recording, and ``run_recording`` (as ``optincam
run`` on saved detections, without the video output) runs online (delay 0) and offline on
``--layouts`` recordings per tag count (``make_pets_recording`` with seeds 0, 1, ...: other
carriers, other anchor noise), for 2 and 4 tags.

Figures per mode, over all layouts:

- ``recall``: the mean of the layouts' recalls;
- ``mis_pooled``: misidentified revealed boxes over all revealed boxes (as
  ``evaluate_identities``: a revealed box that is not its tag's carrier at IoU 0.5,
  heads matched where both have them);
- ``mis_other_person_pooled``: only the revealed boxes matched to *another* person. The
  rest of ``mis_pooled`` are revealed boxes that match no one at IoU 0.5: on this video
  mostly the carrier with a box that overlaps the annotated one less (YOLOX-Nano's boxes
  against PETS' hand-drawn ones);
- ``mis_no_one_on_carrier_pooled``: the revealed boxes matched to no one at IoU 0.5 that
  overlap their tag's carrier's annotated box at IoU 0.3 or more (the carrier shown,
  boxed loosely: ``evaluate_identities``' ``misidentified_no_person_on_carrier``);
- ``max_mis_other_person``: the largest per layout;
- ``leak``: the mean of the layouts' leak rates (non-consenting people's visible parts
  inside the revealed pixels).

Usage::

    .venv/bin/python benchmarks/pets_layouts.py [--layouts 4] [--config run_config.json]

Without the PETS data or the model the script says SKIPPED and exits 0. Ends with
``name: value`` lines.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.metrics import evaluate_identities
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.io.tables import GroundTruth
from optincam.pipeline import detect_video_frames, run_recording
from optincam.sim.pets import make_pets_recording
from optincam.vision.detectors import KNOWN_MODELS, default_models_dir, load_detector

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEFAULT_DATA = SHARED / "data" / "pets2009_s2l1"
TAG_COUNTS = (2, 4)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DEFAULT_DATA, help="PETS S2.L1 folder")
    p.add_argument("--layouts", type=int, default=4, help="layouts per tag count (default 4)")
    p.add_argument("--config", type=Path, default=None,
                   help="a run configuration file (as for optincam run --config)")
    p.add_argument("--c-th", type=float, default=None,
                   help="matching cost threshold written into every layout's calibration "
                        "(default: MatchingParams' 1.5, the paper's)")
    args = p.parse_args(argv)
    if not ((args.data / "View_001.avi").is_file() and (args.data / "gt.txt").is_file()):
        print(f"SKIPPED: PETS 2009 S2.L1 data not found at {args.data}")
        return 0
    model = default_models_dir() / KNOWN_MODELS["yolox_nano"]
    if not model.is_file():
        print(f"SKIPPED: detector model not found at {model}")
        return 0
    config = RunConfig.from_json(args.config) if args.config else RunConfig()
    t0 = time.perf_counter()
    rows: dict[str, list[dict]] = {"online": [], "offline": []}
    with tempfile.TemporaryDirectory(prefix="optincam_pets_layouts_") as tmp:
        work = Path(tmp)
        detections = None
        for n_tags in TAG_COUNTS:
            for seed in range(args.layouts):
                rec = make_pets_recording(args.data, work / f"rec_{n_tags}_{seed}", n_tags,
                                          np.random.default_rng(seed))
                if args.c_th is not None:
                    cp = rec / "calibration_true.json"
                    cal = Calibration.from_json(cp)
                    cal.with_(matching=replace(cal.matching, c_th=args.c_th)).to_json(cp)
                if detections is None:
                    r = load_recording(rec)
                    assert r.video_path is not None
                    detections = detect_video_frames(load_detector(model), r.video_path,
                                                     r.frames)
                detections.to_csv(rec / "detections.csv")
                gt = GroundTruth.from_csv(rec / "gt.csv")
                line = [f"{n_tags} tags, layout {seed}:"]
                for mode in ("online", "offline"):
                    res = run_recording(rec, rec / "calibration_true.json",
                                        work / f"out_{n_tags}_{seed}_{mode}",
                                        online=mode == "online", config=config,
                                        write_video=False)
                    ev = evaluate_identities(res.identities, gt, tracklets=res.tracklets)
                    c = ev["counts"]
                    rows[mode].append({"recall": ev["recall"], "leak": ev["leak_rate"],
                                       "revealed": c["revealed_boxes"],
                                       "other": c["misidentified_other_person"],
                                       "nobody": c["misidentified_no_person"],
                                       "on_carrier":
                                           c["misidentified_no_person_on_carrier"]})
                    line.append(f"{mode} recall {ev['recall']:.3f}, misidentified "
                                f"{c['misidentified_other_person']} other person + "
                                f"{c['misidentified_no_person']} no one "
                                f"({rows[mode][-1]['on_carrier']} on the carrier) of "
                                f"{c['revealed_boxes']} revealed;")
                print(" ".join(line), flush=True)
    for mode, rs in rows.items():
        rev = sum(r["revealed"] for r in rs)
        other = sum(r["other"] for r in rs)
        nobody = sum(r["nobody"] for r in rs)
        print(f"pets_layouts_recall_{mode}: {np.mean([r['recall'] for r in rs]):.4f}")
        print(f"pets_layouts_mis_pooled_{mode}: {(other + nobody) / max(rev, 1):.4f}")
        print(f"pets_layouts_mis_other_person_pooled_{mode}: {other / max(rev, 1):.4f}")
        on_carrier = sum(r["on_carrier"] for r in rs)
        print(f"pets_layouts_mis_no_one_on_carrier_pooled_{mode}: "
              f"{on_carrier / max(rev, 1):.4f}")
        print(f"pets_layouts_max_mis_other_person_{mode}: "
              f"{max(r['other'] / max(r['revealed'], 1) for r in rs):.4f}")
        print(f"pets_layouts_leak_{mode}: {np.mean([r['leak'] for r in rs]):.4f}")
    print(f"seconds: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
