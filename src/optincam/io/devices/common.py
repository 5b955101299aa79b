"""What every device reader returns, and how it becomes a spec-conformant ``uwb.csv``.

A reader turns a device's own output into a list of :class:`Measurement` (one per tag
per ranging round, failed rounds included), with its units already normalised: metres,
degrees (the file's unit; ``UwbReadings`` holds radians), seconds. :func:`to_readings`
then checks the values against what ``uwb.csv`` allows and builds the table.

Columns written (``../shared/spec/interfaces.md``, uwb.csv):

* ``t_s``: the sensor time where the device gives one (``time="sensor"``), else the host
  receive time (``time="host"``); ``time="auto"`` takes the sensor time when every row has
  one, else the host time when every row has one. The other clock is *not* written: the
  spec reads every numeric extra column as a signal-quality feature, and a clock is not
  one (a classifier trained on it would learn the time of day).
* ``tag_id``: the tag's address as the device prints it (``0x0001``).
* ``range_m``, ``azimuth_deg``, ``elevation_deg``: empty for a failed round (status not
  ok: the row is kept, as the spec asks) and empty angles for a range-only reading.
* ``anchor_id``: the one anchor (default ``"0"``).
* ``status``: text (``ok``, ``rx_timeout``, ...), a non-numeric column: kept by the reader
  in ``UwbReadings.extra``, never a feature.
* signal-quality features, numeric, each named with its unit: ``rssi_dbm``,
  ``aoa_azimuth_fom``, ``aoa_elevation_fom`` (0..100), ``nlos_flag`` (the *device's* own
  0/1 NLoS estimate; not the spec's ``nlos`` column, which is ground truth for
  evaluation only). A feature no row has is left out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from optincam.io.errors import InputFileError
from optincam.io.tables import UwbReadings

NAN = math.nan

#: The values of ``time``.
TIME_SOURCES = ("auto", "sensor", "host")

#: The values of ``aoa`` (which angles the session reports: FiRa AOA_RESULT_REQ).
AOA_MODES = ("both", "azimuth", "elevation", "none")


@dataclass
class Measurement:
    """One tag's result in one ranging round, in file units.

    Attributes:
        tag_id: The tag's address (``0x0001``).
        status: ``ok`` or why the round failed (lower case).
        range_m: Range in metres; NaN for a failed round.
        azimuth_deg: Azimuth in degrees; NaN where not reported.
        elevation_deg: Elevation in degrees; NaN where not reported.
        sensor_t_s: Time on the device's clock, seconds; NaN where the device gives none.
        host_t_s: Time the host received it, seconds; NaN where not logged.
        features: Signal-quality values by column name (NaN: not reported).
        info: Other decoded values, not written to ``uwb.csv`` (e.g. the destination AoA,
            the slot index, the session): for the Python API and for tests.
        line: 1-based line of the input where it was read (text inputs), else None.
        offset: Byte offset of its packet (binary inputs), else None.
    """

    tag_id: str
    status: str
    range_m: float = NAN
    azimuth_deg: float = NAN
    elevation_deg: float = NAN
    sensor_t_s: float = NAN
    host_t_s: float = NAN
    features: dict[str, float] = field(default_factory=dict)
    info: dict[str, float] = field(default_factory=dict)
    line: int | None = None
    offset: int | None = None

    @property
    def where(self) -> str:
        """Where it was read, for messages: ``byte offset 40: `` or ``''`` (line-based)."""
        return f"byte offset {self.offset}: " if self.offset is not None else ""


@dataclass(frozen=True)
class ReadOptions:
    """Options of the readers (each reader uses those that apply to its format).

    Attributes:
        aoa: Which angles the session reports (``both``, ``azimuth``, ``elevation``,
            ``none``); an angle the session does not report is written empty, not 0.
        block_ms: Ranging block duration in ms, for formats whose sensor time is the block
            index times it, where the input does not state it.
        mapping: The mapping file (format ``mapping``).
    """

    aoa: str = "both"
    block_ms: float | None = None
    mapping: Path | None = None


def fail(path: Path, problem: str, line: int | None = None,
         offset: int | None = None) -> InputFileError:
    """An :class:`InputFileError` naming the line (text) or the byte offset (binary)."""
    if offset is not None:
        problem = f"byte offset {offset}: {problem}"
    return InputFileError(path, problem, line)


def decode_text(path: Path, data: bytes) -> str:
    """``data`` as UTF-8 text; a byte that is not UTF-8 is an error naming its line."""
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise fail(path, f"not a text log: byte offset {e.start} is not UTF-8",
                   data.count(b"\n", 0, e.start) + 1) from None


def text_lines(text: str) -> list[str]:
    """The lines of ``text``, split at ``\\n`` only (as line numbers count them), ``\\r`` cut."""
    return [s.rstrip("\r") for s in text.split("\n")]


def parse_host_time(text: str) -> float | None:
    """Seconds from a logged host timestamp: seconds, ISO 8601 date-time, or time of day.

    A date-time without a zone is read as UTC; a time of day (``12:00:01.250``) gives the
    seconds since midnight. Returns None where ``text`` is none of these.
    """
    from datetime import datetime, time, timezone

    t = text.strip().strip("[]")
    if not t.isascii() or "_" in t:  # float() and fromisoformat() read 1_2.5 as 12.5
        return None
    try:
        v = float(t)
    except ValueError:
        pass
    else:
        return v if math.isfinite(v) else None
    try:
        d = datetime.fromisoformat(t.replace("Z", "+00:00"))
    except ValueError:
        try:
            c = time.fromisoformat(t)
        except ValueError:
            return None
        return c.hour * 3600.0 + c.minute * 60.0 + c.second + c.microsecond / 1e6
    if d.tzinfo is None:
        d = d.replace(tzinfo=timezone.utc)
    return d.timestamp()


def _check(path: Path, m: Measurement) -> None:
    w = m.where
    ok = m.status == "ok"
    if ok and not (math.isfinite(m.range_m) and m.range_m >= 0):
        raise fail(path, f"{w}tag {m.tag_id}: range {m.range_m} m is not a distance "
                   "(uwb.csv needs a finite range >= 0)", m.line)
    for name, v, lim in (("azimuth", m.azimuth_deg, 180.0),
                         ("elevation", m.elevation_deg, 90.0)):
        if math.isfinite(v) and abs(v) > lim:
            raise fail(path, f"{w}tag {m.tag_id}: {name} {v:g} degrees is outside "
                       f"[-{lim:g}, {lim:g}]", m.line)
    if not m.tag_id:
        raise fail(path, f"{w}empty tag id", m.line)


def to_readings(path: str | Path, measurements: Sequence[Measurement], time: str = "auto",
                anchor_id: str = "0") -> UwbReadings:
    """The readings of ``measurements`` as a ``UwbReadings`` table (see the module doc).

    Raises:
        InputFileError: No measurement, a value ``uwb.csv`` cannot hold, or the clock asked
            for missing on some row (named by its line or byte offset).
    """
    path = Path(path)
    if time not in TIME_SOURCES:
        raise ValueError(f"time must be one of {', '.join(TIME_SOURCES)}, got {time!r}")
    if not measurements:
        raise InputFileError(path, "no ranging measurements found (uwb.csv needs at least "
                             "one row)")
    for m in measurements:
        _check(path, m)
    sensor = np.array([m.sensor_t_s for m in measurements], float)
    host = np.array([m.host_t_s for m in measurements], float)
    if time == "auto":
        time = "sensor" if np.isfinite(sensor).all() else "host" \
            if np.isfinite(host).all() else "missing"
    if time == "missing":
        m = measurements[int(np.argmax(~np.isfinite(sensor)))]
        raise fail(path, f"{m.where}tag {m.tag_id}: no time: the input gives neither a "
                   "sensor time nor a host timestamp for this reading", m.line)
    t = sensor if time == "sensor" else host
    bad = ~np.isfinite(t)
    if bad.any():
        m = measurements[int(np.argmax(bad))]
        raise fail(path, f"{m.where}tag {m.tag_id}: no {time} time for this reading "
                   f"(try --time {'host' if time == 'sensor' else 'sensor'})", m.line)
    names: list[str] = []
    for m in measurements:
        names += [k for k in m.features if k not in names]
    features = {k: np.array([m.features.get(k, NAN) for m in measurements], float)
                for k in names}
    features = {k: v for k, v in features.items() if np.isfinite(v).any()}
    failed = np.array([m.status != "ok" for m in measurements])

    def col(name: str) -> np.ndarray:
        v = np.array([getattr(m, name) for m in measurements], float)
        return np.where(failed, NAN, v)

    return UwbReadings(
        t_s=t, tag_id=[m.tag_id for m in measurements], range_m=col("range_m"),
        azimuth_rad=np.deg2rad(col("azimuth_deg")),
        elevation_rad=np.deg2rad(col("elevation_deg")),
        anchor_id=np.full(len(measurements), anchor_id, dtype=object), features=features,
        extra={"status": np.array([m.status for m in measurements], dtype=object)})


def apply_aoa_mode(m: Measurement, aoa: str) -> None:
    """Blank the angles the session does not report (``aoa``: one of :data:`AOA_MODES`)."""
    if aoa not in AOA_MODES:
        raise ValueError(f"aoa must be one of {', '.join(AOA_MODES)}, got {aoa!r}")
    if aoa in ("elevation", "none"):
        m.azimuth_deg = NAN
        m.features.pop("aoa_azimuth_fom", None)
    if aoa in ("azimuth", "none"):
        m.elevation_deg = NAN
        m.features.pop("aoa_elevation_fom", None)
