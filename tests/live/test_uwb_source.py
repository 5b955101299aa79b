"""``optincam.live.uwb_source``: UWB devices on a (pseudo-)serial port, and replayed logs.

Serial sources read the slave end of a real pseudo-terminal (``os.openpty``) that the test
writes device lines to, line by line, as a device prints them. The device text follows the
fixtures of ``tests/io/test_devices_text.py`` (Qorvo CLI, from the printf calls of Qorvo's
``fira_app.c``) and ``tests/io/test_devices.py`` (FiRa UCI packets as AOSP's
``uci_packets.pdl`` lays them out; the NXP demo log of the SDK's readme).
"""

from __future__ import annotations

import math
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from optincam.io import InputFileError, UwbReadings
from optincam.io.devices import read_device, to_readings
from optincam.live.uwb_source import (
    UwbSource,
    UwbSpec,
    concat_readings,
    parse_uwb_spec,
    read_raw_log,
)

# --- Qorvo CLI (tests/io/test_devices_text.py)
PARAMS = ("FiRa Session Parameters: {\r\nSESSION_ID: 42,\r\nCHANNEL_NUMBER: 9,\r\n"
          "RANGING_DURATION [ms]: 200,\r\nSLOTS_PER_RR: 25\r\n}\r\nok\r\n")
NTF_TWO = ('SESSION_INFO_NTF: {session_handle=1, sequence_number=39, block_index=40, '
           'n_measurements=2\r\n\r [mac_address=0x0001, status="SUCCESS", distance[cm]=71, '
           'loc_az_pdoa=-3.51, loc_az=12.30, loc_el_pdoa=1.02, loc_el=-4.10, rmt_az=5.00, '
           'RSSI[dBm]=-62.5];\r\n\r [mac_address=0x000a, status="RX_TIMEOUT"]}\r\n')
NTF_ONE = ('SESSION_INFO_NTF: {session_handle=1, sequence_number=40, block_index=41, '
           'n_measurements=1 [mac_address=0x0001, status="SUCCESS", distance[cm]=250]}\r\n')
STATUS = 'SESSION_STATUS_NTF: {state="ACTIVE", reason="State change"}\r\n'

# --- FiRa UCI SESSION_INFO_NTF (tests/io/test_devices.py): sequence 10, session 42,
# interval 200 ms, TWO_WAY, short addresses, 2 measurements; tag 1 ok at 123 cm,
# azimuth 25 deg (FoM 90), elevation -10 deg (FoM 80), RSSI -62 dBm; tag 2 RX timeout
NTF_HEAD = "0A000000" "2A000000" "00" "C8000000" "01" "00" "00" "0000000000000000" "02"
MEAS_OK = ("0100" "00" "00" "7B00" "800C" "5A" "00FB" "50" "4001" "40" "0000" "00" "03" "7C"
           + "00" * 11)
MEAS_TIMEOUT = "0200" "21" "FF" "FFFF" + "00" * 14 + "00" * 11
PAYLOAD = NTF_HEAD + MEAS_OK + MEAS_TIMEOUT + "DEADBE"  # 90 bytes, vendor data last
NTF = bytes.fromhex("6200005A" + PAYLOAD)
STATUS_NTF = bytes.fromhex("6001000101")  # CORE_DEVICE_STATUS_NTF: skipped


class Clock:
    """The session's clock, set by hand."""

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def pts():
    """(master fd the test writes to, slave device path the source opens)."""
    master, slave = os.openpty()
    yield master, os.ttyname(slave)
    os.close(master)
    os.close(slave)


def send(fd: int, text: str | bytes, gap_s: float = 0.002) -> None:
    """Write ``text`` line by line, ``gap_s`` apart, as a device prints."""
    data = text.encode() if isinstance(text, str) else text
    for line in data.splitlines(keepends=True):
        os.write(fd, line)
        time.sleep(gap_s)


def collect(src: UwbSource, n: int, timeout_s: float = 2.0) -> UwbReadings:
    """Poll until ``n`` readings came (failing after ``timeout_s``)."""
    chunks: list[UwbReadings] = []
    end = time.monotonic() + timeout_s
    while sum(map(len, chunks)) < n:
        assert time.monotonic() < end, f"{sum(map(len, chunks))} of {n} readings came"
        r = src.poll()
        if r is None:
            time.sleep(0.005)
        else:
            chunks.append(r)
    return concat_readings(chunks)


