"""DecaRanging CIR log reader and CIR features (synthetic logs, synthetic CIRs, real data)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from optincam.io.errors import InputFileError
from optincam.uwb.cir import (
    TAP_NS,
    CirPackets,
    cir_features,
    load_kolakowski,
    read_decaranging_log,
)

DATA = (
    Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "uwb_cir_kolakowski2018"
)
needs_data = pytest.mark.skipif(
    not (DATA / "labels.csv").is_file(),
    reason=f"real UWB CIR data set not available at {DATA}",
)

L = 64  # taps per synthetic CIR


def _header(hlp: float, psc: int, rsl: float, fsl: float, nth: str = "077A") -> str:
    return (
        f"RX OK WInd(0735), HLP({hlp:09.4f}), PSC({psc:04d}), SLP(0000.0000), "
        f"RC(0095 3B8FDBD7), DCR(0), DCI(0), NTH({nth}), T(83BD), RSL({rsl:09.4f}), "
        f"FSL({fsl:09.4f}), RSMPL(2F)"
    )


def _cir_lines(k: int) -> list[str]:
    return [f"{k * 100 + t}, {-t}" for t in range(L)]


def _synthetic_log(tmp_path: Path) -> Path:
    lines = [
        "File:x_DecaWaveAllAccum.log, created by DecaRanging MP Version 3.05",
        "Mode: 2, Chan 2, Code 9, PRF 64, Plength 1024, DataRate 1, PAC 2",
        "",
        "21 4B Rx time = 1.003088395769168e+001 953B8FDBD7",
        "RX DATA: 41cc4bcade35fa375e20320610c2fa375e2037061021dc2e",
    ]
    # Packet 0: good.
    lines += [_header(30.5, 274, -78.96, -81.75), f"Accum Len {L}", *_cir_lines(0), ""]
    # A failed reception (has a CIR, but no first path): counted, not returned.
    lines += [
        "RX E\x00 WInd(0735), PSC(0264), CE(0000), STO(0001), RSL(-078.4136), FSL(-081.8368)",
        f"Accum Len {L}", *_cir_lines(9), "",
    ]
    lines += ["Anchor ToF: 8.986 ns Dist: 2.693148 m", "@@ garbage \x7f line ##", ""]
    # Packet 1: truncated CIR (half the lines), then straight into packet 2.
    lines += [_header(31.0, 280, -80.0, -85.0), f"Accum Len {L}", *_cir_lines(1)[: L // 2]]
    # Packet 2: good, hex NTH with letters.
    lines += [_header(29.25, 300, -90.5, -99.25, "0ABC"), f"Accum Len {L}", *_cir_lines(2)]
    # Packet 3: garbage inside the CIR block.
    bad = _cir_lines(3)
    bad[10] = "12, abc"
    lines += [_header(30.0, 290, -81.0, -84.0), f"Accum Len {L}", *bad]
    # Packet 4: header with an infinite RSL (as DecaRanging writes it).
    lines += [_header(30.0, 290, -81.0, -84.0).replace("RSL(-081.0000)", "RSL(-001.#INF)"),
              f"Accum Len {L}", *_cir_lines(4)]
    # Packet 5: good; file ends with a truncated packet 6.
    lines += [_header(32.0, 310, -79.0, -80.0), f"Accum Len {L}", *_cir_lines(5), ""]
    lines += [_header(32.0, 310, -79.0, -80.0), f"Accum Len {L}", *_cir_lines(6)[:5]]
    path = tmp_path / "synthetic.log"
    path.write_bytes("\r\n".join(lines).encode("ascii"))
    return path


def test_reader_synthetic_log(tmp_path: Path) -> None:
    packets = read_decaranging_log(_synthetic_log(tmp_path))
    assert len(packets) == 3
    assert packets.n_skipped == 4  # truncated, garbage CIR, bad header, truncated at EOF
    assert packets.n_rx_errors == 1
    assert packets.cir.shape == (3, L) and packets.cir.dtype == np.complex64
    assert packets.cir_length == L
    np.testing.assert_allclose(packets.first_path_index, [30.5, 29.25, 32.0])
    np.testing.assert_allclose(packets.rsl_dbm, [-78.96, -90.5, -79.0])
    np.testing.assert_allclose(packets.fsl_dbm, [-81.75, -99.25, -80.0])
    np.testing.assert_allclose(packets.preamble_count, [274, 300, 310])
    np.testing.assert_allclose(packets.nth, [0x077A, 0x0ABC, 0x077A])
    np.testing.assert_allclose(packets.rsmpl, [0x2F] * 3)
    np.testing.assert_allclose(packets.window_index, [735] * 3)
    for row, k in enumerate((0, 2, 5)):
        np.testing.assert_array_equal(packets.cir[row].real, k * 100 + np.arange(L))
        np.testing.assert_array_equal(packets.cir[row].imag, -np.arange(L))
    assert packets.source.endswith("synthetic.log")


def test_reader_no_valid_packet(tmp_path: Path) -> None:
    path = tmp_path / "empty_run.log"
    path.write_text(f"File: nothing\nRX DATA: 00\n{_header(30, 1, -80, -81)}\nAccum Len 8\n1, 2\n")
    with pytest.raises(InputFileError, match="no valid") as info:
        read_decaranging_log(path)
    assert "empty_run.log" in str(info.value)
    assert isinstance(info.value, ValueError)
    with pytest.raises(InputFileError, match="missing.log"):
        read_decaranging_log(tmp_path / "missing.log")


def _packets(cir: np.ndarray, fp: np.ndarray) -> CirPackets:
    n = cir.shape[0]
    return CirPackets(
        source="", cir=cir.astype(np.complex64), first_path_index=fp.astype(float),
        rsl_dbm=np.full(n, -80.0), fsl_dbm=np.full(n, -85.0), preamble_count=np.full(n, 500.0),
        window_index=np.full(n, 735.0), nth=np.full(n, np.nan), rsmpl=np.full(n, np.nan),
    )


def _synthetic_cirs(rng: np.random.Generator) -> tuple[CirPackets, float]:
    """Row 0: LoS (strong first path, weak echoes). Row 1: NLoS (weak first path, late peak).

    Row 2: first path unknown (NaN). Row 3: first path too early for a noise estimate.
    """
    length, fp, sigma = 1016, 745, 10.0
    cir = sigma / np.sqrt(2) * (rng.normal(size=(4, length)) + 1j * rng.normal(size=(4, length)))
    cir[0, fp] += 1000.0
    cir[0, fp + 5] += 200.0
    cir[0, fp + 12] += 100.0
    cir[1, fp] += 100.0
    cir[1, fp + 10] += 1000.0
    cir[1, fp + 4 : fp + 40] += 300.0 * np.exp(-np.arange(36) / 15.0)
    cir[3, 5] += 1000.0
    return _packets(cir, np.array([fp, fp, np.nan, 5.0])), sigma


def test_features_physics() -> None:
    packets, sigma = _synthetic_cirs(np.random.default_rng(0))
    f = cir_features(packets)
    assert all(v.shape == (4,) and v.dtype == np.float64 for v in f.values())
    los, nlos = 0, 1
    assert f["fp_energy_ratio_db"][los] > -1.0  # almost all energy in the first path
    assert f["fp_energy_ratio_db"][nlos] < -10.0
    assert f["rise_time_ns"][los] == pytest.approx(0.0, abs=TAP_NS)
    assert f["rise_time_ns"][nlos] == pytest.approx(10 * TAP_NS, abs=TAP_NS)
    assert f["peak_to_fp_ratio_db"][los] == pytest.approx(0.0, abs=0.5)
    assert f["peak_to_fp_ratio_db"][nlos] > 15.0
    assert f["fp_snr_db"][los] == pytest.approx(20 * np.log10(1000 / sigma), abs=1.5)
    assert f["peak_snr_db"][nlos] > f["fp_snr_db"][nlos] + 15
    assert f["noise_level_db"][los] == pytest.approx(20 * np.log10(sigma / 500), abs=0.5)
    assert f["mean_excess_delay_ns"][nlos] > f["mean_excess_delay_ns"][los] + 5
    assert f["rms_delay_spread_ns"][nlos] > f["rms_delay_spread_ns"][los]
    assert f["energy_frac_0_4ns"][los] > 0.9 > 0.2 > f["energy_frac_0_4ns"][nlos]
    assert f["kurtosis"][los] > f["kurtosis"][nlos]
    assert f["n_peaks"][nlos] >= f["n_peaks"][los] >= 1
    assert f["rsl_minus_fsl_db"][los] == pytest.approx(5.0)
    fracs = sum(f[k] for k in ("energy_frac_0_4ns", "energy_frac_4_16ns", "energy_frac_16_64ns"))
    assert np.all(fracs[:2] <= 1.0 + 1e-9)
    # Unknown first path: every CIR feature NaN, the receiver's own levels kept.
    assert np.isnan(f["rise_time_ns"][2]) and np.isnan(f["fp_snr_db"][2])
    assert f["rsl_dbm"][2] == -80.0
    # First path at tap 5: no noise taps before it, so noise-based features are NaN.
    assert np.isnan(f["fp_snr_db"][3]) and np.isnan(f["fp_energy_ratio_db"][3])
    assert f["rise_time_ns"][3] == pytest.approx(0.0, abs=TAP_NS)


def test_features_scale_invariant_shapes() -> None:
    """Ratios and delays do not depend on the accumulator's absolute scale."""
    packets, _ = _synthetic_cirs(np.random.default_rng(1))
    scaled = _packets(packets.cir * 7.0, packets.first_path_index)
    a, b = cir_features(packets), cir_features(scaled)
    for name in ("fp_energy_ratio_db", "rise_time_ns", "peak_to_fp_ratio_db", "kurtosis",
                 "rms_delay_spread_ns", "fp_snr_db"):
        np.testing.assert_allclose(a[name][:2], b[name][:2], rtol=1e-4, atol=1e-4)


