"""``qorvo-cli``: the text output of Qorvo's DWM3001CDK CLI firmware (INITF / RESPF).

Source: Qorvo DW3_QM33_SDK, ``Src/Apps/Src/fira/fira_app.c``, function
``fira_session_info_ntf_twr_cb`` (read in the GitHub copies ``eladc-git/UWB-DUZ_DW3_QM33``
and ``Edson-source/DW3_QM33_SDK``, same path). It prints, per ranging round::

    SESSION_INFO_NTF: {session_handle=1, sequence_number=39, block_index=39, n_measurements=2
     [mac_address=0x0001, status="SUCCESS", distance[cm]=71, loc_az_pdoa=-3.51, loc_az=12.30,
     loc_el_pdoa=1.02, loc_el=-4.10, rmt_az=5.00, rmt_el=2.00, RSSI[dBm]=-62.0];
     [mac_address=0x0002, status="RX_TIMEOUT"]}

(``\\r\\n\\r`` before each ``[``; a logger may also put it all on one line). Only a
``SUCCESS`` measurement has a distance; ``loc_az``/``loc_el`` (degrees) appear only where
the firmware's AoA figure of merit is above 0, ``RSSI[dBm]`` only where reported (the
firmware prints -raw/2 of the Q7.1 value). Statuses: SUCCESS, TX_FAILED, RX_TIMEOUT,
RX_PHY_DEC_FAILED, RX_PHY_TOA_FAILED, RX_PHY_STS_FAILED, RX_MAC_DEC_FAILED,
RX_MAC_IE_DEC_FAILED, RX_MAC_IE_MISSING, Unknown.

Written: ``tag_id`` = the printed ``mac_address`` (hex digits upper case, as
``fira-uci`` writes it); ``range_m`` = distance[cm] / 100;
``azimuth_deg`` = ``loc_az``, ``elevation_deg`` = ``loc_el`` (empty where not printed:
range-only); ``status`` = the status in lower case (``SUCCESS`` is ``ok``); feature
``rssi_dbm``. Not written (they would become features, and are not signal quality): the
PDoA values and the remote (tag-side) angles ``rmt_az``/``rmt_el``; they are kept in
``Measurement.info``. Other keys are ignored. The output has no NLoS flag and no FoM
values.

Sensor time: ``block_index`` times the ranging block duration, from ``--block-ms`` or
else from the ``RANGING_DURATION [ms]: N`` line of the ``FiRa Session Parameters`` block
the firmware prints at start. Host time: a timestamp the capture tool wrote before
``SESSION_INFO_NTF:`` on its line (seconds, ISO 8601, or time of day). Every other line
(session parameters, SESSION_STATUS_NTF, RANGE_DIAGNOSTICS_NTF, prompts) is skipped.
"""

from __future__ import annotations

import bisect
import math
import re
from pathlib import Path

from optincam.io.devices.common import (
    NAN,
    Measurement,
    ReadOptions,
    apply_aoa_mode,
    decode_text,
    fail,
    parse_host_time,
    text_lines,
)

__all__ = ["parse_text", "read"]

START = "SESSION_INFO_NTF:"
_HEAD = re.compile(r"^\s*\{\s*session_handle=([0-9]+),\s*sequence_number=([0-9]+),\s*"
                   r"block_index=([0-9]+),\s*n_measurements=([0-9]+)")
_MEAS = re.compile(r"\[\s*(mac_address=(?:[^\[\]]|\[[^\[\]]*\])*)\]")  # [cm], [dBm] inside
_DURATION = re.compile(r"RANGING_DURATION\s*\[ms\]\s*:\s*([0-9.]+)")
_FLOATS = {"distance[cm]": "distance_cm", "loc_az": "loc_az", "loc_el": "loc_el",
           "loc_az_pdoa": "loc_az_pdoa", "loc_el_pdoa": "loc_el_pdoa", "rmt_az": "rmt_az",
           "rmt_el": "rmt_el", "RSSI[dBm]": "rssi_dbm"}


#: A number as printf writes it (nan: not measured); not Python's float() syntax, which
#: also reads ``1_0`` as 10 and non-ASCII digits.
_NUMBER = re.compile(r"[+-]?(?:(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|nan)",
                     re.IGNORECASE)


def _number(path: Path, key: str, value: str, line: int) -> float:
    if not _NUMBER.fullmatch(value):
        raise fail(path, f"{key}={value!r:.40} is not a number", line)
    x = float(value)
    if math.isinf(x):
        raise fail(path, f"{key}={value!r:.40} is not finite", line)
    return x


