"""Validated, columnar CSV reading and atomic CSV writing.

Every table in the spec goes through :func:`read_csv_columns`, which checks the header and
every value and raises :class:`~optincam.io.errors.InputFileError` naming the file, the
line (the header is line 1) and the problem. Unknown columns are kept, not rejected.

Numbers are plain ASCII decimals (``-1.5``, ``2e-3``, ``inf``, ``nan``), with spaces or
tabs around them: Python's ``float`` also takes ``1_000``, non-ASCII digits and control
characters as blanks, which a damaged byte can turn a number into (``82.7185`` ->
``82_7185``, ``1.5`` -> ``\x0b.5``), so they are refused, not read as another value. A record
that runs over several lines (a quoted field holding a line end: an unclosed ``"``) is
refused too: it would swallow the rows after it.

A last line without a line end is read like any other (RFC 4180 allows it and the spec
asks for no line end; editors save files so). A file cut short while being written is
therefore refused only where the cut shows: a last row with too few fields (its error says
that the file may have been cut short), or a value that no longer parses; a cut inside
the last field of the last line that leaves a valid number (``82.7185`` -> ``82.7``)
cannot be told from a shorter number.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from optincam.io.errors import InputFileError

Kind = Literal["float", "int", "str"]

def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()

_NAN_TOKENS = {"", "nan", "NaN", "NAN", "na", "NA", "null", "None"}

#: A number as the spec's files write it (ASCII, no digit separators), spaces or tabs
#: around it.
_NUMBER = re.compile(r"[ \t]*[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf(?:inity)?|nan)"
                     r"[ \t]*", re.IGNORECASE | re.ASCII)
#: What float() takes but a number cell must not hold: digit separators, non-ASCII (digits
#: of other scripts, Unicode spaces), control characters (float() strips them as blanks).
_NOT_IN_NUMBERS = re.compile(r"[^\t -^`-~]")  # "_" is the one between "^" and "`"

#: Integers from this on are not all exact as floats (the cells are parsed as floats).
_INT_LIMIT = 2**53


def read_utf8(path: Path, what: str) -> str:
    """A text file's contents (UTF-8; a BOM is dropped).

    Raises:
        InputFileError: Missing file, or bytes that are not UTF-8 (with their line).
    """
    if not path.is_file():
        raise InputFileError(path, f"{what} file not found")
    raw = path.read_bytes()
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputFileError(path, f"not a UTF-8 text file ({e.reason} at byte {e.start})",
                             raw.count(b"\n", 0, e.start) + 1) from None


def is_number(text: str) -> bool:
    """Whether a cell is a number in the spec's files (what the readers parse as one)."""
    return _NUMBER.fullmatch(text) is not None


@dataclass(frozen=True)
class Column:
    """One column of a CSV schema.

    Attributes:
        name: Header name.
        kind: ``float``, ``int`` or ``str``.
        required: A missing required column is an error; a missing optional one takes
            ``default`` in every row.
        allow_nan: For floats: empty cells and NaN are allowed (read as NaN). For str:
            empty cells are allowed.
        default: Value for every row when an optional column is absent.
    """

    name: str
    kind: Kind = "float"
    required: bool = True
    allow_nan: bool = False
    default: float | int | str | None = None


@dataclass(frozen=True)
class CsvTable:
    """Raw result of reading a CSV file against a schema.

    Attributes:
        path: The file read.
        columns: Schema columns by name, each an array of shape (N,).
        extra: Columns not in the schema, by name: float arrays where every cell is
            numeric or empty, else str (object) arrays.
        lines: (N,) 1-based line number of each row in the file (for later error messages).
    """

    path: Path
    columns: dict[str, np.ndarray]
    extra: dict[str, np.ndarray]
    lines: np.ndarray

    def error(self, row: int, problem: str) -> InputFileError:
        """An error for data row ``row`` (0-based), naming its line in the file."""
        return InputFileError(self.path, problem, int(self.lines[row]))


def _parse_float(path: Path, name: str, cells: list[str], lines: np.ndarray,
                 allow_nan: bool) -> np.ndarray:
    fast_ok = _NOT_IN_NUMBERS.search("".join(cells)) is None  # else float() is too lenient
    if fast_ok:
        try:
            values = np.array(cells, dtype=float) if cells else np.zeros(0)
        except ValueError:
            fast_ok = False
    if not fast_ok:
        values = np.empty(len(cells))
        for i, cell in enumerate(cells):
            s = cell.strip(" \t")
            if s in _NAN_TOKENS:
                values[i] = math.nan
                continue
            if not is_number(s):
                raise InputFileError(
                    path, f"column '{name}': {cell!r} is not a number", int(lines[i]))
            values[i] = float(s)
    if not allow_nan:
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            what = "empty" if cells[i].strip() == "" else f"{cells[i]!r}"
            raise InputFileError(
                path, f"column '{name}': {what} where a finite number is required",
                int(lines[i]),
            )
    return values


def _parse_int(path: Path, name: str, cells: list[str], lines: np.ndarray) -> np.ndarray:
    values = _parse_float(path, name, cells, lines, allow_nan=False)
    big = np.abs(values) >= _INT_LIMIT
    if big.any():
        i = int(np.argmax(big))
        raise InputFileError(path, f"column '{name}': {cells[i]!r} is too large for an "
                                   "integer", int(lines[i]))
    frac = values != np.round(values)
    if frac.any():
        i = int(np.argmax(frac))
        raise InputFileError(path, f"column '{name}': {cells[i]!r} is not an integer",
                             int(lines[i]))
    return values.astype(np.int64)


