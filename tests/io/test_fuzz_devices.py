"""Fuzzing the UWB device readers (issue 27, item 2: ``optincam.io.devices``).

Each format's valid sample (the hand-built fixtures of ``test_devices.py`` and
``test_devices_text.py``) is damaged at random: bytes flipped, inserted or deleted, the
file cut at any point, UCI packets split into segments or merged, huge lengths in their
headers, measurement counts that do not match, numeric fields set to any value, non-UTF-8
bytes and very long lines in the text logs, lines duplicated, joined or dropped, empty
files; UCI streams are also built from random but well-formed-looking packets, and the
mapping file gets wrong JSON. A reader either reads the file or raises
:class:`InputFileError` naming the file (and a byte offset for a binary stream, a line
for a text log); nothing else escapes, nothing hangs (hypothesis' deadline), and what it
reads is what the bytes say: every range, angle and time it returns equals an
independent, strict decoding of the damaged input written here (``uci_oracle``,
``qorvo_oracle``, ``mapping_oracle``).

The crashes and silently wrong values the fuzzing found are kept below as explicit
regression tests (``test_regression_*``).
"""

from __future__ import annotations

import copy
import json
import math
import re
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from optincam.io import InputFileError
from optincam.io.devices import ReadOptions, read_device, to_readings

FUZZ = settings(max_examples=100, deadline=2000, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])

# ------------------------------------------------- valid samples (test_devices*.py)

NTF_HEAD = "0A000000" "2A000000" "00" "C8000000" "01" "00" "00" "0000000000000000" "02"
MEAS_OK = "0100" "00" "00" "7B00" "800C" "5A" "00FB" "50" "4001" "40" "0000" "00" "03" "7C" \
    + "00" * 11
MEAS_TIMEOUT = "0200" "21" "FF" "FFFF" + "00" * 14 + "00" * 11
VENDOR = "DEADBE"
NTF = bytes.fromhex("6200005A" + NTF_HEAD + MEAS_OK + MEAS_TIMEOUT + VENDOR)
STATUS_NTF = bytes.fromhex("6001000101")
DATA_PKT = bytes.fromhex("02000300AABBCC")
EXT_NTF = bytes.fromhex(f"620000{25 + 31:02X}" + NTF_HEAD[:-20] + "01" + "00" * 8 + "01"
                        + "0102030405060708" "00" "01" "C800" "0000" "00" "0000" "00"
                        "0000" "00" "0000" "00" "00" "00" + "00" * 5)
_P = NTF[4:]
SEGMENTED = bytes([0x72, 0, 0, 40]) + _P[:40] + bytes([0x62, 0, 0, 50]) + _P[40:]
UCI_BINARY = STATUS_NTF + DATA_PKT + NTF + EXT_NTF
UCI_HEX = ("# captured by hand\n\n"
           f"12.000 {STATUS_NTF.hex()}\n"
           f"100.5,{' '.join(NTF.hex().upper()[i:i + 8] for i in range(0, 2 * len(NTF), 8))}\n"
           f"{EXT_NTF.hex()}\n").encode()


def _nxp_line(pkt: bytes, module: str = "TMLUWB") -> str:
    h = pkt.hex().upper()
    return f"{module}  :RX < :RECV                :" + " ".join(
        h[i:i + 8] for i in range(0, len(h), 8))


NXP_LOG = "\n".join([
    "APP     :INFO :Starting demo",
    "TMLUWB  :TX > :SEND                :22000004 2A000000",
    _nxp_line(bytes.fromhex("4200000100")),
    "APP     :INFO :TWR[0].distance        : 999",
    _nxp_line(NTF), _nxp_line(NTF, "HALUCI"),
    "12.5 " + _nxp_line(EXT_NTF),
    "UCICORE :WARN :Retrying last failed command"]).encode()

PARAMS = ("FiRa Session Parameters: {\r\nSESSION_ID: 42,\r\nCHANNEL_NUMBER: 9,\r\n"
          "RANGING_DURATION [ms]: 200,\r\nSLOTS_PER_RR: 25\r\n}\r\nok\r\n")
NTF_TWO = ('SESSION_INFO_NTF: {session_handle=1, sequence_number=39, block_index=40, '
           'n_measurements=2\r\n\r [mac_address=0x0001, status="SUCCESS", distance[cm]=71, '
           'loc_az_pdoa=-3.51, loc_az=12.30, loc_el_pdoa=1.02, loc_el=-4.10, rmt_az=5.00, '
           'RSSI[dBm]=-62.5];\r\n\r [mac_address=0x000a, status="RX_TIMEOUT"]}\r\n')
NTF_ONE = ('SESSION_INFO_NTF: {session_handle=1, sequence_number=40, block_index=41, '
           'n_measurements=1 [mac_address=0x0001, status="SUCCESS", distance[cm]=250]}\r\n')
QSTATUS = 'SESSION_STATUS_NTF: {state="ACTIVE", reason="State change"}\r\n'
QORVO_LOG = (PARAMS + QSTATUS + NTF_TWO + "1712.25 " + NTF_ONE).encode()

MAPPING = {"columns": {"mac": "tag_id", "dist_cm": "range_m", "az": "azimuth_deg",
                       "el": "elevation_deg", "st": "status", "rssi": "rssi_dbm"},
           "scale": {"dist_cm": 0.01}, "sensor_time": {"column": "ts", "unit": "ms"},
           "ok_status": ["SUCCESS"]}