def wait_until(cond, timeout_s: float = 2.0) -> None:
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def nxp_line(pkt: bytes, module: str = "TMLUWB") -> str:
    h = pkt.hex().upper()
    return f"{module}  :RX < :RECV                :" + " ".join(
        h[i:i + 8] for i in range(0, len(h), 8))


# ------------------------------------------------------------------------- serial


def test_qorvo_blocks_are_assembled_and_stamped_on_arrival(pts):
    fd, name = pts
    clock = Clock(10.0)
    head, meas1, meas2 = (s + "\n" for s in NTF_TWO.split("\n")[:3])
    with UwbSource(f"serial:{name}?format=qorvo-cli", clock) as src:
        send(fd, PARAMS + STATUS + head + meas1)
        time.sleep(0.02)
        clock.t = 11.5  # the block completes with its last line
        send(fd, meas2)
        a = collect(src, 2)
        clock.t = 12.0
        send(fd, "[12:00:01.250] " + NTF_ONE)  # a host time: another clock, not used
        b = collect(src, 1)
    # t_s: the arrival on the session clock, not block_index x 200 ms (8.0 s) nor 12:00
    assert a.t_s.tolist() == [11.5, 11.5] and b.t_s.tolist() == [12.0]
    assert a.tag_id.tolist() == ["0x0001", "0x000A"] and b.tag_id.tolist() == ["0x0001"]
    assert a.range_m[0] == pytest.approx(0.71) and b.range_m[0] == pytest.approx(2.5)
    assert a.azimuth_rad[0] == pytest.approx(math.radians(12.3))
    assert a.elevation_rad[0] == pytest.approx(math.radians(-4.1))
    assert a.failed.tolist() == [False, True] and b.range_only.tolist() == [True]
    assert a.extra["status"].tolist() == ["ok", "rx_timeout"]
    assert a.features["rssi_dbm"][0] == -62.5
    assert np.isnan(b.features["rssi_dbm"]).all()  # a feature seen before stays a column
    lines = (PARAMS + STATUS + NTF_TWO + NTF_ONE).count("\n")
    assert src.stats == {"lines": lines, "measurements": 3, "failed_rounds": 1,
                         "skipped_lines": 0}
    assert src.warnings == [] and src.error is None and not src.finished


def test_nxp_demo_rx_lines(pts):
    fd, name = pts
    clock = Clock(3.0)
    with UwbSource(f"serial:{name}?format=nxp-demo", clock, anchor_id="A1") as src:
        send(fd, "\n".join(["APP     :INFO :Starting demo", nxp_line(STATUS_NTF),
                            nxp_line(NTF), "APP     :INFO :TWR[0].distance : 999",
                            nxp_line(NTF, "HALUCI")]) + "\n")
        a = collect(src, 2)
        clock.t = 4.0
        send(fd, nxp_line(NTF) + "\n")
        b = collect(src, 2)
        time.sleep(0.05)
        assert src.poll() is None  # the HALUCI copy of the packet was dropped
    assert a.t_s.tolist() == [3.0, 3.0] and b.t_s.tolist() == [4.0, 4.0]
    assert a.tag_id.tolist() == ["0x0001", "0x0002"] and a.anchor_id.tolist() == ["A1"] * 2
    assert a.range_m[0] == pytest.approx(1.23) and a.failed.tolist() == [False, True]
    assert a.azimuth_rad[0] == pytest.approx(math.radians(25.0))
    assert a.elevation_rad[0] == pytest.approx(math.radians(-10.0))
    assert a.features["aoa_azimuth_fom"][0] == 90 and a.features["rssi_dbm"][0] == -62.0
    assert src.stats["measurements"] == 4 and src.stats["failed_rounds"] == 2


