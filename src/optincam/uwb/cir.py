"""DW1000 channel impulse responses: DecaRanging log reader and NLoS features.

The DecaRanging application ("DecaWaveAllAccum" logs) writes one block per received
packet::

    RX OK WInd(0735), HLP(0745.3125), PSC(0274), ..., RSL(-078.9641), FSL(-081.7507), RSMPL(31)
    Accum Len 1016
    -24, 100
    ...                      (1016 lines ``real, imag``: the accumulator, ~1 ns per tap)

interleaved with ranging results, frame dumps and blank lines. Failed receptions are
logged as ``RX E...`` / ``RX EC...`` blocks (no first-path index); they are counted, not
returned. :func:`read_decaranging_log` returns the good packets as columnar arrays and
:func:`cir_features` turns them into physically motivated per-packet features for the
NLoS detector (:mod:`optincam.uwb.nlos`). :func:`load_kolakowski` reads the whole
Kolakowski (2018) apartment data set (``labels.csv`` plus ``N.log`` files).
"""

from __future__ import annotations

import csv
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from optincam.io.errors import InputFileError

__all__ = [
    "TAP_NS",
    "CirPackets",
    "cir_features",
    "load_kolakowski",
    "read_decaranging_log",
]

#: Duration of one accumulator tap: half a period of the 499.2 MHz chipping clock.
TAP_NS = 1.0e9 / (2.0 * 499.2e6)

# Header fields read from an ``RX OK`` line, with the base their digits are written in
# (None: decimal float). WInd, PSC are decimal counts; NTH and RSMPL are hex registers.
_HEADER_FIELDS: dict[str, int | None] = {
    "WInd": 10,
    "HLP": None,
    "PSC": 10,
    "NTH": 16,
    "RSL": None,
    "FSL": None,
    "RSMPL": 16,
}
_FIELD_RE = re.compile(r"(\w+)\(([^)]*)\)")
_ACCUM_PREFIX = "Accum Len"

# Feature-extraction geometry, in taps relative to the first-path index.
_NOISE_GUARD = 16  # noise floor from taps ending this far before the first path
_MIN_NOISE_TAPS = 32  # fewer noise taps than this -> noise-based features are NaN
_FP_TAPS = 3  # first-path amplitude: strongest of the taps floor(fp) .. floor(fp)+2
_PRE = 2  # windows start this many taps before floor(fp) (leading edge)
_WINDOW = 64  # main analysis window after the first path (~64 ns, ~19 m excess path)
_PEAK_FRACTION = 0.3  # a "significant" peak reaches this fraction of the strongest one
_ENERGY_BANDS = ((0, 4), (4, 16), (16, 64))  # ns-ish bands after the first path, in taps


@dataclass(frozen=True)
class CirPackets:
    """Good packets of one DecaRanging log, as columns (N packets, L taps).

    Attributes:
        source: The file the packets came from ("" for in-memory data).
        cir: (N, L) complex64 accumulator (raw ADC-scale units, summed over the preamble).
        first_path_index: (N,) float64 hardware first-path index (``HLP``), in taps.
        rsl_dbm: (N,) float64 estimated received signal level (``RSL``), dBm.
        fsl_dbm: (N,) float64 estimated first-path signal level (``FSL``), dBm.
        preamble_count: (N,) float64 accumulated preamble symbols (``PSC``).
        window_index: (N,) float64 accumulator window index (``WInd``); NaN if absent.
        nth: (N,) float64 raw ``NTH`` register value (hex in the log); NaN if absent.
        rsmpl: (N,) float64 raw ``RSMPL`` register value (hex in the log); NaN if absent.
        n_skipped: Blocks dropped as malformed (bad header, wrong or truncated CIR).
        n_rx_errors: ``RX E...`` (failed reception) blocks, not returned.
    """

    source: str
    cir: np.ndarray
    first_path_index: np.ndarray
    rsl_dbm: np.ndarray
    fsl_dbm: np.ndarray
    preamble_count: np.ndarray
    window_index: np.ndarray
    nth: np.ndarray
    rsmpl: np.ndarray
    n_skipped: int = 0
    n_rx_errors: int = 0

    def __len__(self) -> int:
        return int(self.cir.shape[0])

    @property
    def cir_length(self) -> int:
        """Number of taps L per CIR."""
        return int(self.cir.shape[1])


def _parse_header(line: str) -> dict[str, float] | None:
    """Numeric fields of an ``RX OK`` line, or None if a required one is missing/bad."""
    raw = dict(_FIELD_RE.findall(line))
    out: dict[str, float] = {}
    for name, base in _HEADER_FIELDS.items():
        text = raw.get(name)
        if text is None:
            out[name] = np.nan
            continue
        try:
            out[name] = float(text) if base is None else float(int(text, base))
        except ValueError:
            out[name] = np.nan
    if not all(np.isfinite(out[k]) for k in ("HLP", "RSL", "FSL")):
        return None
    return out


