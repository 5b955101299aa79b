"""The UWB input of ``optincam live``: a serial UWB device, or a recorded log, as readings.

:class:`UwbSource` reads in a thread; :meth:`UwbSource.poll` hands out the readings that
arrived since the last call as a :class:`~optincam.io.tables.UwbReadings` table. The
source is named by a spec (:func:`parse_uwb_spec`):

* ``serial:PORT?format=F[&baud=B][&mapping=M.json]``: a serial port, read with pyserial
  (a pseudo-terminal ``/dev/pts/N`` too). ``F`` is a line-based text format:
  ``qorvo-cli``, ``nxp-demo``, ``fira-uci`` (hex lines; a binary UCI stream has no lines
  and is not read live), ``mapping`` (``&mapping=`` required; CSV unless the mapping's
  ``"input"`` is ``jsonl``) or ``uwb-csv`` (lines of the spec's uwb.csv, header first).
* ``FILE`` (a spec ``uwb.csv``) or ``FILE?format=F[&mapping=M.json]`` (a device log, read
  as ``optincam uwb convert`` reads it, with ``time="auto"``): a recorded log, replayed.
  The first ``?`` of a spec starts its options.

Time. A live reading's ``t_s`` is its arrival time on the session's clock: the value of
``clock()`` when the last line of its record arrived. The device's sensor time and any
host time written in the line are on other clocks and are not used (a ``uwb-csv`` line's
own ``t_s`` is replaced). A replayed file keeps its own ``t_s``, and a reading is released
only once ``clock() >= t_s``: the session drives the clock (real time for a paced replay,
the video's frame time for an unpaced one).

Records. Live lines are grouped into records, and each record is parsed by the format's
own reader (``parse_text`` of :mod:`optincam.io.devices`' modules,
:meth:`UwbReadings.from_csv`), so a live line is read exactly as the same line in a file:

* ``qorvo-cli``: a SESSION_INFO_NTF block, from its ``SESSION_INFO_NTF:`` line to the line
  that ends in ``}``; every other line is a record of its own (which the reader skips);
* ``fira-uci``, ``nxp-demo``: one packet line, or the lines of a segmented packet (PBF set)
  up to its last segment. Once an NXP ``TMLUWB`` RX line has been seen, ``HALUCI`` RX
  lines are dropped, the reader's rule for a log that has both (live, a packet logged by
  ``HALUCI`` before the first ``TMLUWB`` line can come twice);
* ``uwb-csv``, ``mapping`` CSV: one data line, read under the last header line seen (a line
  naming every required column); ``mapping`` JSON lines: one line.

A record cut short is complete when the next one starts, when no line came for
:data:`RECORD_IDLE_S`, or at :meth:`UwbSource.stop`; the reader then refuses it.

Malformed lines. A record the reader refuses (its ``InputFileError``) is skipped, its
lines counted in ``stats["skipped_lines"]`` and the message, naming the line (counted
from 1 since the source started) and the problem, kept in ``warnings`` (the first
:data:`MAX_WARNINGS`): a live session does not stop for a garbled line. A malformed
*file* is an error at :meth:`UwbSource.start`. Failed rounds (status not ok) are rows
with an empty range, as the readers keep them.

Raw log. With ``raw_log``, every line received from a serial port is appended to it as
``<arrival t_s, 6 decimals> <line>`` (the line's bytes as received, without its ``\\n``)
and flushed per line, so a session can be re-read later (:func:`read_raw_log`).
"""

from __future__ import annotations

import csv
import dataclasses
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import IO

import numpy as np

from optincam.io.devices import (
    AOA_MODES,
    FORMATS,
    ReadOptions,
    fira_uci,
    mapping,
    nxp_demo,
    qorvo_cli,
    read_readings,
    to_readings,
)
from optincam.io.errors import InputFileError
from optincam.io.tables import UwbReadings

__all__ = ["DEFAULT_BAUD", "LIVE_FORMATS", "MAX_WARNINGS", "RECORD_IDLE_S", "UwbSource",
           "UwbSpec", "concat_readings", "parse_uwb_spec", "read_raw_log"]

