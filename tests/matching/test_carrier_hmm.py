"""The offline carrier model: its posteriors against brute force, and what it reveals."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from optincam.matching.carrier_hmm import (
    CarrierHmmConfig,
    carrier_posteriors,
    fill_off_moments,
    link_weights,
    log_ratios,
)
from optincam.matching.costs import compute_costs
from optincam.matching.matcher import MatchingConfig, match, tag_posteriors

from .test_matching_offline import (
    PARAMS,
    _cut_carrier_with_bystander,
    frame_times,
    noisy,
    tag_table,
    track_table,
    uwb_times,
    walk,
)


def _spans(tr) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row columns and each column's first and last time, as ``compute_costs`` gives them."""
    ids, col = np.unique(tr.track_id, return_inverse=True)
    start = np.array([tr.t_s[col == j].min() for j in range(len(ids))])
    end = np.array([tr.t_s[col == j].max() for j in range(len(ids))])
    return col, start, end


def _row_dist(tags, tr, cfg: MatchingConfig) -> np.ndarray:
    return compute_costs(tags, tr, PARAMS.u_th, min_common=cfg.min_common_moments,
                         velocity_sd_mps=cfg.velocity_sd_mps,
                         moment_period_s=cfg.moment_period_s,
                         smoothed=cfg.smoothed_tags).row_dist


def _p(rate: float, dt: float) -> float:
    return 1.0 - math.exp(-rate * dt)


@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_posteriors_are_those_of_the_model_by_brute_force(seed, causal):
    rng = np.random.default_rng(seed)
    steps = [[0, 1], [0, 1, 2], [1, 2], [2], [3], [2, 3], [0, 3]]
    t = np.cumsum(rng.uniform(0.05, 0.6, len(steps)))
    if seed == 3:  # a long stretch with no moment: leaving and switching compete
        t[3:] += 200.0
    start = np.array([t[0] - 2.0, t[0], t[1], t[4]])  # track 0 old, the others young
    # fast rates so that every branch of the model weighs
    cfg = CarrierHmmConfig(entry_young_per_s=2.0, entry_old_per_s=0.3, leave_per_s=0.4,
                           switch_per_s=0.5, max_entry=0.6, young_s=1.0, link_window_s=0.0)
    lr = [{c: float(rng.normal(0, 1.5)) for c in s} for s in steps]
    step = np.array([k for k, s in enumerate(steps) for _ in s])
    col = np.array([c for s in steps for c in s])
    llr = np.array([lr[k][c] for k, s in enumerate(steps) for c in s])
    perm = rng.permutation(len(step))  # rows in any order
    got = np.empty(len(step))
    got[perm] = carrier_posteriors(step[perm], t, col[perm], start, llr[perm], cfg,
                                   causal=causal)
    want = _brute(steps, t, lr, start, {}, cfg, causal)  # no links: no pending states
    exp = np.array([want[k][c] for k, s in enumerate(steps) for c in s])
    np.testing.assert_allclose(got, exp, rtol=1e-9, atol=1e-12)
    assert ((got >= 0) & (got <= 1)).all()


