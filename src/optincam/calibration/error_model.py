"""The tag-to-carrier error model, fitted on the walking demonstration (paper Sec. IV's
idea: the walk shows the tag and its carrier's camera track together).

On the walk the carrier is known (the one walker), so the residuals between the tag's
states (as a run makes them: the UWB tracker with the calibration just fitted, its
smoothed states) and the walker's ground positions (as a run makes them) are samples of
exactly what :mod:`optincam.matching.likelihood` models:

* the inliers' per-axis sd beyond the states' own covariances, ``outlier_share``,
  ``outlier_sd_m`` and ``tag_cov_scale`` (how far the tag filter's covariance over- or
  understates its error): by maximum likelihood under the model itself, the scale kept at
  1 or more and the share at ``MIN_OUTLIER_SHARE`` or more (the walk cannot show a
  crowd's NLoS and occlusions);
* ``white_sd_m`` and ``offset_sd_m``: that inlier variance split by the frame-to-frame
  differences (half their variance beyond the states' covariances is the part that
  changes each frame; the rest persists);
* ``velocity_sd_mps``: the robust spread of the velocity residuals (tag against walker,
  each a difference of positions over 1 s, as the matcher makes them);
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
#: Least scale of the tag filter's covariance written: a walk may show the filter to be
#: over-confident (scale > 1), but not that it is over-cautious in a crowd: the walk has
#: one body near the tag, a crowd's NLoS makes the filter's errors larger than the walk's
#: (`make demo`'s walk would fit well below 1 while its crowd's tag track RMSE, in its
#: REPORT.md, is about 1.2 m).
MIN_TAG_COV_SCALE = 1.0
#: Most extra sd of an outlier's residual (m): a UWB reading cannot be off by more than
#: the room it is read in (~5 m at the ranges a single anchor serves).
MAX_OUTLIER_SD_M = 5.0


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
        var = float(v @ v) / len(v) if len(v) else 0.0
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


def _model(theta: np.ndarray, **kw: float) -> ErrorModel:
    """The model of the log-parameters ``theta``: per-axis inlier sd beyond the
    covariances ``exp(theta[0])``, the outliers' extra sd ``exp(theta[1])``, their share
    ``0.5 sigmoid(theta[2])`` (outliers are the minority), the tag covariance's scale
    ``exp(theta[3])``."""
    sd = math.exp(theta[0])
    return ErrorModel(white_sd_m=sd / math.sqrt(2), offset_sd_m=sd / math.sqrt(2),
                      outlier_sd_m=math.exp(theta[1]),
                      outlier_share=0.5 / (1.0 + math.exp(-theta[2])),
                      tag_cov_scale=math.exp(theta[3]), **kw)


def _neg_loglik(theta: np.ndarray, d: np.ndarray, cov_tag: np.ndarray, cov_cam: np.ndarray
                ) -> float:
    """Negative log-likelihood of the residuals under :func:`_model` of ``theta``."""
    from optincam.matching.likelihood import residual_loglik

    if not np.all(np.abs(theta) < 12):
        return 1e12
    ll, _ = residual_loglik(d, cov_tag, cov_cam, _model(theta))
    return -float(np.sum(ll))


def fit_error_model(t_s: np.ndarray, d: np.ndarray, cov_tag: np.ndarray,
                    cov_cam: np.ndarray, dv: np.ndarray | None = None) -> ErrorModel | None:
    """Fit the error model on the walk's residuals (module docstring).

    The inlier sd, the outliers' extra sd and share and the scale of the tag filter's
    covariance maximise the model's own likelihood of the residuals (Nelder-Mead on the
    log-parameters); the inlier variance is then split into the part that changes from
    frame to frame (half the variance of the inliers' frame-to-frame differences beyond
    their covariances) and the rest.

    Args:
        t_s: (n,) times of the walker's rows with a residual, sorted.
        d: (n, 2) residuals tag - walker, m.
        cov_tag: (n, 2, 2) the tag states' covariances.
        cov_cam: (n, 2, 2) the walker's ground positions' covariances.
        dv: (n, 2) velocity residuals tag - walker (m/s; NaN where none): their robust
            per-axis variance (``median |dv|^2 / (2 ln 2)``, the median of a 2-D
            Gaussian's squared norm being ``2 ln 2 sigma^2``) beyond what the positions'
            covariances explain (:func:`~optincam.matching.likelihood.velocity_variance`)
            gives ``velocity_sd_mps``; None: the default.

    Returns:
        The fitted model, or None where fewer than :data:`MIN_RESIDUALS` residuals.
    """
    from scipy.optimize import minimize

    from optincam.matching.identify import VELOCITY_HALF_S
    from optincam.matching.likelihood import axis_variance, residual_loglik, velocity_variance

    ok = np.isfinite(d).all(1) & np.isfinite(cov_tag).all(axis=(1, 2)) \
        & np.isfinite(cov_cam).all(axis=(1, 2))
    if ok.sum() < MIN_RESIDUALS:
        return None
    if dv is not None:
        dv = dv[ok]
    t_s, d, cov_tag, cov_cam = t_s[ok], d[ok], cov_tag[ok], cov_cam[ok]
    d = d - np.median(d, axis=0)  # a constant offset is the pose fit's, not the matcher's
    # a few starts over the covariance scale (the likelihood has several local optima
    # where an extra sd and the scale trade places)
    best = None
    for log_scale in (-1.5, 0.0, 1.5):
        theta0 = np.array([math.log(0.1), math.log(1.5), -1.0, log_scale])
        res = minimize(_neg_loglik, theta0, args=(d, cov_tag, cov_cam), method="Nelder-Mead",
                       options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": 800})
        if best is None or res.fun < best.fun:
            best = res
    theta = best.x.copy()
    theta[0] = max(theta[0], math.log(SD_FLOOR_M * math.sqrt(2)))
    theta[1] = max(theta[1], math.log(SD_FLOOR_M))
    probe = _model(theta)
    sd = math.hypot(probe.white_sd_m, probe.offset_sd_m)
    _, inlier = residual_loglik(d, cov_tag, cov_cam, probe)
    inl = inlier > 0.5
    if inl.sum() < MIN_RESIDUALS // 2:  # no clear inlier majority: take them all
        inl = np.ones(len(d), bool)
    cov = probe.tag_cov_scale * cov_tag + cov_cam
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
    vel_sd = ErrorModel().velocity_sd_mps
    if dv is not None:
        okv = np.isfinite(dv).all(1)
        if okv.sum() >= MIN_RESIDUALS:
            probe_v = ErrorModel(correlation_s=corr, velocity_sd_mps=SD_FLOOR_M,
                                 tag_cov_scale=probe.tag_cov_scale)
            vt, vc = velocity_variance(axis_variance(cov_tag[okv]), axis_variance(cov_cam[okv]),
                                       probe_v, VELOCITY_HALF_S)
            seen = float(np.median((dv[okv] ** 2).sum(1))) / (2.0 * math.log(2.0))
            explained = float(np.median(vt + vc)) - SD_FLOOR_M ** 2
            vel_sd = max(math.sqrt(max(seen - explained, 0.0)), SD_FLOOR_M)
    share = probe.outlier_share
    return ErrorModel(white_sd_m=max(math.sqrt(max(white2, 0.0)), SD_FLOOR_M),
                      offset_sd_m=max(math.sqrt(max(offset2, 0.0)), SD_FLOOR_M),
                      correlation_s=corr, outlier_share=max(share, MIN_OUTLIER_SHARE),
                      outlier_sd_m=min(max(probe.outlier_sd_m, ErrorModel().outlier_sd_m
                                           if share < MIN_OUTLIER_SHARE
                                           else probe.outlier_sd_m), MAX_OUTLIER_SD_M),
                      velocity_sd_mps=vel_sd,
                      tag_cov_scale=max(probe.tag_cov_scale, MIN_TAG_COV_SCALE))