MAP_CSV = (b"ts,mac,dist_cm,az,el,st,rssi,ignored\n"
           b"1000,A,150,10,-5,SUCCESS,-70,x\n"
           b"1100,B,,,,RX_TIMEOUT,,y\n"
           b"1200,A,160,,,success,-71,z\n"
           b"1300,B,0,0,0,33,,w\n")
MAP_JSONL = "".join(json.dumps(r) + "\n" for r in [
    {"ts": 1000, "mac": "A", "dist_cm": 150, "az": 10.5, "el": -5, "st": "SUCCESS",
     "rssi": -70},
    {"ts": 1100, "mac": "B", "dist_cm": None, "az": None, "el": None, "st": "RX_TIMEOUT",
     "rssi": None},
    {"ts": 1200.5, "mac": "A", "dist_cm": 160, "az": None, "el": None, "st": "SUCCESS",
     "rssi": -71}]).encode()


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz_devices")
    (d / "m.json").write_text(json.dumps(MAPPING))
    return d


# ---------------------------------------------------------------------- the oracles

_DEC = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?")
_SPECIAL = re.compile(r"[+-]?nan", re.IGNORECASE)
_ISO = re.compile(r"[0-9]{4}-[0-9]{2}-[0-9]{2}([T ][0-9:.]+)?(Z|[+-][0-9:]+)?|"
                  r"[0-9]{2}:[0-9]{2}(:[0-9]{2}(\.[0-9]+)?)?")
OTHER = object()  # a value the oracle does not decode (an ISO time): not compared
BAD = object()  # text that spells no number: a reader must not return a value for it


def strict_number(s: str, special: bool = False) -> float | None:
    """The number ``s`` spells in plain ASCII decimal (or nan, with ``special``), else
    None (also for a number beyond float's range: not one a device measured)."""
    s = s.strip(" \t")
    if _DEC.fullmatch(s) or (special and _SPECIAL.fullmatch(s)):
        return None if math.isinf(float(s)) else float(s)
    return None


def host_time(s: str) -> object:
    """A logged host time: seconds, OTHER (an ISO 8601 / time-of-day form), or None."""
    s = s.strip().strip("[]")
    v = strict_number(s)
    if v is not None:
        return v if math.isfinite(v) else None
    return OTHER if _ISO.fullmatch(s) else None


class Undecodable(Exception):
    """The oracle finds the input malformed: a reader must not return values for it."""


def _u(b: bytes, signed: bool = False) -> int:
    return int.from_bytes(b, "little", signed=signed)


def _uci_packets(stream: list[tuple[bytes, object]]) -> list[tuple[bytes, object]]:
    """(payload, host time) of each joined SESSION_INFO_NTF of a list of raw packets
    (each whole: one hex line), or of one binary stream (``stream`` of one item, None)."""
    raw: list[tuple[int, int, int, int, bytes, object]] = []
    for data, t in stream:
        o = 0
        while o < len(data):
            if len(data) - o < 4:
                raise Undecodable("header")
            b0 = data[o]
            mt, pbf = b0 >> 5, (b0 >> 4) & 1
            if mt > 5:
                raise Undecodable("mt")
            n = _u(data[o + 2:o + 4]) if mt == 0 else data[o + 3]
            oid = 0 if mt == 0 else data[o + 1] & 0x3F
            if o + 4 + n > len(data):
                raise Undecodable("length")
            raw.append((mt, b0 & 0x0F, oid, pbf, data[o + 4:o + 4 + n], t))
            o += 4 + n
            if t is not None and o != len(data):
                raise Undecodable("a hex line of more than one packet")
    out, pending = [], {}
    for mt, gid, oid, pbf, payload, t in raw:
        key = (mt, gid, oid)
        if key in pending:
            first, t = pending.pop(key)
            payload = first + payload
        if pbf:
            pending[key] = (payload, t)
        elif key == (3, 2, 0):
            out.append((payload, t))
    if pending:
        raise Undecodable("segment")
    return out


def uci_oracle(stream: list[tuple[bytes, object]]) -> list[tuple]:
    """(tag, status code, range m, azimuth deg, elevation deg, sensor s, host s) of each
    two-way measurement, decoded from the layout of ``fira_uci``'s module doc."""
    rows, clock = [], {}
    for pl, host in _uci_packets(stream):
        if len(pl) < 25:
            raise Undecodable("ntf header")
        if pl[13] != 1:
            continue
        if pl[15] not in (0, 1):
            raise Undecodable("mac indicator")
        na, count = (2, 8)[pl[15]], pl[24]
        if len(pl) < 25 + 31 * count:
            raise Undecodable("count")
        seq, session, interval = _u(pl[0:4]), _u(pl[4:8]), _u(pl[9:13])
        if interval == 0:
            t = math.nan
        elif session in clock and not math.isnan(clock[session][1]):
            t = clock[session][1] + (seq - clock[session][0]) * interval / 1000.0
        else:
            t = seq * interval / 1000.0
        clock[session] = (seq, t)
        for i in range(count):
            m = pl[25 + 31 * i:56 + 31 * i]
            tag = f"0x{_u(m[:na]):0{2 * na}X}"
            f = m[na:]
            ok = f[0] == 0
            rng = _u(f[2:4]) / 100.0 if ok else math.nan
            az = _u(f[4:6], True) / 128.0 if ok and f[6] else math.nan
            el = _u(f[7:9], True) / 128.0 if ok and f[9] else math.nan
            rows.append((tag, f[0], rng, az, el, t, host))
    return rows