#: The formats a source can have: the device formats of :data:`optincam.io.devices.FORMATS`
#: and the spec's own uwb.csv.
LIVE_FORMATS = (*FORMATS, "uwb-csv")

#: Baud rate where the spec gives none: the common rate of UWB boards' UART consoles
#: (USB CDC ports, e.g. the DWM3001CDK's, ignore it).
DEFAULT_BAUD = 115200

#: Serial read timeout, seconds: the longest a read blocks, so the thread sees stop()
#: within it, without spinning (the brief of issue 26).
SERIAL_TIMEOUT_S = 0.1

#: A record with no new line for this long is complete, seconds. A device prints a
#: record's lines back to back (a 300-byte Qorvo block takes 26 ms at 115200 baud), and
#: a record that is complete is normally closed at once (its ``}``, its last segment), so
#: this only ends records cut short; 0.2 s is the brief's value.
RECORD_IDLE_S = 0.2

#: Longest sleep of the replay thread, seconds (the brief's 50 ms): the clock may be
#: the video's frame time, which jumps, so the thread looks again at least this often.
REPLAY_SLEEP_S = 0.05

#: Shortest sleep of the replay thread, seconds: a reading due in microseconds is waited
#: for without spinning on the clock.
REPLAY_MIN_SLEEP_S = 0.001

#: Warnings kept (the first ones); every skipped line is counted in ``stats``.
MAX_WARNINGS = 20

#: A line longer than this without a ``\\n`` is dropped as malformed, bytes: no text
#: format prints lines this long (a Qorvo block's longest line is ~250 bytes), so it is
#: binary data on the port, and an unbounded buffer would grow with it (it is not
#: written to the raw log).
MAX_LINE_BYTES = 65536

#: uwb.csv's required columns (spec, uwb.csv): a line naming them all is the header.
_UWB_CSV_COLUMNS = tuple(c.name for c in UwbReadings.SCHEMA if c.required)

_OPTIONS = ("format", "baud", "mapping")

_TEXT_READERS = {"qorvo-cli": qorvo_cli.parse_text, "nxp-demo": nxp_demo.parse_text,
                 "fira-uci": fira_uci.parse_hex_text}


# ------------------------------------------------------------------------------ spec


@dataclass(frozen=True)
class UwbSpec:
    """A parsed UWB source spec (see :func:`parse_uwb_spec`).

    Attributes:
        serial: True for ``serial:PORT``, False for a file.
        target: The port (``/dev/ttyACM0``) or the file's path.
        format: One of :data:`LIVE_FORMATS` (``uwb-csv`` for a file given without one).
        baud: Baud rate (serial only).
        mapping: The mapping file (format ``mapping``), else None.
    """

    serial: bool
    target: str
    format: str
    baud: int = DEFAULT_BAUD
    mapping: Path | None = None


def _spec_options(spec: str, query: str) -> dict[str, str]:
    opts: dict[str, str] = {}
    for part in query.split("&"):
        key, eq, value = part.partition("=")
        if not (eq and key and value):
            raise ValueError(f"UWB source {spec!r}: option {part!r} is not key=value")
        if key not in _OPTIONS:
            raise ValueError(f"UWB source {spec!r}: unknown option {key!r} (known: "
                             f"{', '.join(_OPTIONS)})")
        if key in opts:
            raise ValueError(f"UWB source {spec!r}: option {key!r} given twice")
        opts[key] = value
    return opts


