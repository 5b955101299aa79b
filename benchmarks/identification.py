"""Identification quality on the simulator, with the true calibration.

Recall and misidentification for 1 tag among 8, 12, 16, 20, 23 people and for 1-5 tags
among 8, offline and online (causal, delay 0), plus online recall against the output
delay. Scenes are fresh random draws (seeds 1000 + k) that no tuning has seen.

    .venv/bin/python benchmarks/identification.py [--seeds 3] [--seconds 60]

Ends with ``name: value`` lines.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.metrics import evaluate_identities
from optincam.io.tables import GroundTruth
from optincam.pipeline import run_recording
from optincam.sim import SceneConfig, simulate


def run_case(n_people: int, n_tags: int, seed: int, seconds: float, work: Path,
             delays: list[float]) -> dict[str, dict]:
    """Simulate one scene and evaluate it offline and online at each delay."""
    rng = np.random.default_rng(seed)
    scene = simulate(SceneConfig(n_people=n_people, n_tags=n_tags, duration_s=seconds), rng)
    rec = work / f"rec_{n_people}_{n_tags}_{seed}"
    scene.write(rec, video=False)
    calib = scene.calibration.to_json(rec / "calibration_true.json")
    gt = GroundTruth.from_csv(rec / "gt.csv")
    out: dict[str, dict] = {}
    base = RunConfig()
    modes = [("offline", False, 0.0)] + [(f"online_{d:g}", True, d) for d in delays]
    for name, online, delay in modes:
        cfg = replace(base, online=replace(base.online, delay_s=delay))
        res = run_recording(rec, calib, work / f"run_{name}", online=online, config=cfg,
                            write_video=False)
        ev = evaluate_identities(res.identities, gt)
        out[name] = {"recall": ev["recall"], "mis": ev["misidentification_rate"],
                     "leak": ev["leak_rate"], "fps": res.summary["fps_all_stages"]}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=3, help="scenes per case (default 3)")
    p.add_argument("--seconds", type=float, default=60.0, help="scene length (default 60)")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    delays = [0.0, 0.5, 1.0, 2.0]
    cases = [(n, 1) for n in (8, 12, 16, 20, 23)] + [(8, k) for k in (2, 3, 4, 5)]
    table: dict[tuple[int, int], dict[str, list[dict]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n, k in cases:
            for s in range(args.seeds):
                r = run_case(n, k, 1000 + 97 * n + 13 * k + s, args.seconds, Path(tmp), delays)
                for mode, v in r.items():
                    table.setdefault((n, k), {}).setdefault(mode, []).append(v)
            print(f"{n:2d} people, {k} tags: " + ", ".join(
                f"{m} recall {np.mean([v['recall'] for v in vs]):.3f} mis "
                f"{np.mean([v['mis'] for v in vs]):.3%}" for m, vs in table[(n, k)].items()
                if m in ("offline", "online_0")), file=sys.stderr, flush=True)

    def mean(mode: str, key: str, n: int, k: int) -> float:
        return float(np.mean([v[key] for v in table[(n, k)][mode]]))

    print("| people | tags | offline recall | offline mis. | online recall | online mis. |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n, k in cases:
        print(f"| {n} | {k} | {mean('offline', 'recall', n, k):.3f} | "
              f"{mean('offline', 'mis', n, k):.2%} | {mean('online_0', 'recall', n, k):.3f} | "
              f"{mean('online_0', 'mis', n, k):.2%} |")
    for n, k in cases:
        tag = f"{n}_people_{k}_tags"
        print(f"recall_offline_{tag}: {mean('offline', 'recall', n, k):.4f}")
        print(f"mis_offline_{tag}: {mean('offline', 'mis', n, k):.4f}")
        print(f"recall_online_{tag}: {mean('online_0', 'recall', n, k):.4f}")
        print(f"mis_online_{tag}: {mean('online_0', 'mis', n, k):.4f}")
    for mode in ("offline", "online_0"):
        rec = [mean(mode, "recall", n, k) for n, k in cases]
        mis = [mean(mode, "mis", n, k) for n, k in cases]
        leak = [mean(mode, "leak", n, k) for n, k in cases]
        label = "offline" if mode == "offline" else "online"
        print(f"min_recall_{label}: {min(rec):.4f}")
        print(f"max_mis_{label}: {max(mis):.4f}")
        print(f"max_leak_{label}: {max(leak):.4f}")
    for d in delays:
        r = np.mean([mean(f"online_{d:g}", "recall", n, k) for n, k in cases])
        print(f"recall_online_delay_{d:g}_s: {r:.4f}")
    print(f"seconds: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
