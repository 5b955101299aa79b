"""The carrier-model matcher: the HMM against brute force, causality of the online form,
the correlated-offset regression of the real-world failure, exclusivity, the reveal
rule, the paper baseline."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from optincam.io.calibration import ErrorModel, MatchingParams
from optincam.io.tables import TagTracks, Tracklets
from optincam.matching.identify import IdentifyConfig, box_pairs, identify
from optincam.matching.likelihood import (
    evidence_weights,
    people_area_m2,
    residual_loglik,
    tag_states_at,
)
from optincam.matching.model import (
    CarrierModelConfig,
    FrameIndex,
    _backward,
    _forward,
    _step,
    carrier_posteriors,
)
from optincam.matching.paper import match_paper
from optincam.sim.uwb_model import ou_process

# ------------------------------------------------------------------ helpers


def _tags(t: np.ndarray, xy: np.ndarray, tag: str = "a", sd: float = 0.12) -> TagTracks:
    n = len(t)
    return TagTracks(t_s=t, tag_id=np.full(n, tag), xyz_world_m=np.column_stack([xy, np.ones(n)]),
                     cov_xy_m2=np.tile(np.eye(2) * sd ** 2, (n, 1, 1)), nlos=np.zeros(n, int))


def _tracklets(tracks: dict[int, tuple[np.ndarray, np.ndarray]], dt: float = 0.1
               ) -> Tracklets:
    """tracks: id -> (frame indices, (n, 2) ground positions); boxes apart (no overlap)."""
    fr, tid, xy = [], [], []
    for k, (f, p) in tracks.items():
        fr.append(f)
        tid.append(np.full(len(f), k))
        xy.append(p)
    fr, tid, xy = np.concatenate(fr), np.concatenate(tid), np.concatenate(xy)
    x0 = tid * 100.0
    boxes = np.column_stack([x0, np.zeros(len(fr)), x0 + 50, np.full(len(fr), 150.0)])
    return Tracklets(frame=fr, t_s=fr * dt, track_id=tid, xyxy=boxes, score=np.ones(len(fr)),
                     xy_world_m=xy, ground_cov_m2=np.tile(np.eye(2) * 0.1 ** 2, (len(fr), 1, 1)))


def _ou(n: int, dt: float, sd: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    return ou_process(dt * np.arange(n), sd, tau, rng)


# ------------------------------------------------------------------ the HMM itself


def _small_index(cfg: CarrierModelConfig) -> FrameIndex:
    rows = [(f * 0.5, 1, (f * 0.5, 0.0)) for f in range(0, 4)]
    rows += [(f * 0.5, 2, (5.0, 0.0)) for f in range(2, 7)]
    rows += [(f * 0.5, 3, (2.0 + (f - 5) * 0.3, 0.2)) for f in range(5, 8)]
    t = np.array([r[0] for r in rows])
    tr = np.array([r[1] for r in rows])
    xy = np.array([r[2] for r in rows], float)
    # tracks 1 and 2 overlap in frames 2 and 3 (identity swaps possible), 2 and 3 in 5
    pairs = []
    for f, (a, b), iou in ((2, (1, 2), 0.3), (3, (1, 2), 0.6), (5, (2, 3), 0.4)):
        ra = int(np.flatnonzero((tr == a) & (t == f * 0.5))[0])
        rb = int(np.flatnonzero((tr == b) & (t == f * 0.5))[0])
        pairs += [(ra, rb, iou), (rb, ra, iou)]
    return FrameIndex.build(t, tr, xy, cfg.link_window_s, np.array(pairs, float))


def _brute(ix, T, E, p0, upto):
    n = np.diff(ix.start)
    marg = [np.zeros(n[f] + 1) for f in range(len(ix.t_s))]
    for path in itertools.product(*[range(n[f] + 1) for f in range(upto + 1)]):
        w = p0[path[0]] * E[0][path[0]]
        for f in range(1, upto + 1):
            w *= T[f - 1][path[f - 1], path[f]] * E[f][path[f]]
        for f in range(upto + 1):
            marg[f][path[f]] += w
    return [m / m.sum() if m.sum() > 0 else m for m in marg]


def test_transitions_conserve_mass_and_backward_is_their_transpose():
    cfg = CarrierModelConfig(leave_rate_per_s=0.3, enter_rate_per_s=0.2, link_window_s=1.6)
    ix = _small_index(cfg)
    assert ix.pending.any(), "track 1 must have pending states (the link case)"
    assert len(ix.pair_a) == 6
    n = np.diff(ix.start)
    rng = np.random.default_rng(0)
    for f in range(len(ix.t_s) - 1):
        s = _step(ix, f, cfg)
        M = np.stack([_forward(np.eye(n[f] + 1)[i], s, n[f + 1]) for i in range(n[f] + 1)])
        np.testing.assert_allclose(M.sum(1), 1.0)
        assert (M >= -1e-12).all()
        v = rng.random(n[f + 1] + 1)
        np.testing.assert_allclose(_backward(v, s, n[f]), M @ v)


@pytest.mark.parametrize("lag", [None, 0.0, 1.0])
def test_posteriors_equal_brute_force_enumeration(lag):
    cfg = CarrierModelConfig(leave_rate_per_s=0.3, enter_rate_per_s=0.2, link_window_s=1.6)
    ix = _small_index(cfg)
    F, n = len(ix.t_s), np.diff(ix.start)
    rng = np.random.default_rng(1)
    T = []
    for f in range(F - 1):
        s = _step(ix, f, cfg)
        T.append(np.stack([_forward(np.eye(n[f] + 1)[i], s, n[f + 1])
                           for i in range(n[f] + 1)]))
    ll, lln = rng.normal(0, 1, len(ix.row)), rng.normal(0, 1, F)
    ll[ix.pending] = np.nan  # pending states score as untracked
    E = [np.exp(np.r_[np.where(np.isfinite(ll[ix.rows(f)]), ll[ix.rows(f)], lln[f]), lln[f]])
         for f in range(F)]
    first = np.where(ix.pending[ix.rows(0)], 0, cfg.enter_new)
    first = first * min(1.0, (1 - cfg.min_stay_none) / max(first.sum(), 1e-12))
    p0 = np.r_[first, 1.0 - first.sum()]
    post, pn = carrier_posteriors(ix, ll, lln, cfg, lag)
    for f in range(F):
        upto = F - 1 if lag is None else \
            int(np.searchsorted(ix.t_s, ix.t_s[f] + lag + 1e-9, side="right") - 1)
        np.testing.assert_allclose(np.r_[post[ix.rows(f)], pn[f]],
                                   _brute(ix, T, E, p0, upto)[f], atol=1e-10)


def test_a_link_carries_the_carrier_across_a_tracker_cut():
    """Track 1 ends; track 2 begins 1 s later where 1 ended; the tag says nothing in the
    gap and little after it: the link alone should favour track 2 over a far newcomer."""
    cfg = CarrierModelConfig()
    f1, f2, f3 = np.arange(0, 30), np.arange(40, 60), np.arange(40, 60)
    tr = _tracklets({1: (f1, np.column_stack([f1 * 0.1, np.zeros(30)])),
                     2: (f2, np.column_stack([4.0 + (f2 - 40) * 0.1, np.zeros(20)])),
                     3: (f3, np.column_stack([4.0 + (f3 - 40) * 0.1, np.full(20, 6.0)]))})
    ix = FrameIndex.build(tr.t_s, tr.track_id, tr.xy_world_m, cfg.link_window_s)
    ll = np.full(len(ix.row), np.nan)
    ll[(ix.track == 1) & ~ix.pending] = 2.0  # evidence for track 1 only
    post, _ = carrier_posteriors(ix, ll, np.zeros(len(ix.t_s)), cfg, None)
    first2 = np.flatnonzero((ix.track == 2) & ix.born)[0]
    first3 = np.flatnonzero((ix.track == 3) & ix.born)[0]
    assert post[first2] > 5 * post[first3]
    no_link = CarrierModelConfig(link_window_s=0.0)
    ix0 = FrameIndex.build(tr.t_s, tr.track_id, tr.xy_world_m, 0.0)
    ll0 = np.full(len(ix0.row), np.nan)
    ll0[ix0.track == 1] = 2.0
    post0, _ = carrier_posteriors(ix0, ll0, np.zeros(len(ix0.t_s)), no_link, None)
    assert post[first2] > post0[np.flatnonzero((ix0.track == 2) & ix0.born)[0]] + 0.2


def test_the_index_of_a_truncated_recording_is_the_full_one_truncated():
    rng = np.random.default_rng(9)
    fr, tid = [], []
    for k in range(6):  # tracks with gaps, some longer than the link window
        a = int(rng.integers(0, 40))
        f = np.sort(rng.choice(np.arange(a, a + 60), 35, replace=False))
        fr.append(f)
        tid.append(np.full(len(f), k))
    fr, tid = np.concatenate(fr), np.concatenate(tid)
    t = fr * 0.1
    xy = rng.normal(0, 3, (len(fr), 2))
    full = FrameIndex.build(t, tid, xy, 1.0)
    for cut in (2.0, 4.5, 7.0):
        keep = t <= cut
        part = FrameIndex.build(t[keep], tid[keep], xy[keep], 1.0)
        n = len(part.t_s)
        np.testing.assert_array_equal(part.t_s, full.t_s[:n])
        s = part.start[-1]
        np.testing.assert_array_equal(part.start, full.start[:n + 1])
        np.testing.assert_array_equal(part.track, full.track[:s])
        np.testing.assert_array_equal(part.pending, full.pending[:s])
        np.testing.assert_array_equal(part.born, full.born[:s])
        np.testing.assert_allclose(part.last_t, full.last_t[:s])
        # rows are indices into each input: compare the rows' times
        same = (part.row >= 0) == (full.row[:s] >= 0)
        assert same.all()


# ------------------------------------------------------------------ likelihood pieces


def test_outlier_residual_keeps_a_bounded_cost_and_a_low_inlier_probability():
    m = ErrorModel(outlier_share=0.05, outlier_sd_m=2.0)
    d = np.array([[0.1, 0.0], [3.0, 0.0], [10.0, 0.0]])
    cov = np.tile(np.eye(2) * 0.01, (3, 1, 1))
    ll, inl = residual_loglik(d, cov, 0 * cov, m)
    assert inl[0] > 0.99 and inl[1] < 0.01
    gauss_only, _ = residual_loglik(d, cov, 0 * cov, ErrorModel(outlier_share=0.0))
    assert ll[2] > gauss_only[2] + 100  # heavy tail: a gross error cannot sink a pair
    ll_nan, inl_nan = residual_loglik(np.full((1, 2), np.nan), np.eye(2)[None],
                                      np.eye(2)[None], m)
    assert np.isnan(ll_nan[0]) and inl_nan[0] == pytest.approx(0.95)


def test_evidence_weights_count_one_piece_per_correlation_time():
    t = np.arange(0, 10, 0.1)
    w = evidence_weights(t, 2.0)
    assert w.sum() == pytest.approx(10 / 2.0, rel=0.02)
    assert evidence_weights(np.arange(0, 10, 3.0), 2.0).max() == 1.0


def test_causal_tag_states_never_look_ahead():
    t = np.array([0.0, 1.0, 2.0])
    xy = np.array([[0.0, 0], [1, 0], [2, 0]])
    cov = np.tile(np.eye(2), (3, 1, 1))
    q = np.array([0.5, 1.5, 2.5, 4.0])
    off, _ = tag_states_at(t, xy, cov, q, 1.0, causal=False)
    on, _ = tag_states_at(t, xy, cov, q, 1.0, causal=True)
    np.testing.assert_allclose(off[:2, 0], [0.5, 1.5])
    assert np.isnan(off[2:]).all()
    np.testing.assert_allclose(on[:3, 0], [0.0, 1.0, 2.0])
    assert np.isnan(on[3]).all()


def test_people_area_is_causal_and_floored():
    t = np.array([0.0, 1.0, 2.0])
    xy = np.array([[0.0, 0.0], [1.0, 1.0], [10.0, 5.0]])
    a_on = people_area_m2(t, xy, t, causal=True)
    a_off = people_area_m2(t, xy, t, causal=False)
    np.testing.assert_allclose(a_on, [4.0, 4.0, 50.0])
    np.testing.assert_allclose(a_off, 50.0)


# ------------------------------------------------------------------ decisions


def test_correlated_offset_carrier_shown_bystander_never():
    """The real-world failure (issue): the tag's error a 0.3 m offset correlated over
    10 s plus white noise, the filter's covariance 0.12 m; a bystander 3 m away."""
    rng = np.random.default_rng(7)
    dt, n = 0.1, 600
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 20, n), np.full(n, 5.0)])
    tag = car + _ou(n, dt, 0.3, 10.0, rng) + rng.normal(0, 0.05, (n, 2))
    tags = _tags(f * dt, tag, sd=0.12)
    tr = _tracklets({1: (f, car), 2: (f, car + [0.0, 3.0])})
    ids = identify(tags, tr, ErrorModel(), IdentifyConfig(), None)
    shown = ids.tag_id == "a"
    assert shown[tr.track_id == 1].mean() >= 0.95
    assert not shown[tr.track_id == 2].any()
    # online (1 s) the carrier is masked through the offset's 1.2 m excursion (no later
    # data to bridge it), but the bystander is never shown
    ids = identify(tags, tr, ErrorModel(), IdentifyConfig(), 1.0)
    shown = ids.tag_id == "a"
    assert shown[tr.track_id == 1].mean() >= 0.6
    assert not shown[tr.track_id == 2].any()


