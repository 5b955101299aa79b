"""Debug video and bird's-eye plot: they run and show what they should."""

from __future__ import annotations

import cv2
import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.tables import Frames, Identities, TagTracks, Tracklets
from optincam.masking.birdseye import plot_birdseye, row_tags
from optincam.masking.debug import MAGENTA, render_debug, tag_points


def camera():
    # Looking straight down from 5 m: world (x, y) -> pixel (cx + f x / 5, cy + f y / 5).
    return CameraModel(K=[[50.0, 0, 80.0], [0, 50.0, 60.0], [0, 0, 1]], dist=[0, 0, 0, 0, 0],
                       R=np.diag([1.0, -1.0, -1.0]), t=[0.0, 0.0, 5.0], image_size=(160, 120))


def inputs(n=10):
    t = np.arange(n) / 10.0
    tags = TagTracks(t, np.full(n, "A", object), np.column_stack([t, np.zeros(n), np.ones(n)]),
                     np.broadcast_to(np.eye(2) * 0.01, (n, 2, 2)).copy(), np.zeros(n, np.int64))
    tr = Tracklets(np.concatenate([np.arange(n)] * 2), np.concatenate([t, t]),
                   np.repeat([1, 2], n), np.tile([60.0, 40.0, 90.0, 100.0], (2 * n, 1)),
                   np.ones(2 * n), np.column_stack([np.concatenate([t, t + 3]), np.zeros(2 * n)]),
                   head_xyxy=np.tile([68.0, 40.0, 82.0, 54.0], (2 * n, 1)))
    ids = Identities(tr.frame, tr.t_s, tr.track_id, tr.xyxy,
                     np.where(tr.track_id == 1, "A", ""), np.where(tr.track_id == 1, 0.9, 0.0))
    return tags, tr, ids, Frames(np.arange(n), t)


def test_tag_points_project_with_tag_height():
    tags, _, _, fr = inputs()
    ids, uv = tag_points(tags, fr.t_s, camera())
    assert ids == ["A"]
    # Tag at (t, 0, 1): camera depth 4 m -> u = 80 + 50 * t / 4, v = 60.
    np.testing.assert_allclose(uv[0, :, 0], 80 + 50 * fr.t_s / 4.0)
    np.testing.assert_allclose(uv[0, :, 1], 60.0)


def test_render_debug_draws_tag_points(tmp_path):
    tags, tr, ids, fr = inputs()
    video = tmp_path / "v.mp4"
    vw = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (160, 120))
    for _ in range(len(fr)):
        vw.write(np.full((120, 160, 3), 30, np.uint8))
    vw.release()
    info = render_debug(video, fr, ids, tr, tags, camera(), tmp_path / "debug.mp4")
    assert info["frames_written"] == len(fr)
    cap = cv2.VideoCapture(str(tmp_path / "debug.mp4"))
    ok, img = cap.read()
    cap.release()
    assert ok
    px = img[58:63, 78:83].reshape(-1, 3).mean(axis=0)  # the magenta tag point at (80, 60)
    assert np.abs(px - np.array(MAGENTA)).max() < 60


def test_birdseye_plot(tmp_path):
    tags, tr, ids, _ = inputs()
    rt = row_tags(tr, ids)
    assert (rt[tr.track_id == 1] == "A").all() and (rt[tr.track_id == 2] == "").all()
    out = plot_birdseye(tags, tr, ids, tmp_path / "plots" / "birdseye.png", title="x")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 100


def test_debug_frames_carry_a_legend_of_their_colours():
    """Every colour the debug video draws with is in its legend, which darkens only the
    top-left corner."""
    from optincam.masking import debug

    img = np.full((540, 960, 3), 180, np.uint8)
    debug.draw_legend(img)
    colours = {c for c, _ in debug.LEGEND}
    assert {debug.RED, debug.GREY, debug.MAGENTA, debug.ORANGE} <= colours
    for c in (debug.RED, debug.GREY, debug.MAGENTA, debug.ORANGE):
        assert (img[:200, :400] == c).all(axis=2).any(), c   # a swatch of each
    assert (img[300:, :] == 180).all() and (img[:, 600:] == 180).all()
    assert img[:120, :300].mean() < 120
    small = np.full((120, 160, 3), 180, np.uint8)
    debug.draw_legend(small)          # too narrow: the panel would cover the picture
    assert (small == 180).all()
