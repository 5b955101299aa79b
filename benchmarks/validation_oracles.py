"""How far the carrier model is from its inputs' limits on ``validation_crowds``: the same
model on the same tracks, with its position inputs replaced by the truth.

For every scene (oracle calibration) the run's tag tracks and tracklets are made once;
the carrier model then decides from

* ``run``: them as they are;
* ``true_tag``: the tags' true positions (``eval/tag_truth.csv``, covariance 0.05 m per
  axis) instead of the tag tracks;
* ``true_tag_ground``: also every tracklet row's true ground position (the ground-truth
  person its box matches at IoU 0.5; none where it matches nobody);

offline and online at delays 0 and 1 s (the online columns decide with that lag on the
offline run's tracklets and smoothed tag states: the inputs are the same in every column),
with the model's default error model. What is
left in ``true_tag_ground`` is the model's own and the person tracker's share (track cuts,
identity swaps, boxes on someone else). It also prints the run's tag tracks' ground-plane
RMSE against the truth, filtered and smoothed, per scene and their range.

    .venv/bin/python benchmarks/validation_oracles.py [--scenes v01_p8t1,...]

Ends with ``name: value`` lines.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.metrics import (
    evaluate_identities,
    evaluate_tag_tracks,
    match_boxes_per_frame,
)
from optincam.io.calibration import ErrorModel
from optincam.io.csvio import Column, read_csv_columns
from optincam.io.tables import GroundTruth, TagTracks
from optincam.matching.costs import tag_states
from optincam.matching.identify import identify
from optincam.pipeline import run_recording

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "validation_crowds"
LAGS = {"offline": None, "online_1": 1.0, "online_0": 0.0}


def true_tags(path: Path) -> TagTracks:
    """``tag_truth.csv`` as tag tracks (covariance 0.05 m per axis)."""
    tab = read_csv_columns(path, (Column("t_s"), Column("tag_id", "str"), Column("x_m"),
                                  Column("y_m"), Column("z_m")), what="tag truth")
    c = tab.columns
    n = len(c["t_s"])
    return TagTracks(t_s=c["t_s"], tag_id=c["tag_id"],
                     xyz_world_m=np.column_stack([c["x_m"], c["y_m"], c["z_m"]]),
                     cov_xy_m2=np.tile(np.eye(2) * 0.05 ** 2, (n, 1, 1)),
                     nlos=np.zeros(n, int))


def scene_oracles(scene: Path, work: Path) -> dict:
    res = run_recording(scene / "eval", scene / "oracle_calibration.json", work,
                        config=RunConfig(), write_video=False)
    gt = GroundTruth.from_csv(scene / "eval" / "gt.csv")
    tr = res.tracklets
    m = match_boxes_per_frame(gt.frame, gt.xyxy, tr.frame, tr.xyxy, 0.5)
    back = np.full(len(tr), -1)
    back[m[m >= 0]] = np.flatnonzero(m >= 0)
    gxy = np.where(back[:, None] >= 0, gt.xy_world_m[np.maximum(back, 0)], np.nan)
    tr_true = replace(tr, xy_world_m=gxy,
                      ground_cov_m2=np.tile(np.eye(2) * 0.05 ** 2, (len(tr), 1, 1)))
    tags = true_tags(scene / "eval" / "tag_truth.csv")
    out = {}
    # the run's tag tracks against the truth: filtered, and smoothed (what the model uses)
    xy_s, _ = tag_states(res.tag_tracks, True)
    smooth = replace(res.tag_tracks, xyz_world_m=np.column_stack(
        [xy_s, res.tag_tracks.xyz_world_m[:, 2]]))
    for name, tt in (("filtered", res.tag_tracks), ("smoothed", smooth)):
        out[f"tag_rmse_{name}_m"] = evaluate_tag_tracks(tt, tags.t_s, tags.tag_id,
                                                        tags.xyz_world_m)["rmse_m"]
    for name, tt, rows in (("run", res.tag_tracks, tr), ("true_tag", tags, tr),
                           ("true_tag_ground", tags, tr_true)):
        for mode, lag in LAGS.items():
            ev = evaluate_identities(identify(tt, rows, ErrorModel(), RunConfig().identify,
                                              lag), gt, tracklets=rows)
            out[f"{name}_{mode}"] = (ev["recall"], ev["misidentification_rate"])
    return out


def _fmt(key: str, v: object) -> str:
    return f"{key} {v:.2f} m" if key.startswith("tag_rmse") else \
        f"{key} {v[0]:.2f}/{v[1]:.1%}"  # type: ignore[index]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--scenes", default=None)
    a = p.parse_args(argv)
    names = a.scenes.split(",") if a.scenes else sorted(
        d.name for d in a.data.iterdir() if (d / "eval").is_dir())
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in names:
            results[n] = scene_oracles(a.data / n, Path(tmp) / n)
            print(n, " ".join(_fmt(k, v) for k, v in results[n].items()))
    for key in ("tag_rmse_filtered_m", "tag_rmse_smoothed_m"):
        v = [results[n][key] for n in names]
        print(f"min_{key}: {min(v):.3f}")
        print(f"max_{key}: {max(v):.3f}")
    for key in [k for k in next(iter(results.values())) if not k.startswith("tag_rmse")]:
        rec = [results[n][key][0] for n in names]
        mis = [results[n][key][1] for n in names]
        print(f"mean_recall_{key}: {np.mean(rec):.4f}")
        print(f"mean_wrong_{key}: {np.mean(mis):.4f}")
        print(f"worst_wrong_{key}: {max(mis):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
