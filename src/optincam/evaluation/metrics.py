"""Identification, privacy and localisation metrics.

Definitions (the paper's, Sec. V-C, made precise):

- Boxes of a run (``identities.csv``) are matched to ground-truth people frame by frame by
  optimal assignment on IoU (at least ``iou_threshold``). Where the run's tracklets and the
  ground truth both have a head box (and the head is at least half visible), the head
  boxes' IoU counts too (the larger of the two): in a crowd most people are seen by their
  head alone, and a person box made from a head covers the whole body while the
  ground-truth box covers only its visible part, so person boxes alone would call many
  correct boxes "nobody".
- **Recall**: over the frames where an opt-in person (a ground-truth person with a tag)
  appears, the fraction where the box matched to them is revealed with *their* tag.
- **Misidentification rate**: over revealed boxes, the fraction whose matched person is not
  the carrier of the revealed tag (someone else, or nobody).
- **Leak rate**: over the frames where a non-consenting person (no tag) appears, the
  fraction where at least ``leak_coverage`` of their *visible* box lies inside the revealed
  pixels. Boxes stand in for pixels: a person's visible region is their ground-truth box
  less the boxes of people nearer to the camera (box bottom lower in the image); the
  revealed pixels are those the default :class:`~optincam.masking.masker.BoxMasker`
  reveals: dilated revealed boxes, less the (slightly dilated) boxes of masked people in
  front of each of them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from optincam.geometry.boxes import box_iou
from optincam.io.tables import GroundTruth, Identities, TagTracks, Tracklets


@dataclass(frozen=True)
class EvaluationConfig:
    """Evaluation settings.

    Attributes:
        iou_threshold: Least IoU for a run box to be matched to a ground-truth box.
        match_heads: Where the run's tracklets and the ground truth have head boxes, a
            head-box IoU also matches (:func:`match_boxes_per_frame`).
        leak_coverage: Least covered fraction of a non-consenting person's box for a leak.
        dilate_frac: Dilation of revealed boxes (fraction of box size per side), as masked.
        dilate_px: Extra dilation in pixels per side.
        hide_occluders: Masked people in front of a revealed one stay hidden (as masked).
        occluder_dilate_px: Their boxes' dilation.
        loose_iou: A revealed box that matches no one but overlaps its tag's carrier's
            box in that frame at least this much counts in
            ``misidentified_no_person_on_carrier`` (the carrier, boxed loosely).
    """

    iou_threshold: float = 0.5
    match_heads: bool = True
    leak_coverage: float = 0.5
    dilate_frac: float = 0.05
    dilate_px: float = 4.0
    hide_occluders: bool = True
    occluder_dilate_px: float = 2.0
    loose_iou: float = 0.3


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes ``a`` (N, 4) against ``b`` (M, 4) -> (N, M)."""
    return box_iou(a, b)


def match_boxes_per_frame(frames_a: np.ndarray, boxes_a: np.ndarray, frames_b: np.ndarray,
                          boxes_b: np.ndarray, iou_threshold: float = 0.5,
                          heads_a: np.ndarray | None = None, heads_b: np.ndarray | None = None
                          ) -> np.ndarray:
    """Optimal one-to-one IoU matching, frame by frame.

    With head boxes on both sides, a pair's overlap is the larger of its person-box IoU
    and its head-box IoU (where both heads are known): in a crowd most people are seen by
    their head alone, and a person box synthesised from a head covers the whole body
    while a ground-truth box covers its visible part only.

    Args:
        frames_a: (N,) frame of each box of ``a``.
        boxes_a: (N, 4) boxes.
        frames_b: (M,) frame of each box of ``b``.
        boxes_b: (M, 4) boxes.
        iou_threshold: Least IoU of a match.
        heads_a: (N, 4) head boxes of ``a`` (NaN rows: none), or None.
        heads_b: (M, 4) head boxes of ``b`` (NaN rows: none), or None.

    Returns:
        (N,) index into ``b`` of each ``a`` box's match, -1 where unmatched.
    """
    use_heads = heads_a is not None and heads_b is not None
    out = np.full(len(frames_a), -1, dtype=np.int64)
    if len(frames_a) == 0 or len(frames_b) == 0:
        return out
    order_b = np.argsort(frames_b, kind="stable")
    fb = frames_b[order_b]
    for f in np.unique(frames_a):
        ia = np.flatnonzero(frames_a == f)
        lo, hi = np.searchsorted(fb, f), np.searchsorted(fb, f, side="right")
        if hi == lo:
            continue
        ib = order_b[lo:hi]
        iou = iou_matrix(boxes_a[ia], boxes_b[ib])
        if use_heads:
            ha, hb = heads_a[ia], heads_b[ib]  # type: ignore[index]
            oka, okb = np.isfinite(ha).all(1), np.isfinite(hb).all(1)
            if oka.any() and okb.any():
                hi_ = np.zeros_like(iou)
                hi_[np.ix_(oka, okb)] = iou_matrix(ha[oka], hb[okb])
                iou = np.maximum(iou, hi_)
        r, c = linear_sum_assignment(-iou)
        ok = iou[r, c] >= iou_threshold
        out[ia[r[ok]]] = ib[c[ok]]
    return out


