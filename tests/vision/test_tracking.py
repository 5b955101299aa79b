"""Person tracking (OC-SORT via ``trackers``), heads carried, ids, offline helpers."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from optincam.io.tables import Detections, Frames
from optincam.vision.detectors import SavedDetections
from optincam.vision.tracking import (
    PersonTracker,
    PersonTrackerConfig,
    track_detections,
    track_people,
)

FPS = 10.0


def _scene(n_frames: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Two people walking towards each other's side (boxes (F, 2, 4)) and heads."""
    f = np.arange(n_frames)[:, None]
    cx = np.stack([100 + 4.0 * f[:, 0], 400 - 4.0 * f[:, 0]], 1)
    top = np.stack([np.full(n_frames, 50.0), np.full(n_frames, 250.0)], 1)
    h = np.array([160.0, 150.0])
    boxes = np.stack([cx - 0.2 * h, top, cx + 0.2 * h, top + h], -1)
    heads = np.stack([cx - 8, top + 2, cx + 8, top + 20], -1)
    return boxes, heads


def _run(tracker: PersonTracker, boxes: np.ndarray, heads: np.ndarray,
         missing: dict[int, list[int]] | None = None, t0: float = 0.0
         ) -> dict[int, dict[int, int]]:
    """frame -> {person index -> track id}."""
    out: dict[int, dict[int, int]] = {}
    for k in range(len(boxes)):
        idx = [i for i in range(boxes.shape[1]) if i not in (missing or {}).get(k, [])]
        rows = tracker.update(k, t0 + k / FPS, boxes[k, idx], np.full(len(idx), 0.9),
                              heads[k, idx])
        # Map rows back to persons via their (carried) head box.
        ids = {}
        for r in range(len(rows)):
            i = int(np.argmin(np.abs(heads[k, :, 0] - rows.head_xyxy[r, 0])))
            np.testing.assert_allclose(rows.head_xyxy[r], heads[k, i])
            np.testing.assert_allclose(rows.xyxy[r], boxes[k, i])
            assert rows.frame[r] == k and rows.t_s[r] == pytest.approx(t0 + k / FPS)
            ids[i] = int(rows.track_id[r])
        out[k] = ids
    return out


def test_ids_stable_through_a_short_miss_and_heads_carried() -> None:
    boxes, heads = _scene()
    tr = PersonTracker(PersonTrackerConfig(lost_track_s=1.0), frame_rate_hz=FPS)
    res = _run(tr, boxes, heads, missing={12: [0], 13: [0], 14: [0]})
    assert res[5].keys() == {0, 1}
    id0, id1 = res[5][0], res[5][1]
    assert id0 != id1
    assert sorted([id0, id1]) == [0, 1]  # fresh tracker: ids start at 0
    assert 0 not in res[13]  # missed
    for k in range(5, 30):
        if k not in (12, 13, 14):
            assert res[k][0] == id0, k  # the same id after the miss
        assert res[k][1] == id1


def test_long_miss_gives_a_new_id() -> None:
    boxes, heads = _scene(40)
    tr = PersonTracker(PersonTrackerConfig(lost_track_s=0.3), frame_rate_hz=FPS)
    res = _run(tr, boxes, heads, missing={k: [0] for k in range(10, 20)})
    assert res[30][0] != res[5][0]
    assert res[30][1] == res[5][1]


def test_reset_restarts_ids() -> None:
    boxes, heads = _scene(12)
    tr = PersonTracker(frame_rate_hz=FPS)
    first = _run(tr, boxes, heads)
    # Without reset, people appearing elsewhere later get new ids ...
    later = _run(tr, boxes + 1000.0, heads + 1000.0, t0=10.0)
    assert set(later[8].values()) == {2, 3}
    tr.reset()
    again = _run(tr, boxes, heads)
    assert first == again
    assert set(again[8].values()) == {0, 1}


def test_ids_are_per_tracker_instance() -> None:
    boxes, heads = _scene(12)
    a = PersonTracker(frame_rate_hz=FPS)
    _run(a, boxes, heads)
    b = PersonTracker(frame_rate_hz=FPS)
    res = _run(b, boxes, heads)
    assert set(res[8].values()) == {0, 1}


