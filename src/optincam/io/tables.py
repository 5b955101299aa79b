"""The columnar data types at the stage boundaries, and their CSV readers and writers.

Each type holds arrays with one row per object (units and frames in the field names) and
validates itself on construction. ``from_csv`` reads the spec's file with full checks;
``to_csv`` writes it atomically. Unknown columns of an input file are kept in ``extra``
and written back out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import numpy as np

from optincam.io.csvio import Column, is_number, read_csv_columns, write_csv_columns
from optincam.io.errors import InputFileError

T = TypeVar("T", bound="Table")

DETECTION_CLASSES = ("person", "head")


def _as_float(a: Any, shape_tail: tuple[int, ...] = ()) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1 and shape_tail == () or arr.shape[1:] == shape_tail:
        return arr
    if arr.size == 0:
        return arr.reshape((0, *shape_tail))
    raise ValueError(f"expected shape (N, {shape_tail}), got {arr.shape}")


def _as_str(a: Any) -> np.ndarray:
    arr = np.asarray(a, dtype=object)
    if arr.ndim != 1:
        arr = arr.reshape(-1)
    return np.array(["" if v is None else str(v) for v in arr.tolist()], dtype=object)


class Table:
    """Base of the columnar types: every ndarray field has one row per object.

    Fields named ``extra`` (str -> (N,) array) hold columns the type does not know.
    """

    _row_fields: ClassVar[tuple[str, ...]] = ()

    def __len__(self) -> int:
        return len(getattr(self, self._row_fields[0]))

    def _check_lengths(self) -> None:
        n = len(self)
        for name in self._row_fields:
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"{type(self).__name__}.{name} has {len(getattr(self, name))} rows, "
                    f"expected {n}"
                )
        for name in ("extra", "features"):
            d = getattr(self, name, None)
            if d:
                for k, v in d.items():
                    if len(v) != n:
                        raise ValueError(f"{type(self).__name__}.{name}[{k!r}] has "
                                         f"{len(v)} rows, expected {n}")

    def select(self: T, index: Any) -> T:
        """Rows by boolean mask, integer indices or slice, as a new table of the same type."""
        changes: dict[str, Any] = {}
        for name in self._row_fields:
            changes[name] = getattr(self, name)[index]
        for name in ("extra", "features"):
            d = getattr(self, name, None)
            if d is not None:
                changes[name] = {k: v[index] for k, v in d.items()}
        return dataclasses.replace(self, **changes)  # type: ignore[type-var]

    @classmethod
    def concat(cls: type[T], tables: list[T]) -> T:
        """Rows of several tables of this type, in order (extra columns: the common ones)."""
        if not tables:
            raise ValueError("concat needs at least one table")
        changes: dict[str, Any] = {}
        for name in cls._row_fields:
            changes[name] = np.concatenate([getattr(t, name) for t in tables])
        for name in ("extra", "features"):
            if hasattr(tables[0], name):
                keys = set(getattr(tables[0], name))
                for t in tables[1:]:
                    keys &= set(getattr(t, name))
                changes[name] = {k: np.concatenate([getattr(t, name)[k] for t in tables])
                                 for k in getattr(tables[0], name) if k in keys}
        return dataclasses.replace(tables[0], **changes)  # type: ignore[type-var]


# --------------------------------------------------------------------------- uwb.csv


@dataclass(frozen=True)
class UwbReadings(Table):
    """UWB readings, one row per reading (``uwb.csv``).

    Attributes:
        t_s: (N,) reading time on the UWB clock, seconds.
        tag_id: (N,) tag identifier (str).
        range_m: (N,) measured range; NaN for a failed round.
        azimuth_rad: (N,) azimuth in the anchor's local frame; NaN for range-only readings.
        elevation_rad: (N,) elevation in the anchor's local frame; NaN for range-only.
        anchor_id: (N,) anchor identifier (str, default ``"0"``).
        nlos_true: (N,) ground-truth NLoS label (0/1) or NaN; evaluation only, never used
            by tracking.
        features: numeric signal-quality columns by name, each (N,).
        extra: non-numeric unknown columns, each (N,).
    """

    t_s: np.ndarray
    tag_id: np.ndarray
    range_m: np.ndarray
    azimuth_rad: np.ndarray
    elevation_rad: np.ndarray
    anchor_id: np.ndarray = None  # type: ignore[assignment]
    nlos_true: np.ndarray = None  # type: ignore[assignment]
    features: dict[str, np.ndarray] = field(default_factory=dict)
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = (
        "t_s", "tag_id", "range_m", "azimuth_rad", "elevation_rad", "anchor_id", "nlos_true")
    SCHEMA: ClassVar[tuple[Column, ...]] = (
        Column("t_s"),
        Column("tag_id", "str"),
        Column("range_m", allow_nan=True),
        Column("azimuth_deg", allow_nan=True),
        Column("elevation_deg", allow_nan=True),
        Column("anchor_id", "str", required=False, default="0"),
        Column("nlos", required=False, allow_nan=True),
    )

    def __post_init__(self) -> None:
        n = len(np.asarray(self.t_s))
        set_ = object.__setattr__
        set_(self, "t_s", _as_float(self.t_s))
        set_(self, "tag_id", _as_str(self.tag_id))
        for name in ("range_m", "azimuth_rad", "elevation_rad"):
            set_(self, name, _as_float(getattr(self, name)))
        set_(self, "anchor_id", _as_str(np.full(n, "0", dtype=object)
                                        if self.anchor_id is None else self.anchor_id))
        set_(self, "nlos_true", np.full(n, np.nan) if self.nlos_true is None
             else _as_float(self.nlos_true))
        set_(self, "features", {k: _as_float(v) for k, v in self.features.items()})
        self._check_lengths()

    @property
    def failed(self) -> np.ndarray:
        """(N,) bool: failed rounds (no range)."""
        return ~np.isfinite(self.range_m)

    @property
    def range_only(self) -> np.ndarray:
        """(N,) bool: readings with a range but no angles."""
        return np.isfinite(self.range_m) & ~(
            np.isfinite(self.azimuth_rad) & np.isfinite(self.elevation_rad))

    @property
    def tag_ids(self) -> list[str]:
        """The distinct tag ids, sorted."""
        return sorted(set(self.tag_id.tolist()))

    def feature_matrix(self, names: list[str] | None = None) -> tuple[np.ndarray, list[str]]:
        """Signal-quality features as an (N, F) matrix, columns in ``names`` order.

        Raises:
            KeyError: A requested feature is not in the readings.
        """
        names = sorted(self.features) if names is None else list(names)
        missing = [k for k in names if k not in self.features]
        if missing:
            raise KeyError(f"UWB readings lack feature column(s): {', '.join(missing)}")
        if not names:
            return np.zeros((len(self), 0)), []
        return np.column_stack([self.features[k] for k in names]), names

    def sorted_by_time(self) -> UwbReadings:
        """Rows sorted by time (stable)."""
        return self.select(np.argsort(self.t_s, kind="stable"))

    @classmethod
    def from_csv(cls, path: str | Path) -> UwbReadings:
        """Read ``uwb.csv``. Rows need not be sorted."""
        tab = read_csv_columns(path, cls.SCHEMA, min_rows=1, what="UWB reading")
        c = tab.columns
        r = c["range_m"]
        bad = np.isfinite(r) & (r < 0)
        if bad.any():
            raise tab.error(int(np.argmax(bad)), f"column 'range_m': negative range {r[bad][0]}")
        # (an infinite range or angle reads as a failed round or a range-only reading)
        for name, lim in (("azimuth_deg", 360.0), ("elevation_deg", 90.0)):
            v = c[name]
            bad = np.isfinite(v) & (np.abs(v) > lim)
            if bad.any():
                raise tab.error(int(np.argmax(bad)), f"column '{name}': {v[bad][0]} is "
                                f"outside [-{lim:g}, {lim:g}] degrees")
        nl = c["nlos"]
        bad = np.isfinite(nl) & ~np.isin(nl, (0.0, 1.0))
        if bad.any():
            raise tab.error(int(np.argmax(bad)), "column 'nlos': must be 0 or 1")
        anchor_ids = np.asarray(c["anchor_id"], object).astype(str)
        anchors = np.unique(anchor_ids)
        if len(anchors) > 1:
            raise tab.error(int(np.argmax(anchor_ids != anchor_ids[0])), "column 'anchor_id': "
                            f"{len(anchors)} anchors ({', '.join(anchors[:5])}); optincam "
                            "tracks tags from one anchor: give each anchor its own recording")
        for k, v in tab.extra.items():  # features are numeric (spec): a stray text cell
            if v.dtype.kind == "f":
                continue
            cells = np.asarray(v, object).astype(str)
            num = np.array([is_number(x) for x in cells.tolist()])
            blank = np.isin(cells, ("", "nan", "NaN"))
            if num.any() and not (num | blank).all():
                i = int(np.argmax(~(num | blank)))
                raise tab.error(i, f"column '{k}': {cells[i]!r} is not a number (other "
                                "columns are numeric signal-quality features)")
        features = {k: v for k, v in tab.extra.items() if v.dtype.kind == "f"}
        extra = {k: v for k, v in tab.extra.items() if v.dtype.kind != "f"}
        return cls(t_s=c["t_s"], tag_id=c["tag_id"], range_m=r,
                   azimuth_rad=np.deg2rad(c["azimuth_deg"]),
                   elevation_rad=np.deg2rad(c["elevation_deg"]),
                   anchor_id=c["anchor_id"], nlos_true=nl, features=features, extra=extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``uwb.csv``."""
        cols: dict[str, np.ndarray] = {
            "t_s": self.t_s, "tag_id": self.tag_id, "range_m": self.range_m,
            "azimuth_deg": np.rad2deg(self.azimuth_rad),
            "elevation_deg": np.rad2deg(self.elevation_rad),
            "anchor_id": self.anchor_id,
        }
        if np.isfinite(self.nlos_true).any():
            cols["nlos"] = self.nlos_true
        cols.update(self.features)
        cols.update(self.extra)
        return write_csv_columns(path, cols, {"t_s": "%.6f", "range_m": "%.4f",
                                              "azimuth_deg": "%.3f", "elevation_deg": "%.3f",
                                              "nlos": "%.0f"}, default_format="%.4f")