def uci_hex_stream(text: str) -> list[tuple[bytes, object]]:
    """The hex lines of a ``fira-uci`` text file as (packet, host time)."""
    out = []
    for line in text.split("\n"):
        s = line.split("#")[0].strip()
        if not s:
            continue
        t: object = math.nan
        head = re.match(r"([^\s,]*[.:][^\s,]*)[\s,]+", s)
        if head:
            t = host_time(head.group(1))
            if t is None:
                raise Undecodable("host time")
            s = s[head.end():]
        out.append((_hex(s), t))
    return out


def _hex(s: str) -> bytes:
    if not re.fullmatch(r"[0-9A-Fa-f \t\r\f\v]*", s):
        raise Undecodable("not hex")
    digits = re.sub(r"[ \t\r\f\v]", "", s)
    if len(digits) % 2:
        raise Undecodable("odd")
    return bytes.fromhex(digits)


def nxp_stream(text: str) -> list[tuple[bytes, object]]:
    """The HAL RX lines of an NXP demo log as (packet, host time)."""
    hits = []
    for line in text.split("\n"):
        m = re.match(r"(.*?)\b(TMLUWB|HALUCI)\s*:\s*RX\s*<\s*:\s*RECV\s*:(.*)$", line.rstrip("\r"))
        if m:
            hits.append(m)
    if any(m.group(2) == "TMLUWB" for m in hits):
        hits = [m for m in hits if m.group(2) == "TMLUWB"]
    out = []
    for m in hits:
        t = host_time(m.group(1)) if m.group(1).strip() else math.nan
        hexpart = m.group(3).strip()
        if re.match(r"[^\s,]*[.:][^\s,]*[\s,]", hexpart):
            return [(b"", OTHER)]  # a time inside the hex part: not decoded here
        out.append((_hex(hexpart), math.nan if t is None else t))
    return out


_QMEAS = re.compile(r"\[\s*mac_address=\s*(0x[0-9A-Fa-f]+)((?:[^\[\]]|\[[^\[\]]*\])*)\]")


def qorvo_oracle(text: str, block_ms: float) -> list[tuple]:
    """(line, tag, ok, range m, azimuth, elevation, sensor s) of each measurement bracket
    of a Qorvo CLI log (inside or outside a record: the reader's must be a subsequence)."""
    rows = []
    for m in _QMEAS.finditer(text):
        kv = {}
        for part in m.group(2).split(","):
            k, _, v = part.partition("=")
            kv[k.strip()] = v.strip()
        ok = kv.get("status") == '"SUCCESS"'

        def num(key: str, kv: dict = kv) -> object:
            if key not in kv:
                return math.nan
            v = strict_number(kv[key], special=True)
            return BAD if v is None else v

        # the block index of the record it is in: the last notification header before it
        blocks = re.findall(r"SESSION_INFO_NTF:\s*\{\s*session_handle=[0-9]+,\s*"
                            r"sequence_number=[0-9]+,\s*block_index=([0-9]+)", text[:m.start()])
        t = int(blocks[-1]) * block_ms / 1000.0 if blocks and len(blocks[-1]) < 300 else BAD
        rng = num("distance[cm]")
        rows.append((text.count("\n", 0, m.start()) + 1, f"0x{int(m.group(1), 16):04X}", ok,
                     (rng / 100.0 if rng is not BAD else BAD) if ok else math.nan,
                     num("loc_az") if ok else math.nan, num("loc_el") if ok else math.nan, t))
    return rows


def mapping_oracle(text: str, jsonl: bool) -> list[tuple]:
    """(line, tag, ok, range m, azimuth, elevation, sensor s) of each row of a log in
    MAPPING's layout."""
    rows = []
    lines = re.split(r"\r\n|\r|\n", text)
    if jsonl:
        for i, line in enumerate(lines, start=1):
            if line.strip():
                d = json.loads(line)
                rows.append((i, d))
    else:
        if any('"' in s for s in lines):
            raise Undecodable("quotes: csv's business")
        header = [h.strip() for h in lines[0].rstrip("\r").split(",")]
        for i, line in enumerate(lines[1:], start=2):
            cells = line.rstrip("\r").split(",")
            if any(c.strip() for c in cells):
                rows.append((i, dict(zip(header, cells, strict=False))))
    out = []
    for i, r in rows:
        def num(key: str, r: dict = r) -> object:
            v = r.get(key)
            if v is None or (isinstance(v, str) and not v.strip()):
                return math.nan
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                return float(v) if abs(v) < 1e308 else BAD
            x = strict_number(v, special=True) if isinstance(v, str) else None
            return BAD if x is None else x

        ok = str(r.get("st")).strip().lower() == "success"
        rng = num("dist_cm")
        out.append((i, str(r.get("mac")).strip(), ok,
                    rng * 0.01 if ok and rng is not BAD else (BAD if ok else math.nan),
                    num("az"), num("el"), num("ts")))
    return out


def same(a: object, b: object) -> bool:
    if b is OTHER:
        return True
    if b is BAD:
        return False
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b)) or \
            math.isclose(a, b, rel_tol=1e-12, abs_tol=1e-12)
    return a == b


# ------------------------------------------------------------------- the checking


_WHOLE_FILE = ("no ranging measurements", "empty file", "mapping file")


