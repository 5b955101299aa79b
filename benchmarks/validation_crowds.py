"""Identification on ``../shared/data/validation_crowds``: scenes from a generator that is
not optincam's.

Every scene is run as a user would run it: ``optincam calibrate SCENE/calib`` (the
deployment path, ``self``) and, beside it, with the generator's
``oracle_calibration.json`` (``oracle``: true geometry, rough noise, no NLoS model), and
on request the paper's ablations (``hand``: the oracle pose with hand-measurement errors
and no clock offset, the walk's noise and detector; ``no_nlos``: no NLoS detector;
``no_tuning``: R not tuned; see ``ABLATIONS`` and ``HAND_SD``); then
``optincam run SCENE/eval`` from its ``detections.csv``, offline and online at delays 0, 1
and 2 s, each scored against ``SCENE/eval/gt.csv`` with
``evaluation.metrics.evaluate_identities``. ``mis`` is the wrong-person share: the
revealed boxes that are not their tag's carrier.

Prints one line per scene, calibration and mode, then per calibration and mode the mean
and the worst scene, and ends with ``name: value`` lines::

    .venv/bin/python benchmarks/validation_crowds.py [--scenes v01_p8t1,...]
        [--calibrations self,oracle] [--modes offline,online_0,online_1,online_2]
        [--config run_config.json] [--workers 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.calibration.calibrate import CalibrationConfig, calibrate_recording
from optincam.config import RunConfig
from optincam.evaluation.metrics import evaluate_identities
from optincam.io.errors import InputFileError
from optincam.io.tables import GroundTruth
from optincam.pipeline import run_recording

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "validation_crowds"
MODES = ("offline", "online_0", "online_1", "online_2")


def scene_names(data: Path) -> list[str]:
    """The scene folders of ``data`` (those with ``calib/`` and ``eval/``), sorted."""
    return sorted(p.name for p in data.iterdir() if (p / "eval").is_dir()
                  and (p / "calib").is_dir())


#: Calibrations beside ``self`` and ``oracle``: the paper's ablations (its Table of
#: calibration steps), each the self-calibration without one step.
ABLATIONS = {
    "no_nlos": lambda: CalibrationConfig(train_nlos=False),
    "no_tuning": lambda: CalibrationConfig(tune_noise=False),
    # not an ablation: the process noise fitted on the walk (CalibrationConfig)
    "fitted_q": lambda: CalibrationConfig(fit_process_noise=True),
}

#: A hand-measured anchor pose (``hand``: the self-calibration's noise and detector, the
#: pose measured instead of fitted): per axis a tape measure's error over a room
#: (0.1 m horizontally and vertically, one standard deviation) and an eyeballed
#: orientation (3 degrees of yaw, 2 of pitch and roll), drawn once per scene from a
#: generator seeded by the scene's name.
HAND_SD = {"position_m": 0.1, "yaw_deg": 3.0, "tilt_deg": 2.0}


def hand_measured(cal_path: Path, oracle_path: Path, name: str) -> None:
    """Replace the calibration's pose by the oracle's with hand-measurement errors."""
    import math
    import zlib

    from optincam.geometry.anchor import AnchorPose
    from optincam.io.calibration import Calibration

    rng = np.random.default_rng(zlib.crc32(name.encode()))
    cal, oracle = Calibration.from_json(cal_path), Calibration.from_json(oracle_path)
    R = oracle.anchor.rotation
    err = rng.normal(0, 1, 6) * np.r_[[HAND_SD["position_m"]] * 3, math.radians(
        HAND_SD["yaw_deg"]), [math.radians(HAND_SD["tilt_deg"])] * 2]
    Rz = AnchorPose.from_yaw_pitch_roll(np.zeros(3), err[3], err[4], err[5]).rotation
    pose = AnchorPose(oracle.anchor.position_m + err[:3], Rz @ R)
    # without the fit there is no clock estimate either: a hand-set system assumes none
    cal.with_(anchor=pose, clock_offset_s=0.0).to_json(cal_path)


def run_scene(args: tuple) -> list[dict]:
    """Calibrate one scene (where asked) and run every mode with every calibration."""
    data, name, calibrations, modes, config_path, tmp = args
    scene = Path(data) / name
    base = RunConfig.from_json(config_path) if config_path else RunConfig()
    gt = GroundTruth.from_csv(scene / "eval" / "gt.csv")
    out = []
    with tempfile.TemporaryDirectory(dir=tmp) as work:
        work = Path(work)
        for cal in calibrations:
            t0 = time.perf_counter()
            if cal == "oracle":
                cal_path = scene / "oracle_calibration.json"
            else:
                cal_path = work / f"calibration_{cal}.json"
                try:
                    calibrate_recording(scene / "calib", cal_path,
                                        config=ABLATIONS.get(cal, CalibrationConfig)())
                except InputFileError as e:  # a walk optincam cannot calibrate from
                    out += [{"scene": name, "calibration": cal, "mode": m,
                             "failed": str(e)} for m in modes]
                    continue
                if cal == "hand":
                    hand_measured(cal_path, scene / "oracle_calibration.json", name)
            cal_s = time.perf_counter() - t0
            for mode in modes:
                online = mode != "offline"
                delay = float(mode.split("_")[1]) if online else 0.0
                rc = replace(base, online=replace(base.online, delay_s=delay))
                t0 = time.perf_counter()
                res = run_recording(scene / "eval", cal_path, work / f"run_{cal}_{mode}",
                                    online=online, config=rc, write_video=False)
                run_s = time.perf_counter() - t0
                ev = evaluate_identities(res.identities, gt, tracklets=res.tracklets)
                c = ev["counts"]
                out.append({
                    "scene": name, "calibration": cal, "mode": mode,
                    "recall": ev["recall"], "mis": ev["misidentification_rate"],
                    "ceiling": ev["recall_ceiling"], "revealed": c["revealed_boxes"],
                    "wrong": c["misidentified_other_person"] + c["misidentified_no_person"],
                    "outcome": ev["carrier_frames_by_outcome"],
                    "calibrate_s": cal_s, "run_s": run_s,
                    "fps": res.summary["fps_all_stages"],
                    "matching_s": res.summary["timings_s"].get("matching"),
                })
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--scenes", default=None, help="comma-separated scene names (default all)")
    p.add_argument("--calibrations", default="self,oracle")
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--config", default=None, help="a RunConfig JSON file")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if not a.data.is_dir():
        print(f"no validation data at {a.data}", file=sys.stderr)
        return 2
    names = a.scenes.split(",") if a.scenes else scene_names(a.data)
    cals = a.calibrations.split(",")
    modes = a.modes.split(",")
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(str(a.data), n, cals, modes, a.config, tmp) for n in names]
        if a.workers > 1:
            from multiprocessing import get_context

            with get_context("spawn").Pool(a.workers) as pool:
                results = pool.map(run_scene, jobs, chunksize=1)
        else:
            results = [run_scene(j) for j in jobs]
    rows = [r for rs in results for r in rs]
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    print(f"{'scene':<11} {'calib':<7} {'mode':<9} {'recall':>7} {'ceiling':>7} "
          f"{'mis':>7} {'revealed':>8}")
    for r in rows:
        if "failed" in r:
            print(f"{r['scene']:<11} {r['calibration']:<7} {r['mode']:<9} calibration "
                  f"failed: {r['failed']}")
            continue
        print(f"{r['scene']:<11} {r['calibration']:<7} {r['mode']:<9} {r['recall']:7.3f} "
              f"{r['ceiling']:7.3f} {r['mis']:7.2%} {r['revealed']:8d}")
    print()
    lines = []
    for cal in cals:
        for mode in modes:
            sel = [r for r in rows if r["calibration"] == cal and r["mode"] == mode
                   and "failed" not in r]
            n_failed = sum(1 for r in rows if r["calibration"] == cal and r["mode"] == mode
                           and "failed" in r)
            if not sel:
                continue
            rec = np.array([r["recall"] for r in sel])
            mis = np.array([r["mis"] for r in sel])
            wrong = sum(r["wrong"] for r in sel)
            revealed = sum(r["revealed"] for r in sel)
            worst = sel[int(np.argmax(mis))]["scene"]
            k = f"{cal}_{mode}"
            lines += [f"mean_recall_{k}: {rec.mean():.4f}", f"min_recall_{k}: {rec.min():.4f}",
                      f"mean_mis_{k}: {mis.mean():.4f}", f"max_mis_{k}: {mis.max():.4f}",
                      f"worst_mis_scene_{k}: {worst}",
                      f"mis_pooled_{k}: {wrong / max(revealed, 1):.4f}",
                      f"mean_ceiling_{k}: {np.mean([r['ceiling'] for r in sel]):.4f}",
                      f"calibration_failed_{k}: {n_failed}"]
    fps = [r["fps"] for r in rows if r.get("fps")]
    lines.append(f"min_fps_all_stages: {min(fps):.1f}")
    lines.append(f"wall_s: {time.perf_counter() - t0:.1f}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
