"""The fixed part of a simulated scene: walking area, camera and anchor (the "layout").

World frame (spec): right-handed, z up, ground z = 0. Seen from the camera, x points to
the right and y away from the camera, into the walking area. The origin is the middle of
the area's axis, half way between its near and far edges (where the paper placed the
marker that defines the world frame). The camera stands on a tripod in front of the near
edge; the UWB anchor stands beside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from optincam.geometry.anchor import AnchorPose
from optincam.geometry.camera import CameraModel

__all__ = ["Area", "Layout", "draw_layout", "look_rotation"]


@dataclass(frozen=True)
class Area:
    """A convex polygonal walking area on the ground.

    Attributes:
        corners_xy_m: (K, 2) corners in counter-clockwise order (seen from above).
    """

    corners_xy_m: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.corners_xy_m, float)
        if c.ndim != 2 or c.shape[1] != 2 or len(c) < 3:
            raise ValueError(f"area corners must be (K>=3, 2), got {c.shape}")
        e = np.roll(c, -1, axis=0) - c
        cross = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        if not (cross > 0).all():
            raise ValueError("area corners must form a convex counter-clockwise polygon")
        object.__setattr__(self, "corners_xy_m", c)

    @cached_property
    def edge_normals(self) -> np.ndarray:
        """(K, 2) unit inward normals of the edges (edge k runs from corner k to k+1)."""
        e = np.roll(self.corners_xy_m, -1, axis=0) - self.corners_xy_m
        n = np.stack([-e[:, 1], e[:, 0]], -1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    @property
    def centre_xy_m(self) -> np.ndarray:
        """(2,) area centroid."""
        tri_a, tri_c = self._triangles()
        return (tri_a[:, None] * tri_c).sum(0) / tri_a.sum()

    @property
    def area_m2(self) -> float:
        """Surface of the area."""
        return float(self._triangles()[0].sum())

    def _triangles(self) -> tuple[np.ndarray, np.ndarray]:
        c = self.corners_xy_m
        a, b, d = c[0], c[1:-1], c[2:]
        u, v = b - a, d - a
        areas = 0.5 * (u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        cents = (a + b + d) / 3.0
        return areas, cents

    def signed_distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance of points to each edge line, positive inside.

        Args:
            xy: (..., 2) points.

        Returns:
            (..., K) signed distances.
        """
        xy = np.asarray(xy, float)
        return np.einsum("...kd,kd->...k", xy[..., None, :] - self.corners_xy_m,
                         self.edge_normals)

    def inside_distance(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) points -> (...,) smallest signed edge distance (negative outside)."""
        return self.signed_distance(xy).min(-1)

    def contains(self, xy: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """(..., 2) points -> (...,) bool: at least ``margin_m`` inside every edge."""
        return self.inside_distance(xy) >= margin_m

    def shrunk(self, margin_m: float) -> Area:
        """The area with every edge moved ``margin_m`` inwards."""
        c, n = self.corners_xy_m, self.edge_normals
        p = c + margin_m * n  # a point on each offset edge line
        d = np.roll(c, -1, axis=0) - c
        # Corner k is the meeting point of offset edges k-1 and k.
        p0, d0 = np.roll(p, 1, axis=0), np.roll(d, 1, axis=0)
        den = d0[:, 0] * d[:, 1] - d0[:, 1] * d[:, 0]
        s = ((p[:, 0] - p0[:, 0]) * d[:, 1] - (p[:, 1] - p0[:, 1]) * d[:, 0]) / den
        return Area(p0 + s[:, None] * d0)

    def _shrunk_cached(self, margin_m: float) -> Area:
        cache = self.__dict__.setdefault("_shrunk", {})
        if margin_m not in cache:
            cache[margin_m] = self.shrunk(margin_m)
        return cache[margin_m]

    def sample(self, rng: np.random.Generator, n: int, margin_m: float = 0.0) -> np.ndarray:
        """Points drawn uniformly inside the area (shrunk by ``margin_m``).

        Always uses exactly 3n uniform draws from ``rng``.

        Returns:
            (n, 2) points.
        """
        area = self._shrunk_cached(float(margin_m)) if margin_m else self
        areas, _ = area._triangles()
        u = rng.random((n, 3))
        cum = np.cumsum(areas) / areas.sum()
        k = np.minimum(np.searchsorted(cum, u[:, 0], side="right"), len(areas) - 1)
        c = area.corners_xy_m
        a, b, d = c[0], c[1 + k], c[2 + k]
        r1, r2 = np.sqrt(u[:, 1]), u[:, 2]
        return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * d

    def project_inside(self, xy: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
        """Move points that are closer than ``margin_m`` to an edge back onto the margin.

        Args:
            xy: (..., 2) points.

        Returns:
            (..., 2) corrected points (exact for violations of one edge, a close
            approximation at corners after the few passes made here).
        """
        out = np.array(xy, float)
        n = self.edge_normals
        for _ in range(3):
            sd = self.signed_distance(out)
            push = np.maximum(margin_m - sd, 0.0)
            if not push.any():
                break
            out = out + push @ n
        return out


@dataclass(frozen=True)
class Layout:
    """Everything about a scene that stays fixed: area, camera, anchor.

    Attributes:
        area: The trapezoidal walking area; corners near-left, near-right, far-right,
            far-left.
        camera: The true camera model.
        anchor: The true anchor pose.
        wall_y_m: y of the back wall of the room (for rendering).
        texture_seed: Seed of the background texture (drawn from the layout's rng).
    """

    area: Area
    camera: CameraModel
    anchor: AnchorPose
    wall_y_m: float
    texture_seed: int

    @property
    def near_y_m(self) -> float:
        """y of the area's near edge."""
        return float(self.area.corners_xy_m[:, 1].min())

    @property
    def far_y_m(self) -> float:
        """y of the area's far edge."""
        return float(self.area.corners_xy_m[:, 1].max())


def look_rotation(forward: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """World-to-camera rotation of an OpenCV camera looking along ``forward``.

    Args:
        forward: (3,) viewing direction in the world (not vertical).
        roll_rad: Rotation about the viewing direction.

    Returns:
        (3, 3) matrix whose rows are the camera's x (right), y (down) and z (forward)
        axes in world coordinates.
    """
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    x, y = c * x + s * y, -s * x + c * y
    return np.stack([x, y, z])


def _heads_margin_px(camera: CameraModel, area: Area) -> float:
    """Smallest distance (pixels) of head points over the area to the image border."""
    c = area.corners_xy_m
    # Edge points of the area, people standing on them, heads of 1.25-1.95 m.
    s = np.linspace(0.0, 1.0, 7)[:, None, None]
    ring = (c[None] * (1 - s) + np.roll(c, -1, axis=0)[None] * s).reshape(-1, 2)
    pts = [np.column_stack([ring, np.full(len(ring), z)]) for z in (1.25, 1.95)]
    uv, depth = camera.project(np.concatenate(pts))
    w, h = camera.image_size
    if not (depth > 0.1).all() or not np.isfinite(uv).all():
        return -np.inf
    return float(np.min([uv[:, 0].min(), w - uv[:, 0].max(), uv[:, 1].min(),
                         h - uv[:, 1].max()]))


def draw_layout(image_size: tuple[int, int] = (960, 540), rng: np.random.Generator | None = None,
                ) -> Layout:
    """Draw a layout modelled on the paper's experiment (Sec. V-B).

    A trapezoidal area (near edge about 2.3-2.7 m wide, 1.8-2.4 m from the camera foot;
    far edge about 5.5-6.5 m wide, 7.5-8.5 m from the camera foot), a webcam at 2.2-2.8 m
    looking down at it (tilt chosen so that heads over the whole area are in view, within
    18-32 degrees), and an anchor 0.3-1.0 m beside the camera at 2.0-2.6 m, aimed at the
    area centre at tag height with a few degrees of random error in yaw, pitch and roll.
    The area is shrunk where needed so every head over it stays in the image.

    Exactly one integer is drawn from ``rng``; everything else comes from a generator
    seeded with it, so the layout of a seed does not depend on later use of ``rng``.

    Args:
        image_size: ``(width, height)`` of the camera.
        rng: Random generator (a fresh default one if None).

    Returns:
        The layout.
    """
    rng = np.random.default_rng() if rng is None else rng
    g = np.random.default_rng(int(rng.integers(0, 2**63 - 1)))
    w, h = (int(v) for v in image_size)

    near_d = g.uniform(1.8, 2.4)
    far_d = g.uniform(7.5, 8.5)
    near_w = g.uniform(2.3, 2.7)
    far_w = g.uniform(5.5, 6.5)
    skew = g.uniform(-0.2, 0.2)  # the far edge slightly off-centre
    cam_h = g.uniform(2.2, 2.8)
    cam_x = g.uniform(-0.3, 0.3)

    y_near = -(far_d - near_d) / 2.0
    y_far = (far_d - near_d) / 2.0
    cam_pos = np.array([cam_x, y_near - near_d, cam_h])

    fx = g.uniform(0.74, 0.82) * w
    fy = fx * (1.0 + g.normal(0.0, 0.002))
    K = np.array([[fx, 0.0, w / 2 + g.normal(0, 4.0)], [0.0, fy, h / 2 + g.normal(0, 4.0)],
                  [0.0, 0.0, 1.0]])
    dist = np.array([g.uniform(-0.07, -0.03), g.uniform(0.0, 0.02), g.normal(0, 5e-4),
                     g.normal(0, 5e-4), 0.0])

    # Tilt: centre the band of head directions (top of the tallest head at the far edge,
    # chin of the shortest at the near edge), then a little random.
    top = math.atan2(cam_h - 1.95, far_d)
    bottom = math.atan2(cam_h - 1.30, near_d)
    tilt = float(np.clip(0.5 * (top + bottom) + math.radians(g.uniform(-1.5, 1.5)),
                         math.radians(18.0), math.radians(32.0)))
    yaw_err = math.radians(g.uniform(-3.0, 3.0))
    roll = math.radians(g.uniform(-1.5, 1.5))
    target_dir = np.array([-cam_x, 0.5 * (near_d + far_d), 0.0])
    yaw = math.atan2(target_dir[0], target_dir[1]) + yaw_err
    forward = np.array([math.sin(yaw) * math.cos(tilt), math.cos(yaw) * math.cos(tilt),
                        -math.sin(tilt)])
    R = look_rotation(forward, roll)
    camera = CameraModel(K=K, dist=dist, R=R, t=-R @ cam_pos, image_size=(w, h))

    # Shrink the area's widths until every head over it is at least 12 px inside.
    for _ in range(30):
        area = Area(np.array([[-near_w / 2, y_near], [near_w / 2, y_near],
                              [far_w / 2 + skew, y_far], [-far_w / 2 + skew, y_far]]))
        if _heads_margin_px(camera, area) >= 12.0:
            break
        near_w *= 0.96
        far_w *= 0.97

    side = 1.0 if g.random() < 0.5 else -1.0
    anchor_pos = cam_pos + np.array([side * g.uniform(0.3, 1.0), g.uniform(-0.15, 0.15), 0.0])
    anchor_pos[2] = g.uniform(2.0, 2.6)
    aim = np.array([area.centre_xy_m[0], area.centre_xy_m[1], 1.0]) - anchor_pos
    a_yaw = math.atan2(aim[1], aim[0]) + math.radians(g.uniform(-5.0, 5.0))
    a_pitch = math.atan2(-aim[2], math.hypot(aim[0], aim[1])) + math.radians(g.uniform(-3, 3))
    a_roll = math.radians(g.uniform(-4.0, 4.0))
    anchor = AnchorPose.from_yaw_pitch_roll(anchor_pos, a_yaw, a_pitch, a_roll)

    return Layout(area=area, camera=camera, anchor=anchor, wall_y_m=y_far + g.uniform(2.0, 3.5),
                  texture_seed=int(g.integers(0, 2**31 - 1)))
