"""People and how they walk: body sizes, a social-force crowd, tag pockets.

Each person walks at their own speed between random waypoints inside the area, pauses
now and then, and keeps clear of the others and of the area's edges with a (vectorised)
social-force model: relaxation towards the desired velocity, anisotropic exponential
repulsion between people, contact forces, edge repulsion, then a position correction
that resolves any remaining overlap. Optionally people leave the area through a side or
the far edge, stay away for a while and come back (``exit_rate_per_min``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from optincam.sim.layout import Area

__all__ = ["HEAD_HEIGHT_FACTOR", "NECK_M", "Bodies", "CrowdParams", "CrowdTrajectory",
           "draw_bodies", "pocket_positions", "simulate_crowd"]

#: Height of the head (crown to chin) in head widths.
HEAD_HEIGHT_FACTOR = 1.24
#: Length of the neck between chin and shoulders.
NECK_M = 0.04

# Modes of the walking state machine.
_WALK, _EXIT, _ABSENT, _ENTER = 0, 1, 2, 3


@dataclass(frozen=True)
class CrowdParams:
    """Parameters of the walking model.

    Attributes:
        speed_range_mps: Range of the per-person preferred walking speed.
        pause_prob: Probability of pausing on reaching a waypoint.
        pause_range_s: Range of a pause's duration.
        relax_time_s: Relaxation time towards the desired velocity.
        repulsion_mps2: Strength of the person-person repulsion.
        repulsion_range_m: Decay length of the person-person repulsion.
        anisotropy: Weight of the repulsion from people behind (1 = isotropic).
        contact_gain: Gain of the contact force between overlapping bodies (1/s^2).
        wall_mps2: Strength of the edge repulsion.
        wall_range_m: Decay length of the edge repulsion.
        min_gap_factor: Body-centre distances below this times the sum of the two body
            half-widths are removed by a position correction after each step.
        waypoint_margin_m: Waypoints lie at least this far inside the area.
        edge_margin_m: Body centres are kept at least this far inside the area.
        exit_rate_per_min: Rate at which a walking person decides to leave the area.
        absent_range_s: Range of how long a person who left stays away.
        gait_bob_m: Vertical amplitude of the hip (tag pocket) bob at full speed.
    """

    speed_range_mps: tuple[float, float] = (0.6, 1.4)
    pause_prob: float = 0.35
    pause_range_s: tuple[float, float] = (1.0, 5.0)
    relax_time_s: float = 0.4
    repulsion_mps2: float = 1.5
    repulsion_range_m: float = 0.25
    anisotropy: float = 0.35
    contact_gain: float = 40.0
    wall_mps2: float = 1.0
    wall_range_m: float = 0.1
    min_gap_factor: float = 0.9
    waypoint_margin_m: float = 0.35
    edge_margin_m: float = 0.12
    exit_rate_per_min: float = 0.0
    absent_range_s: tuple[float, float] = (3.0, 10.0)
    gait_bob_m: float = 0.03


@dataclass(frozen=True)
class Bodies:
    """Per-person body sizes and tag pockets.

    A body is three stacked vertical cylinders: legs and hips (an ellipse of hip width by
    body depth) from the ground to the waist, the torso (shoulder width by body depth) from
    the waist to the shoulders, and the head and neck (a circle of the head width) from
    the shoulders to the top of the head. The head is ``HEAD_HEIGHT_FACTOR`` head widths
    high, the neck ``NECK_M``.

    Attributes:
        height_m: (P,) standing height (top of the head).
        body_width_m: (P,) shoulder width.
        body_depth_m: (P,) body depth (front to back).
        hip_width_m: (P,) hip width.
        waist_height_m: (P,) height of the waist (top of the hip section).
        head_width_m: (P,) head width (ear to ear).
        speed_mps: (P,) preferred walking speed.
        pocket_height_m: (P,) height of the trouser pocket a tag would be in.
        pocket_offset_m: (P, 2) pocket position in the body frame, (to the right, forward)
            of the body centre: on the right hip, just outside the hip section.
    """

    height_m: np.ndarray
    body_width_m: np.ndarray
    body_depth_m: np.ndarray
    hip_width_m: np.ndarray
    waist_height_m: np.ndarray
    head_width_m: np.ndarray
    speed_mps: np.ndarray
    pocket_height_m: np.ndarray
    pocket_offset_m: np.ndarray

    def __len__(self) -> int:
        return len(self.height_m)

    @property
    def shoulder_height_m(self) -> np.ndarray:
        """(P,) height of the shoulders (below the head and neck)."""
        return self.height_m - HEAD_HEIGHT_FACTOR * self.head_width_m - NECK_M


def draw_bodies(rng: np.random.Generator, n: int, params: CrowdParams) -> Bodies:
    """Draw ``n`` people: heights 1.55-1.90 m, shoulder widths 0.38-0.50 m, hip widths
    0.75-0.85 of that, body depths 0.22-0.28 m, head widths 0.14-0.18 m, preferred speeds
    from ``params``, pocket heights about 0.9-1.1 m and pockets 0.15-0.25 m to the right of
    the body centre (never inside the hips)."""
    u = rng.random((n, 8))
    height = 1.55 + 0.35 * u[:, 0]
    width = 0.38 + 0.12 * u[:, 1]
    depth = 0.22 + 0.06 * u[:, 2]
    head = 0.14 + 0.04 * u[:, 3]
    lo, hi = params.speed_range_mps
    speed = lo + (hi - lo) * u[:, 4]
    hip = width * (0.75 + 0.10 * u[:, 7])
    pocket_h = 0.9 + 0.2 * u[:, 5] + 0.05 * (height - 1.725) / 0.175
    waist = np.maximum(0.62 * height, pocket_h + 0.05)
    lat = np.maximum(0.15 + 0.10 * u[:, 6], hip / 2 + 0.012)
    fwd = np.full(n, 0.02)
    return Bodies(height, width, depth, hip, waist, head, speed, pocket_h,
                  np.column_stack([lat, fwd]))


@dataclass(frozen=True)
class CrowdTrajectory:
    """People's states on a fine time grid ``t_s = k * dt_s``.

    Attributes:
        t_s: (T,) times.
        xy_m: (T, P, 2) body-centre ground positions.
        heading_rad: (T, P) facing direction (angle from world x), smoothed.
        speed_mps: (T, P) speed.
        gait_phase_rad: (T, P) step phase (one cycle per step).
        bob_amp_m: (T, P) amplitude of the hip bob (speed dependent).
        present: (T, P) bool: in the scene (False while away after leaving).
    """

    t_s: np.ndarray
    xy_m: np.ndarray
    heading_rad: np.ndarray
    speed_mps: np.ndarray
    gait_phase_rad: np.ndarray
    bob_amp_m: np.ndarray
    present: np.ndarray

    @property
    def dt_s(self) -> float:
        """The grid step."""
        return float(self.t_s[1] - self.t_s[0])

    def sample(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """States at arbitrary times by linear interpolation on the grid.

        Args:
            t: (N,) times within the grid.

        Returns:
            ``xy_m`` (N, P, 2), ``heading_rad`` (N, P), ``bob_m`` (N, P) (the vertical
            offset of the hip), ``present`` (N, P) bool (present at both neighbours).
        """
        t = np.asarray(t, float)
        f = np.clip((t - self.t_s[0]) / self.dt_s, 0.0, len(self.t_s) - 1.000001)
        i = np.floor(f).astype(np.int64)
        w = (f - i)[:, None]
        j = i + 1
        xy = self.xy_m[i] * (1 - w[..., None]) + self.xy_m[j] * w[..., None]
        hv = np.stack([np.cos(self.heading_rad), np.sin(self.heading_rad)], -1)
        h = hv[i] * (1 - w[..., None]) + hv[j] * w[..., None]
        bob = self.bob_amp_m * np.sin(self.gait_phase_rad)
        return {"xy_m": xy, "heading_rad": np.arctan2(h[..., 1], h[..., 0]),
                "bob_m": bob[i] * (1 - w) + bob[j] * w,
                "present": self.present[i] & self.present[j]}


def pocket_positions(xy_m: np.ndarray, heading_rad: np.ndarray, bob_m: np.ndarray,
                     bodies: Bodies, idx: np.ndarray) -> np.ndarray:
    """3-D positions of the pockets of people ``idx``.

    Args:
        xy_m: (N, P, 2) body centres.
        heading_rad: (N, P) headings.
        bob_m: (N, P) hip bob.
        bodies: The people.
        idx: (M,) the people whose pockets are wanted.

    Returns:
        (N, M, 3) world positions.
    """
    h = heading_rad[:, idx]
    fwd = np.stack([np.cos(h), np.sin(h)], -1)
    right = np.stack([np.sin(h), -np.cos(h)], -1)
    off = bodies.pocket_offset_m[idx]
    xy = xy_m[:, idx] + off[:, 0, None] * right + off[:, 1, None] * fwd
    z = bodies.pocket_height_m[idx] + bob_m[:, idx]
    return np.concatenate([xy, z[..., None]], -1)


def _initial_positions(area: Area, rng: np.random.Generator, n: int, min_dist: float,
                       margin: float) -> np.ndarray:
    """Non-overlapping start positions (best effort when the area is crowded)."""
    pos = np.zeros((n, 2))
    for i in range(n):
        cand = area.sample(rng, 40, margin)
        if i == 0:
            pos[i] = cand[0]
            continue
        d = np.linalg.norm(cand[:, None] - pos[None, :i], axis=-1).min(1)
        ok = np.flatnonzero(d >= min_dist)
        pos[i] = cand[ok[0]] if len(ok) else cand[int(np.argmax(d))]
    return pos


def _exit_points(area: Area, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 2) points 1.2 m outside a random side or far edge (never the camera's edge)."""
    c = area.corners_xy_m
    normals = area.edge_normals
    edge = 1 + (rng.random(n) * 3).astype(int).clip(0, 2)  # edges 1..3: right, far, left
    s = 0.15 + 0.7 * rng.random(n)
    p = c[edge] * (1 - s[:, None]) + c[(edge + 1) % len(c)] * s[:, None]
    return p - 1.2 * normals[edge]