def test_online_decisions_never_change_when_the_input_is_truncated():
    rng = np.random.default_rng(3)
    dt, n = 0.1, 300
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 10, n), np.full(n, 5.0)])
    other = np.column_stack([np.linspace(10, 0, n), np.full(n, 5.5)])
    tag = car + _ou(n, dt, 0.3, 5.0, rng) + rng.normal(0, 0.1, (n, 2))
    tags = _tags(f * dt, tag)
    tr = _tracklets({1: (f[:120], car[:120]), 2: (f[130:], car[130:]), 3: (f, other)})
    lag = 1.0
    full = identify(tags, tr, ErrorModel(), IdentifyConfig(), lag)
    for cut_s in (8.0, 15.0, 22.0):
        keep = tr.t_s <= cut_s + 1e-9
        part = identify(tags.select(tags.t_s <= cut_s + 1e-9), tr.select(keep),
                        ErrorModel(), IdentifyConfig(), lag)
        early = part.t_s <= cut_s - lag - 1e-9
        np.testing.assert_array_equal(part.tag_id[early], full.tag_id[keep][early])
        np.testing.assert_allclose(part.confidence[early], full.confidence[keep][early])


def test_one_track_never_carries_two_tags_and_a_tag_one_track_per_frame():
    rng = np.random.default_rng(5)
    dt, n = 0.1, 300
    f = np.arange(n)
    p1 = np.column_stack([np.linspace(0, 10, n), np.full(n, 5.0)])
    p2 = p1 + [0.0, 0.6]  # walking together
    tags = _tags(np.r_[f, f] * dt, np.r_[p1 + rng.normal(0, 0.2, (n, 2)),
                                        p2 + rng.normal(0, 0.2, (n, 2))])
    tags = TagTracks(t_s=tags.t_s, tag_id=np.r_[np.full(n, "a"), np.full(n, "b")],
                     xyz_world_m=tags.xyz_world_m, cov_xy_m2=tags.cov_xy_m2, nlos=tags.nlos)
    tr = _tracklets({1: (f, p1), 2: (f, p2)})
    ids = identify(tags, tr, ErrorModel(), IdentifyConfig(), None)
    for fr in np.unique(ids.frame):
        sel = ids.frame == fr
        shown = ids.tag_id[sel][ids.tag_id[sel] != ""]
        assert len(shown) == len(set(shown))
    assert (ids.tag_id[tr.track_id == 1] != "b").all()
    assert (ids.tag_id[tr.track_id == 2] != "a").all()


