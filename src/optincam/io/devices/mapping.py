"""``mapping``: any CSV or JSON-lines log, read through a small JSON mapping file.

The mapping (``--mapping M.json``)::

    {
      "input": "csv",                       // or "jsonl"; default from IN's extension
      "columns": {"mac": "tag_id", "dist": "range_m", "az": "azimuth_deg",
                  "el": "elevation_deg", "st": "status", "rssi": "rssi_dbm"},
      "scale": {"dist": 0.01},              // source value x factor (cm -> m here)
      "angles": "deg",                      // or "rad": unit of the angle columns
      "sensor_time": {"column": "ts", "unit": "ms"},
      "host_time": {"column": "rx_time", "unit": "iso"},
      "ok_status": ["SUCCESS", "0"]         // status values of a good round
    }

``columns`` maps source columns (CSV header names, JSON keys) to ``tag_id``,
``range_m``, ``azimuth_deg``, ``elevation_deg``, ``status`` or any other name, which is
then a numeric signal-quality feature (as in the spec's uwb.csv). ``tag_id`` and
``range_m`` are required; without angle columns the readings are range-only.
``scale`` multiplies a numeric source column (applied before ``angles``). Time: at least
one of ``sensor_time`` / ``host_time``, each a ``column`` and a ``unit`` (``s``, ``ms``,
``us``, ``ns`` or ``iso``: ISO 8601 / time of day). Status: with a ``status`` column, a
row whose status is in ``ok_status`` (default ``ok``, ``success``, ``0``; compared
case-blind) is a good round, any other a failed row (status written as its text, or
``status_<code>`` for a number, so the column stays text); without one, a row with an
empty range is a failed round (``failed``). Source columns the mapping does not name
are ignored. An empty or unparseable value in a mapped numeric column is an error naming
the line, except empty angles (not reported) and, on failed rows, empty ranges.
"""

from __future__ import annotations

import csv
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

from optincam.io.csvio import is_number
from optincam.io.devices.common import (
    NAN,
    Measurement,
    ReadOptions,
    apply_aoa_mode,
    decode_text,
    fail,
)
from optincam.io.devices.common import parse_host_time as _iso_time
from optincam.io.errors import InputFileError

__all__ = ["Mapping", "parse_text", "read"]

