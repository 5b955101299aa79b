"""Fitting the matcher's error model on a walk's residuals (calibration/error_model.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from optincam.calibration.error_model import (
    MIN_OUTLIER_SHARE,
    fit_error_model,
    integrated_autocorrelation_s,
)
from optincam.io.calibration import Calibration, ErrorModel
from optincam.sim.uwb_model import ou_process


def _ou(n: int, dt: float, sd: float, tau: float, rng: np.random.Generator) -> np.ndarray:
    return ou_process(dt * np.arange(n), sd, tau, rng)


def test_integrated_autocorrelation_of_an_ou_process_is_twice_its_time_constant():
    rng = np.random.default_rng(0)
    t = np.arange(20000) * 0.1
    x = _ou(len(t), 0.1, 1.0, 2.0, rng)
    assert integrated_autocorrelation_s(t, x) == pytest.approx(4.0, rel=0.2)
    white = rng.normal(size=(5000, 2))
    assert integrated_autocorrelation_s(t[:5000], white) == pytest.approx(0.1, abs=0.05)


def test_fit_recovers_the_tag_covariance_scale_the_outliers_and_the_velocity_spread():
    rng = np.random.default_rng(1)
    n, dt = 3000, 0.1
    t = np.arange(n) * dt
    # the filter's stated sd varies (0.1-0.4 m); its errors are twice that: scale 4
    sd_tag = 0.1 + 0.3 * np.abs(np.sin(t / 7.0))
    cov_tag = sd_tag[:, None, None] ** 2 * np.eye(2)
    cov_cam = np.tile(np.eye(2) * 0.05 ** 2, (n, 1, 1))
    d = 2.0 * sd_tag[:, None] * rng.normal(size=(n, 2)) + _ou(n, dt, 0.05, 1.0, rng)
    out = rng.random(n) < 0.1
    d[out] += rng.normal(0, 2.5, (out.sum(), 2))
    dv = rng.normal(0, 0.8, (n, 2))
    m = fit_error_model(t, d, cov_tag, cov_cam, dv)
    assert m is not None
    assert m.tag_cov_scale == pytest.approx(4.0, rel=0.3)
    assert m.outlier_share == pytest.approx(0.1, abs=0.04)
    assert m.outlier_sd_m == pytest.approx(2.5, rel=0.3)
    assert m.velocity_sd_mps < 0.8  # part of the spread is the positions' own


def test_a_cautious_filter_is_not_believed_more_cautious_than_it_says():
    rng = np.random.default_rng(3)
    n = 2000
    t = np.arange(n) * 0.1
    cov_tag = np.tile(np.eye(2) * 0.6 ** 2, (n, 1, 1))  # says 0.6 m, is 0.3 m
    d = _ou(n, 0.1, 0.3, 1.0, rng)
    m = fit_error_model(t, d, cov_tag, np.tile(np.eye(2) * 0.05 ** 2, (n, 1, 1)))
    assert m is not None and m.tag_cov_scale == 1.0


def test_fit_needs_enough_residuals_and_keeps_a_tail_floor():
    rng = np.random.default_rng(2)
    n = 50
    cov = np.tile(np.eye(2) * 0.01, (n, 1, 1))
    assert fit_error_model(np.arange(n) * 0.1, rng.normal(0, 0.1, (n, 2)), cov, cov) is None
    n = 1000
    cov = np.tile(np.eye(2) * 0.01, (n, 1, 1))
    m = fit_error_model(np.arange(n) * 0.1, rng.normal(0, 0.1, (n, 2)), cov, cov)
    assert m is not None and m.outlier_share >= MIN_OUTLIER_SHARE  # a clean walk: the prior


def test_error_model_round_trips_in_calibration_json_and_bad_values_are_refused(tmp_path):
    from optincam.geometry.anchor import AnchorPose
    from optincam.geometry.camera import CameraModel

    cam = CameraModel(image_size=(640, 480), K=np.array([[500.0, 0, 320], [0, 500, 240],
                                                          [0, 0, 1]]),
                      dist=np.zeros(5), R=np.eye(3), t=np.array([0.0, 0, 5]))
    cal = Calibration(camera=cam, anchor=AnchorPose(np.zeros(3), np.eye(3)),
                      error_model=ErrorModel(white_sd_m=0.1, tag_cov_scale=0.4))
    path = cal.to_json(tmp_path / "calibration.json")
    back = Calibration.from_json(path)
    assert back.error_model == cal.error_model
    d = json.loads(path.read_text())
    del d["error_model"]
    path.write_text(json.dumps(d))
    assert Calibration.from_json(path).error_model is None  # optional: defaults then
    d["error_model"] = {"white_sd_m": -1}
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="white_sd_m"):
        Calibration.from_json(path)
    d["error_model"] = {"nonsense": 1}
    path.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="unknown"):
        Calibration.from_json(path)
