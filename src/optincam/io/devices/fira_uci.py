"""``fira-uci``: FiRa UCI ranging notifications (SESSION_INFO_NTF, a.k.a. RANGE_DATA_NTF).

Source of the layouts: the FiRa UCI Generic Specification as encoded by the Android UWB
stack, AOSP ``packages/modules/Uwb``, file ``src/rust/uwb_uci_packets/uci_packets.pdl``
(read in the GrapheneOS mirror ``GrapheneOS/platform_packages_modules_Uwb``, commit
1c704d72); units as the same stack's ``service/java/com/android/server/uwb/data/
UwbTwoWayMeasurement.java`` decodes them. All multi-byte fields are little endian.

Input, one of:

* **binary**: a stream of concatenated UCI packets, as read from the UWBS;
* **hex lines**: one packet per line, hex digits (spaces allowed), optionally preceded by
  the host receive time (seconds with a decimal point, or ISO 8601) and a space or comma:
  ``1712.250 62000038 01000000 ...``; blank lines and ``#`` comments are skipped.

The file is hex lines when it is all printable ASCII, else binary.

UCI packet header (4 bytes, ``UciControlPacketHal``): byte 0 = GID (bits 0-3), PBF (bit
4: more segments follow), MT (bits 5-7: 0 data, 1 command, 2 response, 3 notification);
byte 1 = OID (bits 0-5); byte 2 reserved; byte 3 = payload length. Data packets (MT 0)
carry a 16-bit length in bytes 2-3. Segments (PBF 1) are joined before decoding.

Decoded: notifications GID 2 / OID 0 (SESSION_INFO_NTF) with ranging measurement type
1 (TWO_WAY). Payload: sequence number u32, session token u32, RCR indicator u8, current
ranging interval u32 (ms), measurement type u8, reserved u8, MAC address indicator u8
(0 short, 1 extended), 8 bytes (HUS primary session id + reserved), measurement count
u8, then per measurement (31 bytes): MAC address (2 or 8 bytes), status u8, NLoS u8
(0 LoS, 1 NLoS, 0xFF unknown), distance u16 (cm), AoA azimuth i16 (Q9.7 degrees), its
FoM u8, AoA elevation i16 (Q9.7), its FoM u8, destination AoA azimuth i16 + FoM u8,
destination AoA elevation i16 + FoM u8, slot index u8, RSSI u8 (Q7.1, -dBm), reserved
(11 bytes short, 5 extended). Bytes after the last measurement are vendor data (e.g.
NXP's per-antenna PDoA): not decoded, skipped. Every other packet (responses, status
notifications, DL-TDoA, OWR-AoA, vendor groups) is skipped.

Written per measurement: ``tag_id`` = the MAC address as a little-endian integer,
``0x%04X`` (short) or ``0x%016X`` (extended); ``range_m`` = distance / 100; angles in
degrees = Q9.7 / 128, an angle whose FoM is 0 being "not measured" (empty); status 0x00
is ``ok``, anything else a failed row (0x1B, OK_NEGATIVE_DISTANCE_REPORT, too: ``uwb.csv``
holds no negative range); features ``nlos_flag``, ``aoa_azimuth_fom``,
``aoa_elevation_fom``, ``rssi_dbm`` (= -raw / 2; raw 0 is "not reported"). Sensor time:
the notification carries no timestamp, so ``sensor_t_s`` is the sequence number times the
current ranging interval (per session, accumulated where the interval changes): the
device's round clock, assuming the sequence number counts ranging rounds. Host time: the
hex line's timestamp where given. The destination AoA, slot index and session are kept
in ``Measurement.info`` only.
"""

from __future__ import annotations

import re
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from optincam.io.devices.common import (
    NAN,
    Measurement,
    ReadOptions,
    apply_aoa_mode,
    fail,
    parse_host_time,
    text_lines,
)

__all__ = ["Packet", "decode_packets", "hex_line_packet", "join_segments", "parse_hex_text",
           "read", "split_binary"]

MT_DATA, MT_NOTIFICATION = 0, 3
GID_SESSION_CONTROL, OID_SESSION_INFO = 2, 0
TWO_WAY = 1
HEADER_LEN = 25  # SESSION_INFO_NTF fields before the measurements, count included
MEAS_LEN = 31

#: UCI status codes (uci_packets.pdl, enum StatusCode) as ``uwb.csv`` status texts.
STATUS = {0x00: "ok", 0x1B: "ok_negative_distance", 0x20: "tx_failed", 0x21: "rx_timeout",
          0x22: "rx_phy_dec_failed", 0x23: "rx_phy_toa_failed", 0x24: "rx_phy_sts_failed",
          0x25: "rx_mac_dec_failed", 0x26: "rx_mac_ie_dec_failed", 0x27: "rx_mac_ie_missing",
          0x02: "failed"}


