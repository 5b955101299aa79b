"""The UWB anchor: world <-> anchor-local <-> polar (range, azimuth, elevation).

Conventions (spec): anchor-local x = antenna boresight, y = to the anchor's left, z = up;
``x_world = position_m + rotation @ x_local``; ``range = |x_local|``,
``azimuth = atan2(y, x)``, ``elevation = atan2(z, hypot(x, y))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


def check_rotation(R: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why ``R`` is not a rotation matrix, or None when it is.

    Args:
        R: Candidate, expected (3, 3).
        tol: Tolerance on ``R^T R = I`` (max abs entry) and on ``det R = 1``.
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        return f"expected a 3x3 matrix, got shape {R.shape}"
    if not np.isfinite(R).all():
        return "contains non-finite values"
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol:
        return f"not orthonormal (max |R^T R - I| = {err:.3g})"
    det = np.linalg.det(R)
    if abs(det - 1.0) > tol:
        return f"determinant is {det:.4f}, not +1 (a reflection)"
    return None


@dataclass(frozen=True)
class AnchorPose:
    """Pose of the UWB anchor in the world frame.

    Attributes:
        position_m: (3,) anchor position in the world frame.
        rotation: (3, 3) rotation from anchor-local to world.
    """

    position_m: np.ndarray
    rotation: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.position_m, dtype=float).reshape(3)
        R = np.asarray(self.rotation, dtype=float)
        why = check_rotation(R)
        if why:
            raise ValueError(f"anchor rotation: {why}")
        object.__setattr__(self, "position_m", p)
        object.__setattr__(self, "rotation", R)

    @classmethod
    def from_yaw_pitch_roll(cls, position_m: np.ndarray, yaw_rad: float, pitch_rad: float = 0.0,
                            roll_rad: float = 0.0) -> AnchorPose:
        """Pose from intrinsic z-y'-x'' angles: boresight yawed about world z, then pitched
        (positive pitch tilts the boresight down), then rolled about the boresight."""
        R = Rotation.from_euler("ZYX", [yaw_rad, pitch_rad, roll_rad]).as_matrix()
        return cls(np.asarray(position_m, float), R)

    def world_to_local(self, p_world: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) anchor-local points."""
        return (np.asarray(p_world, float) - self.position_m) @ self.rotation

    def local_to_world(self, p_local: np.ndarray) -> np.ndarray:
        """(..., 3) anchor-local points -> (..., 3) world points."""
        return np.asarray(p_local, float) @ self.rotation.T + self.position_m

    def world_to_polar(self, p_world: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) ``(range_m, azimuth_rad, elevation_rad)``."""
        return local_to_polar(self.world_to_local(p_world))

    def polar_to_world(self, polar: np.ndarray) -> np.ndarray:
        """(..., 3) ``(range_m, azimuth_rad, elevation_rad)`` -> (..., 3) world points."""
        return self.local_to_world(polar_to_local(polar))

    def range_only_to_world(self, range_m: np.ndarray, z_world_m: float | np.ndarray,
                            azimuth_rad: np.ndarray | float = 0.0) -> np.ndarray:
        """World points at a range and world height, on the boresight side for the given
        azimuth, solving for the elevation that meets height ``z_world_m``.

        Used to start a track from a range-only reading. (..., ) -> (..., 3).
        """
        r = np.asarray(range_m, float)
        az = np.broadcast_to(np.asarray(azimuth_rad, float), r.shape)
        dz = np.asarray(z_world_m, float) - self.position_m[2]
        # World height of the local direction d(el) = (cos el cos az, cos el sin az, sin el)
        # is A cos(el) + B sin(el) = C sin(el + phi): solve for el nearest the horizon.
        Rz = self.rotation[2]
        A = Rz[0] * np.cos(az) + Rz[1] * np.sin(az)
        B = Rz[2]
        C = np.hypot(A, B)
        phi = np.arctan2(A, B)
        el = np.arcsin(np.clip(dz / np.maximum(r * C, 1e-12), -1.0, 1.0)) - phi
        el = (el + np.pi) % (2 * np.pi) - np.pi
        return self.polar_to_world(np.stack([r, az, el], -1))

    def to_dict(self) -> dict:
        """JSON form of the spec: ``{"position_m": [...], "rotation": [[...]...]}``."""
        return {"position_m": self.position_m.tolist(), "rotation": self.rotation.tolist()}


def local_to_polar(p_local: np.ndarray) -> np.ndarray:
    """(..., 3) local points -> (..., 3) ``(range_m, azimuth_rad, elevation_rad)``."""
    p = np.asarray(p_local, float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rho = np.hypot(x, y)
    return np.stack([np.sqrt(rho * rho + z * z), np.arctan2(y, x), np.arctan2(z, rho)], -1)


def polar_to_local(polar: np.ndarray) -> np.ndarray:
    """(..., 3) ``(range_m, azimuth_rad, elevation_rad)`` -> (..., 3) local points."""
    q = np.asarray(polar, float)
    r, az, el = q[..., 0], q[..., 1], q[..., 2]
    ce = np.cos(el)
    return np.stack([r * ce * np.cos(az), r * ce * np.sin(az), r * np.sin(el)], -1)
