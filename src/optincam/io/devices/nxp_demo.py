"""``nxp-demo``: the console log of an NXP UWB IoT SDK demo (e.g. demo_ranging_controller).

Source: the SDK's demo readmes (``uwbiot-top/demos/SR1XX/demo_ranging_controlee/
readme.rst``, "Log (Success)", in the GitHub copy ``L-Red/UWBIOT_SR150_LiamRoth``) show
the HAL's log of every UCI packet the host receives::

    TMLUWB  :RX < :RECV                :62000055 2B010000 01000000 00C80000 ... D0

i.e. ``<module> :RX < :RECV <spaces> :<packet as hex, in groups of 4 bytes>`` (the module
is ``TMLUWB`` or, in some builds, ``HALUCI``). These packets are decoded exactly as
``fira-uci`` hex lines (see :mod:`optincam.io.devices.fira_uci`: SESSION_INFO_NTF two-way
measurements; NXP's vendor bytes after the measurements, e.g. per-antenna PDoA, skipped).

The human-readable lines the demos also print (``PrintUtility.c``, ``printRangingData``:
``TWR[0].distance : 123``, ``TWR[0].aoa_azimuth: 12.64``) are *not* read: they print a
Q9.7 angle as ``%d.%d`` of its integer part and its raw 7-bit fraction (``TO_Q_9_7``),
which is not a decimal number (12.64 there means 12 + 64/128 = 12.5 degrees); the hex of
the same notification is exact. So the log must have the HAL's RX lines (the SDK's
default log level prints them). A line whose hex the logger elided (``..``) is an error,
not a skipped packet. Where a log has both ``TMLUWB`` and ``HALUCI`` RX lines (the same
packets logged twice) only the ``TMLUWB`` ones are read.

Time: the sensor time of ``fira-uci`` (sequence number times ranging interval); a host
timestamp the capture tool wrote at the start of the line (seconds, ISO 8601 or time of
day) is the host time. Every other line (TX > :SEND, APP :INFO ...) is skipped.
"""

from __future__ import annotations

import re
from pathlib import Path

from optincam.io.devices import fira_uci
from optincam.io.devices.common import (
    NAN,
    Measurement,
    ReadOptions,
    decode_text,
    fail,
    parse_host_time,
    text_lines,
)

__all__ = ["parse_text", "read", "rx_line"]

_RX = re.compile(r"^(?P<pre>.*?)\b(?P<mod>TMLUWB|HALUCI)\s*:\s*RX\s*<\s*:\s*RECV\s*:"
                 r"(?P<hex>.*)$")


def rx_line(line: str) -> tuple[str, str] | None:
    """(module, packet hex) of a HAL RX line (``TMLUWB :RX < :RECV :62...``), else None."""
    m = _RX.match(line)
    return None if m is None else (m.group("mod"), m.group("hex").strip())


def read(path: str | Path, options: ReadOptions | None = None) -> list[Measurement]:
    """The measurements of an NXP demo log (see the module doc)."""
    path = Path(path)
    return parse_text(path, decode_text(path, path.read_bytes()), options)


def parse_text(path: Path, text: str, options: ReadOptions | None = None
               ) -> list[Measurement]:
    """The measurements of NXP demo log text; ``path`` names it in errors.

    What :func:`read` does after decoding the file (``optincam live`` parses the lines
    of a serial port with it).
    """
    options = options or ReadOptions()
    lines = text_lines(text)
    hits = [(i, m) for i, line in enumerate(lines, start=1) if (m := _RX.match(line))]
    if any(m.group("mod") == "TMLUWB" for _, m in hits):
        hits = [(i, m) for i, m in hits if m.group("mod") == "TMLUWB"]
    items = []
    for i, m in hits:
        hexpart = m.group("hex").strip()
        if ".." in hexpart:
            raise fail(path, "the log elided part of this packet ('..'): its measurements "
                       "cannot be decoded", i)
        pre = m.group("pre").strip()
        host_t = NAN
        if pre:
            t = parse_host_time(pre)
            if t is not None:
                host_t = t
        items.append(fira_uci.hex_line_packet(path, hexpart, i, host_t))
    return fira_uci.decode_packets(path, fira_uci.join_segments(path, items), options)