def check_error(e: InputFileError, path: Path, data: bytes, binary: bool) -> None:
    """A clear message: the file, a byte offset in it (binary) or a line in it (text)."""
    assert e.path == path and str(path) in str(e) and e.problem.strip(), e
    if any(w in e.problem for w in _WHOLE_FILE):
        return
    if binary:
        m = re.match(r"byte offset ([0-9]+): ", e.problem)
        assert m and 0 <= int(m.group(1)) <= len(data) and e.line is None, e
    else:
        assert e.line is not None, e
        assert 1 <= e.line <= len(re.findall(rb"\r\n|\r|\n", data)) + 1, e


def read(fmt: str, path: Path, data: bytes, options: ReadOptions | None = None,
         binary: bool = False) -> list | None:
    """The measurements the reader returns for ``data`` (also checked by to_readings), or
    None after an InputFileError that names the file (and where in it)."""
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            ms = read_device(fmt, path, options)
    except InputFileError as e:
        check_error(e, path, data, binary)
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            to_readings(path, ms)
    except InputFileError as e:
        check_error(e, path, data, binary)
    return ms


def _is_text(data: bytes) -> bool:
    return all(32 <= c < 127 or c in (9, 10, 13) for c in data)


def check_uci(path: Path, data: bytes, nxp: bool = False) -> list | None:
    binary = not nxp and not (data and _is_text(data))
    ms = read("nxp-demo" if nxp else "fira-uci", path, data, binary=binary)
    if ms is None:
        return None
    try:
        if nxp:
            stream = nxp_stream(data.decode("utf-8"))
        else:
            stream = [(data, None)] if binary else uci_hex_stream(data.decode("ascii"))
        if any(t is OTHER for _, t in stream):
            return ms
        want = uci_oracle(stream)
    except Undecodable as e:
        raise AssertionError(f"read {len(ms)} measurement(s) from input the layout "
                             f"refuses ({e})") from None
    got = [(m.tag_id, int(m.info["status_code"]), m.range_m, m.azimuth_deg,
            m.elevation_deg, m.sensor_t_s, math.nan if binary else m.host_t_s) for m in ms]
    want = [w[:6] + (math.nan if w[6] is None else w[6],) for w in want]
    assert len(got) == len(want), (got, want)
    for g, w in zip(got, want, strict=True):
        assert all(same(a, b) for a, b in zip(g, w, strict=True)), (g, w)
    if binary:
        assert all(m.offset is not None and 0 <= m.offset < len(data) for m in ms)
    return ms


def check_qorvo(path: Path, data: bytes, block_ms: float | None) -> None:
    ms = read("qorvo-cli", path, data, ReadOptions(block_ms=block_ms))
    if ms is None:
        return
    want = qorvo_oracle(data.decode("utf-8"), block_ms or math.nan)
    got = [(m.line, m.tag_id, m.status == "ok", m.range_m, m.azimuth_deg, m.elevation_deg,
            m.sensor_t_s) for m in ms]
    k = 0  # every measurement read is a bracket of the text, in order, with its values
    for g in got:
        while k < len(want) and want[k][:2] != g[:2]:
            k += 1
        assert k < len(want), (g, want)
        w = want[k]
        if block_ms is None:
            w = w[:6] + (OTHER,)
        assert all(same(a, b) for a, b in zip(g, w, strict=True)), (g, w)
        k += 1


def check_mapping(path: Path, data: bytes, mapping: Path, jsonl: bool) -> None:
    ms = read("mapping", path, data, ReadOptions(mapping=mapping))
    if ms is None:
        return
    try:
        want = mapping_oracle(data.decode("utf-8"), jsonl)
    except Undecodable:
        return
    got = [(m.line, m.tag_id, m.status == "ok", m.range_m, m.azimuth_deg, m.elevation_deg,
            m.sensor_t_s * 1000.0) for m in ms]
    assert len(got) == len(want), (got, want)
    for g, w in zip(got, want, strict=True):
        assert all(same(a, b) for a, b in zip(g, w, strict=True)), (g, w)


# -------------------------------------------------------------------- the mutations

NASTY_BYTES = [b"\n", b"\r", b"\r\n", b"\xff", b"\xc3", b"\x00", b"\xef\xbb\xbf", b"_",
               "١".encode(), "\u2028".encode(), b"\x0c", b"\x85", b" ", b",", b".", b":",
               b"[", b"]", b"{", b"}", b"=", b"-", b"nan", b"inf", b"e999", b"9" * 400,
               b"1" * 5000, b"x" * 200000, b'"', b"#"]
NASTY_NUMBERS = ["", "-1", "1e999", "-1e999", "nan", "inf", "1_0", "١٢", "8", "9" * 30,
                 "9" * 400, "1" * 5000, "0x10", "1.5.2", "+3", ".5", "1e-400", "abc",
                 "65535", "-32768", "4294967295"]


@st.composite
def byte_mutation(draw, base: bytes, nasty: bool = True) -> bytes:
    """One damage to the bytes of a file."""
    n = len(base)
    how = draw(st.sampled_from(["flip", "bit", "truncate", "delete", "insert", "binary",
                                "dup"]))
    if n == 0:
        how = "binary"
    pos = draw(st.integers(0, n - 1 if how in ("flip", "bit") else n))
    if how == "flip":
        return base[:pos] + bytes([draw(st.integers(0, 255))]) + base[pos + 1:]
    if how == "bit":
        return base[:pos] + bytes([base[pos] ^ (1 << draw(st.integers(0, 7)))]) + base[pos + 1:]
    if how == "truncate":
        return base[:pos]
    if how == "delete":
        return base[:pos] + base[pos + draw(st.integers(1, 40)):]
    if how == "dup":
        return base[:pos] + base[pos:pos + draw(st.integers(1, 40))] + base[pos:]
    if how == "insert" and nasty:
        return base[:pos] + draw(st.sampled_from(NASTY_BYTES)) + base[pos:]
    return base[:pos] + draw(st.binary(min_size=1, max_size=6)) + base[pos:]