def test_reveal_rule_is_the_posterior_threshold_and_confidence_is_the_posterior():
    rng = np.random.default_rng(2)
    n = 200
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 8, n), np.zeros(n)])
    tags = _tags(f * 0.1, car + rng.normal(0, 0.2, (n, 2)))
    tr = _tracklets({1: (f, car), 2: (f, car + [0.0, 1.0])})
    for thr in (0.6, 0.9, 0.999):
        ids = identify(tags, tr, ErrorModel(), IdentifyConfig(reveal_posterior=thr), None)
        shown = ids.tag_id != ""
        assert (ids.confidence[shown] >= thr).all()
        reason = ids.extra["mask_reason"]
        assert (ids.confidence[~shown & (reason == "not_confident")] < thr).all()
        assert set(reason[shown]) <= {""}


def test_no_calibration_and_no_tag_data_mask_everyone_with_their_reason():
    n = 50
    f = np.arange(n)
    tr = _tracklets({1: (f, np.zeros((n, 2)))})
    ids = identify(_tags(f * 0.1, np.zeros((n, 2))), tr, None, IdentifyConfig(), None)
    assert (ids.tag_id == "").all() and set(ids.extra["mask_reason"]) == {"no_calibration"}
    late = _tags(np.array([100.0, 100.1]), np.zeros((2, 2)))  # the tag never near the rows
    ids = identify(late, tr, ErrorModel(), IdentifyConfig(), None)
    assert (ids.tag_id == "").all() and set(ids.extra["mask_reason"]) == {"no_tag_data"}


