"""The paper's trajectory matching as published (Sec. III-C, Eq. 2-5): a baseline.

Costs are the time-averaged Mahalanobis distances between each tag's filtered states and
each tracklet's ground positions over their common moments, leaving out the moments
whose tag covariance's largest eigenvalue exceeds ``u_th``; the binary program maximises
``sum x_ij / c_ij`` with one tag per tracklet, no two overlapping tracklets per tag and
no pair above ``c_th`` (solved exactly, :func:`~optincam.matching.assignment.solve_assignment`).
Every row of an assigned tracklet is revealed with its tag, with ``confidence``
``1 / (1 + c_ij)``; the rest are masked (``mask_reason`` ``unassigned``).

The paper's program is offline (it needs every tracklet whole); ``online_delay_s``
re-solves it, for every second of video, over the tracklets' rows up to the end of that
second plus the delay and reveals that second's rows only: the paper's program on a
growing window, each row decided with a look-ahead of the delay plus at most
``ONLINE_STEP_S`` (not strictly causal at the delay).
"""

from __future__ import annotations

import numpy as np

from optincam.io.calibration import MatchingParams
from optincam.io.tables import Identities, TagTracks, Tracklets
from optincam.matching.assignment import solve_assignment
from optincam.matching.costs import compute_costs

#: Re-solve period of the online form (s): the decisions of a second share one solve.
ONLINE_STEP_S = 1.0


def _solve(tag_tracks: TagTracks, tracklets: Tracklets, params: MatchingParams
           ) -> tuple[np.ndarray, np.ndarray]:
    """(R,) tag name per row ("": none) and (R,) confidence, from the whole input."""
    R = len(tracklets)
    if R == 0 or len(tag_tracks) == 0:
        return np.full(R, "", dtype=object), np.zeros(R)
    pc = compute_costs(tag_tracks, tracklets, params.u_th, min_common=1)
    asg = solve_assignment(pc.gated(params.c_th), pc.start_s, pc.end_s, params.c_th)
    row_tag = asg.tag_of[pc.row_track]
    cost = pc.cost[np.maximum(row_tag, 0), pc.row_track]
    conf = np.where(row_tag >= 0, 1.0 / (1.0 + cost), 0.0)
    names = np.asarray(pc.tag_ids + [""], dtype=object)[row_tag]
    return names, conf


def match_paper(tag_tracks: TagTracks, tracklets: Tracklets, params: MatchingParams | None,
                online_delay_s: float | None = None) -> Identities:
    """Every row decided by the paper's program (module docstring).

    Args:
        tag_tracks: Tag states (their filtered states are used, as in the paper).
        tracklets: Tracked people with ground positions.
        params: ``c_th``, ``u_th``; None masks everyone (``no_calibration``).
        online_delay_s: None: offline; else the causal form with this delay.

    Returns:
        One identity row per tracklet row, in the same order, with ``mask_reason``.
    """
    tag_tracks = tag_tracks.with_state()
    R = len(tracklets)
    if params is None:
        names, conf = np.full(R, "", dtype=object), np.zeros(R)
    elif online_delay_s is None:
        names, conf = _solve(tag_tracks, tracklets, params)
    else:
        names, conf = np.full(R, "", dtype=object), np.zeros(R)
        t = tracklets.t_s
        if R:
            t0 = float(t.min())
            step = np.floor((t - t0) / ONLINE_STEP_S).astype(np.int64)
            for s in np.unique(step):
                until = t0 + (s + 1) * ONLINE_STEP_S + online_delay_s
                keep_r = t < until
                keep_t = tag_tracks.t_s < until
                sub_names, sub_c = _solve(tag_tracks.select(keep_t), tracklets.select(keep_r),
                                          params)
                mine = step[keep_r] == s
                idx = np.flatnonzero(keep_r)[mine]
                names[idx], conf[idx] = sub_names[mine], sub_c[mine]
    names = names.astype(str)
    reason = np.where(names != "", "", "no_calibration" if params is None else "unassigned")
    return Identities(frame=tracklets.frame, t_s=tracklets.t_s, track_id=tracklets.track_id,
                      xyxy=tracklets.xyxy, tag_id=names, confidence=conf,
                      extra={"mask_reason": reason.astype(object)})
