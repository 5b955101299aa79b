"""The run's summary figures (``run.json``'s counts) from the pipeline's helpers."""

from __future__ import annotations

import numpy as np

from optincam.io.tables import Identities, TagTracks
from optincam.pipeline import mask_reason_counts, uncertain_fractions


def _tags(var_a: list[float], var_b: list[float], smooth_var: list[float] | None = None
          ) -> TagTracks:
    var = np.array(var_a + var_b)
    n = len(var)
    cov = np.zeros((n, 2, 2))
    cov[:, 0, 0] = var  # largest eigenvalue: var (the other axis 0.1)
    cov[:, 1, 1] = 0.1
    extra = {}
    if smooth_var is not None:
        extra = {"x_smooth_m": np.zeros(n), "y_smooth_m": np.zeros(n),
                 "cov_smooth_xx": np.array(smooth_var), "cov_smooth_xy": np.zeros(n),
                 "cov_smooth_yy": np.full(n, 0.1), "smooth_lag_s": np.full(n, np.inf)}
    return TagTracks(t_s=np.arange(n, dtype=float),
                     tag_id=np.array(["a"] * len(var_a) + ["b"] * len(var_b), object),
                     xyz_world_m=np.zeros((n, 3)), cov_xy_m2=cov,
                     nlos=np.zeros(n, np.int64), extra=extra)


def test_uncertain_fraction_counts_states_above_u_th_per_tag():
    tags = _tags([0.5, 2.0, 3.0, 1.5], [0.2, 0.3])
    assert uncertain_fractions(tags, 1.5, smoothed=False) == {"a": 0.5, "b": 0.0}
    assert uncertain_fractions(tags, 0.25, smoothed=False) == {"a": 1.0, "b": 0.5}


def test_uncertain_fraction_uses_the_smoothed_states_the_matcher_uses():
    tags = _tags([4.0, 4.0, 4.0], [4.0], smooth_var=[0.5, 2.0, 0.5, 0.5])
    assert uncertain_fractions(tags, 1.5, smoothed=True) == {"a": 0.3333, "b": 0.0}
    assert uncertain_fractions(tags, 1.5, smoothed=False) == {"a": 1.0, "b": 1.0}


def test_uncertain_fraction_leaves_out_rows_without_a_state():
    # rows without a smoothed state (NaN) are not the matcher's states: left out, and a
    # tag with none at all has no fraction
    nan = float("nan")
    tags = _tags([4.0, 4.0, 4.0, 4.0], [4.0], smooth_var=[2.0, nan, 0.5, nan, nan])
    assert uncertain_fractions(tags, 1.5, smoothed=True) == {"a": 0.5, "b": None}


def test_mask_reason_counts_count_masked_rows_only():
    n = 5
    ids = Identities(frame=np.arange(n), t_s=np.arange(n, dtype=float),
                     track_id=np.arange(n), xyxy=np.zeros((n, 4)),
                     tag_id=np.array(["t", "", "", "", "t"], object),
                     confidence=np.array([0.9, 0, 0, 0, 0.8]),
                     extra={"mask_reason": np.array(["", "unassigned", "tag_stale",
                                                     "unassigned", ""], object)})
    assert mask_reason_counts(ids) == {"tag_stale": 1, "unassigned": 2}
