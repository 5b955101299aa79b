"""UWB device readers (``optincam.io.devices``): FiRa UCI packets and the NXP demo log.

Fixtures are written byte by byte from the FiRa UCI layout as the Android UWB stack
encodes it: AOSP ``packages/modules/Uwb``, ``src/rust/uwb_uci_packets/uci_packets.pdl``
(GrapheneOS mirror ``GrapheneOS/platform_packages_modules_Uwb``): packet
``UciControlPacketHal`` (4-byte header), ``SessionInfoNtf`` (25-byte header),
``ShortAddressTwoWayRangingMeasurement`` / ``ExtendedAddressTwoWayRangingMeasurement``
(31 bytes each). Little endian throughout.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.io import InputFileError, UwbReadings
from optincam.io.devices import FORMATS, ReadOptions, convert, read_device, to_readings

# SESSION_INFO_NTF header (uci_packets.pdl, packet SessionInfoNtf): 25 bytes
NTF_HEAD = (
    "0A000000"          # sequence_number u32 = 10
    "2A000000"          # session_token u32 = 42
    "00"                # rcr_indicator
    "C8000000"          # current_ranging_interval u32 = 200 ms
    "01"                # ranging_measurement_type = TWO_WAY
    "00"                # reserved
    "00"                # mac_address_indicator = SHORT_ADDRESS
    "0000000000000000"  # hus_primary_session_id u32 + reserved u32
    "02"                # number of two-way measurements = 2
)
# ShortAddressTwoWayRangingMeasurement #1: a good round, 31 bytes
MEAS_OK = (
    "0100"   # mac_address = 0x0001
    "00"     # status = UCI_STATUS_OK
    "00"     # nlos = 0 (LoS)
    "7B00"   # distance = 123 cm
    "800C"   # aoa_azimuth = 0x0C80 = 3200 (Q9.7) = 25.0 degrees
    "5A"     # aoa_azimuth_fom = 90
    "00FB"   # aoa_elevation = 0xFB00 = -1280 (Q9.7) = -10.0 degrees
    "50"     # aoa_elevation_fom = 80
    "4001"   # aoa_destination_azimuth = 0x0140 = 320 = 2.5 degrees
    "40"     # its fom = 64
    "0000"   # aoa_destination_elevation
    "00"     # its fom = 0 (not measured)
    "03"     # slot_index = 3
    "7C"     # rssi = 124 (Q7.1 of -dBm) = -62.0 dBm
    + "00" * 11  # reserved (64 + 24 bits)
)
# ShortAddressTwoWayRangingMeasurement #2: a failed round, 31 bytes
MEAS_TIMEOUT = (
    "0200"   # mac_address = 0x0002
    "21"     # status = UCI_STATUS_RANGING_RX_TIMEOUT
    "FF"     # nlos = 0xFF (unable to determine)
    "FFFF"   # distance: meaningless on a failed round
    + "00" * 14  # angles, foms, slot index, rssi
    + "00" * 11  # reserved
)
VENDOR = "DEADBE"  # vendor-specific bytes after the measurements: skipped
PAYLOAD = NTF_HEAD + MEAS_OK + MEAS_TIMEOUT + VENDOR  # 25 + 62 + 3 = 90 = 0x5A bytes
# UciControlPacketHal header: byte 0 = MT 3 (notification) << 5 | PBF 0 | GID 2 = 0x62,
# byte 1 = OID 0 (SESSION_INFO_NTF), byte 2 reserved, byte 3 = payload length
NTF = bytes.fromhex("6200005A" + PAYLOAD)
# a CORE_DEVICE_STATUS_NTF (GID 0, OID 1, device_state 1; uci_packets.pdl test
# DeviceStatusNtf, with the 4-byte HAL header): not ranging, skipped
STATUS_NTF = bytes.fromhex("6001000101")
# a DATA_RCV data packet (MT 0, format 2): 16-bit length in bytes 2-3 = 3, skipped
DATA_PKT = bytes.fromhex("02000300AABBCC")


def write(tmp_path: Path, name: str, data: bytes | str) -> Path:
    p = tmp_path / name
    if isinstance(data, bytes):
        p.write_bytes(data)
    else:
        p.write_text(data)
    return p


def test_formats_registry_names_the_four_formats():
    assert set(FORMATS) >= {"fira-uci", "qorvo-cli", "nxp-demo", "mapping"}
    assert all(callable(f.read) for f in FORMATS.values())


def test_fira_uci_binary_decodes_units_status_and_features(tmp_path):
    p = write(tmp_path, "uci.bin", STATUS_NTF + DATA_PKT + NTF)
    ms = read_device("fira-uci", p)
    assert [m.tag_id for m in ms] == ["0x0001", "0x0002"]
    ok, bad = ms
    assert ok.status == "ok" and ok.range_m == pytest.approx(1.23)
    assert ok.azimuth_deg == pytest.approx(25.0) and ok.elevation_deg == pytest.approx(-10.0)
    assert ok.features == {"nlos_flag": 0.0, "aoa_azimuth_fom": 90.0,
                           "aoa_elevation_fom": 80.0, "rssi_dbm": -62.0}
    assert ok.info["dest_azimuth_deg"] == pytest.approx(2.5)
    assert math.isnan(ok.info["dest_elevation_deg"]) and ok.info["slot_index"] == 3
    assert ok.sensor_t_s == pytest.approx(2.0)  # sequence 10 x 200 ms
    assert math.isnan(ok.host_t_s)
    assert bad.status == "rx_timeout" and math.isnan(bad.range_m)
    assert math.isnan(bad.azimuth_deg) and math.isnan(bad.features["nlos_flag"])
    assert ok.offset == len(STATUS_NTF + DATA_PKT) + 4 + 25


def test_fira_uci_hex_lines_with_host_time_and_comments(tmp_path):
    hexed = NTF.hex().upper()
    text = ("# captured by hand\n\n"
            f"12.000 {STATUS_NTF.hex()}\n"
            f"100.5,{' '.join(hexed[i:i + 8] for i in range(0, len(hexed), 8))}\n")
    ms = read_device("fira-uci", write(tmp_path, "uci.hex", text))
    assert len(ms) == 2 and ms[0].host_t_s == 100.5 and ms[0].line == 4
    r = to_readings(tmp_path / "uci.hex", ms, time="host")
    assert r.t_s.tolist() == [100.5, 100.5]
    r = to_readings(tmp_path / "uci.hex", ms)  # auto: every row has the sensor time
    assert r.t_s.tolist() == [2.0, 2.0]


def test_fira_uci_extended_mac_and_aosp_empty_vector(tmp_path):
    # uci_packets.pdl test ShortMacTwoWaySessionInfoNtf (count 0), HAL header: 0 rows
    aosp = bytes.fromhex("62000019" "00020304" "05060708" "00" "0a010101" "01" "00" "00"
                         + "00" * 8 + "00")
    ext_head = NTF_HEAD[:-20] + "01" + "00" * 8 + "01"  # mac_address_indicator = EXTENDED
    ext_meas = ("0102030405060708"  # mac_address u64 = 0x0807060504030201
                "00" "01" "C800"    # status ok, nlos = 1, distance = 200 cm
                "0000" "00" "0000" "00"  # angles with fom 0: not measured
                "0000" "00" "0000" "00" "00" "00"  # destination AoA, slot, rssi 0
                + "00" * 5)         # reserved (40 bits)
    pkt = bytes.fromhex(f"620000{(25 + 31):02X}" + ext_head + ext_meas)
    (m,) = read_device("fira-uci", write(tmp_path, "e.bin", aosp + pkt))
    assert m.tag_id == "0x0807060504030201" and m.range_m == 2.0
    assert m.features["nlos_flag"] == 1.0 and math.isnan(m.features["rssi_dbm"])
    assert math.isnan(m.azimuth_deg) and math.isnan(m.elevation_deg)  # fom 0


def test_fira_uci_joins_segments(tmp_path):
    body = bytes.fromhex(PAYLOAD)
    # first segment: PBF bit set, 0x62 | 0x10 = 0x72
    seg = bytes([0x72, 0, 0, 40]) + body[:40] + bytes([0x62, 0, 0, 50]) + body[40:]
    ms = read_device("fira-uci", write(tmp_path, "s.bin", seg))
    assert [m.range_m for m in ms][0] == pytest.approx(1.23) and len(ms) == 2
    with pytest.raises(InputFileError, match="last segment missing"):
        read_device("fira-uci", write(tmp_path, "s2.bin", seg[:44]))


def test_fira_uci_aoa_mode_and_negative_distance(tmp_path):
    (m, _) = read_device("fira-uci", write(tmp_path, "a.bin", NTF), ReadOptions(aoa="azimuth"))
    assert m.azimuth_deg == pytest.approx(25.0) and math.isnan(m.elevation_deg)
    assert "aoa_elevation_fom" not in m.features
    neg = bytes.fromhex("6200005A" + NTF_HEAD + MEAS_OK[:4] + "1B" + MEAS_OK[6:]
                        + MEAS_TIMEOUT + VENDOR)  # status 0x1B OK_NEGATIVE_DISTANCE_REPORT
    (m, _) = read_device("fira-uci", write(tmp_path, "n.bin", neg))
    assert m.status == "ok_negative_distance" and math.isnan(m.range_m)


@pytest.mark.parametrize("data, where, what", [
    (NTF[:3], "byte offset 0", "truncated UCI header: 3 of 4 bytes"),
    (STATUS_NTF + NTF[:-1], "byte offset 5", "truncated UCI packet: header says 90 payload "
                                             "bytes, 89 left"),
    (bytes([0xE2]) + NTF[1:], "byte offset 0", "not a UCI packet: message type 7"),
    # count says 3 measurements, the payload holds 2 (+ 3 vendor bytes)
    (bytes.fromhex("6200005A" + NTF_HEAD[:-2] + "03" + MEAS_OK + MEAS_TIMEOUT + VENDOR),
     "byte offset 0", "truncated SESSION_INFO_NTF: 3 measurements need 118"),
    (bytes.fromhex("62000010" + "00" * 16), "byte offset 0",
     "payload of 16 bytes is shorter than its 25-byte header"),
    (bytes.fromhex("6200005A" + NTF_HEAD[:-20] + "05" + NTF_HEAD[-18:] + MEAS_OK
                   + MEAS_TIMEOUT + VENDOR), "byte offset 0", "MAC address indicator 5"),
    # elevation 0x3200 = 12800 / 128 = 100 degrees: not an elevation
    (bytes.fromhex("6200005A" + NTF_HEAD + MEAS_OK[:18] + "0032" + MEAS_OK[22:]
                   + MEAS_TIMEOUT + VENDOR), "byte offset 29",
     "tag 0x0001: elevation 100 degrees is outside"),
])
def test_fira_uci_binary_errors_name_the_byte_offset(tmp_path, data, where, what):
    p = write(tmp_path, "bad.bin", data)
    with pytest.raises(InputFileError) as e:
        to_readings(p, read_device("fira-uci", p))
    assert str(e.value).startswith(f"{p}: {where}: ") and what in str(e.value)


@pytest.mark.parametrize("line, what", [
    ("6200005A0A00zz", "'z' is not a hex digit"),
    (NTF.hex()[:-1], "odd number of hex digits"),
    (NTF.hex()[:-2], "truncated UCI packet: header says 90 payload bytes, the line has 89"),
    (NTF.hex() + "00", "trailing bytes after packet"),
    ("1.2.3 " + NTF.hex(), "host time '1.2.3' is not seconds or ISO 8601"),
    ("620000", "truncated UCI header: 3 of 4 bytes"),
])
def test_fira_uci_hex_errors_name_the_line(tmp_path, line, what):
    p = write(tmp_path, "bad.hex", f"{STATUS_NTF.hex()}\n{line}\n")
    with pytest.raises(InputFileError) as e:
        read_device("fira-uci", p)
    assert e.value.line == 2 and str(e.value).startswith(f"{p}:2: ") and what in str(e.value)


def test_fira_uci_time_missing_is_an_error(tmp_path):
    p = write(tmp_path, "u.bin", NTF)
    with pytest.raises(InputFileError, match="byte offset 29: tag 0x0001: no host time"):
        to_readings(p, read_device("fira-uci", p), time="host")
    with pytest.raises(InputFileError, match="no ranging measurements"):
        to_readings(p, read_device("fira-uci", write(tmp_path, "e.bin", STATUS_NTF)))


def test_convert_round_trip_through_the_uwb_csv_reader(tmp_path):
    out = tmp_path / "rec" / "uwb.csv"
    r = convert("fira-uci", write(tmp_path, "u.bin", NTF), out)
    back = UwbReadings.from_csv(out)
    for x in (r, back):
        assert x.tag_id.tolist() == ["0x0001", "0x0002"]
        assert x.range_m[0] == pytest.approx(1.23) and np.isnan(x.range_m[1])
        assert x.azimuth_rad[0] == pytest.approx(np.deg2rad(25.0))
        assert x.elevation_rad[0] == pytest.approx(np.deg2rad(-10.0))
        assert x.failed.tolist() == [False, True] and x.t_s.tolist() == [2.0, 2.0]
        assert sorted(x.features) == ["aoa_azimuth_fom", "aoa_elevation_fom", "nlos_flag",
                                      "rssi_dbm"]
        assert x.features["rssi_dbm"][0] == -62.0 and np.isnan(x.nlos_true).all()
        assert x.extra["status"].tolist() == ["ok", "rx_timeout"]
    header = out.read_text().splitlines()[0].split(",")
    assert header[:5] == ["t_s", "tag_id", "range_m", "azimuth_deg", "elevation_deg"]
    assert "nlos" not in header  # the device's flag is a feature, not ground truth


def _nxp_line(pkt: bytes, module: str = "TMLUWB") -> str:
    h = pkt.hex().upper()
    groups = " ".join(h[i:i + 8] for i in range(0, len(h), 8))  # 4 bytes a group, as NXP
    return f"{module}  :RX < :RECV                :{groups}"


def test_nxp_demo_log_decodes_the_hal_rx_lines(tmp_path):
    # the log layout of uwbiot-top/demos/SR1XX/demo_ranging_controlee/readme.rst
    log = "\n".join([
        "APP     :INFO :Starting demo",
        "TMLUWB  :TX > :SEND                :22000004 2A000000",
        _nxp_line(bytes.fromhex("42000001 00")),
        "APP     :INFO :TWR[0].distance        : 999",  # text lines are not read
        _nxp_line(NTF),
        _nxp_line(NTF, "HALUCI"),  # the same packet logged twice: only TMLUWB is read
        "UCICORE :WARN :Retrying last failed command",
    ])
    ms = read_device("nxp-demo", write(tmp_path, "nxp.log", log))
    assert [(m.tag_id, m.status, m.line) for m in ms] == [("0x0001", "ok", 5),
                                                         ("0x0002", "rx_timeout", 5)]
    assert ms[0].range_m == pytest.approx(1.23) and ms[0].sensor_t_s == pytest.approx(2.0)


def test_nxp_demo_elided_or_truncated_packets_are_errors(tmp_path):
    elided = "TMLUWB  :RX < :RECV                :62000055 2B010000 01000000 .. 308DD080 D0"
    p = write(tmp_path, "nxp.log", "APP :INFO :x\n" + elided + "\n")
    with pytest.raises(InputFileError, match=r"nxp.log:2: the log elided"):
        read_device("nxp-demo", p)
    p = write(tmp_path, "nxp2.log", _nxp_line(NTF)[:-2] + "\n")
    with pytest.raises(InputFileError, match=r"nxp2.log:1: truncated UCI packet"):
        read_device("nxp-demo", p)


def test_cli_convert_end_to_end(tmp_path, capsys):
    src = write(tmp_path, "u.hex", f"5.25 {NTF.hex()}\n")
    out = tmp_path / "uwb.csv"
    assert main(["uwb", "convert", "--format", "fira-uci", str(src), str(out),
                 "--time", "host", "--anchor-id", "A1"]) == 0
    assert "2 readings of 2 tag(s)" in capsys.readouterr().out
    back = UwbReadings.from_csv(out)
    assert back.t_s.tolist() == [5.25, 5.25] and back.anchor_id.tolist() == ["A1", "A1"]
    bad = write(tmp_path, "bad.bin", NTF[:-4])
    assert main(["uwb", "convert", "--format", "fira-uci", str(bad),
                 str(tmp_path / "x.csv")]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: byte offset 0: truncated UCI packet" in err
    assert not (tmp_path / "x.csv").exists()
    assert main(["uwb", "convert", "--format", "mapping", str(src), str(out)]) == 2
    assert "--mapping" in capsys.readouterr().err
