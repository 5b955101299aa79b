"""Pixel leaks of an opt-in video against the simulator's person-id images: synthetic masked
videos with known answers, the attribution of leaks to the matcher or the masking, and
clear errors for a malformed ``person_ids/`` folder."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from optincam.evaluation.metrics import evaluate_run
from optincam.evaluation.pixels import (
    INFORMATIVE_MIN_DIFF,
    PERSON_IDS_DIR,
    PERSON_IDS_INDEX,
    pixel_leaks,
    read_person_ids,
)
from optincam.evaluation.report import write_evaluation
from optincam.geometry.boxes import box_iou
from optincam.io import Frames, InputFileError
from optincam.io.tables import Identities
from optincam.sim import SceneConfig, simulate
from optincam.sim.render import render_background


def _decode(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while (r := cap.read())[0]:
        out.append(r[1])
    cap.release()
    return out


def _box_mask(shape, box):
    """(H, W) bool: the pixels of ``box`` (floor of the corner .. ceil of the far one)."""
    m = np.zeros(shape[:2], bool)
    x1, y1, x2, y2 = box
    m[max(0, int(np.floor(y1))):int(np.ceil(y2)), max(0, int(np.floor(x1))):int(np.ceil(x2))] = 1
    return m


class Rec:
    """A short simulated recording with its decoded frames, id images and background."""

    def __init__(self, folder, scene):
        self.folder, self.scene, self.gt = folder, scene, scene.gt
        self.frames = _decode(folder / "video.mp4")
        ids = read_person_ids(folder / PERSON_IDS_DIR)
        self.ids = list(ids)
        self.value = dict(zip(ids.person_id.tolist(), ids.value.tolist(), strict=True))
        self.bg = render_background(scene.layout)
        self.differs = [cv2.absdiff(f, self.bg).max(axis=2) > INFORMATIVE_MIN_DIFF
                        for f in self.frames]
        self.carriers = sorted(set(self.gt.person_id[self.gt.tag_id != ""].tolist()))
        self.bystanders = sorted(set(self.gt.person_id.tolist()) - set(self.carriers))

    def informative(self, f, person):
        return self.differs[f] & (self.ids[f] == self.value[person])

    def box(self, f, person):
        r = np.flatnonzero((self.gt.frame == f) & (self.gt.person_id == person))
        return self.gt.xyxy[r[0]] if len(r) else None

    def identities(self, extra=()):
        """Every gt row, the carriers revealed with their tag (a perfect matcher), plus
        ``extra`` rows ``(frame, box, tag)``."""
        g = self.gt
        frame = [*g.frame.tolist(), *[e[0] for e in extra]]
        boxes = np.vstack([g.xyxy, *[np.asarray(e[1])[None] for e in extra]])
        tags = [*g.tag_id.tolist(), *[e[2] for e in extra]]
        n = len(frame)
        return Identities(frame=frame, t_s=np.asarray(frame) / 10.0, track_id=np.arange(n),
                          xyxy=boxes, tag_id=tags, confidence=np.ones(n))

    def run(self, out, masked, identities=None, background=True):
        out.mkdir(parents=True, exist_ok=True)
        h, w = masked[0].shape[:2]
        wr = cv2.VideoWriter(str(out / "masked.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10.0,
                             (w, h))
        for img in masked:
            wr.write(img)
        wr.release()
        n = len(masked)
        Frames(frame=np.arange(n), t_s=np.arange(n) / 10.0).to_csv(out / "masked_frames.csv")
        (identities or self.identities()).to_csv(out / "identities.csv")
        if background:
            cv2.imwrite(str(out / "background.png"), self.bg)
        return out


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    scene = simulate(SceneConfig(n_people=7, n_tags=2, duration_s=3.0),
                     np.random.default_rng(4))
    return Rec(scene.write(tmp_path_factory.mktemp("pix") / "rec"), scene)


def test_background_everywhere_shows_nobody(rec, tmp_path):
    r = pixel_leaks(rec.run(tmp_path / "run", [rec.bg] * len(rec.frames)), rec.folder)
    assert r["frames_evaluated"] == len(rec.frames) == 30
    assert r["background"] is True
    assert r["leak_pixel_share"] < 1e-3
    assert r["carrier_frames_revealed"] > 0 and r["carrier_pixel_share"] < 1e-3
    assert r["people_leaked"] == [] and r["leaked_frames"] == 0


@pytest.mark.parametrize("background", [True, False])
def test_the_original_video_shows_everyone(rec, tmp_path, background):
    run = rec.run(tmp_path / "run", rec.frames, background=background)
    r = pixel_leaks(run, rec.folder)
    assert r["background"] is background
    assert r["leak_pixel_share"] > 0.97
    assert r["carrier_pixel_share"] > 0.97
    assert r["people_leaked"] == rec.bystanders
    assert set(r["leak_pixel_share_per_person"]) == set(rec.bystanders)
    assert min(r["leak_pixel_share_per_person"].values()) > 0.9
    # the carriers are revealed everywhere: every leak goes through their regions, except
    # where a bystander's box is close enough to a carrier's to count as revealed
    assert r["leaked_frames"] == r["by_matcher"] + r["by_masking"]


def _only(rec, f, region):
    """Background everywhere; in frame ``f`` the original inside ``region`` (H, W)."""
    masked = [rec.bg] * len(rec.frames)
    masked[f] = np.where(region[..., None], rec.frames[f], rec.bg)
    return masked


def test_revealing_a_bystanders_box_is_the_matchers_leak(rec, tmp_path):
    # the bystander frame with the most informative pixels whose box holds no one else's
    # pixels and no carrier's box
    best = (0, None)
    for f in range(len(rec.frames)):
        for p in rec.bystanders:
            box = rec.box(f, p)
            if box is None:
                continue
            m = _box_mask(rec.frames[f].shape, box)
            others = m & (rec.ids[f] > 0) & (rec.ids[f] != rec.value[p])
            n = int(rec.informative(f, p).sum())
            if others.sum() == 0 and n > best[0]:
                best = (n, (f, p, box, m))
    assert best[0] > 500, "no bystander stands alone in this scene"
    f, p, box, m = best[1]
    run = rec.run(tmp_path / "run", _only(rec, f, m), rec.identities([(f, box, "tag0")]))
    r = pixel_leaks(run, rec.folder)
    assert r["people_leaked"] == [p]
    assert r["people_leaked_by_matcher"] == [p] and r["people_leaked_by_masking"] == []
    assert r["by_matcher"] == 1 and r["by_masking"] == 0
    assert r["leak_pixel_share_per_person"][p] > 0
    # The same pixels shown with no identity row on the bystander: the masking's leak.
    run = rec.run(tmp_path / "run2", _only(rec, f, m))
    r = pixel_leaks(run, rec.folder)
    assert r["people_leaked_by_masking"] == [p] and r["by_matcher"] == 0


def test_pixels_the_background_already_holds_are_not_informative(rec, tmp_path):
    """A run whose background holds a bystander's pixels of frame f (say he stood still
    there): showing that background shows nothing the background did not."""
    f = 15
    p = max(rec.bystanders, key=lambda q: rec.informative(f, q).sum())
    mine = rec.ids[f] == rec.value[p]
    assert rec.informative(f, p).sum() > 500
    held = np.where(mine[..., None], rec.frames[f], rec.bg)
    run = rec.run(tmp_path / "run", [held] * len(rec.frames), background=False)
    cv2.imwrite(str(run / "background.png"), held)
    r = pixel_leaks(run, rec.folder)
    assert r["people_leaked"] == [] and r["leak_pixel_share"] < 1e-3
    # without the run's background every person pixel is informative: he leaks in f
    (run / "background.png").unlink()
    r = pixel_leaks(run, rec.folder)
    assert p in r["people_leaked_by_masking"]


def test_a_bystander_seen_through_a_carriers_box_is_the_maskings_leak(rec, tmp_path):
    # the carrier box (revealed by rec.identities) covering most of a bystander whose own
    # box it does not match (IoU < 0.5)
    best = (0.0, None)
    for f in range(len(rec.frames)):
        for c in rec.carriers:
            cbox = rec.box(f, c)
            if cbox is None:
                continue
            m = _box_mask(rec.frames[f].shape, cbox)
            for p in rec.bystanders:
                inf = rec.informative(f, p)
                pbox = rec.box(f, p)
                if inf.sum() < 200 or pbox is None or box_iou(pbox, cbox)[0, 0] >= 0.5:
                    continue
                share = (inf & m).sum() / inf.sum()
                if share > best[0]:
                    best = (share, (f, c, p, m))
    assert best[0] > 0.2, "no carrier's box overlaps a bystander in this scene"
    f, c, p, m = best[1]
    r = pixel_leaks(rec.run(tmp_path / "run", _only(rec, f, m)), rec.folder)
    assert p in r["people_leaked_by_masking"]
    assert p not in r["people_leaked_by_matcher"]
    assert 0 < r["carrier_pixel_share"] < 1  # carrier c is shown in one frame only


def test_evaluate_run_adds_pixels_where_there_are_person_ids(rec, tmp_path):
    run = rec.run(tmp_path / "run", rec.frames)
    result = evaluate_run(run, rec.folder / "gt.csv")
    assert result["pixels"]["people_leaked"] == rec.bystanders
    write_evaluation(result, tmp_path / "ev")
    saved = json.loads((tmp_path / "ev" / "evaluation.json").read_text())
    assert saved["pixels"]["leak_pixel_share"] > 0.97
    # without person_ids beside gt.csv (or without masked.mp4) there is no pixel entry
    other = tmp_path / "other"
    other.mkdir()
    shutil.copy(rec.folder / "gt.csv", other / "gt.csv")
    assert "pixels" not in evaluate_run(run, other / "gt.csv")
    (run / "masked.mp4").unlink()
    assert "pixels" not in evaluate_run(run, rec.folder / "gt.csv")


def _ids_folder(tmp_path, images, index="value,person_id\n1,p0\n2,p1\n"):
    d = tmp_path / "person_ids"
    d.mkdir()
    for i, img in enumerate(images):
        cv2.imwrite(str(d / f"{i:06d}.png"), img)
    if index is not None:
        (d / PERSON_IDS_INDEX).write_text(index)
    return d


def _img(value=1, shape=(20, 30), dtype=np.uint16):
    img = np.zeros(shape, dtype)
    img[5:10, 5:10] = value
    return img


def test_person_ids_reader(tmp_path):
    ids = read_person_ids(_ids_folder(tmp_path, [_img(1), _img(2)]), n_frames=2)
    assert ids.person_id.tolist() == ["p0", "p1"] and ids.value.tolist() == [1, 2]
    imgs = list(ids)
    assert len(imgs) == 2 and imgs[1].dtype == np.uint16 and imgs[1].max() == 2


@pytest.mark.parametrize("images, index, where, message", [
    ([_img()], None, "index.csv", "not found"),
    ([_img()], "value,person_id\n0,p0\n", "index.csv:2", "outside 1..65535"),
    ([_img()], "value,person_id\n1,p0\n1,p1\n", "index.csv:3", "value 1 repeated"),
    ([_img()], "value,person_id\n1,p0\n2,p0\n", "index.csv:3", "person_id p0 repeated"),
    ([_img(), _img(shape=(20, 31))], "value,person_id\n1,p0\n", "000001.png", "31 x 20"),
    ([_img(dtype=np.uint8)], "value,person_id\n1,p0\n", "000000.png", "16-bit"),
    ([_img(), _img(7)], "value,person_id\n1,p0\n", "000001.png", "value 7 is not in index"),
])
def test_malformed_person_ids_name_the_file(tmp_path, images, index, where, message):
    with pytest.raises(InputFileError, match=message) as e:
        list(read_person_ids(_ids_folder(tmp_path, images, index)))
    assert where in str(e.value)


def test_missing_images_are_named(tmp_path):
    d = _ids_folder(tmp_path, [_img(), _img(), _img()])
    (d / "000001.png").unlink()
    with pytest.raises(InputFileError, match="000001.png: person-id image not found"):
        read_person_ids(d)
    with pytest.raises(InputFileError, match="holds 1 person-id images, the video has 3"):
        shutil.rmtree(d)
        read_person_ids(_ids_folder(tmp_path, [_img()]), n_frames=3)


def test_a_masked_video_shorter_than_its_frames_is_an_error(rec, tmp_path):
    run = rec.run(tmp_path / "run", rec.frames)
    Frames(frame=np.arange(31), t_s=np.arange(31) / 10.0).to_csv(run / "masked_frames.csv")
    with pytest.raises(InputFileError, match="masked_frames.csv: frame 30 is not in"):
        pixel_leaks(run, rec.folder)
    Frames(frame=np.arange(30), t_s=np.arange(30) / 10.0).to_csv(run / "masked_frames.csv")
    shutil.copy(run / "masked.mp4", tmp_path / "full.mp4")
    rec.run(tmp_path / "short", rec.frames[:10])
    shutil.copy(tmp_path / "short" / "masked.mp4", run / "masked.mp4")
    with pytest.raises(InputFileError, match="masked.mp4: video ends after 10 frames"):
        pixel_leaks(run, rec.folder)
