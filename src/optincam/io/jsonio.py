"""Reading the spec's JSON files (``camera.json``, ``calibration.json``) with clear errors."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from optincam.geometry.camera import CameraModel
from optincam.io.csvio import read_utf8
from optincam.io.errors import InputFileError

CAMERA_KEYS = ("image_size", "K", "dist", "R", "t")


def _parse_int(text: str) -> int | float:
    # Python refuses to turn more than 4300 digits into an int (ValueError from json) and a
    # big int overflows float() later (OverflowError): such a number reads as a float
    # (inf beyond 1e308), which the readers' finite checks refuse.
    return int(text) if len(text) <= 100 else float(text)


def read_json(path: str | Path, what: str) -> Any:
    """The parsed contents of a JSON file (a UTF-8 BOM is allowed).

    Args:
        path: The file.
        what: What it holds, for messages (``camera``, ``calibration``).

    Raises:
        InputFileError: Missing file, not UTF-8, not JSON (with the line), nested too deeply.
    """
    path = Path(path)
    text = read_utf8(path, what)
    try:
        return json.loads(text, parse_int=_parse_int)
    except json.JSONDecodeError as e:
        raise InputFileError(path, f"invalid JSON: {e.msg}", e.lineno) from None
    except RecursionError:
        raise InputFileError(path, "invalid JSON: nested too deeply") from None


def numbers_only(value: Any) -> bool:
    """Whether a JSON value is a number or (nested) lists of numbers only (``true`` and
    ``"1.5"`` are not numbers, though numpy would read them as such)."""
    if isinstance(value, list):
        return all(numbers_only(v) for v in value)
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def camera_from_dict(d: Any, path: str | Path, key: str | None = None) -> CameraModel:
    """A camera from its JSON form (``camera.json``, or ``calibration.json``'s ``camera``).

    :meth:`CameraModel.from_dict` with the values' types checked first and any other error
    of it as an :class:`InputFileError`.

    Args:
        d: The parsed JSON value.
        path: The file, for errors.
        key: The key holding the camera in the file (named in errors), or None.
    """
    where = "" if key is None else f"key '{key}': "
    if isinstance(d, dict):
        for k in CAMERA_KEYS:
            if k in d and not numbers_only(d[k]):
                raise InputFileError(path, f"{where}'{k}' must hold numbers only, got "
                                           f"{d[k]!r:.60}")
    try:
        with np.errstate(all="ignore"):  # huge values: not a rotation, without a warning
            return CameraModel.from_dict(d, path)
    except InputFileError as e:
        raise InputFileError(path, where + e.problem, e.line) from None
    except (TypeError, ValueError, OverflowError) as e:
        raise InputFileError(path, f"{where}camera: {e}") from None


def read_camera(path: str | Path) -> CameraModel:
    """Read ``camera.json``."""
    return camera_from_dict(read_json(path, "camera"), path)