def _packets(data: bytes) -> list[bytes]:
    out, o = [], 0
    while o + 4 <= len(data):
        n = _u(data[o + 2:o + 4]) if data[o] >> 5 == 0 else data[o + 3]
        out.append(data[o:o + 4 + n])
        o += 4 + n
    return out


@st.composite
def packet_mutation(draw, pkts: list[bytes]) -> list[bytes]:
    """One change to a list of UCI packets: split into segments, merged, a huge or wrong
    length, a count that does not match, a numeric field set to any value, dropped,
    duplicated or reordered."""
    pkts = list(pkts)
    i = draw(st.integers(0, len(pkts) - 1))
    p = pkts[i]
    how = draw(st.sampled_from(["split", "merge", "length", "count", "field", "field",
                                "drop", "dup", "swap", "pbf"]))
    if how == "split" and p[0] >> 5 and len(p) > 5:
        k = draw(st.integers(0, len(p) - 4))
        pkts[i:i + 1] = [bytes([p[0] | 0x10, p[1], p[2], k]) + p[4:4 + k],
                         bytes([p[0], p[1], p[2], len(p) - 4 - k]) + p[4 + k:]]
    elif how == "merge" and i + 1 < len(pkts) and p[0] >> 5:
        q = pkts[i + 1]
        body = p[4:] + q[4:]
        pkts[i:i + 2] = [bytes([p[0], p[1], p[2], len(body) & 0xFF]) + body]
    elif how == "length":
        n = draw(st.sampled_from([0, 1, 24, 25, 0xFF, 0xFE, len(p) - 5, len(p) - 3]))
        pkts[i] = p[:3] + bytes([n & 0xFF]) + p[4:] if p[0] >> 5 else \
            p[:2] + (0xFFFF if n == 0xFF else n & 0xFFFF).to_bytes(2, "little") + p[4:]
    elif how == "count" and len(p) >= 29:
        pkts[i] = p[:28] + bytes([draw(st.integers(0, 255))]) + p[29:]
    elif how == "field" and len(p) > 29:
        # a byte or a u16/i16 of the measurements (status, distance, angles, foms, mac)
        k = draw(st.integers(29, len(p) - 1))
        w = draw(st.sampled_from([1, 2]))
        v = draw(st.integers(0, 256 ** w - 1)).to_bytes(w, "little")
        pkts[i] = p[:k] + v + p[k + w:]
        pkts[i] = pkts[i][:len(p)]
    elif how == "drop" and len(pkts) > 1:
        del pkts[i]
    elif how == "dup":
        pkts.insert(i, p)
    elif how == "swap" and i + 1 < len(pkts):
        pkts[i], pkts[i + 1] = pkts[i + 1], pkts[i]
    elif how == "pbf":
        pkts[i] = bytes([p[0] ^ 0x10]) + p[1:]
    return pkts


MEAS_FIELD = st.binary(min_size=31, max_size=31)


@st.composite
def random_ntf(draw) -> bytes:
    """A SESSION_INFO_NTF with random header fields and measurements: counts, lengths and
    MAC address indicators that do or do not agree."""
    n = draw(st.integers(0, 4))
    head = (draw(st.integers(0, 2**32 - 1)).to_bytes(4, "little")
            + draw(st.sampled_from([0, 1, 2**32 - 1])).to_bytes(4, "little") + b"\x00"
            + draw(st.sampled_from([0, 1, 200, 2**32 - 1])).to_bytes(4, "little")
            + bytes([draw(st.sampled_from([1, 1, 1, 0, 2])), 0,
                     draw(st.sampled_from([0, 0, 1, 1, 2, 255]))]) + b"\x00" * 8
            + bytes([draw(st.sampled_from([n, n, draw(st.integers(0, 255))]))]))
    body = head + b"".join(draw(MEAS_FIELD) for _ in range(n)) \
        + draw(st.binary(max_size=6))
    length = draw(st.sampled_from([len(body) & 0xFF] * 3 + [0xFF, 0]))
    return bytes([0x62 | draw(st.sampled_from([0, 0, 0, 0x10])), 0, 0, length]) + body


OTHER_PACKET = st.builds(lambda b0, b1, body: bytes([b0, b1, 0, len(body)]) + body,
                         st.integers(0, 255), st.integers(0, 255), st.binary(max_size=8))


def _hex_lines(pkts: list[bytes], times: bool) -> bytes:
    return "".join((f"{10 + i}.25 " if times else "") + p.hex() + "\n"
                   for i, p in enumerate(pkts)).encode()


@st.composite
def line_mutation(draw, base: bytes) -> bytes:
    """One change to a text log's lines: dropped, duplicated, joined, split, a number
    replaced, made very long, or the file emptied."""
    lines = base.split(b"\n")
    i = draw(st.integers(0, len(lines) - 1))
    how = draw(st.sampled_from(["drop", "dup", "join", "split", "number", "number",
                                "long", "empty"]))
    if how == "drop":
        del lines[i]
    elif how == "dup":
        lines.insert(i, lines[i])
    elif how == "join" and i + 1 < len(lines):
        lines[i:i + 2] = [lines[i] + lines[i + 1]]
    elif how == "split":
        k = draw(st.integers(0, len(lines[i])))
        lines[i:i + 1] = [lines[i][:k], lines[i][k:]]
    elif how == "number":
        nums = list(re.finditer(rb"-?[0-9]+(?:\.[0-9]+)?", lines[i]))
        if nums:
            m = draw(st.sampled_from(nums))
            new = draw(st.sampled_from(NASTY_NUMBERS) | st.integers(-10**6, 10**6).map(str)
                       | st.floats(-1e4, 1e4).map(lambda x: f"{x:.3f}")).encode()
            lines[i] = lines[i][:m.start()] + new + lines[i][m.end():]
    elif how == "long":
        lines[i] = lines[i] + b" " + b"9" * draw(st.sampled_from([5000, 200000]))
    else:
        return b""
    return b"\n".join(lines)


