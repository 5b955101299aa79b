"""Identification quality on the simulator, with the true calibration.

Recall and misidentification for 1 tag among 8, 12, 16, 20, 23 people and for 1-5 tags
among 8, offline and online (causal, delay 0), plus online recall against the output
delay (0, 0.5, 1, 2 s). Scenes are fresh random draws (seeds ``1000 + 97 n + 13 k + s``,
``n`` people, ``k`` tags, ``s`` = 0, 1, ...) that no tuning has seen: all development
used seeds below 100.

Misidentification is printed two ways: ``mis_*`` is the mean over a case's scenes of each
scene's rate (a scene that reveals two boxes, both wrong, counts 100%), ``mis_pooled_*``
the misidentified boxes over the revealed boxes of all the case's (or all) scenes.
``mean_recall_ceiling_*`` / ``min_recall_ceiling_*`` (mean over the cases, smallest
case) are the share of the carriers' boxes that some row of the run's tracklets covers
(``evaluate_identities``' ``recall_ceiling``): the most any matcher could reach on them.
``carrier_share_<mode>_<outcome>`` says where all the carriers' boxes went, pooled over
the scenes (``carrier_frames_by_outcome``: ``correct``, ``untracked``,
``masked_<reason>``, ``other_tag``).

"True calibration" here means:

* geometry from the simulator's truth (``scene.calibration``): camera, anchor pose, tag
  height and head width (the scene's means over its people), clock offset;
* the noise parameters and the NLoS detector from the paper's procedure (Sec. IV-B, Eq. 9)
  run on the scene's own calibration walk (``simulate_calibration_walk(cfg, rng, 20 s,
  layout=scene.layout)``: one tag carrier walking alone through the same layout), with the
  geometry held at the truth. ``optincam.calibration.calibrate`` always fits the pose, so
  this benchmark runs its steps 2-3 itself (:func:`true_geometry_calibration`):

  1. the walker's head track: person tracking on the walk's detections, the longest
     track's head per frame (``calibration.camera_track.walker_heads``), smoothed as
     ``calibrate`` smooths it;
  2. NLoS labels: a full reading is an outlier (NLoS) when the 3-D distance between its
     position under the true anchor pose and the walker's head point (at the walker's true
     head width, at the walker's true tag height) exceeds the RANSAC inlier threshold of
     the pose fit (``PoseFitConfig``: 0.4 m + 0.05 m per metre of range);
  3. a LightGBM detector on the walk's signal-quality features and those labels
     (``uwb.nlos.LightGbmNlosDetector``, saved as ``nlos_model.json``);
  4. R_LoS / R_NLoS by CMA-ES (``calibration.noise.tune_noise``, the paper's Eq. 9
     relaxation with ``d_th = 1``), the camera moments being the walker's per-frame head
     positions and covariances (``vision.ground.head_ground_positions``).

  The written calibration is the scene's truth with the tuned ``ukf`` noise, the detector
  and the default matching thresholds (``c_th = u_th = 1.5``). The walker's own head width
  and tag height are the walk's truth (``walk.calibration``), which is what the paper's fit
  estimates from the walk.

Every scene is then run through ``optincam.pipeline.run_recording`` from its
``detections.csv`` (offline, and online at each delay) and scored with
``evaluation.metrics.evaluate_identities`` (run boxes matched to people by person box or head
box, see its module docstring).

    .venv/bin/python benchmarks/identification.py [--seeds 5] [--seconds 60] [--workers 2]
        [--config run_config.json] [--fps 10] [--video] [--c-th 1.5]

With ``--video`` each scene also gets its rendered ``video.mp4`` (the simulator's people
as flat-coloured figures), and the runs use it as ``optincam run`` does on any recording
with a video (``RunConfig.appearance``): the person tracker's fragments are re-linked by
clothes colour and motion (causally online), revealed rows whose look departs from their
track's are masked, and online the tracker adds the colour to its association.

Ends with ``name: value`` lines.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import TypeVar

import numpy as np

from optincam.calibration.calibrate import walk_error_model, walker_ground
from optincam.calibration.camera_track import (
    interpolate_rows,
    smooth_track,
    unit_head_points,
    walker_heads,
)
from optincam.calibration.noise import NoiseTuningConfig, tune_noise
from optincam.calibration.pose import PoseFitConfig
from optincam.config import RunConfig
from optincam.evaluation.metrics import EvaluationConfig, evaluate_identities
from optincam.io.calibration import Calibration
from optincam.io.tables import GroundTruth
from optincam.pipeline import run_recording
from optincam.sim import SceneConfig, simulate, simulate_calibration_walk
from optincam.uwb.nlos import LightGbmNlosDetector
from optincam.uwb.tracker import UwbTrackerConfig
from optincam.vision.ground import GroundConfig, head_ground_positions
from optincam.vision.tracking import PersonTrackerConfig, track_people

T = TypeVar("T")
DELAYS = (0.0, 0.5, 1.0, 2.0)
CASES = [(n, 1) for n in (8, 12, 16, 20, 23)] + [(8, k) for k in (2, 3, 4, 5)]


def true_geometry_calibration(walk, scene_truth: Calibration, rng: np.random.Generator,
                              nlos_path: Path, budget: int = 240,
                              pose: PoseFitConfig | None = None
                              ) -> tuple[Calibration, dict]:
    """The paper's NLoS labels, detector and R tuning on a walk, geometry held at the truth,
    and the matcher's error model fitted on the walk
    (:func:`~optincam.calibration.calibrate.walk_error_model`).

    Args:
        walk: The calibration walk (a simulated :class:`~optincam.sim.Scene`).
        scene_truth: The scene's true calibration (written with the tuned noise).
        rng: Seeds LightGBM and CMA-ES.
        nlos_path: Where to save the detector.
        budget: CMA-ES evaluations.
        pose: The pose fit's inlier threshold (labels; default ``PoseFitConfig()``).

    Returns:
        ``(calibration, info)``.
    """
    pose = PoseFitConfig() if pose is None else pose
    truth = walk.calibration  # the walker's own head width and tag height
    cam = truth.camera
    tracklets = track_people(walk.detections, walk.frames, config=PersonTrackerConfig())
    heads = walker_heads(tracklets, 5)
    uwb = walk.uwb
    info: dict = {"head_frames": len(heads)}
    # NLoS labels: RANSAC's inlier rule at the true pose
    q = unit_head_points(cam, heads.head_xyxy)
    sm = smooth_track(heads.t_s, q, 0.5)
    ok = np.isfinite(sm.values).all(1)
    full = ~uwb.failed & np.isfinite(uwb.azimuth_rad) & np.isfinite(uwb.elevation_rad)
    fi = np.flatnonzero(full)
    qi, okq = interpolate_rows(heads.t_s[ok], sm.values[ok], uwb.t_s[fi] + truth.clock_offset_s,
                               0.5)
    p_cam = cam.centre_world_m + truth.head_width_m * qi
    p_cam[:, 2] = truth.tag_height_m
    p_uwb = truth.anchor.polar_to_world(np.stack([uwb.range_m[fi], uwb.azimuth_rad[fi],
                                                  uwb.elevation_rad[fi]], -1))
    dist = np.linalg.norm(p_uwb - p_cam, axis=1)
    thr = pose.threshold_m + pose.threshold_per_m * uwb.range_m[fi]
    labels = np.full(len(uwb), -1)
    labels[fi[okq]] = (dist[okq] > thr[okq]).astype(int)
    sel = labels >= 0
    info.update(labels_nlos=int((labels == 1).sum()), labels_los=int((labels == 0).sum()))
    detector = None
    X, names = uwb.feature_matrix()
    if names and min((labels[sel] == 1).sum(), (labels[sel] == 0).sum()) >= 5:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            detector = LightGbmNlosDetector().fit(X[sel], labels[sel], names, rng=rng)
    # as optincam calibrate: the readings' own noise (inliers, outliers) as the tuning's
    # floor, and the outliers' excess range over the inliers' as the NLoS range bias
    from optincam.geometry.anchor import local_to_polar

    meas = np.stack([uwb.range_m[fi], uwb.azimuth_rad[fi], uwb.elevation_rad[fi]], -1)
    pred = local_to_polar(truth.anchor.world_to_local(p_cam))
    d = meas - pred
    d[:, 1:] = (d[:, 1:] + np.pi) % (2 * np.pi) - np.pi
    lab = labels[fi]

    def spread(rows: np.ndarray) -> np.ndarray:
        e = d[rows & okq]
        return np.maximum(1.4826 * np.median(np.abs(e - np.median(e, 0)), 0),
                          [0.02, np.radians(0.5), np.radians(0.5)])

    floor = bias = None
    if (lab == 0).sum() >= 5:
        floor = (spread(lab == 0), spread(lab == 1) if (lab == 1).sum() >= 5
                 else spread(lab == 0))
        if (lab == 1).sum() >= 5 and detector is not None:
            bias = max(0.0, float(np.median(d[(lab == 1) & okq, 0])
                                  - np.median(d[(lab == 0) & okq, 0])))
    start = truth if bias is None else truth.with_(ukf=replace(truth.ukf,
                                                                 nlos_range_bias_m=bias))
    # R_LoS / R_NLoS by CMA-ES against the walker's per-frame head positions
    p_head, cov = head_ground_positions(cam, heads.head_xyxy, truth.head_width_m,
                                        GroundConfig())
    good = np.isfinite(p_head).all(1) & np.isfinite(cov).all(axis=(1, 2))
    res = tune_noise(uwb, start, heads.t_s[good], p_head[good, :2], cov[good], detector,
                     NoiseTuningConfig(budget=budget), rng,
                     tracker_config=UwbTrackerConfig(smoother="none", adaptive_noise=False),
                     floor_sd=floor)
    cal = scene_truth.with_(ukf=res.ukf)
    if detector is not None:
        detector.save(nlos_path)
        cal = cal.with_(nlos_model=Path(nlos_path).resolve())
    # the matcher's error model, fitted on the walk as optincam calibrate does
    em = walk_error_model(walk, cal, walker_ground(tracklets, heads, cal, GroundConfig()),
                          detector)
    if em is not None:
        cal = cal.with_(error_model=em)
    info.update(R_los_sd=np.sqrt(res.ukf.R_los).round(4).tolist(),
                R_nlos_sd=np.sqrt(res.ukf.R_nlos).round(4).tolist(),
                violation_fraction=round(float(res.violation_fraction), 3),
                detector=detector is not None)
    return cal, info


def randomised_settings(seed: int) -> dict:
    """The simulator settings ``--randomise`` draws for a scene (from their own generator,
    seeded by the scene's seed: the scene's own draws are unchanged): how easily bodies
    block the UWB path (NLoS share ~20-70 % in crowds), a correlated offset of the tag
    measurements (0-0.4 m per axis, 3-20 s), and how often the detector misses people
    (the person tracker's cut rate)."""
    r = np.random.default_rng([seed, 7])
    return {"block_chord_m": float(r.uniform(0.01, 0.2)),
            "offset_sd_m": float(r.uniform(0.0, 0.4)),
            "offset_tau_s": float(r.uniform(3.0, 20.0)),
            "max_recall": float(r.uniform(0.85, 0.98)),
            "spell_strength": float(r.uniform(0.5, 0.9))}


def scene_config(n_people: int, n_tags: int, seconds: float, fps: float,
                 settings: dict | None = None) -> SceneConfig:
    """The scene's configuration, with :func:`randomised_settings` applied if given."""
    cfg = SceneConfig(n_people=n_people, n_tags=n_tags, duration_s=seconds, fps=fps,
                      dt_s=min(SceneConfig.dt_s, 0.5 / fps))
    if settings:
        cfg = replace(cfg, uwb=replace(cfg.uwb, block_chord_m=settings["block_chord_m"],
                                       offset_sd_m=settings["offset_sd_m"],
                                       offset_tau_s=settings["offset_tau_s"]),
                      detector=replace(cfg.detector, max_recall=settings["max_recall"],
                                       spell_strength=settings["spell_strength"]))
    return cfg


def prepare_scene(n_people: int, n_tags: int, seed: int, seconds: float, rec_dir: Path,
                  budget: int = 240, fps: float = 10.0, video: bool = False,
                  c_th: float | None = None, randomise: bool = False
                  ) -> tuple[np.random.Generator, dict]:
    """Simulate a scene (``rec_dir``, with ``video.mp4`` only if ``video``) and its walk,
    and write its ``calibration.json`` (:func:`true_geometry_calibration`; with ``c_th``,
    that matching cost threshold instead of the default). The video
    takes no random draws: the scene is the same either way. With ``randomise`` the
    simulator's settings are drawn per scene (:func:`randomised_settings`).

    Returns:
        ``(rng, info)``: the scene's generator, after these draws, and the calibration
        info.
    """
    rng = np.random.default_rng(seed)
    settings = randomised_settings(seed) if randomise else None
    cfg = scene_config(n_people, n_tags, seconds, fps, settings)
    scene = simulate(cfg, rng)
    walk = simulate_calibration_walk(cfg, rng, 20.0, layout=scene.layout)
    scene.write(rec_dir, video=video)
    calib, info = true_geometry_calibration(walk, scene.calibration, rng,
                                            rec_dir / "nlos_model.json", budget)
    if settings:
        info["settings"] = settings
    if c_th is not None:
        calib = calib.with_(matching=replace(calib.matching, c_th=float(c_th)))
    calib.to_json(rec_dir / "calibration.json")
    return rng, info


def run_jobs(fn: Callable[[tuple], T], jobs: list[tuple], workers: int) -> list[T]:
    """``fn`` over ``jobs``, in ``workers`` spawned processes when more than one."""
    if workers <= 1:
        return [fn(j) for j in jobs]
    from multiprocessing import get_context

    with get_context("spawn").Pool(workers) as pool:
        return pool.map(fn, jobs, chunksize=1)


def _mean_fraction(fractions: dict[str, float | None]) -> float | None:
    """Mean of a run's per-tag fractions (None where no tag has one)."""
    vals = [f for f in fractions.values() if f is not None]
    return float(np.mean(vals)) if vals else None


def run_case(n_people: int, n_tags: int, seed: int, seconds: float, work: Path,
             delays: tuple[float, ...] = DELAYS, budget: int = 240,
             config_path: str | None = None, fps: float = 10.0,
             video: bool = False, c_th: float | None = None,
             randomise: bool = False) -> dict[str, dict]:
    """Simulate one scene and its walk, calibrate, run offline and online at each delay
    (with ``video``, the runs use the clothes' colour: ``RunConfig.appearance``)."""
    rec = work / f"rec_{n_people}_{n_tags}_{seed}"
    _, info = prepare_scene(n_people, n_tags, seed, seconds, rec, budget, fps, video, c_th,
                            randomise)
    gt = GroundTruth.from_csv(rec / "gt.csv")
    out: dict[str, dict] = {"calibration": info}
    base = RunConfig.from_json(config_path) if config_path else RunConfig()
    modes = [("offline", False, 0.0)] + [(f"online_{d:g}", True, d) for d in delays]
    for name, online, delay in modes:
        rc = replace(base, online=replace(base.online, delay_s=delay))
        res = run_recording(rec, rec / "calibration.json", work / f"run_{seed}_{name}",
                            online=online, config=rc, write_video=False)
        ev = evaluate_identities(res.identities, gt, tracklets=res.tracklets)
        box = evaluate_identities(res.identities, gt, EvaluationConfig(match_heads=False))
        out[name] = {"recall": ev["recall"], "mis": ev["misidentification_rate"],
                     "ceiling": ev["recall_ceiling"],
                     "outcome": ev["carrier_frames_by_outcome"],
                     "leak": ev["leak_rate"], "fps": res.summary["fps_all_stages"],
                     "recall_box": box["recall"], "mis_box": box["misidentification_rate"],
                     "revealed": ev["counts"]["revealed_boxes"],
                     "wrong": ev["counts"]["misidentified_other_person"]
                     + ev["counts"]["misidentified_no_person"],
                     "uncertain": _mean_fraction(
                         res.summary["counts"]["tag_states_uncertain_fraction"])}
    return out


def _job(args: tuple) -> tuple[tuple[int, int], dict]:
    n, k, seed, seconds, tmp, budget, config_path, fps, video, c_th, randomise = args
    with tempfile.TemporaryDirectory(dir=tmp) as work:
        return (n, k), run_case(n, k, seed, seconds, Path(work), DELAYS, budget, config_path,
                                fps, video, c_th, randomise)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5, help="scenes per case (default 5)")
    p.add_argument("--seconds", type=float, default=60.0, help="scene length (default 60)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--budget", type=int, default=240,
                   help="CMA-ES evaluations of the R tuning (default 240)")
    p.add_argument("--json", type=Path, default=None, help="also write all figures here")
    p.add_argument("--config", type=str, default=None,
                   help="a run configuration file (as for optincam run --config)")
    p.add_argument("--fps", type=float, default=10.0,
                   help="camera frame rate of the scenes (default 10; the crowd's time step "
                        "is at most half a frame)")
    p.add_argument("--video", action="store_true",
                   help="also render each scene's video: the runs then use clothes colour "
                        "(RunConfig.appearance: fragment linking, the appearance check, "
                        "online the tracker's looks)")
    p.add_argument("--c-th", type=float, default=None,
                   help="matching cost threshold written into every scene's calibration "
                        "(default: MatchingParams' 1.5, the paper's)")
    p.add_argument("--randomise", action="store_true",
                   help="draw the simulator's NLoS, tag-offset and detector settings per "
                        "scene (randomised_settings)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    table: dict[tuple[int, int], dict[str, list[dict]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        cfg = str(Path(args.config).resolve()) if args.config else None
        jobs = [(n, k, 1000 + 97 * n + 13 * k + s, args.seconds, tmp, args.budget, cfg,
                 args.fps, args.video, args.c_th, args.randomise) for n, k in CASES
                for s in range(args.seeds)]
        results = run_jobs(_job, jobs, args.workers)
    for (n, k), r in results:
        for mode, v in r.items():
            table.setdefault((n, k), {}).setdefault(mode, []).append(v)

    def mean(mode: str, key: str, n: int, k: int) -> float:
        return float(np.mean([v[key] for v in table[(n, k)][mode]]))

    def pooled(mode: str, cases: list[tuple[int, int]]) -> float:
        """Misidentified boxes over revealed boxes, summed over the cases' scenes (a
        scene that reveals few boxes weighs little, unlike in the per-scene mean)."""
        vs = [v for n, k in cases for v in table[(n, k)][mode]]
        rev = sum(v["revealed"] for v in vs)
        return sum(v["wrong"] for v in vs) / rev if rev else 0.0

    for n, k in CASES:
        print(f"{n:2d} people, {k} tags: " + ", ".join(
            f"{m} recall {mean(m, 'recall', n, k):.3f} mis {mean(m, 'mis', n, k):.3%}"
            for m in ("offline", "online_0")), file=sys.stderr)
    print("| people | tags | offline recall | offline mis. | online recall | online mis. |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n, k in CASES:
        print(f"| {n} | {k} | {mean('offline', 'recall', n, k):.3f} | "
              f"{mean('offline', 'mis', n, k):.2%} | {mean('online_0', 'recall', n, k):.3f} | "
              f"{mean('online_0', 'mis', n, k):.2%} |")
    for n, k in CASES:
        tag = f"{n}_people_{k}_tags"
        print(f"recall_offline_{tag}: {mean('offline', 'recall', n, k):.4f}")
        print(f"mis_offline_{tag}: {mean('offline', 'mis', n, k):.4f}")
        print(f"recall_online_{tag}: {mean('online_0', 'recall', n, k):.4f}")
        print(f"mis_online_{tag}: {mean('online_0', 'mis', n, k):.4f}")
    for mode in ("offline", "online_0"):
        rec = [mean(mode, "recall", n, k) for n, k in CASES]
        mis = [mean(mode, "mis", n, k) for n, k in CASES]
        leak = [mean(mode, "leak", n, k) for n, k in CASES]
        label = "offline" if mode == "offline" else "online"
        print(f"mean_recall_{label}: {np.mean(rec):.4f}")
        print(f"min_recall_{label}: {min(rec):.4f}")
        print(f"max_mis_{label}: {max(mis):.4f}")
        print(f"max_mis_pooled_{label}: {max(pooled(mode, [c]) for c in CASES):.4f}")
        print(f"mis_pooled_{label}: {pooled(mode, CASES):.4f}")
        print(f"max_leak_{label}: {max(leak):.4f}")
        # The most any matcher could reach on the run's tracklets: the share of the
        # carriers' boxes some tracklet row covers (evaluate_identities' recall_ceiling).
        ceil = [mean(mode, "ceiling", n, k) for n, k in CASES]
        print(f"mean_recall_ceiling_{label}: {np.mean(ceil):.4f}")
        print(f"min_recall_ceiling_{label}: {min(ceil):.4f}")
        # Where the carriers' boxes went, pooled over all scenes (evaluate_identities'
        # carrier_frames_by_outcome: correct, untracked, masked:<reason>, other_tag).
        tot: dict[str, int] = {}
        for c in CASES:
            for v in table[c][mode]:
                for key, cnt in v["outcome"].items():
                    tot[key] = tot.get(key, 0) + cnt
        n_all = sum(tot.values())
        for key, cnt in sorted(tot.items(), key=lambda kv: -kv[1]):
            print(f"carrier_share_{label}_{key.replace(':', '_')}: {cnt / n_all:.4f}")
        # Tag states too uncertain to count as moments (largest eigenvalue > u_th), by
        # crowd: offline the smoothed states, online at delay 0 the filtered ones. The
        # mean over the crowd's scenes (all its tag counts) of each scene's mean over its
        # tags of run.json's tag_states_uncertain_fraction.
        for n in sorted({n for n, _ in CASES}):
            u = [v["uncertain"] for c in CASES if c[0] == n for v in table[c][mode]]
            u = [x for x in u if x is not None]
            print(f"tag_states_uncertain_{label}_{n}_people: "
                  f"{np.mean(u) if u else float('nan'):.4f}")
        # The same runs scored by person boxes alone (session 1's figures were these).
        print(f"mean_recall_{label}_person_boxes_only: "
              f"{np.mean([mean(mode, 'recall_box', n, k) for n, k in CASES]):.4f}")
        print(f"max_mis_{label}_person_boxes_only: "
              f"{max(mean(mode, 'mis_box', n, k) for n, k in CASES):.4f}")
    # the worst scene (not case mean) of every mode: its wrong-person share
    for mode in ["offline"] + [f"online_{d:g}" for d in DELAYS]:
        per = [(v["mis"], v["recall"]) for c in CASES for v in table[c][mode]]
        print(f"worst_scene_mis_{mode}: {max(m for m, _ in per):.4f}")
        print(f"worst_scene_recall_{mode}: {min(r for _, r in per):.4f}")
    for d in DELAYS:
        r = np.mean([mean(f"online_{d:g}", "recall", n, k) for n, k in CASES])
        m = np.mean([mean(f"online_{d:g}", "mis", n, k) for n, k in CASES])
        print(f"recall_online_delay_{d:g}_s: {r:.4f}")
        print(f"mis_online_delay_{d:g}_s: {m:.4f}")
        print(f"mis_pooled_online_delay_{d:g}_s: {pooled(f'online_{d:g}', CASES):.4f}")
    fps = [v["fps"] for r in table.values() for m, vs in r.items() if m != "calibration"
           for v in vs]
    print(f"min_fps_all_stages: {min(fps):.1f}")
    if args.json is not None:
        args.json.write_text(json.dumps({f"{n}_{k}": v for (n, k), v in table.items()},
                                        indent=1))
    print(f"seconds: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
