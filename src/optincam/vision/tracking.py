"""Person tracking over person boxes, heads carried along.

Two trackers (``PersonTrackerConfig.method``):

* ``"kalman"`` (default): the scale-aware head-space Kalman tracker of
  :mod:`~optincam.vision.kalman_tracker`: it keeps people at different depths apart where
  their boxes overlap, and ends a track rather than continue it through a contested
  association (pure fragments; the matcher chains fragments of one tag).
* ``"ocsort"``: OC-SORT (Roboflow ``trackers``) on the person boxes. After OC-SORT's
  update, every OC-SORT tracklet updated in this frame is matched back to the input box it
  was updated with (its last observation is that box, exactly), and so to the input's
  score, head box and flags; it runs in timestamp mode and ``lost_track_s`` is the time a
  lost track is kept.

:class:`PersonTracker` is the online tracker: one ``update`` per frame with that frame's
(paired) person boxes, returning the tracked rows of the frame. Each track also gets a key
of ours, which lets the offline :func:`track_detections` give a track's id to its rows from
before it was confirmed (``backfill``), and online with an output delay to the rows
confirmed within it (``causal_delay_s``). Offline (and online within the delay) the frames a
track missed are filled by interpolation (:func:`interpolate_gaps`). Synthetic person boxes
(a head alone) use the recording's own person-to-head box proportions
(:class:`~optincam.vision.pairing.BodyProportions`; offline the whole recording's, online
those seen so far).

Track ids are 0, 1, 2, ... in order of confirmation; a new tracker (``reset``) starts again
at 0.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from optincam.io.tables import Detections, Frames, Tracklets
from optincam.vision.appearance import AppearanceConfig, body_histograms
from optincam.vision.detectors import Detector, SavedDetections
from optincam.vision.kalman_tracker import KalmanPersonTracker, KalmanTrackerParams
from optincam.vision.pairing import BodyProportions, PairedPersons, PairingConfig, pair_heads


@dataclass(frozen=True)
class PersonTrackerConfig:
    """Tracker and pairing parameters.

    Attributes:
        method: ``"kalman"`` (default): the scale-aware Kalman tracker of
            :mod:`~optincam.vision.kalman_tracker` (keeps people at different depths apart
            where their boxes overlap); ``"ocsort"``: OC-SORT (Roboflow ``trackers``), the
            paper's tracker. OC-SORT tracks the real PETS video better (MOTA 0.81 / IDF1
            0.55 against 0.66 / 0.37: ``benchmarks/pets.py --method``), but its identity
            switches between people in crowds carry a matched tag onto the wrong person:
            on the simulator's crowds the matcher then misidentified up to 32% offline
            (``benchmarks/identification.py``) against at most 1.8% with this tracker.
            Privacy first: the Kalman tracker is the default.
        lost_track_s: How long a track without detections is kept, seconds (OC-SORT's
            default: 30 frames at 30 fps).
        min_hits: Consecutive matches before OC-SORT confirms a track (gives it an id).
        iou_threshold: Minimum IoU to associate a detection with a track.
        direction_weight: OC-SORT's direction-consistency weight.
        score_threshold: Detections below this never start or update tracks (``trackers``'
            default; on PETS with YOLOX-Nano it keeps a static sign, scored 0.5-0.56, out).
        delta_t: Frames back for OC-SORT's velocity estimate.
        frame_rate_hz: Nominal frame rate for OC-SORT's Kalman steps; None: from the
            frames' times (10 Hz for a single frame).
        backfill: Offline: rows of a track before its confirmation get its id (False:
            online, see ``causal_delay_s``).
        pairing: Head-to-person pairing geometry.
        kalman: Further parameters of the Kalman tracker.
        interpolate_gaps_s: Frames a track missed between two of its rows at most this
            far apart get interpolated rows (see :func:`interpolate_gaps`; offline, or
            online within ``causal_delay_s``); 0: none. Default 0.3 s: a missed detection
            or two, not an occlusion (a box interpolated through an occlusion shows the
            occluder).
        causal_delay_s: Online (``backfill`` False): how long after a frame its rows may
            still be completed: rows of a track from before its confirmation keep the id
            if it was confirmed within this delay, and gaps closed within it are
            interpolated (0: strictly causal).
    """

    lost_track_s: float = 1.0
    min_hits: int = 3
    iou_threshold: float = 0.3
    direction_weight: float = 0.2
    score_threshold: float = 0.6
    delta_t: int = 3
    frame_rate_hz: float | None = None
    backfill: bool = True
    pairing: PairingConfig = field(default_factory=PairingConfig)
    method: str = "kalman"
    kalman: KalmanTrackerParams = field(default_factory=KalmanTrackerParams)
    interpolate_gaps_s: float = 0.3
    causal_delay_s: float = 0.0

    def __post_init__(self) -> None:
        if self.method not in ("kalman", "ocsort"):
            raise ValueError(f"method must be 'kalman' or 'ocsort', got {self.method!r}")
        if not (self.interpolate_gaps_s >= 0 and self.causal_delay_s >= 0):
            raise ValueError("interpolate_gaps_s and causal_delay_s must be >= 0")
        if not self.lost_track_s >= 0:
            raise ValueError(f"lost_track_s must be >= 0, got {self.lost_track_s}")
        if self.min_hits < 1:
            raise ValueError(f"min_hits must be >= 1, got {self.min_hits}")
        if self.frame_rate_hz is not None and not self.frame_rate_hz > 0:
            raise ValueError(f"frame_rate_hz must be positive, got {self.frame_rate_hz}")


def _empty_tracklets() -> Tracklets:
    t = Tracklets.empty()
    return Tracklets(t.frame, t.t_s, t.track_id, t.xyxy, t.score, t.xy_world_m,
                     extra={"synthetic": np.zeros(0)})


@dataclass
class _StepResult:
    """Per input box of one frame: our tracklet key (-1: none) and its current id (-1)."""

    key: np.ndarray
    track_id: np.ndarray


class PersonTracker:
    """Online person tracker (OC-SORT) with heads carried along.

    Args:
        config: Parameters.
        frame_rate_hz: Overrides ``config.frame_rate_hz`` (10 Hz when both are None).
    """

    def __init__(self, config: PersonTrackerConfig = PersonTrackerConfig(),
                 frame_rate_hz: float | None = None) -> None:
        self.config = config
        rate = frame_rate_hz if frame_rate_hz is not None else config.frame_rate_hz
        self.frame_rate_hz = float(rate) if rate is not None else 10.0
        self.reset()

    def reset(self) -> None:
        """Forget all tracks; ids start again at 0 (a new tracker instance)."""
        c = self.config
        self._next_key = 0
        self.key_to_id: dict[int, int] = {}
        self._last_t: float | None = None
        self._proportions = BodyProportions(c.pairing)
        if c.method == "kalman":
            self._kalman: KalmanPersonTracker | None = KalmanPersonTracker(
                c.kalman, c.lost_track_s, c.min_hits, c.score_threshold)
            self.key_to_id = self._kalman.key_to_id
            return
        self._kalman = None
        from trackers import OCSORTTracker

        self._tracker = OCSORTTracker(
            lost_track_buffer=int(round(c.lost_track_s * 30.0)),
            frame_rate=self.frame_rate_hz,
            minimum_consecutive_frames=c.min_hits,
            minimum_iou_threshold=c.iou_threshold,
            direction_consistency_weight=c.direction_weight,
            high_conf_det_threshold=c.score_threshold,
            delta_t=c.delta_t,
        )

    # ------------------------------------------------------------------ core step
    def _step(self, t_s: float, xyxy: np.ndarray, scores: np.ndarray,
              synthetic: np.ndarray | None = None, heads: np.ndarray | None = None,
              looks: np.ndarray | None = None) -> _StepResult:
        n = len(xyxy)
        if not math.isfinite(t_s):
            raise ValueError(f"frame time must be finite, got {t_s}")
        if self._last_t is not None and not t_s > self._last_t:
            raise ValueError(f"frame times must increase: {t_s} after {self._last_t}")
        self._last_t = float(t_s)
        if self._kalman is not None:
            out = self._kalman.step(float(t_s), np.asarray(xyxy, float).reshape(-1, 4),
                                    np.asarray(scores, float).reshape(-1), heads,
                                    None if synthetic is None else np.asarray(synthetic) > 0,
                                    looks)
            return _StepResult(key=out.key, track_id=out.track_id)
        import supervision as sv

        dets = sv.Detections(xyxy=xyxy.astype(np.float64).reshape(-1, 4),
                             confidence=scores.astype(np.float64))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            self._tracker.update(dets, timestamp=float(t_s))
        key = np.full(n, -1, np.int64)
        fresh = [trk for trk in self._tracker.tracks if trk.time_since_update == 0]
        if fresh and n:
            obs = np.array([np.asarray(trk.last_observation, float) for trk in fresh])
            equal = (obs[:, None, :] == xyxy[None, :, :]).all(-1)  # (T, N)
            taken = np.zeros(n, bool)
            for j, trk in enumerate(fresh):
                cand = np.flatnonzero(equal[j] & ~taken)
                if len(cand) == 0:
                    continue
                if not hasattr(trk, "_optincam_key"):
                    trk._optincam_key = self._next_key
                    self._next_key += 1
                key[cand[0]] = trk._optincam_key
                taken[cand[0]] = True
        for trk in self._tracker.tracks:
            if trk.tracker_id >= 0 and hasattr(trk, "_optincam_key"):
                self.key_to_id[trk._optincam_key] = int(trk.tracker_id)
        tid = np.array([self.key_to_id.get(int(k), -1) for k in key], np.int64)
        return _StepResult(key=key, track_id=tid)

    @staticmethod
    def _inputs(persons_xyxy: Any, scores: Any, heads_xyxy: Any
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xyxy = np.asarray(persons_xyxy, float).reshape(-1, 4)
        sc = np.asarray(scores, float).reshape(-1)
        if len(sc) != len(xyxy):
            raise ValueError(f"{len(xyxy)} boxes but {len(sc)} scores")
        if heads_xyxy is None:
            heads = np.full((len(xyxy), 4), np.nan)
        else:
            heads = np.asarray(heads_xyxy, float).reshape(-1, 4)
            if len(heads) != len(xyxy):
                raise ValueError(f"{len(xyxy)} boxes but {len(heads)} head rows")
        return xyxy, sc, heads

    def update(self, frame: int, t_s: float, persons_xyxy: np.ndarray, scores: np.ndarray,
               heads_xyxy: np.ndarray | None = None,
               synthetic: np.ndarray | None = None) -> Tracklets:
        """Track one frame.

        Args:
            frame: Frame index.
            t_s: Frame time, seconds (strictly increasing between calls).
            persons_xyxy: (N, 4) person boxes.
            scores: (N,) their scores.
            heads_xyxy: (N, 4) each person's paired head box, NaN rows for none (None:
                no heads).
            synthetic: (N,) bool, persons made from a head alone (kept as the
                ``synthetic`` extra column).

        Returns:
            The frame's tracked persons (those of tracks that have an id), with
            ``xy_world_m`` NaN and ``ground_method`` ``none`` (see ``ground_positions``).
        """
        xyxy, sc, heads = self._inputs(persons_xyxy, scores, heads_xyxy)
        syn = np.zeros(len(xyxy)) if synthetic is None else np.asarray(synthetic, float)
        res = self._step(t_s, xyxy, sc, syn, heads)
        m = res.track_id >= 0
        return _rows(frame, t_s, res.track_id[m], xyxy[m], sc[m], heads[m], syn[m])

    def update_detections(self, dets: Detections, t_s: float, frame: int | None = None
                          ) -> Tracklets:
        """Track one frame from its raw person and head detections (paired here).

        Args:
            dets: The frame's detections.
            t_s: Frame time.
            frame: Frame index (default: that of the detections, else 0).

        Returns:
            As :meth:`update`.
        """
        pp = _pair_persons(dets, self.config.pairing)
        if self.config.pairing.learn_proportions:
            self._proportions.add(pp)
            pp = self._proportions.resynthesise(pp)
        if frame is None:
            frame = int(dets.frame[0]) if len(dets) else 0
        return self.update(frame, t_s, pp.xyxy, pp.score, pp.head_xyxy,
                           pp.synthetic.astype(float))


def _pair_persons(dets: Detections, config: PairingConfig) -> PairedPersons:
    is_head = dets.is_head
    return pair_heads(dets.xyxy[~is_head], dets.score[~is_head], dets.xyxy[is_head],
                      dets.score[is_head], config)


def _pair(dets: Detections, config: PairingConfig
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pp = _pair_persons(dets, config)
    return pp.xyxy, pp.score, pp.head_xyxy, pp.synthetic.astype(float)


def _rows(frame: int | np.ndarray, t_s: float | np.ndarray, track_id: np.ndarray,
          xyxy: np.ndarray, score: np.ndarray, heads: np.ndarray, synthetic: np.ndarray
          ) -> Tracklets:
    n = len(track_id)
    return Tracklets(frame=np.broadcast_to(np.asarray(frame, np.int64), (n,)).copy(),
                     t_s=np.broadcast_to(np.asarray(t_s, float), (n,)).copy(),
                     track_id=track_id, xyxy=xyxy, score=score,
                     xy_world_m=np.full((n, 2), np.nan), head_xyxy=heads,
                     ground_method=np.full(n, "none", dtype=object),
                     extra={"synthetic": np.asarray(synthetic, float)})


def _frame_rate(frames: Frames, config: PersonTrackerConfig) -> float:
    if config.frame_rate_hz is not None:
        return float(config.frame_rate_hz)
    return float(frames.fps)


def read_video_frames(video_path: str | Path, frames: Frames
                      ) -> Iterator[tuple[int, int, np.ndarray]]:
    """Yield ``(row, frame_index, image)`` for the frames of ``frames`` from a video.

    Frame ``i`` of the video is row ``i`` of ``frames`` (spec).

    Args:
        video_path: Any file OpenCV reads.
        frames: The recording's frames.

    Raises:
        FileNotFoundError: No such video.
        ValueError: OpenCV cannot open it.
    """
    import cv2

    path = Path(video_path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: video file not found")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open this video")
    try:
        for i in range(len(frames)):
            ok, img = cap.read()
            if not ok:
                warnings.warn(f"{path}: video ends after {i} frames; frames.csv lists "
                              f"{len(frames)}", RuntimeWarning, stacklevel=2)
                return
            yield i, int(frames.frame[i]), img
    finally:
        cap.release()


def detect_video(detector: Detector, frames: Frames, video_path: str | Path | None = None
                 ) -> Detections:
    """Run a detector over every frame of a recording.

    Args:
        detector: Any :class:`Detector`.
        frames: The recording's frames.
        video_path: The video; needed when ``detector.needs_image``.

    Returns:
        All frames' detections.
    """
    parts: list[Detections] = []
    if getattr(detector, "needs_image", True):
        if video_path is None:
            raise ValueError("this detector needs the video: pass video_path")
        for _, f, img in read_video_frames(video_path, frames):
            parts.append(detector.detect(img, f))
    else:
        parts = [detector.detect(None, int(f)) for f in frames.frame]
    parts = [p for p in parts if len(p)]
    return Detections.concat(parts) if parts else Detections.empty()


def track_detections(detections: Detections, frames: Frames,
                     config: PersonTrackerConfig = PersonTrackerConfig(),
                     images: Iterable[tuple[int, np.ndarray]] | None = None,
                     appearance: AppearanceConfig | None = None,
                     detected: np.ndarray | None = None) -> Tracklets:
    """Offline tracking of a whole recording's detections.

    Heads are paired with persons per frame; with ``config.backfill`` a track's rows
    from before OC-SORT confirmed it carry its id; rows of tracks never confirmed are
    dropped.

    With ``images`` (and the Kalman tracker with ``appearance_weight`` set) each
    detection's body colour histogram
    (:func:`~optincam.vision.appearance.body_histograms`, over the frame's paired person
    boxes) joins the association cost: the tracker then tells apart people whose motion
    alone would contest each other (fewer cut tracks). Causal: frame
    ``f``'s association sees only frame ``f``'s image and the tracks' looks so far.

    Args:
        detections: All frames' detections (frames not in ``frames`` are ignored).
        frames: The recording's frames (times).
        config: Parameters.
        images: ``(frame index, BGR image)`` for the rows of ``frames``, in order (None:
            motion alone). Where it ends early, the remaining frames use motion alone.
        appearance: Histogram settings (bins, least pixels; defaults when None).
        detected: (F,) bool, the frames the detector ran on (None: all). The tracker
            skips the others (it predicts across them at its next step) and their rows
            come from gap filling (``config.interpolate_gaps_s``; online within
            ``causal_delay_s``): detection on every k-th frame.

    Returns:
        Tracklets sorted by frame then track id (ground positions not yet made).
    """
    if detected is not None:
        detected = np.asarray(detected, bool)
        if detected.shape != (len(frames),):
            raise ValueError(f"detected has {detected.shape} entries for {len(frames)} frames")
    saved = SavedDetections(detections)
    paired = [_pair_persons(saved.detect(None, f), config.pairing)
              for f in frames.frame.tolist()]
    props = None
    if config.pairing.learn_proportions and config.backfill:  # offline: the whole recording's
        props = BodyProportions(config.pairing)
        for pp in paired:
            props.add(pp)
    builder = TrackletBuilder(config, _frame_rate(frames, config), appearance, props)
    image_iter = iter(images) if images is not None and builder.uses_looks else None
    for i, (f, t, pp) in enumerate(zip(frames.frame.tolist(), frames.t_s.tolist(), paired,
                                       strict=True)):
        image = None
        if image_iter is not None:
            nxt = next(image_iter, None)
            if nxt is None:  # the video ended early (read_video_frames warned): motion
                image_iter = None
            else:
                if int(nxt[0]) != int(f):
                    raise ValueError(f"images out of step with the frames: image of frame "
                                     f"{nxt[0]} given for frame {f}")
                image = nxt[1]
        if detected is None or detected[i]:
            builder.update(f, t, pp, image)
    return builder.tracklets(frames)


class TrackletBuilder:
    """Frame-by-frame tracking whose rows become tracklets on demand: the loop of
    :func:`track_detections`, and ``optincam live``'s tracker (one :meth:`update` per
    frame, :meth:`tracklets` whenever the decisions are due, :meth:`forget` to bound the
    rows kept).

    With ``config.backfill`` False (online) a row carries its track's id only once the
    track was confirmed within ``config.causal_delay_s`` of the row, and gaps are filled
    only that far back: :meth:`tracklets` over the frames up to ``T`` gives, for every row
    at most ``T - causal_delay_s``, what it gives over any longer input.

    Args:
        config: Tracking parameters.
        frame_rate_hz: The frame rate (the OC-SORT tracker's buffer).
        appearance: Histogram settings for the tracker's looks (defaults when None).
        proportions: Person-to-head box proportions learnt beforehand (offline: the whole
            recording's); None: learnt from the frames so far, where
            ``config.pairing.learn_proportions``.
    """

    def __init__(self, config: PersonTrackerConfig, frame_rate_hz: float,
                 appearance: AppearanceConfig | None = None,
                 proportions: BodyProportions | None = None) -> None:
        self.config = config
        self.tracker = PersonTracker(config, frame_rate_hz=frame_rate_hz)
        self.appearance = appearance if appearance is not None else AppearanceConfig()
        self._learn = config.pairing.learn_proportions
        self._causal_props = proportions is None
        self._props = proportions if proportions is not None else BodyProportions(
            config.pairing)
        self._keys: list[np.ndarray] = []
        self._rows: list[Tracklets] = []
        self._confirmed_at: dict[int, float] = {}

    @property
    def uses_looks(self) -> bool:
        """Whether :meth:`update` uses the frame's image (the Kalman tracker with an
        ``appearance_weight``)."""
        c = self.config
        return c.method == "kalman" and c.kalman.appearance_weight is not None

    def update(self, frame: int, t_s: float, persons: PairedPersons | Detections,
               image: np.ndarray | None = None) -> None:
        """Track one frame: its paired persons (or raw detections, paired here) and, for
        the looks, its (H, W, 3) BGR image (None: motion alone)."""
        pp = persons if isinstance(persons, PairedPersons) else \
            _pair_persons(persons, self.config.pairing)
        if self._learn:
            if self._causal_props:
                self._props.add(pp)
            pp = self._props.resynthesise(pp)
        xyxy, sc, heads, syn = pp.xyxy, pp.score, pp.head_xyxy, pp.synthetic.astype(float)
        looks = body_histograms(image, xyxy, self.appearance) \
            if image is not None and self.uses_looks else None
        res = self.tracker._step(t_s, xyxy, sc, syn, heads, looks)
        key_to_id = self.tracker.key_to_id
        if len(key_to_id) > len(self._confirmed_at):
            for k in list(key_to_id)[len(self._confirmed_at):]:
                self._confirmed_at[int(k)] = float(t_s)
        m = res.key >= 0
        if m.any():
            self._keys.append(res.key[m])
            self._rows.append(_rows(frame, t_s, res.track_id[m], xyxy[m], sc[m], heads[m],
                                    syn[m]))

    def forget(self, before_t_s: float) -> None:
        """Drop the rows of frames before ``before_t_s`` (their tracks go on)."""
        keep = [i for i, r in enumerate(self._rows) if r.t_s[0] >= before_t_s]
        self._rows = [self._rows[i] for i in keep]
        self._keys = [self._keys[i] for i in keep]

    def tracklets(self, frames: Frames) -> Tracklets:
        """The rows so far as tracklets with their final ids (``frames``: those the rows
        are in, for gap filling), sorted by frame then track id."""
        config = self.config
        if not self._rows:
            return _empty_tracklets()
        out = Tracklets.concat(self._rows)
        key = np.concatenate(self._keys)
        key_to_id = self.tracker.key_to_id
        final = np.array([key_to_id.get(int(k), -1) for k in key], np.int64)
        if not config.backfill:
            # causal: a row carries its id only once known, within causal_delay_s
            known = np.array([self._confirmed_at.get(int(k), math.inf) for k in key])
            final = np.where(known <= out.t_s + config.causal_delay_s + 1e-9, final, -1)
        out = _with_ids(out, final).select(final >= 0)
        if config.interpolate_gaps_s > 0 and (config.backfill or config.causal_delay_s > 0):
            limit = None if config.backfill else config.causal_delay_s
            out = interpolate_gaps(out, frames, config.interpolate_gaps_s, limit)
        order = np.lexsort((out.track_id, out.frame))
        return out.select(order)


def interpolate_gaps(tracklets: Tracklets, frames: Frames, max_gap_s: float,
                     causal_delay_s: float | None = None) -> Tracklets:
    """Rows for the frames a track missed between two of its rows.

    For every gap of a track between two rows at most ``max_gap_s`` apart, each missing
    frame of ``frames`` gets a row with the box interpolated linearly in time between the
    two rows; with ``causal_delay_s`` only the frames at most that long before the row
    that closes the gap (a decision delayed by that much knows it). Such rows carry no
    measurement: no head box (so no ground position is made from them), score the lower
    of the two, ``synthetic = 1`` and the extra column ``interpolated = 1`` (0 on all
    other rows).

    Args:
        tracklets: Tracked rows (with ids).
        frames: The recording's frames.
        max_gap_s: Longest gap bridged, seconds.

    Returns:
        The rows plus the interpolated ones (unsorted).
    """
    extra = dict(tracklets.extra)
    extra["interpolated"] = np.zeros(len(tracklets))
    base = Tracklets(tracklets.frame, tracklets.t_s, tracklets.track_id, tracklets.xyxy,
                     tracklets.score, tracklets.xy_world_m, tracklets.head_xyxy,
                     tracklets.ground_method, tracklets.ground_cov_m2, extra)
    if len(tracklets) < 2 or len(frames) < 2:
        return base
    fr_all = np.asarray(frames.frame, np.int64)
    t_all = np.asarray(frames.t_s, float)
    pos = {int(f): i for i, f in enumerate(fr_all.tolist())}
    order = np.lexsort((tracklets.frame, tracklets.track_id))
    tid, fr, ts = tracklets.track_id[order], tracklets.frame[order], tracklets.t_s[order]
    same = tid[1:] == tid[:-1]
    a = np.flatnonzero(same & (ts[1:] - ts[:-1] <= max_gap_s + 1e-9))
    if len(a) == 0:
        return base
    new_rows: list[tuple[int, int, float]] = []  # (row a, row b, frame index into frames)
    for i in a.tolist():
        ia, ib = pos.get(int(fr[i])), pos.get(int(fr[i + 1]))
        if ia is None or ib is None or ib - ia < 2:
            continue
        for q in range(ia + 1, ib):
            new_rows.append((order[i], order[i + 1], q))
    if not new_rows:
        return base
    ra, rb, q = (np.array(v) for v in zip(*new_rows, strict=True))
    if causal_delay_s is not None:
        k = tracklets.t_s[rb] <= t_all[q] + causal_delay_s + 1e-9
        ra, rb, q = ra[k], rb[k], q[k]
        if len(q) == 0:
            return base
    t = t_all[q]
    w = ((t - tracklets.t_s[ra]) / (tracklets.t_s[rb] - tracklets.t_s[ra]))[:, None]
    xyxy = tracklets.xyxy[ra] + w * (tracklets.xyxy[rb] - tracklets.xyxy[ra])
    n = len(q)
    add_extra = {k: np.full(n, np.nan) for k in tracklets.extra}
    add_extra["synthetic"] = np.ones(n)
    add_extra["interpolated"] = np.ones(n)
    add = Tracklets(frame=fr_all[q], t_s=t, track_id=tracklets.track_id[ra], xyxy=xyxy,
                    score=np.minimum(tracklets.score[ra], tracklets.score[rb]),
                    xy_world_m=np.full((n, 2), np.nan), extra=add_extra)
    return Tracklets.concat([base, add])


def _with_ids(t: Tracklets, ids: np.ndarray) -> Tracklets:
    return Tracklets(t.frame, t.t_s, ids, t.xyxy, t.score, t.xy_world_m, t.head_xyxy,
                     t.ground_method, t.ground_cov_m2, dict(t.extra))


def track_people(detector_or_detections: Detector | Detections, frames: Frames,
                 video_path: str | Path | None = None,
                 config: PersonTrackerConfig = PersonTrackerConfig()) -> Tracklets:
    """Detect (when given a detector) and track the people of a recording, offline.

    Args:
        detector_or_detections: A :class:`Detector` (run on the video's frames; a
            detector with ``needs_image`` False, e.g. :class:`SavedDetections`, needs no
            video) or the recording's :class:`Detections`.
        frames: The recording's frames.
        video_path: The video, for detectors that need images.
        config: Tracking parameters.

    Returns:
        Tracklets (see :func:`track_detections`).
    """
    if isinstance(detector_or_detections, Detections):
        dets = detector_or_detections
    else:
        dets = detect_video(detector_or_detections, frames, video_path)
    return track_detections(dets, frames, config)
