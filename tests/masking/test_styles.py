"""Masking styles (background, blur, pixelate, fill) and the opt-out mode."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.io.tables import Frames, Identities
from optincam.masking.masker import BoxMasker, RevealPlan, render_masked
from optincam.masking.styles import MaskStyle, hidden_image


def noisy_frame(seed=0, shape=(120, 160, 3)):
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


def test_blur_and_pixelate_destroy_detail_but_keep_the_mean():
    f = noisy_frame()
    for style in ("blur", "pixelate"):
        h = hidden_image(f, None, MaskStyle(style)).astype(float)
        assert h.shape == f.shape
        assert h.std() < 0.2 * f.astype(float).std()          # the texture is gone
        assert abs(h.mean() - f.mean()) < 5                    # the scene's brightness stays


def test_pixelate_makes_constant_blocks():
    f = noisy_frame(shape=(100, 200, 3))
    h = hidden_image(f, None, MaskStyle("pixelate", block_frac=0.05))   # 10-px blocks
    assert (h[:10, :10] == h[0, 0]).all() and (h[10:20, 10:20] == h[10, 10]).all()
    assert not (h[0, 0] == h[10, 10]).all()


def test_fill_and_background():
    f = noisy_frame()
    assert (hidden_image(f, None, MaskStyle("fill", fill_bgr=(1, 2, 3))) == (1, 2, 3)).all()
    bg = np.zeros_like(f)
    assert hidden_image(f, bg, MaskStyle()) is bg
    with pytest.raises(ValueError, match="needs a background"):
        hidden_image(f, None, MaskStyle())


def test_bad_style_values_are_errors():
    with pytest.raises(ValueError, match="style"):
        MaskStyle("sepia")
    with pytest.raises(ValueError, match="fill_bgr"):
        MaskStyle("fill", fill_bgr=(0, 0, 300))


def identities(tag=("a", ""), conf=(1.0, 0.0)):
    return Identities(frame=[0, 0], t_s=[0.0, 0.0], track_id=[1, 2],
                      xyxy=[[10, 10, 40, 60], [80, 20, 120, 100]], tag_id=list(tag),
                      confidence=list(conf))


def test_opt_in_plan_shows_the_tagged_and_hides_the_rest():
    shown, tracks, hidden = RevealPlan(identities()).rows(0)
    assert tracks.tolist() == [1] and len(hidden) == 1
    frame = noisy_frame()
    out, n = RevealPlan(identities()).compose(frame, np.zeros_like(frame), BoxMasker(0, 0), 0)
    assert n == 1
    assert (out[10:60, 10:40] == frame[10:60, 10:40]).all()
    assert (out[:, 80:] == 0).all() and (out[:5] == 0).all()


def test_opt_out_hides_the_tagged_and_the_doubtful_and_shows_everything_else():
    frame = noisy_frame()
    hide = np.zeros_like(frame)
    # row 2 has no tag but a carrier posterior of 5 %: opt-out hides it too
    plan = RevealPlan(identities(conf=(1.0, 0.05)), opt_out=True)
    out, n = plan.compose(frame, hide, BoxMasker(0, 0), 0)
    assert n == 0
    assert (out[10:60, 10:40] == 0).all() and (out[20:100, 80:120] == 0).all()
    assert (out[:, 50:70] == frame[:, 50:70]).all()         # nobody there: the frame
    # a bystander whose posterior is below 1 % is shown
    out, _ = RevealPlan(identities(conf=(1.0, 0.001)), opt_out=True).compose(
        frame, hide, BoxMasker(0, 0), 0)
    assert (out[20:100, 80:120] == frame[20:100, 80:120]).all()


def test_render_masked_with_blur_writes_a_blurred_video(tmp_path):
    import cv2

    video = tmp_path / "v.mp4"
    frames = [noisy_frame(k) for k in range(3)]
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (160, 120))
    for f in frames:
        w.write(f)
    w.release()
    fr = Frames(frame=[0, 1, 2], t_s=[0.0, 0.1, 0.2])
    ids = Identities(frame=[0], t_s=[0.0], track_id=[1], xyxy=[[10, 10, 40, 60]],
                     tag_id=["a"], confidence=[1.0])
    info = render_masked(video, fr, ids, tmp_path / "m.mp4", style=MaskStyle("blur"))
    assert info["frames_written"] == 3
    cap = cv2.VideoCapture(str(tmp_path / "m.mp4"))
    ok, out = cap.read()
    assert ok
    # outside the revealed box the frame's noise is smoothed away
    assert out[70:, 60:].astype(float).std() < 0.3 * frames[0][70:, 60:].astype(float).std()
