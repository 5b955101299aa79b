"""Who is shown: the carrier model's posteriors turned into one decision per row.

For every tag the carrier model (:mod:`optincam.matching.model`) gives, in every frame,
the posterior that each person track carries it. A row is revealed, with tag ``k``, iff
its track's posterior for ``k`` is at least ``reveal_posterior`` (and, where two tags
claim one track, ``k`` is the more probable): one rule, one knob. ``identities.csv``'s
``confidence`` is that posterior (for a masked row, its largest over the tags).

No track carries two tags at once: offline, each tag's emissions are weighed by the
probability that the row's person is not another tag's carrier (one mean-field pass over
the other tags' posteriors); online, by the other tags' filtered (causal) posteriors.
A tag is in one track at a time by construction (one hidden state per tag).

Offline the posteriors are the whole recording's (forward-backward); online with delay
``d`` each frame's are the fixed-lag smoother's over the data up to ``t + d``, the tag
states being the tag filter's fixed-lag smoothed ones over the same lag: the same
functions, truncated. ``mask_reason`` says why a row is masked: ``no_calibration``,
``no_tag_data`` (no tag has a state near the row's time), ``not_confident``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from optincam.io.tables import Identities, TagTracks, Tracklets
from optincam.matching.costs import ground_covariances, tag_arrays
from optincam.matching.likelihood import (
    ErrorModel,
    evidence_weights,
    people_area_m2,
    residual_loglik,
    tag_states_at,
)
from optincam.matching.model import CarrierModelConfig, FrameIndex, carrier_posteriors

REASONS = ("", "no_calibration", "no_tag_data", "not_confident")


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
    """

    reveal_posterior: float = 0.99
    carrier: CarrierModelConfig = field(default_factory=CarrierModelConfig)
    max_tag_gap_s: float = 1.0
    default_ground_var_m2: float = 0.1
    exclusive: bool = True

    def __post_init__(self) -> None:
        r = float(self.reveal_posterior)
        if not (0.5 <= r <= 1.0):
            raise ValueError(f"reveal_posterior must be in [0.5, 1], got {r}")
        if not (math.isfinite(float(self.max_tag_gap_s)) and self.max_tag_gap_s > 0):
            raise ValueError(f"max_tag_gap_s must be positive, got {self.max_tag_gap_s}")


def row_logliks(tag_tracks: TagTracks, tracklets: Tracklets, ix: FrameIndex,
                model: ErrorModel, config: IdentifyConfig, causal: bool
                ) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Each tag's weighed log-likelihood for every state of ``ix`` (NaN: no evidence: a
    virtual state, no ground position, or no tag state near the time), and "in no track"'s
    per frame (:mod:`optincam.matching.likelihood`).

    Returns:
        ``(tag_ids, ll, ll_none)``: K names, (K, S) and (F,) values.
    """
    tag_tracks = tag_tracks.with_state()
    tag_ids = tag_tracks.tag_ids
    K, S = len(tag_ids), len(ix.row)
    real = ix.row >= 0
    r = ix.row[real]
    t = tracklets.t_s[r]
    xy_row = tracklets.xy_world_m[r]
    cov_row = ground_covariances(tracklets, config.default_ground_var_m2)[r]
    w = evidence_weights(ix.t_s, model.correlation_s)
    frame_of = np.searchsorted(ix.t_s, t)
    ll = np.full((K, S), np.nan)
    for k, tid in enumerate(tag_ids):
        tt, xy, cov, _ = tag_arrays(tag_tracks, tid, smoothed=True)
        xy_t, cov_t = tag_states_at(tt, xy, cov, t, config.max_tag_gap_s, causal)
        ll[k, real] = w[frame_of] * residual_loglik(xy_t - xy_row, cov_t + cov_row, model)
    area = people_area_m2(tracklets.t_s, tracklets.xy_world_m, ix.t_s, causal)
    return tag_ids, ll, -w * np.log(area)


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
        One identity row per tracklet row, in the same order, with ``mask_reason``.
    """
    R = len(tracklets)
    reason = np.full(R, 1 if model is None else 2, np.int64)
    tag_out = np.full(R, "", dtype=object)
    conf = np.zeros(R)
    if model is not None and R and len(tag_tracks.with_state()):
        ix = FrameIndex.build(tracklets.t_s, tracklets.track_id)
        tag_ids, ll, ll_none = row_logliks(tag_tracks, tracklets, ix, model, config,
                                           causal=lag_s is not None)
        post = _posteriors(ix, ll, ll_none, config, lag_s)
        real = ix.row >= 0
        p = post[:, real]  # (K, R') in ix order
        rows = ix.row[real]
        has = np.isfinite(ll[:, real]).any(0)
        best = np.argmax(p, axis=0)
        best_p = p[best, np.arange(p.shape[1])]
        conf[rows] = best_p
        reveal = has & (best_p >= config.reveal_posterior)
        # a tag in one track per frame: the threshold (>= 0.5) already allows one only
        reason[rows] = np.where(reveal, 0, np.where(has, 3, 2))
        names = np.asarray(tag_ids, dtype=object)
        tag_out[rows[reveal]] = names[best[reveal]]
    return Identities(frame=tracklets.frame, t_s=tracklets.t_s, track_id=tracklets.track_id,
                      xyxy=tracklets.xyxy, tag_id=tag_out.astype(str), confidence=conf,
                      extra={"mask_reason": np.asarray(REASONS, dtype=object)[reason]})


def _posteriors(ix: FrameIndex, ll: np.ndarray, ll_none: np.ndarray,
                config: IdentifyConfig, lag_s: float | None) -> np.ndarray:
    """(K, S) carrier posteriors of every tag, with the exclusion pass (module docstring)."""
    K = ll.shape[0]
    f_of = np.repeat(np.arange(len(ix.t_s)), np.diff(ix.start))
    post = np.stack([carrier_posteriors(ix, ll[k], ll_none, config.carrier, lag_s)[0]
                     for k in range(K)]) if K else np.zeros((0, len(ix.row)))
    if not config.exclusive or K < 2:
        return post
    # the other tags' posteriors: offline the smoothed ones, online the filtered (causal)
    other = post if lag_s is None else np.stack(
        [carrier_posteriors(ix, ll[k], ll_none, config.carrier, 0.0)[0] for k in range(K)])
    total = other.sum(0)
    out = np.empty_like(post)
    for k in range(K):
        free = np.clip(1.0 - (total - other[k]), 1e-6, 1.0)
        llk = np.where(np.isfinite(ll[k]), ll[k], ll_none[f_of]) + np.log(free)
        out[k] = carrier_posteriors(ix, llk, ll_none, config.carrier, lag_s)[0]
    return out
