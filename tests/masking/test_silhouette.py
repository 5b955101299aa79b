"""Silhouette masking: box AND silhouette, occluders removed by pixels, the carry of a
dropped silhouette, and the real model's masks on a real PETS frame."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from optincam.masking.masker import BoxMasker
from optincam.masking.silhouette import BoxMask, SilhouetteMasker, segmenter_unavailable_reason

SHARED = Path(__file__).resolve().parents[2].parent / "shared"
MODEL = SHARED / "models" / "pose_landmark_lite.tflite"
PETS = SHARED / "data" / "pets2009_s2l1"


class DiscSegmenter:
    """A unit-test segmenter: the ellipse inscribed in each box (or nothing for boxes
    listed in ``drop``)."""

    def __init__(self) -> None:
        self.drop: set[int] = set()
        self.calls = 0

    def segment(self, frame_bgr, boxes):
        out = []
        for k, (x1, y1, x2, y2) in enumerate(np.asarray(boxes, float).reshape(-1, 4)):
            self.calls += 1
            x0, y0, xe, ye = int(x1), int(y1), int(np.ceil(x2)), int(np.ceil(y2))
            v, u = np.mgrid[y0:ye, x0:xe] + 0.5
            cx, cy, a, b = (x1 + x2) / 2, (y1 + y2) / 2, (x2 - x1) / 2, (y2 - y1) / 2
            m = ((u - cx) / a) ** 2 + ((v - cy) / b) ** 2 <= 1
            if k in self.drop:
                m[:] = False
            out.append(BoxMask((x0, y0, xe, ye), m))
        return out


def images():
    frame = np.full((120, 160, 3), 200, np.uint8)
    return frame, np.zeros_like(frame)


def masker(seg, **kw):
    return SilhouetteMasker(seg, box=BoxMasker(0, 0), dilate_px=0, occluder_dilate_px=0, **kw)


def test_revealed_pixels_are_box_and_silhouette():
    frame, bg = images()
    out = masker(DiscSegmenter()).composite(frame, bg, np.array([[20.0, 10, 60, 90]]))
    shown = out[..., 0] == 200
    assert shown[50, 40] and not shown[12, 22]          # centre shown, box corner not
    assert not shown[:, :20].any() and not shown[:, 60:].any()
    assert 0.7 < shown.sum() / (40 * 80) < 0.85          # an ellipse: pi/4 of its box


def test_silhouette_never_leaves_the_dilated_box():
    class Wide(DiscSegmenter):
        def segment(self, frame_bgr, boxes):  # everything in a large region is "person"
            return [BoxMask((0, 0, 160, 120), np.ones((120, 160), bool)) for _ in boxes]

    frame, bg = images()
    out = SilhouetteMasker(Wide(), box=BoxMasker(dilate_px=2, dilate_frac=0)).composite(
        frame, bg, np.array([[20.0, 10, 60, 90]]))
    shown = out[..., 0] == 200
    assert shown.sum() == 44 * 84                        # the dilated box, no more


def test_masked_person_in_front_is_hidden_by_pixels():
    frame, bg = images()
    rev = np.array([[20.0, 10, 60, 90]])
    front = np.array([[45.0, 30, 85, 110]])              # bottom lower: nearer
    out = masker(DiscSegmenter()).composite(frame, bg, rev, front)
    shown = out[..., 0] == 200
    # the occluder's ellipse inside the revealed box stays hidden ...
    assert not shown[70, 58]
    # ... but the revealed box's pixels outside that ellipse are not cut (a box masker
    # would hide the whole overlap rectangle)
    assert shown[35, 46]
    boxed = BoxMasker(0, 0, occluder_dilate_px=0).composite(frame, bg, rev, front)
    assert boxed[35, 46, 0] == 0


def test_masked_people_away_from_the_silhouette_are_not_segmented():
    """A masked box that overlaps the revealed box only where its silhouette is not (the
    ellipse's corner) changes nothing, so the model is not run on it."""
    seg = DiscSegmenter()
    frame, bg = images()
    corner = np.array([[56.0, 84, 90, 119]])   # overlaps the box's corner only
    out = masker(seg).composite(frame, bg, np.array([[20.0, 10, 60, 90]]), corner)
    assert seg.calls == 1
    assert (out[..., 0] == 200).sum() > 0.7 * 40 * 80


def test_person_behind_hide_contest_keep():
    """A masked person behind the revealed one: ``hide`` removes the pixels both
    silhouettes claim, ``contest`` only those where the masked one's logit is higher,
    ``keep`` does not even segment them."""
    frame, bg = images()
    rev = np.array([[20.0, 10, 60, 90]])
    behind = np.array([[45.0, 5, 85, 60]])               # bottom higher: farther
    both = (52, 40)                                       # (x, y) in both ellipses
    seg = DiscSegmenter()
    out = masker(seg, behind="keep").composite(frame, bg, rev, behind)
    assert seg.calls == 1 and out[both[1], both[0], 0] == 200
    seg = DiscSegmenter()
    out = masker(seg).composite(frame, bg, rev, behind)
    assert seg.calls == 2 and out[both[1], both[0], 0] == 0
    assert out[50, 30, 0] == 200                          # the rest of the person stays

    class Graded(DiscSegmenter):                          # logit: 2 for the box at x 20
        def segment(self, frame_bgr, boxes):
            out = super().segment(frame_bgr, boxes)
            return [BoxMask(m.region, m.mask, np.where(m.mask, 2.0 if b[0] == 20 else 1.0,
                                                       -1.0).astype(np.float32))
                    for b, m in zip(np.asarray(boxes).reshape(-1, 4), out, strict=True)]

    out = masker(Graded(), behind="contest").composite(frame, bg, rev, behind)
    assert out[both[1], both[0], 0] == 200                # the revealed one claims it more
    out = masker(Graded(), behind="contest").composite(frame, bg, behind, rev)
    # roles swapped: the masked one now stands in front, so its silhouette goes whatever
    # the logits
    assert out[both[1], both[0], 0] == 0


def test_dropped_silhouette_is_carried_two_frames_then_not_widened():
    seg = DiscSegmenter()
    m = masker(seg)
    frame, bg = images()
    box = np.array([[20.0, 10, 60, 90]])
    ids = np.array([7])
    first = (m.composite(frame, bg, box, revealed_ids=ids)[..., 0] == 200).sum()
    seg.drop = {0}
    carried = [(m.composite(frame, bg, box, revealed_ids=ids)[..., 0] == 200).sum()
               for _ in range(3)]
    assert carried[0] == carried[1] == first             # carried for two frames
    assert carried[2] == 0                               # then the model's (empty) mask
    assert m.silhouettes_carried == 2
    # a new track id gets no carry
    m.reset()
    assert (m.composite(frame, bg, box, revealed_ids=np.array([8]))[..., 0] == 200).sum() == 0


def test_box_masker_accepts_track_ids():
    frame, bg = images()
    out = BoxMasker(0, 0).composite(frame, bg, np.array([[20.0, 10, 60, 90]]),
                                    revealed_ids=np.array([1]))
    assert (out[..., 0] == 200).sum() == 40 * 80


needs_model = pytest.mark.skipif(segmenter_unavailable_reason(MODEL) is not None,
                                 reason=f"silhouette model or runtime unavailable: "
                                        f"{segmenter_unavailable_reason(MODEL)}")


@needs_model
@pytest.mark.skipif(not (PETS / "View_001.avi").is_file(),
                    reason=f"PETS 2009 video not found under {PETS}")
def test_real_model_silhouettes_lie_on_the_people_of_a_pets_frame():
    """On PETS09-S2L1 frame 200, the model's silhouette of each annotated person covers
    their foreground pixels (the frame differs from the sequence's median background)
    and little else: a misplaced warp would put it on the pavement."""
    import cv2

    from optincam.masking.background import video_background
    from optincam.masking.silhouette import PoseLiteSegmenter

    bg = video_background(PETS / "View_001.avi", n_samples=40)
    cap = cv2.VideoCapture(str(PETS / "View_001.avi"))
    for _ in range(201):
        ok, img = cap.read()
    assert ok
    gt = np.loadtxt(PETS / "gt.txt", delimiter=",")
    r = gt[gt[:, 0] == 201]
    boxes = np.column_stack([r[:, 2] - 1, r[:, 3] - 1, r[:, 2] - 1 + r[:, 4],
                             r[:, 3] - 1 + r[:, 5]])
    fg = np.abs(img.astype(int) - bg.astype(int)).max(axis=2) > 30
    masks = PoseLiteSegmenter(MODEL).segment(img, boxes)
    for b, m in zip(boxes, masks, strict=True):
        full = np.zeros(img.shape[:2], bool)
        m.paste(full)
        inbox = np.zeros_like(full)
        inbox[int(b[1]):int(b[3]), int(b[0]):int(b[2])] = True
        sil = full & inbox
        fg_box = fg & inbox
        assert sil.sum() > 0.2 * inbox.sum()
        assert (sil & fg).sum() / sil.sum() > 0.6          # on the person, not the road
        assert (sil & fg).sum() / max(fg_box.sum(), 1) > 0.6
