"""The pinhole camera with OpenCV distortion: project, back-project, rays to planes.

Conventions (spec): ``x_cam = R @ x_world + t``; ``dist`` in OpenCV order
``(k1, k2, p1, p2[, k3])``; pixel origin at the top-left corner.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from optincam.geometry.anchor import check_rotation
from optincam.io.errors import InputFileError


@dataclass(frozen=True)
class CameraModel:
    """A calibrated camera.

    Attributes:
        K: (3, 3) intrinsic matrix.
        dist: (5,) distortion ``k1, k2, p1, p2, k3``.
        R: (3, 3) world-to-camera rotation.
        t: (3,) world-to-camera translation.
        image_size: ``(width, height)`` in pixels.
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        K = np.asarray(self.K, float)
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise ValueError(f"K must be a finite 3x3 matrix, got shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError("K: focal lengths must be positive")
        d = np.zeros(5)
        dist = np.asarray(self.dist, float).reshape(-1)
        if dist.size not in (4, 5) or not np.isfinite(dist).all():
            raise ValueError(f"dist must have 4 or 5 finite values, got {dist.size}")
        d[: dist.size] = dist
        R = np.asarray(self.R, float)
        why = check_rotation(R)
        if why:
            raise ValueError(f"R is not a rotation: {why}")
        t = np.asarray(self.t, float).reshape(3)
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise ValueError(f"image_size must be positive, got {self.image_size}")
        for k, v in (("K", K), ("dist", d), ("R", R), ("t", t), ("image_size", (w, h))):
            object.__setattr__(self, k, v)

    # ------------------------------------------------------------------ basic frames
    @property
    def fx(self) -> float:
        """Horizontal focal length in pixels."""
        return float(self.K[0, 0])

    @property
    def centre_world_m(self) -> np.ndarray:
        """(3,) camera centre in the world frame."""
        return -self.R.T @ self.t

    def world_to_camera(self, p_world: np.ndarray) -> np.ndarray:
        """(..., 3) world points -> (..., 3) camera-frame points."""
        return np.asarray(p_world, float) @ self.R.T + self.t

    # ------------------------------------------------------------------ distortion
    def distort(self, xy_norm: np.ndarray) -> np.ndarray:
        """(..., 2) undistorted normalised coordinates -> distorted normalised ones."""
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy_norm[..., 0], xy_norm[..., 1]
        r2 = x * x + y * y
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.stack([xd, yd], -1)

    def undistort(self, xy_dist: np.ndarray, iterations: int = 20) -> np.ndarray:
        """(..., 2) distorted normalised coordinates -> undistorted (fixed-point iteration,
        as OpenCV's ``undistortPoints``)."""
        xy_dist = np.asarray(xy_dist, float)
        if not self.dist.any():
            return xy_dist.copy()
        k1, k2, p1, p2, k3 = self.dist
        x, y = xy_dist[..., 0].copy(), xy_dist[..., 1].copy()
        x0, y0 = x.copy(), y.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            icdist = 1.0 / (1 + r2 * (k1 + r2 * (k2 + r2 * k3)))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x = (x0 - dx) * icdist
            y = (y0 - dy) * icdist
        return np.stack([x, y], -1)

    # ------------------------------------------------------------------ projection
    def project(self, p_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        Args:
            p_world: (N, 3) world points.

        Returns:
            ``(uv, depth)``: (N, 2) pixels (NaN behind the camera) and (N,) camera-frame z.
        """
        pc = self.world_to_camera(p_world)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = pc[..., :2] / z[..., None]
        xy = self.distort(xy)
        uv = xy @ self.K[:2, :2].T + self.K[:2, 2]
        uv[z <= 1e-9] = np.nan
        return uv, z

    def pixel_to_ray(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 3) unit ray directions in the world frame (from the centre)."""
        uv = np.asarray(uv, float)
        Kinv = np.linalg.inv(self.K)
        xy_d = uv @ Kinv[:2, :2].T + Kinv[:2, 2]
        xy = self.undistort(xy_d)
        d_cam = np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], -1)
        d_world = d_cam @ self.R  # R^T d
        return d_world / np.linalg.norm(d_world, axis=-1, keepdims=True)

    def pixel_to_plane(self, uv: np.ndarray, z_world_m: float | np.ndarray = 0.0
                       ) -> np.ndarray:
        """Intersect pixel rays with the horizontal plane ``z = z_world_m``.

        Args:
            uv: (N, 2) pixels.
            z_world_m: Plane height, scalar or (N,).

        Returns:
            (N, 3) world points; NaN where the ray is parallel to or points away from it.
        """
        d = self.pixel_to_ray(uv)
        c = self.centre_world_m
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (np.asarray(z_world_m, float) - c[2]) / d[..., 2]
        s = np.where(s > 0, s, np.nan)
        return c + s[..., None] * d

    def pixel_at_depth(self, uv: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """World points along the pixels' rays at camera-frame depth ``depth_m`` (z_cam).

        Args:
            uv: (N, 2) pixels.
            depth_m: (N,) camera-frame depths.

        Returns:
            (N, 3) world points.
        """
        uv = np.asarray(uv, float)
        Kinv = np.linalg.inv(self.K)
        xy = self.undistort(uv @ Kinv[:2, :2].T + Kinv[:2, 2])
        d = np.asarray(depth_m, float)[..., None]
        pc = np.concatenate([xy * d, d], -1)
        return (pc - self.t) @ self.R

    # ------------------------------------------------------------------ files
    def to_dict(self) -> dict:
        """The spec's ``camera.json`` form."""
        return {"image_size": [int(v) for v in self.image_size], "K": self.K.tolist(),
                "dist": self.dist.tolist(), "R": self.R.tolist(), "t": self.t.tolist()}

    @classmethod
    def from_dict(cls, d: dict, source: str | Path = "camera.json") -> CameraModel:
        """Build from the spec's JSON form, with errors naming ``source`` and the key."""
        if not isinstance(d, dict):
            raise InputFileError(source, "camera must be a JSON object")
        for key in ("image_size", "K", "dist", "R", "t"):
            if key not in d:
                raise InputFileError(source, f"missing key '{key}'")
        try:
            arrays = {k: np.asarray(d[k], dtype=float) for k in ("image_size", "K", "dist",
                                                                  "R", "t")}
        except (TypeError, ValueError):
            raise InputFileError(source, "K, dist, R, t and image_size must be numeric "
                                         "arrays") from None
        shapes = {"image_size": (2,), "K": (3, 3), "R": (3, 3), "t": (3,)}
        for k, shape in shapes.items():
            if arrays[k].shape != shape:
                raise InputFileError(source, f"'{k}' must have shape {list(shape)}, got "
                                             f"{list(arrays[k].shape)}")
        if not np.isfinite(np.concatenate([a.ravel() for a in arrays.values()])).all():
            raise InputFileError(source, "camera values must be finite (no NaN)")
        why = check_rotation(arrays["R"])
        if why:
            raise InputFileError(source, f"'R' is not a rotation matrix: {why}")
        if arrays["dist"].size not in (4, 5, 8, 12, 14):
            raise InputFileError(source, f"'dist' must have 4 or 5 values, got "
                                         f"{arrays['dist'].size}")
        dist = arrays["dist"].ravel()
        if dist.size > 5:
            if np.abs(dist[5:]).max() > 0:
                raise InputFileError(source, "only k1, k2, p1, p2, k3 distortion is "
                                             "supported; higher terms must be 0")
            dist = dist[:5]
        try:
            return cls(K=arrays["K"], dist=dist, R=arrays["R"], t=arrays["t"],
                       image_size=(int(arrays["image_size"][0]), int(arrays["image_size"][1])))
        except ValueError as e:
            raise InputFileError(source, str(e)) from None

    @classmethod
    def from_json(cls, path: str | Path) -> CameraModel:
        """Read ``camera.json`` (:func:`optincam.io.jsonio.read_camera`: damaged bytes,
        wrong structure and strings or booleans for numbers are errors naming the file)."""
        from optincam.io.jsonio import read_camera

        return read_camera(path)

    def to_json(self, path: str | Path) -> Path:
        """Write ``camera.json``."""
        from optincam.io.csvio import write_text_atomic

        return write_text_atomic(path, json.dumps(self.to_dict(), indent=2) + "\n")
