"""The thresholds of the pixel evaluation (``optincam.evaluation.pixels``), measured.

``masked.mp4`` is an ``mp4v`` re-encoding of decoded frames, so a pixel a run copies from
the original differs from it by the re-encoding's error. Per seed this simulates a scene
(``optincam.sim``, 12 people, 10 s, 960 x 540) with its video and person-id images, decodes
the video, re-encodes the decoded frames with OpenCV's ``mp4v`` at the scene's frame rate
(as ``masking.masker.open_writer`` does), decodes them again and takes the largest
absolute difference over the three channels per pixel. It prints, pooled over the seeds:

* ``reencode_person_p99`` / ``_p999`` / ``_p9999`` / ``_max``: percentiles of that error
  over the people's pixels (id > 0), the pixels the evaluation classifies;
* ``reencode_all_p999``: the same over every pixel;
* ``masked_inner_person_p99`` / ``_p999`` and ``masked_edge_person_p99`` / ``_p999``: the
  error of the masked video below (a composite, re-encoded), over the people's pixels of
  the copied boxes more than 4 px inside a box's border (``inner``) and within 4 px of it
  (``edge``: the ringing of the composite's sharp border);

then, with the module's thresholds, a masked video with known truth: each frame's
carriers' true boxes (dilated as ``BoxMasker`` does: 5 % + 4 px per side) copied onto the
median of 50 evenly spaced decoded frames (the run's background), encoded with ``mp4v``
and decoded:

* ``shown_recall``: of the informative person pixels inside the copied boxes, the share
  classified shown (the threshold's target: 0.999);
* ``hidden_false_shown``: of the informative person pixels outside, the share classified
  shown (wrongly: should be about 0);
* ``informative_share``: the share of the people's pixels that are informative.

Usage::

    python benchmarks/pixel_thresholds.py [--seeds 0 1 2]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from optincam.evaluation.pixels import (
    INFORMATIVE_MIN_DIFF,
    PERSON_IDS_DIR,
    SHOWN_MAX_DIFF,
    read_person_ids,
)
from optincam.masking.masker import decoded_frames
from optincam.sim import SceneConfig, simulate


def _decode(path: Path) -> list[np.ndarray]:
    return list(decoded_frames(path))


def _encode_decode(frames: list[np.ndarray], path: Path, fps: float) -> list[np.ndarray]:
    h, w = frames[0].shape[:2]
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        wr.write(f)
    wr.release()
    return _decode(path)


def _maxdiff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return cv2.absdiff(a, b).max(axis=2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    err_person, err_all, err_edge, err_inner = [], [], [], []
    n_rec = n_rec_shown = n_hid = n_hid_shown = n_person = n_inf = 0
    for seed in args.seeds:
        scene = simulate(SceneConfig(n_people=12, n_tags=2, duration_s=10.0),
                         np.random.default_rng(seed))
        with tempfile.TemporaryDirectory() as tmp:
            rec = scene.write(Path(tmp) / "rec")
            frames = _decode(rec / "video.mp4")
            ids = read_person_ids(rec / PERSON_IDS_DIR, n_frames=len(frames))
            again = _encode_decode(frames, Path(tmp) / "again.mp4", scene.frames.fps)
            pick = np.linspace(0, len(frames) - 1, min(50, len(frames))).round().astype(int)
            bg = np.median(np.stack([frames[i] for i in pick]), axis=0).astype(np.uint8)
            comp, reveal = [], []
            w, h = scene.camera.image_size
            for i, f in enumerate(frames):
                rows = (scene.gt.frame == i) & (scene.gt.tag_id != "")
                m = np.zeros((h, w), bool)
                for x1, y1, x2, y2 in scene.gt.xyxy[rows]:
                    pw, ph = 0.05 * (x2 - x1) + 4, 0.05 * (y2 - y1) + 4
                    c1, r1 = max(0, int(np.floor(x1 - pw))), max(0, int(np.floor(y1 - ph)))
                    m[r1:max(r1, int(np.ceil(y2 + ph))), c1:max(c1, int(np.ceil(x2 + pw)))] = 1
                comp.append(np.where(m[..., None], f, bg))
                reveal.append(m)
            masked = _encode_decode(comp, Path(tmp) / "masked.mp4", scene.frames.fps)
            for i, f in enumerate(frames):
                person = ids.image(i) > 0
                e = _maxdiff(f, again[i])
                err_person.append(e[person])
                err_all.append(e.ravel()[::7])
                inf = person & (_maxdiff(f, bg) > INFORMATIVE_MIN_DIFF)
                em = _maxdiff(masked[i], f)
                edge = cv2.distanceTransform(reveal[i].astype(np.uint8), cv2.DIST_L1, 3) <= 4
                err_edge.append(em[person & reveal[i] & edge])
                err_inner.append(em[person & reveal[i] & ~edge])
                shown = em <= SHOWN_MAX_DIFF
                n_person += int(person.sum())
                n_inf += int(inf.sum())
                n_rec += int((inf & reveal[i]).sum())
                n_rec_shown += int((inf & reveal[i] & shown).sum())
                n_hid += int((inf & ~reveal[i]).sum())
                n_hid_shown += int((inf & ~reveal[i] & shown).sum())
    ep, ea = np.concatenate(err_person), np.concatenate(err_all)
    print(f"frames: {len(err_all)}")
    print(f"person_pixels: {len(ep)}")
    for q, name in ((99, "p99"), (99.9, "p999"), (99.99, "p9999")):
        print(f"reencode_person_{name}: {np.percentile(ep, q):.1f}")
    print(f"reencode_person_max: {int(ep.max())}")
    print(f"reencode_all_p999: {np.percentile(ea, 99.9):.1f}")
    for where, errs in (("inner", err_inner), ("edge", err_edge)):
        em = np.concatenate(errs)
        print(f"masked_{where}_person_pixels: {len(em)}")
        for q, name in ((99, "p99"), (99.9, "p999")):
            print(f"masked_{where}_person_{name}: {np.percentile(em, q):.1f}")
    print(f"thresholds: shown <= {SHOWN_MAX_DIFF}, informative > {INFORMATIVE_MIN_DIFF}")
    print(f"informative_share: {n_inf / max(n_person, 1):.4f}")
    print(f"shown_recall: {n_rec_shown / max(n_rec, 1):.5f}")
    print(f"hidden_false_shown: {n_hid_shown / max(n_hid, 1):.6f}")


if __name__ == "__main__":
    main()
