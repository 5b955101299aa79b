"""The person-id images beside the simulator's video: the same drawing as the frames, the
same occlusions, written atomically; the figures are jointed people."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from optincam.evaluation.pixels import PERSON_IDS_DIR, read_person_ids
from optincam.sim import SceneConfig, simulate
from optincam.sim import render as render_mod
from optincam.sim.render import (
    PARTS,
    colour_paint,
    gait_phase,
    person_colours,
    render_background,
    render_frame,
    render_person_ids,
)

CFG = SceneConfig(n_people=7, n_tags=2, duration_s=3.0)


def _col(c: np.ndarray) -> tuple[int, int, int]:
    return int(c[0]), int(c[1]), int(c[2])


@pytest.fixture(scope="module")
def scene():
    return simulate(CFG, np.random.default_rng(11))


@pytest.fixture(scope="module")
def drawn(scene):
    """Per frame: (show, colour frame, id image), and the background and colours."""
    bg = render_background(scene.layout)
    colours = person_colours(scene.layout.texture_seed, len(scene.people))
    v = scene.view
    phase = gait_phase(scene.people.xy_world_m)
    out = []
    for t in range(len(scene.frames)):
        show = v.present[t] & (v.in_image[t] > 0)
        args = (v.body_xyxy[t], v.head_xyxy[t], v.depth_m[t], show)
        out.append((show, render_frame(bg, *args, colours, phase[t]),
                    render_person_ids(scene.camera.image_size, *args, phase[t])))
    return bg, colours, out


def test_figures_are_jointed_people_inside_their_boxes():
    """A lone figure has background between its legs below the crotch and beside its
    torso between the arms' and the torso's edges (a silhouette model's person, not a
    block), skin at the face and hands, and no pixel outside its body and head boxes."""
    bg = np.full((400, 300, 3), 255, np.uint8)
    colours = person_colours(3, 1)
    body = np.array([[100.0, 50, 180, 350]])
    head = np.array([[125.0, 50, 155, 85]])
    img = render_frame(bg, body, head, np.array([5.0]), np.array([True]), colours)
    ids = render_person_ids((300, 400), body, head, np.array([5.0]), np.array([True]))
    drawn = ids > 0
    assert not drawn[:, :99].any() and not drawn[:, 182:].any() and not drawn[352:].any()
    assert not drawn[300, 138:142].any()                  # between the ankles
    assert drawn[300].sum() > 10                          # two legs
    row = drawn[160, 100:180]                             # chest height: arm, gap, torso
    runs = np.flatnonzero(np.diff(row.astype(int)) != 0)
    assert len(runs) >= 4                                 # arm | gap | torso | gap | arm
    skin = _col(colours["skin"][0])
    is_skin = (img == skin).all(axis=2)
    assert is_skin[65:85, 125:155].any()                  # face
    assert is_skin[190:220].sum() > 0                     # hands near the hips


def test_id_image_agrees_with_the_drawn_frame(scene, drawn):
    bg, colours, frames = drawn
    def packed(c):
        c = np.asarray(c, np.int64)
        return (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]

    for t, (show, img, ids) in enumerate(frames):
        assert ids.dtype == np.uint16 and ids.shape == img.shape[:2]
        # Nobody's pixels are the untouched background; every other pixel holds a colour
        # of the person whose value it has.
        np.testing.assert_array_equal(img[ids == 0], bg[ids == 0], err_msg=f"frame {t}")
        values = np.unique(ids[ids > 0])
        assert set(values.tolist()) <= {i + 1 for i in np.flatnonzero(show).tolist()}
        for v in values.tolist():
            i = v - 1
            allowed = {colour_paint(colours)(i, part) for part in PARTS}
            got = set(np.unique(packed(img[ids == v])).tolist())
            assert got <= {int(packed(c)) for c in allowed}, (t, v)


def test_nearer_person_occludes_farther_one(scene, drawn):
    """Where two people's figures (each drawn alone) overlap, the id image holds the
    nearer one, and the frame shows the nearer one's colours."""
    v = scene.view
    phase = gait_phase(scene.people.xy_world_m)
    best = (0, None)
    for t, (show, _, _) in enumerate(drawn[2]):
        people = np.flatnonzero(show)
        solo = {i: render_person_ids(scene.camera.image_size, v.body_xyxy[t],
                                     v.head_xyxy[t], v.depth_m[t], np.arange(len(show)) == i,
                                     phase[t])
                for i in people.tolist()}
        for a in people.tolist():
            for b in people.tolist():
                if a < b:
                    n = int(((solo[a] > 0) & (solo[b] > 0)).sum())
                    if n > best[0]:
                        best = (n, (t, a, b, solo[a] > 0, solo[b] > 0))
    assert best[0] > 500, "the scene has no overlapping figures to test"
    t, a, b, ma, mb = best[1]
    near, far = (a, b) if v.depth_m[t, a] < v.depth_m[t, b] else (b, a)
    ids = drawn[2][t][2]
    overlap = ma & mb
    assert (ids[overlap] == near + 1).all()
    assert not (ids == far + 1)[overlap].any()
    # the farther person keeps the pixels the nearer one does not cover
    only_far = (mb if far == b else ma) & ~overlap
    assert (ids[only_far] == far + 1).mean() > 0.9  # others may stand in front


def test_write_has_one_id_image_per_video_frame(scene, drawn, tmp_path):
    folder = scene.write(tmp_path / "rec")
    ids = read_person_ids(folder / PERSON_IDS_DIR, scene.camera.image_size,
                          n_frames=len(scene.frames))
    assert ids.n_frames == len(scene.frames) == 30
    assert ids.value.tolist() == list(range(1, len(scene.people) + 1))
    assert ids.person_id.tolist() == scene.people.person_id.tolist()
    for t, img in enumerate(ids):
        np.testing.assert_array_equal(img, drawn[2][t][2])  # lossless
    cap = cv2.VideoCapture(str(folder / "video.mp4"))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == ids.n_frames
    cap.release()
    # Without person ids the old folder goes: it would not match the new files.
    scene.write(folder, person_ids=False)
    assert not (folder / PERSON_IDS_DIR).exists()
    assert (folder / "video.mp4").is_file()


def test_video_frames_are_the_drawn_frames(scene, drawn, tmp_path, monkeypatch):
    """render_video draws colour and ids in one pass: the frames it encodes are exactly
    render_frame's."""
    written = []

    class Writer:
        def __init__(self, path, *args):
            self.path = path

        def isOpened(self):
            return True

        def write(self, img):
            written.append(img.copy())

        def release(self):
            open(self.path, "wb").close()

    monkeypatch.setattr(render_mod.cv2, "VideoWriter", Writer)
    render_mod.render_video(scene, tmp_path / "video.mp4", person_ids=tmp_path / "ids")
    assert len(written) == len(drawn[2])
    for t, img in enumerate(written):
        np.testing.assert_array_equal(img, drawn[2][t][1])


def test_interrupted_write_leaves_no_person_ids(scene, tmp_path, monkeypatch):
    real = cv2.imwrite
    calls = []

    def failing(path, img):
        calls.append(path)
        return len(calls) < 5 and real(path, img)

    folder = tmp_path / "rec"
    scene.write(folder)  # a complete earlier recording
    monkeypatch.setattr(render_mod.cv2, "imwrite", failing)
    with pytest.raises(OSError, match="person-id image"):
        scene.write(folder)
    assert not (folder / PERSON_IDS_DIR).exists()
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]