def test_fira_uci_hex_lines_and_a_segmented_packet(pts):
    fd, name = pts
    clock = Clock(7.0)
    hexed = NTF.hex().upper()
    seg1 = "72000028" + PAYLOAD[:80]  # PBF set: 40 payload bytes, more follow
    seg2 = "62000032" + PAYLOAD[80:]  # the last 50 bytes
    with UwbSource(f"serial:{name}?format=fira-uci", clock) as src:
        send(fd, f"# capture\n12.000 {STATUS_NTF.hex()}\n100.5,"
                 + " ".join(hexed[i:i + 8] for i in range(0, len(hexed), 8)) + "\n")
        a = collect(src, 2)
        clock.t = 8.0
        send(fd, seg1 + "\n")
        time.sleep(0.05)
        assert src.poll() is None  # waits for the last segment
        clock.t = 8.5
        send(fd, seg2 + "\n")
        b = collect(src, 2)
    assert a.t_s.tolist() == [7.0, 7.0]  # not the line's host time 100.5
    assert b.t_s.tolist() == [8.5, 8.5]  # the arrival of the packet's last segment
    for r in (a, b):
        assert r.tag_id.tolist() == ["0x0001", "0x0002"]
        assert r.range_m[0] == pytest.approx(1.23) and np.isnan(r.range_m[1])
        assert r.features["nlos_flag"][0] == 0 and r.extra["status"][1] == "rx_timeout"
    assert src.warnings == []


def test_garbled_lines_are_skipped_counted_and_named(pts):
    fd, name = pts
    clock = Clock(1.0)
    good = NTF.hex()
    with UwbSource(f"serial:{name}?format=fira-uci", clock) as src:
        send(fd, f"{good}\n6200005A0A00zz\n{good}\n".encode() + b"\xff\xfe\n"
             + f"{good}\n".encode())
        r = collect(src, 6)
    assert r.tag_id.tolist() == ["0x0001", "0x0002"] * 3
    assert src.stats["skipped_lines"] == 2 and src.stats["lines"] == 5
    assert src.warnings == [
        f"serial:{name}:2: not a hex UCI packet line: 'z' is not a hex digit (line 2 "
        "skipped)",
        f"serial:{name}:4: not UTF-8 text: byte 0 of the line (line skipped)"]


def test_a_block_cut_short_ends_at_the_next_one_or_after_the_idle_time(pts):
    fd, name = pts
    clock = Clock(2.0)
    head, meas1, _ = (s + "\n" for s in NTF_TWO.split("\n")[:3])
    with UwbSource(f"serial:{name}?format=qorvo-cli", clock) as src:
        send(fd, head + meas1 + NTF_ONE)  # the next block starts: the first one is cut
        r = collect(src, 1)
        send(fd, head + meas1)  # nothing follows: complete after RECORD_IDLE_S
        t0 = time.monotonic()
        wait_until(lambda: len(src.warnings) == 2)
        assert 0.15 < time.monotonic() - t0 < 1.0
    assert r.tag_id.tolist() == ["0x0001"] and r.range_m[0] == pytest.approx(2.5)
    assert src.stats["skipped_lines"] == 4
    assert src.warnings[0].startswith(f"serial:{name}:1: truncated SESSION_INFO_NTF")
    assert src.warnings[0].endswith("(lines 1-2 skipped)")
    assert src.warnings[1].startswith(f"serial:{name}:4: truncated SESSION_INFO_NTF")


def test_uwb_csv_lines_read_under_their_header(pts):
    fd, name = pts
    clock = Clock(5.0)
    with UwbSource(f"serial:{name}?format=uwb-csv", clock) as src:
        send(fd, "99.0,0x0001,1.0,0,0\n"  # before the header: skipped
                 "t_s,tag_id,range_m,azimuth_deg,elevation_deg,snr_db\n"
                 "99.0,0x0001,1.5,10,-5,20\n99.1,0x0002,abc,,,\n99.2,0x0002,,,,\n")
        r = collect(src, 2)
    assert r.t_s.tolist() == [5.0, 5.0]  # the arrival, not the line's own t_s
    assert r.tag_id.tolist() == ["0x0001", "0x0002"] and r.failed.tolist() == [False, True]
    assert r.azimuth_rad[0] == pytest.approx(math.radians(10))
    assert r.features["snr_db"].tolist()[0] == 20
    assert src.warnings[0].startswith(f"serial:{name}:1: no header line naming t_s, tag_id")
    assert src.warnings[1].startswith(f"serial:{name}:4: column 'range_m': 'abc'")


