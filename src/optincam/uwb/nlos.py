"""NLoS detectors g(f) -> {0, 1} from per-reading signal-quality features (paper Sec. IV-B).

The tracker asks a detector for the probability that each UWB reading is non-line-of-sight
(:class:`NlosClassifier`) and switches its observation noise between R_LoS and R_NLoS with
:func:`decide`. :class:`LightGbmNlosDetector` is the learned detector (LightGBM, as in the
paper); :class:`ConstantNlosDetector` is "no switching". Both save to and load from one
JSON file (:func:`load_detector` reads either kind).

Model file (JSON, ``format`` = ``"optincam-nlos-detector"``, ``version`` = 1)::

    {"format": ..., "version": 1, "kind": "lightgbm" | "constant",
     "feature_names": [...], "threshold": 0.5,
     "model": "<LightGBM model string>" | null, "constant_proba": null | p}
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from optincam.io.csvio import write_text_atomic
from optincam.io.errors import InputFileError

__all__ = [
    "DEFAULT_LGBM_PARAMS",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ConstantNlosDetector",
    "LightGbmNlosDetector",
    "NlosClassifier",
    "SingleClassWarning",
    "decide",
    "load_detector",
    "select_features",
]

FORMAT_NAME = "optincam-nlos-detector"
FORMAT_VERSION = 1

#: LightGBM parameters for small, correlated training sets (a few hundred to a few
#: thousand readings): shallow trees, a minimum leaf size, mild row/feature subsampling,
#: deterministic single-seed training on two threads.
DEFAULT_LGBM_PARAMS: dict[str, Any] = {
    "objective": "binary",
    "num_leaves": 15,
    "min_data_in_leaf": 20,
    "learning_rate": 0.05,
    "feature_fraction": 0.8,
    "bagging_fraction": 0.8,
    "bagging_freq": 1,
    "lambda_l2": 1.0,
    "deterministic": True,
    "force_row_wise": True,
    "num_threads": 2,
    "verbose": -1,
}
DEFAULT_NUM_ROUNDS = 200


class SingleClassWarning(UserWarning):
    """Training data held one class only; the detector became a constant predictor."""


@runtime_checkable
class NlosClassifier(Protocol):
    """Anything that gives the NLoS probability of readings from their features."""

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """NLoS probability per reading.

        Args:
            features: (N, F) float features (NaN allowed), columns as the detector expects.

        Returns:
            (N,) float probabilities of NLoS in [0, 1].
        """
        ...


def decide(proba: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """NLoS decisions g(f) from probabilities: ``proba >= threshold``.

    Args:
        proba: (N,) NLoS probabilities.
        threshold: Decision threshold in [0, 1].

    Returns:
        (N,) bool, True = NLoS. NaN probabilities decide LoS (False).
    """
    p = np.asarray(proba, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return p >= threshold


def select_features(
    table_columns: Mapping[str, np.ndarray], feature_names: Sequence[str]
) -> tuple[np.ndarray, list[str]]:
    """Stack named feature columns into a matrix in ``feature_names`` order.

    Args:
        table_columns: Columns by name, each (N,) (extra columns are ignored).
        feature_names: The F columns wanted, in order.

    Returns:
        (X, names): X the (N, F) float64 matrix, names the F column names.

    Raises:
        ValueError: A wanted column is missing, or columns differ in length.
    """
    missing = [name for name in feature_names if name not in table_columns]
    if missing:
        raise ValueError(
            f"missing feature column(s) {', '.join(map(repr, missing))}; "
            f"available: {', '.join(sorted(table_columns)) or 'none'}"
        )
    cols = [np.asarray(table_columns[name], dtype=np.float64).reshape(-1) for name in feature_names]
    names = [str(name) for name in feature_names]
    if not cols:
        n = len(next(iter(table_columns.values()))) if table_columns else 0
        return np.zeros((n, 0)), names
    lengths = {c.shape[0] for c in cols}
    if len(lengths) > 1:
        raise ValueError(f"feature columns differ in length: {sorted(lengths)}")
    return np.column_stack(cols), names


def _check_features(features: np.ndarray, n_features: int) -> np.ndarray:
    x = np.asarray(features, dtype=np.float64)
    if x.ndim == 1 and n_features == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != n_features:
        raise ValueError(f"features must have shape (N, {n_features}), got {x.shape}")
    x = x.copy()
    x[np.isinf(x)] = np.nan  # LightGBM treats NaN as missing; inf would be a real value
    return x


class ConstantNlosDetector:
    """A detector that gives every reading the same NLoS probability ("no switching").

    Attributes:
        proba: The probability returned for every reading.
        feature_names: Columns the detector nominally expects (not used for prediction;
            any number of columns is accepted).
        threshold: Decision threshold of :meth:`predict`.
    """

    def __init__(
        self, proba: float = 0.0, feature_names: Sequence[str] = (), threshold: float = 0.5
    ) -> None:
        if not 0.0 <= float(proba) <= 1.0:
            raise ValueError(f"proba must be in [0, 1], got {proba}")
        self.proba = float(proba)
        self.feature_names = list(feature_names)
        self.threshold = float(threshold)

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """(N,) constant probabilities for (N, F) features (or (N,), or N readings)."""
        n = np.asarray(features).shape[0] if np.ndim(features) else 0
        return np.full(n, self.proba)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N,) bool NLoS decisions."""
        return decide(self.predict_proba(features), self.threshold)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form of the model file."""
        return {
            "format": FORMAT_NAME, "version": FORMAT_VERSION, "kind": "constant",
            "feature_names": self.feature_names, "threshold": self.threshold,
            "model": None, "constant_proba": self.proba,
        }

    def save(self, path: str | Path) -> Path:
        """Write the model file (JSON, atomically)."""
        return write_text_atomic(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> ConstantNlosDetector:
        """Read a constant model file.

        Raises:
            InputFileError: Missing/unreadable file, not a model file, wrong version, or a
                learned (non-constant) model.
        """
        det = load_detector(path)
        if not isinstance(det, ConstantNlosDetector):
            raise InputFileError(path, "holds a learned NLoS detector, not a constant one")
        return det

    def __repr__(self) -> str:
        return f"ConstantNlosDetector(proba={self.proba}, threshold={self.threshold})"


class LightGbmNlosDetector:
    """LightGBM NLoS detector on named signal-quality features.

    Trained on one class only (e.g. a calibration walk without NLoS samples) it falls back
    to a constant predictor (probability 0 or 1) and warns :class:`SingleClassWarning`;
    the fallback saves and loads like a learned model.

    Attributes:
        feature_names: The F feature columns, in the order :meth:`predict_proba` expects.
        threshold: Decision threshold of :meth:`predict` (default 0.5).
        booster: The trained ``lightgbm.Booster``; None before fitting or when constant.
        constant_proba: The fallback probability when trained on one class, else None.
    """

    def __init__(self, threshold: float = 0.5) -> None:
        self.threshold = float(threshold)
        self.feature_names: list[str] = []
        self.booster: Any = None
        self.constant_proba: float | None = None

    @property
    def is_fitted(self) -> bool:
        """True after :meth:`fit` or :meth:`load`."""
        return self.booster is not None or self.constant_proba is not None

    def fit(
        self,
        features: np.ndarray,
        labels: np.ndarray,
        feature_names: Sequence[str],
        rng: np.random.Generator | None = None,
        **params: Any,
    ) -> LightGbmNlosDetector:
        """Train on labelled readings.

        Args:
            features: (N, F) float features; NaN = missing.
            labels: (N,) 0/1 (1 = NLoS).
            feature_names: F names of the columns.
            rng: Source of the LightGBM seed (default: seed 0).
            **params: LightGBM parameters overriding :data:`DEFAULT_LGBM_PARAMS`;
                ``num_boost_round`` (default 200) sets the number of trees and
                ``sample_weight`` an (N,) array of per-reading weights.

        Returns:
            self.

        Raises:
            ValueError: Shapes disagree, labels not 0/1, or no training rows.
        """
        names = [str(n) for n in feature_names]
        x = _check_features(features, len(names))
        y = np.asarray(labels).reshape(-1)
        if y.shape[0] != x.shape[0]:
            raise ValueError(f"{x.shape[0]} feature rows but {y.shape[0]} labels")
        if y.shape[0] == 0:
            raise ValueError("no training rows")
        if not np.all(np.isin(y, (0, 1))):
            raise ValueError("labels must be 0 (LoS) or 1 (NLoS)")
        y = y.astype(np.float64)
        self.feature_names = names
        params = dict(params)
        num_rounds = int(params.pop("num_boost_round", DEFAULT_NUM_ROUNDS))
        weight = params.pop("sample_weight", None)

        classes = np.unique(y)
        if classes.size < 2:
            only = float(classes[0])
            warnings.warn(
                f"NLoS detector trained on {'NLoS' if only else 'LoS'} readings only "
                f"({y.size}); using a constant NLoS probability {only:g}",
                SingleClassWarning,
                stacklevel=2,
            )
            self.booster, self.constant_proba = None, only
            return self

        import lightgbm as lgb  # heavy import, only where needed

        seed = 0 if rng is None else int(rng.integers(0, 2**31 - 1))
        full = {**DEFAULT_LGBM_PARAMS, "seed": seed, **params}
        data = lgb.Dataset(
            x, label=y, weight=weight, feature_name=[_lgb_safe(n) for n in names],
            params={"verbose": -1}, free_raw_data=True,
        )
        self.booster = lgb.train(full, data, num_boost_round=num_rounds)
        self.constant_proba = None
        return self

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        """NLoS probability per reading.

        Args:
            features: (N, F) float features in :attr:`feature_names` order; NaN allowed.

        Returns:
            (N,) float64 in [0, 1].
        """
        if not self.is_fitted:
            raise RuntimeError("LightGbmNlosDetector is not fitted")
        x = _check_features(features, len(self.feature_names))
        if self.constant_proba is not None:
            return np.full(x.shape[0], self.constant_proba)
        if x.shape[0] == 0:
            return np.zeros(0)
        return np.clip(np.asarray(self.booster.predict(x), dtype=np.float64), 0.0, 1.0)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N,) bool NLoS decisions at :attr:`threshold`."""
        return decide(self.predict_proba(features), self.threshold)

    def select_features(
        self, table_columns: Mapping[str, np.ndarray]
    ) -> tuple[np.ndarray, list[str]]:
        """(X, names): the (N, F) matrix of this detector's features from named columns.

        Raises:
            ValueError: A column of :attr:`feature_names` is missing (named).
        """
        return select_features(table_columns, self.feature_names)

    def feature_importance(self) -> dict[str, float]:
        """Total split gain per feature (all zero for a constant detector)."""
        if self.booster is None:
            return dict.fromkeys(self.feature_names, 0.0)
        gain = self.booster.feature_importance(importance_type="gain")
        return {n: float(g) for n, g in zip(self.feature_names, gain, strict=True)}

    def to_dict(self) -> dict[str, Any]:
        """The JSON form of the model file."""
        if not self.is_fitted:
            raise RuntimeError("cannot save an unfitted LightGbmNlosDetector")
        constant = self.constant_proba is not None
        return {
            "format": FORMAT_NAME, "version": FORMAT_VERSION,
            "kind": "constant" if constant else "lightgbm",
            "feature_names": self.feature_names, "threshold": self.threshold,
            "model": None if constant else self.booster.model_to_string(),
            "constant_proba": self.constant_proba,
        }

    def save(self, path: str | Path) -> Path:
        """Write the model file (one JSON file, written atomically)."""
        return write_text_atomic(path, json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> LightGbmNlosDetector:
        """Read a model file written by :meth:`save`.

        A constant model file (also from :class:`ConstantNlosDetector`) loads as a
        detector with :attr:`constant_proba` set.

        Raises:
            InputFileError: Missing/unreadable file, not a model file, unsupported version,
                or a corrupt LightGBM model.
        """
        path = Path(path)
        doc = _read_model_doc(path)
        det = cls(threshold=doc["threshold"])
        det.feature_names = doc["feature_names"]
        if doc["kind"] == "constant":
            det.constant_proba = doc["constant_proba"]
            return det
        import lightgbm as lgb

        try:
            det.booster = lgb.Booster(model_str=doc["model"])
        except Exception as exc:  # LightGBMError, or anything its parser raises
            raise InputFileError(path, f"corrupt LightGBM model: {exc}") from None
        n_model = det.booster.num_feature()
        if n_model != len(det.feature_names):
            raise InputFileError(
                path, f"model uses {n_model} features but names {len(det.feature_names)}"
            )
        return det

    def __repr__(self) -> str:
        state = (
            "unfitted" if not self.is_fitted
            else f"constant={self.constant_proba}" if self.constant_proba is not None
            else f"{self.booster.num_trees()} trees"
        )
        return f"LightGbmNlosDetector({len(self.feature_names)} features, {state})"


def _lgb_safe(name: str) -> str:
    """LightGBM rejects some characters in feature names; names are kept separately."""
    return "".join(c if c.isalnum() or c == "_" else "_" for c in name) or "f"


def _read_model_doc(path: Path) -> dict[str, Any]:
    """Read and validate a model file's JSON; errors name the file."""
    if not path.is_file():
        raise InputFileError(path, "NLoS detector model file not found")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise InputFileError(path, "not an NLoS detector model file (not text)") from None
    except json.JSONDecodeError as exc:
        raise InputFileError(
            path, f"not an NLoS detector model file (invalid JSON: {exc.msg})", exc.lineno
        ) from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read NLoS detector model file: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT_NAME:
        raise InputFileError(path, f"not an NLoS detector model file (no format {FORMAT_NAME!r})")
    version = doc.get("version")
    if version != FORMAT_VERSION:
        raise InputFileError(
            path,
            f"NLoS detector model format version {version!r} is not supported "
            f"(this optincam reads version {FORMAT_VERSION})",
        )
    kind = doc.get("kind")
    names = doc.get("feature_names")
    threshold = doc.get("threshold", 0.5)
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise InputFileError(path, "'feature_names' must be a list of strings")
    if not isinstance(threshold, int | float) or not 0.0 <= float(threshold) <= 1.0:
        raise InputFileError(path, "'threshold' must be a number in [0, 1]")
    if kind == "constant":
        p = doc.get("constant_proba")
        if not isinstance(p, int | float) or not 0.0 <= float(p) <= 1.0:
            raise InputFileError(path, "'constant_proba' must be a number in [0, 1]")
        doc["constant_proba"] = float(p)
    elif kind == "lightgbm":
        if not isinstance(doc.get("model"), str) or not doc["model"].strip():
            raise InputFileError(path, "'model' must be a LightGBM model string")
    else:
        raise InputFileError(path, f"unknown NLoS detector kind {kind!r}")
    doc["threshold"] = float(threshold)
    return doc


def load_detector(path: str | Path) -> LightGbmNlosDetector | ConstantNlosDetector:
    """Read any model file: a learned detector, or a :class:`ConstantNlosDetector`.

    Raises:
        InputFileError: As :meth:`LightGbmNlosDetector.load`.
    """
    path = Path(path)
    doc = _read_model_doc(path)
    if doc["kind"] == "constant":
        return ConstantNlosDetector(doc["constant_proba"], doc["feature_names"], doc["threshold"])
    return LightGbmNlosDetector.load(path)