# ------------------------------------------------------------------------ frames.csv


@dataclass(frozen=True)
class Frames(Table):
    """Video frame times (``frames.csv``).

    Attributes:
        frame: (N,) frame index, counting from 0, strictly increasing.
        t_s: (N,) frame time on the camera clock, strictly increasing.
    """

    frame: np.ndarray
    t_s: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = ("frame", "t_s")
    SCHEMA: ClassVar[tuple[Column, ...]] = (Column("frame", "int"), Column("t_s"))

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", np.asarray(self.frame, dtype=np.int64))
        object.__setattr__(self, "t_s", _as_float(self.t_s))
        self._check_lengths()

    def time_of(self, frame: np.ndarray) -> np.ndarray:
        """(M,) times of the given frame indices (NaN for frames not listed)."""
        frame = np.asarray(frame, dtype=np.int64)
        pos = np.searchsorted(self.frame, frame)
        pos_c = np.clip(pos, 0, max(len(self) - 1, 0))
        ok = (pos < len(self)) & (self.frame[pos_c] == frame) if len(self) else \
            np.zeros(frame.shape, bool)
        out = np.full(frame.shape, np.nan)
        out[ok] = self.t_s[pos_c[ok]]
        return out

    @property
    def fps(self) -> float:
        """Median frame rate."""
        if len(self) < 2:
            return 10.0
        return float(1.0 / np.median(np.diff(self.t_s)))

    @classmethod
    def from_csv(cls, path: str | Path) -> Frames:
        """Read ``frames.csv``, checking strictly increasing times and frames ``0, 1, ...``."""
        tab = read_csv_columns(path, cls.SCHEMA, min_rows=1, what="frame")
        f, t = tab.columns["frame"], tab.columns["t_s"]
        if (f < 0).any():
            raise tab.error(int(np.argmax(f < 0)), "column 'frame': negative frame index")
        for name, v in (("frame", f), ("t_s", t)):
            bad = np.diff(v) <= 0
            if bad.any():
                i = int(np.argmax(bad)) + 1
                raise tab.error(i, f"column '{name}': not strictly increasing "
                                   f"({v[i - 1]} then {v[i]})")
        # frame i is row i (spec: one row per video frame, counting from 0)
        off = f != np.arange(len(f))
        if off.any():
            i = int(np.argmax(off))
            raise tab.error(i, f"column 'frame': {f[i]} on row {i} (frames count from 0, "
                               "one row per video frame: frame i is row i)")
        return cls(frame=f, t_s=t, extra=tab.extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``frames.csv``."""
        return write_csv_columns(path, {"frame": self.frame, "t_s": self.t_s, **self.extra},
                                 {"t_s": "%.6f"})


# -------------------------------------------------------------------- detections.csv


@dataclass(frozen=True)
class Detections(Table):
    """Detector output, person and head boxes (``detections.csv``).

    Attributes:
        frame: (N,) frame index.
        class_name: (N,) ``"person"`` or ``"head"``.
        xyxy: (N, 4) box ``x1, y1, x2, y2`` in pixels.
        score: (N,) detector confidence.
        extra: unknown columns.
    """

    frame: np.ndarray
    class_name: np.ndarray
    xyxy: np.ndarray
    score: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = ("frame", "class_name", "xyxy", "score")
    SCHEMA: ClassVar[tuple[Column, ...]] = (
        Column("frame", "int"), Column("class", "str"), Column("x1"), Column("y1"),
        Column("x2"), Column("y2"), Column("score"),
    )

    def __post_init__(self) -> None:
        object.__setattr__(self, "frame", np.asarray(self.frame, dtype=np.int64))
        object.__setattr__(self, "class_name", _as_str(self.class_name))
        object.__setattr__(self, "xyxy", _as_float(self.xyxy, (4,)))
        object.__setattr__(self, "score", _as_float(self.score))
        self._check_lengths()
        bad = ~np.isin(self.class_name, DETECTION_CLASSES)
        if bad.any():
            raise ValueError(f"unknown detection class {self.class_name[bad][0]!r}")

    @classmethod
    def empty(cls) -> Detections:
        """No detections."""
        return cls(np.zeros(0, np.int64), np.zeros(0, object), np.zeros((0, 4)), np.zeros(0))

    @property
    def is_head(self) -> np.ndarray:
        """(N,) bool: head boxes."""
        return self.class_name == "head"

    def in_frame(self, frame: int) -> Detections:
        """The detections of one frame."""
        return self.select(self.frame == frame)

    @classmethod
    def from_csv(cls, path: str | Path) -> Detections:
        """Read ``detections.csv``."""
        tab = read_csv_columns(path, cls.SCHEMA, what="detection")
        c = tab.columns
        cls_ = c["class"]
        bad = ~np.isin(cls_, DETECTION_CLASSES)
        if bad.any():
            i = int(np.argmax(bad))
            raise tab.error(i, f"column 'class': unknown detection class {cls_[i]!r} "
                               f"(expected one of: {', '.join(DETECTION_CLASSES)})")
        xyxy = np.column_stack([c["x1"], c["y1"], c["x2"], c["y2"]]) if len(cls_) else \
            np.zeros((0, 4))
        bad = (xyxy[:, 2] < xyxy[:, 0]) | (xyxy[:, 3] < xyxy[:, 1])
        if bad.any():
            raise tab.error(int(np.argmax(bad)), "box has x2 < x1 or y2 < y1")
        if (c["frame"] < 0).any():
            raise tab.error(int(np.argmax(c["frame"] < 0)), "column 'frame': negative")
        return cls(frame=c["frame"], class_name=cls_, xyxy=xyxy, score=c["score"],
                   extra=tab.extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``detections.csv``."""
        x = self.xyxy
        return write_csv_columns(path, {
            "frame": self.frame, "class": self.class_name, "x1": x[:, 0], "y1": x[:, 1],
            "x2": x[:, 2], "y2": x[:, 3], "score": self.score, **self.extra},
            {"score": "%.4f"}, default_format="%.2f")


# ---------------------------------------------------------------------------- gt.csv


@dataclass(frozen=True)
class GroundTruth(Table):
    """Ground truth for evaluation (``gt.csv``); never read by ``run`` or ``calibrate``.

    Attributes:
        frame: (N,) frame index.
        person_id: (N,) person identifier (str).
        xyxy: (N, 4) the person's visible box in pixels.
        tag_id: (N,) the tag the person carries, ``""`` for none.
        xy_world_m: (N, 2) the person's ground position (world frame).
        visible: (N,) fraction of the body not occluded (1.0 when not given).
    """

    frame: np.ndarray
    person_id: np.ndarray
    xyxy: np.ndarray
    tag_id: np.ndarray
    xy_world_m: np.ndarray
    visible: np.ndarray = None  # type: ignore[assignment]
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = (
        "frame", "person_id", "xyxy", "tag_id", "xy_world_m", "visible")
    SCHEMA: ClassVar[tuple[Column, ...]] = (
        Column("frame", "int"), Column("person_id", "str"), Column("x1"), Column("y1"),
        Column("x2"), Column("y2"), Column("tag_id", "str", allow_nan=True),
        Column("world_x_m", allow_nan=True), Column("world_y_m", allow_nan=True),
        Column("visible", required=False, allow_nan=True, default=1.0),
    )

    def __post_init__(self) -> None:
        n = len(np.asarray(self.frame))
        object.__setattr__(self, "frame", np.asarray(self.frame, dtype=np.int64))
        object.__setattr__(self, "person_id", _as_str(self.person_id))
        object.__setattr__(self, "xyxy", _as_float(self.xyxy, (4,)))
        object.__setattr__(self, "tag_id", _as_str(self.tag_id))
        object.__setattr__(self, "xy_world_m", _as_float(self.xy_world_m, (2,)))
        object.__setattr__(self, "visible", np.ones(n) if self.visible is None
                           else _as_float(self.visible))
        self._check_lengths()

    @classmethod
    def from_csv(cls, path: str | Path) -> GroundTruth:
        """Read ``gt.csv``."""
        tab = read_csv_columns(path, cls.SCHEMA, what="ground-truth")
        c = tab.columns
        vis = np.where(np.isfinite(c["visible"]), c["visible"], 1.0)
        xyxy = np.column_stack([c["x1"], c["y1"], c["x2"], c["y2"]]) if len(vis) else \
            np.zeros((0, 4))
        xy = np.column_stack([c["world_x_m"], c["world_y_m"]]) if len(vis) else \
            np.zeros((0, 2))
        return cls(frame=c["frame"], person_id=c["person_id"], xyxy=xyxy, tag_id=c["tag_id"],
                   xy_world_m=xy, visible=vis, extra=tab.extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``gt.csv``."""
        x = self.xyxy
        return write_csv_columns(path, {
            "frame": self.frame, "person_id": self.person_id, "x1": x[:, 0], "y1": x[:, 1],
            "x2": x[:, 2], "y2": x[:, 3], "tag_id": self.tag_id,
            "world_x_m": self.xy_world_m[:, 0], "world_y_m": self.xy_world_m[:, 1],
            "visible": self.visible, **self.extra},
            {"world_x_m": "%.4f", "world_y_m": "%.4f", "visible": "%.3f"},
            default_format="%.2f")


# ---------------------------------------------------------------------- tag_tracks.csv


@dataclass(frozen=True)
class TagTracks(Table):
    """Filtered tag states, one row per UWB reading (``tag_tracks.csv``).

    A reading without a state (a failed round before its tag's first state or after its
    track ended, a duplicate reading) has empty (NaN) position and covariance cells: a row
    has a whole state or none. :meth:`with_state` keeps the rows with one.

    Attributes:
        t_s: (N,) time on the camera clock (clock offset applied).
        tag_id: (N,) tag identifier.
        xyz_world_m: (N, 3) filtered tag position.
        cov_xy_m2: (N, 2, 2) covariance of the ground-plane position (x, y).
        nlos: (N,) the NLoS detector's decision (0/1) for the reading.
        extra: further per-row columns (e.g. ``vx_mps``, ``nlos_prob``, ``used``).
    """

    t_s: np.ndarray
    tag_id: np.ndarray
    xyz_world_m: np.ndarray
    cov_xy_m2: np.ndarray
    nlos: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = ("t_s", "tag_id", "xyz_world_m", "cov_xy_m2",
                                              "nlos")
    SCHEMA: ClassVar[tuple[Column, ...]] = (
        Column("t_s"), Column("tag_id", "str"),
        *(Column(n, allow_nan=True) for n in ("x_m", "y_m", "z_m", "cov_xx", "cov_xy",
                                             "cov_yy")),
        Column("nlos", "int"),
    )
    #: The state cells of a row: all numbers, or all empty (a reading without a state);
    #: ``z_m`` may be empty beside a state (nothing downstream reads the height).
    STATE_COLUMNS: ClassVar[tuple[str, ...]] = ("x_m", "y_m", "cov_xx", "cov_xy", "cov_yy")

    def __post_init__(self) -> None:
        object.__setattr__(self, "t_s", _as_float(self.t_s))
        object.__setattr__(self, "tag_id", _as_str(self.tag_id))
        object.__setattr__(self, "xyz_world_m", _as_float(self.xyz_world_m, (3,)))
        object.__setattr__(self, "cov_xy_m2", _as_float(self.cov_xy_m2, (2, 2)))
        object.__setattr__(self, "nlos", np.asarray(self.nlos, dtype=np.int64))
        self._check_lengths()

    @classmethod
    def empty(cls) -> TagTracks:
        """No tag states."""
        return cls(np.zeros(0), np.zeros(0, object), np.zeros((0, 3)), np.zeros((0, 2, 2)),
                   np.zeros(0, np.int64))

    def of_tag(self, tag_id: str) -> TagTracks:
        """The rows of one tag, in time order."""
        sub = self.select(self.tag_id == tag_id)
        return sub.select(np.argsort(sub.t_s, kind="stable"))

    @property
    def tag_ids(self) -> list[str]:
        """The distinct tag ids, sorted."""
        return sorted(set(self.tag_id.tolist()))

    @property
    def has_state(self) -> np.ndarray:
        """(N,) bool: the row has a state (finite ground position and covariance)."""
        return np.isfinite(self.xyz_world_m[:, :2]).all(axis=1) & \
            np.isfinite(self.cov_xy_m2).all(axis=(1, 2))

    def with_state(self) -> TagTracks:
        """The rows that have a state (what tracking and matching read)."""
        ok = self.has_state
        return self if ok.all() else self.select(ok)

    @classmethod
    def from_csv(cls, path: str | Path) -> TagTracks:
        """Read ``tag_tracks.csv`` (rows without a state included: :meth:`with_state`).

        Raises:
            InputFileError: As :func:`read_csv_columns`, and a row whose state cells are
                partly empty or infinite (it has a whole state or none; ``z_m`` may be
                empty beside one, never infinite).
        """
        tab = read_csv_columns(path, cls.SCHEMA, what="tag track")
        c = tab.columns
        if len(c["t_s"]):
            state = np.column_stack([c[n] for n in cls.STATE_COLUMNS])
            fin, nan = np.isfinite(state), np.isnan(state)
            bad = ~(fin.all(axis=1) | nan.all(axis=1))
            if bad.any():
                i = int(np.argmax(bad))
                raise tab.error(i, "a row has a whole state or none: "
                                + ", ".join(n for n, f in zip(cls.STATE_COLUMNS, fin[i],
                                                              strict=True) if not f)
                                + " empty or not finite where the others are numbers")
            inf_z = np.isinf(c["z_m"])
            if inf_z.any():
                raise tab.error(int(np.argmax(inf_z)), "column 'z_m': not finite")
        cov = np.stack([np.stack([c["cov_xx"], c["cov_xy"]], -1),
                        np.stack([c["cov_xy"], c["cov_yy"]], -1)], -2)
        xyz = np.column_stack([c["x_m"], c["y_m"], c["z_m"]]) if len(c["t_s"]) else \
            np.zeros((0, 3))
        return cls(t_s=c["t_s"], tag_id=c["tag_id"], xyz_world_m=xyz,
                   cov_xy_m2=cov.reshape(-1, 2, 2), nlos=c["nlos"], extra=tab.extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``tag_tracks.csv``."""
        p, c = self.xyz_world_m, self.cov_xy_m2
        return write_csv_columns(path, {
            "t_s": self.t_s, "tag_id": self.tag_id, "x_m": p[:, 0], "y_m": p[:, 1],
            "z_m": p[:, 2], "cov_xx": c[:, 0, 0], "cov_xy": c[:, 0, 1], "cov_yy": c[:, 1, 1],
            "nlos": self.nlos, **self.extra},
            {"t_s": "%.6f", "x_m": "%.4f", "y_m": "%.4f", "z_m": "%.4f"},
            default_format="%.6g")


# ----------------------------------------------------------------------- tracklets.csv

GROUND_METHODS = ("head", "foot", "none")


@dataclass(frozen=True)
class Tracklets(Table):
    """Tracked people, one row per track per frame (``tracklets.csv``).

    Attributes:
        frame: (N,) frame index.
        t_s: (N,) frame time.
        track_id: (N,) track identifier (int), unique within a recording.
        xyxy: (N, 4) person box in pixels.
        score: (N,) detection score of the box.
        xy_world_m: (N, 2) ground-position estimate in world metres; NaN when none.
        head_xyxy: (N, 4) the paired head box in pixels; NaN when none.
        ground_method: (N,) how ``xy_world_m`` was made: ``head``, ``foot`` or ``none``.
        ground_cov_m2: (N, 2, 2) covariance of ``xy_world_m``; NaN when none.
        extra: further columns.
    """

    frame: np.ndarray
    t_s: np.ndarray
    track_id: np.ndarray
    xyxy: np.ndarray
    score: np.ndarray
    xy_world_m: np.ndarray
    head_xyxy: np.ndarray = None  # type: ignore[assignment]
    ground_method: np.ndarray = None  # type: ignore[assignment]
    ground_cov_m2: np.ndarray = None  # type: ignore[assignment]
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = (
        "frame", "t_s", "track_id", "xyxy", "score", "xy_world_m", "head_xyxy",
        "ground_method", "ground_cov_m2")
    SCHEMA: ClassVar[tuple[Column, ...]] = (
        Column("frame", "int"), Column("t_s"), Column("track_id", "int"), Column("x1"),
        Column("y1"), Column("x2"), Column("y2"), Column("score"),
        Column("x_m", allow_nan=True), Column("y_m", allow_nan=True),
        Column("head_x1", required=False, allow_nan=True),
        Column("head_y1", required=False, allow_nan=True),
        Column("head_x2", required=False, allow_nan=True),
        Column("head_y2", required=False, allow_nan=True),
        Column("ground_method", "str", required=False, allow_nan=True),
        Column("ground_cov_xx", required=False, allow_nan=True),
        Column("ground_cov_xy", required=False, allow_nan=True),
        Column("ground_cov_yy", required=False, allow_nan=True),
    )

    def __post_init__(self) -> None:
        n = len(np.asarray(self.frame))
        s = object.__setattr__
        s(self, "frame", np.asarray(self.frame, dtype=np.int64))
        s(self, "t_s", _as_float(self.t_s))
        s(self, "track_id", np.asarray(self.track_id, dtype=np.int64))
        s(self, "xyxy", _as_float(self.xyxy, (4,)))
        s(self, "score", _as_float(self.score))
        s(self, "xy_world_m", _as_float(self.xy_world_m, (2,)))
        s(self, "head_xyxy", np.full((n, 4), np.nan) if self.head_xyxy is None
          else _as_float(self.head_xyxy, (4,)))
        if self.ground_method is None:
            gm = np.where(np.isfinite(self.xy_world_m).all(1), "foot", "none").astype(object)
        else:
            gm = _as_str(self.ground_method)
            gm[gm == ""] = "none"
        s(self, "ground_method", gm)
        s(self, "ground_cov_m2", np.full((n, 2, 2), np.nan) if self.ground_cov_m2 is None
          else _as_float(self.ground_cov_m2, (2, 2)))
        self._check_lengths()

    @classmethod
    def empty(cls) -> Tracklets:
        """No tracked people."""
        return cls(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64),
                   np.zeros((0, 4)), np.zeros(0), np.zeros((0, 2)))

    @property
    def track_ids(self) -> np.ndarray:
        """The distinct track ids, sorted."""
        return np.unique(self.track_id)

    @classmethod
    def from_csv(cls, path: str | Path) -> Tracklets:
        """Read ``tracklets.csv``."""
        tab = read_csv_columns(path, cls.SCHEMA, what="tracklet")
        c = tab.columns
        n = len(c["frame"])

        def stack(*names: str) -> np.ndarray:
            return np.column_stack([c[k] for k in names]) if n else np.zeros((0, len(names)))

        cov = np.stack([np.stack([c["ground_cov_xx"], c["ground_cov_xy"]], -1),
                        np.stack([c["ground_cov_xy"], c["ground_cov_yy"]], -1)], -2)
        gm = c["ground_method"]
        gm = np.where(gm == "", np.where(np.isfinite(c["x_m"]), "foot", "none"), gm)
        bad = ~np.isin(gm, GROUND_METHODS)
        if bad.any():
            raise tab.error(int(np.argmax(bad)), f"column 'ground_method': unknown value "
                                                 f"{gm[bad][0]!r}")
        return cls(frame=c["frame"], t_s=c["t_s"], track_id=c["track_id"],
                   xyxy=stack("x1", "y1", "x2", "y2"), score=c["score"],
                   xy_world_m=stack("x_m", "y_m"),
                   head_xyxy=stack("head_x1", "head_y1", "head_x2", "head_y2"),
                   ground_method=gm.astype(object), ground_cov_m2=cov.reshape(-1, 2, 2),
                   extra=tab.extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``tracklets.csv`` (spec columns first, then optincam's extensions)."""
        x, h, g = self.xyxy, self.head_xyxy, self.ground_cov_m2
        return write_csv_columns(path, {
            "frame": self.frame, "t_s": self.t_s, "track_id": self.track_id,
            "x1": x[:, 0], "y1": x[:, 1], "x2": x[:, 2], "y2": x[:, 3], "score": self.score,
            "x_m": self.xy_world_m[:, 0], "y_m": self.xy_world_m[:, 1],
            "head_x1": h[:, 0], "head_y1": h[:, 1], "head_x2": h[:, 2], "head_y2": h[:, 3],
            "ground_method": self.ground_method, "ground_cov_xx": g[:, 0, 0],
            "ground_cov_xy": g[:, 0, 1], "ground_cov_yy": g[:, 1, 1], **self.extra},
            {"t_s": "%.6f", "score": "%.4f", "x_m": "%.4f", "y_m": "%.4f"},
            default_format="%.6g")


# ---------------------------------------------------------------------- identities.csv


@dataclass(frozen=True)
class Identities(Table):
    """Who is shown: every tracked person in every frame (``identities.csv``).

    Attributes:
        frame: (N,) frame index.
        t_s: (N,) frame time.
        track_id: (N,) track identifier.
        xyxy: (N, 4) person box in pixels.
        tag_id: (N,) matched tag, ``""`` when the person is masked.
        confidence: (N,) confidence of the identification in [0, 1] (0 when masked).
    """

    frame: np.ndarray
    t_s: np.ndarray
    track_id: np.ndarray
    xyxy: np.ndarray
    tag_id: np.ndarray
    confidence: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    _row_fields: ClassVar[tuple[str, ...]] = ("frame", "t_s", "track_id", "xyxy", "tag_id",
                                              "confidence")
    SCHEMA: ClassVar[tuple[Column, ...]] = (
        Column("frame", "int"), Column("t_s"), Column("track_id", "int"), Column("x1"),
        Column("y1"), Column("x2"), Column("y2"), Column("tag_id", "str", allow_nan=True),
        Column("confidence", allow_nan=True),
    )

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "frame", np.asarray(self.frame, dtype=np.int64))
        s(self, "t_s", _as_float(self.t_s))
        s(self, "track_id", np.asarray(self.track_id, dtype=np.int64))
        s(self, "xyxy", _as_float(self.xyxy, (4,)))
        s(self, "tag_id", _as_str(self.tag_id))
        s(self, "confidence", _as_float(self.confidence))
        self._check_lengths()

    @property
    def revealed(self) -> np.ndarray:
        """(N,) bool: rows shown in the opt-in video."""
        return self.tag_id != ""

    @classmethod
    def from_csv(cls, path: str | Path) -> Identities:
        """Read ``identities.csv``."""
        tab = read_csv_columns(path, cls.SCHEMA, what="identity")
        c = tab.columns
        n = len(c["frame"])
        xyxy = np.column_stack([c["x1"], c["y1"], c["x2"], c["y2"]]) if n else np.zeros((0, 4))
        conf = np.where(np.isfinite(c["confidence"]), c["confidence"], 0.0)
        return cls(frame=c["frame"], t_s=c["t_s"], track_id=c["track_id"], xyxy=xyxy,
                   tag_id=c["tag_id"], confidence=conf, extra=tab.extra)

    def to_csv(self, path: str | Path) -> Path:
        """Write ``identities.csv``."""
        x = self.xyxy
        return write_csv_columns(path, {
            "frame": self.frame, "t_s": self.t_s, "track_id": self.track_id,
            "x1": x[:, 0], "y1": x[:, 1], "x2": x[:, 2], "y2": x[:, 3],
            "tag_id": self.tag_id, "confidence": self.confidence, **self.extra},
            {"t_s": "%.6f", "confidence": "%.4f"}, default_format="%.2f")


__all__ = [
    "DETECTION_CLASSES",
    "GROUND_METHODS",
    "Detections",
    "Frames",
    "GroundTruth",
    "Identities",
    "InputFileError",
    "TagTracks",
    "Table",
    "Tracklets",
    "UwbReadings",
]