def parse_uwb_spec(spec: str) -> UwbSpec:
    """The source named by ``spec``: ``serial:PORT?format=F&baud=B`` or ``FILE[?format=F]``.

    Options (after the first ``?``, joined by ``&``): ``format`` (one of
    :data:`LIVE_FORMATS`; required for a port), ``baud`` (a port's, default
    :data:`DEFAULT_BAUD`), ``mapping`` (the mapping file; required for, and only for,
    format ``mapping``).

    Raises:
        ValueError: An empty spec, a port or file missing, an unknown or repeated option,
            an unknown format, a bad baud rate, a mapping missing or not wanted.
    """
    if not spec.strip():
        raise ValueError("empty UWB source: give serial:PORT?format=F or a file")
    head, q, query = spec.partition("?")
    opts = _spec_options(spec, query) if q else {}
    serial = head.startswith("serial:")
    target = head[len("serial:"):] if serial else head
    if not target.strip():
        raise ValueError(f"UWB source {spec!r}: " + (
            "serial: without a port (serial:/dev/ttyACM0?format=qorvo-cli)" if serial
            else "no file before '?'"))
    fmt = opts.get("format", None if serial else "uwb-csv")
    if fmt is None:
        raise ValueError(f"UWB source {spec!r}: a serial port needs ?format=F (one of "
                         f"{', '.join(LIVE_FORMATS)})")
    if fmt not in LIVE_FORMATS:
        raise ValueError(f"UWB source {spec!r}: unknown UWB format {fmt!r} (known: "
                         f"{', '.join(LIVE_FORMATS)})")
    if (fmt == "mapping") != ("mapping" in opts):
        raise ValueError(f"UWB source {spec!r}: " + (
            "format mapping needs &mapping=M.json" if fmt == "mapping"
            else f"&mapping= is for format mapping, not {fmt}"))
    baud = DEFAULT_BAUD
    if "baud" in opts:
        if not serial:
            raise ValueError(f"UWB source {spec!r}: baud= is for a serial port, not a file")
        if not (opts["baud"].isascii() and opts["baud"].isdigit() and int(opts["baud"]) > 0):
            raise ValueError(f"UWB source {spec!r}: baud={opts['baud']!r} is not a "
                             "positive integer")
        baud = int(opts["baud"])
    mp = Path(opts["mapping"]) if "mapping" in opts else None
    return UwbSpec(serial=serial, target=target, format=fmt, baud=baud, mapping=mp)


# --------------------------------------------------------------------- tables, raw log


def _as_text(v: np.ndarray) -> np.ndarray:
    return np.array(["" if not np.isfinite(x) else f"{x:.10g}" for x in v.tolist()],
                    dtype=object)


def concat_readings(tables: Sequence[UwbReadings], features: Sequence[str] = (),
                    extra: Sequence[str] = ()) -> UwbReadings:
    """The rows of ``tables`` in order, their columns padded to the same set.

    :meth:`UwbReadings.concat` keeps only the columns every table has; here a feature a
    table lacks is NaN in its rows, an extra (text) column it lacks is ``""``, and a
    column that is text in some table is text in all (its numbers written as ``%.10g``).

    Args:
        tables: One or more tables.
        features: Feature columns to have even where no table has them (NaN).
        extra: Extra (text) columns to have even where no table has them (``""``).
    """
    text = list(dict.fromkeys([*extra, *(k for t in tables for k in t.extra)]))
    num = [k for k in dict.fromkeys([*features, *(k for t in tables for k in t.features)])
           if k not in text]
    padded = []
    for t in tables:
        n = len(t)
        ex = {k: t.extra[k] if k in t.extra else _as_text(t.features[k])
              if k in t.features else np.full(n, "", dtype=object) for k in text}
        fe = {k: t.features.get(k, np.full(n, np.nan)) for k in num}
        padded.append(dataclasses.replace(t, features=fe, extra=ex))
    return UwbReadings.concat(padded)


def read_raw_log(path: str | Path) -> list[tuple[float, str]]:
    """(arrival ``t_s``, line) of each line of a raw log written by :class:`UwbSource`.

    The lines are as received (bytes that are not UTF-8 come back as surrogate escapes);
    joined with ``\\n`` they are the device's output, for :func:`read_device`.

    Raises:
        InputFileError: A line without a ``<t_s> `` prefix.
    """
    path = Path(path)
    text = path.read_bytes().decode("utf-8", "surrogateescape")
    lines = text.split("\n")
    if lines[-1] == "":
        lines.pop()
    out = []
    for i, line in enumerate(lines, start=1):
        t, sep, rest = line.partition(" ")
        try:
            out.append((float(t), rest))
        except ValueError:
            sep = ""
        if not sep:
            raise InputFileError(path, f"not a raw UWB log line ('<t_s> <line>'): "
                                 f"{line!r:.40}", i)
    return out


