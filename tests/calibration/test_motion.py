"""The tag filter's process noise, fitted on the walker's camera track."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.calibration.motion import walker_process_noise


def walker(rate, n=600, dt=0.1, noise_sd=0.1, seed=0):
    """A velocity random walk of ``rate`` m^2/s^3 seen every ``dt`` with white position
    noise."""
    rng = np.random.default_rng(seed)
    v = np.cumsum(rng.normal(0, np.sqrt(rate * dt), (n, 2)), axis=0) + [1.0, 0.0]
    xy = np.cumsum(v * dt, axis=0)
    z = xy + rng.normal(0, noise_sd, (n, 2))
    R = np.broadcast_to(np.eye(2) * noise_sd**2, (n, 2, 2)).copy()
    return np.arange(n) * dt, z, R


@pytest.mark.parametrize("rate", [0.05, 0.3, 2.0])
def test_the_diffusion_rate_is_recovered(rate):
    fits = [walker_process_noise(*walker(rate, seed=s), dt_uwb_s=0.2) for s in range(3)]
    est = np.exp(np.mean([np.log(f.rate_m2_s3) for f in fits]))
    assert rate / 1.5 < est < rate * 1.5
    # the UKF's velocity_var is the same diffusion at the UWB interval
    assert fits[0].velocity_var == pytest.approx(fits[0].rate_m2_s3 / 0.2)


def test_misstated_position_covariances_are_not_taken_for_motion():
    t, z, R = walker(0.3)
    right = walker_process_noise(t, z, R, 0.1)
    wrong = walker_process_noise(t, z, R * 4, 0.1)  # the ground model says sd 0.2, not 0.1
    assert wrong.cov_scale == pytest.approx(0.25)
    assert wrong.rate_m2_s3 == pytest.approx(right.rate_m2_s3, rel=0.05)


def test_gaps_unsorted_rows_and_nans_are_handled_and_short_tracks_refused():
    t, z, R = walker(0.3)
    keep = np.r_[0:200, 260:600]                      # a 6-s gap
    order = np.random.default_rng(1).permutation(len(keep))
    z2 = z[keep][order].copy()
    z2[5] = np.nan
    fit = walker_process_noise(t[keep][order], z2, R[keep][order], 0.1)
    assert fit is not None and fit.n_points == len(keep) - 1
    assert 0.15 < fit.rate_m2_s3 < 0.6
    assert walker_process_noise(t[:30], z[:30], R[:30], 0.1) is None
    assert walker_process_noise(t, z, R, float("nan")) is None
