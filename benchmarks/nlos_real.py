"""NLoS detection on real DW1000 CIRs (Kolakowski 2018), evaluated with file-grouped splits.

Packets of one file (one anchor/tag placement) are strongly correlated, so no file is ever
in both training and test. Primary protocol: leave-one-file-out (30 folds; every training
fold holds both classes), pooled out-of-fold probabilities -> accuracy at threshold 0.5
and ROC AUC. Secondary: stratified 5-fold grouped CV (files of each class dealt round
robin over the folds), repeated over 5 random file assignments, mean reported.

Nothing is tuned on the test folds: the feature set (every feature of
``optincam.uwb.cir.cir_features``, fixed from physics before looking at results), the
LightGBM parameters (``DEFAULT_LGBM_PARAMS``, 200 rounds) and the 0.5 threshold are all
fixed a priori. The baseline uses the power features only (RSL, FSL, their difference).

Usage::

    python benchmarks/nlos_real.py [--data DIR] [--repeats 5]

Without ``--data`` the data set is looked for in the ``shared`` folder beside the repo; if
absent the script says so and exits 0 (skipped). An explicit ``--data`` that does not
exist exits 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import rankdata

from optincam.uwb.cir import load_kolakowski
from optincam.uwb.nlos import LightGbmNlosDetector, select_features

DEFAULT_DATA = (
    Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "uwb_cir_kolakowski2018"
)
POWER_FEATURES = ["rsl_dbm", "fsl_dbm", "rsl_minus_fsl_db"]


def roc_auc(labels: np.ndarray, scores: np.ndarray) -> float:
    """ROC AUC via the Mann-Whitney U statistic (ties count half).

    Args:
        labels: (N,) 0/1.
        scores: (N,) higher = more likely 1.

    Returns:
        AUC in [0, 1]; NaN if a class is absent.
    """
    y = np.asarray(labels).astype(bool)
    n1, n0 = int(y.sum()), int((~y).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    ranks = rankdata(scores)
    return float((ranks[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def stratified_group_folds(
    groups: np.ndarray, labels: np.ndarray, k: int, rng: np.random.Generator
) -> np.ndarray:
    """Fold index per sample: groups of each class dealt round-robin over k folds.

    Args:
        groups: (N,) group id per sample.
        labels: (N,) 0/1 per sample (a group's class is its majority label).
        k: Number of folds.
        rng: Shuffles the groups within each class and the starting fold.

    Returns:
        (N,) int fold index in [0, k).
    """
    uniq, inverse = np.unique(groups, return_inverse=True)
    group_label = np.bincount(inverse, weights=labels) / np.bincount(inverse) >= 0.5
    group_fold = np.empty(uniq.size, dtype=np.int64)
    start = int(rng.integers(k))
    for cls in (False, True):
        members = rng.permutation(np.flatnonzero(group_label == cls))
        group_fold[members] = (start + np.arange(members.size)) % k
        start = (start + members.size) % k
    return group_fold[inverse]


def out_of_fold(
    x: np.ndarray, y: np.ndarray, folds: np.ndarray, names: list[str], seed: int
) -> np.ndarray:
    """Pooled out-of-fold NLoS probabilities, one detector per fold.

    Args:
        x: (N, F) features.
        y: (N,) 0/1 labels.
        folds: (N,) fold id per sample (test fold = one id).
        names: F feature names.
        seed: Seeds the per-fold LightGBM rngs.

    Returns:
        (N,) probabilities.
    """
    oof = np.full(y.shape[0], np.nan)
    rng = np.random.default_rng(seed)
    for fold in np.unique(folds):
        test = folds == fold
        det = LightGbmNlosDetector().fit(x[~test], y[~test], names, rng=rng)
        oof[test] = det.predict_proba(x[test])
    return oof


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=None, help="data set folder")
    parser.add_argument("--repeats", type=int, default=5, help="repeats of the 5-fold CV")
    args = parser.parse_args(argv)
    data = (args.data if args.data is not None else DEFAULT_DATA).resolve()
    if not (data / "labels.csv").is_file():
        print(f"nlos_real: data set not found: {data} (no labels.csv); "
              "pass --data DIR pointing at uwb_cir_kolakowski2018", file=sys.stderr)
        return 2 if args.data is not None else 0

    t0 = time.perf_counter()
    columns, y, groups = load_kolakowski(data)
    t_load = time.perf_counter() - t0
    names = list(columns)
    x_all, _ = select_features(columns, names)
    x_pow, _ = select_features(columns, POWER_FEATURES)
    files = np.unique(groups)
    print(f"data: {data}")
    print(f"loaded {y.size} packets from {files.size} files "
          f"({int(y.sum())} NLoS, {np.unique(groups[y == 1]).size} NLoS files) "
          f"in {t_load:.1f} s; {len(names)} features")

    # Primary: leave-one-file-out.
    oof_all = out_of_fold(x_all, y, groups, names, seed=0)
    oof_pow = out_of_fold(x_pow, y, groups, POWER_FEATURES, seed=0)
    acc_all = float(np.mean((oof_all >= 0.5) == y))
    acc_pow = float(np.mean((oof_pow >= 0.5) == y))
    auc_all, auc_pow = roc_auc(y, oof_all), roc_auc(y, oof_pow)

    print("\nleave-one-file-out, per-file accuracy (all features | power only):")
    for f in files:
        m = groups == f
        print(f"  file {f:>3d} {'NLoS' if y[m][0] else 'LoS ':4s} n={m.sum():4d}  "
              f"{np.mean((oof_all[m] >= 0.5) == y[m]):.2f} | "
              f"{np.mean((oof_pow[m] >= 0.5) == y[m]):.2f}")

    # Secondary: stratified grouped 5-fold, repeated.
    res = []
    for rep in range(args.repeats):
        folds = stratified_group_folds(groups, y, 5, np.random.default_rng(1000 + rep))
        p_all = out_of_fold(x_all, y, folds, names, seed=rep)
        p_pow = out_of_fold(x_pow, y, folds, POWER_FEATURES, seed=rep)
        res.append((np.mean((p_all >= 0.5) == y), roc_auc(y, p_all),
                    np.mean((p_pow >= 0.5) == y), roc_auc(y, p_pow)))
    r = np.array(res) if res else np.full((1, 4), np.nan)
    print(f"\nstratified grouped 5-fold x{args.repeats} (mean [min, max]):")
    for label, col in (("accuracy", 0), ("auc", 1), ("power accuracy", 2), ("power auc", 3)):
        print(f"  {label:15s} {r[:, col].mean():.3f} [{r[:, col].min():.3f}, "
              f"{r[:, col].max():.3f}]")

    # Which features the detector relies on (all data; informational, no selection).
    full = LightGbmNlosDetector().fit(x_all, y, names, rng=np.random.default_rng(0))
    gain = full.feature_importance()
    total = sum(gain.values()) or 1.0
    print("\nfeature gain share (detector trained on all files):")
    for name, g in sorted(gain.items(), key=lambda kv: -kv[1]):
        print(f"  {name:24s} {g / total:.3f}")

    print()
    print(f"n_packets: {y.size}")
    print(f"n_files: {files.size}")
    print(f"baseline_power_grouped_accuracy: {acc_pow:.3f}")
    print(f"baseline_power_grouped_auc: {auc_pow:.3f}")
    print(f"grouped5_accuracy_mean: {r[:, 0].mean():.3f}")
    print(f"grouped5_auc_mean: {r[:, 1].mean():.3f}")
    print(f"grouped_accuracy: {acc_all:.3f}")
    print(f"grouped_auc: {auc_all:.3f}")
    print(f"seconds: {time.perf_counter() - t0:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
