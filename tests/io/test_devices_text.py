"""UWB device readers for text logs: ``qorvo-cli`` and ``mapping``.

The Qorvo fixture follows the printf calls of ``fira_session_info_ntf_twr_cb`` in Qorvo's
DW3_QM33_SDK, ``Src/Apps/Src/fira/fira_app.c`` (GitHub copy
``eladc-git/UWB-DUZ_DW3_QM33``): ``SESSION_INFO_NTF: {session_handle=%u, sequence_number=
%u, block_index=%u, n_measurements=%d``, then per measurement ``\\r\\n\\r [mac_address=
0x%04x, status="%s"`` (+ ``, distance[cm]=%d``, ``, loc_az_pdoa=%0.2f, loc_az=%0.2f``,
``, loc_el_pdoa=..., loc_el=...``, ``, rmt_az=...``, ``, rmt_el=...``, ``, RSSI[dBm]=
%0.1f`` on SUCCESS) and ``]``, ``;`` between measurements, ``}\\r\\n`` at the end.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from optincam.cli.main import main
from optincam.io import InputFileError, UwbReadings
from optincam.io.devices import ReadOptions, read_device, to_readings

PARAMS = ("FiRa Session Parameters: {\r\nSESSION_ID: 42,\r\nCHANNEL_NUMBER: 9,\r\n"
          "RANGING_DURATION [ms]: 200,\r\nSLOTS_PER_RR: 25\r\n}\r\nok\r\n")
NTF_TWO = ('SESSION_INFO_NTF: {session_handle=1, sequence_number=39, block_index=40, '
           'n_measurements=2\r\n\r [mac_address=0x0001, status="SUCCESS", distance[cm]=71, '
           'loc_az_pdoa=-3.51, loc_az=12.30, loc_el_pdoa=1.02, loc_el=-4.10, rmt_az=5.00, '
           'RSSI[dBm]=-62.5];\r\n\r [mac_address=0x000a, status="RX_TIMEOUT"]}\r\n')
NTF_ONE = ('SESSION_INFO_NTF: {session_handle=1, sequence_number=40, block_index=41, '
           'n_measurements=1 [mac_address=0x0001, status="SUCCESS", distance[cm]=250]}\r\n')
STATUS = 'SESSION_STATUS_NTF: {state="ACTIVE", reason="State change with session ' \
         'management commands"}\r\n'


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_bytes(text.encode())
    return p


def test_qorvo_cli_log(tmp_path):
    p = write(tmp_path, "q.log", PARAMS + STATUS + NTF_TWO + NTF_ONE)
    ms = read_device("qorvo-cli", p)
    assert [(m.tag_id, m.status) for m in ms] == [("0x0001", "ok"), ("0x000A", "rx_timeout"),
                                                 ("0x0001", "ok")]
    a, b, c = ms
    assert a.range_m == pytest.approx(0.71) and c.range_m == pytest.approx(2.5)
    assert a.azimuth_deg == pytest.approx(12.3) and a.elevation_deg == pytest.approx(-4.1)
    assert a.features["rssi_dbm"] == -62.5 and a.info["rmt_az"] == 5.0
    assert math.isnan(b.range_m) and math.isnan(c.azimuth_deg)  # no loc_az: range-only
    # sensor time: block_index x RANGING_DURATION (200 ms from the parameters block)
    assert [m.sensor_t_s for m in ms] == pytest.approx([8.0, 8.0, 8.2])
    assert [m.line for m in ms] == [10, 11, 12]
    r = to_readings(p, ms)
    assert r.failed.tolist() == [False, True, False]
    assert r.range_only.tolist() == [False, False, True]


def test_qorvo_cli_block_ms_host_time_and_aoa(tmp_path):
    text = "[12:00:01.250] " + NTF_ONE + "1712000000.5 " + NTF_ONE.replace("=41", "=42")
    p = write(tmp_path, "q.log", text)
    ms = read_device("qorvo-cli", p, ReadOptions(block_ms=100))
    assert [m.sensor_t_s for m in ms] == pytest.approx([4.1, 4.2])
    assert [m.host_t_s for m in ms] == pytest.approx([43201.25, 1712000000.5])
    (m,) = read_device("qorvo-cli", write(tmp_path, "n.log", NTF_TWO),
                       ReadOptions(aoa="none"))[:1]
    assert math.isnan(m.azimuth_deg) and math.isnan(m.elevation_deg)
    # no block duration anywhere and no host time: no time for t_s
    with pytest.raises(InputFileError, match=r"n.log:2: tag 0x0001: no time"):
        to_readings(tmp_path / "n.log", read_device("qorvo-cli", tmp_path / "n.log"))


@pytest.mark.parametrize("text, line, what", [
    (NTF_TWO.replace("n_measurements=2", "n_measurements=3"), 1,
     "n_measurements=3 but holds 2"),
    (NTF_TWO[:-3], 1, "the file ends before its closing '}'"),
    (NTF_TWO[:120] + "\r\n" + NTF_ONE, 1, "no closing '}' before the next one on line"),
    (NTF_ONE.replace("distance[cm]=250", "distance[cm]=2x0"), 1,
     "distance[cm]='2x0' is not a number"),
    (NTF_ONE.replace(", distance[cm]=250", ""), 1, "status SUCCESS without distance[cm]"),
    ("garbage " + NTF_ONE, 1, "text before SESSION_INFO_NTF: ('garbage')"),
    ("SESSION_INFO_NTF: {session=1}\r\n", 1, "SESSION_INFO_NTF without"),
    (STATUS + NTF_ONE.replace("distance[cm]=250", "distance[cm]=-5"), 2,
     "range -0.05 m is not a distance"),
])
def test_qorvo_cli_errors_name_the_line(tmp_path, text, line, what):
    p = write(tmp_path, "q.log", text)
    with pytest.raises(InputFileError) as e:
        to_readings(p, read_device("qorvo-cli", p, ReadOptions(block_ms=200)))
    assert e.value.line == line and what in str(e.value), str(e.value)


MAPPING = {"columns": {"mac": "tag_id", "dist_cm": "range_m", "az": "azimuth_deg",
                       "el": "elevation_deg", "st": "status", "rssi": "rssi_dbm"},
           "scale": {"dist_cm": 0.01}, "sensor_time": {"column": "ts", "unit": "ms"},
           "ok_status": ["SUCCESS"]}
CSV = ("ts,mac,dist_cm,az,el,st,rssi,ignored\n"
       "1000,A,150,10,-5,SUCCESS,-70,x\n"
       "1100,B,,,,RX_TIMEOUT,,y\n"
       "1200,A,160,,,success,-71,z\n"
       "1300,B,0,0,0,33,,w\n")


def test_mapping_csv_round_trip_through_cli(tmp_path, capsys):
    mp = tmp_path / "m.json"
    mp.write_text(json.dumps(MAPPING))
    src = write(tmp_path, "log.csv", CSV)
    out = tmp_path / "uwb.csv"
    assert main(["uwb", "convert", "--format", "mapping", "--mapping", str(mp), str(src),
                 str(out)]) == 0
    r = UwbReadings.from_csv(out)
    assert r.t_s.tolist() == [1.0, 1.1, 1.2, 1.3]
    assert r.tag_id.tolist() == ["A", "B", "A", "B"]
    assert r.range_m[0] == pytest.approx(1.5) and r.range_m[2] == pytest.approx(1.6)
    assert r.failed.tolist() == [False, True, False, True]
    assert r.azimuth_rad[0] == pytest.approx(np.deg2rad(10)) and np.isnan(r.azimuth_rad[2])
    assert r.extra["status"].tolist() == ["ok", "rx_timeout", "ok", "status_33"]
    assert sorted(r.features) == ["rssi_dbm"] and "ignored" not in r.extra
    assert "4 readings of 2 tag(s)" in capsys.readouterr().out


def test_mapping_jsonl_radians_iso_host_time_and_no_status(tmp_path):
    mp = {"columns": {"id": "tag_id", "r": "range_m", "a": "azimuth_deg", "q": "snr_db"},
          "angles": "rad", "host_time": {"column": "when", "unit": "iso"}}
    (tmp_path / "m.json").write_text(json.dumps(mp))
    rows = [{"id": "7", "r": 2.0, "a": math.pi / 4, "q": 12, "when": "2024-01-01T00:00:01Z"},
            {"id": "7", "r": None, "a": None, "q": None, "when": "2024-01-01T00:00:02Z"}]
    src = write(tmp_path, "log.jsonl", "\n".join(json.dumps(x) for x in rows) + "\n")
    ms = read_device("mapping", src, ReadOptions(mapping=tmp_path / "m.json"))
    assert ms[0].azimuth_deg == pytest.approx(45.0) and ms[0].features["snr_db"] == 12
    assert ms[1].status == "failed" and math.isnan(ms[1].range_m)
    assert ms[1].host_t_s - ms[0].host_t_s == pytest.approx(1.0)
    r = to_readings(src, ms)
    assert r.t_s[0] == pytest.approx(1704067201.0) and r.failed.tolist() == [False, True]


@pytest.mark.parametrize("change, what", [
    ({"columns": {"mac": "tag_id"}}, "maps no source column to 'range_m'"),
    ({"columns": {**MAPPING["columns"], "x": "nlos"}}, "cannot map to ['nlos']"),
    ({"sensor_time": {"column": "ts", "unit": "hours"}}, "'sensor_time' must be"),
    ({"sensor_time": None}, "give 'sensor_time' or 'host_time'"),
])
def test_mapping_file_errors_name_the_mapping(tmp_path, change, what):
    mp = {k: v for k, v in {**MAPPING, **change}.items() if v is not None}
    (tmp_path / "m.json").write_text(json.dumps(mp))
    src = write(tmp_path, "log.csv", CSV)
    with pytest.raises(InputFileError) as e:
        read_device("mapping", src, ReadOptions(mapping=tmp_path / "m.json"))
    assert str(e.value).startswith(str(tmp_path / "m.json")) and what in str(e.value)


@pytest.mark.parametrize("bad_row, what", [
    ("1400,A,abc,,,SUCCESS,,q", "column 'dist_cm': 'abc' is not a number"),
    ("1400,A,,,,SUCCESS,,q", "column 'dist_cm': empty value"),
    ("1400,A,100,,,SUCCESS,,q,extra", "9 fields, the header has 8"),
    (",A,100,,,SUCCESS,,q", "column 'ts': empty value"),
])
def test_mapping_data_errors_name_the_line(tmp_path, bad_row, what):
    (tmp_path / "m.json").write_text(json.dumps(MAPPING))
    src = write(tmp_path, "log.csv", CSV + bad_row + "\n")
    with pytest.raises(InputFileError) as e:
        read_device("mapping", src, ReadOptions(mapping=tmp_path / "m.json"))
    assert e.value.line == 6 and what in str(e.value), str(e.value)
