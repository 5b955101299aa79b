"""The occupancy median: a clean background from a crowd, the still person, edge cases,
and the box-aware running median."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.masking.background import (
    FILL_GREY,
    RunningMedianBackground,
    default_min_free,
    grow_boxes,
    median_background,
    occupancy_mask,
    occupancy_median_background,
    sample_indices,
)
from optincam.sim import SceneConfig, make_layout, simulate
from optincam.sim.render import person_colours, render_background, render_frame

WRONG_LEVEL = 40
"""A pixel is wrong when a channel is more than this many levels off the empty room:
above the floor's texture contrast within a few pixels (grain std 4, checker 16, stains)
so that a crowd member's colour counts and inpainted floor mostly does not; the grout
lines (40 darker) are at the edge."""


def wrong_share(img: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    """Share of the pixels in ``where`` that are more than WRONG_LEVEL off ``truth``."""
    d = np.abs(img.astype(np.int16) - truth).max(axis=-1) > WRONG_LEVEL
    return float(d[where].mean())


@pytest.fixture(scope="module")
def crowd():
    """20 people for 60 s, 30 evenly spaced frames rendered in memory, their true person
    boxes (body and head) and the simulated detector's person boxes."""
    cfg = SceneConfig(n_people=20, n_tags=1, duration_s=60.0)
    rng = np.random.default_rng(0)
    layout = make_layout(cfg, rng)
    scene = simulate(cfg, rng, layout=layout)
    bg = render_background(layout)
    view, det = scene.view, scene.detections
    colours = person_colours(layout.texture_seed, len(scene.people.person_id))
    frames, true_boxes, det_boxes = [], [], []
    for t in sample_indices(len(scene.frames), 30):
        show = view.present[t] & (view.in_image[t] > 0)
        frames.append(render_frame(bg, view.body_xyxy[t], view.head_xyxy[t],
                                   view.depth_m[t], show, colours))
        true_boxes.append(view.person_xyxy[t][show])
        det_boxes.append(det.xyxy[(det.frame == t) & (det.class_name == "person")])
    frames = np.stack(frames)
    walked = (frames != bg).any(axis=-1).any(axis=0)  # someone was drawn there
    return bg, frames, true_boxes, det_boxes, walked


def test_plain_median_keeps_a_ghost_crowd_the_occupancy_median_does_not(crowd):
    """20 people, 60 s, 30 samples (seed 0; the walking area = pixels any person covers
    in a sample). Wrong pixels (> 40 levels off the empty room) in the walking area: the
    plain median about 20 %; the occupancy median with the true boxes under half that, all
    of them inside the inpainted part of the area (every trusted pixel is exactly the
    empty room); the "median" fallback instead of inpainting more than twice as many."""
    bg, frames, true_boxes, _, walked = crowd
    plain = wrong_share(median_background(frames), bg, walked)
    assert plain > 0.15

    res = occupancy_median_background(frames, true_boxes)
    assert res.min_free == default_min_free(30) == 5
    trusted = ~res.filled
    np.testing.assert_array_equal(res.image[trusted], bg[trusted])
    assert (res.n_free[res.filled] < 5).all() and (res.n_free[trusted] >= 5).all()
    filled_share = float(res.filled[walked].mean())
    assert 0.2 < filled_share < 0.5
    clean = wrong_share(res.image, bg, walked)
    assert clean < 0.12 and clean < plain / 2

    widened = occupancy_median_background(frames, true_boxes, fallback="median")
    np.testing.assert_array_equal(widened.image[trusted], bg[trusted])
    assert wrong_share(widened.image, bg, walked) > 2 * clean


def test_detector_boxes_still_remove_most_of_the_ghost(crowd):
    """With the simulated detector's person boxes (noisy edges, misses, false positives,
    occluded people not detected) the occupancy median still leaves under 40 % of the
    plain median's wrong pixels in the walking area."""
    bg, frames, _, det_boxes, walked = crowd
    plain = wrong_share(median_background(frames), bg, walked)
    res = occupancy_median_background(frames, det_boxes)
    assert wrong_share(res.image, bg, walked) < 0.4 * plain


