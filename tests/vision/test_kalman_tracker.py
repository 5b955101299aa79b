"""The scale-aware Kalman tracker, gap interpolation, causal delays, learnt body
proportions, and the smoothing of head sizes for ground positions."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.geometry import CameraModel
from optincam.io.tables import Detections, Frames, Tracklets
from optincam.vision.ground import GroundConfig, ground_positions, smooth_log_head_width
from optincam.vision.kalman_tracker import KalmanPersonTracker, KalmanTrackerParams
from optincam.vision.pairing import BodyProportions, PairingConfig, pair_heads
from optincam.vision.tracking import (
    PersonTrackerConfig,
    interpolate_gaps,
    track_detections,
)

FPS = 10.0


def person(cx: float, top: float, head_w: float, body_h_heads: float = 8.0
           ) -> tuple[np.ndarray, np.ndarray]:
    """(person box, head box) of a person whose head is ``head_w`` pixels wide."""
    hh = 1.2 * head_w
    head = np.array([cx - head_w / 2, top, cx + head_w / 2, top + hh])
    h = body_h_heads * hh
    box = np.array([cx - 1.4 * head_w, top, cx + 1.4 * head_w, top + h])
    return box, head


def run(tracker: KalmanPersonTracker, frames: list[list[tuple[np.ndarray, np.ndarray]]]
        ) -> list[np.ndarray]:
    """Track frames of (box, head) lists; returns per frame the keys of the inputs."""
    return run_from(tracker, 0, frames)


def test_people_crossing_at_different_depths_keep_their_tracks():
    """A near person (big head) walks right, a far one (small head) left; their boxes
    overlap for several frames. IoU cannot tell them apart, the head size can."""
    frames = []
    for k in range(40):
        near = person(200 + 8.0 * k, 100, 30.0)
        far = person(520 - 8.0 * k, 110, 18.0)
        frames.append([near, far])
    keys = run(KalmanPersonTracker(), frames)
    near_keys = {int(k[0]) for k in keys}
    far_keys = {int(k[1]) for k in keys}
    assert len(near_keys) == 1 and len(far_keys) == 1 and near_keys != far_keys


def test_a_contested_association_cuts_rather_than_risking_a_swap():
    """Two people of the same size meet at the same place: their tracks are ended (new
    keys after the meeting), never continued onto the other person."""
    frames = []
    for k in range(40):
        a = person(200 + 8.0 * k, 100, 24.0)
        b = person(520 - 8.0 * k, 100, 24.0)
        frames.append([a, b])
    keys = run(KalmanPersonTracker(), frames)
    before = (int(keys[5][0]), int(keys[5][1]))
    after = (int(keys[35][0]), int(keys[35][1]))
    # after the meeting person A is never tracked under B's old key and vice versa
    assert after[0] != before[1] and after[1] != before[0]
    no_cut = KalmanPersonTracker(KalmanTrackerParams(contest_margin=None))
    keys2 = run(no_cut, frames)
    assert len({int(k[0]) for k in keys2}) <= len({int(k[0]) for k in keys})


def test_missed_frames_keep_the_track_and_long_misses_end_it():
    frames = [[person(200 + 5.0 * k, 100, 24.0)] for k in range(40)]
    for k in (10, 11, 12):
        frames[k] = []
    tr = KalmanPersonTracker(lost_track_s=1.0)
    keys = run(tr, frames)
    assert {int(k[0]) for k in keys if len(k)} == {int(keys[0][0])}
    short = KalmanPersonTracker(lost_track_s=0.2)
    keys = run(short, frames)
    assert keys[13][0] != keys[9][0]


def test_tentative_tracks_need_min_hits_and_ids_count_up():
    tr = KalmanPersonTracker(min_hits=3)
    outs = []
    for k in range(5):
        b, h = person(200 + 5.0 * k, 100, 24.0)
        outs.append(tr.step(k / FPS, b[None], np.array([0.9]), h[None]).track_id[0])
    assert outs[:2] == [-1, -1] and outs[2] == 0 and outs[4] == 0
    with pytest.raises(ValueError, match="increase"):
        tr.step(0.1, np.zeros((0, 4)), np.zeros(0))


def _detections(frames: list[list[tuple[np.ndarray, np.ndarray]]], drop_heads=()) -> Detections:
    parts = []
    for f, dets in enumerate(frames):
        for i, (b, h) in enumerate(dets):
            parts.append(Detections(frame=[f], class_name=["person"], xyxy=[b], score=[0.9]))
            if (f, i) not in drop_heads:
                parts.append(Detections(frame=[f], class_name=["head"], xyxy=[h], score=[0.9]))
    return Detections.concat(parts)


def test_offline_gaps_are_interpolated_and_online_only_within_the_delay():
    frames = [[person(200 + 5.0 * k, 100, 24.0)] for k in range(30)]
    for k in (10, 11, 12, 13):
        frames[k] = []
    dets = _detections(frames)
    fr = Frames(frame=np.arange(30), t_s=np.arange(30) / FPS)
    off = track_detections(dets, fr,
                           PersonTrackerConfig(method="kalman", interpolate_gaps_s=1.0))
    assert len(np.unique(off.track_id)) == 1
    assert len(off) == 30  # every frame, the 4 missed ones interpolated
    interp = off.extra["interpolated"] > 0
    assert interp.sum() == 4 and np.isnan(off.head_xyxy[interp]).all()
    np.testing.assert_allclose(off.xyxy[off.frame == 11],
                               [person(200 + 55.0, 100, 24.0)[0]], atol=1e-6)
    causal = track_detections(dets, fr, PersonTrackerConfig(method="kalman", backfill=False,
                                                            interpolate_gaps_s=1.0))
    assert causal.extra.get("interpolated", np.zeros(1)).sum() == 0
    assert len(causal) == 30 - 4 - 2  # missed frames, and the first two (unconfirmed)
    delayed = track_detections(dets, fr, PersonTrackerConfig(method="kalman", backfill=False,
                                                             causal_delay_s=0.25,
                                                             interpolate_gaps_s=1.0))
    # the two unconfirmed rows (confirmed 0.2 s later) and the last 2 missed frames
    # (their gap closed within 0.25 s) come back
    assert len(delayed) == 30 - 2
    assert set(delayed.frame[delayed.extra["interpolated"] > 0].tolist()) == {12, 13}
    # the default bridges blinks (0.3 s), not this 0.5 s gap
    assert len(track_detections(dets, fr)) == 26


def test_interpolate_gaps_respects_the_longest_gap():
    t = np.array([0.0, 0.1, 0.9, 1.0])
    tr = Tracklets(frame=np.array([0, 1, 9, 10]), t_s=t, track_id=np.zeros(4, int),
                   xyxy=np.tile([0.0, 0, 10, 20], (4, 1)), score=np.ones(4),
                   xy_world_m=np.zeros((4, 2)))
    fr = Frames(frame=np.arange(11), t_s=np.arange(11) / FPS)
    assert len(interpolate_gaps(tr, fr, 1.0)) == 11
    assert len(interpolate_gaps(tr, fr, 0.5)) == 4


def test_synthetic_boxes_use_the_learnt_body_proportions():
    props = BodyProportions(PairingConfig(min_pairs_to_learn=3))
    assert props.ratios() == (7.5, 2.5)
    for k in range(4):
        b, h = person(100 + 50 * k, 50, 20.0, body_h_heads=9.0)
        props.add(pair_heads(b[None], [0.9], h[None], [0.9]))
    hr, wr = props.ratios()
    assert hr == pytest.approx(9.0) and wr == pytest.approx(2.8)
    b, h = person(400, 60, 20.0, body_h_heads=9.0)
    lone = pair_heads(np.zeros((0, 4)), np.zeros(0), h[None], [0.9])
    assert lone.synthetic.all()
    fixed = props.resynthesise(lone)
    np.testing.assert_allclose(fixed.xyxy[0], b, atol=1e-6)


def _camera() -> CameraModel:
    return CameraModel(K=np.array([[800.0, 0, 480], [0, 800, 270], [0, 0, 1]]),
                       dist=np.zeros(5), R=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
                       t=np.array([0, 1.7, 0.0]), image_size=(960, 540))


def test_head_size_smoothing_cuts_the_depth_noise_and_is_causal_at_lag_zero():
    rng = np.random.default_rng(0)
    cam = _camera()
    n = 100
    t = np.arange(n) / FPS
    depth = 5.0 + 0.8 * t / 10  # walking slowly away
    w_true = cam.fx * 0.16 / depth
    w = w_true * (1 + 0.06 * rng.standard_normal(n))
    cx = 480 + 20 * np.sin(t)
    top = np.full(n, 200.0)
    heads = np.column_stack([cx - w / 2, top, cx + w / 2, top + 1.2 * w])
    boxes = np.column_stack([cx - 1.4 * w, top, cx + 1.4 * w, top + 9 * w])
    tr = Tracklets(frame=np.arange(n), t_s=t, track_id=np.zeros(n, int), xyxy=boxes,
                   score=np.ones(n), xy_world_m=np.full((n, 2), np.nan), head_xyxy=heads)
    raw = ground_positions(tr, cam, None, 0.16, GroundConfig(smooth_head_size=False))
    sm = ground_positions(tr, cam, None, 0.16)
    truth = cam.pixel_at_depth(np.column_stack([cx, top + 0.6 * w]), depth)[:, :2]
    e_raw = np.linalg.norm(raw.xy_world_m - truth, axis=1)
    e_sm = np.linalg.norm(sm.xy_world_m - truth, axis=1)
    assert np.sqrt(np.mean(e_sm**2)) < 0.5 * np.sqrt(np.mean(e_raw**2))
    assert np.isinf(sm.extra["ground_lag_s"]).all()
    assert (raw.extra["ground_lag_s"] == 0).all()
    # lag 0: the first 60 rows do not depend on what comes after
    cfg = GroundConfig(smooth_lag_s=0.0)
    a, va = smooth_log_head_width(tr.track_id, t, w, cfg)
    b, vb = smooth_log_head_width(tr.track_id[:60], t[:60], w[:60], cfg)
    np.testing.assert_allclose(a[:60], b)
    np.testing.assert_allclose(va[:60], vb)
    full, vfull = smooth_log_head_width(tr.track_id, t, w, GroundConfig())
    assert (vfull <= va + 1e-12).all()


def _shifted(p: tuple[np.ndarray, np.ndarray], du: float) -> tuple[np.ndarray, np.ndarray]:
    box, head = p
    d = np.array([du, 0.0, du, 0.0])
    return box + d, head + d


def _offset_at(tracker: KalmanPersonTracker, t: float, p: tuple[np.ndarray, np.ndarray],
               track: int, d2_target: float) -> float:
    """Horizontal shift of ``p`` at which its squared distance to ``track``'s prediction
    at ``t`` is ``d2_target`` (bisection on a copy of the tracker)."""
    import copy

    from optincam.vision.kalman_tracker import measurements

    probe = copy.deepcopy(tracker)
    probe._predict(t)

    def d2(du: float) -> float:
        box, head = _shifted(p, du)
        z, r = measurements(box[None], head[None], probe.params)
        return float(probe._innovations(np.array([track]), z, r)[0][0, 0])

    lo, hi = 0.0, 400.0
    assert d2(hi) > d2_target
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if d2(mid) < d2_target else (lo, mid)
    return 0.5 * (lo + hi)


def _walk(tracker: KalmanPersonTracker, n: int, xs: list[float]) -> list[np.ndarray]:
    return run_from(tracker, 0, [[person(x + 5.0 * k, 100, 24.0) for x in xs]
                                 for k in range(n)])


def run_from(tracker: KalmanPersonTracker, k0: int,
             frames: list[list[tuple[np.ndarray, np.ndarray]]]) -> list[np.ndarray]:
    """Track frames of (box, head) lists from frame ``k0`` on; returns per frame the keys
    of the inputs."""
    out = []
    for k, dets in enumerate(frames, start=k0):
        b = np.array([d[0] for d in dets]).reshape(-1, 4)
        h = np.array([d[1] for d in dets]).reshape(-1, 4)
        out.append(tracker.step(k / FPS, b, np.full(len(b), 0.9), h).key)
    return out


@pytest.mark.parametrize("rescue", [None, 16.3])
def test_an_isolated_jump_beyond_the_gate_is_rescued_by_the_wider_gate(rescue):
    """A person's box jumps beyond ``gate_chi2`` (a partly occluded box) and goes on
    from there: with ``rescue_gate_chi2`` the track keeps it, nobody else being near;
    without, the box starts a new track."""
    tr = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=rescue))
    keys = _walk(tr, 15, [200.0])
    own = int(keys[-1][0])
    p15 = person(200.0 + 5.0 * 15, 100, 24.0)
    du = _offset_at(tr, 1.5, p15, 0, 13.5)  # between 11.3 and 16.3
    k15 = run_from(tr, 15, [[_shifted(p15, du)]])[0]
    # the box stays where it jumped to (the person's visible part) and moves on
    later = run_from(tr, 16, [[_shifted(person(200.0 + 5.0 * k, 100, 24.0), du)]
                              for k in range(16, 30)])
    if rescue is None:
        assert int(k15[0]) != own
    else:
        assert int(k15[0]) == own
        assert {int(k[0]) for k in later} == {own}


def test_no_rescue_where_another_detection_or_track_is_near():
    """The wider gate is used only where the track and the detection are isolated: with
    a second detection within the wider gate of the track, or a second coasting track
    within it of the detection, the jumped box starts a track of its own."""
    base = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    _walk(base, 15, [200.0])
    p15 = person(275.0, 100, 24.0)
    du = _offset_at(base, 1.5, p15, 0, 13.5)
    # a second detection on the other side, also beyond the gate but within the wider one
    tr = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    own = int(_walk(tr, 15, [200.0])[-1][0])
    k15 = run_from(tr, 15, [[_shifted(p15, du), _shifted(p15, -du * 1.02)]])[0]
    assert own not in {int(k) for k in k15}
    # two tracks, both unseen in frame 15, and one box between them within the wider gate
    # of each: it could be either person
    two = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    keys = _walk(two, 15, [200.0, 200.0 + 2 * du])
    mid = _shifted(p15, du)
    k15 = run_from(two, 15, [[mid]])[0]
    assert int(k15[0]) not in {int(keys[-1][0]), int(keys[-1][1])}
    # the same box with only the first person tracked is rescued
    one = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    own = int(_walk(one, 15, [200.0])[-1][0])
    assert int(run_from(one, 15, [[mid]])[0][0]) == own


def test_no_rescue_where_a_detection_given_to_another_track_is_near():
    """A detection already given to someone else in this frame still counts against the
    isolation: another person crossing fast from the left is, in frame 15, within the
    wider gate of the first track (their own track takes their box), so the first
    person's jumped box is not given to the first track."""
    base = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    _walk(base, 15, [200.0])
    p15 = person(275.0, 100, 24.0)
    du = _offset_at(base, 1.5, p15, 0, 13.5)
    x_other = 275.0 - 1.05 * du  # the crosser's place in frame 15
    v_other = 20.0

    def frame(k: int) -> list[tuple[np.ndarray, np.ndarray]]:
        return [person(200.0 + 5.0 * k, 100, 24.0),
                person(x_other - v_other * (15 - k), 100, 24.0)]

    tr = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    keys = run_from(tr, 0, [frame(k) for k in range(15)])
    own, other = int(keys[-1][0]), int(keys[-1][1])
    assert own != other
    k15 = run_from(tr, 15, [[_shifted(p15, du), frame(15)[1]]])[0]
    assert int(k15[1]) == other  # the crosser keeps their track
    assert int(k15[0]) != own  # the jumped box is not given to the first track
    # without the crosser the same jumped box is rescued
    one = KalmanPersonTracker(KalmanTrackerParams(rescue_gate_chi2=16.3))
    own = int(_walk(one, 15, [200.0])[-1][0])
    assert int(run_from(one, 15, [[_shifted(p15, du)]])[0][0]) == own


