"""How well fragment linking by appearance joins the same person, on real and simulated video.

For each recording: offline person tracking (``make_tracklets``), body histograms of
every row from the video (``video_row_histograms``), then

- ``links``: ``link_fragments`` with the default ``RunConfig.appearance``; each link is
  scored where both its ends are matched to a ground-truth person (the majority over the
  5 rows at each end, person boxes at IoU 0.5, heads too where both have them):
  ``links_same_person`` / ``links_other_person``, ``link_precision`` their ratio;
- ``motion_only_*``: the same with every row given the same histogram (the motion term
  and the margin alone);
- ``end_distance_*``: over all candidate pairs (a fragment ending, another starting
  within ``max_gap_s`` after it, both ends matched), the Bhattacharyya distance between
  the mean histograms of the two ends' ``end_rows`` rows, for pairs of one person
  (``same``) and of two (``other``): median and the 90% / 10% quantile.

Recordings: the real PETS 2009 S2.L1 video with YOLOX-Nano's boxes (``pets_*``; skipped
without the data or the model) and ``--sim-seeds`` simulated scenes per case of
``identification.py`` (8-23 people, 1-5 tags, 60 s, their videos rendered; seeds 1, 2,
...: development seeds, below 100; ``sim_*``).

    .venv/bin/python benchmarks/linking.py [--sim-seeds 1]

Ends with ``name: value`` lines.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.metrics import gt_head_boxes, match_boxes_per_frame
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.io.tables import GroundTruth, Tracklets
from optincam.pipeline import detect_video_frames, make_tracklets, video_row_histograms
from optincam.sim import SceneConfig, simulate
from optincam.sim.pets import make_pets_recording
from optincam.vision.appearance import bhattacharyya
from optincam.vision.detectors import KNOWN_MODELS, default_models_dir, load_detector
from optincam.vision.linking import link_fragments

sys.path.insert(0, str(Path(__file__).resolve().parent))
from identification import CASES  # noqa: E402

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
PETS = SHARED / "data" / "pets2009_s2l1"


def _ends(tracklets: Tracklets, person: np.ndarray, k: int, n: int = 5):
    """Per track (sorted ids): first/last time, first/last ``k`` rows, and the majority
    person of its first and last ``n`` rows ("" where none)."""
    order = np.lexsort((tracklets.t_s, tracklets.track_id))
    ids, start = np.unique(tracklets.track_id[order], return_index=True)
    stop = np.append(start[1:], len(order))
    rows = [order[a:b] for a, b in zip(start, stop, strict=True)]

    def major(r: np.ndarray) -> str:
        return Counter(person[r].tolist()).most_common(1)[0][0]

    return (ids, np.array([tracklets.t_s[r[0]] for r in rows]),
            np.array([tracklets.t_s[r[-1]] for r in rows]), [r[:k] for r in rows],
            [r[-k:] for r in rows], [major(r[:n]) for r in rows], [major(r[-n:]) for r in rows])


def _mean(hist: np.ndarray, rows: np.ndarray) -> np.ndarray:
    h = hist[rows]
    h = h[np.isfinite(h).all(1)]
    return h.mean(0) if len(h) else np.full(hist.shape[1], np.nan)


def score(tracklets: Tracklets, gt: GroundTruth, hist: np.ndarray, config: RunConfig
          ) -> dict[str, list]:
    """Link outcomes and end distances of one recording (see the module docstring)."""
    ap = config.appearance
    m = match_boxes_per_frame(tracklets.frame, tracklets.xyxy, gt.frame, gt.xyxy, 0.5,
                              tracklets.head_xyxy, gt_head_boxes(gt))
    person = np.where(m >= 0, gt.person_id[np.maximum(m, 0)], "")
    ids, t0, t1, first, last, p_start, p_end = _ends(tracklets, person, int(ap.end_rows))
    index = {int(t): i for i, t in enumerate(ids)}
    out: dict[str, list] = {"same": [], "other": []}
    for name, h in (("links", hist), ("motion_only", np.full_like(hist, 1.0 / hist.shape[1]))):
        res = link_fragments(tracklets, h, ap, config.person_tracking.kalman)
        good = bad = 0
        for a, b in res.links:
            pa, pb = p_end[index[int(a)]], p_start[index[int(b)]]
            if pa and pb:
                good += pa == pb
                bad += pa != pb
        out[name] = [len(res.links), good, bad]
    ends = [_mean(hist, r) for r in last]
    starts = [_mean(hist, r) for r in first]
    for a in range(len(ids)):
        for b in np.flatnonzero((t0 > t1[a]) & (t0 - t1[a] <= ap.max_gap_s + 1e-9)):
            if p_end[a] and p_start[b]:
                d = bhattacharyya(ends[a], starts[b])
                if np.isfinite(d):
                    out["same" if p_end[a] == p_start[b] else "other"].append(d)
    return out


def pets_recordings(work: Path) -> list[tuple[Path, Path]]:
    """The PETS recording with YOLOX-Nano's boxes saved (empty without data or model)."""
    model = default_models_dir() / KNOWN_MODELS["yolox_nano"]
    if not ((PETS / "View_001.avi").is_file() and model.is_file()):
        print(f"SKIPPED PETS: data ({PETS}) or model ({model}) not found")
        return []
    rec = make_pets_recording(PETS, work / "pets", 2, np.random.default_rng(0))
    r = load_recording(rec)
    assert r.video_path is not None
    detect_video_frames(load_detector(model), r.video_path, r.frames).to_csv(
        rec / "detections.csv")
    return [(rec, rec / "calibration_true.json")]