def still_person_scene(n: int = 15):
    """A person standing at the same place in all n frames, one walking past.

    Returns the empty room, the frames, each frame's boxes, and the still person's pixels.
    """
    cfg = SceneConfig(n_people=2, n_tags=1, duration_s=2.0, image_size=(320, 180))
    layout = make_layout(cfg, np.random.default_rng(3))
    bg = render_background(layout)
    colours = {"shirt": np.array([[255, 0, 255], [0, 255, 0]]),
               "trousers": np.array([[255, 0, 0], [0, 0, 255]]),
               "skin": np.array([[0, 255, 255], [0, 128, 255]]),
               "hair": np.array([[0, 0, 0], [255, 255, 255]])}
    still_body, still_head = np.array([140.0, 60, 180, 160]), np.array([150.0, 42, 170, 60])
    frames, boxes = [], []
    for k in range(n):
        x = 10.0 + 20 * k
        body = np.stack([still_body, [x, 70, x + 30, 170]])
        head = np.stack([still_head, [x + 7, 55, x + 23, 70]])
        frames.append(render_frame(bg, body, head, np.array([5.0, 4.0]),
                                   np.ones(2, bool), colours))
        boxes.append(np.array([[140.0, 42, 180, 160], [x, 55, x + 30, 170]]))
    person = (np.stack(frames) != bg).any(axis=-1).all(axis=0)
    return bg, np.stack(frames), boxes, person


def test_a_person_standing_still_is_reported_and_not_returned():
    """Fail closed: the still person's pixels are never free, so they are reported as
    filled (n_free 0) and inpainted from the room around them; none of them keeps the
    person's colour. The plain median and the "median" fallback show the person."""
    bg, frames, boxes, person = still_person_scene()
    assert person.sum() > 2000
    res = occupancy_median_background(frames, boxes)
    assert res.filled[person].all() and (res.n_free[person] == 0).all()
    near_person = (np.abs(res.image.astype(np.int16) - frames[0]).max(axis=-1) < 30)[person]
    assert near_person.mean() < 0.02
    assert np.abs(res.image.astype(np.int16) - bg)[person].mean() < 20
    # The walker is gone wherever a pixel had enough free samples.
    np.testing.assert_array_equal(res.image[~res.filled], bg[~res.filled])

    np.testing.assert_array_equal(median_background(frames)[person], frames[0][person])
    widened = occupancy_median_background(frames, boxes, fallback="median")
    np.testing.assert_array_equal(widened.image[person], frames[0][person])


def test_running_median_with_boxes_does_not_absorb_a_still_person():
    bg, frames, boxes, person = still_person_scene()
    blind, aware = RunningMedianBackground(step=16, init=bg), RunningMedianBackground(
        step=16, init=bg)
    for _ in range(4):
        for f, b in zip(frames, boxes, strict=True):
            out_blind = blind.update(f)
            out_aware = aware.update(f, b)
    # Without boxes the person is absorbed (to within the step), with boxes never.
    assert np.abs(out_blind[person].astype(int) - frames[0][person]).max() < 16
    np.testing.assert_array_equal(out_aware[person], bg[person])
    assert (aware.n_free[person] == 0).all() and (aware.n_free.max() == 4 * len(frames))
    assert (blind.n_free == 4 * len(frames)).all()


def test_running_median_first_frame_with_boxes_is_inpainted_before_the_blur():
    bg, frames, boxes, person = still_person_scene()
    magenta = np.array([255, 0, 255])
    first_blind = RunningMedianBackground().update(frames[0]).astype(float)
    first_aware = RunningMedianBackground().update(frames[0], boxes[0]).astype(float)
    dist_blind = np.abs(first_blind[person] - magenta).mean()
    dist_aware = np.abs(first_aware[person] - magenta).mean()
    assert dist_aware > dist_blind + 20
    assert np.abs(first_aware[person] - bg[person]).mean() < np.abs(
        first_blind[person] - bg[person]).mean()


def test_running_median_all_occupied_first_frame_is_grey():
    f = np.full((10, 12, 3), 200, np.uint8)
    rb = RunningMedianBackground()
    np.testing.assert_array_equal(rb.update(f, [[-5, -5, 20, 20]]), FILL_GREY)