def _brute(steps: list[list[int]], t: np.ndarray, lr: list[dict[int, float]],
           start: np.ndarray, links: dict[tuple[int, int], float],
           cfg: CarrierHmmConfig, causal: bool) -> list[dict[int, float]]:
    """Brute force over the paths of the model with pending tracklets and links (module
    docstring): states None (in no tracklet), ("P", j) (j ended, its carrier not found
    since, for at most ``link_window_s``) and the tracklets present."""
    dt_first = float(np.median(np.diff(t)))
    first_t: dict[int, float] = {}
    last_before: list[dict[int, float]] = []
    last: dict[int, float] = {}
    pending: list[list[int]] = []
    for s, cols in enumerate(steps):
        for c in cols:
            first_t.setdefault(c, float(t[s]))
        last_before.append(dict(last))
        pending.append(sorted(j for j, tl in last.items()
                              if j not in cols and t[s] - tl <= cfg.link_window_s))
        for c in cols:
            last[c] = float(t[s])

    def trans(prev, cur, s: int) -> float:
        cols, tt = steps[s], float(t[s])
        dt = dt_first if s == 0 else tt - t[s - 1]
        span = {c: min(dt, max(tt - start[c], 0.0) + dt_first) for c in cols}
        young = {c: tt - start[c] < cfg.young_s for c in cols}
        entry = {c: _p(cfg.entry_young_per_s if young[c] else cfg.entry_old_per_s, span[c])
                 for c in cols}
        total = sum(entry.values())
        if total > cfg.max_entry:
            entry = {c: e * cfg.max_entry / total for c, e in entry.items()}
            total = cfg.max_entry

        def free(c) -> float:
            if isinstance(c, tuple):
                return 0.0
            return 1.0 - total if c is None else entry[c]

        def pend(j: int, c) -> float:
            out = {}
            for k in cols:
                lk = 0.0
                if first_t[k] > last_before[s][j] and young[k]:
                    lk = links.get((j, k), 0.0) * _p(cfg.link_per_s, span[k])
                out[k] = entry[k] + lk
            tot = sum(out.values())
            if tot > cfg.max_link:
                out = {k: v * cfg.max_link / tot for k, v in out.items()}
            if c == ("P", j):
                return 1.0 - sum(out.values())
            return out.get(c, 0.0) if not isinstance(c, tuple) and c is not None else 0.0

        if prev is None:
            return free(cur)
        j = prev[1] if isinstance(prev, tuple) else prev
        if isinstance(prev, tuple) or prev not in cols:
            return pend(j, cur) if j in pending[s] else free(cur)
        n = len(cols)
        sw_rate = cfg.switch_per_s if n > 1 else 0.0
        p_out = _p(cfg.leave_per_s + sw_rate, dt)
        p_leave = p_out * cfg.leave_per_s / (cfg.leave_per_s + sw_rate)
        p_sw = p_out - p_leave
        out = p_leave * free(cur)
        if cur == prev:
            out += 1.0 - p_leave - p_sw
        elif cur is not None and not isinstance(cur, tuple):
            out += p_sw / (n - 1)
        return out

    out = []
    for k in range(len(steps)):
        upto = k + 1 if causal else len(steps)
        weight: dict = {}
        options = [[None, *[("P", j) for j in pending[s]], *steps[s]] for s in range(upto)]
        for path in itertools.product(*options):
            w, prev = 1.0, None
            for s in range(upto):
                w *= trans(prev, path[s], s)
                if w == 0.0:
                    break
                if path[s] is not None and not isinstance(path[s], tuple):
                    w *= math.exp(lr[s][path[s]])
                prev = path[s]
            weight[path[k]] = weight.get(path[k], 0.0) + w
        z = sum(weight.values())
        out.append({c: weight.get(c, 0.0) / z for c in steps[k]})
    return out


@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_posteriors_with_links_are_those_of_the_model_by_brute_force(seed, causal):
    """Tracklets 0 and 1 end; 2, 3 and 4 begin after them (2 and 3 links of 0 and 1, 4 a
    link of 0 too late for the window in seed 2); 0 comes back once (a gap)."""
    rng = np.random.default_rng(seed)
    steps = [[0, 1], [0, 1], [1], [2], [2, 3], [3], [3, 4], [0, 4]]
    t = np.cumsum(rng.uniform(0.1, 0.5, len(steps)))
    if seed == 2:
        t[6:] += 3.0
    start = np.array([t[0] - 2.0, t[0], t[3], t[4], t[6]])
    cfg = CarrierHmmConfig(entry_young_per_s=1.0, entry_old_per_s=0.3, leave_per_s=0.4,
                           switch_per_s=0.5, max_entry=0.6, young_s=1.0,
                           link_window_s=2.0, link_per_s=3.0, max_link=0.8)
    links = {(0, 2): 0.9, (1, 2): 0.3, (1, 3): 0.7, (0, 3): 0.05, (0, 4): 0.6}
    lr = [{c: float(rng.normal(0, 1.5)) for c in s} for s in steps]
    step = np.array([k for k, s in enumerate(steps) for _ in s])
    col = np.array([c for s in steps for c in s])
    llr = np.array([lr[k][c] for k, s in enumerate(steps) for c in s])
    lj, lk = np.array([k[0] for k in links]), np.array([k[1] for k in links])
    lw = np.array(list(links.values()))
    perm = rng.permutation(len(step))
    got = np.empty(len(step))
    got[perm] = carrier_posteriors(step[perm], t, col[perm], start, llr[perm], cfg,
                                   causal=causal, links=(lj, lk, lw))
    want = _brute(steps, t, lr, start, links, cfg, causal)
    exp = np.array([want[k][c] for k, s in enumerate(steps) for c in s])
    np.testing.assert_allclose(got, exp, rtol=1e-9, atol=1e-12)
    # the links carry belief: without them the new tracklets' posteriors differ
    plain = carrier_posteriors(step, t, col, start, llr, cfg, causal=causal)
    assert np.abs(plain - exp).max() > 1e-3


