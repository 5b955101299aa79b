"""Who is shown: the carrier model's posteriors turned into one decision per row.

For every tag the carrier model (:mod:`optincam.matching.model`) gives, in every frame,
the posterior that each person track carries it. A row is revealed, with tag ``k``, iff
``k`` is its most probable tag and that posterior is at least ``reveal_posterior``: one
rule, one knob. ``identities.csv``'s ``confidence`` is that posterior and
``likely_tag_id`` that tag (for a masked row too).

Two checks on the row itself, not on its track, can still mask it: its box overlaps
another tracked person's box by more than the detector's NMS IoU (``box_ambiguous``:
the box is not one person's), or its residual is more likely an outlier than not
(``row_outlier``: this frame's box slid onto someone else, or the tag's state is grossly
off). ``mask_reason`` says why a row is masked: ``no_calibration``, ``no_tag_data`` (its
most probable tag has no state near the row's time, or the row has no ground position),
``not_confident``, ``box_ambiguous``, ``row_outlier``, ``duplicate_row`` (a second row of
one track in one frame: the first is the track's state).

No track carries two tags at once: offline, each tag's emissions are weighed by the
probability that the row's person is not another tag's carrier (one mean-field pass over
the other tags' posteriors, where those tags have data, weighed per frame as the
evidence is); online, by the other tags' filtered (causal) posteriors.
A tag is in one track at a time by construction (one hidden state per tag).

Offline the posteriors are the whole recording's (forward-backward); online with delay
``d`` each frame's are the fixed-lag smoother's over the data up to ``t + d``, the tag
states being the tag filter's fixed-lag smoothed ones over the same lag and the track
velocities backward differences: the same functions, truncated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from optincam.geometry.boxes import box_iou
from optincam.io.tables import Identities, TagTracks, Tracklets
from optincam.matching.costs import finite_difference_velocity, ground_covariances, tag_arrays
from optincam.matching.likelihood import (
    ErrorModel,
    axis_variance,
    evidence_weights,
    none_velocity_loglik,
    people_area_m2,
    residual_loglik,
    tag_states_at,
    velocity_loglik,
    velocity_variance,
    walking_variance,
)
from optincam.matching.model import (
    CarrierModelConfig,
    FrameIndex,
    carrier_posteriors,
    transition_steps,
)

REASONS = ("", "no_calibration", "no_tag_data", "not_confident", "box_ambiguous",
           "row_outlier", "duplicate_row")


@dataclass(frozen=True)
class IdentifyConfig:
    """Settings of the carrier-model matcher.

    Attributes:
        reveal_posterior: A row is revealed iff its carrier posterior is at least this.
            Default 0.99: where the posteriors are calibrated, at most about 1 % of the
            revealed rows are the wrong person (the privacy goal).
        carrier: The transition prior (:class:`CarrierModelConfig`).
        max_tag_gap_s: A tag's state is interpolated (held, online) across at most this
            gap between its outputs; beyond, the tag says nothing. Default 1.0 s: five
            readings at the 5 Hz of a typical UWB anchor.
        default_ground_var_m2: Per-axis variance of a ground position without its own
            covariance. Default 0.1 m^2.
        exclusive: Weigh each tag's emissions by the other tags' posteriors (module
            docstring). Default True.
        box_overlap_iou: A row whose box overlaps another tracked person's box in the
            same frame by more than this IoU is not attributable to one person: masked
            (``box_ambiguous``). Default 0.45: the detector's own NMS IoU (YOLOX's
            0.45), above which it takes two boxes for one object. None: off.
    """

    reveal_posterior: float = 0.99
    carrier: CarrierModelConfig = field(default_factory=CarrierModelConfig)
    max_tag_gap_s: float = 1.0
    default_ground_var_m2: float = 0.1
    exclusive: bool = True
    box_overlap_iou: float | None = 0.45

    def __post_init__(self) -> None:
        r = float(self.reveal_posterior)
        if not (0.5 <= r <= 1.0):
            raise ValueError(f"reveal_posterior must be in [0.5, 1], got {r}")
        if not (math.isfinite(float(self.max_tag_gap_s)) and self.max_tag_gap_s > 0):
            raise ValueError(f"max_tag_gap_s must be positive, got {self.max_tag_gap_s}")


#: Half-width of the velocities' differences (s): tag and track velocities are the
#: differences of their positions over 1 s (offline centred, online the second before).
VELOCITY_HALF_S = 0.5


def row_logliks(tag_tracks: TagTracks, tracklets: Tracklets, ix: FrameIndex,
                model: ErrorModel, config: IdentifyConfig, causal: bool
                ) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each tag's weighed log-likelihood for every state of ``ix`` (NaN: no evidence: a
    state without a row or without a ground position, or no tag state near the time),
    the probability that the state's row is not an outlier, and "in no track"'s weighed
    log-likelihood per frame (:mod:`optincam.matching.likelihood`).

    Returns:
        ``(tag_ids, ll, inlier, ll_none, w)``: K names, (K, S), (K, S) and (K, F) values,
        and the (F,) frames' evidence weights they are weighed by.
    """
    tag_tracks = tag_tracks.with_state()
    tag_ids = tag_tracks.tag_ids
    K, S, F = len(tag_ids), len(ix.row), len(ix.t_s)
    real = ix.row >= 0
    r = ix.row[real]
    t = tracklets.t_s[r]
    xy_row = tracklets.xy_world_m[r]
    cov_row = ground_covariances(tracklets, config.default_ground_var_m2)[r]
    v_all = finite_difference_velocity(tracklets.t_s, tracklets.xy_world_m,
                                       tracklets.track_id, VELOCITY_HALF_S, causal)
    v_row = v_all[r]
    w = evidence_weights(ix.t_s, model.correlation_s)
    frame_of = np.searchsorted(ix.t_s, t)
    area = people_area_m2(tracklets.t_s, tracklets.xy_world_m, ix.t_s, causal)
    walk = walking_variance(tracklets.t_s, v_all, ix.t_s, causal)
    ll = np.full((K, S), np.nan)
    inlier = np.zeros((K, S))
    ll_none = np.empty((K, F))
    for k, tid in enumerate(tag_ids):
        tt, xy, cov, _ = tag_arrays(tag_tracks, tid, smoothed=True)
        vt = finite_difference_velocity(tt, xy, np.zeros(len(tt)), VELOCITY_HALF_S, causal)
        xy_t, cov_t = tag_states_at(tt, xy, cov, t, config.max_tag_gap_s, causal)
        v_t, _ = tag_states_at(tt, vt, cov, t, config.max_tag_gap_s, causal)
        lk, ik = residual_loglik(xy_t - xy_row, cov_t, cov_row, model)
        # co-motion: a row without its own velocity scores the tag's as "untracked" does
        var_tv, var_cv = velocity_variance(axis_variance(cov_t), axis_variance(cov_row), model,
                                           VELOCITY_HALF_S)
        v_none_rows = none_velocity_loglik(v_t, walk[frame_of], var_tv)
        lv = velocity_loglik(v_t - v_row, var_tv + var_cv, model)
        lv = np.where(np.isfinite(lv), lv, v_none_rows)
        ll[k, real] = w[frame_of] * (lk + np.where(np.isfinite(lv), lv, 0.0))
        inlier[k, real] = ik
        v_f, cov_f = tag_states_at(tt, vt, cov, ix.t_s, config.max_tag_gap_s, causal)
        var_fv, _ = velocity_variance(axis_variance(cov_f), 0.0, model, VELOCITY_HALF_S)
        lvn = none_velocity_loglik(v_f, walk, var_fv)
        ll_none[k] = w * (-np.log(area) + np.where(np.isfinite(lvn), lvn, 0.0))
    return tag_ids, ll, inlier, ll_none, w


