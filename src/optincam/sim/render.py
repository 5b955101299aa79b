"""Video of a simulated scene: a textured room seen by the true camera, people as simple
figures drawn far to near with OpenCV primitives.

The background (tiled floor with the taped outline of the walking area, a back wall with
a few posters and a door) is ray-cast once per layout through the true camera, distortion
included, and reused for every frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from optincam.sim.layout import Layout

if TYPE_CHECKING:
    from optincam.sim.scene import Scene

__all__ = ["person_colours", "render_background", "render_frame", "render_video"]


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """(H, W) smooth noise in [-1, 1] from a coarse random grid, bicubically upsampled."""
    h, w = shape
    coarse = rng.uniform(-1.0, 1.0, (cells, max(2, int(cells * w / h)))).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)


def render_background(layout: Layout) -> np.ndarray:
    """The empty room as the camera sees it.

    Args:
        layout: The layout (camera, area, wall, texture seed).

    Returns:
        (H, W, 3) uint8 BGR image.
    """
    cam = layout.camera
    w, h = cam.image_size
    g = np.random.default_rng(layout.texture_seed)
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    uv = np.stack([u.ravel(), v.ravel()], -1).astype(np.float64)
    # OpenCV's undistortion is the same fixed-point iteration as CameraModel's, in C++.
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist,
                             criteria=(cv2.TERM_CRITERIA_COUNT, 20, 0.0)).reshape(-1, 2)
    d = np.column_stack([xy, np.ones(len(xy))]) @ cam.R  # camera -> world directions
    c = cam.centre_world_m
    with np.errstate(divide="ignore", invalid="ignore"):
        s_floor = np.where(d[:, 2] < -1e-6, -c[2] / d[:, 2], np.inf)
        s_wall = np.where(d[:, 1] > 1e-6, (layout.wall_y_m - c[1]) / d[:, 1], np.inf)
    floor = s_floor < s_wall
    s = np.where(floor, s_floor, s_wall)
    s = np.where(np.isfinite(s), s, 50.0)
    p = c + s[:, None] * d  # (HW, 3)

    img = np.zeros((h * w, 3), np.float32)
    # Floor: 0.6 m tiles with grout lines, a slow stain texture and fine grain.
    tx, ty = p[:, 0] / 0.6, p[:, 1] / 0.6
    checker = ((np.floor(tx) + np.floor(ty)) % 2) * 2 - 1
    grout = (np.minimum(tx % 1, 1 - tx % 1) < 0.02) | (np.minimum(ty % 1, 1 - ty % 1) < 0.02)
    base_floor = np.array([150, 160, 168], np.float32) + g.uniform(-15, 15, 3).astype(np.float32)
    stain = _value_noise(g, (h, w), 6).ravel()
    grain = g.normal(0.0, 4.0, h * w).astype(np.float32)
    shade = 8 * checker + 14 * stain + grain - 40 * grout
    # Darker with distance (lighting falls off towards the back).
    shade -= 2.0 * np.clip(s - 3.0, 0.0, 10.0)
    img[floor] = base_floor + shade[floor, None]
    # Wall: plain paint, a skirting board, posters and a door.
    wall = ~floor
    base_wall = np.array([200, 205, 210], np.float32) + g.uniform(-20, 10, 3).astype(np.float32)
    img[wall] = base_wall + (6 * stain + 0.5 * grain)[wall, None]
    wx, wz = p[:, 0], p[:, 2]
    img[wall & (wz < 0.1)] = (70, 75, 80)
    n_posters = 4
    for k in range(n_posters):
        cx = g.uniform(-4.0, 4.0)
        cz = g.uniform(1.3, 2.0)
        pw, ph = g.uniform(0.4, 1.0), g.uniform(0.4, 0.9)
        col = g.uniform(40, 230, 3).astype(np.float32)
        m = wall & (np.abs(wx - cx) < pw / 2) & (np.abs(wz - cz) < ph / 2)
        img[m] = col + 20 * stain[m, None]
        if k == 0:
            # The door.
            dx = g.uniform(-4.0, 4.0)
            m = wall & (np.abs(wx - dx) < 0.45) & (wz < 2.05)
            img[m] = (60, 90, 120)
    # Ceiling.
    img[wall & (wz > 3.0)] = (225, 225, 225)
    # Tape on the floor along the area's edges.
    sd = layout.area.signed_distance(p[:, :2])
    on_edge = (np.abs(sd) < 0.025) & (sd > -0.025).all(-1)[:, None]
    tape = floor & on_edge.any(-1)
    img[tape] = (40, 200, 230)
    return np.clip(img, 0, 255).astype(np.uint8).reshape(h, w, 3)


def person_colours(seed: int, n: int) -> dict[str, np.ndarray]:
    """Per-person BGR colours: ``shirt``, ``trousers``, ``skin``, ``hair``, each (n, 3)."""
    g = np.random.default_rng(seed + 1)
    hsv = np.stack([g.uniform(0, 180, n), g.uniform(90, 230, n), g.uniform(90, 240, n)], -1)
    shirt = cv2.cvtColor(hsv.astype(np.uint8)[None], cv2.COLOR_HSV2BGR)[0]
    trousers = np.stack([g.uniform(40, 110, n), g.uniform(30, 80, n), g.uniform(20, 70, n)], -1)
    tone = g.uniform(0.0, 1.0, n)[:, None]
    skin = (1 - tone) * np.array([150, 180, 225]) + tone * np.array([60, 90, 140])
    hair = g.uniform(10, 70, (n, 1)) * np.array([1.0, 1.1, 1.3])
    return {"shirt": shirt.astype(int), "trousers": trousers.astype(int),
            "skin": skin.astype(int), "hair": hair.astype(int)}


def _col(c: np.ndarray) -> tuple[int, int, int]:
    return int(c[0]), int(c[1]), int(c[2])


def render_frame(background: np.ndarray, body_xyxy: np.ndarray, head_xyxy: np.ndarray,
                 depth_m: np.ndarray, show: np.ndarray, colours: dict[str, np.ndarray],
                 ) -> np.ndarray:
    """One frame: the people in ``show`` drawn over a copy of the background, far to near.

    Args:
        background: (H, W, 3) uint8.
        body_xyxy: (P, 4) body boxes.
        head_xyxy: (P, 4) head boxes.
        depth_m: (P,) depth for the drawing order.
        show: (P,) bool: who to draw.
        colours: From :func:`person_colours`.

    Returns:
        (H, W, 3) uint8 BGR frame.
    """
    img = background.copy()
    idx = np.flatnonzero(show & np.isfinite(body_xyxy).all(1) & np.isfinite(head_xyxy).all(1))
    lim = 10_000
    for i in idx[np.argsort(-depth_m[idx], kind="stable")]:
        x1, y1, x2, y2 = np.clip(body_xyxy[i], -lim, lim)
        bw, bh = x2 - x1, y2 - y1
        shirt, trousers = _col(colours["shirt"][i]), _col(colours["trousers"][i])
        outline = tuple(int(v * 0.5) for v in shirt)
        hip = y1 + 0.48 * bh
        # Legs: two columns with a gap, feet at the bottom.
        lw = 0.36 * bw
        cx = 0.5 * (x1 + x2)
        for lx in (cx - 0.04 * bw - lw, cx + 0.04 * bw):
            cv2.rectangle(img, (int(lx), int(hip)), (int(lx + lw), int(y2)), trousers, -1)
        # Torso with rounded shoulders and arms.
        cv2.rectangle(img, (int(x1 + 0.1 * bw), int(y1 + 0.08 * bh)),
                      (int(x2 - 0.1 * bw), int(hip + 0.04 * bh)), shirt, -1)
        cv2.ellipse(img, (int(cx), int(y1 + 0.09 * bh)), (max(1, int(0.5 * bw)),
                    max(1, int(0.09 * bh))), 0, 180, 360, shirt, -1)
        for ax in (x1, x2 - 0.1 * bw):
            cv2.rectangle(img, (int(ax), int(y1 + 0.08 * bh)),
                          (int(ax + 0.1 * bw), int(y1 + 0.45 * bh)), outline, -1)
        # Head: skin ellipse, hair on top.
        hx1, hy1, hx2, hy2 = np.clip(head_xyxy[i], -lim, lim)
        hc = (int(0.5 * (hx1 + hx2)), int(0.5 * (hy1 + hy2)))
        axes = (max(1, int(0.5 * (hx2 - hx1))), max(1, int(0.5 * (hy2 - hy1))))
        cv2.ellipse(img, hc, axes, 0, 0, 360, _col(colours["skin"][i]), -1)
        cv2.ellipse(img, hc, axes, 0, 180, 360, _col(colours["hair"][i]), -1)
    return img


def render_video(scene: Scene, path: str | Path, fps: float | None = None,
                 fourcc: str = "mp4v") -> Path:
    """Write the scene's video (frame i = row i of ``frames.csv``).

    Args:
        scene: The scene.
        path: Output file (``.mp4`` for the default codec).
        fps: Frame rate written into the container (default: the scene's).
        fourcc: OpenCV codec code.

    Returns:
        The path written.

    Raises:
        RuntimeError: OpenCV cannot open a writer for ``path``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    view = scene.view
    cam = scene.camera
    w, h = cam.image_size
    fps = scene.frames.fps if fps is None else fps
    bg = render_background(scene.layout)
    colours = person_colours(scene.layout.texture_seed, len(scene.people.person_id))
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps), (w, h))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write video with codec {fourcc!r}")
    try:
        for t in range(len(scene.frames)):
            show = view.present[t] & (view.in_image[t] > 0)
            writer.write(render_frame(bg, view.body_xyxy[t], view.head_xyxy[t],
                                      view.depth_m[t], show, colours))
    finally:
        writer.release()
    tmp.replace(path)
    return path
