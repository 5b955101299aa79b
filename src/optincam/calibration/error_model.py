"""The tag-to-carrier error model, fitted on the walking demonstration (paper Sec. IV's
idea: the walk shows the tag and its carrier's camera track together).

On the walk the carrier is known (the one walker), so the residuals between the tag's
states (as a run makes them: the UWB tracker with the calibration just fitted, its
smoothed states) and the walker's ground positions (as a run makes them) are samples of
exactly what :mod:`optincam.matching.likelihood` models:

* ``outlier_share`` / ``outlier_sd_m``: a two-component Gaussian mixture on the residuals
  (EM, the inlier spread and the outliers' extra spread and share);
* ``white_sd_m`` and ``offset_sd_m``: the inliers' per-axis variance beyond the states' own
  covariances, split by the frame-to-frame differences (half their variance is the part
  that changes each frame; the rest persists);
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


def _mixture(d: np.ndarray, iters: int = 50) -> tuple[np.ndarray, float, float]:
    """Two-component isotropic mixture on (n, 2) residuals by EM: ``(inlier, share, sd)``
    with ``inlier`` (n,) the inlier responsibilities, the outliers' share and total sd."""
    r2 = (d ** 2).sum(1)
    med = float(np.median(r2))
    s_in, s_out, e = med / 2.0 / math.log(2.0) / 2.0 + 1e-6, 4.0 * med + 1e-3, 0.05
    g = np.ones(len(d))
    for _ in range(iters):
        l_in = -r2 / (2 * s_in) - math.log(2 * math.pi * s_in)
        l_out = -r2 / (2 * s_out) - math.log(2 * math.pi * s_out)
        a, b = math.log1p(-e) + l_in, math.log(e) + l_out
        g = 1.0 / (1.0 + np.exp(np.clip(b - a, -50, 50)))
        e = float(np.clip(1.0 - g.mean(), 1e-3, 0.5))
        s_in = float((g * r2).sum() / (2 * g.sum())) + 1e-9
        s_out = max(float(((1 - g) * r2).sum() / (2 * (1 - g).sum() + 1e-9)), 2 * s_in)
    return g, e, math.sqrt(s_out)


def fit_error_model(t_s: np.ndarray, d: np.ndarray, cov: np.ndarray) -> ErrorModel | None:
    """Fit the error model on the walk's residuals (module docstring).

    Args:
        t_s: (n,) times of the walker's rows with a residual, sorted.
        d: (n, 2) residuals tag - walker, m.
        cov: (n, 2, 2) the states' own covariances (tag's + ground position's).

    Returns:
        The fitted model, or None where fewer than :data:`MIN_RESIDUALS` residuals.
    """
    ok = np.isfinite(d).all(1) & np.isfinite(cov).all(axis=(1, 2))
    t_s, d, cov = t_s[ok], d[ok], cov[ok]
    if len(d) < MIN_RESIDUALS:
        return None
    g, share, sd_out_total = _mixture(d - np.median(d, axis=0))
    inl = g > 0.5
    di = d[inl] - d[inl].mean(0)
    total = float((di ** 2).mean())  # per axis (mean over both)
    own = float(np.mean(cov[inl][:, [0, 1], [0, 1]]))
    diffs = np.diff(d[inl], axis=0)
    white2 = 0.5 * float((diffs ** 2).mean()) if len(diffs) else 0.0
    beyond = max(total - own, 0.0)
    white2 = min(white2, beyond)
    offset2 = max(beyond - white2, 0.0)
    dur = float(t_s[-1] - t_s[0])
    corr = integrated_autocorrelation_s(t_s[inl], di)
    corr = float(np.clip(corr, float(np.median(np.diff(t_s))), max(dur / 3.0, 1.0)))
    sd_in = math.sqrt(max(total, 0.0) + own)
    return ErrorModel(white_sd_m=max(math.sqrt(white2), SD_FLOOR_M),
                      offset_sd_m=max(math.sqrt(offset2), SD_FLOOR_M),
                      correlation_s=corr, outlier_share=float(share),
                      outlier_sd_m=max(math.sqrt(max(sd_out_total ** 2 - sd_in ** 2, 0.0)),
                                       SD_FLOOR_M))