@pytest.mark.parametrize("y_other", [0.45, 0.5])
def test_someone_entering_an_empty_view_gets_no_extra_belief(y_other):
    """The carrier is never tracked; someone far away leaves the view at 5 s, no one is in
    view for 30 s, then someone walks ``y_other`` beside the tag for 10 s: never shown (a
    tracklet can be entered only since it exists, not over the empty stretch before)."""
    for seed in (1, 2, 3, 4):
        rng = np.random.default_rng(seed)
        tu = uwb_times(0, 50)
        tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.5), 0.05))})
        t_far, t_by = frame_times(0, 5), frame_times(35, 45)
        tr = track_table({9: (t_far, noisy(rng, walk(t_far, vx=0.5, y0=-6.0), 0.05)),
                          1: (t_by, noisy(rng, walk(t_by, vx=0.5, y0=y_other), 0.05))})
        assert (match(tags, tr, PARAMS).tag_id == "").all()


def test_the_entries_of_one_step_are_capped():
    # ten young tracklets born at once: the carrier enters one of them with probability
    # max_entry at most (all ratios 0: no evidence)
    cfg = CarrierHmmConfig(entry_young_per_s=100.0, max_entry=0.4)
    step = np.zeros(10, np.int64)
    post = carrier_posteriors(step, np.array([1.0]), np.arange(10), np.ones(10),
                              np.zeros(10), cfg)
    np.testing.assert_allclose(post.sum(), 0.4)
    np.testing.assert_allclose(post, 0.04)


def test_log_ratios_follow_the_table_and_say_nothing_without_a_distance():
    cfg = CarrierHmmConfig(evidence_weight=0.5, lr_distance_knots=(1.0, 3.0),
                           lr_log_ratio=(2.0, -2.0))
    got = log_ratios(np.array([0.0, 1.0, 2.0, 3.0, 9.0, np.nan]), cfg)
    np.testing.assert_allclose(got, [1.0, 1.0, 0.0, -1.0, -1.0, 0.0])
    d = np.linspace(0, 8, 200)
    assert np.all(np.diff(log_ratios(d, CarrierHmmConfig())) <= 1e-12)  # closer: stronger


def test_off_moment_rows_take_the_smaller_neighbour_within_their_tracklet():
    rng = np.random.default_rng(4)
    R = 300
    t = np.round(rng.uniform(0, 10, R), 1)
    trk = rng.integers(0, 6, R)
    post = np.where(rng.random(R) < 0.5, rng.random(R), np.nan)
    got = fill_off_moments(t, trk, post)
    for r in range(R):
        if np.isfinite(post[r]):
            assert got[r] == post[r]
            continue
        same = np.flatnonzero((trk == trk[r]) & np.isfinite(post))
        before = same[(t[same] < t[r]) | ((t[same] == t[r]) & (same < r))]
        after = same[(t[same] > t[r]) | ((t[same] == t[r]) & (same > r))]
        # neighbours in (time, row) order
        cand = []
        if len(before):
            cand.append(post[before[np.lexsort((before, t[before]))[-1]]])
        if len(after):
            cand.append(post[after[np.lexsort((after, t[after]))[0]]])
        assert got[r] == (min(cand) if cand else 0.0)


def test_config_is_validated():
    for kw in ({"reveal_posterior": 0.5}, {"reveal_posterior": 1.2}, {"max_entry": 1.0},
               {"evidence_weight": -1.0}, {"leave_per_s": math.inf},
               {"doubt_entry_young_per_s": -1.0}, {"doubt_leave_per_s": math.nan},
               {"lr_distance_knots": (1.0, 1.0)},
               {"lr_log_ratio": (1.0,)}, {"link_window_s": -1.0}, {"link_per_s": math.inf},
               {"link_sd_m": 0.0}, {"max_link": 1.0}):
        with pytest.raises(ValueError, match="carrier_hmm"):
            CarrierHmmConfig(**kw)


BURST_S, PERIOD_S, BURST_M = 2.0, 10.0, 2.0