def test_box_overlaps_are_per_frame():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 0, 60, 10], [0, 0, 10, 10.0]])
    tr = Tracklets(frame=np.array([0, 0, 0, 1]), t_s=np.array([0, 0, 0, 0.1]),
                   track_id=np.array([1, 2, 3, 1]), xyxy=boxes, score=np.ones(4),
                   xy_world_m=np.zeros((4, 2)))
    iou, pairs = box_pairs(tr)
    np.testing.assert_allclose(iou, [9 / 11, 9 / 11, 0.0, 0.0])
    np.testing.assert_allclose(pairs, [[0, 1, 9 / 11], [1, 0, 9 / 11]])


def test_paper_baseline_assigns_the_near_tracklet_and_respects_c_th():
    rng = np.random.default_rng(4)
    n = 100
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 5, n), np.zeros(n)])
    tags = _tags(f * 0.1, car + rng.normal(0, 0.05, (n, 2)), sd=0.2)
    tr = _tracklets({1: (f, car), 2: (f, car + [0.0, 3.0])})
    ids = match_paper(tags, tr, MatchingParams(c_th=1.5, u_th=1.5))
    assert (ids.tag_id[tr.track_id == 1] == "a").all()
    assert (ids.tag_id[tr.track_id == 2] == "").all()
    strict = match_paper(tags, tr, MatchingParams(c_th=1e-3, u_th=1.5))
    assert (strict.tag_id == "").all()
    online = match_paper(tags, tr, MatchingParams(), online_delay_s=0.0)
    assert (online.tag_id[tr.track_id == 2] == "").all()
    assert (online.tag_id[tr.track_id == 1] == "a").mean() > 0.9