def read_csv_columns(path: str | Path, schema: Sequence[Column], *,
                     min_rows: int = 0, what: str = "table") -> CsvTable:
    """Read a CSV file, validating it against ``schema``.

    Args:
        path: The file.
        schema: The known columns.
        min_rows: Fewer data rows than this is an error (e.g. 1 for ``uwb.csv``).
        what: What the file holds, for messages.

    Returns:
        The columns, the extra columns and the line number of each row.

    Raises:
        InputFileError: Missing file, empty file, missing column, ragged row, bad value.
    """
    path = Path(path)
    text = read_utf8(path, what)
    # Records with the line each starts on; blank lines dropped.
    reader = csv.reader(io.StringIO(text, newline=""))
    start = 1
    try:
        if '"' in text:  # a quoted field may hold a line end: one record, several lines
            rows = []
            for r in reader:
                if reader.line_num != start:
                    raise InputFileError(path, f"a quoted field runs over lines {start}-"
                                               f"{reader.line_num} (an unclosed '\"'?)",
                                         start)
                rows.append(r)
                start = reader.line_num + 1
        else:  # one record per line
            rows = list(reader)
    except csv.Error as e:
        raise InputFileError(path, f"not a valid CSV file ({e})",
                             reader.line_num or None) from None
    numbered = [(i + 1, r) for i, r in enumerate(rows) if r and any(c.strip() for c in r)]
    if not numbered:
        raise InputFileError(path, f"empty file: expected a header and {what} rows")
    header_line, header = numbered[0]
    header = [h.strip() for h in header]
    seen: set[str] = set()
    for h in header:
        if h == "":
            raise InputFileError(path, "empty column name in header", header_line)
        if h in seen:
            raise InputFileError(path, f"duplicate column '{h}' in header", header_line)
        seen.add(h)
    for col in schema:
        if col.required and col.name not in seen:
            raise InputFileError(
                path, f"missing required column '{col.name}' (header has: {', '.join(header)})",
                header_line,
            )
    body = numbered[1:]
    if len(body) < min_rows:
        raise InputFileError(path, f"no {what} rows after the header", header_line)
    ncol = len(header)
    for line, r in body:
        if len(r) != ncol:
            cut = line == body[-1][0] and len(r) < ncol and not text.endswith(("\n", "\r"))
            raise InputFileError(path, f"row has {len(r)} fields, header has {ncol}" + (
                " (the last line has no line end: the file may have been cut short)"
                if cut else ""), line)
    lines = np.array([line for line, _ in body], dtype=np.int64)
    by_name = {h: [r[k] for _, r in body] for k, h in enumerate(header)}
    n = len(body)

    columns: dict[str, np.ndarray] = {}
    for col in schema:
        cells = by_name.get(col.name)
        if cells is None:
            fill = col.default
            if col.kind == "str":
                columns[col.name] = np.full(n, "" if fill is None else str(fill), dtype=object)
            elif col.kind == "int":
                columns[col.name] = np.full(n, 0 if fill is None else int(fill), dtype=np.int64)
            else:
                columns[col.name] = np.full(n, math.nan if fill is None else float(fill))
            continue
        if col.kind == "float":
            columns[col.name] = _parse_float(path, col.name, cells, lines, col.allow_nan)
        elif col.kind == "int":
            columns[col.name] = _parse_int(path, col.name, cells, lines)
        else:
            values = np.array([c.strip() for c in cells], dtype=object)
            if not col.allow_nan:
                empty = values == ""
                if empty.any():
                    i = int(np.argmax(empty))
                    raise InputFileError(path, f"column '{col.name}': empty value",
                                         int(lines[i]))
            columns[col.name] = values

    known = {c.name for c in schema}
    extra: dict[str, np.ndarray] = {}
    for h in header:
        if h in known:
            continue
        cells = by_name[h]
        try:
            extra[h] = _parse_float(path, h, cells, lines, allow_nan=True)
        except InputFileError:
            extra[h] = np.array([c.strip() for c in cells], dtype=object)
    return CsvTable(path=path, columns=columns, extra=extra, lines=lines)


def _format_column(values: np.ndarray, fmt: str) -> list[str]:
    values = np.asarray(values)
    if values.dtype.kind in "fc":
        out = []
        for v in values.tolist():
            out.append("" if v != v else (fmt % v))  # NaN -> empty cell
        return out
    if values.dtype.kind in "iub":
        return [str(int(v)) for v in values.tolist()]
    return ["" if v is None else str(v) for v in values.tolist()]


def write_csv_columns(path: str | Path, columns: Mapping[str, np.ndarray],
                      float_format: Mapping[str, str] | None = None,
                      default_format: str = "%.6f") -> Path:
    """Write columns to a CSV file atomically (a temporary file renamed over the target).

    NaN floats are written as empty cells. A failure never leaves a half-written file.

    Args:
        path: Target file.
        columns: Header name -> (N,) array, in output order.
        float_format: Per-column printf format for floats.
        default_format: Format for float columns without one.

    Returns:
        The path written.
    """
    path = Path(path)
    float_format = dict(float_format or {})
    names = list(columns)
    lengths = {len(np.asarray(columns[k])) for k in names}
    if len(lengths) > 1:
        raise ValueError(f"columns for {path} differ in length: {sorted(lengths)}")
    cols = [_format_column(columns[k], float_format.get(k, default_format)) for k in names]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(names)
            w.writerows(zip(*cols, strict=True) if cols else [])
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write a text file atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
