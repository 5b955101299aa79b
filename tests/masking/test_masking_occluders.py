"""Masked people standing in front of a revealed person stay hidden."""

from __future__ import annotations

import numpy as np

from optincam.masking.masker import BoxMasker


def images():
    frame = np.full((100, 120, 3), 200, np.uint8)
    background = np.zeros_like(frame)
    return frame, background


def test_occluder_in_front_stays_background():
    frame, bg = images()
    m = BoxMasker(dilate_px=0, dilate_frac=0, occluder_dilate_px=0)
    revealed = np.array([[10.0, 10, 50, 60]])
    in_front = np.array([[40.0, 30, 70, 90]])   # bottom 90 > 60: nearer the camera
    out = m.composite(frame, bg, revealed, in_front)
    assert (out[10:30, 10:50] == 200).all()       # revealed person above the occluder
    assert (out[30:60, 40:50] == 0).all()         # the occluder's pixels inside the box
    assert (out[30:60, 10:40] == 200).all()
    assert (out[60:, :] == 0).all() and (out[:, 50:] == 0).all()


def test_person_behind_does_not_cut_the_revealed_box():
    frame, bg = images()
    m = BoxMasker(dilate_px=0, dilate_frac=0, occluder_dilate_px=0)
    revealed = np.array([[10.0, 10, 50, 60]])
    behind = np.array([[40.0, 5, 70, 40]])        # bottom 40 < 60: farther away
    out = m.composite(frame, bg, revealed, behind)
    assert (out[10:60, 10:50] == 200).all()
    assert (out[:, 50:] == 0).all()


def test_switch_off_and_two_revealed():
    frame, bg = images()
    revealed = np.array([[10.0, 10, 50, 60], [45.0, 20, 80, 95]])
    hidden = np.array([[40.0, 30, 70, 90]])
    off = BoxMasker(0, 0, hide_occluders=False).composite(frame, bg, revealed, hidden)
    assert (off[30:60, 40:50] == 200).all()
    on = BoxMasker(0, 0, occluder_dilate_px=0).composite(frame, bg, revealed, hidden)
    # the second revealed person is nearer than the hidden one: its box stays whole
    assert (on[20:95, 45:80] == 200).all()
    # the first one loses the part covered by the hidden person, except where the second
    # revealed person's own box covers it
    assert (on[30:60, 40:45] == 0).all()