def _bursts(seed: int, carrier_tracked: bool = True, y_other: float = -2.5,
            t_end: float = 30.0, switch_at: float | None = None, switch_m: float = 0.3):
    """Tag A on a walker, its readings 2 m off for 2 s in every 10 s (NLoS bursts): the
    mean distance is above ``c_th``. Tracks: the walker (1, unless untracked; from
    ``switch_at`` on it follows someone ``switch_m`` beside instead) and someone walking
    at ``y_other`` (2)."""
    rng = np.random.default_rng(seed)
    tu = uwb_times(0, t_end)
    xy = noisy(rng, walk(tu, vx=0.5), 0.05)
    xy[(tu % PERIOD_S) < BURST_S, 1] += BURST_M
    tags = tag_table({"A": (tu, xy)})
    tf = frame_times(0, 30)
    tracks = {2: (tf, noisy(rng, walk(tf, vx=0.5, y0=y_other), 0.05))}
    if carrier_tracked:
        own = noisy(rng, walk(tf, vx=0.5), 0.05)
        if switch_at is not None:
            own[tf > switch_at, 1] += switch_m
        tracks[1] = (tf, own)
    return tags, track_table(tracks)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_carrier_whose_tag_has_bursts_of_error_is_shown_between_them(seed):
    """The assignment's cost is the mean over the whole track: the bursts push it above
    ``c_th`` and the rules mask the carrier whole (``unassigned``). The carrier model sees
    that between the bursts no one else explains the tag: it reveals the carrier there
    (in the bursts ``tag_away`` keeps the rows masked), the other person never."""
    tags, tr = _bursts(seed)
    carrier = tr.track_id == 1
    rules = match(tags, tr, PARAMS, MatchingConfig(carrier_hmm=None))
    assert (rules.tag_id == "").all()
    ids = match(tags, tr, PARAMS)
    assert (ids.tag_id[carrier] == "A").mean() > 0.5
    assert (ids.tag_id[~carrier] == "").all()
    calm = carrier & (tr.t_s % PERIOD_S > BURST_S + 0.5)
    assert (ids.tag_id[calm] == "A").mean() > 0.85


@pytest.mark.parametrize("y_other", [0.3, 0.5, 1.0, 2.0])
def test_someone_near_a_bursty_tag_whose_carrier_is_untracked_is_never_shown(y_other):
    """The same tag, its carrier never tracked, and someone walking ``y_other`` beside it
    (at 2 m: where the bursts put the tag): never shown. (Without the bursts someone 0.4 m
    beside an untracked carrier fits the tag as well as a carrier does, and the rules show
    them as the model does: docs/RESULTS.md.)"""
    for seed in (1, 2, 3):
        tags, tr = _bursts(seed, carrier_tracked=False, y_other=y_other)
        assert (match(tags, tr, PARAMS).tag_id == "").all()


def test_the_model_reveals_nothing_once_the_tag_is_stale():
    """The readings stop at 26 s. The firm model alone (no loose variant to let its belief
    fade) stays sure of the carrier after that: the stale test masks them."""
    tags, tr = _bursts(1, t_end=26.0)
    assert (match(tags, tr, PARAMS, MatchingConfig(carrier_hmm=None)).tag_id == "").all()
    firm = MatchingConfig(carrier_hmm=CarrierHmmConfig(doubt_leave_per_s=None))
    post = tag_posteriors(tr.t_s, *_spans(tr), _row_dist(tags, tr, firm), firm)[0]
    assert (post[(tr.track_id == 1) & (tr.t_s > 28.0)] >= 0.9).any()
    ids = match(tags, tr, PARAMS, firm)
    assert (ids.tag_id[(tr.track_id == 1) & (tr.t_s < 20.0)] == "A").mean() > 0.3
    assert (ids.tag_id[tr.t_s > 26.0 + MatchingConfig().max_tag_gap_s] == "").all()


def test_a_decision_resting_on_the_tracks_continuity_alone_is_in_doubt():
    """One tracklet, close to the tag for 10 s, then 10 s where the tag says nothing (too
    uncertain): the firm model keeps the carrier on the track, the loosely holding one
    beside it (``doubt_leave_per_s``) lets the belief fade, so the rows long after the
    last evidence are masked (the tracker may have switched to someone else there)."""
    t = frame_times(0, 20)
    dist = np.where(t < 10.0, 0.5, np.nan)[None, :]
    row_track = np.zeros(len(t), np.int64)
    start, end = np.array([0.0]), np.array([20.0])

    def post(hmm):
        return tag_posteriors(t, row_track, start, end, dist,
                              MatchingConfig(carrier_hmm=hmm))[0]

    firm = post(CarrierHmmConfig(doubt_leave_per_s=None))
    doubt = post(CarrierHmmConfig())
    assert (firm[t < 10.0] >= 0.9).mean() > 0.5 and (firm[t > 15.0] >= 0.9).all()
    assert (doubt[(t > 3.0) & (t < 10.0)] >= 0.9).all()
    assert (doubt[t > 18.0] < 0.9).all()
    assert np.all(doubt <= firm + 1e-12)


