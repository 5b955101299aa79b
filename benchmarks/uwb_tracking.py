"""Ground-plane accuracy of UWB tag tracks in simulated crowds: raw, single-R, switching.

For crowds of 8, 16 and 23 people and several seeds, a scene (``n_tags`` carriers, 60 s)
is simulated with :mod:`optincam.sim` and its tags are tracked three ways:

* ``raw``: every reading inverted on its own (:func:`optincam.uwb.raw_inversion`);
* ``single_r``: the UKF with one R for all readings;
* ``switching``: the UKF switching between R_LoS and R_NLoS per reading by an NLoS
  detector (paper Eq. 7, ``nlos_mode="hard"``); ``switching_soft`` weights them by the
  detector's probability instead.

Everything the filters use is learnt from a *separate* simulated recording of the same
crowd size (``n_tags=5``, another seed), never from the evaluated scene:

1. The detector: :class:`optincam.uwb.nlos.LightGbmNlosDetector` on the features
   ``snr_db, rssi_dbm, fp_power_dbm, cir_peak`` and the ``nlos`` labels.
2. Noise fits from the readings' residuals against the true tag positions (mean squares
   of range, wrapped azimuth and elevation errors): single R = over all readings;
   R_LoS / R_NLoS = over the readings the detector calls LoS / NLoS, using out-of-fold
   detector decisions (5 time blocks) so that the detector's own mistakes are in the fit.
3. Tuning, in the spirit of the paper's black-box fit of R on the calibration data (Eq. 8):
   a scale factor on each fitted R (powers of two) chosen by the tracking RMSE on the
   training recording (out-of-fold decisions again). Single R gets one factor, switching
   one per R. The untuned fits are reported too (``*_untuned``).

The RMSE is over the x, y errors at the readings with a full (range and angles)
observation, so all methods are scored on the same rows; it is pooled over seeds.
The calibration used is the scene's true one (anchor pose, tag height) with the fitted R.

Usage::

    python benchmarks/uwb_tracking.py [--seeds 3] [--tags 2] [--seconds 60]

If :mod:`optincam.sim` cannot be imported the script waits for it (``--wait-s``, default
0: fail at once). Prints ``name: value`` lines at the end, among them
``rmse_raw_23_people_m``, ``rmse_single_r_23_people_m`` and
``rmse_switching_23_people_m``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import itertools
import time
from typing import Any

import numpy as np

from optincam.geometry import angle_residual
from optincam.io.calibration import Calibration, UkfNoise
from optincam.io.tables import TagTracks, UwbReadings
from optincam.uwb import UwbTrackerConfig, raw_inversion, track_tags

CROWDS = (8, 16, 23)
FEATURES = ["snr_db", "rssi_dbm", "fp_power_dbm", "cir_peak"]
OOF_COLUMN = "_oof_nlos_proba"
SCALES_1D = 2.0 ** np.arange(-1, 7)
SCALES_2D = 2.0 ** np.arange(0, 7)


class PrecomputedProba:
    """A detector that returns out-of-fold probabilities stored in a feature column."""

    feature_names = [OOF_COLUMN]
    threshold = 0.5

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(features[:, 0], dtype=float)


def import_sim(wait_s: float) -> Any:
    """``optincam.sim``, waiting up to ``wait_s`` seconds for it to become importable."""
    t_end = time.monotonic() + wait_s
    while True:
        try:
            return importlib.import_module("optincam.sim")
        except ImportError:
            if time.monotonic() >= t_end:
                raise
            time.sleep(30.0)


def polar_residuals(readings: UwbReadings, xyz_true: np.ndarray, cal: Calibration
                    ) -> np.ndarray:
    """(N, 3) measured minus true (range, azimuth (wrapped), elevation); NaN where missing."""
    pol = cal.anchor.world_to_polar(xyz_true)
    return np.column_stack([readings.range_m - pol[:, 0],
                            angle_residual(readings.azimuth_rad, pol[:, 1]),
                            readings.elevation_rad - pol[:, 2]])


def mean_square(d: np.ndarray) -> np.ndarray:
    """(3,) mean squares of the rows of (N, 3) residuals."""
    return np.mean(d * d, axis=0)


def squared_errors(tracks: TagTracks, readings: UwbReadings, xyz_true: np.ndarray
                   ) -> np.ndarray:
    """Squared ground-plane errors at the readings with full observations."""
    ri = tracks.extra["reading_index"]
    full = ~readings.failed[ri] & ~readings.range_only[ri]
    e = tracks.xyz_world_m[full, :2] - xyz_true[ri[full], :2]
    return np.sum(e * e, axis=1)


def rmse(tracks: TagTracks, readings: UwbReadings, xyz_true: np.ndarray) -> float:
    e2 = squared_errors(tracks, readings, xyz_true)
    return float(np.sqrt(np.nanmean(e2)))


def with_noise(cal: Calibration, R_los: np.ndarray, R_nlos: np.ndarray) -> Calibration:
    return cal.with_(ukf=UkfNoise(R_los=tuple(float(v) for v in R_los),
                                  R_nlos=tuple(float(v) for v in R_nlos),
                                  velocity_var=cal.ukf.velocity_var,
                                  height_var=cal.ukf.height_var))


def train(sim: Any, n_people: int, seconds: float, seed: int) -> dict[str, Any]:
    """Detector, noise fits and tuned scales from a separate training recording."""
    from optincam.uwb.nlos import LightGbmNlosDetector

    scene = sim.simulate(sim.SceneConfig(n_people=n_people, n_tags=5, duration_s=seconds),
                         np.random.default_rng(seed))
    rd, truth, cal = scene.uwb, scene.tag_truth.xyz_world_m, scene.calibration
    X = np.column_stack([rd.features[k] for k in FEATURES])
    y = rd.nlos_true.astype(int)
    det = LightGbmNlosDetector().fit(X, y, FEATURES, rng=np.random.default_rng(seed))
    # out-of-fold probabilities over 5 time blocks
    t = rd.t_s
    fold = np.clip(((t - t.min()) / (np.ptp(t) + 1e-9) * 5).astype(int), 0, 4)
    p_oof = np.zeros(len(rd))
    for k in range(5):
        m = fold == k
        p_oof[m] = LightGbmNlosDetector().fit(
            X[~m], y[~m], FEATURES, rng=np.random.default_rng(seed + k)).predict_proba(X[m])
    g = p_oof >= det.threshold
    d = polar_residuals(rd, truth, cal)
    full = np.isfinite(d).all(axis=1)
    R_all, R_los, R_nlos = mean_square(d[full]), mean_square(d[full & ~g]), \
        mean_square(d[full & g])
    rd_oof = dataclasses.replace(rd, features={**rd.features, OOF_COLUMN: p_oof})
    shim = PrecomputedProba()

    def score_single(s: float) -> float:
        return rmse(track_tags(rd_oof, with_noise(cal, s * R_all, s * R_all)), rd, truth)

    def score_switch(a: float, b: float, mode: str) -> float:
        tr = track_tags(rd_oof, with_noise(cal, a * R_los, b * R_nlos),
                        UwbTrackerConfig(nlos_mode=mode), shim)
        return rmse(tr, rd, truth)

    s1 = min(SCALES_1D, key=score_single)
    pairs = list(itertools.product(SCALES_2D, SCALES_2D))
    hard = min(pairs, key=lambda ab: score_switch(*ab, "hard"))
    soft = min(pairs, key=lambda ab: score_switch(*ab, "soft"))
    return {"detector": det, "R_all": R_all, "R_los": R_los, "R_nlos": R_nlos,
            "scale_single": s1, "scale_hard": hard, "scale_soft": soft,
            "oof_accuracy": float(np.mean(g == (y == 1)))}


def evaluate(sim: Any, n_people: int, n_tags: int, seconds: float, seed: int,
             fit: dict[str, Any]) -> dict[str, np.ndarray]:
    """Squared errors per method on one evaluation scene."""
    scene = sim.simulate(sim.SceneConfig(n_people=n_people, n_tags=n_tags,
                                         duration_s=seconds), np.random.default_rng(seed))
    rd, truth, cal = scene.uwb, scene.tag_truth.xyz_world_m, scene.calibration
    det = fit["detector"]
    R_all, R_los, R_nlos = fit["R_all"], fit["R_los"], fit["R_nlos"]
    s1, (hl, hn), (sl, sn) = fit["scale_single"], fit["scale_hard"], fit["scale_soft"]
    hard, soft = UwbTrackerConfig(nlos_mode="hard"), UwbTrackerConfig(nlos_mode="soft")
    runs = {
        "raw": raw_inversion(rd, cal),
        "single_r": track_tags(rd, with_noise(cal, s1 * R_all, s1 * R_all)),
        "switching": track_tags(rd, with_noise(cal, hl * R_los, hn * R_nlos), hard, det),
        "switching_soft": track_tags(rd, with_noise(cal, sl * R_los, sn * R_nlos), soft, det),
        "single_r_untuned": track_tags(rd, with_noise(cal, R_all, R_all)),
        "switching_untuned": track_tags(rd, with_noise(cal, R_los, R_nlos), hard, det),
    }
    out = {k: squared_errors(v, rd, truth) for k, v in runs.items()}
    X = np.column_stack([rd.features[k] for k in FEATURES])
    out["_detector_correct"] = (det.predict(X) == (rd.nlos_true == 1)).astype(float)
    out["_nlos"] = rd.nlos_true.astype(float)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--tags", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--wait-s", type=float, default=0.0,
                    help="wait this long for optincam.sim to become importable")
    args = ap.parse_args()
    sim = import_sim(args.wait_s)
    results: dict[str, float] = {}
    t_start = time.perf_counter()
    for n_people in CROWDS:
        pooled: dict[str, list[np.ndarray]] = {}
        for s in range(args.seeds):
            fit = train(sim, n_people, args.seconds, seed=10_000 + 100 * n_people + s)
            res = evaluate(sim, n_people, args.tags, args.seconds, seed=100 * n_people + s,
                           fit=fit)
            for k, v in res.items():
                pooled.setdefault(k, []).append(v)
            line = ", ".join(f"{k} {np.sqrt(np.nanmean(v)):.3f}" for k, v in res.items()
                             if not k.startswith("_"))
            print(f"{n_people:2d} people seed {s}: {line} (scales single {fit['scale_single']:g}"
                  f", hard {tuple(float(x) for x in fit['scale_hard'])}, "
                  f"soft {tuple(float(x) for x in fit['scale_soft'])}; "
                  f"OOF detector accuracy {fit['oof_accuracy']:.3f})", flush=True)
        for k, v in pooled.items():
            cat = np.concatenate(v)
            if k == "_detector_correct":
                results[f"nlos_detector_accuracy_{n_people}_people"] = float(np.mean(cat))
            elif k == "_nlos":
                results[f"nlos_fraction_{n_people}_people"] = float(np.nanmean(cat))
            else:
                results[f"rmse_{k}_{n_people}_people_m"] = float(np.sqrt(np.nanmean(cat)))
    results["seeds"] = float(args.seeds)
    results["seconds_total"] = time.perf_counter() - t_start
    print()
    for k, v in results.items():
        print(f"{k}: {v:.4g}")


if __name__ == "__main__":
    main()