def damaged_text(base: bytes) -> st.SearchStrategy[bytes]:
    @st.composite
    def strat(draw) -> bytes:
        data = base
        for _ in range(draw(st.integers(1, 3))):
            data = draw(st.one_of(byte_mutation(data), line_mutation(data)))
        return data
    return strat()


# ------------------------------------------------------------------------- the fuzzing


def test_the_samples_are_valid(fuzz_dir):
    assert len(check_uci(fuzz_dir / "u.bin", UCI_BINARY)) == 3
    assert len(check_uci(fuzz_dir / "s.bin", SEGMENTED)) == 2
    assert len(check_uci(fuzz_dir / "u.hex", UCI_HEX)) == 3
    assert len(check_uci(fuzz_dir / "n.log", NXP_LOG, nxp=True)) == 3
    check_qorvo(fuzz_dir / "q.log", QORVO_LOG, 200.0)
    assert len(read_device("qorvo-cli", fuzz_dir / "q.log")) == 3
    for name, data in (("m.csv", MAP_CSV), ("m.jsonl", MAP_JSONL)):
        check_mapping(fuzz_dir / name, data, fuzz_dir / "m.json", name.endswith("jsonl"))
        assert len(read_device("mapping", fuzz_dir / name,
                               ReadOptions(mapping=fuzz_dir / "m.json"))) >= 3


@FUZZ
@given(data=st.data())
def test_fuzz_uci_binary_bytes(fuzz_dir, data):
    d = data.draw(st.sampled_from([UCI_BINARY, SEGMENTED, NTF]))
    for _ in range(data.draw(st.integers(1, 3))):
        d = data.draw(byte_mutation(d, nasty=False))
    check_uci(fuzz_dir / "u.bin", d)


@FUZZ
@given(data=st.data())
def test_fuzz_uci_binary_packets(fuzz_dir, data):
    pkts = _packets(data.draw(st.sampled_from([UCI_BINARY, SEGMENTED])))
    for _ in range(data.draw(st.integers(1, 3))):
        pkts = data.draw(packet_mutation(pkts))
    check_uci(fuzz_dir / "u.bin", b"".join(pkts))


@FUZZ
@given(pkts=st.lists(random_ntf() | OTHER_PACKET, max_size=4), as_hex=st.booleans())
def test_fuzz_uci_structured(fuzz_dir, pkts, as_hex):
    if as_hex:
        check_uci(fuzz_dir / "u.hex", _hex_lines(pkts, True))
    else:
        check_uci(fuzz_dir / "u.bin", b"".join(pkts))


@FUZZ
@given(data=st.data())
def test_fuzz_uci_hex_lines(fuzz_dir, data):
    if data.draw(st.booleans()):
        d = UCI_HEX
    else:
        pkts = _packets(UCI_BINARY)
        for _ in range(data.draw(st.integers(1, 2))):
            pkts = data.draw(packet_mutation(pkts))
        d = _hex_lines(pkts, data.draw(st.booleans()))
    check_uci(fuzz_dir / "u.hex", data.draw(damaged_text(d)))


@FUZZ
@given(data=st.data())
def test_fuzz_nxp_demo(fuzz_dir, data):
    check_uci(fuzz_dir / "n.log", data.draw(damaged_text(NXP_LOG)), nxp=True)


@FUZZ
@given(data=st.data(), block_ms=st.sampled_from([None, 200.0]))
def test_fuzz_qorvo_cli(fuzz_dir, data, block_ms):
    base = data.draw(st.sampled_from([QORVO_LOG, QORVO_LOG.replace(b"\r\n\r [", b" [")]))
    check_qorvo(fuzz_dir / "q.log", data.draw(damaged_text(base)), block_ms)


@FUZZ
@given(data=st.data(), jsonl=st.booleans())
def test_fuzz_mapping_log(fuzz_dir, data, jsonl):
    name = "m.jsonl" if jsonl else "m.csv"
    d = data.draw(damaged_text(MAP_JSONL if jsonl else MAP_CSV))
    check_mapping(fuzz_dir / name, d, fuzz_dir / "m.json", jsonl)


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**400, 10**400)
    | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=5)
    | st.sampled_from(["ms", "iso", "tag_id", "range_m", "ts", "mac", [], {}]),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner,
                                                                max_size=3),
    max_leaves=6)