def sim_recordings(work: Path, seeds: int) -> list[tuple[Path, Path]]:
    """Simulated scenes with their videos, one per case and seed."""
    out = []
    for n, k in CASES:
        for s in range(1, seeds + 1):
            scene = simulate(SceneConfig(n_people=n, n_tags=k, duration_s=60.0),
                             np.random.default_rng(s))
            rec = scene.write(work / f"sim_{n}_{k}_{s}", video=True)
            out.append((rec, rec / "calibration_true.json"))
    return out


def report(label: str, parts: list[dict[str, list]]) -> None:
    for name in ("links", "motion_only"):
        n, good, bad = (sum(p[name][i] for p in parts) for i in range(3))
        print(f"{label}_{name}: {n}")
        print(f"{label}_{name}_same_person: {good}")
        print(f"{label}_{name}_other_person: {bad}")
        print(f"{label}_{name}_precision: {good / max(good + bad, 1):.4f}")
    same = np.concatenate([p["same"] for p in parts]) if parts else np.zeros(0)
    other = np.concatenate([p["other"] for p in parts]) if parts else np.zeros(0)
    if len(same) and len(other):
        print(f"{label}_end_distance_same_median: {np.median(same):.3f}")
        print(f"{label}_end_distance_same_q90: {np.quantile(same, 0.9):.3f}")
        print(f"{label}_end_distance_other_median: {np.median(other):.3f}")
        print(f"{label}_end_distance_other_q10: {np.quantile(other, 0.1):.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sim-seeds", type=int, default=1,
                   help="simulated scenes per case (default 1; 0: none)")
    args = p.parse_args(argv)
    config = RunConfig()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="optincam_linking_") as tmp:
        work = Path(tmp)
        for label, recs in (("pets", pets_recordings(work)),
                            ("sim", sim_recordings(work, args.sim_seeds))):
            parts = []
            for rec_dir, cal_path in recs:
                rec = load_recording(rec_dir)
                trk = make_tracklets(rec, Calibration.from_json(cal_path), config)
                hist = video_row_histograms(rec, trk, config)
                parts.append(score(trk, GroundTruth.from_csv(rec_dir / "gt.csv"), hist,
                                   config))
            if parts:
                report(label, parts)
    print(f"seconds: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
