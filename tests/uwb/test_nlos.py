"""NLoS detectors: learning, persistence, error messages, degenerate training data."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import rankdata

from optincam.io.errors import InputFileError
from optincam.uwb.nlos import (
    FORMAT_VERSION,
    ConstantNlosDetector,
    LightGbmNlosDetector,
    NlosClassifier,
    SingleClassWarning,
    decide,
    load_detector,
    select_features,
)

NAMES = ["rsl_minus_fsl_db", "rise_time_ns", "kurtosis", "noise_feature"]


def _auc(labels: np.ndarray, scores: np.ndarray) -> float:
    y = labels.astype(bool)
    n1, n0 = y.sum(), (~y).sum()
    return float((rankdata(scores)[y].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def _problem(rng: np.random.Generator, n: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """Separable-ish data: NLoS shifts the first two features; the rest is noise."""
    y = rng.integers(0, 2, n)
    x = rng.normal(size=(n, len(NAMES)))
    x[:, 0] += 3.0 * y
    x[:, 1] += 2.0 * y
    return x, y


@pytest.fixture(scope="module")
def trained() -> tuple[LightGbmNlosDetector, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    x, y = _problem(rng)
    det = LightGbmNlosDetector().fit(x[:400], y[:400], NAMES, rng=rng)
    return det, x[400:], y[400:]


def test_learns_separable_problem(trained) -> None:
    det, x_test, y_test = trained
    p = det.predict_proba(x_test)
    assert p.shape == (x_test.shape[0],)
    assert np.all((p >= 0) & (p <= 1))
    assert _auc(y_test, p) > 0.95
    assert np.mean(det.predict(x_test) == y_test.astype(bool)) > 0.9
    assert det.feature_names == NAMES
    gain = det.feature_importance()
    assert gain["rsl_minus_fsl_db"] > gain["noise_feature"]


def test_shuffled_labels_give_chance_auc() -> None:
    rng = np.random.default_rng(2)
    x, _ = _problem(rng, 800)
    y = rng.integers(0, 2, 800)  # independent of x
    det = LightGbmNlosDetector().fit(x[:500], y[:500], NAMES, rng=rng)
    assert 0.4 < _auc(y[500:], det.predict_proba(x[500:])) < 0.6


def test_same_rng_same_model() -> None:
    x, y = _problem(np.random.default_rng(3), 300)
    p1 = LightGbmNlosDetector().fit(x, y, NAMES, rng=np.random.default_rng(7)).predict_proba(x)
    p2 = LightGbmNlosDetector().fit(x, y, NAMES, rng=np.random.default_rng(7)).predict_proba(x)
    np.testing.assert_array_equal(p1, p2)


def test_save_load_round_trip(trained, tmp_path: Path) -> None:
    det, x_test, _ = trained
    det.threshold = 0.3
    path = det.save(tmp_path / "nlos.json")
    back = LightGbmNlosDetector.load(path)
    np.testing.assert_array_equal(back.predict_proba(x_test), det.predict_proba(x_test))
    assert back.feature_names == NAMES
    assert back.threshold == 0.3
    any_kind = load_detector(path)
    np.testing.assert_array_equal(any_kind.predict_proba(x_test), det.predict_proba(x_test))
    det.threshold = 0.5


def test_nan_features_tolerated() -> None:
    rng = np.random.default_rng(4)
    x, y = _problem(rng, 500)
    x[rng.random(x.shape) < 0.2] = np.nan
    x[0, 0] = np.inf
    det = LightGbmNlosDetector().fit(x, y, NAMES, rng=rng)
    x_new = x[:50].copy()
    x_new[:, 1] = np.nan
    x_new[0, :] = np.nan
    p = det.predict_proba(x_new)
    assert np.all(np.isfinite(p)) and np.all((p >= 0) & (p <= 1))
    assert _auc(y, det.predict_proba(x)) > 0.9


@pytest.mark.parametrize("only", [0, 1])
def test_single_class_training_is_constant(only: int, tmp_path: Path) -> None:
    x = np.random.default_rng(5).normal(size=(30, len(NAMES)))
    with pytest.warns(SingleClassWarning, match="only"):
        det = LightGbmNlosDetector().fit(x, np.full(30, only), NAMES)
    np.testing.assert_array_equal(det.predict_proba(x[:7]), np.full(7, float(only)))
    assert det.predict(x[:3]).tolist() == [bool(only)] * 3
    back = LightGbmNlosDetector.load(det.save(tmp_path / "c.json"))
    np.testing.assert_array_equal(back.predict_proba(x[:7]), np.full(7, float(only)))
    assert back.feature_names == NAMES
    assert isinstance(load_detector(tmp_path / "c.json"), ConstantNlosDetector)


def test_constant_detector_and_protocol(tmp_path: Path) -> None:
    const = ConstantNlosDetector()
    assert isinstance(const, NlosClassifier)
    assert isinstance(LightGbmNlosDetector(), NlosClassifier)
    np.testing.assert_array_equal(const.predict_proba(np.zeros((4, 2))), np.zeros(4))
    assert not const.predict(np.zeros((4, 2))).any()
    back = ConstantNlosDetector.load(ConstantNlosDetector(0.25).save(tmp_path / "k.json"))
    assert back.proba == 0.25
    with pytest.raises(ValueError):
        ConstantNlosDetector(1.5)


def test_decide() -> None:
    np.testing.assert_array_equal(
        decide(np.array([0.1, 0.5, 0.9, np.nan])), [False, True, True, False]
    )
    np.testing.assert_array_equal(decide(np.array([0.1, 0.5]), threshold=0.05), [True, True])


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _valid_doc(trained) -> dict:
    return trained[0].to_dict()


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("garbage.json", "this is not json at all", "not an NLoS detector model file"),
        ("other.json", '{"hello": 1}', "not an NLoS detector model file"),
        ("list.json", "[1, 2, 3]", "not an NLoS detector model file"),
    ],
)
def test_load_not_a_model(tmp_path: Path, name: str, content: str, match: str) -> None:
    path = _write(tmp_path / name, content)
    with pytest.raises(InputFileError, match=match) as info:
        LightGbmNlosDetector.load(path)
    assert name in str(info.value)


def test_load_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="not found") as info:
        LightGbmNlosDetector.load(tmp_path / "absent_model.json")
    assert "absent_model.json" in str(info.value)


def test_load_wrong_version(trained, tmp_path: Path) -> None:
    doc = _valid_doc(trained)
    doc["version"] = FORMAT_VERSION + 98
    path = _write(tmp_path / "future.json", json.dumps(doc))
    with pytest.raises(InputFileError, match="version") as info:
        LightGbmNlosDetector.load(path)
    assert "future.json" in str(info.value)


def test_load_corrupt_model_string(trained, tmp_path: Path) -> None:
    doc = _valid_doc(trained)
    doc["model"] = "tree\nthis is not a lightgbm model"
    path = _write(tmp_path / "corrupt.json", json.dumps(doc))
    with pytest.raises(InputFileError, match="corrupt") as info:
        LightGbmNlosDetector.load(path)
    assert "corrupt.json" in str(info.value)


def test_load_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "binary.json"
    path.write_bytes(bytes(range(256)))
    with pytest.raises(InputFileError, match="binary.json"):
        load_detector(path)


def test_select_features_by_name() -> None:
    cols = {"b": np.array([1.0, 2.0]), "a": np.array([3.0, 4.0]), "extra": np.zeros(2)}
    x, names = select_features(cols, ["a", "b"])
    np.testing.assert_array_equal(x, [[3.0, 1.0], [4.0, 2.0]])
    assert names == ["a", "b"]
    with pytest.raises(ValueError, match="'missing_col'"):
        select_features(cols, ["a", "missing_col"])
    det = LightGbmNlosDetector()
    det.feature_names = ["b"]
    x, names = det.select_features(cols)
    assert x.shape == (2, 1) and names == ["b"]


def test_bad_inputs() -> None:
    x, y = _problem(np.random.default_rng(6), 50)
    with pytest.raises(ValueError, match="shape"):
        LightGbmNlosDetector().fit(x, y, NAMES[:2])
    with pytest.raises(ValueError, match="0 \\(LoS\\) or 1"):
        LightGbmNlosDetector().fit(x, y * 2, NAMES)
    with pytest.raises(ValueError, match="labels"):
        LightGbmNlosDetector().fit(x, y[:10], NAMES)
    with pytest.raises(RuntimeError, match="not fitted"):
        LightGbmNlosDetector().predict_proba(x)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a normal fit warns nothing
        det = LightGbmNlosDetector().fit(x, y, NAMES, num_boost_round=10)
    with pytest.raises(ValueError, match="shape"):
        det.predict_proba(x[:, :2])