CORE = ("tag_id", "range_m", "azimuth_deg", "elevation_deg", "status")
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9, "iso": None}
class Mapping:
    """A parsed mapping file (see the module doc)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            text = decode_text(self.path, self.path.read_bytes())
        except FileNotFoundError:
            raise InputFileError(self.path, "mapping file not found") from None
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputFileError(self.path, f"not JSON: {e.msg}", e.lineno) from None
        except (ValueError, RecursionError) as e:  # a 5000-digit number, [[[[...
            raise InputFileError(self.path, f"not JSON: {e}") from None
        if not isinstance(d, dict):
            raise self.error("must be a JSON object")
        cols = d.get("columns")
        if not isinstance(cols, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                                 for k, v in cols.items()):
            raise self.error("'columns' must map source column names to uwb.csv names")
        self.columns: dict[str, str] = cols
        targets = list(cols.values())
        for need in ("tag_id", "range_m"):
            if need not in targets:
                raise self.error(f"'columns' maps no source column to {need!r}")
        reserved = sorted({"t_s", "anchor_id", "nlos"} & set(targets))
        if reserved:
            raise self.error(f"'columns' cannot map to {reserved}: the times come from "
                             "'sensor_time'/'host_time', the anchor from --anchor-id, and "
                             "'nlos' is ground truth (map a device's flag to 'nlos_flag')")
        dup = {t for t in targets if targets.count(t) > 1}
        if dup:
            raise self.error(f"'columns' maps several source columns to {sorted(dup)}")
        self.scale: dict[str, float] = {}
        scale = d.get("scale") or {}
        if not isinstance(scale, dict):
            raise self.error("'scale' must map source column names to factors")
        for k, v in scale.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or \
                    not abs(v) <= sys.float_info.max:  # NaN, inf, an int beyond float
                raise self.error(f"'scale' of {k!r} must be a number")
            self.scale[k] = float(v)
        self.angles = d.get("angles", "deg")
        if self.angles not in ("deg", "rad"):
            raise self.error("'angles' must be 'deg' or 'rad'")
        self.input = d.get("input")
        if self.input not in (None, "csv", "jsonl"):
            raise self.error("'input' must be 'csv' or 'jsonl'")
        self.times: dict[str, tuple[str, float | None]] = {}
        for clock in ("sensor_time", "host_time"):
            spec = d.get(clock)
            if spec is None:
                continue
            if not isinstance(spec, dict) or not isinstance(spec.get("column"), str) or \
                    not isinstance(spec.get("unit"), str) or spec["unit"] not in TIME_UNITS:
                raise self.error(f"{clock!r} must be {{\"column\": NAME, \"unit\": one of "
                                 f"{', '.join(TIME_UNITS)}}}")
            self.times[clock] = (spec["column"], TIME_UNITS[spec["unit"]])
        if not self.times:
            raise self.error("give 'sensor_time' or 'host_time' (or both)")
        ok = d.get("ok_status", ["ok", "success", "0"])
        if not isinstance(ok, list):
            raise self.error("'ok_status' must be a list of values")
        self.ok_status = {str(v).strip().lower() for v in ok}

    def error(self, problem: str) -> InputFileError:
        """An error naming the mapping file."""
        return InputFileError(self.path, problem)


def _rows(path: Path, text: str, kind: str) -> list[tuple[int, dict[str, Any]]]:
    """(line, {column: value}) of each data row of ``text``."""
    # lines end at \n, \r\n or \r (not at \f, \x1c, \x85, U+2028 as str.splitlines has it)
    lines = re.split(r"\r\n|\r|\n", text)
    out: list[tuple[int, dict[str, Any]]] = []
    if kind == "jsonl":
        for i, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise fail(path, f"not a JSON object: {e.msg} (column {e.colno})", i) from None
            except (ValueError, RecursionError) as e:  # a 5000-digit number, [[[[...
                raise fail(path, f"not a JSON object: {e}", i) from None
            if not isinstance(obj, dict):
                raise fail(path, "not a JSON object", i)
            out.append((i, obj))
        return out
    if lines and lines[-1] == "":
        lines.pop()
    reader = csv.reader(lines)
    try:
        header = next(reader, None)
        if header is None:
            raise fail(path, "empty file: no header")
        header = [h.strip() for h in header]
        for row in reader:
            i = reader.line_num
            if not any(c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise fail(path, f"{len(row)} fields, the header has {len(header)}", i)
            out.append((i, dict(zip(header, row, strict=True))))
    except csv.Error as e:  # a field over csv's size limit, a lone \r in a field
        raise fail(path, f"not CSV: {e}", reader.line_num or 1) from None
    return out


def _num(path: Path, col: str, v: Any, line: int, allow_empty: bool) -> float:
    if v is None or (isinstance(v, str) and not v.strip()):
        if allow_empty:
            return NAN
        raise fail(path, f"column '{col}': empty value", line)
    if isinstance(v, bool) or not isinstance(v, (int, float, str)) or \
            (isinstance(v, str) and not is_number(v)):
        raise fail(path, f"column '{col}': {v!r:.40} is not a number", line)
    try:
        x = float(v)
    except OverflowError:  # a JSON integer beyond float's range
        raise fail(path, f"column '{col}': {v!r:.40} is not finite", line) from None
    if math.isinf(x) or (x != x and not allow_empty):  # NaN: not reported, where allowed
        raise fail(path, f"column '{col}': {v!r:.40} is not finite", line)
    return x


def _status_text(v: str) -> str:
    try:
        float(v)
    except ValueError:
        return v.lower()
    return f"status_{v}"


def read(path: str | Path, options: ReadOptions | None = None) -> list[Measurement]:
    """The measurements of ``path`` read through ``options.mapping``."""
    path = Path(path)
    options = options or ReadOptions()
    if options.mapping is None:
        raise ValueError("format 'mapping' needs a mapping file (--mapping M.json)")
    mp = Mapping(options.mapping)
    return parse_text(path, decode_text(path, path.read_bytes()), mp, options)


def parse_text(path: Path, text: str, mp: Mapping, options: ReadOptions | None = None
               ) -> list[Measurement]:
    """The measurements of log ``text`` read through the parsed mapping ``mp``.

    What :func:`read` does after parsing the mapping and decoding the file (``optincam
    live`` parses the lines of a serial port with it). CSV or JSON lines: ``mp.input``,
    else ``path``'s extension (``.jsonl``, ``.ndjson``: JSON lines); ``path`` names the
    input in errors.
    """
    options = options or ReadOptions()
    kind = mp.input or ("jsonl" if path.suffix.lower() in (".jsonl", ".ndjson") else "csv")
    rows = _rows(path, text, kind)
    src = {t: s for s, t in mp.columns.items()}
    needed = list(mp.columns) + [c for c, _ in mp.times.values()]
    out = []
    for line, row in rows:
        missing = [c for c in needed if c not in row]
        if missing:
            raise fail(path, f"no column {', '.join(map(repr, missing))} (named in the "
                       f"mapping {mp.path})", line)

        def value(target: str, allow_empty: bool, r: dict = row, ln: int = line) -> float:
            s = src[target]
            x = _num(path, s, r[s], ln, allow_empty) * mp.scale.get(s, 1.0)
            if target in ("azimuth_deg", "elevation_deg") and mp.angles == "rad":
                x = math.degrees(x)
            return x

        tag = str(row[src["tag_id"]]).strip()
        if "status" in src:
            st = str(row[src["status"]]).strip()
            ok = st.lower() in mp.ok_status
            status = "ok" if ok else _status_text(st) or "failed"
            rng = value("range_m", not ok)
        else:
            rng = value("range_m", True)
            ok = rng == rng
            status = "ok" if ok else "failed"
        m = Measurement(tag_id=tag, status=status, range_m=rng if ok else NAN, line=line)
        for a in ("azimuth_deg", "elevation_deg"):
            if a in src:
                setattr(m, a, value(a, True))
        for t in src:
            if t not in CORE:
                m.features[t] = value(t, True)
        for clock, (c, unit) in mp.times.items():
            v = row[c]
            if unit is None:
                x = _iso_time(str(v)) if v is not None and str(v).strip() else None
                if x is None:
                    raise fail(path, f"column '{c}': {v!r} is not an ISO 8601 time", line)
            else:
                x = _num(path, c, v, line, False) * unit
            setattr(m, "sensor_t_s" if clock == "sensor_time" else "host_t_s", x)
        apply_aoa_mode(m, options.aoa)
        out.append(m)
    return out
