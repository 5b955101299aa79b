"""A batched, vectorised unscented Kalman filter for UWB tags (paper Sec. III-A).

Every function works on a batch of ``B`` independent tags at once; each tag has its own
state, covariance, time step and observation noise.

Model:
    * State ``s = (x, vx, y, vy, z)`` in the world frame (metres, m/s).
    * Motion: constant velocity in x and y, constant position in z.
    * Process noise ``Q = block_diag(Q_dwn(dt, velocity_var), q_z)``, where ``Q_dwn`` is
      filterpy's ``Q_discrete_white_noise(dim=2, dt, var=velocity_var, block_size=2)``
      (re-implemented here, vectorised over per-tag ``dt``; the paper computes Q with that
      function) and ``q_z`` is the height noise. filterpy has no 1-D white-noise model, so
      the paper's height variance (0.25 m^2 for the 0.2 s UWB period) is used as the
      variance *per reference period*: ``q_z = height_var * dt / height_ref_dt_s`` (a random
      walk whose variance grows linearly with time and equals ``height_var`` at
      ``dt = height_ref_dt_s``). With ``height_ref_dt_s=None`` it is ``height_var`` per
      step regardless of ``dt`` (the literal constant-Q reading).
    * Observation ``h(s) = AnchorPose.world_to_polar((x, y, z)) = (range, azimuth,
      elevation)``; range-only readings observe ``range`` alone (a 1-D update).

Unscented transform: Merwe scaled sigma points (``2n + 1 = 11`` points), weights exactly as
filterpy's ``MerweScaledSigmaPoints(n, alpha, beta, kappa)``. Defaults ``alpha = 1``,
``beta = 2``, ``kappa = 0``: ``lambda = 0``, so the centre point has mean weight 0 and
covariance weight 2 and all other weights are ``1 / (2n)``. No weight is negative, so the
unscented covariances are positive semi-definite by construction (small ``alpha`` such as
0.1 gives a centre mean weight of about -99 and loses that guarantee), and the points sit
``sqrt(5)`` standard deviations out, where they see the curvature of the polar map.

filterpy semantics followed (filterpy 2.0.0, ``UnscentedKalmanFilter``):
    * ``predict`` propagates sigma points through ``f``, forms the prior with Q, then
      **re-draws** sigma points from the prior ``(x, P)``; ``update`` passes those through
      ``h``. So Q is part of the innovation and cross covariances. (filterpy 1.4.5 instead
      reused the propagated points, leaving Q out of them; ``sigma_mode="propagate"``
      reproduces that, for comparison with the paper, which most likely ran 1.4.5.)
      2.0.0 is the default because it is the released version in use here and its
      update is the textbook UKF (the sigma points represent the prior actually used).
    * The motion model is linear, so the unscented prediction of mean and covariance is
      exactly ``F x`` and ``F P F^T + Q`` (the weights sum to one and the points are
      symmetric); it is computed in that closed form.
    * ``update``: ``zp``, ``S = sum Wc dz dz^T + R``, ``Pxz = sum Wc dx dz^T``,
      ``K = Pxz S^-1``, ``x += K (z - zp)``, ``P -= K S K^T``; angle means by
      :func:`~optincam.geometry.angles.circular_mean` and angle differences by
      :func:`~optincam.geometry.angles.angle_residual` (filterpy's ``z_mean_fn`` and
      ``residual_z`` hooks).

Numerical safeguards (not in filterpy): covariances are symmetrised after every step, the
matrix square root is a Cholesky factor with a fallback (relative jitter, then an
eigen-decomposition square root with clipped eigenvalues), and a posterior that is not
positive definite is repaired the same way. Filter results that are not finite are
flagged (``ok``) so the caller can reject them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from optincam.geometry.anchor import AnchorPose
from optincam.geometry.angles import angle_residual, circular_mean

__all__ = [
    "POS_INDEX",
    "STATE_DIM",
    "BatchUkf",
    "MerweWeights",
    "UkfUpdate",
    "make_pd",
    "merwe_weights",
    "process_noise",
    "q_discrete_white_noise",
    "robust_sqrt",
    "sigma_points",
    "transition_matrix",
]

#: Length of the state ``(x, vx, y, vy, z)``.
STATE_DIM = 5
#: Indices of the position ``(x, y, z)`` in the state.
POS_INDEX = (0, 2, 4)
_POS = np.array(POS_INDEX)

SigmaMode = Literal["redraw", "propagate"]


# --------------------------------------------------------------------------- process model


def q_discrete_white_noise(dt: np.ndarray | float, var: float, block_size: int = 2
                           ) -> np.ndarray:
    """filterpy's ``Q_discrete_white_noise(dim=2, dt, var, block_size)``, batched over dt.

    Per block (position, velocity) of a constant-velocity model driven by piecewise
    constant white acceleration::

        var * [[dt^4 / 4, dt^3 / 2],
               [dt^3 / 2, dt^2    ]]

    and ``block_size`` such blocks on the diagonal (filterpy's ``order_by_dim=True``).

    Args:
        dt: (B,) or scalar time steps, seconds.
        var: Variance of the white noise (filterpy's ``var``).
        block_size: Number of spatial dimensions.

    Returns:
        (B, 2 * block_size, 2 * block_size) or, for a scalar dt, (2 * block_size,) * 2.
    """
    dt_arr = np.asarray(dt, dtype=float)
    d = dt_arr.reshape(-1)
    q = np.zeros((d.size, 2 * block_size, 2 * block_size))
    d2 = d * d
    q11, q12, q22 = 0.25 * d2 * d2 * var, 0.5 * d2 * d * var, d2 * var
    for b in range(block_size):
        i = 2 * b
        q[:, i, i] = q11
        q[:, i, i + 1] = q12
        q[:, i + 1, i] = q12
        q[:, i + 1, i + 1] = q22
    return q[0] if dt_arr.ndim == 0 else q.reshape(dt_arr.shape + q.shape[1:])


def process_noise(dt: np.ndarray, velocity_var: float, height_var: float,
                  height_ref_dt_s: float | None = 0.2) -> np.ndarray:
    """Q of the 5-D state: ``block_diag(Q_dwn(dt, velocity_var, 2), q_z)``.

    Args:
        dt: (B,) time steps, seconds (>= 0).
        velocity_var: ``var`` of :func:`q_discrete_white_noise` for x and y.
        height_var: Height variance per ``height_ref_dt_s`` (see the module docstring).
        height_ref_dt_s: Reference period of ``height_var``; None: ``height_var`` per step.

    Returns:
        (B, 5, 5).
    """
    dt = np.asarray(dt, dtype=float).reshape(-1)
    q = np.zeros((dt.size, STATE_DIM, STATE_DIM))
    q[:, :4, :4] = q_discrete_white_noise(dt, velocity_var, 2)
    if height_ref_dt_s is None:
        q[:, 4, 4] = height_var
    else:
        q[:, 4, 4] = height_var * dt / height_ref_dt_s
    return q


def transition_matrix(dt: np.ndarray) -> np.ndarray:
    """F of the 5-D state (constant velocity in x, y; constant z).

    Args:
        dt: (B,) time steps.

    Returns:
        (B, 5, 5).
    """
    dt = np.asarray(dt, dtype=float).reshape(-1)
    F = np.broadcast_to(np.eye(STATE_DIM), (dt.size, STATE_DIM, STATE_DIM)).copy()
    F[:, 0, 1] = dt
    F[:, 2, 3] = dt
    return F


def _apply_f(x: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """``F x`` for (B, ..., 5) states and (B,) time steps, without building F."""
    out = x.copy()
    shape = (-1,) + (1,) * (x.ndim - 2)
    d = dt.reshape(shape)
    out[..., 0] += d * x[..., 1]
    out[..., 2] += d * x[..., 3]
    return out


# --------------------------------------------------------------------------- sigma points


@dataclass(frozen=True)
class MerweWeights:
    """Weights of Merwe's scaled sigma points (as filterpy's ``MerweScaledSigmaPoints``).

    Attributes:
        n: State dimension.
        lam: ``lambda = alpha^2 (n + kappa) - n``.
        Wm: (2n + 1,) mean weights.
        Wc: (2n + 1,) covariance weights.
    """

    n: int
    lam: float
    Wm: np.ndarray
    Wc: np.ndarray


def merwe_weights(n: int, alpha: float, beta: float, kappa: float) -> MerweWeights:
    """Merwe scaled sigma-point weights, as filterpy computes them.

    Args:
        n: State dimension.
        alpha: Spread of the points (``0 < alpha <= 1`` usually).
        beta: Prior knowledge of the distribution (2 is optimal for Gaussians).
        kappa: Secondary scaling.

    Returns:
        The weights.

    Raises:
        ValueError: ``n + lambda <= 0``.
    """
    lam = alpha * alpha * (n + kappa) - n
    if not n + lam > 0:
        raise ValueError(f"sigma-point parameters give n + lambda = {n + lam} <= 0")
    c = 0.5 / (n + lam)
    Wm = np.full(2 * n + 1, c)
    Wc = np.full(2 * n + 1, c)
    Wm[0] = lam / (n + lam)
    Wc[0] = lam / (n + lam) + (1.0 - alpha * alpha + beta)
    return MerweWeights(n=n, lam=float(lam), Wm=Wm, Wc=Wc)


def _symmetrise(A: np.ndarray) -> np.ndarray:
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _eig_sqrt(A: np.ndarray, rel_floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Square root ``V sqrt(max(w, floor))`` of one symmetric matrix and the repaired A."""
    scale = max(float(np.abs(np.trace(A))) / A.shape[0], 1e-300)
    w, V = np.linalg.eigh(A)
    w = np.maximum(w, rel_floor * scale)
    S = V * np.sqrt(w)
    return S, (V * w) @ V.T


def _repair_one(A: np.ndarray, jitters: tuple[float, ...], rel_floor: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """(square root, repaired matrix) of one symmetric matrix that failed Cholesky."""
    n = A.shape[0]
    if not np.isfinite(A).all():
        nan = np.full_like(A, np.nan)
        return nan, nan
    scale = max(float(np.abs(np.trace(A))) / n, 1e-300)
    for j in jitters:
        Aj = A + (j * scale) * np.eye(n)
        try:
            return np.linalg.cholesky(Aj), Aj
        except np.linalg.LinAlgError:
            continue
    return _eig_sqrt(A, rel_floor)


def robust_sqrt(A: np.ndarray, jitters: tuple[float, ...] = (1e-12, 1e-9, 1e-6),
                rel_floor: float = 1e-12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matrix square roots ``S S^T = A`` of a batch of symmetric matrices.

    Cholesky (lower) where it succeeds; else Cholesky of ``A + j * mean(diag) * I`` for
    the jitters in turn; else the eigen-decomposition root with eigenvalues clipped to
    ``rel_floor * mean(|diag|)``. Non-finite matrices give NaN roots.

    Args:
        A: (B, n, n) matrices (symmetrised first).
        jitters: Relative jitters to try.
        rel_floor: Relative eigenvalue floor of the last resort.

    Returns:
        ``(S, A_used, repaired)``: (B, n, n) roots, (B, n, n) the matrices they are roots
        of (``A`` itself where not repaired) and (B,) bool, True where repaired.
    """
    A = _symmetrise(np.asarray(A, dtype=float))
    repaired = np.zeros(A.shape[0], dtype=bool)
    try:
        L = np.linalg.cholesky(A)
        if np.isfinite(L).all():
            return L, A, repaired
    except np.linalg.LinAlgError:
        pass
    L = np.empty_like(A)
    A_used = A.copy()
    for i in range(A.shape[0]):
        try:
            Li = np.linalg.cholesky(A[i])
            if np.isfinite(Li).all():
                L[i] = Li
                continue
        except np.linalg.LinAlgError:
            pass
        repaired[i] = True
        L[i], A_used[i] = _repair_one(A[i], jitters, rel_floor)
    return L, A_used, repaired


def make_pd(P: np.ndarray, rel_floor: float = 1e-12) -> np.ndarray:
    """Symmetrised ``P`` with non-positive-definite members repaired (eigenvalue clip).

    Args:
        P: (B, n, n).
        rel_floor: Eigenvalue floor relative to the mean absolute diagonal.

    Returns:
        (B, n, n) symmetric matrices, positive definite where the input was finite.
    """
    P = _symmetrise(np.asarray(P, dtype=float))
    try:
        np.linalg.cholesky(P)
        return P
    except np.linalg.LinAlgError:
        pass
    out = P.copy()
    for i in range(P.shape[0]):
        if not np.isfinite(P[i]).all():
            continue
        try:
            np.linalg.cholesky(P[i])
        except np.linalg.LinAlgError:
            out[i] = _symmetrise(_eig_sqrt(P[i], rel_floor)[1])
    return out


def sigma_points(x: np.ndarray, P: np.ndarray, weights: MerweWeights) -> np.ndarray:
    """Merwe sigma points ``x, x + S_k, x - S_k`` with ``S S^T = (n + lambda) P``.

    Same points and order as filterpy's ``MerweScaledSigmaPoints.sigma_points`` (its rows
    of the upper Cholesky factor are the columns of the lower one used here).

    Args:
        x: (B, n) means.
        P: (B, n, n) covariances.
        weights: The sigma-point weights.

    Returns:
        (B, 2n + 1, n).
    """
    S, _, _ = robust_sqrt((weights.n + weights.lam) * P)
    St = np.swapaxes(S, -1, -2)  # row k = column k of S
    return np.concatenate([x[:, None, :], x[:, None, :] + St, x[:, None, :] - St], axis=1)


# --------------------------------------------------------------------------- the filter


@dataclass(frozen=True)
class UkfUpdate:
    """Result of a batched update.

    Attributes:
        x: (B, 5) posterior means (the prior where ``ok`` is False).
        P: (B, 5, 5) posterior covariances (the prior where ``ok`` is False).
        innovation: (B, m) ``z - zp`` (angles wrapped).
        S: (B, m, m) innovation covariances.
        mahalanobis2: (B,) squared Mahalanobis distance of the innovation.
        ok: (B,) bool, False where the update was not finite (posterior not applied).
    """

    x: np.ndarray
    P: np.ndarray
    innovation: np.ndarray
    S: np.ndarray
    mahalanobis2: np.ndarray
    ok: np.ndarray


class BatchUkf:
    """The UWB tag UKF, vectorised over a batch of tags (see the module docstring).

    The filter is stateless: arrays go in and out, so one instance serves any number of
    tags and the caller keeps the states.

    Args:
        anchor: The anchor pose (observation model).
        velocity_var: Process-noise ``var`` of the ground velocity (paper: 4.0).
        height_var: Height process-noise variance per ``height_ref_dt_s`` (paper: 0.25).
        alpha: Merwe sigma-point spread (default 1.0).
        beta: Merwe beta (default 2.0).
        kappa: Merwe kappa (default 0.0).
        height_ref_dt_s: Reference period of ``height_var`` (default 0.2 s, the paper's
            UWB period); None: ``height_var`` per step.
        sigma_mode: ``"redraw"`` (filterpy 2.0.0, default) or ``"propagate"`` (1.4.5).
    """

    def __init__(self, anchor: AnchorPose, velocity_var: float = 4.0, height_var: float = 0.25,
                 alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0,
                 height_ref_dt_s: float | None = 0.2, sigma_mode: SigmaMode = "redraw") -> None:
        if sigma_mode not in ("redraw", "propagate"):
            raise ValueError(f"sigma_mode must be 'redraw' or 'propagate', got {sigma_mode!r}")
        self.anchor = anchor
        self.velocity_var = float(velocity_var)
        self.height_var = float(height_var)
        self.height_ref_dt_s = height_ref_dt_s
        self.sigma_mode: SigmaMode = sigma_mode
        self.weights = merwe_weights(STATE_DIM, alpha, beta, kappa)
        self._rot = anchor.rotation
        self._pos = anchor.position_m

    # ----------------------------------------------------------------- predict
    def Q(self, dt: np.ndarray) -> np.ndarray:
        """(B, 5, 5) process noise for (B,) time steps."""
        return process_noise(dt, self.velocity_var, self.height_var, self.height_ref_dt_s)

    def predict_moments(self, x: np.ndarray, P: np.ndarray, dt: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """The prior ``F x``, ``F P F^T + Q`` (equal to the unscented prediction).

        Args:
            x: (B, 5) means.
            P: (B, 5, 5) covariances.
            dt: (B,) time steps, seconds.

        Returns:
            ``(x_prior (B, 5), P_prior (B, 5, 5))``, the covariance symmetrised.
        """
        dt = np.asarray(dt, dtype=float).reshape(-1)
        xp = _apply_f(x, dt)
        # F P F^T by row then column operations (F = I + dt at (0, 1) and (2, 3))
        d = dt[:, None]
        Pp = P.copy()
        Pp[:, 0, :] += d * P[:, 1, :]
        Pp[:, 2, :] += d * P[:, 3, :]
        Pp[:, :, 0] += d * Pp[:, :, 1]
        Pp[:, :, 2] += d * Pp[:, :, 3]
        # + Q (the non-zero entries of process_noise)
        d2 = dt * dt
        vv = self.velocity_var
        q11, q12, q22 = 0.25 * d2 * d2 * vv, 0.5 * d2 * dt * vv, d2 * vv
        for i in (0, 2):
            Pp[:, i, i] += q11
            Pp[:, i, i + 1] += q12
            Pp[:, i + 1, i] += q12
            Pp[:, i + 1, i + 1] += q22
        if self.height_ref_dt_s is None:
            Pp[:, 4, 4] += self.height_var
        else:
            Pp[:, 4, 4] += self.height_var * dt / self.height_ref_dt_s
        return xp, _symmetrise(Pp)

    def predict(self, x: np.ndarray, P: np.ndarray, dt: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Predict, and give the sigma points the update will use.

        Args:
            x: (B, 5) posterior means.
            P: (B, 5, 5) posterior covariances.
            dt: (B,) time steps, seconds (>= 0).

        Returns:
            ``(x_prior (B, 5), P_prior (B, 5, 5), sigmas (B, 11, 5))``: the sigma points
            re-drawn from the prior (``"redraw"``) or the posterior's points moved by f
            (``"propagate"``).
        """
        dt = np.asarray(dt, dtype=float).reshape(-1)
        xp, Pp = self.predict_moments(x, P, dt)
        if self.sigma_mode == "redraw":
            sig = sigma_points(xp, Pp, self.weights)
        else:
            sig = _apply_f(sigma_points(x, P, self.weights), dt)
        return xp, Pp, sig

    # ----------------------------------------------------------------- observe
    def h(self, states: np.ndarray) -> np.ndarray:
        """(..., 5) states -> (..., 3) ``(range_m, azimuth_rad, elevation_rad)``."""
        local = (states[..., _POS] - self._pos) @ self._rot
        x, y, z = local[..., 0], local[..., 1], local[..., 2]
        rho = np.hypot(x, y)
        return np.stack([np.sqrt(rho * rho + z * z), np.arctan2(y, x), np.arctan2(z, rho)], -1)

    def h_range(self, states: np.ndarray) -> np.ndarray:
        """(..., 5) states -> (..., 1) range."""
        d = states[..., _POS] - self._pos
        return np.sqrt(np.sum(d * d, axis=-1))[..., None]

    def update(self, x: np.ndarray, P: np.ndarray, sigmas: np.ndarray, z: np.ndarray,
               R: np.ndarray) -> UkfUpdate:
        """Update with full polar readings ``(range, azimuth, elevation)``.

        Args:
            x: (B, 5) prior means.
            P: (B, 5, 5) prior covariances.
            sigmas: (B, 11, 5) sigma points from :meth:`predict`.
            z: (B, 3) readings (radians).
            R: (B, 3, 3) observation noise per reading.

        Returns:
            The update.
        """
        return self._update(x, P, sigmas, z, R, self.h(sigmas), angles=True)

    def update_range(self, x: np.ndarray, P: np.ndarray, sigmas: np.ndarray, r: np.ndarray,
                     R_rr: np.ndarray) -> UkfUpdate:
        """Range-only update (1-D observation).

        Args:
            x: (B, 5) prior means.
            P: (B, 5, 5) prior covariances.
            sigmas: (B, 11, 5) sigma points from :meth:`predict`.
            r: (B,) or (B, 1) ranges.
            R_rr: (B,) range variances (or (B, 1, 1)).

        Returns:
            The update (``innovation`` (B, 1), ``S`` (B, 1, 1)).
        """
        z = np.asarray(r, dtype=float).reshape(-1, 1)
        R = np.asarray(R_rr, dtype=float).reshape(-1, 1, 1)
        return self._update(x, P, sigmas, z, R, self.h_range(sigmas), angles=False)

    def _update(self, x: np.ndarray, P: np.ndarray, sigmas: np.ndarray, z: np.ndarray,
                R: np.ndarray, Z: np.ndarray, angles: bool) -> UkfUpdate:
        w = self.weights
        Wm, Wc = w.Wm, w.Wc
        # mean of the sigma observations (circular for the angles)
        if angles:
            zp = np.empty((Z.shape[0], Z.shape[2]))
            zp[:, 0] = Z[:, :, 0] @ Wm
            zp[:, 1:] = circular_mean(Z[:, :, 1:], Wm, axis=1)
            dZ = np.empty_like(Z)
            dZ[..., 0] = Z[..., 0] - zp[:, None, 0]
            dZ[..., 1:] = angle_residual(Z[..., 1:], zp[:, None, 1:])
            y = np.empty_like(zp)
            y[:, 0] = z[:, 0] - zp[:, 0]
            y[:, 1:] = angle_residual(z[:, 1:], zp[:, 1:])
        else:
            zp = np.einsum("bsm,s->bm", Z, Wm)
            dZ = Z - zp[:, None, :]
            y = z - zp
        dX = sigmas - x[:, None, :]
        dZw = dZ * Wc[None, :, None]
        S = _symmetrise(np.swapaxes(dZw, 1, 2) @ dZ + R)
        Pxz = np.swapaxes(dX, 1, 2) @ dZw  # (B, 5, m)
        K, Sinv_y = _gain(S, Pxz, y)
        x_new = x + (K @ y[:, :, None])[:, :, 0]
        P_new = P - K @ S @ np.swapaxes(K, 1, 2)
        P_new = make_pd(P_new)
        d2 = np.sum(y * Sinv_y, axis=1)
        with np.errstate(over="ignore", invalid="ignore"):
            all_finite = np.isfinite(P_new.sum() + x_new.sum() + d2.sum())
        if all_finite:
            ok = np.ones(x.shape[0], dtype=bool)
        else:
            ok = (np.isfinite(x_new).all(axis=1) & np.isfinite(P_new).all(axis=(1, 2))
                  & np.isfinite(d2))
        if not ok.all():
            x_new = np.where(ok[:, None], x_new, x)
            P_new = np.where(ok[:, None, None], P_new, P)
        return UkfUpdate(x=x_new, P=P_new, innovation=y, S=S, mahalanobis2=d2, ok=ok)


def _gain(S: np.ndarray, Pxz: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``K = Pxz S^-1`` and ``S^-1 y`` for (B, m, m) symmetric S (pseudo-inverse fallback)."""
    m = S.shape[-1]
    if m == 1:
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / S[:, 0, 0]
        return Pxz * inv[:, None, None], y * inv[:, None]
    rhs = np.concatenate([np.swapaxes(Pxz, 1, 2), y[:, :, None]], axis=2)  # (B, m, 6)
    try:
        sol = np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:
        sol = np.empty_like(rhs)
        for i in range(S.shape[0]):
            try:
                sol[i] = np.linalg.solve(S[i], rhs[i])
            except np.linalg.LinAlgError:
                if np.isfinite(S[i]).all():
                    sol[i] = np.linalg.pinv(S[i]) @ rhs[i]
                else:
                    sol[i] = np.nan
    return np.swapaxes(sol[:, :, :-1], 1, 2), sol[:, :, -1]