def identify(tag_tracks: TagTracks, tracklets: Tracklets, model: ErrorModel | None,
             config: IdentifyConfig = IdentifyConfig(),
             lag_s: float | None = None) -> Identities:
    """Decide every row: offline (``lag_s`` None) or online with delay ``lag_s``.

    Args:
        tag_tracks: Tag states on the camera clock; offline their smoothed columns are the
            full smoother's, online the fixed-lag smoother's over ``lag_s``.
        tracklets: Tracked people with ground positions (online: the causal tracker's).
        model: The residual error model; None (no calibration) masks everyone.
        config: Settings.
        lag_s: See above.

    Returns:
        One identity row per tracklet row, in the same order, with ``mask_reason`` and
        ``likely_tag_id`` (the tag whose carrier posterior ``confidence`` is, revealed or
        not; empty where no tag has data).
    """
    R = len(tracklets)
    reason = np.full(R, 1 if model is None else 2, np.int64)
    tag_out = np.full(R, "", dtype=object)
    likely = np.full(R, "", dtype=object)
    conf = np.zeros(R)
    if model is not None and R and len(tag_tracks.with_state()):
        iou, pairs = box_pairs(tracklets)
        ix = FrameIndex.build(tracklets.t_s, tracklets.track_id, tracklets.xy_world_m,
                              config.carrier.link_window_s, pairs)
        tag_ids, ll, inlier, ll_none, w = row_logliks(tag_tracks, tracklets, ix, model,
                                                      config, causal=lag_s is not None)
        post = _posteriors(ix, ll, ll_none, w, config, lag_s)
        real = ix.row >= 0
        p = post[:, real]  # (K, R') in ix order
        rows = ix.row[real]
        best = np.argmax(p, axis=0)
        best_p = p[best, np.arange(p.shape[1])]
        has = np.isfinite(ll[:, real][best, np.arange(p.shape[1])])  # the best tag's data
        conf[rows] = best_p
        reveal = has & (best_p >= config.reveal_posterior)
        reason[rows] = np.where(reveal, 0, np.where(has, 3, 2))
        # a row whose residual is more likely an outlier than not (its box on someone
        # else this frame, or a gross tag error): no evidence that it shows the carrier
        outl = inlier[:, real][best, np.arange(p.shape[1])] < 0.5
        reason[rows[reveal & outl]] = 5
        reveal &= ~outl
        if config.box_overlap_iou is not None:
            amb = iou[rows] > config.box_overlap_iou
            reason[rows[reveal & amb]] = 4
            reveal &= ~amb
        names = np.asarray(tag_ids, dtype=object)
        tag_out[rows[reveal]] = names[best[reveal]]
        likely[rows[has]] = names[best[has]]
        dup = np.ones(R, bool)
        dup[rows] = False  # a second row of one track in one frame: no state of its own
        reason[dup] = 6
    return Identities(frame=tracklets.frame, t_s=tracklets.t_s, track_id=tracklets.track_id,
                      xyxy=tracklets.xyxy, tag_id=tag_out.astype(str), confidence=conf,
                      extra={"mask_reason": np.asarray(REASONS, dtype=object)[reason],
                             "likely_tag_id": likely.astype(str)})


