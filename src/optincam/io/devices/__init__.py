"""UWB device readers: a device's own output -> a spec-conformant ``uwb.csv``.

Each format has one module with a ``read(path, options) -> list[Measurement]``; units are
normalised at read time (metres, degrees, seconds) and failed rounds are kept as failed
rows. :func:`convert` reads, checks and writes; ``optincam uwb convert`` is its command
line (:mod:`optincam.io.devices.cli`). What the columns hold, and how the sensor and host
clocks map onto ``t_s``: :mod:`optincam.io.devices.common`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from optincam.io.devices import fira_uci, mapping, nxp_demo, qorvo_cli
from optincam.io.devices.common import (
    AOA_MODES,
    TIME_SOURCES,
    Measurement,
    ReadOptions,
    to_readings,
)
from optincam.io.tables import UwbReadings

__all__ = ["AOA_MODES", "FORMATS", "TIME_SOURCES", "DeviceFormat", "Measurement",
           "ReadOptions", "convert", "read_device", "read_readings", "to_readings"]


@dataclass(frozen=True)
class DeviceFormat:
    """A device format: its name, reader and one line about its input."""

    name: str
    read: Callable[[Path, ReadOptions], list[Measurement]]
    summary: str


#: Format name -> reader.
FORMATS: dict[str, DeviceFormat] = {f.name: f for f in (
    DeviceFormat("fira-uci", fira_uci.read,
                 "FiRa UCI SESSION_INFO_NTF packets: binary stream or hex lines"),
    DeviceFormat("qorvo-cli", qorvo_cli.read,
                 "Qorvo DWM3001CDK CLI firmware log (SESSION_INFO_NTF: {...} lines)"),
    DeviceFormat("nxp-demo", nxp_demo.read,
                 "NXP UWB IoT SDK demo log (TMLUWB :RX < :RECV packet lines)"),
    DeviceFormat("mapping", mapping.read,
                 "any CSV / JSON-lines log with a JSON mapping file (--mapping)"),
)}


def read_device(fmt: str, path: str | Path, options: ReadOptions | None = None
                ) -> list[Measurement]:
    """The measurements of ``path`` in device format ``fmt`` (a key of :data:`FORMATS`)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown UWB device format {fmt!r} (known: {', '.join(FORMATS)})")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    return FORMATS[fmt].read(path, options or ReadOptions())


def convert(fmt: str, src: str | Path, out: str | Path, options: ReadOptions | None = None,
            time: str = "auto", anchor_id: str = "0") -> UwbReadings:
    """Read ``src`` in format ``fmt`` and write ``out`` (uwb.csv), atomically.

    The file written is read back with :meth:`UwbReadings.from_csv` before this returns,
    so what it returns is what optincam will read.

    Raises:
        InputFileError: ``src`` (or the mapping file) is malformed, truncated, or holds a
            value uwb.csv cannot.
    """
    readings = to_readings(src, read_device(fmt, src, options), time=time,
                           anchor_id=anchor_id)
    readings.to_csv(out)
    return UwbReadings.from_csv(out)


def read_readings(path: str | Path, fmt: str | None = None,
                  options: ReadOptions | None = None, anchor_id: str = "0") -> UwbReadings:
    """The readings of a ``uwb.csv`` (``fmt`` None or ``uwb-csv``) or of a device log in
    format ``fmt`` (its times as ``uwb convert --time auto`` takes them), in time order.

    Raises:
        InputFileError: The file is malformed (named with its line or byte offset).
    """
    if fmt in (None, "uwb-csv"):
        rows = UwbReadings.from_csv(path)
    else:
        rows = to_readings(path, read_device(fmt, path, options), time="auto",
                           anchor_id=anchor_id)
    return rows.sorted_by_time()