def test_mapping_csv_lines(pts, tmp_path):
    fd, name = pts
    mp = tmp_path / "m.json"
    mp.write_text('{"columns": {"mac": "tag_id", "dist": "range_m", "rssi": "rssi_dbm"},'
                  ' "scale": {"dist": 0.01}, "host_time": {"column": "ts", "unit": "s"}}')
    with UwbSource(f"serial:{name}?format=mapping&mapping={mp}", Clock(3.0)) as src:
        send(fd, "ts,mac,dist,rssi\n1.0,A,150,-70\n1.1,B,,\n")
        r = collect(src, 2)
    assert r.t_s.tolist() == [3.0, 3.0] and r.tag_id.tolist() == ["A", "B"]
    assert r.range_m[0] == pytest.approx(1.5) and r.failed.tolist() == [False, True]


def test_raw_log_has_arrival_times_and_re_reads_to_the_same_measurements(pts, tmp_path):
    fd, name = pts
    clock = Clock(5.0)
    log = tmp_path / "raw" / "uwb.raw.log"
    log.parent.mkdir()
    text = PARAMS + STATUS + NTF_TWO
    with UwbSource(f"serial:{name}?format=qorvo-cli", clock, raw_log=log) as src:
        send(fd, text)
        live = [collect(src, 2)]
        clock.t = 6.25
        send(fd, NTF_ONE)
        live.append(collect(src, 1))
    live_r = concat_readings(live)
    raw = log.read_bytes().decode().split("\n")
    assert raw[-1] == "" and all(re.fullmatch(r"\d+\.\d{6} .*\r", s) for s in raw[:-1])
    entries = read_raw_log(log)
    assert [t for t, _ in entries] == [5.0] * text.count("\n") + [6.25]
    assert "\n".join(s for _, s in entries) + "\n" == text + NTF_ONE  # bytes as received
    again = tmp_path / "again.log"
    again.write_bytes(("\n".join(s for _, s in entries) + "\n").encode())
    ms = read_device("qorvo-cli", again)
    assert [m.tag_id for m in ms] == live_r.tag_id.tolist()
    assert [m.status for m in ms] == live_r.extra["status"].tolist()
    np.testing.assert_allclose([m.range_m for m in ms], live_r.range_m)
    # with the arrival times as host times, it is the same table
    for m in ms:
        m.host_t_s = entries[m.line - 1][0]
    assert to_readings(again, ms, time="host").t_s.tolist() == live_r.t_s.tolist()


def test_a_vanished_port_is_an_error_that_poll_re_raises():
    fd, slave = os.openpty()  # not the fixture's: this test closes the master
    src = UwbSource(f"serial:{os.ttyname(slave)}?format=fira-uci", Clock(1.0))
    src.start()
    try:
        send(fd, NTF.hex() + "\n")
        assert len(collect(src, 2)) == 2
        os.close(fd)  # the device is unplugged
        wait_until(lambda: src.error is not None)
        with pytest.raises(serial.SerialException):
            src.poll()
    finally:
        src.stop()
        os.close(slave)


# ---------------------------------------------------------------------- file replay


def test_uwb_csv_replay_releases_the_rows_due_by_the_clock(tmp_path):
    p = tmp_path / "uwb.csv"
    p.write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg,rssi_dbm,status\n"
                 "1.0,0x0001,2.0,10,0,-60,ok\n0.0,0x0001,1.0,,,-61,ok\n"
                 "0.5,0x0002,,,,,rx_timeout\n0.5,0x0001,1.5,5,1,-62,ok\n")
    clock = Clock(-1.0)
    with UwbSource(str(p), clock) as src:
        assert src.poll() is None
        clock.t = 0.5
        a = src.poll()
        assert src.poll() is None and not src.finished
        clock.t = 0.999
        assert src.poll() is None
        clock.t = 1.0
        b = src.poll()
        assert src.finished and src.poll() is None
    assert a.t_s.tolist() == [0.0, 0.5, 0.5] and a.tag_id.tolist() == ["0x0001", "0x0002",
                                                                       "0x0001"]
    assert np.isnan(a.range_m[1]) and a.extra["status"][1] == "rx_timeout"
    assert b.t_s.tolist() == [1.0] and b.features["rssi_dbm"].tolist() == [-60.0]
    assert src.stats["measurements"] == 4 and src.stats["failed_rounds"] == 1


def test_device_log_replay_keeps_the_files_times(tmp_path):
    p = tmp_path / "q.log"
    p.write_bytes((PARAMS + NTF_TWO + NTF_ONE).encode())
    clock = Clock(8.1)
    with UwbSource(f"{p}?format=qorvo-cli", clock) as src:
        a = src.poll()
        clock.t = 100.0
        wait_until(lambda: src.stats["measurements"] == 3)  # the thread releases it
        b = src.poll()
    assert a.t_s.tolist() == pytest.approx([8.0, 8.0]) and len(b) == 1  # block x 200 ms
    assert src.finished