# --------------------------------------------------------------------------- records


@dataclass
class _Record:
    """The lines of one record, their line numbers since the source started (1-based),
    the arrival time of the last one, and the CSV header (number, line) they are read
    under."""

    lines: list[str]
    numbers: list[int]
    t_s: float
    header: tuple[int, str] | None = None


class _Framer:
    """Groups lines into records; this base makes each line one record."""

    def __init__(self) -> None:
        self._open: _Record | None = None

    @property
    def pending(self) -> bool:
        """Whether a record is open (waiting for more lines)."""
        return self._open is not None

    def feed(self, number: int, line: str, t_s: float) -> list[_Record]:
        """The records that ``line`` (line ``number``, arrived at ``t_s``) completes."""
        return [_Record([line], [number], t_s)]

    def flush(self) -> list[_Record]:
        """The open record, if any, as complete."""
        rec, self._open = self._open, None
        return [rec] if rec is not None else []

    def _append(self, number: int, line: str, t_s: float) -> None:
        if self._open is None:
            self._open = _Record([], [], t_s)
        self._open.lines.append(line)
        self._open.numbers.append(number)
        self._open.t_s = t_s


class _QorvoFramer(_Framer):
    """A SESSION_INFO_NTF block runs to the line that ends in ``}``."""

    def feed(self, number: int, line: str, t_s: float) -> list[_Record]:
        out = self.flush() if qorvo_cli.START in line else []
        if self._open is None and qorvo_cli.START not in line:
            return [*out, _Record([line], [number], t_s)]
        self._append(number, line, t_s)
        if line.rstrip().endswith("}"):
            out += self.flush()
        return out


def _more_segments(hexpart: str) -> bool | None:
    """A hex packet line's PBF flag (more segments follow); None: not a packet."""
    try:
        return bool(fira_uci.hex_line_packet(Path("-"), hexpart, 0)[1])
    except InputFileError:
        return None


class _HexFramer(_Framer):
    """A packet line, or the lines of a segmented packet up to its last segment."""

    def __init__(self, nxp: bool) -> None:
        super().__init__()
        self._nxp = nxp
        self._tml = False  # a TMLUWB RX line seen: HALUCI ones are copies
        self._more = False

    def feed(self, number: int, line: str, t_s: float) -> list[_Record]:
        if self._nxp:
            rx = nxp_demo.rx_line(line)
            if rx is not None and rx[0] == "HALUCI" and self._tml:
                return []
            self._tml |= rx is not None and rx[0] == "TMLUWB"
            hexpart = rx[1] if rx is not None else None
        else:
            hexpart = line.split("#", 1)[0].strip() or None
        more = _more_segments(hexpart) if hexpart is not None else None
        if more is not None:
            self._more = more
        self._append(number, line, t_s)
        return [] if self._more else self.flush()

    def flush(self) -> list[_Record]:
        """The open record, if any, as complete."""
        self._more = False
        return super().flush()


def _cells(line: str) -> set[str]:
    try:
        return {c.strip() for c in next(csv.reader([line]), [])}
    except csv.Error:
        return set()


class _CsvFramer(_Framer):
    """One data line a record, read under the last header line (naming ``required``)."""

    def __init__(self, required: Sequence[str]) -> None:
        super().__init__()
        self.required = tuple(required)
        self._header: tuple[int, str] | None = None

    def feed(self, number: int, line: str, t_s: float) -> list[_Record]:
        if not line.strip():
            return []
        if set(self.required) <= _cells(line):
            self._header = (number, line)
            return []
        return [_Record([line], [number], t_s, self._header)]


