"""The tag-to-carrier error model, fitted on the walking demonstration (paper Sec. IV's
idea: the walk shows the tag and its carrier's camera track together).

On the walk the carrier is known (the one walker), so the residuals between the tag's
states (as a run makes them: the UWB tracker with the calibration just fitted, its
smoothed states) and the walker's ground positions (as a run makes them) are samples of
exactly what :mod:`optincam.matching.likelihood` models:

* the inliers' per-axis sd beyond the states' own covariances, ``outlier_share`` and
  ``outlier_sd_m``: by maximum likelihood under the model itself;
* ``white_sd_m`` and ``offset_sd_m``: that inlier variance split by the frame-to-frame
  differences (half their variance beyond the states' covariances is the part that
  changes each frame; the rest persists);
* ``correlation_s``: the integrated autocorrelation time of the inlier residuals
  (``dt (1 + 2 sum_k rho_k)``, summed until the autocorrelation first drops below zero):
  ``T / correlation_s`` is their effective number of independent samples.
"""

from __future__ import annotations

import math

import numpy as np

from optincam.io.calibration import ErrorModel

#: Fewest residuals to fit from (a 10-s walk at 10 fps); with fewer the defaults stay.
MIN_RESIDUALS = 100
#: Bounds of the fitted values: below the floors a model would be sharper than any
#: camera ground position (head-box quantisation of a pixel at 10 m is ~0.05 m); the
#: correlation time at least one frame and at most a third of the walk.
SD_FLOOR_M = 0.05
#: Least outlier share written: a walk shows one person, never the occlusions, the boxes
#: sliding onto a neighbour and the body NLoS of a crowd, so the tail is never fitted
#: below the prior's (``ErrorModel.outlier_share``'s default, 0.05).
MIN_OUTLIER_SHARE = 0.05


def integrated_autocorrelation_s(t_s: np.ndarray, x: np.ndarray) -> float:
    """Integrated autocorrelation time (s) of a series sampled at ``t_s`` (about
    regularly): ``dt (1 + 2 sum_k rho_k)`` until ``rho`` first drops below 0, averaged
    over the columns of ``x`` ((n,) or (n, c))."""
    x = np.asarray(x, float)
    x = x[:, None] if x.ndim == 1 else x
    dt = float(np.median(np.diff(t_s))) if len(t_s) > 1 else 1.0
    out = []
    for c in range(x.shape[1]):
        v = x[:, c] - x[:, c].mean()
        var = float(v @ v) / len(v)
        if var <= 0:
            continue
        s = 0.0
        for k in range(1, len(v) // 3):
            rho = float(v[:-k] @ v[k:]) / (len(v) * var)
            if rho < 0:
                break
            s += rho
        out.append(dt * (1.0 + 2.0 * s))
    return float(np.mean(out)) if out else dt


def _neg_loglik(theta: np.ndarray, d: np.ndarray, cov: np.ndarray) -> float:
    """Negative log-likelihood of residuals under the model with per-axis inlier sd
    ``exp(theta[0])`` beyond ``cov``, outliers ``exp(theta[1])`` wider, share
    ``sigmoid(theta[2])``."""
    from optincam.matching.likelihood import residual_loglik

    sd, extra = math.exp(theta[0]), math.exp(theta[1])
    share = 1.0 / (1.0 + math.exp(-theta[2]))
    m = ErrorModel(white_sd_m=sd / math.sqrt(2), offset_sd_m=sd / math.sqrt(2),
                   outlier_share=min(share, 0.95), outlier_sd_m=extra)
    ll, _ = residual_loglik(d, cov, m)
    return -float(np.sum(ll))


def fit_error_model(t_s: np.ndarray, d: np.ndarray, cov: np.ndarray) -> ErrorModel | None:
    """Fit the error model on the walk's residuals (module docstring).

    The inlier sd, the outliers' extra sd and their share maximise the model's own
    likelihood of the residuals (Nelder-Mead on the log-parameters); the inlier variance
    is then split into the part that changes from frame to frame (half the variance of
    the inliers' frame-to-frame differences beyond their covariances) and the rest.

    Args:
        t_s: (n,) times of the walker's rows with a residual, sorted.
        d: (n, 2) residuals tag - walker, m.
        cov: (n, 2, 2) the states' own covariances (tag's + ground position's).

    Returns:
        The fitted model, or None where fewer than :data:`MIN_RESIDUALS` residuals.
    """
    from scipy.optimize import minimize

    from optincam.matching.likelihood import residual_loglik

    ok = np.isfinite(d).all(1) & np.isfinite(cov).all(axis=(1, 2))
    t_s, d, cov = t_s[ok], d[ok], cov[ok]
    if len(d) < MIN_RESIDUALS:
        return None
    d = d - np.median(d, axis=0)  # a constant offset is the pose fit's, not the matcher's
    theta0 = np.array([math.log(0.2), math.log(1.0), -3.0])
    res = minimize(_neg_loglik, theta0, args=(d, cov), method="Nelder-Mead",
                   options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": 400})
    sd = max(math.exp(res.x[0]), SD_FLOOR_M * math.sqrt(2))
    extra = max(math.exp(res.x[1]), SD_FLOOR_M)
    share = float(min(1.0 / (1.0 + math.exp(-res.x[2])), 0.95))
    probe = ErrorModel(white_sd_m=sd / math.sqrt(2), offset_sd_m=sd / math.sqrt(2),
                       outlier_share=share, outlier_sd_m=extra)
    _, inlier = residual_loglik(d, cov, probe)
    inl = inlier > 0.5
    diffs = np.diff(d[inl], axis=0)
    dcov = cov[inl][1:] + cov[inl][:-1]
    white2 = 0.5 * max(float((diffs ** 2).mean() - np.mean(dcov[:, [0, 1], [0, 1]])), 0.0) \
        if len(diffs) else 0.0
    white2 = min(white2, sd * sd - SD_FLOOR_M ** 2)
    offset2 = sd * sd - white2
    dur = float(t_s[-1] - t_s[0])
    dt = float(np.median(np.diff(t_s)))
    corr = integrated_autocorrelation_s(t_s[inl], d[inl])
    corr = float(np.clip(corr, dt, max(dur / 3.0, dt)))
    return ErrorModel(white_sd_m=max(math.sqrt(max(white2, 0.0)), SD_FLOOR_M),
                      offset_sd_m=max(math.sqrt(max(offset2, 0.0)), SD_FLOOR_M),
                      correlation_s=corr, outlier_share=max(share, MIN_OUTLIER_SHARE),
                      outlier_sd_m=max(extra, ErrorModel().outlier_sd_m
                                       if share < MIN_OUTLIER_SHARE else extra))
