"""Multi-object tracking metrics: detection P/R/F1, CLEAR-MOT (MOTA, MOTP) and IDF1.

Written for numpy 2 (``motmetrics`` breaks on it). Conventions follow the MOTChallenge
evaluation (TrackEval):

- Boxes match when IoU >= ``iou_threshold`` (0.5).
- CLEAR-MOT, per frame: a ground-truth object keeps the track it was matched to in the
  previous frame if their IoU still passes the threshold (such pairs win the assignment);
  the rest is a maximum-IoU assignment (Hungarian). An identity switch is counted when a
  ground-truth object is matched to a different track than at its last match.
  ``MOTA = 1 - (FN + FP + IDSW) / num_gt``; ``MOTP`` = mean IoU of the matches.
- IDF1: the one-to-one ground-truth-id <-> track-id assignment maximising the number of
  frames in which the pair matches (IDTP); ``IDF1 = 2 IDTP / (num_gt + num_pred)``.
- Ignore regions: predictions that match no ground truth but overlap an ignored box
  (e.g. MOT gt flag 0) with IoU >= threshold are dropped before counting (not FP).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from optincam.geometry.boxes import box_iou


@dataclass(frozen=True)
class BoxSequence:
    """Boxes over a sequence, one row per box.

    Attributes:
        frame: (N,) frame index.
        obj_id: (N,) object / track id (int).
        xyxy: (N, 4) boxes.
    """

    frame: np.ndarray
    obj_id: np.ndarray
    xyxy: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", np.asarray(self.frame, np.int64).reshape(-1))
        object.__setattr__(self, "obj_id", np.asarray(self.obj_id, np.int64).reshape(-1))
        object.__setattr__(self, "xyxy", np.asarray(self.xyxy, float).reshape(-1, 4))
        if not len(self.frame) == len(self.obj_id) == len(self.xyxy):
            raise ValueError("frame, obj_id and xyxy must have the same length")

    def __len__(self) -> int:
        return len(self.frame)


def _by_frame(frames: np.ndarray) -> dict[int, np.ndarray]:
    if len(frames) == 0:
        return {}
    order = np.argsort(frames, kind="stable")
    f = frames[order]
    uniq, start = np.unique(f, return_index=True)
    ends = np.append(start[1:], len(f))
    return {int(u): order[s:e] for u, s, e in zip(uniq, start, ends, strict=True)}


def _match_frame(iou: np.ndarray, threshold: float, bonus: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Maximum-score one-to-one matching among pairs with IoU >= threshold."""
    if iou.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    ok = iou >= threshold - 1e-12
    score = np.where(ok, iou, 0.0)
    if bonus is not None:
        score = score + np.where(ok & bonus, 1000.0, 0.0)
    r, c = linear_sum_assignment(score, maximize=True)
    keep = ok[r, c]
    return r[keep], c[keep]


def _drop_ignored(pred_idx: np.ndarray, pred: BoxSequence, ign_idx: np.ndarray | None,
                  ignore: BoxSequence | None, matched_pred: np.ndarray,
                  threshold: float) -> np.ndarray:
    """(P,) bool over the frame's predictions: unmatched ones overlapping an ignored box."""
    drop = np.zeros(len(pred_idx), bool)
    if ignore is None or ign_idx is None or len(ign_idx) == 0 or len(pred_idx) == 0:
        return drop
    free = np.ones(len(pred_idx), bool)
    free[matched_pred] = False
    if not free.any():
        return drop
    iou = box_iou(pred.xyxy[pred_idx[free]], ignore.xyxy[ign_idx])
    r, _ = _match_frame(iou, threshold)
    drop[np.flatnonzero(free)[r]] = True
    return drop


