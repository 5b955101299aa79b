"""Run configuration: the stage configs composed, loadable from one JSON file.

Every field has a documented default on its stage's dataclass; a configuration file need
only name what it changes, e.g. ``{"uwb": {"max_silence_s": 3.0}, "matching": {...}}``.
Unknown keys are errors (a typo must not silently fall back to a default). Every run
writes the resolved configuration into ``run.json``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from optincam.io.errors import InputFileError
from optincam.matching.identify import IdentifyConfig
from optincam.matching.matcher import MatchingConfig
from optincam.uwb.tracker import UwbTrackerConfig
from optincam.vision.appearance import AppearanceConfig
from optincam.vision.ground import GroundConfig
from optincam.vision.tracking import PersonTrackerConfig


def to_dict(obj: Any) -> Any:
    """Dataclasses (nested), tuples, paths -> JSON-ready values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def from_dict(cls: type, data: dict, where: str = "config") -> Any:
    """Build dataclass ``cls`` from ``data``, recursing into nested dataclass fields.

    Raises:
        ValueError: Unknown key or a value the dataclass rejects.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected an object, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)} "
                         f"(known: {', '.join(fields)})")
    kwargs = {}
    for name, value in data.items():
        hint = hints.get(name)
        sub = _dataclass_in(hint)
        if sub is not None and isinstance(value, dict):
            kwargs[name] = from_dict(sub, value, f"{where}.{name}")
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None


def _dataclass_in(hint: Any) -> type | None:
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return hint
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        for h in typing.get_args(hint):
            if isinstance(h, type) and dataclasses.is_dataclass(h):
                return h
    return None


@dataclass(frozen=True)
class MaskingConfig:
    """Masking settings.

    Attributes:
        mode: ``silhouette`` (reveal box AND the person's silhouette,
            :class:`optincam.masking.silhouette.SilhouetteMasker`) or ``box`` (the
            paper's dilated box); ``auto`` (default): silhouette where the model and its
            runtime are installed, box otherwise with a warning in ``run.json``.
        style: What hidden pixels show: ``background`` (default, the paper's), ``blur``,
            ``pixelate`` or ``fill`` (:mod:`optincam.masking.styles`).
        opt_out: Hide the tagged people and show everyone else (default False).
        dilate_frac: Each revealed box grows by this fraction of its size on every side.
        dilate_px: And by this many pixels.
        silhouette_model: The segmenter's model file (None: ``pose_landmark_lite.tflite``
            in the models folder).
        background_frames: Frames sampled for the median background (when no clean
            background image is given).
        background_image: A clean background image (``optincam run --background``); None:
            built from the recording's pixels no detected person covers.
        debug_video: Also write the annotated ``debug.mp4``.
    """

    mode: str = "auto"
    style: str = "background"
    opt_out: bool = False
    dilate_frac: float = 0.05
    dilate_px: int = 4
    silhouette_model: str | None = None
    background_frames: int = 50
    background_image: str | None = None
    debug_video: bool = False

    def __post_init__(self) -> None:
        if self.mode not in ("auto", "box", "silhouette"):
            raise ValueError(f"masking.mode {self.mode!r}: expected auto, box or silhouette")
        from optincam.masking.styles import STYLES

        if self.style not in STYLES:
            raise ValueError(f"masking.style {self.style!r}: expected one of "
                             f"{', '.join(STYLES)}")


@dataclass(frozen=True)
class OnlineConfig:
    """Online mode.

    Attributes:
        delay_s: Output delay: frame t is decided from data up to t + delay_s (0: causal).
            At most half of ``window_s`` (a frame is judged from the window ending
            ``delay_s`` after it, so a delay near the window would leave it no past).
        window_s: Length of the sliding matching window (None: the matcher's
            ``online_window_s``). ``RunConfig`` holds ``delay_s`` to at most half of it.
        refine_lag_s: Beyond the output delay, the tag states are also smoothed with
            this fixed lag, and the matcher replaces each moment's distance by the
            refined one once that is known (``OnlineMatcher``): a frame is still decided
            from data up to t + delay_s, but the tracklet's older moments count with
            better tag states. Default 2.0 s (session 12); None, or not above
            ``delay_s``: off (``benchmarks/configs/online_refine_off.json``). Held out on
            the simulator at delay 0, with ``MatchingConfig.chain_min_lead``: with the
            video recall 0.206 -> 0.262 with fewer of the revealed boxes wrong (pooled
            0.49% -> 0.34%, worst case pooled 1.23% -> 0.84%), without it 0.161 ->
            0.203 (0.37% -> 0.33%; docs/RESULTS.md at 39cc3c2). Left off in session 3, when it
            raised the worst case (before ``away_window_s`` and the later rules).
        contest_margin: The Kalman person tracker's ``contest_margin`` online (offline
            runs use ``person_tracking.kalman.contest_margin``; both 4.0 by default, see
            ``KalmanTrackerParams``).
        rescue_gate_chi2: The Kalman person tracker's ``rescue_gate_chi2`` online
            (offline runs use ``person_tracking.kalman.rescue_gate_chi2``). Default None:
            off. With 16.3 (``benchmarks/configs/rescue_online.json``) held-out simulator
            recall online rose 0.182 -> 0.215, but on the real PETS video (YOLOX-Nano
            boxes, eight simulated tag layouts) recall fell a little and more of the
            revealed boxes were the wrong person (docs/RESULTS.md at 39cc3c2): the simulator's box
            jumps are not the real detector's. Off.
    """

    delay_s: float = 0.0
    window_s: float | None = 20.0
    refine_lag_s: float | None = 2.0
    contest_margin: float | None = 4.0
    rescue_gate_chi2: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(float(self.delay_s)) and float(self.delay_s) >= 0):
            raise ValueError(f"delay_s must be finite and >= 0, got {self.delay_s}")
        if self.window_s is not None and not (math.isfinite(float(self.window_s))
                                              and float(self.window_s) > 0):
            raise ValueError(f"window_s must be finite and positive, got {self.window_s}")
        if self.refine_lag_s is not None and not (math.isfinite(float(self.refine_lag_s))
                                                  and float(self.refine_lag_s) >= 0):
            raise ValueError(f"refine_lag_s must be finite and >= 0 or None, got "
                             f"{self.refine_lag_s}")
        if self.contest_margin is not None and not float(self.contest_margin) >= 0:
            raise ValueError(f"contest_margin must be >= 0 or None, got "
                             f"{self.contest_margin}")
        if self.rescue_gate_chi2 is not None and not float(self.rescue_gate_chi2) > 0:
            raise ValueError(f"rescue_gate_chi2 must be positive or None, got "
                             f"{self.rescue_gate_chi2}")  # >= gate_chi2: KalmanTrackerParams


@dataclass(frozen=True)
class LiveConfig:
    """``optincam live``'s own settings (the pipeline's are a :class:`RunConfig`).

    Attributes:
        history_s: How far back each decision looks: the tracklets, tag tracks and the
            carrier model are recomputed over the last ``history_s`` at every tick. 30 s:
            longer than the online matching window (``OnlineConfig.window_s``, 20 s) plus
            the refine lag (2 s), so the carrier model sees as much of a track as the
            rules matcher's window does. What the bound costs against an unbounded one
            (``run --online``): recall 0.142 -> 0.138 on a 12-person simulated scene and
            0.629 -> 0.626 on PETS, the wrong-person share unchanged
            (``benchmarks/live.py``); the recomputation's time grows with it.
        tick_s: How often the due frames are decided, seconds: a frame leaves the session
            between ``delay_s`` and ``delay_s + tick_s`` after it was taken (plus the
            tick's own time). 1 s: one tick's stages take about 0.26 s on a 12-person
            10 fps scene and 0.13 s on PETS with 2 tags (``benchmarks/live.py``), so once
            a second they keep to a quarter of one core (half at 0.5 s, where the live
            pipeline's throughput fell from 25.7 to 17.5 fps on that scene), for a median
            latency of ``delay_s`` + 0.6-0.8 s.
        queue_s: Frames waiting for the pipeline, at most this long's worth of the
            camera's nominal rate (the oldest are dropped beyond it): a tick's burst of
            work (0.1-0.4 s, as above) passes without dropping frames, and the output
            never falls further behind than this.
        segment_s: Length of each masked video segment, seconds: a crash loses at most
            the segment being written. 10 s: a few hundred kilobytes per segment at the
            simulator's resolution, few enough files for an hour (360).
    """

    history_s: float = 30.0
    tick_s: float = 1.0
    queue_s: float = 0.5
    segment_s: float = 10.0

    def __post_init__(self) -> None:
        for name in ("history_s", "tick_s", "queue_s", "segment_s"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"live.{name} must be finite and positive, got {v}")
        if self.tick_s > self.history_s:
            raise ValueError(f"live.tick_s ({self.tick_s:g} s) must not exceed "
                             f"live.history_s ({self.history_s:g} s)")


#: The matchers ``RunConfig.matcher`` names.
MATCHERS = ("model", "paper", "rules")


@dataclass(frozen=True)
class RunConfig:
    """Everything ``optincam run`` can be told, by stage."""

    #: ``optincam run`` adapts the tags' R to their innovations (the tracker's own default
    #: is the paper's fixed-R filter, which the noise calibration tunes), down-weights
    #: readings beyond the 95 % quantile of their innovation distance (Huber's weight: an
    #: NLoS reading the detector misses pulls the track less; on validation_crowds the
    #: filtered tag error is 0.71 m against 0.78 m with the Gaussian update, smoothed 0.38
    #: against 0.43 m: ``benchmarks/uwb_crowds.py`` with and without ``--set
    #: robust_probability=null``) and keeps a row for every reading
    #: (``tag_tracks.csv``: one per reading, stateless ones empty).
    uwb: UwbTrackerConfig = field(default_factory=lambda: UwbTrackerConfig(
        adaptive_noise=True, keep_stateless_rows=True, robust_probability=0.95))
    person_tracking: PersonTrackerConfig = field(default_factory=PersonTrackerConfig)
    #: Where a recording has a video: clothes colour re-links the tracker's fragments
    #: (:mod:`optincam.vision.linking`) and masks rows whose look departs from their
    #: track's (:mod:`optincam.vision.appearance`).
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    online: OnlineConfig = field(default_factory=OnlineConfig)
    #: Who decides the rows: ``model`` (the carrier model, :mod:`optincam.matching.identify`,
    #: settings in ``identify``), ``paper`` (the paper's program, Eq. 2-5, with the
    #: calibration's ``c_th``/``u_th``) or ``rules`` (the assignment with privacy rules,
    #: settings in ``matching``).
    matcher: str = "model"
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    #: Run the image detector on every ``detect_every``-th frame only (1: every frame):
    #: the tracker skips the others and their rows are filled between its detected
    #: frames (``person_tracking.interpolate_gaps_s``; online only within the output
    #: delay, so at delay 0 the skipped frames have nobody revealed). A speed lever of
    #: issue 26, measured in ``benchmarks/pets_end_to_end.py --detect-every 2``
    #: (docs/RESULTS.md); not the default, as it costs recall.
    detect_every: int = 1

    def __post_init__(self) -> None:
        if int(self.detect_every) < 1:
            raise ValueError(f"detect_every must be >= 1, got {self.detect_every}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher must be one of {', '.join(MATCHERS)}, got "
                             f"{self.matcher!r}")
        # a frame is decided from the window ending delay_s after it: what it has of its
        # own past is window - delay_s, less and less as the delay nears the window
        window = float(self.online.window_s if self.online.window_s is not None
                       else self.matching.online_window_s)
        if float(self.online.delay_s) > 0.5 * window:
            raise ValueError(f"online.delay_s ({float(self.online.delay_s):g} s) must be at "
                             f"most half of the online window ({window:g} s): a frame is "
                             f"judged from the {window:g} s ending delay_s after it; raise "
                             "online.window_s for longer delays")

    @classmethod
    def from_json(cls, path: str | Path) -> RunConfig:
        """Read a configuration file (JSON); errors name the file and the key."""
        path = Path(path)
        if not path.is_file():
            raise InputFileError(path, "configuration file not found")
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise InputFileError(path, f"invalid JSON: {e.msg}", e.lineno) from None
        try:
            return from_dict(cls, data)
        except ValueError as e:
            raise InputFileError(path, str(e)) from None
