"""Tag tracks in the crowds of ``../shared/data/validation_crowds`` against a running median.

For every scene, the crowd's readings (``SCENE/eval/uwb.csv``) are tracked with the true
anchor pose, tag height and clock offset (``oracle_calibration.json``) and the noise and
NLoS detector that ``optincam calibrate SCENE/calib`` learns from the walk (the deployment
path; the walk's calibration is written once to ``--cal-dir`` and reused). Four tracks,
scored on the ground plane against ``SCENE/eval/tag_truth.csv`` at its times (each track
interpolated there, inside its span; :func:`optincam.evaluation.metrics.evaluate_tag_tracks`):

* ``raw``: every full reading inverted on its own (:func:`optincam.uwb.raw_inversion`);
* ``median``: per tag, the median of the raw inversions of the last ``--window`` seconds
  (default 1 s; causal), at each full reading: the naive baseline a filter must beat;
* ``filtered``: the run's UKF (``RunConfig().uwb``), causal;
* ``smoothed``: its smoothed states (what the offline matcher uses).

Prints per scene and the pooled RMSE (all scenes' errors together), the ratios filtered /
median and smoothed / median (issue 24's goals: <= 0.8 and <= 0.6), and the NLoS
detector's accuracy on the crowd's readings against their ``nlos`` column (read here only,
never in ``run`` or ``calibrate``).

    .venv/bin/python benchmarks/uwb_crowds.py [--scenes v01_p8t1,...] [--cal-dir DIR]
        [--window 1.0] [--workers 2] [--set gate_probability=0.99 ...]
        [--true-labels] [--velocity-var 0.25] [--fit-process-noise --cal-dir DIR2]

``--set``, ``--true-labels`` and ``--velocity-var`` change the filtered and smoothed
tracks only (oracles and settings to compare; ``--set robust_probability=null`` is the
Gaussian update).
"""

from __future__ import annotations

import argparse
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.calibration.calibrate import calibrate_recording
from optincam.config import RunConfig
from optincam.evaluation.metrics import evaluate_tag_tracks
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.io.tables import TagTracks
from optincam.matching.costs import tag_states
from optincam.uwb import raw_inversion, track_tags

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "validation_crowds"


def running_median(raw: TagTracks, window_s: float) -> TagTracks:
    """Per tag, the median of the finite raw positions in ``(t - window_s, t]``."""
    xyz = np.full_like(raw.xyz_world_m, np.nan)
    for tag in raw.tag_ids:
        idx = np.flatnonzero(raw.tag_id == tag)
        idx = idx[np.argsort(raw.t_s[idx], kind="stable")]
        t, p = raw.t_s[idx], raw.xyz_world_m[idx]
        ok = np.isfinite(p).all(1)
        lo = np.searchsorted(t, t - window_s, side="right")
        for j in range(len(idx)):
            if ok[j]:
                win = p[lo[j]:j + 1][ok[lo[j]:j + 1]]
                xyz[idx[j]] = np.median(win, axis=0)
    keep = np.isfinite(xyz).all(1)
    return replace(raw, xyz_world_m=xyz).select(np.flatnonzero(keep))