def reference(frames: np.ndarray, occ: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel: the upper median of the free samples (sorted[f // 2]); n_free."""
    n, h, w, c = frames.shape
    out = np.zeros((h, w, c), np.uint8)
    nf = (~occ).sum(axis=0)
    for y in range(h):
        for x in range(w):
            s = np.sort(frames[~occ[:, y, x], y, x], axis=0)
            if len(s):
                out[y, x] = s[len(s) // 2]
    return out, nf


def test_free_median_is_the_upper_median_of_the_free_samples_in_every_band():
    rng = np.random.default_rng(5)
    n, h, w = 12, 23, 17
    frames = rng.integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    frames[rng.random((n, h, w)) < 0.1] = 255  # real 255s are not mistaken for sentinels
    boxes = []
    for _ in range(n):
        x1, y1 = rng.uniform(-5, w, 3), rng.uniform(-5, h, 3)
        boxes.append(np.column_stack([x1, y1, x1 + rng.uniform(1, 9, 3),
                                      y1 + rng.uniform(1, 9, 3)]))
    occ = np.stack([occupancy_mask(b, (w, h), 0.0, 0.0) for b in boxes])
    ref, nf = reference(frames, occ)
    assert len(np.unique(nf)) > 3
    for band in (1, 5, 64):
        res = occupancy_median_background(frames, boxes, margin_frac=0.0, margin_px=0.0,
                                          min_free=1, fallback="median", band_rows=band)
        np.testing.assert_array_equal(res.n_free, nf)
        ok = nf >= 1
        np.testing.assert_array_equal(res.image[ok], ref[ok])
        np.testing.assert_array_equal(res.image[~ok], median_background(frames)[~ok])


def test_no_boxes_equals_the_plain_median():
    rng = np.random.default_rng(1)
    frames = rng.integers(0, 256, (10, 20, 30, 3), dtype=np.uint8)
    plain = median_background(frames)
    for boxes in ([None] * 10, [np.zeros((0, 4))] * 10, [[]] * 10):
        res = occupancy_median_background(list(frames), boxes, band_rows=7)
        np.testing.assert_array_equal(res.image, plain)
        assert (res.n_free == 10).all() and not res.filled.any()


def test_nan_boxes_are_ignored_and_boxes_may_leave_the_image():
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 256, (9, 30, 40, 3), dtype=np.uint8)
    valid = np.array([[-20.0, -10, 10, 12], [35, 25, 90, 80]])  # partly outside
    nan = np.array([[np.nan, 1, 5, 5], [2, 2, np.nan, np.nan]])
    outside = np.array([[50.0, 0, 60, 10], [0, -30, 10, -1]])  # entirely outside
    clean = occupancy_median_background(frames, [valid] * 9, margin_frac=0, margin_px=0)
    noisy = occupancy_median_background(frames, [np.vstack([valid, nan, outside])] * 9,
                                        margin_frac=0, margin_px=0)
    np.testing.assert_array_equal(noisy.image, clean.image)
    np.testing.assert_array_equal(noisy.n_free, clean.n_free)
    expected = np.full((30, 40), 9)
    expected[0:12, 0:10] = 0
    expected[25:30, 35:40] = 0
    np.testing.assert_array_equal(clean.n_free, expected)
    # Infinite edges are clipped to the image: the box covers the whole height.
    inf = occupancy_median_background(frames, [[[5, -np.inf, 8, np.inf]]] * 9,
                                      margin_frac=0, margin_px=0)
    assert (inf.n_free[:, 5:8] == 0).all() and (inf.n_free[:, :5] == 9).all()


def test_one_frame():
    frame = np.random.default_rng(3).integers(0, 256, (20, 25, 3), dtype=np.uint8)
    res = occupancy_median_background(frame[None], [None])
    np.testing.assert_array_equal(res.image, frame)
    assert res.min_free == 1
    res = occupancy_median_background([frame], [[[5, 5, 10, 10]]], margin_frac=0,
                                      margin_px=0)
    np.testing.assert_array_equal(res.filled, res.n_free == 0)
    assert res.filled[5:10, 5:10].all() and res.filled.sum() == 25
    np.testing.assert_array_equal(res.image[~res.filled], frame[~res.filled])


def test_everything_occupied_gives_flat_grey():
    frames = np.full((4, 10, 10, 3), 250, np.uint8)
    res = occupancy_median_background(frames, [[[-1, -1, 11, 11]]] * 4)
    assert res.filled.all()
    np.testing.assert_array_equal(res.image, FILL_GREY)


def test_margin_and_min_free_defaults():
    # 100 x 200 box: 0.05 * size + 2 px per edge -> 7 px left/right, 12 px top/bottom.
    g = grow_boxes([[100.0, 50, 200, 250]], (1000, 1000))
    assert g.tolist() == [[93, 38, 207, 262]]
    assert grow_boxes([[200.0, 250, 100, 50]], (1000, 1000)).tolist() == g.tolist()
    assert grow_boxes([[0.5, 0.5, 1.5, 1.5]], (3, 3), 0.0, 0.0).tolist() == [[0, 0, 2, 2]]
    assert [default_min_free(n) for n in (1, 2, 3, 10, 30, 50, 100)] == [1, 2, 3, 3, 5, 8,
                                                                        15]


def test_invalid_arguments():
    frames = np.zeros((3, 4, 5, 3), np.uint8)
    with pytest.raises(ValueError, match="box lists"):
        occupancy_median_background(frames, [None] * 2)
    with pytest.raises(ValueError, match="min_free"):
        occupancy_median_background(frames, [None] * 3, min_free=0)
    with pytest.raises(ValueError, match="fallback"):
        occupancy_median_background(frames, [None] * 3, fallback="mean")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one"):
        occupancy_median_background([], [])
    with pytest.raises(ValueError, match="uint8"):
        occupancy_median_background(frames.astype(np.float32), [None] * 3)
    with pytest.raises(ValueError, match="shape"):
        occupancy_median_background([frames[0], np.zeros((5, 5, 3), np.uint8)], [None] * 2)