def _parse_block(lines: list[str], start: int, length: int) -> np.ndarray | None:
    """Parse ``length`` lines ``re, im`` from ``lines[start:]``; None if malformed.

    Returns:
        (length, 2) float32 array, or None (truncated block, stray text, bad numbers).
    """
    block = lines[start : start + length]
    if len(block) != length:
        return None
    text = "\n".join(block)
    if text.count(",") != length:  # exactly one separator per line
        return None
    text = text.replace(",", " ")
    try:  # DecaRanging writes integers; integer parsing is ~4x faster than float
        values = np.fromstring(text, dtype=np.int64, sep=" ").astype(np.float32)
    except ValueError:
        try:
            values = np.fromstring(text, dtype=np.float32, sep=" ")
        except ValueError:  # stray text inside the block
            return None
    if values.size != 2 * length or not np.all(np.isfinite(values)):
        return None
    return values.reshape(length, 2)


def read_decaranging_log(path: str | Path) -> CirPackets:
    """Read the received packets of a DecaRanging accumulator log.

    Every ``RX OK`` header followed by ``Accum Len L`` and L lines ``real, imag`` gives
    one packet. Blocks with a bad header, a truncated or corrupted CIR, or a CIR length
    other than the file's most common one are skipped and counted (``n_skipped``); failed
    receptions (``RX E...``) are counted in ``n_rx_errors``. The reader never fails on
    a malformed block.

    Args:
        path: The ``.log`` file (ASCII, CRLF or LF line ends).

    Returns:
        The good packets, columnar (see :class:`CirPackets`).

    Raises:
        InputFileError: (a ValueError) the file cannot be read or holds no valid packet.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("ascii", errors="replace")
    except OSError as exc:
        raise InputFileError(path, f"cannot read DecaRanging log: {exc}") from exc
    lines = text.splitlines()

    headers: list[dict[str, float]] = []
    blocks: list[np.ndarray] = []
    n_skipped = 0
    n_rx_errors = 0
    n_lines = len(lines)
    i = 0
    while i < n_lines:
        line = lines[i]
        i += 1
        if not line.startswith("RX OK"):
            if line.startswith("RX E"):
                n_rx_errors += 1
            elif line.startswith(_ACCUM_PREFIX) and (
                i < 2 or not lines[i - 2].startswith(("RX OK", "RX E"))
            ):
                n_skipped += 1  # a CIR block with no packet header in front of it
            continue
        header = _parse_header(line)
        accum = lines[i] if i < n_lines else ""
        if header is None or not accum.startswith(_ACCUM_PREFIX):
            n_skipped += 1
            continue
        try:
            length = int(accum[len(_ACCUM_PREFIX) :].strip())
        except ValueError:
            n_skipped += 1
            continue
        block = _parse_block(lines, i + 1, length) if length > 0 else None
        if block is None:
            n_skipped += 1  # rescan its lines: a truncated block may hide the next header
            i += 1
            continue
        headers.append(header)
        blocks.append(block)
        i += 1 + length

    if blocks:
        common_len = Counter(b.shape[0] for b in blocks).most_common(1)[0][0]
        keep = [k for k, b in enumerate(blocks) if b.shape[0] == common_len]
        n_skipped += len(blocks) - len(keep)
        blocks = [blocks[k] for k in keep]
        headers = [headers[k] for k in keep]
    if not blocks:
        raise InputFileError(
            path,
            f"no valid 'RX OK' packet with a CIR block ({n_skipped} malformed, "
            f"{n_rx_errors} reception errors)",
        )

    raw = np.stack(blocks)  # (N, L, 2)
    cir = (raw[..., 0] + 1j * raw[..., 1]).astype(np.complex64)

    def column(name: str) -> np.ndarray:
        return np.fromiter((h[name] for h in headers), dtype=np.float64, count=len(headers))

    return CirPackets(
        source=str(path),
        cir=cir,
        first_path_index=column("HLP"),
        rsl_dbm=column("RSL"),
        fsl_dbm=column("FSL"),
        preamble_count=column("PSC"),
        window_index=column("WInd"),
        nth=column("NTH"),
        rsmpl=column("RSMPL"),
        n_skipped=n_skipped,
        n_rx_errors=n_rx_errors,
    )


def _db(num: np.ndarray, den: np.ndarray, power: bool) -> np.ndarray:
    """10·log10 (power) or 20·log10 (amplitude) of num/den; NaN where undefined."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.asarray(num, dtype=np.float64) / np.asarray(den, dtype=np.float64)
        out = (10.0 if power else 20.0) * np.log10(ratio)
    out[~np.isfinite(out)] = np.nan
    return out


