"""Video of a simulated scene: a textured room seen by the true camera, people as simple
figures drawn far to near with OpenCV primitives; beside it, per frame, which person each
pixel shows (:func:`render_person_ids`, the ``person_ids/`` folder), drawn by the same
routine (:func:`draw_people`) so that both have the same pixels and occlusions.

The background (tiled floor with the taped outline of the walking area, a back wall with
a few posters and a door) is ray-cast once per layout through the true camera, distortion
included, and reused for every frame.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from optincam.io.csvio import write_csv_columns
from optincam.sim.layout import Layout

if TYPE_CHECKING:
    from optincam.sim.scene import Scene

__all__ = ["PARTS", "Paint", "colour_paint", "draw_people", "gait_phase", "id_paint",
           "person_colours",
           "render_background", "render_frame", "render_person_ids", "render_video"]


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


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


_UMASK = _current_umask()

#: A person's drawn parts: legs, shoes, torso (with shoulders), arms, skin (neck, hands,
#: face), hair.
PARTS = ("trousers", "shoes", "shirt", "arms", "skin", "hair")

#: ``paint(person, part) -> colour``: the colour (a tuple with one value per channel of
#: the canvas) of part ``part`` (one of :data:`PARTS`) of person ``person`` (a row index).
Paint = Callable[[int, str], tuple[int, ...]]

#: The largest person value an id image holds (16-bit PNG).
MAX_PERSON_VALUE = 65535


def colour_paint(colours: dict[str, np.ndarray]) -> Paint:
    """The video's colours: shirt, trousers, skin and hair from ``colours``, the arms in
    shirt in shade, the shoes in dark trousers.

    Args:
        colours: From :func:`person_colours`.
    """
    def paint(i: int, part: str) -> tuple[int, ...]:
        if part == "arms":  # sleeves: the shirt in shade
            return tuple(int(v * 0.75) for v in _col(colours["shirt"][i]))
        if part == "shoes":
            return tuple(int(v * 0.4) for v in _col(colours["trousers"][i]))
        return _col(colours[part][i])

    return paint


def id_paint(i: int, part: str) -> tuple[int, ...]:
    """Person-id images: every part of person row ``i`` holds ``i + 1`` (0: nobody)."""
    return (i + 1,)


def _poly(layers: Sequence[tuple[np.ndarray, Paint]], i: int, part: str,
          pts: np.ndarray) -> None:
    q = np.round(pts).astype(np.int32).reshape(-1, 1, 2)
    for img, paint in layers:
        cv2.fillPoly(img, [q], paint(i, part), lineType=cv2.LINE_8)


def _ellipse(layers: Sequence[tuple[np.ndarray, Paint]], i: int, part: str,
             centre: tuple[int, int], axes: tuple[int, int], a0: float, a1: float) -> None:
    for img, paint in layers:
        cv2.ellipse(img, centre, axes, 0, a0, a1, paint(i, part), -1)


def _limb(top: tuple[float, float], bottom: tuple[float, float], w_top: float,
          w_bottom: float) -> np.ndarray:
    """(4, 2) a tapered limb: a quadrilateral from ``top`` to ``bottom`` (pixel centres
    of its ends) with the given widths across its axis."""
    t, b = np.asarray(top, float), np.asarray(bottom, float)
    d = b - t
    n = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
    return np.array([t + n * w_top / 2, b + n * w_bottom / 2, b - n * w_bottom / 2,
                     t - n * w_top / 2])


#: Body proportions as fractions of the box height from its top (a standing adult is
#: about 7.5 heads tall: wrists and hips at 3.75 heads, knees at 5.6, soles at 7.5;
#: artists' canon, e.g. Loomis, "Figure Drawing for All It's Worth", 1943). The shoulders
#: are a short neck (:data:`NECK_V`) below the bottom of the person's head box.
WRIST_V, HIP_V, CROTCH_V, KNEE_V, ANKLE_V = 0.50, 0.50, 0.56, 0.74, 0.96

#: Neck length as a fraction of the box height (a third of a head of 7.5).
NECK_V = 0.04

#: Ground distance of one gait cycle (two steps) of the drawn figures: a step of about
#: 0.7 m, a walking speed of 1.3 m/s over a step frequency of 1.9 Hz (Ji & Pachi,
#: "Frequency and velocity of people walking", The Structural Engineer 83(3), 2005). The
#: gait phase advances with the distance walked, so a person standing still stands still.
STRIDE_M = 1.4


def gait_phase(xy_world_m: np.ndarray) -> np.ndarray:
    """(T, P) gait phase in radians from (T, P, 2) ground positions: ``2 pi`` per
    :data:`STRIDE_M` walked, each person starting at a different phase (the golden
    angle times their index)."""
    xy = np.asarray(xy_world_m, float)
    step = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    dist = np.vstack([np.zeros((1, xy.shape[1])),
                      np.cumsum(np.nan_to_num(step, nan=0.0), axis=0)])
    return 2 * np.pi * dist / STRIDE_M + 2.39996 * np.arange(xy.shape[1])[None, :]


def draw_people(layers: Sequence[tuple[np.ndarray, Paint]], body_xyxy: np.ndarray,
                head_xyxy: np.ndarray, depth_m: np.ndarray, show: np.ndarray,
                phase: np.ndarray | None = None) -> None:
    """Draw the people in ``show`` far to near onto every canvas of ``layers``, in place.

    The one drawing routine of the simulator's video: each primitive is drawn on every
    canvas in turn with that canvas's paint, so a colour frame and a person-id image
    drawn together (or apart, with the same arguments) have the same pixels, occlusions
    included. A person is a jointed figure inside their body box (proportions
    :data:`HIP_V` ...): tapered legs apart below the crotch with shoes, a torso
    narrowing from the shoulders to the hips, a neck, arms hanging beside the torso with
    hands, and the head in its head box; legs and arms swing with ``phase`` (a person seen
    as a silhouette model expects one, not a column of rectangles).

    Args:
        layers: ``(canvas, paint)`` pairs: an (H, W, C) or (H, W) image of any depth
            OpenCV draws on, and its :data:`Paint`.
        body_xyxy: (P, 4) body boxes.
        head_xyxy: (P, 4) head boxes.
        depth_m: (P,) depth for the drawing order (largest first).
        show: (P,) bool: who to draw (rows with a NaN box are skipped).
        phase: (P,) gait phase in radians (None: all 0, legs together).
    """
    idx = np.flatnonzero(show & np.isfinite(body_xyxy).all(1) & np.isfinite(head_xyxy).all(1))
    ph = np.zeros(len(body_xyxy)) if phase is None else np.asarray(phase, float)
    lim = 10_000
    for i in idx[np.argsort(-depth_m[idx], kind="stable")].tolist():
        x1, y1, x2, y2 = np.clip(body_xyxy[i], -lim, lim)
        hx1, hy1, hx2, hy2 = np.clip(head_xyxy[i], -lim, lim)
        bw, bh = x2 - x1, y2 - y1
        cx = 0.5 * (x1 + x2)
        sw = np.sin(ph[i])
        shoulder_v = float(np.clip((hy2 - y1) / max(bh, 1e-9) + NECK_V, 0.08, 0.3))

        def at(u: float, v: float) -> tuple[float, float]:
            return x1 + u * bw, y1 + v * bh  # noqa: B023 (used within this iteration)

        # Legs, from the hips to the ankles, feet swinging forward and back in turn.
        for side, swing in ((-1, sw), (1, -sw)):
            hip = (cx + side * 0.12 * bw, y1 + HIP_V * bh)
            knee = (cx + side * (0.14 + 0.03 * swing) * bw, y1 + KNEE_V * bh)
            ankle = (cx + side * (0.15 + 0.08 * swing) * bw, y1 + ANKLE_V * bh)
            _poly(layers, i, "trousers", _limb(hip, knee, 0.30 * bw, 0.20 * bw))
            _poly(layers, i, "trousers", _limb(knee, ankle, 0.20 * bw, 0.15 * bw))
            _ellipse(layers, i, "shoes", (int(ankle[0] + side * 0.04 * bw),
                                          int(y1 + 0.975 * bh)),
                     (max(1, int(0.11 * bw)), max(1, int(0.025 * bh))), 0, 360)
        # Hips joining the legs, then the torso narrowing from the shoulders.
        _poly(layers, i, "trousers", np.array([at(0.24, HIP_V - 0.02), at(0.76, HIP_V - 0.02),
                                               at(0.70, CROTCH_V), at(0.30, CROTCH_V)]))
        _poly(layers, i, "shirt", np.array([at(0.20, shoulder_v), at(0.80, shoulder_v),
                                            at(0.74, HIP_V), at(0.26, HIP_V)]))
        _ellipse(layers, i, "shirt", (int(cx), int(y1 + (shoulder_v + 0.01) * bh)),
                 (max(1, int(0.30 * bw)), max(1, int(0.035 * bh))), 180, 360)
        # Arms beside the torso, swinging against the legs, with hands.
        for side, swing in ((-1, -sw), (1, sw)):
            shoulder = (cx + side * 0.34 * bw, y1 + (shoulder_v + 0.02) * bh)
            elbow = (cx + side * (0.40 + 0.02 * swing) * bw, y1 + 0.34 * bh)
            wrist = (cx + side * (0.40 + 0.06 * swing) * bw, y1 + WRIST_V * bh)
            _poly(layers, i, "arms", _limb(shoulder, elbow, 0.17 * bw, 0.13 * bw))
            _poly(layers, i, "arms", _limb(elbow, wrist, 0.13 * bw, 0.10 * bw))
            _ellipse(layers, i, "skin", (int(wrist[0]), int(wrist[1] + 0.015 * bh)),
                     (max(1, int(0.06 * bw)), max(1, int(0.025 * bh))), 0, 360)
        # Neck, then the head: skin ellipse, hair on top.
        hc = (int(0.5 * (hx1 + hx2)), int(0.5 * (hy1 + hy2)))
        axes = (max(1, int(0.5 * (hx2 - hx1))), max(1, int(0.5 * (hy2 - hy1))))
        _poly(layers, i, "skin", np.array([(hc[0] - 0.3 * axes[0], hc[1]),
                                           (hc[0] + 0.3 * axes[0], hc[1]),
                                           (hc[0] + 0.35 * axes[0], y1 + shoulder_v * bh + 2),
                                           (hc[0] - 0.35 * axes[0], y1 + shoulder_v * bh + 2)]))
        _ellipse(layers, i, "skin", hc, axes, 0, 360)
        _ellipse(layers, i, "hair", hc, axes, 180, 360)


def render_frame(background: np.ndarray, body_xyxy: np.ndarray, head_xyxy: np.ndarray,
                 depth_m: np.ndarray, show: np.ndarray, colours: dict[str, np.ndarray],
                 phase: np.ndarray | None = None) -> np.ndarray:
    """One frame: the people in ``show`` drawn over a copy of the background, far to near.

    Args:
        background: (H, W, 3) uint8.
        body_xyxy: (P, 4) body boxes.
        head_xyxy: (P, 4) head boxes.
        depth_m: (P,) depth for the drawing order.
        show: (P,) bool: who to draw.
        colours: From :func:`person_colours`.
        phase: (P,) gait phase (:func:`gait_phase`; None: legs together).

    Returns:
        (H, W, 3) uint8 BGR frame.
    """
    img = background.copy()
    draw_people([(img, colour_paint(colours))], body_xyxy, head_xyxy, depth_m, show, phase)
    return img


def render_person_ids(image_size: tuple[int, int], body_xyxy: np.ndarray,
                      head_xyxy: np.ndarray, depth_m: np.ndarray, show: np.ndarray,
                      phase: np.ndarray | None = None) -> np.ndarray:
    """Which person each pixel of :func:`render_frame`'s frame shows (same arguments).

    Args:
        image_size: ``(width, height)``.
        body_xyxy: (P, 4) body boxes.
        head_xyxy: (P, 4) head boxes.
        depth_m: (P,) depth for the drawing order.
        show: (P,) bool: who to draw.
        phase: (P,) gait phase, as for :func:`render_frame`.

    Returns:
        (H, W) uint16: ``i + 1`` where person row ``i`` is drawn (the nearest one where
        several are), 0 where nobody is.

    Raises:
        ValueError: More than :data:`MAX_PERSON_VALUE` people.
    """
    if len(body_xyxy) > MAX_PERSON_VALUE:
        raise ValueError(f"{len(body_xyxy)} people do not fit a 16-bit id image")
    w, h = image_size
    ids = np.zeros((h, w), np.uint16)
    draw_people([(ids, id_paint)], body_xyxy, head_xyxy, depth_m, show, phase)
    return ids


def render_video(scene: Scene, path: str | Path, fps: float | None = None,
                 fourcc: str = "mp4v", person_ids: str | Path | None = None) -> Path:
    """Write the scene's video (frame i = row i of ``frames.csv``).

    Args:
        scene: The scene.
        path: Output file (``.mp4`` for the default codec).
        fps: Frame rate written into the container (default: the scene's).
        fourcc: OpenCV codec code.
        person_ids: Also write the person-id images into this folder, drawn in the same
            pass (:func:`draw_people`): one 16-bit PNG per frame and ``index.csv``
            (format: :mod:`optincam.evaluation.pixels`). A folder already there is
            removed first; the new one is written under a temporary name and renamed
            into place after the video, so an interrupted write leaves none.

    Returns:
        The path written.

    Raises:
        RuntimeError: OpenCV cannot open a writer for ``path``.
        OSError: A person-id image cannot be written.
    """
    from optincam.evaluation.pixels import PERSON_IDS_INDEX, person_ids_png

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    view = scene.view
    cam = scene.camera
    w, h = cam.image_size
    fps = scene.frames.fps if fps is None else fps
    bg = render_background(scene.layout)
    n_people = len(scene.people.person_id)
    if person_ids is not None and n_people > MAX_PERSON_VALUE:
        raise ValueError(f"{n_people} people do not fit a 16-bit id image")
    colours = person_colours(scene.layout.texture_seed, n_people)
    paint = colour_paint(colours)
    phase = gait_phase(scene.people.xy_world_m)
    ids_dir = None if person_ids is None else Path(person_ids)
    ids_tmp = None
    if ids_dir is not None:
        if ids_dir.exists():
            shutil.rmtree(ids_dir)  # never leave old ids beside a new video
        ids_dir.parent.mkdir(parents=True, exist_ok=True)
        ids_tmp = Path(tempfile.mkdtemp(dir=ids_dir.parent, prefix=f".{ids_dir.name}.",
                                        suffix=".tmp"))
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*fourcc), float(fps),
                                 (w, h))
        if not writer.isOpened():
            raise RuntimeError(f"{path}: OpenCV cannot write video with codec {fourcc!r}")
        try:
            for t in range(len(scene.frames)):
                show = view.present[t] & (view.in_image[t] > 0)
                img = bg.copy()
                layers: list[tuple[np.ndarray, Paint]] = [(img, paint)]
                if ids_tmp is not None:
                    ids = np.zeros((h, w), np.uint16)
                    layers.append((ids, id_paint))
                draw_people(layers, view.body_xyxy[t], view.head_xyxy[t], view.depth_m[t],
                            show, phase[t])
                writer.write(img)
                if ids_tmp is not None:
                    png = ids_tmp / person_ids_png(t)
                    if not cv2.imwrite(str(png), ids):
                        raise OSError(f"{png}: cannot write the person-id image")
        finally:
            writer.release()
        if ids_tmp is not None:
            write_csv_columns(ids_tmp / PERSON_IDS_INDEX, {
                "value": np.arange(1, n_people + 1),
                "person_id": np.asarray(scene.people.person_id, dtype=object)})
        tmp.replace(path)
        if ids_tmp is not None:
            os.chmod(ids_tmp, 0o777 & ~_UMASK)  # mkdtemp's 0o700 -> a plain folder's
            ids_tmp.rename(ids_dir)  # type: ignore[arg-type]
    except BaseException:
        if ids_tmp is not None and ids_tmp.exists():
            shutil.rmtree(ids_tmp, ignore_errors=True)
        if tmp.exists():
            tmp.unlink()
        raise
    return path