# ------------------------------------------------------------------ review regressions


def _cat(*ts: TagTracks) -> TagTracks:
    return TagTracks(t_s=np.concatenate([t.t_s for t in ts]),
                     tag_id=np.concatenate([t.tag_id for t in ts]),
                     xyz_world_m=np.concatenate([t.xyz_world_m for t in ts]),
                     cov_xy_m2=np.concatenate([t.cov_xy_m2 for t in ts]),
                     nlos=np.concatenate([t.nlos for t in ts]))


def test_a_tag_without_data_neither_hides_a_carrier_nor_changes_earlier_decisions():
    rng = np.random.default_rng(7)
    n = 300
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 10, n), np.full(n, 5.0)])
    a = _tags(f * 0.1, car + rng.normal(0, 0.1, (n, 2)), "a")
    far = _tags(np.array([100.0]), np.zeros((1, 2)), "b")
    tr = _tracklets({1: (f, car), 2: (f, car + [0.0, 3.0])})
    alone = identify(a, tr, ErrorModel(), IdentifyConfig(), None)
    both = identify(_cat(a, far), tr, ErrorModel(), IdentifyConfig(), None)
    np.testing.assert_array_equal(alone.tag_id, both.tag_id)
    assert (alone.tag_id[tr.track_id == 1] == "a").mean() > 0.95
    # a tag that appears only at 20 s changes no online decision before it
    late = _tags(f[200:] * 0.1, car[200:] + [0.0, 3.0], "b")
    full = identify(_cat(a, late), tr, ErrorModel(), IdentifyConfig(), 1.0)
    early = tr.t_s <= 9.0
    cut = identify(a.select(a.t_s <= 10.0), tr.select(tr.t_s <= 10.0), ErrorModel(),
                   IdentifyConfig(), 1.0)
    np.testing.assert_array_equal(full.tag_id[early], cut.tag_id[early[tr.t_s <= 10.0]])


