"""Recall against the wrong-person share: the carrier model's ``reveal_posterior`` swept,
offline and online (delay 1 s), beside the paper's program with ``c_th`` swept (its
Fig. 6), on the same scenes.

Scenes: every ``../shared/data/validation_crowds`` scene with its oracle calibration
(``--calibration self`` calibrates from its ``calib/`` instead), and ``--sim N`` fresh
``optincam simulate``-style scenes (seeds ``5000 + s``; 8-23 people, 1-3 tags drawn per
scene; true geometry, noise tuned on their walk as ``identification.py`` does). Each
scene is run once per mode (``RunConfig(matcher="model")``); the sweep re-decides from
the run's own outputs: a row is revealed at threshold ``p`` iff its ``confidence`` (the
carrier posterior of its ``likely_tag_id``) is at least ``p`` and no row check masked it
(``box_ambiguous``, ``row_outlier``); the paper's program is re-solved on the run's tag
tracks and tracklets per ``c_th`` (``optincam.matching.paper``).

Writes ``docs/tradeoff.png`` (``--png``) and prints, per method and setting, pooled
recall and wrong-person share and the worst scene's share, ending with ``name: value``
lines::

    .venv/bin/python benchmarks/tradeoff.py [--sim 6] [--calibration oracle|self]
        [--png docs/tradeoff.png] [--json out.json] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from optincam.config import RunConfig
from optincam.evaluation.metrics import evaluate_identities
from optincam.io.calibration import Calibration
from optincam.io.tables import GroundTruth, Identities
from optincam.matching.paper import match_paper
from optincam.pipeline import run_recording

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "validation_crowds"
POSTERIORS = (0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999)
C_THS = (0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 5.0)
#: Mask reasons that the posterior threshold does not decide.
ROW_CHECKS = ("box_ambiguous", "row_outlier", "no_tag_data", "no_calibration")


def at_threshold(ids: Identities, p: float) -> Identities:
    """The identities as the model would decide them with ``reveal_posterior = p``."""
    reason = np.asarray(ids.extra["mask_reason"]).astype(str)
    likely = np.asarray(ids.extra["likely_tag_id"]).astype(str)
    ok = (ids.confidence >= p) & ~np.isin(reason, ROW_CHECKS) & (likely != "")
    return replace(ids, tag_id=np.where(ok, likely, ""))


def _score(ids: Identities, gt: GroundTruth) -> tuple[int, int, int, int]:
    ev = evaluate_identities(ids, gt)
    c = ev["counts"]
    return (c["correct"], c["opt_in_person_frames"], c["revealed_boxes"],
            c["misidentified_other_person"] + c["misidentified_no_person"])


def scene_sweep(args: tuple) -> dict:
    """All sweeps of one scene: ``{method: {setting: (correct, carriers, revealed,
    wrong)}}``."""
    kind, name, tmp, calibration, data = args
    data = Path(data)
    with tempfile.TemporaryDirectory(dir=tmp) as work:
        work = Path(work)
        if kind == "validation":
            rec = data / name / "eval"
            cal_path = data / name / "oracle_calibration.json"
            if calibration == "self":
                from optincam.calibration.calibrate import calibrate_recording

                cal_path = work / "calibration.json"
                try:
                    calibrate_recording(data / name / "calib", cal_path)
                except ValueError as e:
                    return {"scene": name, "failed": str(e)}
        else:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from identification import prepare_scene

            seed = int(name.split("_")[1])
            r = np.random.default_rng(seed)
            n_people, n_tags = int(r.integers(8, 24)), int(r.integers(1, 4))
            rec = work / "rec"
            prepare_scene(n_people, n_tags, seed, 60.0, rec)
            cal_path = rec / "calibration.json"
        gt = GroundTruth.from_csv(rec / "gt.csv")
        out: dict = {"scene": name}
        for mode, online, delay in (("offline", False, 0.0), ("online_1", True, 1.0)):
            rc = RunConfig(matcher="model")
            rc = replace(rc, online=replace(rc.online, delay_s=delay))
            res = run_recording(rec, cal_path, work / mode, online=online, config=rc,
                                write_video=False)
            out[f"model_{mode}"] = {p: _score(at_threshold(res.identities, p), gt)
                                    for p in POSTERIORS}
            if not online:
                cal = Calibration.from_json(cal_path)
                out["paper_offline"] = {
                    c: _score(match_paper(res.tag_tracks, res.tracklets,
                                          replace(cal.matching, c_th=c)), gt)
                    for c in C_THS}
        return out


def summarise(results: list[dict]) -> dict:
    """Per method and setting: pooled recall and wrong share, worst scene's share."""
    table: dict = {}
    ok = [r for r in results if "failed" not in r]
    for method in ("model_offline", "model_online_1", "paper_offline"):
        table[method] = {}
        for setting in ok[0][method]:
            rows = np.array([r[method][setting] for r in ok], float)
            correct, carriers, revealed, wrong = rows.sum(0)
            per = np.where(rows[:, 2] > 0, rows[:, 3] / np.maximum(rows[:, 2], 1), 0.0)
            table[method][setting] = {
                "recall": correct / max(carriers, 1), "wrong": wrong / max(revealed, 1),
                "worst_wrong": float(per.max()),
                "mean_recall": float(np.mean(rows[:, 0] / np.maximum(rows[:, 1], 1)))}
    return table