def detection_scores(gt: BoxSequence, pred: BoxSequence, iou_threshold: float = 0.5,
                     ignore: BoxSequence | None = None) -> dict[str, float]:
    """Per-frame one-to-one matching of predicted to ground-truth boxes (ids unused).

    Args:
        gt: Ground-truth boxes.
        pred: Predicted boxes.
        iou_threshold: Match threshold.
        ignore: Boxes whose unmatched detections count neither as TP nor FP.

    Returns:
        ``tp``, ``fp``, ``fn``, ``precision``, ``recall``, ``f1``.
    """
    g_by, p_by = _by_frame(gt.frame), _by_frame(pred.frame)
    i_by = _by_frame(ignore.frame) if ignore is not None else {}
    tp = fp = fn = 0
    for f in sorted(set(g_by) | set(p_by)):
        gi = g_by.get(f, np.zeros(0, np.int64))
        pi = p_by.get(f, np.zeros(0, np.int64))
        r, c = _match_frame(box_iou(gt.xyxy[gi], pred.xyxy[pi]), iou_threshold)
        drop = _drop_ignored(pi, pred, i_by.get(f), ignore, c, iou_threshold)
        tp += len(r)
        fn += len(gi) - len(r)
        fp += len(pi) - len(c) - int(drop.sum())
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"tp": tp, "fp": fp, "fn": fn, "precision": prec, "recall": rec, "f1": f1}


def clear_mot(gt: BoxSequence, pred: BoxSequence, iou_threshold: float = 0.5,
              ignore: BoxSequence | None = None) -> dict[str, float]:
    """CLEAR-MOT metrics.

    Args:
        gt: Ground truth with object ids.
        pred: Tracker output with track ids.
        iou_threshold: Match threshold.
        ignore: Ignored boxes (see module docstring).

    Returns:
        ``mota``, ``motp``, ``tp`` (matches), ``fp``, ``fn``, ``idsw``, ``num_gt``,
        ``num_pred`` (after dropping ignored), ``mostly_tracked``, ``mostly_lost``
        (ground-truth ids tracked >= 80 % / <= 20 % of their frames), ``frag``.
    """
    g_by, p_by = _by_frame(gt.frame), _by_frame(pred.frame)
    i_by = _by_frame(ignore.frame) if ignore is not None else {}
    last_match: dict[int, int] = {}  # gt id -> track id at its last match
    prev_pairs: set[tuple[int, int]] = set()  # (gt id, track id) matched in previous frame
    tp = fp = fn = idsw = 0
    iou_sum = 0.0
    num_pred = 0
    gt_frames: dict[int, int] = {}
    gt_hits: dict[int, int] = {}
    tracked_prev: dict[int, bool] = {}
    frag = 0
    for f in sorted(set(g_by) | set(p_by)):
        gi = g_by.get(f, np.zeros(0, np.int64))
        pi = p_by.get(f, np.zeros(0, np.int64))
        gid, pid = gt.obj_id[gi], pred.obj_id[pi]
        iou = box_iou(gt.xyxy[gi], pred.xyxy[pi])
        bonus = None
        if prev_pairs and iou.size:
            bonus = np.array([[(int(a), int(b)) in prev_pairs for b in pid] for a in gid],
                             dtype=bool).reshape(iou.shape)
        r, c = _match_frame(iou, iou_threshold, bonus)
        drop = _drop_ignored(pi, pred, i_by.get(f), ignore, c, iou_threshold)
        num_pred += len(pi) - int(drop.sum())
        tp += len(r)
        fn += len(gi) - len(r)
        fp += len(pi) - len(c) - int(drop.sum())
        iou_sum += float(iou[r, c].sum()) if len(r) else 0.0
        pairs = set()
        matched_g = set()
        for a, b in zip(gid[r].tolist(), pid[c].tolist(), strict=True):
            if a in last_match and last_match[a] != b:
                idsw += 1
            last_match[a] = b
            pairs.add((a, b))
            matched_g.add(a)
        for a in gid.tolist():
            gt_frames[a] = gt_frames.get(a, 0) + 1
            hit = a in matched_g
            gt_hits[a] = gt_hits.get(a, 0) + int(hit)
            if hit and a in tracked_prev and not tracked_prev[a]:
                frag += 1
            if hit or a in tracked_prev:
                tracked_prev[a] = hit
        prev_pairs = pairs
    num_gt = len(gt)
    ratios = np.array([gt_hits[k] / gt_frames[k] for k in gt_frames]) if gt_frames else \
        np.zeros(0)
    return {
        "mota": 1.0 - (fn + fp + idsw) / num_gt if num_gt else float("nan"),
        "motp": iou_sum / tp if tp else float("nan"),
        "tp": tp, "fp": fp, "fn": fn, "idsw": idsw, "num_gt": num_gt, "num_pred": num_pred,
        "mostly_tracked": int((ratios >= 0.8).sum()), "mostly_lost": int((ratios <= 0.2).sum()),
        "frag": frag,
    }


