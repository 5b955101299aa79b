"""Plots and a JSON file of an evaluation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from optincam.io.csvio import write_text_atomic


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out[k] = _jsonable(v)
        elif isinstance(v, np.ndarray):
            continue  # raw error arrays go to the plots, not the JSON
        elif isinstance(v, float) and not np.isfinite(v):
            out[k] = None
        else:
            out[k] = v
    return out


def write_evaluation(result: dict, out_dir: str | Path) -> dict[str, Path]:
    """Write ``evaluation.json`` and ``evaluation.png`` into ``out_dir``.

    Returns:
        The files written, by kind.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {"json": write_text_atomic(out_dir / "evaluation.json",
                                       json.dumps(_jsonable(result), indent=2) + "\n")}
    ident = result["identification"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    tags = list(ident["per_tag"])
    axes[0].bar(tags, [ident["per_tag"][t]["recall"] for t in tags], color="tab:green")
    axes[0].set_ylim(0, 1)
    axes[0].set_title(f"recall per tag (all: {ident['recall']:.3f})")
    axes[0].axhline(0.9, color="grey", lw=0.8, ls="--")
    for ax, key, title in ((axes[1], "tag_tracks", "tag track error"),
                           (axes[2], "ground_positions", "ground position error")):
        errs = result.get(key, {}).get("errors_m")
        if errs is not None and len(errs):
            ax.hist(np.clip(errs, 0, 2.0), bins=40, color="tab:blue")
            ax.set_title(f"{title} (median {np.median(errs):.3f} m)")
            ax.set_xlabel("m (clipped at 2)")
        else:
            ax.set_title(f"{title}: no data")
    title = (f"misidentification {ident['misidentification_rate']:.3%}, "
             f"leak rate {ident['leak_rate']:.3%}")
    px = result.get("pixels")
    if px is not None:
        title += (f"; pixels: bystanders shown {px['leak_pixel_share']:.3%}, carriers "
                  f"shown {px['carrier_pixel_share']:.1%}, leaked people "
                  f"{len(px['people_leaked'])} ({len(px['people_leaked_by_masking'])} by "
                  "masking)")
    fig.suptitle(title)
    fig.tight_layout()
    png = out_dir / "evaluation.png"
    fig.savefig(png, dpi=90)
    plt.close(fig)
    files["png"] = png
    return files
