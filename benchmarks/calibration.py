"""System calibration from a simulated walking demonstration: errors against the truth.

Part 1, per seed: simulate a layout and a calibration walk (``optincam.sim``), write it,
calibrate it (:func:`optincam.calibration.calibrate`, as ``calibrate_recording`` does), and
print

* ``anchor_pos_err_m``: |estimated - true anchor position| (3-D),
* ``anchor_xy_err_m``: the same in the ground plane,
* ``anchor_yaw_err_deg``: boresight yaw error,
* ``tag_height_err_m``: |estimated - true tag height| (the tag height is held at its prior
  by default: the walk cannot tell it from the anchor height, see the module docstring of
  ``optincam.calibration.pose``),
* ``head_width_rel_err``: estimated / true head width - 1,
* ``nlos_precision`` / ``nlos_recall``: RANSAC outliers against the simulator's ``nlos``
  column (``nlos_base_rate``: the NLoS fraction of the readings used),
* ``seconds``: wall time of the calibration.

Part 2 (``--recall``, needs ``optincam.pipeline`` and ``optincam.evaluation``): per seed a
12-person, 60 s scene in the same layout, run once with the true calibration and once with
the estimated one; prints the identification recall of both.

Part 3 (``--crowds``): every scene of ``../shared/data/validation_crowds`` (walks from
a generator that is not optincam's), calibrated from ``SCENE/calib`` as ``optincam
calibrate`` does, against the scene's ``oracle_calibration.json``: anchor position and
ground-plane errors, the anchor's yaw / pitch / roll errors and the angle of the whole
rotation error, tag height, head width (against the crowd's mean in the oracle and against
the walker's own in ``truth.json``), clock offset, inlier share, the camera cue the
readings chose, seconds; then the mean and the worst scene. A scene whose walk is refused
prints its error. Then each walk's Cramer-Rao bound (:func:`crowd_bound`: the pose's
standard deviations with a perfect camera and NLoS detector). ``--first S`` cuts every
walk to its first ``S`` seconds (the calibration-duration table).

Usage::

    python benchmarks/calibration.py [--seeds 0 1 2 3 4] [--walk 20] [--recall]
    python benchmarks/calibration.py --crowds [--workers 2] [--no-tune] [--first 10]
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from optincam.calibration import calibrate
from optincam.calibration.pose import yaw_pitch_roll
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.sim import SceneConfig, make_layout, simulate, simulate_calibration_walk


def errors(est: Calibration, true: Calibration) -> dict[str, float]:
    """Errors of an estimated calibration against the truth."""
    d = est.anchor.position_m - true.anchor.position_m
    ypr_e = yaw_pitch_roll(est.anchor.rotation)
    ypr_t = yaw_pitch_roll(true.anchor.rotation)
    dyaw = (ypr_e[0] - ypr_t[0] + math.pi) % (2 * math.pi) - math.pi
    return {
        "anchor_pos_err_m": float(np.linalg.norm(d)),
        "anchor_xy_err_m": float(np.linalg.norm(d[:2])),
        "anchor_yaw_err_deg": float(abs(math.degrees(dyaw))),
        "anchor_pitch_err_deg": float(abs(math.degrees(ypr_e[1] - ypr_t[1]))),
        "tag_height_err_m": float(abs(est.tag_height_m - true.tag_height_m)),
        "head_width_rel_err": float(est.head_width_m / true.head_width_m - 1.0),
    }


def run_seed(seed: int, walk_s: float, work: Path, recall: bool) -> dict[str, float]:
    """Simulate, calibrate and (optionally) run the pipeline for one seed."""
    rng = np.random.default_rng(seed)
    cfg = SceneConfig(n_people=12, n_tags=2, duration_s=60.0)
    layout = make_layout(cfg, rng)
    walk = simulate_calibration_walk(cfg, rng, walk_s, layout=layout)
    wdir = work / f"walk{seed}"
    walk.write(wdir, video=False)
    cal_path = work / f"cal{seed}" / "calibration.json"
    cal_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rec = load_recording(wdir)
    est, rep = calibrate(rec, rng=np.random.default_rng(seed),
                         nlos_model_path=cal_path.parent / "nlos_model.json")
    est.to_json(cal_path)
    row: dict[str, float] = {"seed": seed, **errors(est, walk.calibration),
                             "seconds": time.perf_counter() - t0}
    # RANSAC labels against the simulator's NLoS truth
    used = rep.labels >= 0
    nl = rec.uwb.nlos_true[used] == 1
    out = rep.labels[used] == 1
    row["nlos_base_rate"] = float(nl.mean())
    row["nlos_precision"] = float(nl[out].mean()) if out.any() else math.nan
    row["nlos_recall"] = float(out[nl].mean()) if nl.any() else math.nan
    if recall:
        from optincam.evaluation.metrics import evaluate_run
        from optincam.pipeline import run_recording

        scene = simulate(cfg, rng, layout=layout)
        sdir = work / f"scene{seed}"
        scene.write(sdir, video=False)
        true_path = scene.calibration.to_json(work / f"true{seed}" / "calibration.json")
        for name, path in (("true", true_path), ("est", cal_path)):
            out_dir = work / f"run_{name}{seed}"
            run_recording(sdir, path, out_dir)
            ev = evaluate_run(out_dir, sdir / "gt.csv")
            row[f"recall_{name}"] = float(ev["identification"]["recall"])
    return row


CROWDS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "validation_crowds"


def first_seconds(rec: object, seconds: float | None) -> object:
    """The recording cut to its first ``seconds`` (camera frames and UWB readings)."""
    from dataclasses import replace

    if seconds is None:
        return rec
    fr = rec.frames  # type: ignore[attr-defined]
    keep = fr.t_s < fr.t_s[0] + seconds
    frames = fr.select(np.flatnonzero(keep))
    last = frames.frame.max()
    det = rec.detections  # type: ignore[attr-defined]
    det = det.select(np.flatnonzero(det.frame <= last)) if det is not None else None
    uwb = rec.uwb.select(np.flatnonzero(rec.uwb.t_s < fr.t_s[0] + seconds))  # type: ignore[attr-defined]
    return replace(rec, frames=frames, detections=det, uwb=uwb)  # type: ignore[type-var]


def crowd_scene(args: tuple[str, bool, float | None]) -> dict[str, object]:
    """Calibrate one validation scene's walk (its first ``seconds``, or all); its errors
    against the oracle."""
    from optincam.calibration.calibrate import CalibrationConfig
    from optincam.io.errors import InputFileError

    name, tune, seconds = args
    scene = CROWDS / name
    oracle = Calibration.from_json(scene / "oracle_calibration.json")
    walker = json.loads((scene / "truth.json").read_text())["calib_person"]
    t0 = time.perf_counter()
    try:
        est, rep = calibrate(first_seconds(load_recording(scene / "calib"), seconds),
                             config=CalibrationConfig(tune_noise=tune),
                             rng=np.random.default_rng(0))
    except InputFileError as e:
        return {"scene": name, "error": str(e).split("calibration recording: ")[-1]}
    d = est.anchor.position_m - oracle.anchor.position_m
    r_rel = est.anchor.rotation.T @ oracle.anchor.rotation
    ypr = np.degrees(yaw_pitch_roll(est.anchor.rotation) - yaw_pitch_roll(oracle.anchor.rotation))
    ypr = (ypr + 180) % 360 - 180
    return {
        "scene": name, "anchor_pos_err_m": float(np.linalg.norm(d)),
        "anchor_xy_err_m": float(np.linalg.norm(d[:2])),
        "yaw_err_deg": float(abs(ypr[0])), "pitch_err_deg": float(abs(ypr[1])),
        "roll_err_deg": float(abs(ypr[2])),
        "rotation_err_deg": float(np.degrees(np.arccos(np.clip((np.trace(r_rel) - 1) / 2,
                                                               -1, 1)))),
        "tag_height_err_m": float(abs(est.tag_height_m - oracle.tag_height_m)),
        "head_width_err_m": float(abs(est.head_width_m - oracle.head_width_m)),
        "head_width_err_walker_m": float(abs(est.head_width_m - walker["head_w"])),
        "clock_offset_err_s": float(abs(est.clock_offset_s - oracle.clock_offset_s)),
        "inlier_share": rep.n_inliers / max(rep.n_matched, 1),
        "cue": "feet" if getattr(rep, "camera_cue", "heads").startswith("feet") else "heads",
        "seconds": time.perf_counter() - t0,
    }


def crowd_bound(name: str) -> dict[str, float]:
    """The Cramer-Rao bound of one walk's anchor pose (standard deviations).

    From the walk's LoS readings (its ``nlos`` column, the generator's truth, read only
    here) at the true tag positions (``calib/tag_truth.csv``) and true pose, with the
    walk's own LoS noise measured against them (the standard deviations of the readings'
    range, azimuth and elevation errors; printed, with the NLoS readings' beside them):
    the best any estimator can do with a perfect camera and a perfect NLoS detector. Tag
    height held (the gauge)."""
    from optincam.calibration.pose import rotation_zyx
    from optincam.geometry.anchor import local_to_polar

    scene = CROWDS / name
    oracle = Calibration.from_json(scene / "oracle_calibration.json")
    uwb = load_recording(scene / "calib").uwb
    tt = np.genfromtxt(scene / "calib" / "tag_truth.csv", delimiter=",", names=True,
                       dtype=None, encoding=None)
    full = ~uwb.failed & np.isfinite(uwb.azimuth_rad)
    los = full & (uwb.nlos_true != 1)
    p_all = np.column_stack([tt["x_m"], tt["y_m"], tt["z_m"]]).astype(float)
    err = np.stack([uwb.range_m, uwb.azimuth_rad, uwb.elevation_rad], -1) - local_to_polar(
        oracle.anchor.world_to_local(p_all))
    err[:, 1:] = (err[:, 1:] + np.pi) % (2 * np.pi) - np.pi
    sig = np.std(err[los], axis=0)
    sig_nlos = np.std(err[full & ~los], axis=0) if (full & ~los).any() else np.full(3, np.nan)
    p = p_all[los]
    x0 = np.r_[oracle.anchor.position_m, yaw_pitch_roll(oracle.anchor.rotation)]

    def pred(x: np.ndarray) -> np.ndarray:
        return local_to_polar((p - x[:3]) @ rotation_zyx(*x[3:6]))

    J = np.zeros((p.shape[0] * 3, 6))
    for k in range(6):
        e = np.zeros(6)
        e[k] = 1e-6
        d = pred(x0 + e) - pred(x0 - e)
        d[:, 1:] = (d[:, 1:] + np.pi) % (2 * np.pi) - np.pi
        J[:, k] = (d / sig).ravel() / 2e-6
    sd = np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
    return {"scene": name, "los_range_sd_m": float(sig[0]),
            "los_azimuth_sd_deg": math.degrees(sig[1]),
            "los_elevation_sd_deg": math.degrees(sig[2]),
            "nlos_range_sd_m": float(sig_nlos[0]),
            "nlos_azimuth_sd_deg": math.degrees(sig_nlos[1]),
            "nlos_elevation_sd_deg": math.degrees(sig_nlos[2]),
            "crb_xy_m": float(np.hypot(sd[0], sd[1])), "crb_z_m": float(sd[2]),
            "crb_yaw_deg": math.degrees(sd[3]), "crb_pitch_deg": math.degrees(sd[4]),
            "crb_roll_deg": math.degrees(sd[5])}


def crowds_main(workers: int, tune: bool, json_path: str | None,
                seconds: float | None = None) -> None:
    """Part 3: the validation crowds' walks (cut to their first ``seconds``)."""
    from concurrent.futures import ProcessPoolExecutor

    names = sorted(p.name for p in CROWDS.iterdir() if (p / "calib").is_dir())
    with ProcessPoolExecutor(workers) as ex:
        rows = list(ex.map(crowd_scene, [(n, tune, seconds) for n in names]))
    for r in rows:
        print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in r.items()), flush=True)
    ok = [r for r in rows if "error" not in r]
    keys = [k for k in ok[0] if k not in ("scene", "cue")] if ok else []
    print(f"refused: {len(rows) - len(ok)} of {len(rows)}")
    for k in keys:
        vals = [float(r[k]) for r in ok]  # type: ignore[arg-type]
        worst = min(vals) if k == "inlier_share" else max(vals)
        print(f"crowds_{k}_mean: {np.mean(vals):.3f}")
        print(f"crowds_{k}_worst: {worst:.3f}")
    bounds = [crowd_bound(n) for n in names]
    for b in bounds:
        print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                       for k, v in b.items()))
    for k in [k for k in bounds[0] if k != "scene"]:
        vals = [float(b[k]) for b in bounds]
        print(f"crowds_{k}_min: {min(vals):.3f}")
        print(f"crowds_{k}_max: {max(vals):.3f}")
    if json_path:
        Path(json_path).write_text(json.dumps(rows, indent=1))


def main() -> None:
    """Command line entry point."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crowds", action="store_true", help="part 3: validation_crowds walks")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-tune", action="store_true", help="skip the R tuning (faster)")
    ap.add_argument("--first", type=float, default=None,
                    help="--crowds: calibrate from the walks' first this many seconds")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--walk", type=float, default=20.0, help="walk length, seconds")
    ap.add_argument("--recall", action="store_true", help="also run the pipeline")
    ap.add_argument("--json", help="write the rows to this file")
    args = ap.parse_args()
    if args.crowds:
        crowds_main(args.workers, not args.no_tune, args.json, args.first)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            row = run_seed(seed, args.walk, Path(tmp), args.recall)
            rows.append(row)
            print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in row.items()), flush=True)
    keys = [k for k in rows[0] if k != "seed"]
    print("mean:   " + " ".join(f"{k}={np.nanmean([r[k] for r in rows]):.3f}" for k in keys))
    print("median: " + " ".join(f"{k}={np.nanmedian([r[k] for r in rows]):.3f}"
                                for k in keys))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