@needs_data
def test_real_log_plausible() -> None:
    packets = read_decaranging_log(DATA / "1.log")
    assert 100 <= len(packets) <= 2000
    assert packets.cir.shape == (len(packets), 1016)
    assert np.all((packets.rsl_dbm > -110) & (packets.rsl_dbm < -60))
    assert np.all((packets.fsl_dbm > -110) & (packets.fsl_dbm < -60))
    assert np.all((packets.first_path_index > 600) & (packets.first_path_index < 900))
    f = cir_features(packets)
    assert np.isfinite(f["fp_snr_db"]).mean() > 0.99
    assert np.nanmedian(f["fp_snr_db"]) > 20  # LoS file: clear first path


@needs_data
def test_load_kolakowski_real() -> None:
    features, labels, groups = load_kolakowski(DATA)
    assert len(np.unique(groups)) == 30
    assert set(np.unique(labels)) == {0, 1}
    assert all(v.shape == labels.shape for v in features.values())
    assert np.all(labels[groups == 1] == 0) and np.all(labels[groups == 3] == 1)
    # LoS packets have a larger share of energy in the first path than NLoS ones.
    ratio = features["fp_energy_ratio_db"]
    assert np.nanmedian(ratio[labels == 0]) > np.nanmedian(ratio[labels == 1]) + 3


def test_load_kolakowski_errors(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="labels.csv"):
        load_kolakowski(tmp_path)
    (tmp_path / "labels.csv").write_text("file_id,label\n1,LOS\n")
    with pytest.raises(InputFileError, match="none of the logs"):
        load_kolakowski(tmp_path)
    (tmp_path / "labels.csv").write_text("file_id,label\n1,SOMETIMES\n")
    with pytest.raises(InputFileError, match="labels.csv:2"):
        load_kolakowski(tmp_path)