def test_a_malformed_file_is_an_error_at_start(tmp_path):
    p = tmp_path / "uwb.csv"
    p.write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg\n0.0,a,1,0,0\n0.1,a,x,0,0\n")
    src = UwbSource(str(p), Clock())
    with pytest.raises(InputFileError, match=r"uwb.csv:3: column 'range_m': 'x'"):
        src.start()
    q = tmp_path / "q.log"
    q.write_bytes(NTF_ONE.replace("=250", "=2x0").encode())
    with pytest.raises(InputFileError, match=r"q.log:1: distance\[cm\]='2x0'"):
        UwbSource(f"{q}?format=qorvo-cli", Clock()).start()


# ---------------------------------------------------------------- stop, specs, tables


def test_stop_is_prompt_and_idempotent(pts, tmp_path):
    _, name = pts
    p = tmp_path / "uwb.csv"
    p.write_text("t_s,tag_id,range_m,azimuth_deg,elevation_deg\n100.0,a,1,0,0\n")
    for spec in (f"serial:{name}?format=qorvo-cli", str(p)):
        src = UwbSource(spec, Clock(0.0))
        src.start()
        time.sleep(0.05)
        t0 = time.monotonic()
        src.stop()
        assert time.monotonic() - t0 < 1.0
        src.stop()
        assert src.poll() is None and src.error is None
        with pytest.raises(RuntimeError, match="starts once"):
            src.start()


def test_parse_uwb_spec():
    assert parse_uwb_spec("serial:/dev/ttyACM0?format=qorvo-cli&baud=921600") == UwbSpec(
        serial=True, target="/dev/ttyACM0", format="qorvo-cli", baud=921600)
    assert parse_uwb_spec("rec/uwb.csv") == UwbSpec(False, "rec/uwb.csv", "uwb-csv")
    s = parse_uwb_spec("log.csv?format=mapping&mapping=m.json")
    assert s.format == "mapping" and s.mapping == Path("m.json") and not s.serial


@pytest.mark.parametrize("spec, what", [
    ("", "empty UWB source"),
    ("serial:?format=qorvo-cli", "serial: without a port"),
    ("serial:/dev/ttyACM0", "a serial port needs \\?format=F"),
    ("serial:/dev/ttyACM0?format=decawave", "unknown UWB format 'decawave'"),
    ("serial:/dev/ttyACM0?format=mapping", "format mapping needs &mapping=M.json"),
    ("log.txt?format=qorvo-cli&mapping=m.json", "&mapping= is for format mapping"),
    ("serial:/dev/ttyACM0?format=nxp-demo&baud=fast", "baud='fast' is not a positive"),
    ("uwb.csv?baud=9600", "baud= is for a serial port"),
    ("serial:/dev/ttyACM0?fmt=qorvo-cli", "unknown option 'fmt'"),
    ("serial:/dev/ttyACM0?format", "option 'format' is not key=value"),
    ("?format=qorvo-cli", "no file before"),
])
def test_bad_specs_name_the_problem(spec, what):
    with pytest.raises(ValueError, match=what):
        UwbSource(spec, Clock())


def test_concat_readings_pads_missing_columns():
    a = UwbReadings(t_s=[0.0], tag_id=["a"], range_m=[1.0], azimuth_rad=[0.0],
                    elevation_rad=[0.0], features={"rssi_dbm": [-60.0]},
                    extra={"status": np.array(["ok"], object)})
    b = UwbReadings(t_s=[1.0], tag_id=["b"], range_m=[np.nan], azimuth_rad=[np.nan],
                    elevation_rad=[np.nan], features={"snr_db": [3.0], "status": [np.nan]})
    r = concat_readings([a, b], features=["fp_power_dbm"])
    assert sorted(r.features) == ["fp_power_dbm", "rssi_dbm", "snr_db"]
    np.testing.assert_array_equal(r.features["rssi_dbm"], [-60.0, np.nan])
    np.testing.assert_array_equal(r.features["snr_db"], [np.nan, 3.0])
    assert r.extra["status"].tolist() == ["ok", ""]  # text in one table: text in all