def _paths(d: object, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(d, dict):
        for k, v in d.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _paths(v, (*prefix, i))
    return out


@FUZZ
@given(data=st.data())
def test_fuzz_mapping_file(fuzz_dir, data):
    d = copy.deepcopy(MAPPING)
    for _ in range(data.draw(st.integers(1, 3))):
        p = data.draw(st.sampled_from([p for p in _paths(d) if p] or [()]))
        if not p:
            break
        parent = d
        for k in p[:-1]:
            parent = parent[k]
        if data.draw(st.booleans()) and isinstance(parent, dict):
            del parent[p[-1]]
        else:
            parent[p[-1]] = copy.deepcopy(data.draw(JSON_VALUES))
    text = json.dumps(d).encode()
    if data.draw(st.booleans()):
        text = data.draw(byte_mutation(text))
    mp = fuzz_dir / "bad_mapping.json"
    mp.write_bytes(text)
    src = fuzz_dir / "m2.csv"
    src.write_bytes(MAP_CSV)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            read_device("mapping", src, ReadOptions(mapping=mp))
    except InputFileError as e:
        assert e.path in (mp, src) and str(e.path) in str(e), e
        if e.line is not None:
            lines = re.findall(rb"\r\n|\r|\n", text if e.path == mp else MAP_CSV)
            assert 1 <= e.line <= len(lines) + 1, e


# ------------------------------------------------------------ the regressions it found


def _read(fuzz_dir: Path, fmt: str, name: str, data: bytes,
          options: ReadOptions | None = None) -> list:
    p = fuzz_dir / name
    p.write_bytes(data)
    return read_device(fmt, p, options)


def _mapping(fuzz_dir: Path, **change: object) -> Path:
    p = fuzz_dir / "regression_mapping.json"
    p.write_text(json.dumps({**MAPPING, **change}))
    return p


@pytest.mark.parametrize("fmt, data, fragment", [
    ("fira-uci", f"1_2.000 {NTF.hex()}\n".encode(), "host time '1_2.000'"),
    ("qorvo-cli", ("1_712.25 " + NTF_ONE).encode(), "not a host timestamp"),
])
def test_regression_a_host_time_with_a_digit_separator_is_refused(fuzz_dir, fmt, data,
                                                                 fragment):
    """float() reads '1_2.000' as 12.0: an inserted '_' changed the host time, silently."""
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, fmt, "h.log", data)
    assert e.value.line == 1 and fragment in str(e.value)
    (m, _) = _read(fuzz_dir, "nxp-demo", "n.log", b"1_2.5 " + _nxp_line(NTF).encode())
    assert math.isnan(m.host_t_s)  # an NXP line's prefix that is no time: no host time


@pytest.mark.parametrize("old, new", [
    ("block_index=41", "block_index=" + "1" * 5000),  # was ValueError (int digits limit)
    ("n_measurements=1", "n_measurements=" + "1" * 5000),  # was ValueError
    ("block_index=41", "block_index=" + "9" * 400),  # was OverflowError (block x ms)
    ("sequence_number=40", "sequence_number=" + "9" * 400),  # was OverflowError
])
def test_regression_qorvo_huge_header_numbers(fuzz_dir, old, new):
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "qorvo-cli", "q.log", NTF_ONE.replace(old, new).encode(),
              ReadOptions(block_ms=200))
    assert e.value.line == 1 and "more than 10 digits" in str(e.value)


@pytest.mark.parametrize("old, new, fragment", [
    ("distance[cm]=250", "distance[cm]=2_50", "'2_50' is not a number"),  # was 2.5 m
    ("distance[cm]=250", "distance[cm]=２50", "is not a number"),  # was 2.5 m
    ("=250]", "=250, loc_az=inf]", "'inf' is not a number"),  # was an infinite azimuth
    ("=250]", "=250, loc_el=1e999]", "'1e999' is not finite"),  # was inf
])
def test_regression_qorvo_numbers_are_plain_decimals(fuzz_dir, old, new, fragment):
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "qorvo-cli", "q.log", NTF_ONE.replace(old, new).encode())
    assert e.value.line == 1 and fragment in str(e.value)


def test_regression_qorvo_duration_beyond_float_is_refused(fuzz_dir):
    """RANGING_DURATION of 400 digits was read as inf ms: every sensor time infinite."""
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "qorvo-cli", "q.log", PARAMS.replace(": 200", ": " + "9" * 400)
              .encode() + NTF_ONE.encode())
    assert e.value.line == 4 and "not finite" in str(e.value)


def test_regression_qorvo_two_records_run_together(fuzz_dir):
    """A lost '}' and line end between two notifications: the second's measurement was
    read as the first's, with the first's block index (sensor time 8.0 s, not 8.2 s)."""
    first = NTF_ONE.replace("n_measurements=1", "n_measurements=2").replace("]}\r\n", "] ")
    second = NTF_ONE.replace("block_index=41", "block_index=42")
    # n_measurements=2 and two brackets: before the fix it read, silently wrong
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "qorvo-cli", "q.log", (first + second).encode(),
              ReadOptions(block_ms=200))
    assert e.value.line == 1 and "runs into the next one" in str(e.value)
    damaged = first + second[len("SESSION_INFO_NTF: {s"):]  # the next head damaged too
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "qorvo-cli", "q.log", damaged.encode(), ReadOptions(block_ms=200))
    assert e.value.line == 1 and "between two measurements" in str(e.value)


@pytest.mark.parametrize("fmt", ["qorvo-cli", "nxp-demo"])
def test_regression_non_utf8_names_its_line(fuzz_dir, fmt):
    """Not UTF-8: the error named only a byte offset; a text log's error names the line."""
    data = (QORVO_LOG if fmt == "qorvo-cli" else NXP_LOG).replace(b"TWR", b"T\xffR") \
        .replace(b"SESSION_ID", b"SESSION_\xff")
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, fmt, "t.log", data)
    assert e.value.line == (2 if fmt == "qorvo-cli" else 4) and "UTF-8" in str(e.value)