@dataclass
class Packet:
    """One UCI packet (segments joined): header fields, payload, where it was read."""

    mt: int
    gid: int
    oid: int
    payload: bytes
    line: int | None = None
    offset: int | None = None
    host_t_s: float = NAN
    segmented: bool = False


def _header(path: Path, b: bytes, line: int | None, offset: int | None
            ) -> tuple[int, int, int, int, int]:
    """(mt, pbf, gid, oid, payload length) of a 4-byte header."""
    mt, pbf, gid = b[0] >> 5, (b[0] >> 4) & 1, b[0] & 0x0F
    if mt > 5:
        raise fail(path, f"not a UCI packet: message type {mt} (byte 0x{b[0]:02X})",
                   line, offset)
    if mt == MT_DATA:
        return mt, pbf, gid, 0, b[2] | (b[3] << 8)
    return mt, pbf, gid, b[1] & 0x3F, b[3]


def split_binary(path: Path, data: bytes) -> Iterator[tuple[Packet, int]]:
    """(packet, PBF) for each packet of a binary stream."""
    o = 0
    while o < len(data):
        if len(data) - o < 4:
            raise fail(path, f"truncated UCI header: {len(data) - o} of 4 bytes", None, o)
        mt, pbf, gid, oid, n = _header(path, data[o:o + 4], None, o)
        if len(data) - o - 4 < n:
            raise fail(path, f"truncated UCI packet: header says {n} payload bytes, "
                       f"{len(data) - o - 4} left in the file", None, o)
        yield Packet(mt, gid, oid, data[o + 4:o + 4 + n], offset=o), pbf
        o += 4 + n


_HOST_TIME = re.compile(r"^([^\s,]*[.:][^\s,]*)[\s,]+(.*)$")
_NOT_HEX = re.compile(r"[^0-9A-Fa-f\s]", re.ASCII)  # U+2028 etc. are no separators


def hex_line_packet(path: Path, text: str, line: int, host_t_s: float = NAN
                    ) -> tuple[Packet, int]:
    """(packet, PBF) of one hex line, with its optional leading host time."""
    m = _HOST_TIME.match(text)
    if m is not None:
        t = parse_host_time(m.group(1))
        if t is None:
            raise fail(path, f"host time {m.group(1)!r} is not seconds or ISO 8601", line)
        host_t_s, text = t, m.group(2)
    bad = _NOT_HEX.search(text)
    if bad:
        raise fail(path, f"not a hex UCI packet line: {bad.group(0)!r} is not a hex digit",
                   line)
    digits = re.sub(r"\s", "", text, flags=re.ASCII)
    if len(digits) % 2:
        raise fail(path, f"odd number of hex digits ({len(digits)}): a byte is cut", line)
    b = bytes.fromhex(digits)
    if len(b) < 4:
        raise fail(path, f"truncated UCI header: {len(b)} of 4 bytes", line)
    mt, pbf, gid, oid, n = _header(path, b, line, None)
    if len(b) - 4 != n:
        what = "truncated UCI packet" if len(b) - 4 < n else "trailing bytes after packet"
        raise fail(path, f"{what}: header says {n} payload bytes, the line has "
                   f"{len(b) - 4}", line)
    return Packet(mt, gid, oid, b[4:], line=line, host_t_s=host_t_s), pbf


def join_segments(path: Path, items: Iterable[tuple[Packet, int]]) -> Iterator[Packet]:
    """Packets with their segments (PBF set) joined, in order."""
    pending: dict[tuple[int, int, int], Packet] = {}
    for p, pbf in items:
        key = (p.mt, p.gid, p.oid)
        if key in pending:
            first = pending.pop(key)
            first.payload += p.payload
            first.segmented = True
            p = first
        if pbf:
            pending[key] = p
            continue
        yield p
    for p in pending.values():
        raise fail(path, "last segment missing: a UCI packet with the 'more segments' "
                   "flag (PBF) set is never completed", p.line, p.offset)