def test_update_rejects_bad_input() -> None:
    tr = PersonTracker()
    tr.update(0, 0.0, np.zeros((0, 4)), np.zeros(0))
    with pytest.raises(ValueError, match="increase"):
        tr.update(1, 0.0, np.zeros((0, 4)), np.zeros(0))
    with pytest.raises(ValueError, match="scores"):
        tr.update(2, 0.2, np.zeros((2, 4)), np.zeros(1))


def _detections(boxes: np.ndarray, heads: np.ndarray) -> Detections:
    n_f, n_p = boxes.shape[:2]
    frame = np.repeat(np.arange(n_f), n_p)
    return Detections.concat([
        Detections(frame=frame, class_name=["person"] * (n_f * n_p),
                   xyxy=boxes.reshape(-1, 4), score=np.full(n_f * n_p, 0.9)),
        Detections(frame=frame, class_name=["head"] * (n_f * n_p),
                   xyxy=heads.reshape(-1, 4), score=np.full(n_f * n_p, 0.8)),
    ])


def test_track_detections_offline_backfills_and_pairs_heads() -> None:
    boxes, heads = _scene(20)
    dets = _detections(boxes, heads)
    frames = Frames(frame=np.arange(20), t_s=np.arange(20) / FPS)
    tl = track_detections(dets, frames)
    assert sorted(np.unique(tl.track_id).tolist()) == [0, 1]
    assert len(tl) == 40  # every frame of both people, the first ones backfilled
    assert np.isfinite(tl.head_xyxy).all()  # heads paired with their bodies
    assert (tl.extra["synthetic"] == 0).all()
    assert (np.diff(tl.frame) >= 0).all()
    online = track_detections(dets, frames, PersonTrackerConfig(backfill=False))
    assert len(online) < 40  # OC-SORT withholds the first frames of new tracks
    # Same ids via SavedDetections (no video needed) and via Detections.
    via_saved = track_people(SavedDetections(dets), frames)
    np.testing.assert_array_equal(via_saved.track_id, tl.track_id)


def test_low_score_detections_are_not_tracked() -> None:
    boxes, heads = _scene(15)
    dets = _detections(boxes[:, :1], heads[:, :1])
    dets = Detections(dets.frame, dets.class_name, dets.xyxy, np.full(len(dets), 0.3))
    frames = Frames(frame=np.arange(15), t_s=np.arange(15) / FPS)
    assert len(track_detections(dets, frames)) == 0


class _FakeDetector:
    """Returns boxes drawn on the video: the bright rectangle of each frame."""

    needs_image = True

    def detect(self, frame_bgr: np.ndarray, frame: int = 0) -> Detections:
        mask = frame_bgr[..., 1] > 128
        ys, xs = np.nonzero(mask)
        box = [[xs.min(), ys.min(), xs.max() + 1, ys.max() + 1]]
        return Detections(frame=[frame], class_name=["person"], xyxy=box, score=[0.9])


def test_track_people_reads_the_video(tmp_path: Path) -> None:
    import cv2

    path = tmp_path / "v.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (160, 120))
    for k in range(12):
        img = np.zeros((120, 160, 3), np.uint8)
        img[30:90, 20 + 3 * k:44 + 3 * k] = 255
        wr.write(img)
    wr.release()
    frames = Frames(frame=np.arange(12), t_s=np.arange(12) / FPS)
    tl = track_people(_FakeDetector(), frames, path)
    assert len(tl) == 12 and set(tl.track_id.tolist()) == {0}
    np.testing.assert_allclose(tl.xyxy[:, 0], 20 + 3 * np.arange(12), atol=2)
    with pytest.raises(ValueError, match="video_path"):
        track_people(_FakeDetector(), frames)
    with pytest.raises(FileNotFoundError):
        track_people(_FakeDetector(), frames, tmp_path / "missing.avi")


