"""The camera's view of the people: true boxes, occlusion, ground truth and a simulated
person/head detector.

Each person is a vertical elliptic cylinder (shoulder width by chest depth, from the
ground to the shoulders) with an ellipsoidal head on top (width = head width, height
1.24 head widths, top at the person's height). Surface points are projected through the
true camera (with distortion): the body box is the box of the cylinder's points, the head
box that of the head's, the person box their union. A person's visible fraction is the
share of their silhouette (body box and head box) inside the image and not covered by
nearer people's body or head boxes. The detector misses people more often as their
visibility drops, jitters boxes in proportion to their size, has temporally correlated
good and bad spells, and adds low-score false positives.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from optincam.geometry.camera import CameraModel
from optincam.io.tables import Detections, GroundTruth
from optincam.sim.crowd import HEAD_HEIGHT_FACTOR, Bodies

__all__ = ["DetectionSimParams", "PeopleView", "ground_truth",
           "project_people", "simulate_detections"]


@dataclass(frozen=True)
class DetectionSimParams:
    """Parameters of the simulated detector.

    Attributes:
        person_vis50: Visibility at which a person is detected about half the time.
        person_vis_scale: Width of the person detection ramp (in visibility).
        head_vis50: Head visibility at which a head is detected about half the time.
        head_vis_scale: Width of the head detection ramp.
        max_recall: Detection probability of a fully visible person or head.
        spell_strength: Weight of the temporally correlated good/bad spells (logit units).
        spell_corr: Frame-to-frame correlation of the spells.
        person_box_noise: ``(px, fraction of size)``: std of each person-box edge.
        head_box_noise: ``(px, fraction of size)``: std of each head-box edge.
        fp_person_per_frame: Mean number of random false-positive person boxes per frame.
        fp_head_per_frame: Mean number of random false-positive head boxes per frame.
        static_fp_prob: Per-frame probability of a false positive at one fixed place (a
            coat on the wall, say) that a tracker will follow.
        min_box_px: Boxes narrower or lower than this after clipping are dropped.
    """

    person_vis50: float = 0.38
    person_vis_scale: float = 0.07
    head_vis50: float = 0.6
    head_vis_scale: float = 0.08
    max_recall: float = 0.98
    spell_strength: float = 0.7
    spell_corr: float = 0.9
    person_box_noise: tuple[float, float] = (1.0, 0.025)
    head_box_noise: tuple[float, float] = (0.4, 0.04)
    fp_person_per_frame: float = 0.08
    fp_head_per_frame: float = 0.08
    static_fp_prob: float = 0.1
    min_box_px: float = 3.0


@dataclass(frozen=True)
class PeopleView:
    """The people as the camera sees them, per frame.

    Attributes:
        body_xyxy: (T, P, 4) body box (unclipped), NaN when behind the camera.
        head_xyxy: (T, P, 4) head box (unclipped).
        person_xyxy: (T, P, 4) union of the two (unclipped).
        depth_m: (T, P) camera-frame depth of the body axis at half height.
        head_depth_m: (T, P) camera-frame depth of the head centre.
        foot_uv: (T, P, 2) pixel of the body centre on the ground.
        visible: (T, P) visible fraction of the silhouette (0 when absent).
        in_image: (T, P) fraction of the silhouette inside the image.
        head_visible: (T, P) visible fraction of the head box.
        head_in_image: (T, P) fraction of the head box inside the image.
        present: (T, P) bool.
    """

    body_xyxy: np.ndarray
    head_xyxy: np.ndarray
    person_xyxy: np.ndarray
    depth_m: np.ndarray
    head_depth_m: np.ndarray
    foot_uv: np.ndarray
    visible: np.ndarray
    in_image: np.ndarray
    head_visible: np.ndarray
    head_in_image: np.ndarray
    present: np.ndarray


def _box_of(uv: np.ndarray) -> np.ndarray:
    """(..., K, 2) pixels -> (..., 4) bounding boxes (NaN if any point is NaN)."""
    return np.concatenate([uv.min(-2), uv.max(-2)], -1)


def _grid(box: np.ndarray, nx: int, ny: int) -> np.ndarray:
    """(..., 4) boxes -> (..., nx * ny, 2) cell centres of an nx-by-ny grid."""
    fx = (np.arange(nx) + 0.5) / nx
    fy = (np.arange(ny) + 0.5) / ny
    gx, gy = np.meshgrid(fx, fy, indexing="xy")
    gx, gy = gx.ravel(), gy.ravel()
    x = box[..., 0:1] + gx * (box[..., 2:3] - box[..., 0:1])
    y = box[..., 1:2] + gy * (box[..., 3:4] - box[..., 1:2])
    return np.stack([x, y], -1)


def _inside(pts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """pts (..., G, 2), boxes (..., Q, 4) -> (..., G, Q) bool: point in box."""
    x, y = pts[..., :, None, 0], pts[..., :, None, 1]
    b = boxes[..., None, :, :]
    return (x >= b[..., 0]) & (x <= b[..., 2]) & (y >= b[..., 1]) & (y <= b[..., 3])


def project_people(camera: CameraModel, xy_m: np.ndarray, heading_rad: np.ndarray,
                   present: np.ndarray, bodies: Bodies, chunk: int = 64) -> PeopleView:
    """Project the people into every frame and work out who hides whom.

    Args:
        camera: The true camera.
        xy_m: (T, P, 2) body centres at the frame times.
        heading_rad: (T, P) headings.
        present: (T, P) bool.
        bodies: The people.
        chunk: Frames per batch in the occlusion test.

    Returns:
        The view.
    """
    T, P = present.shape
    w_img, h_img = camera.image_size
    a = bodies.body_width_m / 2
    b = bodies.body_depth_m / 2
    hw = bodies.head_width_m
    head_r_v = 0.5 * HEAD_HEIGHT_FACTOR * hw
    head_z = bodies.height_m - head_r_v
    shoulder_z = bodies.shoulder_height_m

    # Body: 12 points around the ellipse at the feet and at the shoulders.
    th = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    c, s = np.cos(heading_rad)[..., None], np.sin(heading_rad)[..., None]
    ex = a[:, None] * np.cos(th)  # across (to the right)
    ey = b[:, None] * np.sin(th)  # along the heading
    bx = xy_m[..., 0:1] + ex * s + ey * c
    by = xy_m[..., 1:2] - ex * c + ey * s
    body = np.concatenate([
        np.stack([bx, by, np.zeros_like(bx)], -1),
        np.stack([bx, by, np.broadcast_to(shoulder_z[:, None], bx.shape)], -1)], -2)
    # Head: an ellipsoid, 6 latitudes x 8 longitudes.
    lat = np.linspace(-np.pi / 2, np.pi / 2, 6)
    lon = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    la, lo = la.ravel(), lo.ravel()
    hx = xy_m[..., 0:1] + (hw[:, None] / 2) * np.cos(la) * np.cos(lo)
    hy = xy_m[..., 1:2] + (hw[:, None] / 2) * np.cos(la) * np.sin(lo)
    hz = np.broadcast_to(head_z[:, None] + head_r_v[:, None] * np.sin(la), hx.shape)
    head = np.stack([hx, hy, hz], -1)

    kb = body.shape[-2]
    pts = np.concatenate([body, head], -2)
    uv, _ = camera.project(pts.reshape(-1, 3))
    uv = uv.reshape(T, P, -1, 2)
    body_box = _box_of(uv[..., :kb, :])
    head_box = _box_of(uv[..., kb:, :])
    person_box = np.concatenate([np.minimum(body_box[..., :2], head_box[..., :2]),
                                 np.maximum(body_box[..., 2:], head_box[..., 2:])], -1)
    mid = np.concatenate([xy_m, (bodies.height_m / 2)[None, :, None] * np.ones((T, P, 1))], -1)
    depth = camera.world_to_camera(mid)[..., 2]
    head_c = np.concatenate([xy_m, np.broadcast_to(head_z[None, :, None], (T, P, 1))], -1)
    head_depth = camera.world_to_camera(head_c)[..., 2]
    foot_uv, _ = camera.project(np.concatenate([xy_m, np.zeros((T, P, 1))], -1).reshape(-1, 3))
    foot_uv = foot_uv.reshape(T, P, 2)

    valid = present & np.isfinite(person_box).all(-1) & (depth > 0.2)
    clip_lim = np.array([0, 0, w_img, h_img], float)
    body_c = np.clip(body_box, 0, clip_lim[[2, 3, 2, 3]])
    head_c_box = np.clip(head_box, 0, clip_lim[[2, 3, 2, 3]])
    # Occluders: nearer people's clipped body and head boxes; far-away/absent: none.
    occ = np.concatenate([body_c, head_c_box], 1)  # (T, 2P, 4)
    occ = np.where(np.concatenate([valid, valid], 1)[..., None], occ, np.nan)

    visible = np.zeros((T, P))
    in_image = np.zeros((T, P))
    head_visible = np.zeros((T, P))
    head_in_image = np.zeros((T, P))
    nb, nh = 6 * 12, 4 * 4
    for t0 in range(0, T, chunk):
        sl = slice(t0, min(T, t0 + chunk))
        bb, hb = body_box[sl], head_box[sl]
        g_body = _grid(bb, 6, 12)  # (t, P, 72, 2)
        g_head = _grid(hb, 4, 4)  # (t, P, 16, 2)
        area_b = (bb[..., 2] - bb[..., 0]) * (bb[..., 3] - bb[..., 1])
        area_h = (hb[..., 2] - hb[..., 0]) * (hb[..., 3] - hb[..., 1])
        # Head cells overlapping the body box are counted once (in the body).
        head_only = ~_inside(g_head, bb[..., None, :])[..., 0]
        g = np.concatenate([g_body, g_head], -2)
        wgt = np.concatenate([np.broadcast_to((area_b / nb)[..., None], g_body.shape[:-1]),
                              (area_h / nh)[..., None] * head_only], -1)
        wgt = np.nan_to_num(wgt)
        inimg = (g[..., 0] >= 0) & (g[..., 0] <= w_img) & (g[..., 1] >= 0) & \
            (g[..., 1] <= h_img)
        d = depth[sl]
        nearer = (d[:, None, :] < d[:, :, None]) & valid[sl][:, None, :]  # (t, P_i, P_j)
        nearer2 = np.concatenate([nearer, nearer], -1)  # (t, P_i, 2P_j)
        o = occ[sl]  # (t, 2P, 4)
        inside = _inside(g, o[:, None, :, :])  # (t, P_i, G, 2P_j) with NaN boxes False
        covered = (inside & nearer2[:, :, None, :]).any(-1)
        tot = wgt.sum(-1)
        tot_in = (wgt * inimg).sum(-1)
        vis_w = (wgt * inimg * ~covered).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            in_image[sl] = np.where(tot > 0, tot_in / tot, 0.0)
            visible[sl] = np.where(tot_in > 0, vis_w / tot_in, 0.0)
            hin = inimg[..., nb:]
            hcov = covered[..., nb:]
            head_in_image[sl] = hin.mean(-1)
            head_visible[sl] = np.where(hin.any(-1), (hin & ~hcov).sum(-1) /
                                        np.maximum(hin.sum(-1), 1), 0.0)
    for arr in (visible, in_image, head_visible, head_in_image):
        arr[~valid] = 0.0
    return PeopleView(body_xyxy=body_box, head_xyxy=head_box, person_xyxy=person_box,
                      depth_m=depth, head_depth_m=head_depth, foot_uv=foot_uv,
                      visible=visible, in_image=in_image, head_visible=head_visible,
                      head_in_image=head_in_image, present=present)


def _clip_boxes(xyxy: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    w, h = size
    out = np.array(xyxy, float)
    out[..., [0, 2]] = np.clip(out[..., [0, 2]], 0, w)
    out[..., [1, 3]] = np.clip(out[..., [1, 3]], 0, h)
    return out


def gt_mask(view: PeopleView, size: tuple[int, int], min_px: float = 3.0) -> np.ndarray:
    """(T, P) bool: a person counts as visible in a frame (one ``gt.csv`` row).

    Visible means present, some of the silhouette visible and in the image, and a clipped
    box of at least ``min_px`` in both directions.
    """
    box = _clip_boxes(view.person_xyxy, size)
    big = ((box[..., 2] - box[..., 0]) >= min_px) & ((box[..., 3] - box[..., 1]) >= 2 * min_px)
    return view.present & (view.visible > 0) & (view.in_image > 0.05) & \
        np.nan_to_num(big).astype(bool)


def ground_truth(view: PeopleView, xy_m: np.ndarray, person_ids: list[str],
                 tag_of_person: list[str], size: tuple[int, int]) -> GroundTruth:
    """``gt.csv`` rows: one per person per frame in which they are visible.

    Besides the spec's columns it carries ``head_x1..head_y2`` (the true head box, clipped;
    empty unless the head is fully in the image), ``head_visible`` and ``head_depth_m``
    (camera-frame depth of the head centre).
    """
    mask = gt_mask(view, size)
    t_idx, p_idx = np.nonzero(mask)
    box = _clip_boxes(view.person_xyxy[t_idx, p_idx], size)
    head = view.head_xyxy[t_idx, p_idx]
    head_full = view.head_in_image[t_idx, p_idx] >= 0.999
    head = np.where(head_full[:, None], head, np.nan)
    pid = np.asarray(person_ids, dtype=object)[p_idx]
    tag = np.asarray(tag_of_person, dtype=object)[p_idx]
    extra = {"head_x1": head[:, 0], "head_y1": head[:, 1], "head_x2": head[:, 2],
             "head_y2": head[:, 3],
             "head_visible": view.head_visible[t_idx, p_idx],
             "head_depth_m": view.head_depth_m[t_idx, p_idx]}
    return GroundTruth(frame=t_idx, person_id=pid, xyxy=box, tag_id=tag,
                       xy_world_m=xy_m[t_idx, p_idx], visible=view.visible[t_idx, p_idx],
                       extra=extra)


def _spells(rng: np.random.Generator, shape: tuple[int, int], corr: float) -> np.ndarray:
    """(T, P) stationary AR(1) noise along time (axis 0) with unit variance."""
    e = rng.standard_normal(shape)
    e[1:] *= np.sqrt(1.0 - corr * corr)
    return lfilter([1.0], [1.0, -corr], e, axis=0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def simulate_detections(view: PeopleView, size: tuple[int, int], p: DetectionSimParams,
                        rng: np.random.Generator, static_fp_box: np.ndarray | None = None,
                        ) -> Detections:
    """The detector's output for every frame: person and head boxes.

    Args:
        view: The people as seen by the camera.
        size: Image ``(width, height)``.
        p: The detector model.
        rng: Random generator.
        static_fp_box: (4,) box of the fixed-place false positive, or None for none.

    Returns:
        Detections sorted by frame (persons before heads within a frame).
    """
    T, P = view.present.shape
    w_img, h_img = size
    gt = gt_mask(view, size)
    spell_p = _spells(rng, (T, P), p.spell_corr)
    spell_h = _spells(rng, (T, P), p.spell_corr)
    u = rng.random((T, P, 2))
    noise_p = rng.standard_normal((T, P, 4))
    noise_h = rng.standard_normal((T, P, 4))
    score_z = rng.standard_normal((T, P, 2))

    vis_det = view.visible * np.clip(view.in_image / 0.5, 0.0, 1.0)
    p_person = p.max_recall * _sigmoid((vis_det - p.person_vis50) / p.person_vis_scale +
                                       p.spell_strength * spell_p)
    p_head = p.max_recall * _sigmoid((view.head_visible - p.head_vis50) / p.head_vis_scale +
                                     p.spell_strength * spell_h)
    det_p = gt & (u[..., 0] < p_person)
    head_ok = gt & (view.head_in_image > 0.7)
    det_h = head_ok & (u[..., 1] < p_head)

    def jitter(box: np.ndarray, z: np.ndarray, noise: tuple[float, float]) -> np.ndarray:
        wb = box[..., 2] - box[..., 0]
        hb = box[..., 3] - box[..., 1]
        sx = noise[0] + noise[1] * wb
        sy = noise[0] + noise[1] * hb
        return box + z * np.stack([sx, sy, sx, sy], -1)

    pb = _clip_boxes(jitter(np.nan_to_num(view.person_xyxy), noise_p, p.person_box_noise),
                     size)
    hb = _clip_boxes(jitter(np.nan_to_num(view.head_xyxy), noise_h, p.head_box_noise), size)
    s_p = np.clip(0.4 + 0.55 * p_person + 0.05 * score_z[..., 0], 0.3, 0.99)
    s_h = np.clip(0.35 + 0.55 * p_head + 0.06 * score_z[..., 1], 0.3, 0.99)

    frames, classes, boxes, scores = [], [], [], []
    for cls, det, bx, sc in (("person", det_p, pb, s_p), ("head", det_h, hb, s_h)):
        t_idx, p_idx = np.nonzero(det)
        frames.append(t_idx)
        classes.append(np.full(len(t_idx), cls, dtype=object))
        boxes.append(bx[t_idx, p_idx])
        scores.append(sc[t_idx, p_idx])

    # Random false positives.
    n_fp_p = rng.poisson(p.fp_person_per_frame, T)
    n_fp_h = rng.poisson(p.fp_head_per_frame, T)
    for cls, counts, (lo, hi), aspect in (("person", n_fp_p, (50.0, 260.0), (0.3, 0.55)),
                                          ("head", n_fp_h, (10.0, 45.0), (0.75, 1.0))):
        m = int(counts.sum())
        r = rng.random((m, 5))
        hgt = lo + (hi - lo) * r[:, 0]
        wid = hgt * (aspect[0] + (aspect[1] - aspect[0]) * r[:, 1])
        x1 = r[:, 2] * (w_img - wid)
        y1 = r[:, 3] * (h_img - hgt)
        frames.append(np.repeat(np.arange(T), counts))
        classes.append(np.full(m, cls, dtype=object))
        boxes.append(np.column_stack([x1, y1, x1 + wid, y1 + hgt]))
        scores.append(0.3 + 0.3 * r[:, 4])
    # A fixed-place false positive.
    on = rng.random(T) < p.static_fp_prob
    jit = rng.normal(0.0, 1.5, (T, 4))
    sc = rng.uniform(0.3, 0.5, T)
    if static_fp_box is not None:
        t_idx = np.flatnonzero(on)
        frames.append(t_idx)
        classes.append(np.full(len(t_idx), "person", dtype=object))
        boxes.append(_clip_boxes(static_fp_box[None, :] + jit[t_idx], size))
        scores.append(sc[t_idx])

    frame = np.concatenate(frames)
    cls_arr = np.concatenate(classes)
    xyxy = np.concatenate(boxes)
    score = np.concatenate(scores)
    keep = ((xyxy[:, 2] - xyxy[:, 0]) >= p.min_box_px) & \
        ((xyxy[:, 3] - xyxy[:, 1]) >= p.min_box_px)
    order = np.lexsort((cls_arr[keep] != "person", frame[keep]))
    return Detections(frame=frame[keep][order], class_name=cls_arr[keep][order],
                      xyxy=xyxy[keep][order], score=score[keep][order])
