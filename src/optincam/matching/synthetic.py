"""Small synthetic matching inputs (tag tracks and tracklets) for tests and benchmarks.

Not a scene simulator (that is :mod:`optincam.sim`): people walk smoothed random walks in a
rectangle, the first ``n_tags`` carry a tag read at ``uwb_hz`` with Gaussian noise, and each
person's track is cut into tracklets of random lengths with short gaps, so that the
recording holds about ``n_tracklets`` of them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from optincam.io.tables import TagTracks, Tracklets


@dataclass(frozen=True)
class SyntheticMatching:
    """A synthetic matching instance.

    Attributes:
        tag_tracks: Tag states (ids ``"T0"``, ``"T1"``, ...), cov = sigma^2 I.
        tracklets: Tracklet rows with noisy ground positions (some NaN).
        track_person: track id -> person index.
        tag_person: tag id -> person index.
        positions: (F, P, 2) true positions at the frame times.
        frame_t: (F,) frame times.
    """

    tag_tracks: TagTracks
    tracklets: Tracklets
    track_person: dict[int, int]
    tag_person: dict[str, int]
    positions: np.ndarray
    frame_t: np.ndarray


def random_walks(rng: np.random.Generator, n_people: int, t: np.ndarray,
                 area_m: tuple[float, float] = (12.0, 8.0), speed_mps: float = 1.0
                 ) -> np.ndarray:
    """(F, P, 2) smooth walks at about ``speed_mps`` inside the area, reflected at the walls."""
    F = len(t)
    dt = np.diff(t, prepend=t[0])
    heading = rng.uniform(0, 2 * np.pi, n_people)
    turn = rng.normal(0, 0.6, (F, n_people)) * np.sqrt(np.maximum(dt, 1e-9))[:, None]
    heading = heading + np.cumsum(turn, axis=0)
    speed = speed_mps * rng.uniform(0.6, 1.4, n_people)
    step = np.stack([np.cos(heading), np.sin(heading)], -1) * (speed[None, :, None]
                                                              * dt[:, None, None])
    start = rng.uniform(0, 1, (n_people, 2)) * np.asarray(area_m)
    p = start[None] + np.cumsum(step, axis=0)
    size = np.asarray(area_m)
    p = np.abs(np.mod(p, 2 * size) - size)  # reflect into [0, size]
    return size - p


def synthetic_matching(rng: np.random.Generator, n_people: int = 23, n_tags: int = 5,
                       duration_s: float = 60.0, n_tracklets: int = 200, fps: float = 10.0,
                       uwb_hz: float = 5.0, tag_sigma_m: float = 0.15,
                       ground_sigma_m: float = 0.2, missing_ground: float = 0.05,
                       area_m: tuple[float, float] = (12.0, 8.0)) -> SyntheticMatching:
    """A random scene: walking people, tag readings, fragmented tracklets.

    Args:
        rng: Randomness.
        n_people: People in the scene.
        n_tags: Tag carriers (the first people).
        duration_s: Length of the recording.
        n_tracklets: About how many tracklets (at least one per person).
        fps: Frame rate.
        uwb_hz: Tag reading rate (each tag with its own phase).
        tag_sigma_m: Tag position noise (also its reported standard deviation).
        ground_sigma_m: Tracklet ground-position noise.
        missing_ground: Fraction of rows without a ground position.
        area_m: Size of the walking area (x, y), metres.

    Returns:
        The instance.
    """
    frame_t = np.arange(0.0, duration_s, 1.0 / fps)
    F = len(frame_t)
    pos = random_walks(rng, n_people, frame_t, area_m)
    # Tags: readings at their own phases, interpolated truth plus noise.
    tt, tid, txy = [], [], []
    for k in range(n_tags):
        t = np.arange(rng.uniform(0, 1.0 / uwb_hz), duration_s - 1e-9, 1.0 / uwb_hz)
        truth = np.column_stack([np.interp(t, frame_t, pos[:, k, d]) for d in range(2)])
        tt.append(t)
        tid.append(np.full(len(t), f"T{k}", object))
        txy.append(truth + rng.normal(0, tag_sigma_m, truth.shape))
    t_all = np.concatenate(tt) if tt else np.zeros(0)
    xy_all = np.concatenate(txy) if txy else np.zeros((0, 2))
    n_tag_rows = len(t_all)
    tag_tracks = TagTracks(
        t_s=t_all, tag_id=np.concatenate(tid) if tid else np.zeros(0, object),
        xyz_world_m=np.column_stack([xy_all, np.full(n_tag_rows, 1.0)]),
        cov_xy_m2=np.broadcast_to(np.eye(2) * tag_sigma_m**2, (n_tag_rows, 2, 2)).copy(),
        nlos=np.zeros(n_tag_rows, np.int64))
    # Tracklets: each person's frames cut at random points, with short gaps.
    n_cuts = rng.multinomial(max(n_tracklets - n_people, 0), np.ones(n_people) / n_people)
    rows_f, rows_id, track_person = [], [], {}
    next_id = 1
    for p in range(n_people):
        cuts = np.sort(rng.choice(np.arange(1, F), size=min(n_cuts[p], F - 1), replace=False))
        bounds = np.concatenate([[0], cuts, [F]])
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            gap = int(rng.integers(0, max(int(0.5 * fps), 1) + 1))
            a2 = min(a + gap, b - 1) if a > 0 else a
            f = np.arange(a2, b)
            rows_f.append(f)
            rows_id.append(np.full(len(f), next_id))
            track_person[next_id] = p
            next_id += 1
    f = np.concatenate(rows_f)
    ids = np.concatenate(rows_id)
    person = np.array([track_person[i] for i in ids.tolist()])
    xy = pos[f, person] + rng.normal(0, ground_sigma_m, (len(f), 2))
    xy[rng.random(len(f)) < missing_ground] = np.nan
    order = np.lexsort((ids, f))
    f, ids, xy = f[order], ids[order], xy[order]
    boxes = np.column_stack([xy[:, 0] * 50, xy[:, 1] * 50, xy[:, 0] * 50 + 40,
                             xy[:, 1] * 50 + 100])
    boxes = np.nan_to_num(boxes, nan=0.0)
    boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)
    cov = np.broadcast_to(np.eye(2) * ground_sigma_m**2, (len(f), 2, 2)).copy()
    cov[~np.isfinite(xy).all(1)] = np.nan
    tracklets = Tracklets(frame=f, t_s=frame_t[f], track_id=ids, xyxy=boxes,
                          score=np.ones(len(f)), xy_world_m=xy, ground_cov_m2=cov)
    return SyntheticMatching(tag_tracks, tracklets, track_person,
                             {f"T{k}": k for k in range(n_tags)}, pos, frame_t)
