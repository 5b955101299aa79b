"""LiveSession: the online pipeline frame by frame decides as ``run --online`` does, emits
each frame once and only once its delay has passed, and hides the unrevealed."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from optincam.config import LiveConfig, RunConfig
from optincam.io.calibration import Calibration
from optincam.io.recording import load_recording
from optincam.io.tables import Identities
from optincam.live.frames import FrameSource
from optincam.live.session import LiveSession
from optincam.masking.masker import BoxMasker
from optincam.masking.styles import MaskStyle
from optincam.pipeline import load_nlos_detector, run_recording
from optincam.sim import SceneConfig, simulate
from optincam.vision.detectors import SavedDetections

FILL = (255, 0, 255)  # a colour the simulator never draws


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    folder = tmp_path_factory.mktemp("live") / "scene"
    sc = simulate(SceneConfig(n_people=6, n_tags=2, duration_s=12.0),
                  np.random.default_rng(4))
    sc.write(folder, person_ids=False)
    return folder


def _config(delay: float) -> RunConfig:
    c = RunConfig()
    return replace(c, online=replace(c.online, delay_s=delay),
                   masking=replace(c.masking, style="fill"))


def _live(folder, delay: float, live: LiveConfig):
    """Replay the recording frame by frame (readings up to each frame's time), recording
    after which input frame each decided frame came out."""
    rec = load_recording(folder)
    cal = Calibration.from_json(folder / "calibration_true.json")
    det = SavedDetections(rec.detections)
    session = LiveSession(cal, det, BoxMasker(), MaskStyle("fill", fill_bgr=FILL),
                          _config(delay), live, 10.0, nlos=load_nlos_detector(cal))
    src = FrameSource(str(folder / "video.mp4"), clock=lambda: 0.0, pace=False)
    src.start()
    out, at, last_t = [], [], -np.inf
    while (fr := src.read(2.0)) is not None or not src.finished:
        if fr is None:
            continue
        new = (rec.uwb.t_s <= fr.t_s) & (rec.uwb.t_s > last_t)
        last_t = fr.t_s
        session.add_readings(rec.uwb.select(new))
        for e in session.add_frame(fr.index, fr.t_s, fr.image):
            out.append(e)
            at.append(fr.t_s)
    src.stop()
    for e in session.finish():
        out.append(e)
        at.append(np.inf)
    _live.session = session
    return rec, out, np.array(at)


@pytest.mark.parametrize("delay", [0.0, 1.0])
def test_session_decides_every_frame_as_run_online(scene, tmp_path, delay):
    cal = Calibration.from_json(scene / "calibration_true.json")
    ref = run_recording(scene, cal, tmp_path / "run", online=True, config=_config(delay),
                        write_video=False).identities
    rec, out, at = _live(scene, delay, LiveConfig(history_s=1000.0, tick_s=0.5))
    ids = Identities.concat([e.identities for e in out])
    assert len(ids) == len(ref)
    a = {(int(f), int(t)): str(g) for f, t, g in zip(ids.frame, ids.track_id, ids.tag_id,
                                                     strict=True)}
    b = {(int(f), int(t)): str(g) for f, t, g in zip(ref.frame, ref.track_id, ref.tag_id,
                                                     strict=True)}
    assert a == b  # the same rows, the same tracks, the same reveals
    assert ref.revealed.sum() > 0  # the comparison covers reveals, not only masks
    # every frame once, in order, and never before its delay had passed
    idx = [e.index for e in out]
    assert idx == list(range(len(rec.frames)))
    t = np.array([e.t_s for e in out])
    assert (at >= t + delay - 1e-6).all()
    assert (at[np.isfinite(at)] <= t[np.isfinite(at)] + delay + 0.5 + 0.1 + 1e-6).all()


def test_hidden_people_are_filled_and_shown_ones_kept(scene):
    rec, out, _ = _live(scene, 0.0, LiveConfig(history_s=10.0, tick_s=0.5))
    assert len(out) == len(rec.frames)
    shown = hidden = 0
    for e in out:
        boxes, revealed = e.identities.xyxy, e.identities.revealed
        for i in np.flatnonzero(~revealed):
            x1, y1, x2, y2 = boxes[i]
            r = boxes[revealed].copy()  # as BoxMasker reveals them: dilated
            m = BoxMasker()
            dx = m.dilate_px + m.dilate_frac * (r[:, 2] - r[:, 0]) + 1
            dy = m.dilate_px + m.dilate_frac * (r[:, 3] - r[:, 1]) + 1
            r += np.column_stack([-dx, -dy, dx, dy])
            apart = (r[:, 0] > x2) | (r[:, 2] < x1) | (r[:, 1] > y2) | (r[:, 3] < y1)
            if not apart.all():
                continue  # a revealed person's box overlaps: judged by the masker's tests
            a, b = max(int(np.ceil(x1)), 0), max(int(np.ceil(y1)), 0)
            crop = e.image[b:int(np.floor(y2)), a:int(np.floor(x2))]
            assert (crop == FILL).all(), f"frame {e.index}: a masked person shows"
            hidden += crop.size > 0
        for i in np.flatnonzero(revealed):
            x1, y1, x2, y2 = boxes[i].astype(int)
            crop = e.image[max(y1, 0):y2, max(x1, 0):x2]
            shown += (crop != FILL).any(-1).mean() > 0.5
    assert hidden > 50 and shown > 5


def test_bounded_history_keeps_only_the_history(scene):
    """With a short history the session holds (and recomputes per tick) only that much,
    and still decides every frame once, in order."""
    rec, out, _ = _live(scene, 0.0, LiveConfig(history_s=3.0, tick_s=0.5))
    session = _live.session
    assert [e.index for e in out] == list(range(len(rec.frames)))
    # the history before the oldest frame still waiting (at most delay + tick old)
    assert len(session._frames) <= (3.0 + 0.5) * 10 + 1
    kept = np.concatenate([r.t_s for r in session._builder._rows])
    assert kept.min() >= rec.frames.t_s[-1] - 3.0 - 0.5 - 0.5 - 1e-6


def test_frame_times_must_increase(scene):
    cal = Calibration.from_json(scene / "calibration_true.json")
    s = LiveSession(cal, SavedDetections(load_recording(scene).detections), BoxMasker(),
                    MaskStyle("fill"), _config(0.0))
    img = np.zeros((540, 960, 3), np.uint8)
    s.add_frame(0, 1.0, img)
    with pytest.raises(ValueError, match="increase"):
        s.add_frame(1, 1.0, img)
