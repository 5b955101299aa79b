"""``calibration.json``: camera, anchor pose, tag height, head width, UKF noise, matching.

Keys (spec, "calibration.json"; a user may write the file by hand):

* ``camera`` and ``anchor``: required (nothing could stand in for them): missing, an
  :class:`InputFileError` naming the file and the key.
* ``version``: missing reads as version 1 (the only one).
* ``nlos_model``: null or missing means no NLoS switching (spec: ``R_los`` throughout).
* ``tag_height_m``, ``head_width_m``, ``clock_offset_s``, ``ukf`` (``R_los``, ``velocity_var``,
  ``height_var``; ``R_nlos`` where an ``nlos_model`` is given: without one it is never
  used) and ``matching`` (``c_th``, ``u_th``): the spec lists them and marks none of them
  optional, but it lists none as required either ("must never require more than is
  listed as required"). A missing one (or null) takes the default documented on
  :class:`Calibration` and its parts, *not silently*: each default taken is named in
  :attr:`Calibration.warnings`, which ``optincam run`` writes into ``run.json``'s
  ``warnings`` (and prints).
* optincam's own keys beyond the spec (``ukf.nlos_range_bias_m``, ``error_model``):
  optional, their defaults taken silently.

A present key of the wrong type or value (a string or ``true`` for a number, a list for
an object, NaN, a non-positive variance) is an :class:`InputFileError` naming the key.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from optincam.geometry.anchor import AnchorPose, check_rotation
from optincam.geometry.camera import CameraModel
from optincam.io.csvio import write_text_atomic
from optincam.io.errors import InputFileError
from optincam.io.jsonio import camera_from_dict, numbers_only, read_json

CALIBRATION_VERSION = 1


@dataclass(frozen=True)
class UkfNoise:
    """UKF noise parameters.

    Attributes:
        R_los: Observation variances in line of sight: ``(range m^2, azimuth rad^2,
            elevation rad^2)``. Default: 0.1 m and 4 degrees standard deviation.
        R_nlos: The same in non-line-of-sight. Default: 0.6 m and 20 degrees.
        velocity_var: Process-noise variance of the ground velocity (paper: 4.0 m^2).
        height_var: Process-noise variance of the tag height (paper: 0.25 m^2).
        nlos_range_bias_m: Expected excess range of a reading the NLoS detector calls NLoS
            (its first path arrives late, never early), subtracted before the update
            (default 0: none, as the paper; ``optincam calibrate`` measures it on the
            walk's outliers). Optional key of ``calibration.json``'s ``ukf``.
    """

    R_los: tuple[float, float, float] = (0.1**2, math.radians(4.0) ** 2,
                                         math.radians(4.0) ** 2)
    R_nlos: tuple[float, float, float] = (0.6**2, math.radians(20.0) ** 2,
                                          math.radians(20.0) ** 2)
    velocity_var: float = 4.0
    height_var: float = 0.25
    nlos_range_bias_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("R_los", "R_nlos"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"ukf.{name} must be 3 positive variances, got {v}")
            object.__setattr__(self, name, v)
        for name in ("velocity_var", "height_var"):
            x = float(getattr(self, name))
            if not (math.isfinite(x) and x > 0):
                raise ValueError(f"ukf.{name} must be positive, got {x}")
            object.__setattr__(self, name, x)
        b = float(self.nlos_range_bias_m)
        if not (math.isfinite(b) and b >= 0):
            raise ValueError(f"ukf.nlos_range_bias_m must be >= 0, got {b}")
        object.__setattr__(self, "nlos_range_bias_m", b)


@dataclass(frozen=True)
class MatchingParams:
    """Matching thresholds (paper Sec. V-A).

    Attributes:
        c_th: Largest admissible time-averaged Mahalanobis cost of a tag-tracklet pair.
        u_th: Tag moments whose covariance's largest eigenvalue (m^2) exceeds this are
            excluded from the costs.
    """

    c_th: float = 1.5
    u_th: float = 1.5

    def __post_init__(self) -> None:
        for name in ("c_th", "u_th"):
            x = float(getattr(self, name))
            if not (math.isfinite(x) and x > 0):
                raise ValueError(f"matching.{name} must be positive, got {x}")
            object.__setattr__(self, name, x)


@dataclass(frozen=True)
class ErrorModel:
    """The tag-to-carrier residual model (:mod:`optincam.matching.likelihood`).
    ``optincam calibrate`` fits it on the walking demonstration
    (:func:`optincam.calibration.error_model.fit_error_model`) and writes it into
    ``calibration.json``'s ``error_model``; these defaults are used only where a
    calibration has none.

    Attributes:
        white_sd_m: Per-axis sd of the residual beyond the states' own covariances that
            changes from frame to frame. Default 0.15 m: the spread of a head-width ground
            position at 5-10 m from the camera for a +-1 px head-box jitter (f_x ~ 1000
            px, head ~ 25 px wide).
        offset_sd_m: Per-axis sd of the part that persists (the offsets a UWB tag keeps
            from its carrier: multipath, body shadowing, an odd head size). Default 0.3 m:
            the offset a real Pozyx tag kept from its carrier's track (field notes, SDU
            2019).
        correlation_s: The residual's correlation time: moments closer than this are not
            independent evidence (each frame counts ``dt / correlation_s`` of one).
            Default 2.0 s: real UWB offsets persist "for many seconds at a time" (field
            notes); a tag filter's own memory is about 1 s.
        outlier_share: Probability that a moment's residual is an outlier (NLoS beyond the
            filter's model, a bad box). Default 0.05.
        outlier_sd_m: Extra per-axis sd of an outlier's residual. Default 2.0 m: an NLoS
            range bias of 1-3 m (the real CIR data's NLoS errors).
        velocity_sd_mps: Per-axis sd of the velocity residual (the tag's and the track's
            velocities, each a difference of positions over 1 s) beyond what the
            positions' covariances explain. Default 0.3 m/s: the difference of two
            positions 1 s apart, each with ~0.2 m of error that has partly decorrelated
            over that second.
        tag_cov_scale: The tag filter's ground covariance is multiplied by this in the
            residual's covariance: above 1 where the filter understates its own error, as
            measured on the walk (never below 1: a walk cannot show that the filter
            overstates a crowd's). Default 1.0: the filter taken at its word.
    """

    white_sd_m: float = 0.15
    offset_sd_m: float = 0.3
    correlation_s: float = 2.0
    outlier_share: float = 0.05
    outlier_sd_m: float = 2.0
    velocity_sd_mps: float = 0.3
    tag_cov_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("white_sd_m", "offset_sd_m", "correlation_s", "outlier_sd_m",
                     "velocity_sd_mps", "tag_cov_scale"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"error_model.{name} must be positive, got {v}")
            object.__setattr__(self, name, v)
        e = float(self.outlier_share)
        if not (0.0 <= e < 1.0):
            raise ValueError(f"error_model.outlier_share must be in [0, 1), got {e}")
        object.__setattr__(self, "outlier_share", e)

    @classmethod
    def from_dict(cls, d: dict) -> ErrorModel:
        """From ``calibration.json``'s ``error_model`` object (unknown keys refused)."""
        known = {f for f in cls.__dataclass_fields__}
        bad = sorted(set(d) - known)
        if bad:
            raise ValueError(f"error_model: unknown key(s) {', '.join(bad)}")
        for k, v in d.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"error_model.{k} must be a number, got {v!r}")
        return cls(**{k: float(v) for k, v in d.items()})

    def to_dict(self) -> dict:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class Calibration:
    """The system calibration.

    Attributes:
        camera: The camera model.
        anchor: The anchor's pose in the world frame.
        tag_height_m: Height of the tag above the ground (default 1.0 m).
        head_width_m: Average real head width w_r (default 0.16 m: a typical head-box
            width; the paper's fitted 0.30 absorbs its detector's box margins).
        clock_offset_s: ``t_camera = t_uwb + clock_offset_s`` (default 0).
        ukf: UKF noise.
        nlos_model: Path of the trained NLoS detector (absolute, resolved against the
            calibration file), or None for no switching.
        matching: Matching thresholds (the paper's program, ``--matcher paper``).
        error_model: The tag-to-carrier residual model fitted on the walk (key
            ``error_model``; None where the file has none: the matcher then takes
            :class:`ErrorModel`'s documented defaults).
        source: The file this was read from, if any.
        warnings: One message per default taken for a key the spec lists but the file
            lacks (module docstring), naming the file, the key and the default;
            ``optincam run`` records them in ``run.json``. Empty for a complete file.
    """

    camera: CameraModel
    anchor: AnchorPose
    tag_height_m: float = 1.0
    head_width_m: float = 0.16
    clock_offset_s: float = 0.0
    ukf: UkfNoise = field(default_factory=UkfNoise)
    nlos_model: Path | None = None
    matching: MatchingParams = field(default_factory=MatchingParams)
    error_model: ErrorModel | None = None
    source: Path | None = None
    warnings: tuple[str, ...] = field(default=(), compare=False, repr=False)

    def to_dict(self, relative_to: Path | None = None) -> dict:
        """The spec's JSON form; ``nlos_model`` relative to ``relative_to`` when given."""
        model = None
        if self.nlos_model is not None:
            model = Path(self.nlos_model)
            if relative_to is not None:
                try:
                    model = model.resolve().relative_to(Path(relative_to).resolve())
                except ValueError:
                    model = model.resolve()
            model = str(model)
        return {
            "version": CALIBRATION_VERSION,
            "camera": self.camera.to_dict(),
            "anchor": self.anchor.to_dict(),
            "tag_height_m": self.tag_height_m,
            "head_width_m": self.head_width_m,
            "clock_offset_s": self.clock_offset_s,
            "ukf": {"R_los": list(self.ukf.R_los), "R_nlos": list(self.ukf.R_nlos),
                    "velocity_var": self.ukf.velocity_var, "height_var": self.ukf.height_var,
                    **({"nlos_range_bias_m": self.ukf.nlos_range_bias_m}
                       if self.ukf.nlos_range_bias_m else {})},
            "nlos_model": model,
            "matching": {"c_th": self.matching.c_th, "u_th": self.matching.u_th},
            **({"error_model": self.error_model.to_dict()}
               if self.error_model is not None else {}),
        }

    def to_json(self, path: str | Path) -> Path:
        """Write ``calibration.json`` (``nlos_model`` relative to its folder)."""
        path = Path(path)
        return write_text_atomic(path, json.dumps(self.to_dict(path.parent), indent=2) + "\n")

    def with_(self, **changes: object) -> Calibration:
        """A copy with some fields changed."""
        return replace(self, **changes)

    @classmethod
    def from_dict(cls, d: dict, source: str | Path = "calibration.json") -> Calibration:
        """Build from the JSON form; errors name ``source`` and the key."""
        source = Path(source)
        if not isinstance(d, dict):
            raise InputFileError(source, "calibration must be a JSON object")
        version = d.get("version", CALIBRATION_VERSION)
        if isinstance(version, bool) or version != CALIBRATION_VERSION:
            raise InputFileError(source, f"unsupported calibration version {version!r} "
                                         f"(this optincam reads version {CALIBRATION_VERSION})")
        for key in ("camera", "anchor"):
            if key not in d:
                raise InputFileError(source, f"missing key '{key}'")
        camera = camera_from_dict(d["camera"], source, "camera")
        a = d["anchor"]
        if not isinstance(a, dict) or "position_m" not in a or "rotation" not in a:
            raise InputFileError(source, "'anchor' needs 'position_m' and 'rotation'")
        for key in ("position_m", "rotation"):
            if not numbers_only(a[key]):
                raise InputFileError(source, f"'anchor.{key}' must hold numbers only, got "
                                             f"{a[key]!r:.60}")
        try:
            pos = np.asarray(a["position_m"], float)
            rot = np.asarray(a["rotation"], float)
        except (TypeError, ValueError, OverflowError):
            raise InputFileError(source, "'anchor' values must be numeric") from None
        if pos.shape != (3,) or not np.isfinite(pos).all():
            raise InputFileError(source, "'anchor.position_m' must be 3 finite numbers")
        with np.errstate(all="ignore"):  # huge values: not a rotation, without a warning
            why = check_rotation(rot)
        if why:
            raise InputFileError(source, f"'anchor.rotation' is not a rotation matrix: {why}")
        anchor = AnchorPose(pos, rot)
        notes: list[str] = []

        def default_taken(key: str, value: object) -> None:
            if isinstance(value, tuple):
                value = "[" + ", ".join(f"{x:.6g}" for x in value) + "]"
            elif isinstance(value, float):
                value = f"{value:g}"
            notes.append(f"{source}: no '{key}': the default {value} is used")

        def number(v: object, key: str, positive: bool = True) -> float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputFileError(source, f"'{key}' must be a number, got {v!r}")
            x = float(v)
            if not math.isfinite(x) or (positive and x <= 0):
                raise InputFileError(source, f"'{key}' must be a {'positive ' if positive else ''}"
                                             f"finite number, got {v!r}")
            return x

        def listed(sec: dict, prefix: str, key: str, default: object) -> object:
            """A key the spec lists: missing or null takes ``default``, named in a note."""
            v = sec.get(key)
            if v is None:
                default_taken(prefix + key, default)
            return v

        def section(key: str) -> dict:
            v = d.get(key)
            if v is None:
                return {}
            if not isinstance(v, dict):
                raise InputFileError(source, f"'{key}' must be an object, got {v!r:.60}")
            return v

        def variances(v: object, key: str) -> tuple[float, float, float]:
            if not isinstance(v, list) or len(v) != 3:
                raise InputFileError(source, f"'{key}' must be 3 positive variances, got "
                                             f"{v!r:.60}")
            return tuple(number(x, key) for x in v)  # type: ignore[return-value]

        model = d.get("nlos_model")
        model_path = None
        if model is not None:
            if not isinstance(model, str) or not model:
                raise InputFileError(source, "'nlos_model' must be null or a path string")
            model_path = Path(model)
            if not model_path.is_absolute():
                model_path = (source.parent / model_path).resolve()

        defaults = cls.__dataclass_fields__
        values: dict[str, float] = {}
        for key, positive in (("tag_height_m", True), ("head_width_m", True),
                              ("clock_offset_s", False)):
            default = defaults[key].default
            v = listed(d, "", key, default)
            values[key] = default if v is None else number(v, key, positive)

        u, du = section("ukf"), UkfNoise()
        ukf_args: dict[str, object] = {}
        for key in ("R_los", "R_nlos"):
            v = u.get(key) if key == "R_nlos" and model_path is None else \
                listed(u, "ukf.", key, getattr(du, key))  # R_nlos unused without a model
            ukf_args[key] = getattr(du, key) if v is None else variances(v, f"ukf.{key}")
        for key in ("velocity_var", "height_var"):
            v = listed(u, "ukf.", key, getattr(du, key))
            ukf_args[key] = getattr(du, key) if v is None else number(v, f"ukf.{key}")
        bias = u.get("nlos_range_bias_m")  # optincam's own key: optional
        ukf_args["nlos_range_bias_m"] = du.nlos_range_bias_m if bias is None else \
            number(bias, "ukf.nlos_range_bias_m", positive=False)
        m, dm = section("matching"), MatchingParams()
        match_args: dict[str, float] = {}
        for key in ("c_th", "u_th"):
            v = listed(m, "matching.", key, getattr(dm, key))
            match_args[key] = getattr(dm, key) if v is None else number(v, f"matching.{key}")
        try:
            ukf = UkfNoise(**ukf_args)  # type: ignore[arg-type]
            matching = MatchingParams(**match_args)
            em = d.get("error_model")
            if em is not None and not isinstance(em, dict):
                raise ValueError("'error_model' must be an object or null")
            error_model = ErrorModel.from_dict(em) if em is not None else None
        except (TypeError, ValueError) as e:
            raise InputFileError(source, str(e)) from None
        return cls(
            camera=camera, anchor=anchor, tag_height_m=values["tag_height_m"],
            head_width_m=values["head_width_m"], clock_offset_s=values["clock_offset_s"],
            ukf=ukf, nlos_model=model_path, matching=matching, error_model=error_model,
            source=source, warnings=tuple(notes),
        )

    @classmethod
    def from_json(cls, path: str | Path) -> Calibration:
        """Read ``calibration.json`` (defaults taken for missing keys: :attr:`warnings`)."""
        path = Path(path)
        return cls.from_dict(read_json(path, "calibration"), path)
