"""Fuzzing every reader of the spec's files (issue 27, item 2).

Each reader gets small valid files damaged at random (bytes flipped, the file cut at any
point, a field cut short, cells replaced by NaN/inf/empty/huge/odd values, columns added
or lost, non-UTF-8 bytes, BOMs, CRLF line ends) and structured-but-wrong JSON. A reader
either reads the file or raises :class:`InputFileError` naming the file (and a line in
it); nothing else escapes, nothing hangs (hypothesis' deadline), and what it reads is
what the text says: every number it returns is the number its cell spells, in an
independent, strict parse of the damaged file (no value read from text that is no
number, no row shifted or dropped).

The crashes and silently wrong values the fuzzing found are kept below as explicit
regression tests (``test_regression_*``).
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from optincam.io import (
    Detections,
    Frames,
    GroundTruth,
    Identities,
    InputFileError,
    TagTracks,
    Tracklets,
    UwbReadings,
)
from optincam.io.calibration import Calibration
from optincam.io.csvio import read_csv_columns
from optincam.io.jsonio import read_camera

FUZZ = settings(max_examples=150, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# ------------------------------------------------------------------ valid sample files

CSV_SAMPLES: dict[str, tuple[type, str]] = {
    "uwb.csv": (UwbReadings, (
        "t_s,tag_id,range_m,azimuth_deg,elevation_deg,anchor_id,nlos,snr_db,cir_peak\n"
        "0.194977,tag1,4.7668,-1.594,-1.910,0,0,28.2729,205.3282\n"
        "0.205146,tag0,5.5431,-11.847,1.927,0,1,23.4509,76.6656\n"
        "0.300000,tag1,4.8001,,,0,0,20.1,99.5\n"
        "0.410000,tag0,,,,0,,,\n"
        "0.500000,tag1,82.7185,10.25,-3.5,0,0,18.75,82.7185\n")),
    "frames.csv": (Frames, "frame,t_s\n0,0.000000\n1,0.100000\n2,0.200000\n3,0.300000\n"),
    "detections.csv": (Detections, (
        "frame,class,x1,y1,x2,y2,score\n"
        "0,person,710.48,112.55,759.50,275.74,0.9398\n"
        "0,head,733.64,107.49,752.12,130.66,0.8100\n"
        "1,person,553.15,100.21,606.33,354.51,0.9459\n")),
    "gt.csv": (GroundTruth, (
        "frame,person_id,x1,y1,x2,y2,tag_id,world_x_m,world_y_m,visible\n"
        "0,p0,710.11,107.49,760.12,278.78,,2.3165,2.1875,1.000\n"
        "0,p1,549.67,108.37,608.30,353.06,tag0,0.6846,0.6040,0.631\n"
        "1,p1,550.00,108.00,609.00,353.00,tag0,0.7001,0.6102,0.700\n")),
    "tag_tracks.csv": (TagTracks, (
        "t_s,tag_id,x_m,y_m,z_m,cov_xx,cov_xy,cov_yy,nlos,vx_mps\n"
        "0.194977,tag1,0.1744,-0.2578,1.0448,0.0123,-0.001,0.0456,0,0.5\n"
        "0.205146,tag0,,,,,,,0,\n"
        "0.300000,tag0,0.4338,0.6294,1.0729,0.02,0.003,0.03,1,-0.25\n")),
    "tracklets.csv": (Tracklets, (
        "frame,t_s,track_id,x1,y1,x2,y2,score,x_m,y_m,head_x1,head_y1,head_x2,head_y2,"
        "ground_method,ground_cov_xx,ground_cov_xy,ground_cov_yy\n"
        "0,0.000000,1,710.48,112.55,759.50,275.74,0.9398,2.3165,2.1875,733.6,107.5,752.1,"
        "130.7,head,0.01,0.001,0.02\n"
        "0,0.000000,2,553.15,100.21,606.33,354.51,0.9459,,,,,,,none,,,\n"
        "1,0.100000,1,711.00,113.00,760.00,276.00,0.9300,2.3201,2.1901,,,,,foot,0.02,0,0.03\n")),
    "identities.csv": (Identities, (
        "frame,t_s,track_id,x1,y1,x2,y2,tag_id,confidence\n"
        "0,0.000000,1,710.48,112.55,759.50,275.74,tag1,0.9400\n"
        "0,0.000000,2,553.15,100.21,606.33,354.51,,0.1200\n"
        "1,0.100000,1,711.00,113.00,760.00,276.00,tag1,0.9500\n")),
}

CAM = {"image_size": [960, 540],
       "K": [[757.11, 0.0, 480.34], [0.0, 756.56, 273.52], [0.0, 0.0, 1.0]],
       "dist": [-0.0449, 0.0108, 9.34e-05, -0.000136, 0.0],
       "R": [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]],
       "t": [0.05, 1.2, 6.5]}
CALIB = {"version": 1, "camera": CAM,
         "anchor": {"position_m": [0.5, -3.0, 2.5],
                    "rotation": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]},
         "tag_height_m": 1.17, "head_width_m": 0.3, "clock_offset_s": 0.0,
         "ukf": {"R_los": [0.01, 0.0049, 0.0049], "R_nlos": [0.36, 0.12, 0.12],
                 "velocity_var": 4.0, "height_var": 0.25},
         "nlos_model": None, "matching": {"c_th": 1.5, "u_th": 1.5}}

JSON_READERS = {"camera.json": read_camera, "calibration.json": Calibration.from_json}


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


# ----------------------------------------------------------------------- the oracle

#: A number as the spec's files write it, parsed independently of optincam.
_NUMBER = re.compile(r"[ \t]*[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|inf(?:inity)?|nan)"
                     r"[ \t]*", re.IGNORECASE | re.ASCII)
_NAN_TOKENS = {"", "nan", "NaN", "NAN", "na", "NA", "null", "None"}


def oracle_number(cell: str) -> float | None:
    """The number a cell spells (NaN for the empty/NaN tokens), None for text."""
    if cell.strip(" \t") in _NAN_TOKENS:
        return math.nan
    return float(cell) if _NUMBER.fullmatch(cell) else None


def check_error(e: InputFileError, path: Path, data: bytes) -> None:
    """A clear message: the file, a line that exists, a problem in words."""
    assert e.path == path
    assert str(path) in str(e) and e.problem.strip()
    if e.line is not None:
        assert 1 <= e.line <= len(re.findall(rb"\r\n|\r|\n", data)) + 1, e


def check_csv(path: Path, data: bytes) -> None:
    """The reader of ``path``'s kind on ``data``: an InputFileError naming the file, or
    exactly the values the text spells."""
    cls, _ = CSV_SAMPLES[path.name]
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # a numpy overflow etc. is a bug here too
            table = cls.from_csv(path)
    except InputFileError as e:
        check_error(e, path, data)
        return
    # read: what it read is what the text says
    text = data.decode("utf-8-sig")
    records = [r for r in csv.reader(io.StringIO(text, newline=""))
               if r and any(c.strip() for c in r)]
    header = [h.strip() for h in records[0]]
    rows = records[1:]
    assert len(table) == len(rows)
    assert all(len(r) == len(header) for r in rows)
    raw = read_csv_columns(path, cls.SCHEMA)
    for col in cls.SCHEMA:
        if col.name not in header:
            assert not col.required
            continue
        k = header.index(col.name)
        got = raw.columns[col.name]
        for i, r in enumerate(rows):
            if col.kind == "str":
                assert got[i] == r[k].strip()
                continue
            want = oracle_number(r[k])
            assert want is not None, f"{r[k]!r} read as {got[i]!r} in column {col.name}"
            assert float(got[i]) == want or (math.isnan(want) and math.isnan(got[i])), \
                (col.name, r[k], got[i])
    for name, got in raw.extra.items():
        if got.dtype.kind != "f":
            continue
        k = header.index(name)
        for i, r in enumerate(rows):
            want = oracle_number(r[k])
            assert want is not None, f"{r[k]!r} read as {got[i]!r} in column {name}"
            assert got[i] == want or (math.isnan(want) and math.isnan(got[i]))


def check_json(path: Path, data: bytes) -> object | None:
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            return JSON_READERS[path.name](path)
    except InputFileError as e:
        check_error(e, path, data)
        return None


# ---------------------------------------------------------------------- the mutations

NASTY_CELLS = ["", " ", "nan", "NaN", "inf", "-inf", "Infinity", "1e999", "-1e999", "1e308",
               "9" * 400, "1" * 5000, "abc", '"', '"x', "1_0", "82_7185", "١٢", "８", "0x1A",
               "1e", ".", "-", "+", "1.5.2", "\t1", "None", "true", "\u221e", "1,5", "\x00",
               "\ufeff1", "1\r", "-0", "1e-400", "9007199254740993", "1e30", "2.5"]
NASTY_BYTES = [b",", b"\n", b"\r", b"\r\n", b'"', b"\xef\xbb\xbf", b"\xff", b"\xc3", b"\x00",
               b"nan", b"inf", b"-", b"e999", b"_", "١".encode(), b" ", b",,", b"\t"]


def _cells(data: bytes) -> list[list[str]]:
    return [line.split(",") for line in data.decode("utf-8").split("\n")]


def _join(lines: list[list[str]]) -> bytes:
    return "\n".join(",".join(c) for c in lines).encode("utf-8")


@st.composite
def byte_mutation(draw, base: bytes) -> bytes:
    """One damage to the bytes of a file."""
    n = len(base)
    how = draw(st.sampled_from(["flip", "bit", "truncate", "delete", "insert", "binary"]))
    pos = draw(st.integers(0, n - 1 if how in ("flip", "bit") else n))
    if how == "flip":
        return base[:pos] + bytes([draw(st.integers(0, 255))]) + base[pos + 1:]
    if how == "bit":
        return base[:pos] + bytes([base[pos] ^ (1 << draw(st.integers(0, 7)))]) + base[pos + 1:]
    if how == "truncate":
        return base[:pos]
    if how == "delete":
        return base[:pos] + base[pos + draw(st.integers(1, 8)):]
    if how == "insert":
        return base[:pos] + draw(st.sampled_from(NASTY_BYTES)) + base[pos:]
    return base[:pos] + draw(st.binary(min_size=1, max_size=6)) + base[pos:]


@st.composite
def cell_mutation(draw, base: bytes) -> bytes:
    """One damage to a CSV file's cells: a value replaced or cut short, a column added to
    or removed from a line (the header included)."""
    lines = _cells(base)
    if lines and lines[-1] == [""]:
        body, tail = lines[:-1], [[""]]
    else:
        body, tail = lines, []
    li = draw(st.integers(0, len(body) - 1))
    line = list(body[li])
    ci = draw(st.integers(0, len(line) - 1))
    how = draw(st.sampled_from(["replace", "text", "cut", "add", "remove", "dup"]))
    if how == "replace":
        line[ci] = draw(st.sampled_from(NASTY_CELLS))
    elif how == "text":
        line[ci] = draw(st.text(max_size=6))
    elif how == "cut":
        line[ci] = line[ci][:draw(st.integers(0, max(len(line[ci]) - 1, 0)))]
    elif how == "add":
        line.insert(ci, draw(st.sampled_from(NASTY_CELLS[:12] + ["x", "snr_db"])))
    elif how == "remove":
        del line[ci]
    else:
        line.insert(ci, line[ci])
    body[li] = line
    return _join(body + tail)


@st.composite
def file_transform(draw, data: bytes) -> bytes:
    """A whole-file change that a valid file may also have: CRLF, a BOM, no final
    newline, blank lines."""
    for how in draw(st.lists(st.sampled_from(["crlf", "bom", "nofinal", "blank", "cr"]),
                             max_size=2, unique=True)):
        if how == "crlf":
            data = data.replace(b"\n", b"\r\n")
        elif how == "bom":
            data = b"\xef\xbb\xbf" + data
        elif how == "nofinal":
            data = data.rstrip(b"\r\n")
        elif how == "blank":
            data = data.replace(b"\n", b"\n\n", 1)
        else:
            data = data.replace(b"\n", b"\r")
    return data


@st.composite
def damaged_csv(draw, name: str) -> bytes:
    data = CSV_SAMPLES[name][1].encode("utf-8")
    for _ in range(draw(st.integers(1, 3))):
        if not data.strip():
            break
        try:
            data.decode("utf-8")
            cells = True
        except UnicodeDecodeError:
            cells = False
        data = draw(st.one_of(byte_mutation(data), cell_mutation(data)) if cells
                    else byte_mutation(data))
    return draw(file_transform(data))


# ------------------------------------------------------------------------ the fuzzing


def test_the_samples_are_valid(fuzz_dir):
    for name, (cls, text) in CSV_SAMPLES.items():
        p = fuzz_dir / name
        for data in (text.encode(), text.replace("\n", "\r\n").encode(),
                     b"\xef\xbb\xbf" + text.encode(), text.rstrip("\n").encode()):
            p.write_bytes(data)
            assert len(cls.from_csv(p)) == text.count("\n") - 1, name
    for name, d in (("camera.json", CAM), ("calibration.json", CALIB)):
        assert check_json(fuzz_dir / name, json.dumps(d).encode()) is not None


@pytest.mark.parametrize("name", sorted(CSV_SAMPLES))
@FUZZ
@given(data=st.data())
def test_fuzz_csv_reader(fuzz_dir, name, data):
    check_csv(fuzz_dir / name, data.draw(damaged_csv(name)))


@pytest.mark.parametrize("name", sorted(JSON_READERS))
@FUZZ
@given(data=st.data())
def test_fuzz_json_reader_bytes(fuzz_dir, name, data):
    base = json.dumps(CAM if name == "camera.json" else CALIB, indent=1).encode()
    damaged = base
    for _ in range(data.draw(st.integers(1, 3))):
        if damaged:
            damaged = data.draw(byte_mutation(damaged))
    check_json(fuzz_dir / name, data.draw(file_transform(damaged)))


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**400, 10**400)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=5)
    | st.sampled_from([0, -1, 1e308, 1e-320, [], {}, [1, 2, 3], [[1, 0, 0]] * 3]),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner,
                                                                max_size=3),
    max_leaves=8)


def _paths(d: object, prefix: tuple = ()) -> list[tuple]:
    """Every key path and list index path in a JSON value."""
    out = [prefix]
    if isinstance(d, dict):
        for k, v in d.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def wrong_json(draw, base: dict) -> tuple[dict, list]:
    """The valid JSON with values replaced, keys deleted or added at any depth."""
    d = copy.deepcopy(base)
    changed = []
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(d) if p]
        if not paths:
            break
        p = draw(st.sampled_from(paths))
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        how = draw(st.sampled_from(["replace", "replace", "delete", "number", "add"]))
        if how == "delete" and isinstance(parent, dict):
            del parent[p[-1]]
        elif how == "add" and isinstance(parent, dict):
            parent[draw(st.text(max_size=4))] = copy.deepcopy(draw(JSON_VALUES))
        elif how == "number":
            parent[p[-1]] = draw(st.floats(-1e6, 1e6) | st.integers(-5, 5))
        else:
            parent[p[-1]] = copy.deepcopy(draw(JSON_VALUES))
        changed.append(p)
    return d, changed


@pytest.mark.parametrize("name", sorted(JSON_READERS))
@FUZZ
@given(data=st.data())
def test_fuzz_json_reader_structure(fuzz_dir, name, data):
    d, _ = data.draw(wrong_json(CAM if name == "camera.json" else CALIB))
    text = json.dumps(d)  # NaN and Infinity as JSON's usual extension
    got = check_json(fuzz_dir / name, text.encode())
    if isinstance(got, Calibration):  # what it read is what the file says, or a default
        for key in ("tag_height_m", "head_width_m", "clock_offset_s"):  # it names
            if d.get(key) is not None:
                assert getattr(got, key) == d[key]
            else:
                assert any(f"'{key}'" in w for w in got.warnings), got.warnings
        ukf = d.get("ukf") or {}
        for key in ("R_los", "velocity_var", "height_var"):
            if ukf.get(key) is not None:
                assert np.array(getattr(got.ukf, key)).tolist() == \
                    np.array(ukf[key], float).tolist()
            else:
                assert any(f"'ukf.{key}'" in w for w in got.warnings), got.warnings
        matching = d.get("matching") or {}
        for key in ("c_th", "u_th"):
            if matching.get(key) is not None:
                assert getattr(got.matching, key) == matching[key]
            else:
                assert any(f"'matching.{key}'" in w for w in got.warnings)


# ------------------------------------------------------------ the regressions it found


def _csv(fuzz_dir: Path, name: str, text: str | bytes) -> Path:
    p = fuzz_dir / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8"))
    return p


@pytest.mark.parametrize("cell", ["82_7185", "1_0", "١٢", "８", "\x0b.5", "\x1c1.5"])
def test_regression_a_number_with_a_digit_separator_or_odd_characters_is_refused(
        fuzz_dir, cell):
    """Python's float() reads '82_7185' as 827185, Arabic-Indic or fullwidth digits as
    numbers and strips control characters as blanks ('\x0b.5' is 0.5): a damaged byte
    turned a number into another value, silently (each was read)."""
    head = "t_s,tag_id,range_m,azimuth_deg,elevation_deg\n0.1,A,3,10,5\n"
    p = _csv(fuzz_dir, "uwb.csv", head + f"0.2,A,{cell},10,5\n")
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == 3 and "range_m" in str(e.value) and "not a number" in str(e.value)


def test_regression_a_feature_cell_with_a_digit_separator_is_refused(fuzz_dir):
    """A signal-quality column with one '1_5' among numbers: it was read as 15, silently;
    it is a stray text cell naming its line."""
    p = _csv(fuzz_dir, "uwb.csv", "t_s,tag_id,range_m,azimuth_deg,elevation_deg,snr_db\n"
             "0.1,A,3,10,5,20.5\n0.2,A,3,10,5,1_5\n")
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == 3 and "snr_db" in str(e.value)


@pytest.mark.parametrize("cell", ["1e30", "9007199254740993", "-1e300"])
def test_regression_an_integer_beyond_float_precision_is_refused(fuzz_dir, cell):
    """track_id 1e30 read as -9223372036854775808 (numpy's cast, with a RuntimeWarning),
    9007199254740993 as ...992: integers beyond 2**53 are refused, naming the cell."""
    p = _csv(fuzz_dir, "identities.csv", "frame,t_s,track_id,x1,y1,x2,y2,tag_id,confidence\n"
             f"0,0.0,{cell},1,1,2,2,A,0.5\n")
    with pytest.raises(InputFileError) as e:
        Identities.from_csv(p)
    assert e.value.line == 2 and "track_id" in str(e.value) and "too large" in str(e.value)


def test_regression_an_unclosed_quote_does_not_swallow_the_rows_after_it(fuzz_dir):
    """A '"' opening the last (text) cell ran to the end of the file: the rows after it
    vanished into one cell, silently. A record over several lines is refused."""
    p = _csv(fuzz_dir, "uwb.csv", "t_s,tag_id,range_m,azimuth_deg,elevation_deg,note\n"
             '0.1,A,3,10,5,"x\n0.2,A,3,10,5,y\n0.3,A,3,10,5,z\n')
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(p)
    assert e.value.line == 2 and "quoted field" in str(e.value)


def test_regression_non_utf8_names_its_line(fuzz_dir):
    p = _csv(fuzz_dir, "frames.csv", b"frame,t_s\n0,0.0\n1,0.\xff1\n")
    with pytest.raises(InputFileError) as e:
        Frames.from_csv(p)
    assert e.value.line == 3 and "UTF-8" in str(e.value)


@pytest.mark.parametrize("name", sorted(JSON_READERS))
@pytest.mark.parametrize("damage, fragment", [
    (lambda t: t.replace(b'0.05', b'0.\xff5'), "UTF-8"),  # was UnicodeDecodeError
    (lambda t: b"[" * 100000, "nested too deeply"),  # was RecursionError
    (lambda t: t.replace(b'0.05', b"1" * 400), "finite"),  # was OverflowError
    (lambda t: t.replace(b'0.05', b"1" * 5000), "finite"),  # was ValueError (4300 digits)
    (lambda t: b"\xef\xbb\xbf" + t, None),  # a BOM: read (was an "invalid JSON" error)
])
def test_regression_json_bytes(fuzz_dir, name, damage, fragment):
    base = json.dumps(CAM if name == "camera.json" else CALIB).encode()
    p = fuzz_dir / name
    p.write_bytes(damage(base))
    if fragment is None:
        assert JSON_READERS[name](p) is not None
        return
    with pytest.raises(InputFileError) as e:
        JSON_READERS[name](p)
    assert str(p) in str(e.value) and fragment in str(e.value)


@pytest.mark.parametrize("change, fragment", [
    ({"ukf": [1, 2]}, "'ukf' must be an object"),  # was AttributeError
    ({"matching": "strict"}, "'matching' must be an object"),  # was AttributeError
    ({"ukf": {"R_los": [0.01, True, 0.01]}}, "ukf.R_los"),  # true was read as 1.0
    ({"ukf": {"R_los": {"a": 1, "b": 2, "c": 3}}}, "ukf.R_los"),  # was the keys, as text
    ({"head_width_m": True}, "head_width_m"),  # was 1.0
    ({"tag_height_m": "1.17"}, "tag_height_m"),  # a string, not a JSON number
    ({"matching": {"c_th": False}}, "matching.c_th"),  # was an error about 0.0
    ({"version": True}, "version"),  # True == 1
    ({"error_model": {"white_sd_m": True}}, "error_model.white_sd_m"),
    ({"anchor": {"position_m": ["0", "1", "2"], "rotation": CALIB["anchor"]["rotation"]}},
     "anchor.position_m"),  # numpy read the strings as numbers
    ({"camera": {**CAM, "K": [[True, 0, 480], [0, 757, 273], [0, 0, 1]]}}, "'K'"),
    ({"camera": {**CAM, "t": ["0.05", "1.2", "6.5"]}}, "'t'"),
])
def test_regression_calibration_structure(fuzz_dir, change, fragment):
    p = fuzz_dir / "calibration.json"
    p.write_text(json.dumps({**CALIB, **change}))
    with pytest.raises(InputFileError) as e:
        Calibration.from_json(p)
    assert str(p) in str(e.value) and fragment in str(e.value)


@pytest.mark.parametrize("change, fragment", [
    ({"K": [[757, 0, 480], [0, "757", 273], [0, 0, 1]]}, "'K'"),  # was read as 757
    ({"image_size": [True, 540]}, "'image_size'"),  # was a 1-pixel-wide image
    ({"dist": [0, 0, 0, 0, 10**400]}, "finite"),  # was OverflowError
])
def test_regression_camera_structure(fuzz_dir, change, fragment):
    p = fuzz_dir / "camera.json"
    p.write_text(json.dumps({**CAM, **change}))
    with pytest.raises(InputFileError) as e:
        read_camera(p)
    assert str(p) in str(e.value) and fragment in str(e.value)


# ------------------------------------------------ a file cut short (bugs a and b of #27)


def test_a_last_line_without_a_line_end_is_read_as_it_stands(fuzz_dir):
    """The spec asks for no line end after the last row (RFC 4180: optional), so a file
    whose last line has none is valid; a cut inside its last field that leaves a number
    (82.7185 -> 82.7) cannot be told from that number and is read as exactly it."""
    text = CSV_SAMPLES["uwb.csv"][1].rstrip("\n")
    u = UwbReadings.from_csv(_csv(fuzz_dir, "uwb.csv", text))
    assert u.features["cir_peak"][-1] == 82.7185
    u = UwbReadings.from_csv(_csv(fuzz_dir, "uwb.csv", text[:-3]))
    assert u.features["cir_peak"][-1] == 82.7 and len(u) == 5


@pytest.mark.parametrize("keep", [1, 5, 12, 20, 30])
def test_a_row_with_fewer_fields_than_the_header_is_refused(fuzz_dir, keep):
    """A last row cut short (the file written in part) has fewer fields than the header:
    refused, naming its line and, without a line end after it, the likely cause."""
    text = CSV_SAMPLES["uwb.csv"][1]
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    cut = text[: len(text) - len(last) - 1 + keep]
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(_csv(fuzz_dir, "uwb.csv", cut))
    assert e.value.line == 6 and "fields, header has 9" in str(e.value)
    assert "cut short" in str(e.value)
    # the same row in the middle of the file: the line, no guess at the cause
    lines = text.split("\n")
    lines[2] = lines[2][:keep]
    with pytest.raises(InputFileError) as e:
        UwbReadings.from_csv(_csv(fuzz_dir, "uwb.csv", "\n".join(lines)))
    assert e.value.line == 3 and "header has 9" in str(e.value)
    assert "cut short" not in str(e.value)