def test_someone_beside_the_carrier_across_its_cuts_is_in_doubt_and_masked():
    """Someone walks 0.3 m beside the carrier throughout while the carrier's track is cut
    every 1.8 s: with costly cuts alone (no links, no doubt) the model is sure of the one
    beside (who pays for no cut); the cheap-cut model beside it
    (``doubt_entry_young_per_s``) puts that in doubt, and so do the links (the carrier's
    fragments continue one another): no one is shown."""
    tags, tracks, tr = _cut_carrier_with_bystander(24.0, 23.0, 22.0, 0.3)
    beside = tr.track_id == 1
    sure = match(tags, tr, PARAMS, MatchingConfig(
        carrier_hmm=CarrierHmmConfig(doubt_entry_young_per_s=None, link_window_s=0.0)))
    assert (sure.tag_id[beside] == "A").any()
    for hmm in (CarrierHmmConfig(), CarrierHmmConfig(link_window_s=0.0),
                CarrierHmmConfig(doubt_entry_young_per_s=None)):
        ids = match(tags, tr, PARAMS, MatchingConfig(carrier_hmm=hmm))
        assert (ids.tag_id == "").all()


def test_link_weights_follow_the_kernel():
    """A fragment that starts after another ended, within the window: its weight is the
    Gaussian kernel of the Mahalanobis distance to the predicted end; none before the end,
    past the window or far away."""
    cfg = CarrierHmmConfig(link_window_s=2.0, link_sd_m=0.5, link_sd_per_s=0.5)
    start = np.array([0.0, 10.5, 9.0, 13.0, 10.2])
    end = np.array([10.0, 20.0, 20.0, 20.0, 20.0])
    sxy = np.array([[0.0, 0.0], [5.5, 0.3], [5.0, 0.0], [6.0, 0.0], [20.0, 0.0]])
    exy = np.array([[5.0, 0.0], [0, 0], [0, 0], [0, 0], [0, 0]], float)
    v = np.array([[1.0, 0.0], [0, 0], [0, 0], [0, 0], [0, 0]], float)
    cov = np.zeros((5, 2, 2))
    j, k, w = link_weights(start, end, sxy, exy, v, cov, cov, cfg)
    assert j.tolist() == [0] and k.tolist() == [1]  # 2 starts before, 3 too late, 4 far
    sd = 0.5 + 0.5 * 0.5  # predicted (5.5, 0): 0.3 m off
    np.testing.assert_allclose(w, [math.exp(-0.5 * (0.3 / sd) ** 2)])
    none = link_weights(start, end, sxy, exy, v, cov, cov, replace(cfg, link_window_s=0.0))
    assert len(none[0]) == 0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_link_to_two_new_tracks_goes_to_the_one_the_tag_follows(seed):
    """The carrier's track ends at 10 s; 0.3 s later two tracks begin where it ended, the
    carrier's (the tag follows it) and a bystander's that turns away 1.5 m to the side:
    the link offers the belief to both and the tag decides: the bystander is never shown
    (with links and without) and the carrier's new track is (the rules show it here
    too: this is the links' privacy check, not their gain, which
    ``test_a_chain_links_only_a_fragment_that_starts_where_the_last_one_ended`` shows)."""
    rng = np.random.default_rng(seed)
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu, vx=0.5), 0.25))}, sigma=0.3)
    t1, t2 = frame_times(0.0, 10.0), frame_times(10.3, 13.0)
    by = walk(t2, vx=0.5) + np.column_stack([np.zeros(len(t2)),
                                              np.minimum(1.5, 1.5 * (t2 - 10.3))])
    tr = track_table({1: (t1, noisy(rng, walk(t1, vx=0.5), 0.05)),
                      2: (t2, noisy(rng, walk(t2, vx=0.5), 0.05)),
                      3: (t2, noisy(rng, by, 0.05))})
    linked = match(tags, tr, PARAMS)
    plain = match(tags, tr, PARAMS, MatchingConfig(
        carrier_hmm=CarrierHmmConfig(link_window_s=0.0)))
    assert (linked.tag_id[tr.track_id == 3] == "").all()
    assert (plain.tag_id[tr.track_id == 3] == "").all()
    assert (linked.tag_id[tr.track_id == 2] == "A").mean() > 0.8


def test_a_bystander_far_from_a_carrier_with_no_track_is_never_shown():
    """The carrier is never tracked; a bystander passes 1.5 m from the tag: masked."""
    rng = np.random.default_rng(2)
    tu = uwb_times(0, 20)
    tags = tag_table({"A": (tu, noisy(rng, walk(tu), 0.05))})
    tf = frame_times(0, 20)
    tr = track_table({1: (tf, noisy(rng, walk(tf, y0=1.5), 0.05))})
    assert (match(tags, tr, PARAMS).tag_id == "").all()