def _dressed_meeting(n_frames: int = 40) -> tuple[Detections, Frames, list[np.ndarray]]:
    """Two people of one size walk into each other's place (motion alone contests the
    association where they meet), the one further away dressed red, the nearer one (a
    little lower in the image, drawn over the other) blue; the frames' images."""
    f = np.arange(n_frames)[:, None]
    cx = np.stack([200 + 8.0 * f[:, 0], 520 - 8.0 * f[:, 0]], 1)
    top = np.stack([np.full(n_frames, 100.0), np.full(n_frames, 102.0)], 1)
    hw = 24.0
    heads = np.stack([cx - hw / 2, top, cx + hw / 2, top + 1.2 * hw], -1)
    boxes = np.stack([cx - 1.4 * hw, top, cx + 1.4 * hw, top + 8 * 1.2 * hw], -1)
    images = []
    for k in range(n_frames):
        img = np.full((400, 760, 3), 90, np.uint8)
        for i, colour in enumerate(((30, 30, 220), (220, 60, 30))):  # BGR: red, blue
            x0, y0, x1, y1 = boxes[k, i].astype(int)
            img[y0:y1, x0:x1] = colour
        images.append(img)
    frames = Frames(frame=np.arange(n_frames), t_s=np.arange(n_frames) / FPS)
    return _detections(boxes, heads), frames, images


def test_the_frames_images_let_the_tracker_tell_two_people_apart() -> None:
    """Motion alone cuts both tracks where the two meet; with the images each person
    keeps one track through the meeting, on its own rows."""
    dets, frames, images = _dressed_meeting()
    motion = track_detections(dets, frames)
    looks = track_detections(dets, frames, images=zip(frames.frame.tolist(), images, strict=True))
    assert len(np.unique(motion.track_id)) > 2
    assert len(np.unique(looks.track_id)) == 2
    for tid in np.unique(looks.track_id):
        cx = 0.5 * (looks.xyxy[looks.track_id == tid, 0] + looks.xyxy[looks.track_id == tid, 2])
        assert (np.all(np.diff(cx) > 0) or np.all(np.diff(cx) < 0))  # one walker each
    # OC-SORT has no use for them: same tracks as without
    oc = PersonTrackerConfig(method="ocsort")
    np.testing.assert_array_equal(
        track_detections(dets, frames, oc,
                         images=zip(frames.frame.tolist(), images, strict=True)).track_id,
        track_detections(dets, frames, oc).track_id)


def test_images_out_of_step_are_refused_and_a_short_video_falls_back_to_motion() -> None:
    dets, frames, images = _dressed_meeting()
    with pytest.raises(ValueError, match="out of step"):
        track_detections(dets, frames, images=zip([1] * len(images), images, strict=True))
    # images for the first 10 frames only (the meeting is later): motion alone from there
    short = track_detections(dets, frames, images=zip(range(10), images[:10], strict=True))
    motion = track_detections(dets, frames)
    np.testing.assert_array_equal(short.track_id, motion.track_id)


def test_detection_on_every_other_frame_fills_the_skipped_ones_between() -> None:
    """The tracker skips the frames the detector did not run on (a skipped frame is not a
    miss: the tracks are confirmed and live on) and their rows are interpolated between
    the detected ones; online within the output delay only."""
    boxes, heads = _scene(20)
    frames = Frames(frame=np.arange(20), t_s=np.arange(20) / FPS)
    detected = np.arange(20) % 2 == 0
    dets = _detections(boxes, heads)
    dets = dets.select(np.isin(dets.frame, np.flatnonzero(detected)))  # what ran
    tl = track_detections(dets, frames, detected=detected)
    assert sorted(np.unique(tl.track_id).tolist()) == [0, 1]
    interp = tl.extra["interpolated"] > 0
    assert set(tl.frame[interp].tolist()) == set(range(1, 19, 2))  # the skipped ones
    assert not interp[np.isin(tl.frame, np.flatnonzero(detected))].any()
    # an interpolated box lies between its neighbours (the scene moves linearly)
    row = np.flatnonzero(interp & (tl.frame == 9) & (tl.track_id == 0))[0]
    both = [np.flatnonzero((tl.frame == f) & (tl.track_id == 0))[0] for f in (8, 10)]
    np.testing.assert_allclose(tl.xyxy[row], tl.xyxy[both].mean(0), atol=1e-6)
    # online at delay 0 nobody is filled in the skipped frames; with a delay they are
    causal = PersonTrackerConfig(backfill=False)
    assert not np.isin(track_detections(dets, frames, causal, detected=detected).frame,
                       np.flatnonzero(~detected)).any()
    delayed = replace(causal, causal_delay_s=0.2)
    got = track_detections(dets, frames, delayed, detected=detected)
    assert (got.extra["interpolated"] > 0).any()
    # every frame detected: a frame with nobody found is a miss, which kills tentative
    # tracks (so the mask matters)
    empty = track_detections(dets, frames)
    assert len(empty) < len(tl)