def test_regression_a_unicode_separator_in_a_hex_line_is_refused(fuzz_dir):
    """U+2028 / U+0085 in an NXP hex packet were dropped as whitespace (regex \\s)."""
    for bad in ("\u2028", "\x85"):
        data = NXP_LOG.replace(b":42000001 00", f":4{bad}2000001 00".encode())
        with pytest.raises(InputFileError) as e:
            _read(fuzz_dir, "nxp-demo", "n.log", data)
        assert e.value.line == 3 and "not a hex digit" in str(e.value)


@pytest.mark.parametrize("data, line, fragment", [
    (MAP_CSV.replace(b"150", b"1\xff0"), 2, "UTF-8"),  # was UnicodeDecodeError
    (MAP_CSV.replace(b",x\n", b"," + b"x" * 200000 + b"\n"), 2,
     "field larger than field limit"),  # was _csv.Error
    (MAP_CSV.replace(b"150", b"1_50"), 2, "'1_50' is not a number"),  # was 150 cm
    (MAP_CSV.replace(b"150", "١٥٠".encode()), 2, "is not a number"),  # was 150 cm
    (MAP_CSV.replace(b"150", "150\u2028".encode()), 2, "is not a number"),  # was 150 cm
    (MAP_CSV.replace(b",10,", b",1e999,"), 2, "'1e999' is not finite"),  # was inf degrees
    # \f ended a line for str.splitlines: the error named line 4 of a 5-line file as 5
    (MAP_CSV.replace(b"SUCCESS,-70,x", b"SUCCESS,-70,x\x0c").replace(b"160", b"1x0"), 4,
     "'1x0' is not a number"),
])
def test_regression_mapping_csv(fuzz_dir, data, line, fragment):
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "mapping", "r.csv", data, ReadOptions(mapping=_mapping(fuzz_dir)))
    assert e.value.line == line and fragment in str(e.value), str(e.value)


@pytest.mark.parametrize("row, fragment", [
    (b'{"ts": 1, "mac": "A", "dist_cm": ' + b"1" * 5000 + b', "az": 0, "st": "SUCCESS"}',
     "not a JSON object"),  # was ValueError (int digits limit)
    (b'{"ts": 1, "mac": "A", "dist_cm": 1' + b"0" * 400 + b', "az": 0, "st": "SUCCESS"}',
     "not finite"),  # was OverflowError
    (b"[" * 100000, "not a JSON object"),  # was RecursionError
    (b'{"ts": 1, "mac": "A", "dist_cm": "1_50", "az": 0, "st": "SUCCESS"}', "not a number"),
    (b'{"ts": 1, "mac": "A", "dist_cm": 150, "az": 1e999, "st": "SUCCESS"}', "not finite"),
])
def test_regression_mapping_jsonl(fuzz_dir, row, fragment):
    mp = _mapping(fuzz_dir, columns={"mac": "tag_id", "dist_cm": "range_m",
                                     "az": "azimuth_deg", "st": "status"})
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "mapping", "r.jsonl", b'{"ts": 0, "mac": "A", "dist_cm": 1, '
              b'"az": 0, "st": "SUCCESS"}\n' + row + b"\n", ReadOptions(mapping=mp))
    assert e.value.line == 2 and fragment in str(e.value), str(e.value)


def test_regression_a_jsonl_line_is_not_split_at_u2028(fuzz_dir):
    """str.splitlines cut a JSON line at a raw U+2028 inside a string: a valid row was an
    'Unterminated string' error."""
    mp = _mapping(fuzz_dir, columns={"mac": "tag_id", "dist_cm": "range_m"})
    (m,) = _read(fuzz_dir, "mapping", "r.jsonl",
                 '{"ts": 5, "mac": "A\u2028B", "dist_cm": 150}\n'.encode(),
                 ReadOptions(mapping=mp))
    assert m.tag_id == "A\u2028B" and m.range_m == 150 * 0.01 and m.sensor_t_s == 0.005


@pytest.mark.parametrize("change, fragment", [
    ({"sensor_time": {"column": "ts", "unit": []}}, "'sensor_time' must be"),  # TypeError
    ({"scale": [1]}, "'scale' must map"),  # was AttributeError
    ({"scale": {"dist_cm": 10**400}}, "must be a number"),  # was OverflowError
    ({"scale": {"dist_cm": True}}, "must be a number"),  # was a factor of 1
])
def test_regression_mapping_file_structure(fuzz_dir, change, fragment):
    mp = _mapping(fuzz_dir, **change)
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "mapping", "r.csv", MAP_CSV, ReadOptions(mapping=mp))
    assert e.value.path == mp and fragment in str(e.value)


@pytest.mark.parametrize("text, fragment", [
    (json.dumps(MAPPING).encode().replace(b"SUCCESS", b"SUCC\xffESS"), "UTF-8"),
    (json.dumps(MAPPING).encode().replace(b"0.01", b"1" * 5000), "not JSON"),
    (b"[" * 100000, "not JSON"),
])
def test_regression_mapping_file_bytes(fuzz_dir, text, fragment):
    """Were UnicodeDecodeError, ValueError (int digits limit), RecursionError."""
    mp = fuzz_dir / "regression_mapping.json"
    mp.write_bytes(text)
    with pytest.raises(InputFileError) as e:
        _read(fuzz_dir, "mapping", "r.csv", MAP_CSV, ReadOptions(mapping=mp))
    assert e.value.path == mp and fragment in str(e.value)
