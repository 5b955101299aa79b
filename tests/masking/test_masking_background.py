"""Backgrounds: the median removes moving objects; bands, sampling, streaming."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from optincam.masking.background import (
    RunningMedianBackground,
    load_background,
    median_background,
    sample_indices,
    video_background,
)


def scene(n=21, h=40, w=60, seed=0):
    rng = np.random.default_rng(seed)
    bg = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    frames = []
    for k in range(n):
        f = bg.copy()
        x = (3 * k) % (w - 8)
        f[5:30, x:x + 8] = (255, 0, 255)  # a person walking across
        frames.append(f)
    return bg, frames


def test_median_removes_a_moving_object_exactly():
    bg, frames = scene()
    np.testing.assert_array_equal(median_background(frames), bg)
    np.testing.assert_array_equal(median_background(np.stack(frames), band_rows=7), bg)


def test_median_is_an_order_statistic_in_bands():
    rng = np.random.default_rng(1)
    stack = rng.integers(0, 256, (9, 13, 11, 3), dtype=np.uint8)
    ref = np.median(stack, axis=0)  # odd count: exact
    np.testing.assert_array_equal(median_background(stack, band_rows=3), ref)


def test_sample_indices():
    assert sample_indices(0, 50).tolist() == []
    assert sample_indices(5, 50).tolist() == [0, 1, 2, 3, 4]
    idx = sample_indices(1000, 50)
    assert len(idx) == 50 and idx[0] == 0 and idx[-1] == 999


def test_video_background_removes_the_mover_and_bands_agree(tmp_path):
    bg, frames = scene(n=31, h=48, w=64)
    bg = cv2.GaussianBlur(bg, (0, 0), 3)  # smooth, so the codec keeps it well
    frames = [bg.copy() for _ in frames]
    for k, f in enumerate(frames):
        x = (3 * k) % 56
        f[5:30, x:x + 8] = (255, 0, 255)
    path = tmp_path / "v.mp4"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    for f in frames:
        vw.write(f)
    vw.release()
    full = video_background(path, n_frames=31, n_samples=15)
    assert np.abs(full.astype(int) - bg).mean() < 6.0
    banded = video_background(path, n_frames=31, n_samples=15, max_memory_mb=0.05)
    np.testing.assert_array_equal(banded, full)
    with pytest.raises(OSError):
        video_background(tmp_path / "missing.mp4")


def test_running_median_converges_and_hides_the_start():
    bg, frames = scene(n=21)
    rb = RunningMedianBackground(step=8)
    first = rb.update(frames[0])
    # Initialised from a heavy blur of the first frame: the mover is not kept sharp.
    assert np.abs(first.astype(int) - frames[0]).mean() > 20
    for _ in range(6):
        for f in frames:
            out = rb.update(f)
    assert np.abs(out.astype(int) - bg).mean() < 8.0
    clean = RunningMedianBackground(init=bg)
    np.testing.assert_array_equal(clean.update(frames[0])[30:], bg[30:])


def test_load_background(tmp_path):
    img = np.full((8, 9, 3), 77, np.uint8)
    cv2.imwrite(str(tmp_path / "bg.png"), img)
    np.testing.assert_array_equal(load_background(tmp_path / "bg.png"), img)
    with pytest.raises(FileNotFoundError):
        load_background(tmp_path / "nope.png")


def test_running_background_warms_up_fast_then_slows_and_keeps_its_init_image():
    from optincam.masking.background import RunningMedianBackground

    init = np.zeros((20, 30, 3), np.uint8)
    bright = np.full((20, 30, 3), 200, np.uint8)
    rb = RunningMedianBackground(step=1, warm_step=4, warm_updates=5, init=init)
    got = [int(rb.update(bright)[0, 0, 0]) for _ in range(8)]
    assert got == [4, 8, 12, 16, 20, 21, 22, 23]  # 5 warm updates, then step 1
    assert (init == 0).all()  # the caller's image is never written
    # a pixel under a box does not move and does not use up its warm-up
    rb = RunningMedianBackground(step=1, warm_step=4, warm_updates=2, init=init)
    box = np.array([[0.0, 0.0, 9.0, 9.0]])
    for _ in range(3):
        out = rb.update(bright, box)
    assert out[0, 0, 0] == 0 and out[19, 29, 0] == 9  # free: 4 + 4 + 1
    out = rb.update(bright)
    assert out[0, 0, 0] == 4  # its first free update is a warm one