def cir_features(packets: CirPackets) -> dict[str, np.ndarray]:
    """Per-packet NLoS features from the CIR around the first path (vectorised).

    All windows are anchored at the hardware first-path index fp (``HLP``). The noise
    floor is the RMS amplitude of the taps ending ``16`` taps before fp; powers inside
    windows are noise-corrected (noise power subtracted, floored at zero) before they
    enter ratios and delay statistics. Under LoS the direct path is strong and early:
    high first-path share of the energy, small rise time, compact delay profile; under
    NLoS the first path is attenuated and the energy spreads over later reflections.

    Args:
        packets: Packets from :func:`read_decaranging_log` (N packets, L taps).

    Returns:
        Dict of (N,) float64 arrays (NaN where a feature is undefined, e.g. fp too close
        to the start of the accumulator for a noise estimate):

        - ``rsl_dbm``, ``fsl_dbm``: receiver's total / first-path level estimates.
        - ``rsl_minus_fsl_db``: their difference (large under NLoS).
        - ``preamble_count``: accumulated preamble symbols.
        - ``noise_level_db``: noise RMS per preamble symbol, dB.
        - ``fp_snr_db``, ``peak_snr_db``: first-path / strongest amplitude over noise.
        - ``peak_to_fp_ratio_db``: strongest amplitude over first-path amplitude.
        - ``fp_energy_ratio_db``: power in the first-path taps over the window energy.
        - ``rise_time_ns``: delay from fp to the strongest tap.
        - ``mean_excess_delay_ns``, ``rms_delay_spread_ns``: power-delay-profile moments.
        - ``kurtosis``: kurtosis of the amplitude in the window.
        - ``n_peaks``: local maxima reaching 30 % of the strongest amplitude.
        - ``energy_frac_A_Bns``: share of the window energy A..B taps after fp.
    """
    amp = np.abs(packets.cir).astype(np.float64)  # (N, L)
    n, length = amp.shape
    fp = np.asarray(packets.first_path_index, dtype=np.float64)
    fp_ok = np.isfinite(fp) & (fp >= 0) & (fp < length)
    i_fp = np.where(fp_ok, np.floor(np.where(fp_ok, fp, 0.0)), 0).astype(np.int64)
    rows = np.arange(n)[:, None]
    taps = np.arange(length)[None, :]

    # Noise floor: RMS amplitude of the taps well before the first path.
    noise_mask = taps < (i_fp - _NOISE_GUARD)[:, None]
    n_noise = noise_mask.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        noise_pow = (amp**2 * noise_mask).sum(axis=1) / n_noise
    noise_pow[(n_noise < _MIN_NOISE_TAPS) | ~fp_ok] = np.nan
    noise_rms = np.sqrt(noise_pow)

    # Analysis window: taps floor(fp) - PRE .. floor(fp) + WINDOW - 1 (clipped to L).
    offsets = np.arange(-_PRE, _WINDOW)
    idx = i_fp[:, None] + offsets[None, :]
    valid = fp_ok[:, None] & (idx >= 0) & (idx < length)
    win = np.where(valid, amp[rows, np.clip(idx, 0, length - 1)], 0.0)  # (N, PRE+WINDOW)
    win_pow = np.clip(win**2 - np.nan_to_num(noise_pow)[:, None], 0.0, None) * valid
    delay_ns = (idx - fp[:, None]) * TAP_NS  # per-tap delay after the first path

    fp_cols = slice(_PRE, _PRE + _FP_TAPS)
    fp_amp = win[:, fp_cols].max(axis=1)
    peak_col = win.argmax(axis=1)
    peak_amp = win[np.arange(n), peak_col]
    rise_ns = delay_ns[np.arange(n), peak_col]

    total = win_pow.sum(axis=1)
    fp_pow = win_pow[:, fp_cols].sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        weights = win_pow / total[:, None]
        med = (weights * delay_ns).sum(axis=1)
        rms_ds = np.sqrt(np.clip((weights * (delay_ns - med[:, None]) ** 2).sum(axis=1), 0, None))

        # Kurtosis of the amplitude over the valid window taps after the first path.
        post = win[:, _PRE:]
        post_valid = valid[:, _PRE:]
        cnt = post_valid.sum(axis=1)
        mu = (post * post_valid).sum(axis=1) / cnt
        dev = (post - mu[:, None]) * post_valid
        var = (dev**2).sum(axis=1) / cnt
        kurt = (dev**4).sum(axis=1) / cnt / var**2

    # Significant peaks: local maxima (strictly above the left, not below the right
    # neighbour) reaching a fraction of the strongest amplitude.
    mid = win[:, 1:-1]
    is_peak = (mid > win[:, :-2]) & (mid >= win[:, 2:]) & valid[:, 1:-1]
    is_peak &= mid >= _PEAK_FRACTION * peak_amp[:, None]
    n_peaks = is_peak.sum(axis=1).astype(np.float64)

    feats: dict[str, np.ndarray] = {
        "rsl_dbm": np.asarray(packets.rsl_dbm, dtype=np.float64),
        "fsl_dbm": np.asarray(packets.fsl_dbm, dtype=np.float64),
        "rsl_minus_fsl_db": np.asarray(packets.rsl_dbm - packets.fsl_dbm, dtype=np.float64),
        "preamble_count": np.asarray(packets.preamble_count, dtype=np.float64),
        "noise_level_db": _db(noise_rms, packets.preamble_count, power=False),
        "fp_snr_db": _db(fp_amp, noise_rms, power=False),
        "peak_snr_db": _db(peak_amp, noise_rms, power=False),
        "peak_to_fp_ratio_db": _db(peak_amp, fp_amp, power=False),
        "fp_energy_ratio_db": _db(fp_pow, total, power=True),
        "rise_time_ns": rise_ns,
        "mean_excess_delay_ns": med,
        "rms_delay_spread_ns": rms_ds,
        "kurtosis": kurt,
        "n_peaks": n_peaks,
    }
    for lo, hi in _ENERGY_BANDS:
        band = win_pow[:, _PRE + lo : _PRE + hi].sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            feats[f"energy_frac_{lo}_{hi}ns"] = band / total

    bad = ~fp_ok | ~np.isfinite(noise_rms)
    noise_based = (
        "noise_level_db", "fp_snr_db", "peak_snr_db", "fp_energy_ratio_db",
        "mean_excess_delay_ns", "rms_delay_spread_ns",
    ) + tuple(f"energy_frac_{lo}_{hi}ns" for lo, hi in _ENERGY_BANDS)
    for name in noise_based:
        feats[name] = np.where(bad, np.nan, feats[name])
    for name in ("peak_to_fp_ratio_db", "rise_time_ns", "kurtosis", "n_peaks"):
        feats[name] = np.where(fp_ok, feats[name], np.nan)
    for name, values in feats.items():
        values = np.asarray(values, dtype=np.float64)
        values[~np.isfinite(values)] = np.nan
        feats[name] = values
    return feats


