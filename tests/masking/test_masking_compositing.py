"""Masking: the composite is the background except inside revealed boxes; the video."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from optincam.io.tables import Frames, Identities
from optincam.masking.background import RunningMedianBackground
from optincam.masking.masker import BoxMasker, render_masked


def images(rng, h=48, w=64):
    frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    bg = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    return frame, bg


def test_outside_boxes_is_background_inside_is_frame():
    rng = np.random.default_rng(0)
    frame, bg = images(rng)
    boxes = np.array([[5.2, 6.7, 20.1, 30.0], [40.0, -5.0, 70.0, 10.0],
                      [np.nan, 0, 1, 1], [30.0, 30.0, 30.0, 30.0]])
    m = BoxMasker(dilate_px=2, dilate_frac=0.1)
    out = m.composite(frame, bg, boxes)
    mask = m.mask(boxes, frame.shape)
    np.testing.assert_array_equal(out[~mask], bg[~mask])
    np.testing.assert_array_equal(out[mask], frame[mask])
    # The regions by hand: box 0 dilated by 2 + 0.1 * size, outward, clipped.
    x0 = int(np.floor(5.2 - (2 + 0.1 * 14.9)))
    y1 = int(np.ceil(30.0 + (2 + 0.1 * 23.3)))
    assert mask[10, x0] and not mask[10, x0 - 1]
    assert mask[y1 - 1, 10] and not mask[y1, 10]
    assert mask[0, 63]  # clipped box 1 reaches the corner
    assert out is not frame and out is not bg
    assert not np.shares_memory(out, frame)


def test_mask_equals_union_of_regions():
    rng = np.random.default_rng(1)
    boxes = np.sort(rng.uniform(-10, 80, (12, 2, 2)), axis=1).transpose(0, 2, 1).reshape(12, 4)
    boxes = boxes[:, [0, 2, 1, 3]]
    m = BoxMasker()
    ref = np.zeros((48, 64), bool)
    for x0, y0, x1, y1 in m.regions(boxes, (48, 64)):
        ref[y0:y1, x0:x1] = True
    np.testing.assert_array_equal(m.mask(boxes, (48, 64)), ref)


def test_no_identities_gives_the_background():
    rng = np.random.default_rng(2)
    frame, bg = images(rng)
    out = BoxMasker().composite(frame, bg, np.zeros((0, 4)))
    np.testing.assert_array_equal(out, bg)
    with pytest.raises(ValueError):
        BoxMasker().composite(frame, bg[:-1], np.zeros((0, 4)))


def write_video(path, frames, fps=10.0):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


def count_frames(path):
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


def moving_square_frames(n=15, h=48, w=64):
    bg = np.zeros((h, w, 3), np.uint8)
    bg[:, :, 1] = np.linspace(40, 200, w, dtype=np.uint8)[None, :]
    frames = []
    for k in range(n):
        f = bg.copy()
        x = 2 + 4 * k % (w - 10)
        f[10:22, x:x + 8] = (0, 0, 255)
        frames.append(f)
    return bg, frames


def test_render_masked_writes_every_frame_and_sidecar(tmp_path):
    bg, frames = moving_square_frames()
    video = tmp_path / "video.mp4"
    write_video(video, frames)
    n = len(frames)
    fr = Frames(np.arange(n), np.arange(n) / 10.0)
    ids = Identities(frame=np.arange(n), t_s=np.arange(n) / 10.0, track_id=np.ones(n),
                     xyxy=np.tile([2.0, 10.0, 10.0, 22.0], (n, 1)),
                     tag_id=np.array(["A"] * 5 + [""] * (n - 5), object),
                     confidence=np.ones(n))
    out = tmp_path / "out" / "masked.mp4"
    calls = []
    info = render_masked(video, fr, ids, out, background=bg,
                         progress=lambda i, k: calls.append((i, k)))
    assert info["frames_written"] == n == info["frames_expected"]
    assert info["revealed_boxes"] == 5
    assert count_frames(out) == n
    side = Frames.from_csv(out.parent / "masked_frames.csv")
    np.testing.assert_array_equal(side.frame, fr.frame)
    np.testing.assert_allclose(side.t_s, fr.t_s)
    assert calls[-1] == (n, n)
    # Unrevealed frames decode to (nearly, mp4v is lossy) the background.
    cap = cv2.VideoCapture(str(out))
    for k in range(n):
        ok, img = cap.read()
        assert ok
        if k >= 5:
            assert np.abs(img.astype(int) - bg).mean() < 4.0
    cap.release()
    # Default background (median of the video) and a streaming background also work.
    info = render_masked(video, fr, ids, tmp_path / "m2.mp4")
    assert info["frames_written"] == n
    info = render_masked(video, fr, ids, tmp_path / "m3.mp4",
                         background=RunningMedianBackground(step=4))
    assert count_frames(tmp_path / "m3.mp4") == n
