"""Body histograms and the appearance check."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.io.tables import Identities, Tracklets
from optincam.vision.appearance import (
    AppearanceConfig,
    appearance_check,
    body_histograms,
    row_histograms,
)

RED, BLUE = (30, 30, 220), (220, 60, 30)
W, H = 320, 240


def _switching_track(n: int = 40, switch: int = 20):
    """One track following a red-shirted person, then (from row ``switch``) a blue one
    beside them; a second, blue track throughout; every row revealed."""
    frame = np.repeat(np.arange(n), 2)
    tid = np.tile([1, 2], n)
    x = np.where(tid == 1, 100.0, 220.0)
    xyxy = np.column_stack([x - 15, np.full(2 * n, 60.0), x + 15, np.full(2 * n, 150.0)])
    trk = Tracklets(frame=frame, t_s=frame / 10.0, track_id=tid, xyxy=xyxy,
                    score=np.full(2 * n, 0.9), xy_world_m=np.full((2 * n, 2), np.nan))
    images = []
    for f in range(n):
        img = np.full((H, W, 3), 90, np.uint8)
        img[60:150, 85:115] = RED if f < switch else BLUE
        img[60:150, 205:235] = BLUE
        images.append((f, img))
    ids = Identities(frame=frame, t_s=trk.t_s, track_id=tid, xyxy=xyxy,
                     tag_id=np.where(tid == 1, "tag0", "tag1").astype(object),
                     confidence=np.full(2 * n, 0.8),
                     extra={"mask_reason": np.full(2 * n, "", dtype=object)})
    return trk, images, ids


def test_check_masks_the_rows_after_a_switch_of_person():
    # 30 rows of the red person, then 10 of the blue one beside them
    trk, images, ids = _switching_track(40, 30)
    hist = row_histograms(trk, images)
    out = appearance_check(ids, trk, hist)
    one = trk.track_id == 1
    assert out.revealed[one & (trk.frame < 25)].all()  # well before the switch: shown
    assert not out.revealed[one & (trk.frame >= 33)].any()  # the blue person: masked
    assert (out.extra["mask_reason"][~out.revealed] == "appearance_changed").all()
    assert (out.confidence[~out.revealed] == 0).all()
    assert out.revealed[trk.track_id == 2].all()  # the blue track is itself throughout
    # nothing changes where a track keeps its look
    same = appearance_check(ids, trk, hist, AppearanceConfig(check_threshold=1.0))
    np.testing.assert_array_equal(same.tag_id, ids.tag_id)


def test_causal_check_uses_only_the_rows_so_far():
    trk, images, ids = _switching_track(40, 25)
    hist = row_histograms(trk, images)
    out = appearance_check(ids, trk, hist, causal=True)
    one = trk.track_id == 1
    assert out.revealed[one & (trk.frame < 25)].all()
    assert not out.revealed[one & (trk.frame >= 28)].any()
    for cut in (20, 26, 30):
        keep = trk.frame <= cut
        part = Tracklets(frame=trk.frame[keep], t_s=trk.t_s[keep], track_id=trk.track_id[keep],
                         xyxy=trk.xyxy[keep], score=trk.score[keep],
                         xy_world_m=trk.xy_world_m[keep])
        pids = Identities(frame=ids.frame[keep], t_s=ids.t_s[keep], track_id=ids.track_id[keep],
                          xyxy=ids.xyxy[keep], tag_id=ids.tag_id[keep],
                          confidence=ids.confidence[keep],
                          extra={"mask_reason": ids.extra["mask_reason"][keep]})
        got = appearance_check(pids, part, hist[keep], causal=True)
        np.testing.assert_array_equal(got.tag_id, out.tag_id[keep])


def test_check_never_reveals_and_leaves_rows_without_a_look():
    trk, images, ids = _switching_track(40, 30)
    ids.tag_id[(trk.track_id == 1) & (trk.frame % 3 == 0)] = ""  # masked by the matcher
    hist = row_histograms(trk, images)
    hist[(trk.track_id == 1) & (trk.frame >= 30)] = np.nan  # the blue rows unseen
    ids.extra["mask_reason"][~ids.revealed] = "unassigned"
    out = appearance_check(ids, trk, hist, AppearanceConfig(check_window_rows=0))
    np.testing.assert_array_equal(out.tag_id, ids.tag_id)  # nothing to compare: unchanged
    # with the blue rows seen they are masked, and the matcher's reasons stay as they were
    out = appearance_check(ids, trk, row_histograms(trk, images))
    assert (out.extra["mask_reason"][~ids.revealed] == "unassigned").all()
    assert (out.extra["mask_reason"][ids.revealed & ~out.revealed] == "appearance_changed").all()
    assert (~out.revealed & ids.revealed).any()
    short = Identities(frame=ids.frame[:-1], t_s=ids.t_s[:-1], track_id=ids.track_id[:-1],
                       xyxy=ids.xyxy[:-1], tag_id=ids.tag_id[:-1],
                       confidence=ids.confidence[:-1])
    with pytest.raises(ValueError, match="same rows"):
        appearance_check(short, trk, hist)


def test_appearance_config_rejects_bad_values():
    with pytest.raises(ValueError, match="margin"):
        AppearanceConfig(margin=-1)
    with pytest.raises(ValueError, match="end_rows"):
        AppearanceConfig(end_rows=0)
    with pytest.raises(ValueError, match="check_threshold"):
        AppearanceConfig(check_threshold=float("nan"))


def test_body_histogram_leaves_out_a_nearer_person():
    img = np.full((H, W, 3), 90, np.uint8)
    far = np.array([100.0, 40, 140, 140])   # bottom at 140
    near = np.array([120.0, 60, 170, 180])  # bottom at 180: in front, covers far's right
    img[40:140, 100:140] = RED
    img[60:180, 120:170] = BLUE
    h = body_histograms(img, np.stack([far, near]))
    pure = np.full((H, W, 3), 90, np.uint8)
    pure[:, :] = RED
    ref = body_histograms(pure, far[None])[0]
    np.testing.assert_allclose(h[0], ref, atol=1e-6)  # only far's own (red) pixels
    blue = np.full((H, W, 3), 90, np.uint8)
    blue[:, :] = BLUE
    np.testing.assert_allclose(h[1], body_histograms(blue, near[None])[0], atol=1e-6)
    # a box with too few pixels of its own: no histogram
    tiny = body_histograms(img, np.array([[10.0, 10, 13, 14]]))
    assert np.isnan(tiny).all()




def test_body_histogram_ignores_boxes_that_are_not_finite():
    img = np.full((H, W, 3), 90, np.uint8)
    img[40:140, 100:140] = RED
    boxes = np.array([[100.0, 40, 140, 140], [np.nan, 50, 130, 200],
                      [110.0, 50, np.inf, 210]])
    h = body_histograms(img, boxes)
    pure = np.full((H, W, 3), 90, np.uint8)
    pure[:, :] = RED
    np.testing.assert_allclose(h[0], body_histograms(pure, boxes[:1])[0], atol=1e-6)
    assert np.isnan(h[1:]).all()