def test_duplicate_rows_of_one_track_are_masked_not_fatal():
    n = 40
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 4, n), np.zeros(n)])
    tr = _tracklets({1: (f, car), 2: (f, car + [0.0, 2.0])})
    dup = tr.select(np.r_[np.arange(len(tr)), [5]])  # row 5 again: a second row in frame 5
    ids = identify(_tags(f * 0.1, car), dup, ErrorModel(), IdentifyConfig(), None)
    pair = np.flatnonzero((dup.track_id == 1) & (dup.frame == 5))
    assert sorted(ids.extra["mask_reason"][pair]) == ["box_ambiguous", "duplicate_row"]
    assert (ids.tag_id[pair] == "").all()  # two identical boxes: neither is shown
    assert (ids.tag_id[dup.frame > 20][:5] != "").any()  # the rest still decides


def test_uneven_frame_spacing_keeps_online_decisions_causal():
    rng = np.random.default_rng(3)
    t = np.r_[np.arange(30) * 0.1, 3.0 + np.arange(1, 8) * 1.0]  # 0.1 s, then 1 s apart
    f = np.arange(len(t))
    car = np.column_stack([t, np.zeros(len(t))])
    tags = _tags(t, car + rng.normal(0, 0.1, (len(t), 2)))
    tr = _tracklets({1: (f, car), 2: (f, car + [0.0, 1.0])})
    tr = Tracklets(frame=tr.frame, t_s=t[tr.frame], track_id=tr.track_id, xyxy=tr.xyxy,
                   score=tr.score, xy_world_m=tr.xy_world_m, ground_cov_m2=tr.ground_cov_m2)
    full = identify(tags, tr, ErrorModel(), IdentifyConfig(), 0.5)
    keep = tr.t_s <= 2.5
    part = identify(tags.select(tags.t_s <= 2.5), tr.select(keep), ErrorModel(),
                    IdentifyConfig(), 0.5)
    early = part.t_s <= 2.0
    np.testing.assert_allclose(part.confidence[early], full.confidence[keep][early])


def test_zero_rates_give_no_nan():
    cfg = IdentifyConfig(carrier=CarrierModelConfig(leave_rate_per_s=0.0,
                                                    enter_rate_per_s=0.0))
    n = 100
    f = np.arange(n)
    car = np.column_stack([np.linspace(0, 5, n), np.zeros(n)])
    xy = car.copy()
    xy[50] = [50.0, 50.0]  # one absurd ground position
    tr = _tracklets({1: (f, xy)})
    for lag in (None, 0.0):
        ids = identify(_tags(f * 0.1, car), tr, ErrorModel(), cfg, lag)
        assert np.isfinite(ids.confidence).all()


def test_online_paper_names_the_tags_of_its_own_solve():
    """Tag b is on track 1 from the start, tag a (sorting first) appears only at 5 s."""
    n = 100
    f = np.arange(n)
    p1 = np.column_stack([np.linspace(0, 5, n), np.zeros(n)])
    p2 = p1 + [0.0, 4.0]
    b = _tags(f * 0.1, p1, "b", sd=0.2)
    a = _tags(f[50:] * 0.1, p2[50:], "a", sd=0.2)
    tr = _tracklets({1: (f, p1), 2: (f, p2)})
    ids = match_paper(_cat(a, b), tr, MatchingParams(), online_delay_s=0.0)
    assert set(ids.tag_id[tr.track_id == 1]) <= {"b", ""}
    assert (ids.tag_id[tr.track_id == 1] == "b").mean() > 0.8