def plot(tables: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(tables), figsize=(6 * len(tables), 4.5), squeeze=False)
    styles = {"model_offline": ("C0", "o", "model offline (reveal_posterior)"),
              "model_online_1": ("C1", "s", "model online, delay 1 s"),
              "paper_offline": ("C3", "^", "paper's program offline (c_th)")}
    for ax, (title, table) in zip(axes[0], tables.items(), strict=True):
        for method, vals in table.items():
            c, m, label = styles[method]
            x = [100 * v["wrong"] for v in vals.values()]
            y = [v["recall"] for v in vals.values()]
            ax.plot(x, y, marker=m, color=c, label=label)
            for s, xi, yi in zip(vals, x, y, strict=True):
                if s in (0.9, 0.99, 0.999, 1.0, 1.5, 3.0):
                    ax.annotate(f"{s:g}", (xi, yi), fontsize=7, xytext=(3, 3),
                                textcoords="offset points")
        ax.axvline(1.0, color="grey", ls="--", lw=0.8)
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_xlim(left=0.0)
        ax.set_xlabel("wrong person among revealed boxes (%)")
        ax.set_ylabel("recall (carrier boxes shown with their tag)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=DATA)
    p.add_argument("--sim", type=int, default=6, help="simulated scenes (default 6)")
    p.add_argument("--calibration", choices=("oracle", "self"), default="oracle")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--png", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--replot", type=Path, default=None,
                   help="only redraw --png from a --json file written earlier")
    a = p.parse_args(argv)
    if a.replot:
        saved = json.loads(a.replot.read_text())["tables"]
        tables = {t: {m: {float(k): v for k, v in vals.items()} for m, vals in tab.items()}
                  for t, tab in saved.items()}
        plot(tables, a.png or Path("tradeoff.png"))
        return 0
    jobs = []
    if a.data.is_dir():
        jobs += [("validation", n.name, a.calibration) for n in sorted(a.data.iterdir())
                 if (n / "eval").is_dir()]
    jobs += [("sim", f"sim_{5000 + s}", None) for s in range(a.sim)]
    with tempfile.TemporaryDirectory() as tmp:
        jobs = [(k, n, tmp, c, str(a.data)) for k, n, c in jobs]
        if a.workers > 1:
            from multiprocessing import get_context

            with get_context("spawn").Pool(a.workers) as pool:
                results = pool.map(scene_sweep, jobs, chunksize=1)
        else:
            results = [scene_sweep(j) for j in jobs]
    groups = {"validation_crowds": [r for r in results if not r["scene"].startswith("sim")],
              "optincam simulate": [r for r in results if r["scene"].startswith("sim")]}
    tables = {k: summarise(v) for k, v in groups.items() if any("failed" not in r for r in v)}
    lines = []
    for title, table in tables.items():
        print(f"== {title}")
        for method, vals in table.items():
            for s, v in vals.items():
                print(f"{method:<16} {s:>6g}  recall {v['recall']:.3f}  wrong {v['wrong']:.2%}"
                      f"  worst scene {v['worst_wrong']:.2%}")
        key = "val" if title.startswith("val") else "sim"
        for method in table:
            best = [v["recall"] for v in table[method].values() if v["worst_wrong"] <= 0.02
                    and v["wrong"] <= 0.01]
            lines.append(f"{key}_{method}_best_recall_at_1pct: "
                         f"{max(best) if best else 0.0:.4f}")
    failed = [r["scene"] for r in results if "failed" in r]
    lines.append(f"calibration_failed: {len(failed)}")
    if a.png:
        plot(tables, a.png)
    if a.json:
        a.json.write_text(json.dumps({"tables": tables, "failed": failed}, indent=1,
                                     default=str))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