def _dilate(xyxy: np.ndarray, frac: float, px: float) -> np.ndarray:
    wh = xyxy[:, 2:] - xyxy[:, :2]
    pad = wh * frac + px
    return np.concatenate([xyxy[:, :2] - pad, xyxy[:, 2:] + pad], axis=1)


def _grid(box: np.ndarray, n: int = 16) -> np.ndarray:
    xs = np.linspace(box[0], box[2], n)
    ys = np.linspace(box[1], box[3], n)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _inside(pts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, K) bool: point p inside box k."""
    px, py = pts[:, :1], pts[:, 1:]
    return ((px >= boxes[:, 0]) & (px <= boxes[:, 2]) & (py >= boxes[:, 1])
            & (py <= boxes[:, 3]))


def _leak_coverage(box: np.ndarray, nearer: np.ndarray, revealed: np.ndarray,
                   revealed_raw: np.ndarray, hidden: np.ndarray, hidden_raw: np.ndarray
                   ) -> float:
    """Fraction of the visible part of ``box`` (4,) that is revealed.

    Args:
        box: The person's ground-truth box.
        nearer: (N, 4) ground-truth boxes of people nearer to the camera (they hide it).
        revealed: (R, 4) dilated revealed boxes; ``revealed_raw`` (R, 4) the same undilated.
        hidden: (K, 4) dilated boxes of the masked identities of the frame; ``hidden_raw``
            (K, 4) the same undilated (their bottoms order them in depth).
    """
    pts = _grid(box)
    if len(nearer):
        pts = pts[~_inside(pts, nearer).any(axis=1)]
    if len(pts) == 0 or len(revealed) == 0:
        return 0.0
    in_rev = _inside(pts, revealed)  # (P, R)
    if len(hidden):
        front = hidden_raw[None, :, 3] > revealed_raw[:, None, 3]  # (R, K): k in front of r
        cut = _inside(pts, hidden).astype(np.int32) @ front.T.astype(np.int32) > 0  # (P, R)
        in_rev &= ~cut
    return float(in_rev.any(axis=1).mean())


def gt_head_boxes(gt: GroundTruth, min_visible: float = 0.5) -> np.ndarray | None:
    """(N, 4) ground-truth head boxes (extra columns ``head_x1`` ...; NaN rows where the
    head is less than ``min_visible`` visible, column ``head_visible``), or None."""
    keys = ("head_x1", "head_y1", "head_x2", "head_y2")
    if not all(k in gt.extra for k in keys):
        return None
    h = np.column_stack([np.asarray(gt.extra[k], float) for k in keys])
    if "head_visible" in gt.extra:
        vis = np.asarray(gt.extra["head_visible"], float)
        h[~(vis >= min_visible)] = np.nan
    return h


def identity_head_boxes(identities: Identities, tracklets: Tracklets) -> np.ndarray:
    """(N, 4) the head box of each identity row, from the tracklet row of the same frame and
    track (NaN where none)."""
    out = np.full((len(identities), 4), np.nan)
    if len(tracklets) == 0 or len(identities) == 0:
        return out
    key_t = tracklets.frame.astype(np.int64) * (1 << 32) + tracklets.track_id.astype(np.int64)
    key_i = identities.frame.astype(np.int64) * (1 << 32) + identities.track_id.astype(np.int64)
    order = np.argsort(key_t, kind="stable")
    pos = np.clip(np.searchsorted(key_t[order], key_i), 0, len(order) - 1)
    hit = key_t[order][pos] == key_i
    out[hit] = tracklets.head_xyxy[order[pos[hit]]]
    return out


def evaluate_identities(identities: Identities, gt: GroundTruth,
                        config: EvaluationConfig = EvaluationConfig(),
                        tracklets: Tracklets | None = None) -> dict:
    """Recall, misidentification and leak figures of a run against ground truth.

    Args:
        identities: The run's identities.
        gt: Ground truth of the same recording.
        config: Evaluation settings.
        tracklets: The run's tracklets: their head boxes then also match identity rows
            to ground-truth people (see :func:`match_boxes_per_frame`) where the ground
            truth has head boxes.

    Returns:
        A JSON-ready dict with overall figures, per-tag recall and counts.
        ``recall_ceiling`` is the share of the carriers' ground-truth boxes that some
        identity row matches, revealed or not (``counts["opt_in_person_frames_tracked"]``):
        the most any matcher could reach on these rows (a carrier's box that no tracked
        row covers is lost to every decision). ``carrier_frames_by_outcome`` says where
        each carrier's ground-truth box went: ``correct``, ``untracked`` (no row),
        ``other_tag`` (its row shows another tag) or ``masked:<reason>`` (its row is
        masked; the identities' ``mask_reason``, ``masked`` where they have none).
    """
    heads_gt = gt_head_boxes(gt) if config.match_heads else None
    heads_id = identity_head_boxes(identities, tracklets) \
        if tracklets is not None and heads_gt is not None else None
    match = match_boxes_per_frame(gt.frame, gt.xyxy, identities.frame, identities.xyxy,
                                  config.iou_threshold, heads_gt, heads_id)
    carrier = gt.tag_id != ""
    got_tag = np.where(match >= 0, identities.tag_id[np.clip(match, 0, None)], "")
    correct = carrier & (match >= 0) & (got_tag == gt.tag_id)
    per_tag = {}
    for tag in sorted(set(gt.tag_id[carrier].tolist())):
        m = gt.tag_id == tag
        per_tag[tag] = {"frames": int(m.sum()), "recall": float(correct[m].mean())}

    # Misidentifications: revealed boxes that are not their tag's carrier.
    rev = identities.revealed
    back = np.full(len(identities), -1, dtype=np.int64)
    back[match[match >= 0]] = np.flatnonzero(match >= 0)
    rev_idx = np.flatnonzero(rev)
    matched_gt = back[rev_idx]
    ok = (matched_gt >= 0) & (gt.tag_id[np.clip(matched_gt, 0, None)]
                              == identities.tag_id[rev_idx])
    n_rev = len(rev_idx)
    mis_other = int(((matched_gt >= 0) & ~ok).sum())
    mis_nobody = int((matched_gt < 0).sum())
    # of those, boxes on their own carrier but drawn loosely (below iou_threshold)
    on_carrier = 0
    for r in rev_idx[matched_gt < 0].tolist():
        g = np.flatnonzero((gt.frame == identities.frame[r])
                           & (gt.tag_id == identities.tag_id[r]))
        if len(g) and iou_matrix(identities.xyxy[r:r + 1], gt.xyxy[g]).max() \
                >= config.loose_iou:
            on_carrier += 1

    # Leaks: the visible parts of non-consenting people inside the revealed pixels.
    leaked = np.zeros(len(gt), bool)
    coverage = np.zeros(len(gt))
    rev_frames = identities.frame[rev]
    rev_raw = identities.xyxy[rev]
    rev_boxes = _dilate(rev_raw, config.dilate_frac, config.dilate_px)
    hid_frames = identities.frame[~rev]
    hid_raw = identities.xyxy[~rev] if config.hide_occluders else np.zeros((0, 4))
    hid_frames = hid_frames if config.hide_occluders else np.zeros(0, np.int64)
    hid_boxes = _dilate(hid_raw, 0.0, config.occluder_dilate_px)
    for i in np.flatnonzero(~carrier & np.isin(gt.frame, rev_frames)):
        f = gt.frame[i]
        same = np.flatnonzero((gt.frame == f) & (gt.xyxy[:, 3] > gt.xyxy[i, 3]))
        rf = rev_frames == f
        hf = hid_frames == f
        coverage[i] = _leak_coverage(gt.xyxy[i], gt.xyxy[same], rev_boxes[rf], rev_raw[rf],
                                     hid_boxes[hf], hid_raw[hf])
        leaked[i] = coverage[i] >= config.leak_coverage
    non = ~carrier
    leaked_people = sorted(set(gt.person_id[leaked].tolist()))
    n_carrier = int(carrier.sum())
    tracked = carrier & (match >= 0)
    # where each carrier box went: correct, untracked, other_tag or masked:<reason>
    reason = identities.extra.get("mask_reason")
    why = np.full(len(gt), "", dtype=object)
    if reason is not None:
        why[tracked] = np.asarray(reason, dtype=object)[match[tracked]].astype(str)
    key = np.where(why != "", "masked:" + why.astype(str), "masked")
    key = np.where(got_tag != "", "other_tag", key)
    key = np.where(correct, "correct", np.where(match < 0, "untracked", key))
    names, counts = np.unique(key[carrier].astype(str), return_counts=True)
    return {
        "recall": float(correct.sum() / n_carrier) if n_carrier else float("nan"),
        "recall_ceiling": float(tracked.sum() / n_carrier) if n_carrier else float("nan"),
        "misidentification_rate": float((mis_other + mis_nobody) / n_rev) if n_rev else 0.0,
        "leak_rate": float(leaked[non].mean()) if non.any() else 0.0,
        "leak_mean_coverage": float(coverage[non].mean()) if non.any() else 0.0,
        "per_tag": per_tag,
        "carrier_frames_by_outcome": dict(zip(names.tolist(), counts.tolist(),
                                              strict=True)),
        "counts": {
            "gt_person_frames": len(gt), "opt_in_person_frames": n_carrier,
            "correct": int(correct.sum()), "revealed_boxes": n_rev,
            "misidentified_other_person": mis_other, "misidentified_no_person": mis_nobody,
            "misidentified_no_person_on_carrier": on_carrier,
            "non_consenting_person_frames": int(non.sum()), "leaked_person_frames":
                int(leaked.sum()), "leaked_people": leaked_people,
            "gt_boxes_tracked": int((match >= 0).sum()),
            "opt_in_person_frames_tracked": int(tracked.sum()),
        },
        "config": asdict(config),
    }


def evaluate_tag_tracks(tag_tracks: TagTracks, truth_t_s: np.ndarray, truth_tag_id: np.ndarray,
                        truth_xyz_m: np.ndarray) -> dict:
    """Ground-plane error of tag tracks against true tag positions.

    The track is interpolated (linearly, per tag) to the truth times inside its span.

    Returns:
        ``{"rmse_m", "median_m", "p95_m", "per_tag": {...}}``.
    """
    errs_all = []
    per_tag = {}
    tag_tracks = tag_tracks.with_state()
    for tag in sorted(set(np.asarray(truth_tag_id).tolist())):
        tr = tag_tracks.of_tag(tag)
        m = np.asarray(truth_tag_id) == tag
        t = np.asarray(truth_t_s)[m]
        if len(tr) < 2:
            per_tag[tag] = {"n": 0}
            continue
        inside = (t >= tr.t_s[0]) & (t <= tr.t_s[-1])
        est = np.column_stack([np.interp(t[inside], tr.t_s, tr.xyz_world_m[:, k])
                               for k in range(2)])
        e = np.linalg.norm(est - np.asarray(truth_xyz_m)[m][inside, :2], axis=1)
        errs_all.append(e)
        per_tag[tag] = {"n": int(len(e)), "rmse_m": float(np.sqrt(np.mean(e**2))),
                        "median_m": float(np.median(e))}
    e = np.concatenate(errs_all) if errs_all else np.zeros(0)
    if len(e) == 0:
        return {"rmse_m": float("nan"), "median_m": float("nan"), "p95_m": float("nan"),
                "per_tag": per_tag}
    return {"rmse_m": float(np.sqrt(np.mean(e**2))), "median_m": float(np.median(e)),
            "p95_m": float(np.percentile(e, 95)), "per_tag": per_tag, "errors_m": e}


def evaluate_ground_positions(tracklets: Tracklets, gt: GroundTruth,
                              iou_threshold: float = 0.5) -> dict:
    """Error of tracklets' ground positions against the matched people's true positions."""
    match = match_boxes_per_frame(tracklets.frame, tracklets.xyxy, gt.frame, gt.xyxy,
                                  iou_threshold)
    ok = (match >= 0) & np.isfinite(tracklets.xy_world_m).all(axis=1)
    e = np.linalg.norm(tracklets.xy_world_m[ok] - gt.xy_world_m[match[ok]], axis=1)
    out: dict = {"n": int(ok.sum()),
                 "median_m": float(np.median(e)) if len(e) else float("nan"),
                 "p90_m": float(np.percentile(e, 90)) if len(e) else float("nan"),
                 "by_method": {}}
    for method in ("head", "foot"):
        mm = tracklets.ground_method[ok] == method
        if mm.any():
            out["by_method"][method] = {"n": int(mm.sum()), "median_m": float(np.median(e[mm]))}
    out["errors_m"] = e
    return out


def evaluate_run(run_dir: str | Path, gt_path: str | Path,
                 config: EvaluationConfig = EvaluationConfig()) -> dict:
    """All figures for a run folder against ``gt.csv`` (and ``tags_gt.csv`` beside it, if
    present). Error arrays are returned under keys ending in ``errors_m`` for plotting.
    Where the recording beside ``gt.csv`` has ``person_ids/`` and the run ``masked.mp4``,
    ``"pixels"`` holds the pixel leaks of the opt-in video
    (:func:`optincam.evaluation.pixels.pixel_leaks`)."""
    run_dir, gt_path = Path(run_dir), Path(gt_path)
    gt = GroundTruth.from_csv(gt_path)
    identities = Identities.from_csv(run_dir / "identities.csv")
    tracklets_path = run_dir / "tracklets.csv"
    tracklets = Tracklets.from_csv(tracklets_path) if tracklets_path.is_file() else None
    result: dict = {"identification": evaluate_identities(identities, gt, config, tracklets)}
    if tracklets is not None:
        result["ground_positions"] = evaluate_ground_positions(
            tracklets, gt, config.iou_threshold)
    tags_gt = gt_path.parent / "tags_gt.csv"
    tracks_path = run_dir / "tag_tracks.csv"
    if tags_gt.is_file() and tracks_path.is_file():
        from optincam.io.csvio import Column, read_csv_columns

        tab = read_csv_columns(tags_gt, (Column("t_s"), Column("tag_id", "str"), Column("x_m"),
                                         Column("y_m"), Column("z_m")), what="tag truth")
        c = tab.columns
        result["tag_tracks"] = evaluate_tag_tracks(
            TagTracks.from_csv(tracks_path), c["t_s"], c["tag_id"],
            np.column_stack([c["x_m"], c["y_m"], c["z_m"]]))
    from optincam.evaluation.pixels import PERSON_IDS_DIR, pixel_leaks

    if (gt_path.parent / PERSON_IDS_DIR).is_dir() and (run_dir / "masked.mp4").is_file():
        result["pixels"] = pixel_leaks(run_dir, gt_path.parent)
    return result