def simulate_crowd(area: Area, bodies: Bodies, duration_s: float, dt_s: float,
                   params: CrowdParams, rng: np.random.Generator, warmup_s: float = 4.0,
                   ) -> CrowdTrajectory:
    """Walk the people over ``[0, duration_s]`` (plus one step) after a warm-up.

    Args:
        area: The walking area.
        bodies: The people (P of them).
        duration_s: Length of the recorded part.
        dt_s: Integration step.
        params: The walking model.
        rng: Random generator.
        warmup_s: Walking before t = 0, so that t = 0 is not a synchronised start.

    Returns:
        The trajectory on the grid ``0, dt, ..., >= duration_s + dt``.
    """
    P = len(bodies)
    rad = bodies.body_width_m / 2.0
    rsum = rad[:, None] + rad[None, :]
    eye = np.eye(P, dtype=bool)
    n_warm = int(round(warmup_s / dt_s))
    n_rec = int(math.ceil(duration_s / dt_s - 1e-9)) + 2
    normals = area.edge_normals

    pos = _initial_positions(area, rng, P, 0.7, params.waypoint_margin_m)
    goal = area.sample(rng, P, params.waypoint_margin_m)
    vel = np.zeros((P, 2))
    heading = rng.uniform(-np.pi, np.pi, P)
    phase = rng.uniform(0, 2 * np.pi, P)
    pause_left = rng.uniform(0.0, 2.0, P) * (rng.random(P) < 0.3)
    goal_age = np.zeros(P)
    mode = np.full(P, _WALK)
    absent_left = np.zeros(P)
    speed_des = bodies.speed_mps.copy()

    out_xy = np.zeros((n_rec, P, 2))
    out_h = np.zeros((n_rec, P))
    out_v = np.zeros((n_rec, P))
    out_ph = np.zeros((n_rec, P))
    out_amp = np.zeros((n_rec, P))
    out_pres = np.zeros((n_rec, P), bool)
    exit_p = params.exit_rate_per_min * dt_s / 60.0
    lo_p, hi_p = params.pause_range_s
    lo_a, hi_a = params.absent_range_s

    for k in range(-n_warm, n_rec):
        # Fixed number of draws per step, whatever happens.
        u_pause = rng.random(P)
        u_dur = rng.random(P)
        new_goals = area.sample(rng, P, params.waypoint_margin_m)
        u_exit = rng.random(P)
        exits = _exit_points(area, rng, P)
        u_abs = rng.random(P)

        present = mode != _ABSENT
        inside_mode = mode == _WALK

        # ---- goals and pauses
        to_goal = goal - pos
        dist_goal = np.linalg.norm(to_goal, axis=1)
        reached = (dist_goal < 0.35) & present
        walk_reached = reached & inside_mode & (pause_left <= 0)
        start_pause = walk_reached & (u_pause < params.pause_prob)
        pause_left = np.where(start_pause, lo_p + (hi_p - lo_p) * u_dur, pause_left)
        stuck = inside_mode & (goal_age > 15.0)
        renew = walk_reached | stuck
        goal = np.where(renew[:, None], new_goals, goal)
        goal_age = np.where(renew, 0.0, goal_age + dt_s)
        # leaving / away / coming back
        leave = inside_mode & (pause_left <= 0) & (u_exit < exit_p)
        mode = np.where(leave, _EXIT, mode)
        goal = np.where(leave[:, None], exits, goal)
        gone = (mode == _EXIT) & reached & ~leave
        mode = np.where(gone, _ABSENT, mode)
        absent_left = np.where(gone, lo_a + (hi_a - lo_a) * u_abs, absent_left - dt_s)
        back = (mode == _ABSENT) & (absent_left <= 0) & ~gone
        mode = np.where(back, _ENTER, mode)
        goal = np.where(back[:, None], new_goals, goal)
        entered = (mode == _ENTER) & area.contains(pos, params.edge_margin_m + 0.2)
        mode = np.where(entered, _WALK, mode)
        present = mode != _ABSENT
        inside_mode = mode == _WALK
        vel[~present] = 0.0

        # ---- forces
        to_goal = goal - pos
        dist_goal = np.maximum(np.linalg.norm(to_goal, axis=1), 1e-9)
        e_goal = to_goal / dist_goal[:, None]
        paused = pause_left > 0
        v_des = np.where((paused | ~present)[:, None], 0.0, e_goal * speed_des[:, None])
        force = (v_des - vel) / params.relax_time_s

        d = pos[:, None, :] - pos[None, :, :]  # (P, P, 2) from j to i
        dist = np.linalg.norm(d, axis=-1)
        pair = present[:, None] & present[None, :] & ~eye & (dist < 3.0)
        dist_safe = np.where(pair, np.maximum(dist, 1e-6), 1.0)
        n_ij = d / dist_safe[..., None]
        spd = np.linalg.norm(vel, axis=1)
        e_move = np.where((spd > 0.05)[:, None], vel / np.maximum(spd, 1e-9)[:, None], e_goal)
        cos_phi = -(n_ij * e_move[:, None, :]).sum(-1)  # 1 when j is straight ahead of i
        aniso = params.anisotropy + (1 - params.anisotropy) * (1 + cos_phi) / 2
        mag = params.repulsion_mps2 * np.exp((rsum - dist_safe) / params.repulsion_range_m)
        mag = mag * aniso + params.contact_gain * np.maximum(rsum - dist_safe, 0.0)
        force += (np.where(pair, mag, 0.0)[..., None] * n_ij).sum(1)

        sd = area.signed_distance(pos)  # (P, K)
        wall = params.wall_mps2 * np.exp((rad[:, None] - sd) / params.wall_range_m)
        force += np.where((inside_mode & ~paused)[:, None], wall, 0.0) @ normals

        vel = vel + force * dt_s
        spd = np.linalg.norm(vel, axis=1)
        cap = np.minimum(1.4 * speed_des, 1.9)
        vel *= np.minimum(1.0, cap / np.maximum(spd, 1e-9))[:, None]
        vel[~present] = 0.0
        pos = pos + vel * dt_s

        # ---- hard constraints: no overlaps, stay inside
        for _ in range(2):
            d = pos[:, None, :] - pos[None, :, :]
            dist = np.linalg.norm(d, axis=-1)
            dist_safe = np.maximum(dist, 1e-6)
            lack = np.where(pair, np.maximum(params.min_gap_factor * rsum - dist_safe, 0.0),
                            0.0)
            pos = pos + 0.5 * (lack[..., None] * d / dist_safe[..., None]).sum(1)
        pos = np.where(inside_mode[:, None], area.project_inside(pos, params.edge_margin_m),
                       pos)

        # ---- heading and gait
        spd = np.linalg.norm(vel, axis=1)
        target = np.arctan2(vel[:, 1], vel[:, 0])
        turn = (target - heading + np.pi) % (2 * np.pi) - np.pi
        heading = heading + np.where(spd > 0.15, turn * min(1.0, dt_s / 0.3), 0.0)
        step_hz = np.clip(1.0 + 0.75 * spd, 1.2, 2.2)
        phase = (phase + 2 * np.pi * step_hz * dt_s * (spd > 0.1)) % (2 * np.pi)
        pause_left = pause_left - dt_s

        if k >= 0:
            out_xy[k] = pos
            out_h[k] = heading
            out_v[k] = spd
            out_ph[k] = phase
            out_amp[k] = params.gait_bob_m * np.clip(spd / 1.0, 0.0, 1.0)
            out_pres[k] = present

    return CrowdTrajectory(t_s=np.arange(n_rec) * dt_s, xy_m=out_xy, heading_rad=out_h,
                           speed_mps=out_v, gait_phase_rad=out_ph, bob_amp_m=out_amp,
                           present=out_pres)