_NLOS_LABELS = {"LOS": 0, "NLOS": 1, "NDP NLOS": 1}


def load_kolakowski(
    folder: str | Path,
) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """Read the Kolakowski (2018) apartment data set: features, labels and file groups.

    Reads ``labels.csv`` (``file_id,label``; ``LOS`` -> 0, ``NLOS`` / ``NDP NLOS`` -> 1)
    and every listed ``<file_id>.log`` that exists, in ``labels.csv`` order.

    Args:
        folder: The data set folder.

    Returns:
        (features, labels, group_file_id): features is a dict of (N,) float64 columns
        (see :func:`cir_features`); labels (N,) int64 0/1 (1 = NLoS); group_file_id
        (N,) int64 the file each packet came from (use it to group splits).

    Raises:
        InputFileError: labels.csv missing or malformed, an unknown label, no log present.
    """
    folder = Path(folder)
    labels_path = folder / "labels.csv"
    try:
        with labels_path.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InputFileError(labels_path, f"cannot read labels: {exc}") from exc
    parts: list[dict[str, np.ndarray]] = []
    labels: list[np.ndarray] = []
    groups: list[np.ndarray] = []
    for line_no, row in enumerate(rows, start=2):
        try:
            file_id = int(row["file_id"])
            label = _NLOS_LABELS[row["label"].strip().upper()]
        except (KeyError, ValueError, AttributeError) as exc:
            raise InputFileError(
                labels_path, f"expected file_id,label with label in {sorted(_NLOS_LABELS)}",
                line=line_no,
            ) from exc
        log = folder / f"{file_id}.log"
        if not log.is_file():
            continue
        packets = read_decaranging_log(log)
        parts.append(cir_features(packets))
        labels.append(np.full(len(packets), label, dtype=np.int64))
        groups.append(np.full(len(packets), file_id, dtype=np.int64))
    if not parts:
        raise InputFileError(folder, "none of the logs listed in labels.csv is present")
    features = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
    return features, np.concatenate(labels), np.concatenate(groups)