def test_rescue_gate_is_validated():
    with pytest.raises(ValueError, match="rescue_gate_chi2"):
        KalmanTrackerParams(rescue_gate_chi2=0.0)
    with pytest.raises(ValueError, match="gate_chi2"):
        KalmanTrackerParams(rescue_gate_chi2=10.0)  # narrower than the gate (11.3)


# ---------------------------------------------------------------- appearance
def _look(bin_: int, d: int = 128) -> np.ndarray:
    h = np.zeros(d)
    h[bin_] = 1.0
    return h


def run_looks(tracker: KalmanPersonTracker,
              frames: list[list[tuple[np.ndarray, np.ndarray]]],
              looks: list[np.ndarray] | None) -> list[np.ndarray]:
    """As :func:`run`, each frame's detections with the histograms ``looks[k]``."""
    out = []
    for k, dets in enumerate(frames):
        b = np.array([d[0] for d in dets]).reshape(-1, 4)
        h = np.array([d[1] for d in dets]).reshape(-1, 4)
        out.append(tracker.step(k / FPS, b, np.full(len(b), 0.9), h,
                                looks=None if looks is None else looks[k]).key)
    return out


def _meeting(k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Two people of one size walk into each other's place (as in the contest test)."""
    return [person(200 + 8.0 * k, 100, 24.0), person(520 - 8.0 * k, 100, 24.0)]


def test_distinct_clothes_carry_both_tracks_through_a_contested_meeting():
    """Where motion alone contests the association (and cuts both tracks), differently
    dressed people keep one track each, the right one, through the meeting."""
    frames = [_meeting(k) for k in range(40)]
    looks = [np.stack([_look(0), _look(37)]) for _ in frames]
    keys = run_looks(KalmanPersonTracker(), frames, looks)
    assert len({int(k[0]) for k in keys}) == 1 and len({int(k[1]) for k in keys}) == 1
    assert int(keys[0][0]) != int(keys[0][1])
    cut = run_looks(KalmanPersonTracker(), frames, None)
    assert len({int(k[0]) for k in cut}) > 1  # motion alone cuts


def test_same_or_unknown_looks_leave_the_motion_decisions_unchanged():
    """Identical histograms (distance 0) and unknown ones (NaN) add nothing: the keys are
    those of motion alone; so is a tracker with appearance_weight None given looks."""
    frames = [_meeting(k) for k in range(40)]
    ref = run_looks(KalmanPersonTracker(), frames, None)
    same = [np.stack([_look(3), _look(3)]) for _ in frames]
    unknown = [np.full((2, 128), np.nan) for _ in frames]
    for looks, params in ((same, KalmanTrackerParams()), (unknown, KalmanTrackerParams()),
                          ([np.stack([_look(0), _look(37)]) for _ in frames],
                           KalmanTrackerParams(appearance_weight=None))):
        keys = run_looks(KalmanPersonTracker(params), frames, looks)
        assert all(np.array_equal(a, b) for a, b in zip(keys, ref, strict=True))


def test_an_empty_frame_with_looks_is_tracked():
    """A frame without detections (an empty image, its (0, D) histograms) keeps the
    tracks, which go on with their detections after it."""
    frames = [[person(200 + 5.0 * k, 100, 24.0)] if k != 5 else [] for k in range(10)]
    looks = [_look(0)[None] if k != 5 else np.zeros((0, 128)) for k in range(10)]
    keys = run_looks(KalmanPersonTracker(), frames, looks)
    assert len(keys[5]) == 0
    assert int(keys[4][0]) == int(keys[6][0]) == int(keys[0][0])


def test_looks_never_associate_beyond_the_motion_gate():
    """A person vanishes and someone dressed the same appears far away: a new track."""
    frames = [[person(200 + 5.0 * k, 100, 24.0)] for k in range(10)]
    frames += [[person(700 + 5.0 * k, 100, 24.0)] for k in range(10)]
    looks = [_look(0)[None] for _ in frames]
    keys = run_looks(KalmanPersonTracker(), frames, looks)
    assert int(keys[5][0]) != int(keys[15][0])


def test_a_track_keeps_a_running_look_of_its_detections():
    """The track's look is the running mean of its detections' histograms, each new one
    weighted ``1 - exp(-dt / appearance_memory_s)``: the same memory in time at 10 and at
    30 frames per second."""
    looks = {}
    for fps in (10.0, 30.0):
        tr = KalmanPersonTracker(KalmanTrackerParams(appearance_memory_s=1.0))
        n = int(fps) + 1  # one second of frames after the first
        for k in range(n):
            box, head = person(200 + 50.0 * k / fps, 100, 24.0)
            tr.step(k / fps, box[None], np.full(1, 0.9), head[None],
                    looks=_look(0 if k == 0 else 1)[None])
        assert tr._look is not None
        looks[fps] = tr._look[0, :2]
    np.testing.assert_allclose(looks[10.0], [np.exp(-1.0), 1 - np.exp(-1.0)], atol=1e-9)
    np.testing.assert_allclose(looks[30.0], looks[10.0], atol=1e-9)


def test_appearance_parameters_are_validated():
    with pytest.raises(ValueError, match="appearance_weight"):
        KalmanTrackerParams(appearance_weight=-1.0)
    with pytest.raises(ValueError, match="appearance_memory_s"):
        KalmanTrackerParams(appearance_memory_s=0.0)
