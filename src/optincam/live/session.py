"""The online pipeline, frame by frame: what ``optincam live`` runs on its inputs.

A :class:`LiveSession` takes frames (:meth:`~LiveSession.add_frame`) and UWB readings
(:meth:`~LiveSession.add_readings`) as they arrive, in time order, and returns each
frame's masked image and decisions once, ``delay_s`` after the frame
(:class:`EmittedFrame`). The same stages and settings as ``optincam run --online`` run
on the same data:

* per frame, as it arrives: detection and the person tracker
  (:class:`~optincam.vision.tracking.TrackletBuilder`, the tracker's looks from the
  frame's image); per reading, as it arrives: the tag filter
  (:class:`~optincam.uwb.tracker.TagTracker`);
* every ``tick_s`` (:class:`~optincam.config.LiveConfig`), over the last ``history_s``
  before the oldest frame still waiting: the tracklets' final rows, their ground
  positions, the rows' looks (computed once, when their frame is decided), the causal
  re-linking of fragments, the tag states' fixed-lag smoothers, the carrier model with
  lag ``delay_s`` and the causal appearance check; the frames up to ``T - delay_s`` not
  yet decided are then masked and emitted.

Every online stage is causal with the delay (a frame's decision depends on nothing after
``t + delay_s``), so over a history at least as long as the input a session decides every
frame as ``optincam run --online`` does on the same frames and readings (tested). A
bounded history (the default) forgets what happened more than ``history_s`` ago: the
carrier model starts again from its prior at the window's start, which costs evidence
(fewer reveals), not privacy (a reveal still needs its posterior).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from optincam.config import LiveConfig, RunConfig
from optincam.io.calibration import Calibration
from optincam.io.tables import Detections, Frames, Identities, TagTracks, Tracklets, UwbReadings
from optincam.uwb.smoother import FilterHistory

if TYPE_CHECKING:
    from optincam.masking.masker import Masker
    from optincam.masking.styles import MaskStyle
    from optincam.vision.detectors import Detector

__all__ = ["BACKGROUND_STEP", "BACKGROUND_WARM_UPDATES", "EmittedFrame", "LiveSession"]

#: Grey levels per frame that the live background moves towards each frame's free pixels
#: during a pixel's first :data:`BACKGROUND_WARM_UPDATES` free frames
#: (:class:`~optincam.masking.background.RunningMedianBackground`'s ``warm_step``; 1
#: after them). 4 for 25 frames: the blurred first frame it starts from gives way to the
#: scene within about 2.5 s at 10 fps (a 100-level difference; with step 1 throughout
#: the blur of the people present at the start stayed visible for more than 12 s of a
#: simulated replay), while afterwards a still person the detector misses, 140 levels
#: off the background, takes 140 frames to be absorbed rather than 35 at step 4 (one
#: level per update: ``tests/masking/test_masking_background.py``). Detected people's
#: pixels are never updated.
BACKGROUND_STEP = 4
#: See :data:`BACKGROUND_STEP`.
BACKGROUND_WARM_UPDATES = 25


@dataclass
class EmittedFrame:
    """One decided frame.

    Attributes:
        index: The frame's number (:class:`~optincam.live.frames.CapturedFrame`).
        t_s: Its time.
        image: (H, W, 3) uint8 BGR, masked.
        identities: Its identity rows (one per tracked person).
        revealed: How many people it shows.
        state: Where the tags and people are (the live view's map).
    """

    index: int
    t_s: float
    image: np.ndarray
    identities: Identities
    revealed: int
    state: dict = field(default_factory=dict)


@dataclass
class _Pending:
    index: int
    t_s: float
    image: np.ndarray
    boxes: np.ndarray  # (M, 4) every detected person box (the background keeps off them)


class LiveSession:
    """The online pipeline over frames and readings that arrive (module docstring).

    Args:
        calibration: The deployment's calibration (camera, anchor, error model).
        detector: Person (and head) detector; a detector that ``needs_image`` False
            (saved detections of a replayed video) is asked by frame index.
        masker: The opt-in compositor (:func:`optincam.masking.stage.make_masker`).
        style: What hidden pixels show.
        config: The run's settings (``online.delay_s`` is the output delay).
        live: The session's own settings.
        frame_rate_hz: The camera's nominal frame rate (the tracker's), None: 10 Hz.
        background: A clean background image (None: a running median of the frames'
            pixels no detected person covers, :class:`RunningMedianBackground`).
        nlos: The NLoS detector (:func:`optincam.pipeline.load_nlos_detector`).
    """

    def __init__(self, calibration: Calibration, detector: Detector, masker: Masker,
                 style: MaskStyle, config: RunConfig | None = None,
                 live: LiveConfig | None = None, frame_rate_hz: float | None = None,
                 background: np.ndarray | None = None, nlos=None) -> None:  # noqa: ANN001
        from optincam.masking.background import RunningMedianBackground
        from optincam.pipeline import online_uwb_config, person_tracker_config
        from optincam.uwb.tracker import TagTracker
        from optincam.vision.tracking import TrackletBuilder

        self.calibration = calibration
        self.config = config or RunConfig()
        self.live = live or LiveConfig()
        self.detector, self.masker, self.style, self.nlos = detector, masker, style, nlos
        self.delay_s = float(self.config.online.delay_s)
        tc = person_tracker_config(self.config, online=True)
        self._builder = TrackletBuilder(tc, frame_rate_hz or 10.0, self.config.appearance)
        ap = self.config.appearance
        self._looks = ap.track_online and self._builder.uses_looks
        self._want_hist = ap.link_online or ap.check
        self._background = background
        self._running_bg = RunningMedianBackground(
            step=1, warm_step=BACKGROUND_STEP, warm_updates=BACKGROUND_WARM_UPDATES) \
            if background is None and style.uses_background else None
        self._frames: deque[tuple[int, float]] = deque()
        self._pending: deque[_Pending] = deque()
        self._uwb_config = online_uwb_config(self.config)
        self._tag_tracker = TagTracker(calibration, self._uwb_config, nlos,
                                       record_history=self._uwb_config.smoother == "rts")
        self._tags: deque[tuple[TagTracks, FilterHistory]] = deque()
        self._hist: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._last_tick: float = -math.inf
        self._last_t: float = -math.inf
        self.seconds: dict[str, float] = {}
        self.frames_in = 0
        self.frames_out = 0
        self.ticks = 0
        self._t_first: float | None = None

    @property
    def fps(self) -> float:
        """Frames taken per second of wall time since the first (0 before two)."""
        if self._t_first is None or self.frames_in < 2:
            return 0.0
        dt = time.perf_counter() - self._t_first
        return (self.frames_in - 1) / dt if dt > 0 else 0.0

    # ------------------------------------------------------------------ input
    def add_readings(self, readings: UwbReadings | None) -> None:
        """Readings that arrived (on the UWB clock, as ``uwb.csv``'s are), filtered now:
        the tag filter runs once over each reading, as ``run``'s does over the log."""
        if readings is None or not len(readings):
            return
        with self._stage("uwb_tracking"):
            tracks = self._tag_tracker.update(readings)
            self._tags.append((tracks, self._tag_tracker.take_history()))

    def add_frame(self, index: int, t_s: float, image: np.ndarray,
                  detections: Detections | None = None) -> list[EmittedFrame]:
        """Detect and track one frame; at each tick, decide the frames that are due.

        Args:
            index: The frame's number (increasing).
            t_s: Its time (increasing).
            image: (H, W, 3) uint8 BGR.
            detections: Its detections (None: run the detector).

        Returns:
            The frames decided now, in order (often none).
        """
        if not t_s > self._last_t:
            raise ValueError(f"frame times must increase: {t_s} after {self._last_t}")
        self._last_t = float(t_s)
        if self._t_first is None:
            self._t_first = time.perf_counter()
        with self._stage("detection"):
            if detections is None:
                detections = self.detector.detect(
                    image if getattr(self.detector, "needs_image", True) else None, index)
        with self._stage("person_tracking"):
            self._builder.update(index, t_s, detections, image if self._looks else None)
        self._frames.append((index, float(t_s)))
        # every detected box, heads too, keeps the background off its pixels
        persons = detections.xyxy if len(detections) else np.zeros((0, 4))
        self._pending.append(_Pending(index, float(t_s), image, persons))
        self.frames_in += 1
        if t_s - self._last_tick + 1e-9 < self.live.tick_s:
            return []
        self._last_tick = float(t_s)
        return self._tick(float(t_s), final=False)

    def finish(self) -> list[EmittedFrame]:
        """The input ended: decide every frame still waiting (with the data there is)."""
        if not self._pending:
            return []
        return self._tick(self._last_t, final=True)

    # ------------------------------------------------------------------ one tick
    def _stage(self, name: str) -> _Timer:
        return _Timer(self.seconds, name)

    def _window(self, T: float) -> Frames:
        start = T - self.live.history_s
        if self._pending:  # never past what a frame still waiting needs (after a gap)
            start = min(start, self._pending[0].t_s - self.live.history_s)
        while self._frames and self._frames[0][1] < start:
            self._frames.popleft()
        # the tag states a second before the window's start (the smoother's first rows)
        while self._tags and (not len(self._tags[0][0])
                              or float(self._tags[0][0].t_s.max()) < start - 1.0):
            self._tags.popleft()
        self._builder.forget(start)
        for f in [f for f in self._hist if not self._frames or f < self._frames[0][0]]:
            del self._hist[f]
        fr = np.array([f for f, _ in self._frames], np.int64)
        ts = np.array([t for _, t in self._frames], float)
        return Frames(frame=fr, t_s=ts)

    def _tag_tracks(self) -> TagTracks:
        """The window's tag states with the online smoothers' columns (as ``run``'s)."""
        from optincam.uwb.tracker import smoothed_tracks

        if not self._tags:
            return TagTracks.empty()
        return smoothed_tracks(TagTracks.concat([t for t, _ in self._tags]),
                               FilterHistory.concat([h for _, h in self._tags]),
                               self._uwb_config)

    def _tick(self, T: float, final: bool) -> list[EmittedFrame]:
        from optincam.pipeline import make_identities
        from optincam.vision.ground import ground_positions

        self.ticks += 1
        cfg, cal = self.config, self.calibration
        frames = self._window(T)
        due_t = math.inf if final else T - self.delay_s + 1e-9
        due = [p for p in self._pending if p.t_s <= due_t]
        if not due:
            return []
        with self._stage("person_tracking"):
            tracklets = self._builder.tracklets(frames)
        with self._stage("ground"):
            g = replace(cfg.ground, smooth_lag_s=self.delay_s)
            tracklets = ground_positions(tracklets, cal.camera, cal.tag_height_m,
                                         cal.head_width_m, g)
        hist = None
        if self._want_hist:
            with self._stage("appearance"):
                hist = self._row_histograms(tracklets, due)
            if cfg.appearance.link_online:
                from optincam.pipeline import link_tracklets

                with self._stage("linking"):
                    tracklets = link_tracklets(tracklets, hist, cfg, online=True).tracklets
        with self._stage("uwb_smoothing"):
            tags = self._tag_tracks()
        with self._stage("matching"):
            ids = make_identities(tags, tracklets, cal, cfg, online=True)
            if hist is not None and cfg.appearance.check:
                from optincam.vision.appearance import appearance_check

                ids = appearance_check(ids, tracklets, hist, cfg.appearance, causal=True)
        return self._emit(due, ids, tracklets, tags)

    def _row_histograms(self, tracklets: Tracklets, due: list[_Pending]) -> np.ndarray:
        """(R, D) looks of the rows: those of frames decided earlier as computed then,
        those of the frames decided now from their images (over the frame's rows
        together, as ``row_histograms``), NaN for frames still undecided."""
        from optincam.vision.appearance import body_histograms

        ap = self.config.appearance
        D = int(np.prod(ap.hist_bins))
        out = np.full((len(tracklets), D), np.nan)
        for p in due:
            rows = np.flatnonzero(tracklets.frame == p.index)
            xy = tracklets.xyxy[rows]
            self._hist[p.index] = (xy, body_histograms(p.image, xy, ap) if len(rows)
                                   else np.zeros((0, D)))
        for f in np.unique(tracklets.frame).tolist():
            got = self._hist.get(int(f))
            if got is None:
                continue
            rows = np.flatnonzero(tracklets.frame == f)
            xy, h = got
            same = (np.abs(tracklets.xyxy[rows][:, None, :] - xy[None, :, :]) < 1e-6
                    ).all(-1)  # (rows now, rows then): the same box
            j = np.where(same.any(1), same.argmax(1), -1)
            out[rows[j >= 0]] = h[j[j >= 0]]
        return out

    def _emit(self, due: list[_Pending], ids: Identities, tracklets: Tracklets,
              tags: TagTracks) -> list[EmittedFrame]:
        from optincam.masking.masker import RevealPlan
        from optincam.masking.styles import hidden_image

        out = []
        opt_out = self.config.masking.opt_out
        states = tags.with_state()
        for p in due:
            self._pending.popleft()
            sel = ids.frame == p.index
            rows = ids.select(sel)
            with self._stage("masking"):
                bg = self._background
                if self._running_bg is not None:
                    boxes = np.concatenate([rows.xyxy, p.boxes]) if len(p.boxes) \
                        else rows.xyxy
                    bg = self._running_bg.update(p.image, boxes)
                plan = RevealPlan(rows, opt_out)
                image, n = plan.compose(p.image, hidden_image(p.image, bg, self.style),
                                        self.masker, p.index)
            state = _map_state(p, rows, tracklets.select(tracklets.frame == p.index),
                               states, plan.shown)
            out.append(EmittedFrame(p.index, p.t_s, image, rows, n, state))
            self.frames_out += 1
        return out


def _map_state(p: _Pending, ids: Identities, rows: Tracklets, tags: TagTracks,
               shown: np.ndarray) -> dict:
    """Where the tags (their latest state at the frame's time) and the frame's people
    are, for the live view's map (``shown``: each identity row shown or not)."""
    tag_list = []
    for tag in tags.tag_ids:
        sub = tags.of_tag(tag)
        k = int(np.searchsorted(sub.t_s, p.t_s + 1e-9, side="right")) - 1
        if k >= 0:
            x, y = sub.xyz_world_m[k, :2]
            tag_list.append({"tag_id": tag, "x_m": float(x), "y_m": float(y)})
    by_track = {int(t): i for i, t in enumerate(ids.track_id.tolist())}
    people = []
    for j, tid in enumerate(rows.track_id.tolist()):
        i = by_track.get(int(tid))
        tag = str(ids.tag_id[i]) if i is not None else ""
        x, y = rows.xy_world_m[j]
        people.append({"track_id": int(tid), "x_m": float(x), "y_m": float(y),
                       "revealed": bool(i is not None and shown[i]), "tag_id": tag})
    return {"t_s": p.t_s, "frame": p.index, "tags": tag_list, "people": people}


class _Timer:
    """Adds the seconds of a ``with`` block to ``seconds[name]``."""

    def __init__(self, seconds: dict[str, float], name: str) -> None:
        self.seconds, self.name = seconds, name

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc: object) -> None:
        self.seconds[self.name] = self.seconds.get(self.name, 0.0) + \
            time.perf_counter() - self.t0
