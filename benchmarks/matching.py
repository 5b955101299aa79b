"""Matching benchmark: costs, the assignment program, offline and online matching.

Run: ``.venv/bin/python benchmarks/matching.py [--instances N] [--seed S]``.

Instances resemble real ones: 23 people walking for 60 s at 10 fps, 5 of them carrying tags
read at 5 Hz (0.15 m noise), every person's track cut into tracklets of random lengths with
short gaps, 200 tracklets in all (``optincam.matching.synthetic``); costs are the real
Mahalanobis costs of those inputs. "crowded" packs the same people into 5 x 4 m with 0.4 m
tag noise. "dense", a worst case for the solver, draws uniform costs in [0.5, 3] for every
pair (about 40 % admissible at c_th = 1.5) on the realistic tracklets' intervals.

Prints ``key: value`` lines; the headline is ``solve_ms_5_tags_200_tracklets`` (median of
the default solver, ``method="auto"``, over the realistic instances; each solve timed as
the best of 3 runs).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from optincam.io.calibration import MatchingParams
from optincam.matching.assignment import solve_assignment
from optincam.matching.costs import compute_costs
from optincam.matching.matcher import match, match_online
from optincam.matching.synthetic import synthetic_matching


def _timed(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best, out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    params = MatchingParams()
    rng = np.random.default_rng(args.seed)
    times: dict[str, list[float]] = {}
    lp_integral: dict[str, list[bool]] = {"real": [], "crowded": [], "dense": []}
    n_vars = []

    def record(key: str, ms: float) -> None:
        times.setdefault(key, []).append(ms)

    scenes = []
    for _ in range(args.instances):
        sc = synthetic_matching(rng, n_people=23, n_tags=5, duration_s=60.0, n_tracklets=200)
        scenes.append(sc)
        ms, pc = _timed(lambda sc=sc: compute_costs(sc.tag_tracks, sc.tracklets, params.u_th))
        record("costs_ms", ms)
        crowd = synthetic_matching(rng, n_people=23, n_tags=5, duration_s=60.0,
                                   n_tracklets=200, area_m=(5.0, 4.0), tag_sigma_m=0.4)
        pc_crowd = compute_costs(crowd.tag_tracks, crowd.tracklets, params.u_th)
        dense = rng.uniform(0.5, 3.0, pc.cost.shape)
        families = {"real": (pc.gated(params.c_th), pc),
                    "crowded": (pc_crowd.gated(params.c_th), pc_crowd),
                    "dense": (np.where(dense <= params.c_th, dense, np.inf), pc)}
        for fam, (cost, pc) in families.items():
            ref = None
            for method in ("auto", "lp_first", "milp"):
                for form in ("clique", "pairwise"):
                    if method != "milp" and form == "pairwise":
                        continue
                    ms, res = _timed(lambda c=cost, m=method, f=form, pc=pc: solve_assignment(
                        c, pc.start_s, pc.end_s, params.c_th, method=m, formulation=f))
                    record(f"{fam}_{method}_{form}_ms", ms)
                    if ref is None:
                        ref = res.objective
                    assert abs(res.objective - ref) <= 1e-6 * max(1.0, ref), (fam, method)
                    if method == "lp_first" and form == "clique":
                        lp_integral[fam].append(bool(res.lp_integral))
                    if method == "auto" and fam == "real":
                        n_vars.append(res.n_vars)
        ms, _ = _timed(lambda sc=sc: match(sc.tag_tracks, sc.tracklets, params), repeat=1)
        record("match_offline_ms", ms)

    med = {k: float(np.median(v)) for k, v in times.items()}
    print(f"solve_ms_5_tags_200_tracklets: {med['real_auto_clique_ms']:.2f}")
    print(f"admissible_pairs_median: {np.median(n_vars):.0f}")
    for k in sorted(med):
        print(f"{k}: {med[k]:.2f}")
    for fam, v in lp_integral.items():
        print(f"{fam}_lp_integral: {sum(v)}/{len(v)}")
    # Online: frames per second over a whole recording (delay 0, default window).
    sc = scenes[0]
    n_frames = len(np.unique(sc.tracklets.frame))
    t0 = time.perf_counter()
    match_online(sc.tag_tracks, sc.tracklets, params)
    dt = time.perf_counter() - t0
    print(f"online_fps_23_people_5_tags: {n_frames / dt:.0f}")


if __name__ == "__main__":
    main()