def truth(scene: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tt = np.genfromtxt(scene / "eval" / "tag_truth.csv", delimiter=",", names=True,
                       dtype=None, encoding=None)
    return (np.asarray(tt["t_s"], float), np.asarray(tt["tag_id"]).astype(str),
            np.column_stack([tt["x_m"], tt["y_m"], tt["z_m"]]).astype(float))


class TrueLabels:
    """An oracle NLoS detector: the readings' own ``nlos`` column (``--true-labels``)."""

    feature_names = ["_nlos_true"]
    threshold = 0.5

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        return np.nan_to_num(np.asarray(features[:, 0], float))


def scene_tracks(args: tuple[str, Path, float, dict, dict]) -> dict:
    name, cal_dir, window, overrides, oracle_opts = args
    scene = DATA / name
    cal_path = cal_dir / name / "calibration.json"
    if not cal_path.exists():
        from optincam.calibration.calibrate import CalibrationConfig

        calibrate_recording(scene / "calib", cal_path, config=CalibrationConfig(
            fit_process_noise=bool(oracle_opts.get("fit_process_noise"))))
    walk = Calibration.from_json(cal_path)
    oracle = Calibration.from_json(scene / "oracle_calibration.json")
    cal = oracle.with_(ukf=walk.ukf, nlos_model=walk.nlos_model)
    rec = load_recording(scene / "eval")
    det = None
    if walk.nlos_model is not None:
        from optincam.uwb.nlos import load_detector

        det = load_detector(walk.nlos_model)
    tt, tid, txyz = truth(scene)
    raw = raw_inversion(rec.uwb, cal)
    uwb, filt_det = rec.uwb, det
    if oracle_opts.get("true_labels"):
        uwb = replace(uwb, features={**uwb.features, "_nlos_true": uwb.nlos_true})
        filt_det = TrueLabels()
    if oracle_opts.get("velocity_var") is not None:
        cal = cal.with_(ukf=replace(cal.ukf, velocity_var=oracle_opts["velocity_var"]))
    filt = track_tags(uwb, cal, replace(RunConfig().uwb, **overrides), filt_det)
    xy_s, _ = tag_states(filt, True)
    smooth = replace(filt, xyz_world_m=np.column_stack([xy_s, filt.xyz_world_m[:, 2]]))
    out: dict = {"scene": name}
    finite = raw.select(np.flatnonzero(np.isfinite(raw.xyz_world_m).all(1)))
    for label, tr in (("raw", finite), ("median", running_median(raw, window)),
                      ("filtered", filt), ("smoothed", smooth)):
        ev = evaluate_tag_tracks(tr, tt, tid, txyz)
        out[label] = ev["rmse_m"]
        out[f"_sq_{label}"] = float(np.nansum([v["rmse_m"] ** 2 * v["n"] for v in
                                               ev["per_tag"].values() if v.get("n")]))
        out[f"_n_{label}"] = int(sum(v.get("n", 0) for v in ev["per_tag"].values()))
    if det is not None:
        X, _ = rec.uwb.feature_matrix(list(getattr(det, "feature_names", [])) or None)
        ok = ~rec.uwb.failed & np.isfinite(rec.uwb.nlos_true)
        pred = np.asarray(det.predict_proba(X[ok]), float) >= getattr(det, "threshold", 0.5)
        out["nlos_accuracy"] = float(np.mean(pred == (rec.uwb.nlos_true[ok] == 1)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default=None)
    ap.add_argument("--cal-dir", type=Path, default=Path("/tmp/optincam_uwb_crowds"))
    ap.add_argument("--window", type=float, default=1.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a UwbTrackerConfig setting to change (JSON value), repeatable")
    ap.add_argument("--true-labels", action="store_true",
                    help="oracle: the filter switches R by the readings' nlos column")
    ap.add_argument("--velocity-var", type=float, default=None,
                    help="replace the calibration's process noise (ukf.velocity_var)")
    ap.add_argument("--fit-process-noise", action="store_true",
                    help="calibrate with CalibrationConfig.fit_process_noise (the process "
                         "noise fitted on the walk; use its own --cal-dir)")
    args = ap.parse_args()
    import json

    overrides = {k: json.loads(v) for k, v in (a.split("=", 1) for a in args.set)}
    names = (args.scenes.split(",") if args.scenes else
             sorted(p.name for p in DATA.iterdir() if (p / "eval").is_dir()))
    with ProcessPoolExecutor(args.workers) as ex:
        oracle_opts = {"true_labels": args.true_labels, "velocity_var": args.velocity_var,
                       "fit_process_noise": args.fit_process_noise}
        rows = list(ex.map(scene_tracks, [(n, args.cal_dir, args.window, overrides,
                                           oracle_opts) for n in names]))
    labels = ("raw", "median", "filtered", "smoothed")
    print("scene        " + " ".join(f"{k:>9}" for k in labels)
          + "  filt/med  smooth/med  nlos_acc")
    for r in rows:
        print(f"{r['scene']:12} " + " ".join(f"{r[k]:9.3f}" for k in labels)
              + f"  {r['filtered'] / r['median']:8.2f}  {r['smoothed'] / r['median']:10.2f}"
              + f"  {r.get('nlos_accuracy', float('nan')):8.3f}")
    pooled = {k: float(np.sqrt(sum(r[f"_sq_{k}"] for r in rows)
                               / sum(r[f"_n_{k}"] for r in rows))) for k in labels}
    for k in labels:
        print(f"crowd_tag_rmse_{k}_m: {pooled[k]:.3f}")
    ratios_f = [r["filtered"] / r["median"] for r in rows]
    ratios_s = [r["smoothed"] / r["median"] for r in rows]
    print(f"filtered_over_median_pooled: {pooled['filtered'] / pooled['median']:.3f}")
    print(f"filtered_over_median_worst: {max(ratios_f):.3f}")
    print(f"smoothed_over_median_pooled: {pooled['smoothed'] / pooled['median']:.3f}")
    print(f"smoothed_over_median_worst: {max(ratios_s):.3f}")
    acc = [r["nlos_accuracy"] for r in rows if "nlos_accuracy" in r]
    if acc:
        print(f"nlos_detector_accuracy_mean: {np.mean(acc):.3f}")
        print(f"nlos_detector_accuracy_worst: {min(acc):.3f}")


if __name__ == "__main__":
    main()
