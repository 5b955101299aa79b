"""Angle helpers, the one place where angles are wrapped, differenced and averaged."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi).

    Args:
        a: Angles in radians, any shape.

    Returns:
        The wrapped angles, same shape.
    """
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def angle_residual(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """The signed smallest difference ``a - b`` in [-pi, pi)."""
    return wrap_angle(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))


def circular_mean(a: np.ndarray, weights: np.ndarray | None = None, axis: int = 0
                  ) -> np.ndarray:
    """The weighted circular mean of angles along ``axis``.

    Works with negative weights (as in unscented transforms): the mean is the angle of the
    weighted sum of unit vectors.

    Args:
        a: Angles in radians.
        weights: Weights broadcastable along ``axis`` (shape ``(a.shape[axis],)``), or None.
        axis: Axis to average over.

    Returns:
        The mean angle, ``a`` with ``axis`` removed.
    """
    a = np.asarray(a, dtype=float)
    if weights is None:
        weights = np.ones(a.shape[axis])
    w = np.asarray(weights, dtype=float)
    shape = [1] * a.ndim
    shape[axis] = -1
    w = w.reshape(shape)
    s = np.sum(w * np.sin(a), axis=axis)
    c = np.sum(w * np.cos(a), axis=axis)
    return np.arctan2(s, c)