def _record_error(label: Path, e: InputFileError, rec: _Record,
                  numbers: list[int]) -> InputFileError:
    """``e`` (on the record's text, whose lines are ``numbers``) on the source's lines."""
    n = numbers[min(e.line, len(numbers)) - 1] if e.line else rec.numbers[0]
    a, b = rec.numbers[0], rec.numbers[-1]
    what = f"line {a} skipped" if a == b else f"lines {a}-{b} skipped"
    return InputFileError(label, f"{e.problem} ({what})", n)


# ---------------------------------------------------------------------------- source


class UwbSource:
    """A UWB device or log as a stream of readings, read in a thread.

    ``stats`` counts ``lines`` (lines received from a port; for a file, the readings it
    holds), ``measurements`` (readings delivered, failed rounds included; for a file,
    released), ``failed_rounds`` (of them, status not ok) and ``skipped_lines`` (lines of
    the records skipped as malformed). ``warnings`` holds the messages of the first
    :data:`MAX_WARNINGS` skipped records, each naming its line. Both are written by the
    thread; read them as a snapshot.

    Args:
        spec: The source (:func:`parse_uwb_spec`).
        clock: The session's clock, seconds: stamps live readings on arrival and paces
            a file's (called from the reader thread).
        options: Reader options (``aoa``; ``block_ms`` for a file's sensor time). The
            spec's ``mapping=`` replaces ``options.mapping``.
        raw_log: File to append every line received from a port to (serial only).
        anchor_id: The anchor of a device format's readings (a uwb.csv has its own).
        clock_offset_s: A replayed file's ``t_camera = t_uwb + clock_offset_s`` (the
            calibration's): a reading is released once its camera time has come, so that a
            decision sees no reading from after ``t + delay`` (devices: unused, their
            readings are stamped with the session clock).

    Raises:
        ValueError: A bad spec or ``options.aoa``.
    """

    def __init__(self, spec: str, clock: Callable[[], float], *,
                 options: ReadOptions | None = None, raw_log: Path | None = None,
                 anchor_id: str = "0", clock_offset_s: float = 0.0) -> None:
        self.spec = parse_uwb_spec(spec)
        self.clock_offset_s = float(clock_offset_s)
        options = options or ReadOptions()
        if options.aoa not in AOA_MODES:
            raise ValueError(f"aoa must be one of {', '.join(AOA_MODES)}, got {options.aoa!r}")
        if self.spec.mapping is not None:
            options = dataclasses.replace(options, mapping=self.spec.mapping)
        self._options = options
        self._clock = clock
        self._raw_log_path = None if raw_log is None else Path(raw_log)
        self._anchor_id = anchor_id
        self._label = Path(f"serial:{self.spec.target}" if self.spec.serial
                           else self.spec.target)
        self.stats: dict[str, int] = dict.fromkeys(
            ("lines", "measurements", "failed_rounds", "skipped_lines"), 0)
        self.warnings: list[str] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._pending: list[UwbReadings] = []
        self._columns: tuple[list[str], list[str]] = ([], [])  # features, extra seen
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._port = None
        self._raw_log: IO[str] | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._mapping: mapping.Mapping | None = None
        self._framer: _Framer = _Framer()
        self._replay_rows: UwbReadings | None = None
        self._cursor = 0

    # -- public API -------------------------------------------------------------------

    def start(self) -> None:
        """Open the port (or read the file) and start the reader thread.

        Raises:
            InputFileError: A malformed file (naming file and line) or mapping file.
            FileNotFoundError: No such file.
            serial.SerialException: The port cannot be opened.
            RuntimeError: Started before.
        """
        if self._thread is not None or self._stop.is_set():
            raise RuntimeError("a UwbSource starts once")
        if self.spec.serial:
            self._open_serial()
            target = self._read_serial
        else:
            self._replay_rows = self._read_file()
            self.stats["lines"] = len(self._replay_rows)
            target = self._replay
        self._thread = threading.Thread(target=target, name=f"uwb:{self._label}",
                                        daemon=True)
        self._thread.start()

    def poll(self) -> UwbReadings | None:
        """The readings that arrived since the last poll, ordered by ``t_s`` (None: none).

        Its feature and extra columns are every one the source has delivered so far (NaN
        or ``""`` where a reading lacks it).

        Raises:
            BaseException: The thread's fatal error (:attr:`error`), once every reading
                received before it has been returned.
        """
        with self._lock:
            if self._replay_rows is not None:
                self._release_due()
            chunks, self._pending = self._pending, []
        if not chunks:
            if self._error is not None:
                raise self._error
            return None
        out = concat_readings(chunks, *self._columns)
        self._columns = (list(out.features), list(out.extra))
        return out.sorted_by_time()

    def stop(self) -> None:
        """Stop and join the thread, close the port and the raw log; idempotent.

        A record still open is parsed and delivered (poll() still returns what is left).
        """
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._raw_log is not None:
            self._raw_log.close()
            self._raw_log = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None

    @property
    def error(self) -> BaseException | None:
        """The thread's fatal error (port vanished, clock raised), else None."""
        return self._error

    @property
    def finished(self) -> bool:
        """Whether a file source has delivered every reading (a port: never)."""
        with self._lock:
            rows = self._replay_rows
            return rows is not None and self._cursor == len(rows) and not self._pending

    def __enter__(self) -> UwbSource:
        self.start()
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # -- file replay ------------------------------------------------------------------

    def _read_file(self) -> UwbReadings:
        return read_readings(self.spec.target, self.spec.format, self._options,
                             self._anchor_id)

    def _release_due(self) -> float | None:
        """Move the readings due by ``clock()`` to the pending list (lock held).

        Returns:
            The ``t_s`` of the next reading, None when all are released.
        """
        rows = self._replay_rows
        assert rows is not None
        # a reading is due once its camera time (t_uwb + clock offset) has come
        due = self._clock() - self.clock_offset_s
        k = max(self._cursor, int(np.searchsorted(rows.t_s, due, side="right")))
        if k > self._cursor:
            part = rows.select(slice(self._cursor, k))
            self._pending.append(part)
            self.stats["measurements"] += len(part)
            self.stats["failed_rounds"] += int(part.failed.sum())
            self._cursor = k
        return float(rows.t_s[k]) + self.clock_offset_s if k < len(rows) else None

    def _replay(self) -> None:
        try:
            while not self._stop.is_set():
                with self._lock:
                    due = self._release_due()
                if due is None:
                    return
                wait = due - self._clock()
                self._stop.wait(min(REPLAY_SLEEP_S, max(wait, REPLAY_MIN_SLEEP_S)))
        except BaseException as e:  # the clock raised: poll() re-raises it
            self._error = e

    # -- serial -----------------------------------------------------------------------

    def _open_serial(self) -> None:
        import serial

        fmt = self.spec.format
        if fmt == "mapping":
            assert self._options.mapping is not None
            self._mapping = mapping.Mapping(self._options.mapping)
        self._framer = self._make_framer()
        self._port = serial.Serial(self.spec.target, baudrate=self.spec.baud,
                                   timeout=SERIAL_TIMEOUT_S)
        if self._raw_log_path is not None:
            try:
                self._raw_log = open(self._raw_log_path, "a", encoding="utf-8",
                                     errors="surrogateescape", newline="\n")
            except OSError:
                self._port.close()
                raise
        if fmt == "uwb-csv":  # UwbReadings.from_csv reads files: one line at a time here
            self._tmp = tempfile.TemporaryDirectory(prefix="optincam-uwb-")

    def _make_framer(self) -> _Framer:
        fmt = self.spec.format
        if fmt == "qorvo-cli":
            return _QorvoFramer()
        if fmt in ("fira-uci", "nxp-demo"):
            return _HexFramer(nxp=fmt == "nxp-demo")
        if fmt == "uwb-csv":
            return _CsvFramer(_UWB_CSV_COLUMNS)
        mp = self._mapping
        assert mp is not None
        if mp.input == "jsonl":
            return _Framer()
        return _CsvFramer([*mp.columns, *(c for c, _ in mp.times.values())])

    def _read_serial(self) -> None:
        port = self._port
        assert port is not None
        buf = bytearray()
        last = time.monotonic()
        try:
            while not self._stop.is_set():
                data = port.read(max(1, port.in_waiting))
                if data:
                    *lines, rest = (buf + data).split(b"\n")
                    buf = bytearray(rest)
                    for raw in lines:  # each line its own stamp: rounds that came in
                        self._line(raw, self._clock())  # one read stay distinct
                    if lines:
                        last = time.monotonic()
                    if len(buf) > MAX_LINE_BYTES:
                        self._too_long(len(buf))
                        buf.clear()
                if self._framer.pending and time.monotonic() - last >= RECORD_IDLE_S:
                    self._deliver(self._framer.flush())
            self._deliver(self._framer.flush())
        except BaseException as e:  # port vanished, clock raised: poll() re-raises it
            self._error = e
        finally:
            port.close()

    def _line(self, raw: bytes, t: float) -> None:
        """One line received (without its ``\\n``) at ``t``: log, check, frame, parse."""
        with self._lock:
            self.stats["lines"] += 1
            n = self.stats["lines"]
        text = raw.decode("utf-8", "surrogateescape")
        if self._raw_log is not None:
            self._raw_log.write(f"{t:.6f} {text}\n")
            self._raw_log.flush()
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError as e:
            self._skip(InputFileError(self._label, f"not UTF-8 text: byte {e.start} of the "
                                      "line (line skipped)", n), 1)
            return
        self._deliver(self._framer.feed(n, text.rstrip("\r"), t))

    def _too_long(self, size: int) -> None:
        with self._lock:
            self.stats["lines"] += 1
            n = self.stats["lines"]
        self._skip(InputFileError(self._label, f"more than {MAX_LINE_BYTES} bytes without a "
                                  f"line end ({size}; binary data?): dropped", n), 1)

    def _skip(self, e: InputFileError, lines: int) -> None:
        with self._lock:
            self.stats["skipped_lines"] += lines
            if len(self.warnings) < MAX_WARNINGS:
                self.warnings.append(str(e))

    def _deliver(self, records: list[_Record]) -> None:
        """Parse ``records``: readings to the pending list, malformed ones skipped."""
        for rec in records:
            try:
                r = self._parse(rec)
            except InputFileError as e:
                self._skip(e, len(rec.lines))
                continue
            if r is None or not len(r):
                continue
            with self._lock:
                self._pending.append(r)
                self.stats["measurements"] += len(r)
                self.stats["failed_rounds"] += int(r.failed.sum())

    def _parse(self, rec: _Record) -> UwbReadings | None:
        """The readings of one record, stamped ``rec.t_s`` (None: it holds none).

        Raises:
            InputFileError: The reader refuses it (on the source's line numbers).
        """
        lines, numbers = rec.lines, rec.numbers
        if isinstance(self._framer, _CsvFramer):
            if rec.header is None:
                raise InputFileError(self._label, "no header line naming "
                                     f"{', '.join(self._framer.required)} before this line "
                                     "(line skipped)", rec.numbers[0])
            lines, numbers = [rec.header[1], *lines], [rec.header[0], *numbers]
        try:
            return self._read_text("\n".join(lines), rec.t_s)
        except InputFileError as e:
            raise _record_error(self._label, e, rec, numbers) from None

    def _read_text(self, text: str, t: float) -> UwbReadings | None:
        fmt = self.spec.format
        if fmt == "uwb-csv":
            assert self._tmp is not None
            path = Path(self._tmp.name) / "line.csv"
            path.write_text(text + "\n", encoding="utf-8", errors="surrogateescape")
            r = UwbReadings.from_csv(path)
            return dataclasses.replace(r, t_s=np.full(len(r), t))
        if fmt == "mapping":
            assert self._mapping is not None
            ms = mapping.parse_text(self._label, text, self._mapping, self._options)
        else:
            ms = _TEXT_READERS[fmt](self._label, text, self._options)
        if not ms:
            return None
        for m in ms:
            m.host_t_s = t
        return to_readings(self._label, ms, time="host", anchor_id=self._anchor_id)