def _twr(path: Path, p: Packet, body: bytes, base: int, short: bool, t: float
         ) -> Measurement:
    na = 2 if short else 8
    mac = int.from_bytes(body[:na], "little")
    (status, nlos, dist, az, az_fom, el, el_fom, daz, daz_fom, delv, del_fom, slot,
     rssi) = struct.unpack_from("<BBHhBhBhBhBBB", body, na)
    ok = status == 0x00

    def fom(v: int) -> float:
        return float(v) if v <= 100 else NAN

    m = Measurement(
        tag_id=f"0x{mac:04X}" if short else f"0x{mac:016X}",
        status=STATUS.get(status, f"status_0x{status:02x}"),
        range_m=dist / 100.0 if ok else NAN,
        azimuth_deg=az / 128.0 if ok and az_fom > 0 else NAN,
        elevation_deg=el / 128.0 if ok and el_fom > 0 else NAN,
        sensor_t_s=t, host_t_s=p.host_t_s,
        features={"nlos_flag": float(nlos) if nlos in (0, 1) else NAN,
                  "aoa_azimuth_fom": fom(az_fom) if ok else NAN,
                  "aoa_elevation_fom": fom(el_fom) if ok else NAN,
                  "rssi_dbm": -rssi / 2.0 if rssi else NAN},
        info={"dest_azimuth_deg": daz / 128.0 if daz_fom else NAN,
              "dest_azimuth_fom": float(daz_fom),
              "dest_elevation_deg": delv / 128.0 if del_fom else NAN,
              "dest_elevation_fom": float(del_fom), "slot_index": float(slot),
              "status_code": float(status), "distance_cm": float(dist)},
        line=p.line, offset=p.offset if p.offset is None or p.segmented
        else p.offset + 4 + base)  # a joined packet: the offset of its first segment
    return m


def decode_packets(path: Path, packets: Iterable[Packet], options: ReadOptions
                   ) -> list[Measurement]:
    """The two-way ranging measurements of ``packets`` (others skipped)."""
    out: list[Measurement] = []
    clock: dict[int, tuple[int, float]] = {}  # session -> (last sequence number, its time)
    for p in packets:
        if (p.mt, p.gid, p.oid) != (MT_NOTIFICATION, GID_SESSION_CONTROL, OID_SESSION_INFO):
            continue
        pl = p.payload
        if len(pl) < HEADER_LEN:
            raise fail(path, f"SESSION_INFO_NTF payload of {len(pl)} bytes is shorter than "
                       f"its {HEADER_LEN}-byte header", p.line, p.offset)
        seq, session, _rcr, interval_ms, mtype, _r, mac_ind = struct.unpack_from(
            "<IIBIBBB", pl, 0)
        if mtype != TWO_WAY:
            continue
        if mac_ind not in (0, 1):
            raise fail(path, f"SESSION_INFO_NTF: MAC address indicator {mac_ind} is "
                       "neither 0 (short) nor 1 (extended)", p.line, p.offset)
        count = pl[HEADER_LEN - 1]
        if len(pl) < HEADER_LEN + count * MEAS_LEN:
            raise fail(path, f"truncated SESSION_INFO_NTF: {count} measurements need "
                       f"{HEADER_LEN + count * MEAS_LEN} payload bytes, it has {len(pl)}",
                       p.line, p.offset)
        last = clock.get(session)
        if interval_ms == 0:
            t = NAN
        elif last is None or last[1] != last[1]:
            t = seq * interval_ms / 1000.0
        else:
            t = last[1] + (seq - last[0]) * interval_ms / 1000.0
        clock[session] = (seq, t)
        for i in range(count):
            base = HEADER_LEN + i * MEAS_LEN
            m = _twr(path, p, pl[base:base + MEAS_LEN], base, mac_ind == 0, t)
            m.info.update(session=float(session), sequence_number=float(seq),
                          ranging_interval_ms=float(interval_ms))
            apply_aoa_mode(m, options.aoa)
            out.append(m)
    return out


def _is_text(data: bytes) -> bool:
    return all(32 <= c < 127 or c in (9, 10, 13) for c in data)


def read_hex_lines(path: Path, text: str) -> Iterator[tuple[Packet, int]]:
    """(packet, PBF) for each hex line of ``text``."""
    for i, raw in enumerate(text_lines(text), start=1):
        s = raw.split("#", 1)[0].strip()
        if s:
            yield hex_line_packet(path, s, i)


def parse_hex_text(path: Path, text: str, options: ReadOptions | None = None
                   ) -> list[Measurement]:
    """The measurements of hex-lines text; ``path`` names it in errors.

    What :func:`read` does with a text file (``optincam live`` parses the lines of a
    serial port with it).
    """
    options = options or ReadOptions()
    return decode_packets(path, join_segments(path, read_hex_lines(path, text)), options)


def read(path: str | Path, options: ReadOptions | None = None) -> list[Measurement]:
    """The measurements of a ``fira-uci`` file (binary or hex lines, see the module doc)."""
    path = Path(path)
    options = options or ReadOptions()
    data = path.read_bytes()
    if data and _is_text(data):
        return parse_hex_text(path, data.decode("ascii"), options)
    return decode_packets(path, join_segments(path, split_binary(path, data)), options)