def identity_scores(gt: BoxSequence, pred: BoxSequence, iou_threshold: float = 0.5,
                    ignore: BoxSequence | None = None) -> dict[str, float]:
    """IDF1, IDP, IDR (Ristani et al. 2016).

    Args:
        gt: Ground truth with object ids.
        pred: Tracker output with track ids.
        iou_threshold: Match threshold.
        ignore: Ignored boxes: predictions matching no ground truth in their frame but an
            ignored box are removed first.

    Returns:
        ``idf1``, ``idp``, ``idr``, ``idtp``, ``idfp``, ``idfn``.
    """
    g_by, p_by = _by_frame(gt.frame), _by_frame(pred.frame)
    i_by = _by_frame(ignore.frame) if ignore is not None else {}
    g_ids, g_inv = np.unique(gt.obj_id, return_inverse=True)
    p_ids, p_inv = np.unique(pred.obj_id, return_inverse=True)
    counts = np.zeros((len(g_ids), len(p_ids)))
    num_pred = 0
    for f in sorted(set(g_by) | set(p_by)):
        gi = g_by.get(f, np.zeros(0, np.int64))
        pi = p_by.get(f, np.zeros(0, np.int64))
        iou = box_iou(gt.xyxy[gi], pred.xyxy[pi])
        if ignore is not None:
            _, c = _match_frame(iou, iou_threshold)
            drop = _drop_ignored(pi, pred, i_by.get(f), ignore, c, iou_threshold)
            pi, iou = pi[~drop], iou[:, ~drop]
        num_pred += len(pi)
        ok = iou >= iou_threshold - 1e-12
        if ok.any():
            gg, pp = np.nonzero(ok)
            np.add.at(counts, (g_inv[gi[gg]], p_inv[pi[pp]]), 1.0)
    idtp = 0.0
    if counts.size:
        r, c = linear_sum_assignment(counts, maximize=True)
        idtp = float(counts[r, c].sum())
    num_gt = len(gt)
    idfn, idfp = num_gt - idtp, num_pred - idtp
    denom = num_gt + num_pred
    return {"idf1": 2 * idtp / denom if denom else float("nan"),
            "idp": idtp / num_pred if num_pred else float("nan"),
            "idr": idtp / num_gt if num_gt else float("nan"),
            "idtp": idtp, "idfp": idfp, "idfn": idfn}


def match_boxes_per_frame(gt: BoxSequence, pred: BoxSequence, iou_threshold: float = 0.5
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Row indices of matched (gt, pred) pairs, per frame, maximum IoU one-to-one.

    Returns:
        ``(gt_rows, pred_rows)``: (K,) each.
    """
    g_by, p_by = _by_frame(gt.frame), _by_frame(pred.frame)
    gr, pr = [], []
    for f in sorted(set(g_by) & set(p_by)):
        gi, pi = g_by[f], p_by[f]
        r, c = _match_frame(box_iou(gt.xyxy[gi], pred.xyxy[pi]), iou_threshold)
        gr.append(gi[r])
        pr.append(pi[c])
    if not gr:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(gr), np.concatenate(pr)
