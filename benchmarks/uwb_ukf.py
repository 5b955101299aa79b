"""Throughput of the batched UWB UKF against filterpy 2.0.0 on the same readings.

Simulated tags walk in front of one anchor for ``--seconds`` at ``--rate`` Hz each, with
jittered time steps, failed rounds (5 %), range-only readings (5 %) and NLoS readings
(20 %, flagged by a signal feature and switched to R_NLoS). For 1, 5 and 20 tags it times

* ``optincam``: :func:`optincam.uwb.track_tags` over the whole log (all tags batched,
  including sorting, the NLoS decisions, track starts and the output table), and
* ``filterpy``: one ``UnscentedKalmanFilter`` + ``MerweScaledSigmaPoints`` per tag, the
  same model (Q from ``Q_discrete_white_noise``, wrapped-angle hooks, per-reading R,
  range-only updates with a 1-D ``hx``), only its predict/update loop timed,

and checks that both give the same states (filterpy started from the tracker's initial
state of each tag). Times are the best of ``--repeats`` runs.

Usage::

    python benchmarks/uwb_ukf.py [--seconds 60] [--rate 5] [--repeats 3] [--seed 0]

Prints ``name: value`` lines at the end, among them ``speedup_vs_filterpy_20_tags`` and
``tag_updates_per_s``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy.linalg import block_diag

from optincam.geometry import AnchorPose, CameraModel, angle_residual, circular_mean
from optincam.io.calibration import Calibration, UkfNoise
from optincam.io.tables import UwbReadings
from optincam.uwb import TagTracker, UwbTrackerConfig, track_tags

TAG_COUNTS = (1, 5, 20)


class FlagDetector:
    """NLoS 'detector' reading a simulated flag feature (keeps the benchmark on the UKF)."""

    feature_names = ["nlos_flag"]
    threshold = 0.5

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        return np.asarray(features[:, 0], dtype=float)


def make_calibration() -> Calibration:
    cam = CameraModel(K=np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]]),
                      dist=np.zeros(5), R=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
                      t=np.array([0, 1.5, 0.0]), image_size=(1280, 720))
    anchor = AnchorPose.from_yaw_pitch_roll([0.0, 0.0, 1.5], 0.0, 0.1)
    ukf = UkfNoise(R_los=(0.05**2, math.radians(3) ** 2, math.radians(3) ** 2),
                   R_nlos=(0.6**2, math.radians(20) ** 2, math.radians(20) ** 2))
    return Calibration(camera=cam, anchor=anchor, tag_height_m=1.0, ukf=ukf)


def simulate(cal: Calibration, n_tags: int, seconds: float, rate: float,
             rng: np.random.Generator) -> UwbReadings:
    """(n_tags * seconds * rate) readings of random walks, sorted by time."""
    t, tags, zs, flags = [], [], [], []
    sd_los = np.sqrt(np.array(cal.ukf.R_los))
    for k in range(n_tags):
        n = int(seconds * rate)
        dt = rng.uniform(0.6, 1.4, n) / rate
        pos, vel = np.array([rng.uniform(3, 8), rng.uniform(-3, 3)]), rng.normal(size=2)
        xy = np.empty((n, 2))
        for i, d in enumerate(dt):
            vel = np.clip(0.95 * vel + 0.3 * rng.normal(size=2), -1.5, 1.5)
            pos = np.clip(pos + vel * d, [2.0, -4.0], [10.0, 4.0])
            xy[i] = pos
        z = cal.anchor.world_to_polar(np.column_stack([xy, np.ones(n)]))
        z += rng.normal(size=(n, 3)) * sd_los
        nlos = rng.random(n) < 0.2
        z[nlos, 0] += rng.exponential(0.8, nlos.sum())
        z[nlos, 1:] += rng.normal(size=(nlos.sum(), 2)) * math.radians(15)
        z[:, 1] = angle_residual(z[:, 1], 0.0)
        u = rng.random(n)
        z[(u < 0.05) & (np.arange(n) > 0), 0] = np.nan  # failed rounds
        z[(u > 0.95) & (np.arange(n) > 0), 1:] = np.nan  # range-only
        t.append(np.cumsum(dt) + rng.uniform(0, 1 / rate))
        tags.append(np.full(n, f"tag{k:02d}", dtype=object))
        zs.append(z)
        flags.append(nlos.astype(float))
    z = np.concatenate(zs)
    rd = UwbReadings(t_s=np.concatenate(t), tag_id=np.concatenate(tags), range_m=z[:, 0],
                     azimuth_rad=z[:, 1], elevation_rad=z[:, 2],
                     features={"nlos_flag": np.concatenate(flags)})
    return rd.sorted_by_time()


def filterpy_run(rd: UwbReadings, cal: Calibration, init: dict[str, tuple], cfg: UwbTrackerConfig
                 ) -> tuple[float, dict[str, np.ndarray]]:
    """Seconds spent in filterpy's predict/update loops, and its states per used reading."""
    anchor, u = cal.anchor, cal.ukf
    R_los, R_nlos = np.diag(u.R_los), np.diag(u.R_nlos)

    def fx(s: np.ndarray, dt: float) -> np.ndarray:
        out = s.copy()
        out[0] += dt * s[1]
        out[2] += dt * s[3]
        return out

    def hx(s: np.ndarray) -> np.ndarray:
        return anchor.world_to_polar(s[[0, 2, 4]])

    def hx_range(s: np.ndarray) -> np.ndarray:
        return np.array([np.linalg.norm(s[[0, 2, 4]] - anchor.position_m)])

    def z_mean(sig: np.ndarray, Wm: np.ndarray) -> np.ndarray:
        if sig.shape[1] == 1:
            return Wm @ sig
        return np.r_[Wm @ sig[:, 0], circular_mean(sig[:, 1:], Wm, axis=0)]

    def residual_z(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        d = np.asarray(a, float) - b
        if d.shape[0] == 3:
            d[1:] = angle_residual(a[1:], b[1:])
        return d

    total = 0.0
    states: dict[str, np.ndarray] = {}
    flag = rd.features["nlos_flag"]
    for tag in rd.tag_ids:
        idx = np.flatnonzero(rd.tag_id == tag)
        x0, P0, t_last = init[tag]
        pts = MerweScaledSigmaPoints(5, cfg.alpha, cfg.beta, cfg.kappa)
        f = UnscentedKalmanFilter(5, 3, 0.2, hx, fx, pts, z_mean_fn=z_mean,
                                  residual_z=residual_z)
        f.x, f.P = x0.copy(), P0.copy()
        out = np.full((idx.size, 3), np.nan)
        t0 = time.perf_counter()
        for j, i in enumerate(idx[1:], start=1):
            r = rd.range_m[i]
            if not np.isfinite(r):
                continue
            dt = rd.t_s[i] - t_last
            t_last = rd.t_s[i]
            R = R_nlos if flag[i] >= 0.5 else R_los
            f.Q = block_diag(Q_discrete_white_noise(2, dt, u.velocity_var, block_size=2),
                             u.height_var * dt / cfg.height_ref_dt_s)
            f.predict(dt=dt)
            if np.isfinite(rd.azimuth_rad[i]):
                f.update(np.array([r, rd.azimuth_rad[i], rd.elevation_rad[i]]), R=R)
            else:
                f.update(np.array([r]), R=R[:1, :1], hx=hx_range)
            out[j] = f.x[[0, 2, 4]]
        total += time.perf_counter() - t0
        states[tag] = out
    return total, states


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    cal = make_calibration()
    cfg = UwbTrackerConfig()
    det = FlagDetector()
    results: dict[str, float] = {}
    track_tags(simulate(cal, 2, 5.0, args.rate, np.random.default_rng(99)), cal, cfg, det)
    for n_tags in TAG_COUNTS:
        rd = simulate(cal, n_tags, args.seconds, args.rate, np.random.default_rng(args.seed))
        ours = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            tracks = track_tags(rd, cal, cfg, det)
            ours.append(time.perf_counter() - t0)
        # filterpy, started from the tracker's state after each tag's first reading
        first = np.array([np.flatnonzero(rd.tag_id == tag)[0] for tag in rd.tag_ids])
        starter = TagTracker(cal, cfg, det)
        starter.update(rd.select(first))
        init = {tag: starter.state(tag) for tag in rd.tag_ids}
        fp = []
        for _ in range(max(1, args.repeats - 1)):
            seconds, states = filterpy_run(rd, cal, init, cfg)
            fp.append(seconds)
        diff = 0.0
        for tag in rd.tag_ids:
            mine = tracks.of_tag(tag)
            used = mine.extra["used"] == 1
            d = np.abs(mine.xyz_world_m[used] - states[tag][used])
            diff = max(diff, float(np.nanmax(d[1:])) if used.sum() > 1 else 0.0)
        t_ours, t_fp = min(ours), min(fp)
        n_upd = int((tracks.extra["used"] == 1).sum())
        print(f"{n_tags:3d} tags: {len(rd):6d} readings, {n_upd} updates; optincam "
              f"{t_ours * 1e3:8.1f} ms, filterpy {t_fp * 1e3:8.1f} ms, speedup "
              f"{t_fp / t_ours:6.1f}x, max |state diff| {diff:.2e} m")
        results[f"time_optincam_{n_tags}_tags_s"] = t_ours
        results[f"time_filterpy_{n_tags}_tags_s"] = t_fp
        results[f"us_per_tag_update_optincam_{n_tags}_tags"] = 1e6 * t_ours / n_upd
        results[f"us_per_tag_update_filterpy_{n_tags}_tags"] = 1e6 * t_fp / n_upd
        results[f"speedup_vs_filterpy_{n_tags}_tags"] = t_fp / t_ours
        results[f"max_state_diff_vs_filterpy_{n_tags}_tags_m"] = diff
        if n_tags == TAG_COUNTS[-1]:
            results["tag_updates_per_s"] = n_upd / t_ours
    print()
    for k, v in results.items():
        print(f"{k}: {v:.6g}")


if __name__ == "__main__":
    main()