def box_pairs(tracklets: Tracklets) -> tuple[np.ndarray, np.ndarray]:
    """Each row's largest box IoU with another row of the same frame (R,) (0: alone), and
    the overlapping pairs (P, 3): ``row_a, row_b, iou``, both orders."""
    out = np.zeros(len(tracklets))
    pairs = []
    order = np.argsort(tracklets.t_s, kind="stable")  # frames as the carrier model's: by time
    fr = tracklets.t_s[order]
    cut = np.flatnonzero(np.r_[True, fr[1:] != fr[:-1], True])
    for a, b in zip(cut[:-1], cut[1:], strict=True):
        if b - a < 2:
            continue
        idx = order[a:b]
        iou = box_iou(tracklets.xyxy[idx], tracklets.xyxy[idx])
        np.fill_diagonal(iou, 0.0)
        out[idx] = iou.max(1)
        ia, ib = np.nonzero(iou > 0)
        if len(ia):
            pairs.append(np.column_stack([idx[ia], idx[ib], iou[ia, ib]]))
    return out, (np.concatenate(pairs) if pairs else np.zeros((0, 3)))


def _posteriors(ix: FrameIndex, ll: np.ndarray, ll_none: np.ndarray, w: np.ndarray,
                config: IdentifyConfig, lag_s: float | None) -> np.ndarray:
    """(K, S) carrier posteriors of every tag, with the exclusion pass (module docstring):
    each tag's emission at a state gains ``w log(1 - sum of the other tags' posteriors
    there)``, the other tags counted only where they have evidence (``w``: the frames'
    evidence weights, as the emissions are weighed)."""
    K = ll.shape[0]
    if K == 0:
        return np.zeros((0, len(ix.row)))
    steps = transition_steps(ix, config.carrier)

    def run(k: int, llk: np.ndarray, lag: float | None) -> np.ndarray:
        return carrier_posteriors(ix, llk, ll_none[k], config.carrier, lag, steps)[0]

    exclusive = config.exclusive and K > 1
    # the other tags' posteriors for the exclusion: offline the smoothed ones, online the
    # filtered (causal) ones
    first_lag = lag_s if lag_s is None or not exclusive else 0.0
    first = np.stack([run(k, ll[k], first_lag) for k in range(K)])
    if not exclusive:
        return first
    f_of = np.repeat(np.arange(len(ix.t_s)), np.diff(ix.start))
    informed = np.where(np.isfinite(ll), first, 0.0)  # a tag without data excludes nobody
    total = informed.sum(0)
    out = np.empty_like(first)
    for k in range(K):
        free = np.clip(1.0 - (total - informed[k]), 1e-6, 1.0)
        llk = np.where(np.isfinite(ll[k]), ll[k], ll_none[k][f_of]) + w[f_of] * np.log(free)
        out[k] = run(k, llk, lag_s)
    return out