def _measurement(path: Path, body: str, line: int, sensor_t: float, host_t: float,
                 options: ReadOptions) -> Measurement:
    fields: dict[str, str] = {}
    for part in body.split(","):
        if not part.strip():
            continue
        key, eq, value = part.partition("=")
        if not eq:
            raise fail(path, f"measurement field {part.strip()!r} is not key=value", line)
        fields[key.strip()] = value.strip()
    mac = fields.get("mac_address", "")
    if not re.fullmatch(r"0x[0-9A-Fa-f]+", mac):
        raise fail(path, f"measurement without a mac_address (got {mac!r})", line)
    status = fields.get("status", "").strip('"')
    if not status:
        raise fail(path, f"tag {mac}: measurement without a status", line)
    v = {name: _number(path, key, fields[key], line)
         for key, name in _FLOATS.items() if key in fields}
    ok = status == "SUCCESS"
    if ok and "distance_cm" not in v:
        raise fail(path, f"tag {mac}: status SUCCESS without distance[cm]", line)
    mac = f"0x{int(mac, 16):04X}"  # as fira-uci / nxp-demo write it: 0x000A, not 0x000a
    m = Measurement(tag_id=mac, status="ok" if ok else status.lower(),
                    range_m=v["distance_cm"] / 100.0 if ok else NAN,
                    azimuth_deg=v.get("loc_az", NAN) if ok else NAN,
                    elevation_deg=v.get("loc_el", NAN) if ok else NAN,
                    sensor_t_s=sensor_t, host_t_s=host_t,
                    features={"rssi_dbm": v.get("rssi_dbm", NAN)},
                    info={k: x for k, x in v.items() if k != "rssi_dbm"}, line=line)
    apply_aoa_mode(m, options.aoa)
    return m


def _record(path: Path, text: str, starts: list[int], lines: list[int], block_ms: float,
            host_t: float, options: ReadOptions) -> list[Measurement]:
    """The measurements of one ``{...}`` record (``text`` after ``SESSION_INFO_NTF:``)."""

    def line_at(pos: int) -> int:
        return lines[bisect.bisect_right(starts, pos) - 1]

    head = _HEAD.match(text)
    if head is None:
        raise fail(path, "SESSION_INFO_NTF without '{session_handle=.., sequence_number=.., "
                   "block_index=.., n_measurements=..'", lines[0])
    if "session_handle=" in text[head.end():]:  # "}" and line end lost between two
        raise fail(path, "SESSION_INFO_NTF runs into the next one (a second "
                   "'session_handle=' before its closing '}')", lines[0])
    if any(len(g) > 10 for g in head.groups()):  # the firmware prints u32 values
        raise fail(path, "SESSION_INFO_NTF: a header value of more than 10 digits (the "
                   "firmware prints 32-bit counters)", lines[0])
    session, seq, block, n = (int(g) for g in head.groups())
    sensor_t = block * block_ms / 1000.0 if block_ms == block_ms else NAN
    found = list(_MEAS.finditer(text, head.end()))
    for a, b in zip(found, found[1:], strict=False):
        between = text[a.end():b.start()]
        if between.strip(" \t\r\n;,"):  # e.g. the head of a next record, damaged
            raise fail(path, f"SESSION_INFO_NTF: {between.strip()[:40]!r} between two "
                       "measurements", line_at(a.end()))
    if len(found) != n:
        raise fail(path, f"SESSION_INFO_NTF says n_measurements={n} but holds {len(found)} "
                   "measurement(s)", lines[0])
    out = []
    for f in found:
        m = _measurement(path, f.group(1), line_at(f.start()), sensor_t, host_t, options)
        m.info.update(session=float(session), sequence_number=float(seq),
                      block_index=float(block))
        out.append(m)
    return out


def read(path: str | Path, options: ReadOptions | None = None) -> list[Measurement]:
    """The measurements of a ``qorvo-cli`` log (see the module doc)."""
    path = Path(path)
    return parse_text(path, decode_text(path, path.read_bytes()), options)


def parse_text(path: Path, text: str, options: ReadOptions | None = None
               ) -> list[Measurement]:
    """The measurements of ``qorvo-cli`` log text; ``path`` names it in errors.

    What :func:`read` does after decoding the file (``optincam live`` parses the lines
    of a serial port with it).
    """
    options = options or ReadOptions()
    lines = text_lines(text)  # a lone \r (the firmware's "\r\n\r [") ends no line
    block_ms = NAN if options.block_ms is None else float(options.block_ms)
    out: list[Measurement] = []
    rec: list[str] | None = None
    starts: list[int] = []
    where: list[int] = []
    host_t = NAN
    size = 0
    for i, line in enumerate(lines, start=1):
        if rec is None:
            d = _DURATION.search(line)
            if d and options.block_ms is None:
                block_ms = _number(path, "RANGING_DURATION [ms]", d.group(1), i)
            k = line.find(START)
            if k < 0:
                continue
            prefix = line[:k].strip()
            host_t = NAN
            if prefix:
                t = parse_host_time(prefix)
                if t is None:
                    raise fail(path, f"text before {START} ({prefix!r}) is not a host "
                               "timestamp (seconds, ISO 8601 or time of day)", i)
                host_t = t
            line = line[k + len(START):]
            rec, starts, where, size = [], [], [], 0
        elif START in line:
            raise fail(path, f"truncated SESSION_INFO_NTF: no closing '}}' before the next "
                       f"one on line {i}", where[0])
        rec.append(line)
        starts.append(size)
        where.append(i)
        size += len(line) + 1
        if line.rstrip().endswith("}"):
            out += _record(path, "\n".join(rec).rstrip()[:-1], starts, where, block_ms,
                           host_t, options)
            rec = None
    if rec is not None:
        raise fail(path, "truncated SESSION_INFO_NTF: the file ends before its closing '}'",
                   where[0])
    return out
