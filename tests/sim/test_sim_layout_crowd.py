"""Layout and walking model of the scene simulator."""

from __future__ import annotations

import numpy as np
import pytest

from optincam.sim import CrowdParams, SceneConfig, make_layout, simulate
from optincam.sim.crowd import draw_bodies, simulate_crowd
from optincam.sim.layout import Area


@pytest.fixture(scope="module")
def crowd_scene():
    return simulate(SceneConfig(n_people=16, n_tags=2, duration_s=40.0),
                    np.random.default_rng(11))


def test_area_geometry():
    area = Area(np.array([[-1.0, 0.0], [1.0, 0.0], [3.0, 6.0], [-3.0, 6.0]]))
    assert area.area_m2 == pytest.approx(0.5 * (2 + 6) * 6)
    assert area.contains(np.array([0.0, 3.0]))
    assert not area.contains(np.array([2.0, 1.0]))
    pts = area.sample(np.random.default_rng(0), 4000, margin_m=0.3)
    assert area.contains(pts, 0.3 - 1e-9).all()
    # Uniform: the far half (wider) holds more points than the near half, by area.
    far = (pts[:, 1] > 3.0).mean()
    assert 0.6 < far < 0.72
    inner = area.shrunk(0.5)
    assert np.allclose(area.inside_distance(inner.corners_xy_m), 0.5)
    out = area.project_inside(np.array([[5.0, 3.0], [0.0, -1.0]]), 0.1)
    assert area.contains(out, 0.1 - 1e-6).all()


def test_layout_is_plausible_and_heads_in_view():
    for seed in range(5):
        lay = make_layout(SceneConfig(), np.random.default_rng(seed))
        cam, anchor = lay.camera, lay.anchor
        c = cam.centre_world_m
        assert 2.2 <= c[2] <= 2.8
        assert c[1] < lay.near_y_m - 1.5
        assert cam.image_size == (960, 540)
        assert 0.7 * 960 < cam.fx < 0.85 * 960
        # Tilt down 18-32 degrees.
        forward = cam.R[2]
        tilt = np.degrees(np.arcsin(-forward[2]))
        assert 18.0 <= tilt <= 32.0
        # Anchor beside the camera, not axis-aligned, boresight towards the area.
        side = np.linalg.norm(anchor.position_m[:2] - c[:2])
        assert 0.25 <= side <= 1.05
        assert 2.0 <= anchor.position_m[2] <= 2.6
        assert np.abs(anchor.rotation - np.round(anchor.rotation)).max() > 0.01
        centre = np.array([*lay.area.centre_xy_m, 1.0])
        rng_, az, el = anchor.world_to_polar(centre)
        assert abs(np.degrees(az)) < 10 and abs(np.degrees(el)) < 10
        # Heads anywhere on the area's edges are in the image.
        corners = lay.area.corners_xy_m
        pts = np.column_stack([corners, np.full(4, 1.8)])
        uv, depth = cam.project(pts)
        assert (depth > 0).all()
        assert (uv[:, 0] > 0).all() and (uv[:, 0] < 960).all()
        assert (uv[:, 1] > 0).all() and (uv[:, 1] < 540).all()


def test_people_stay_inside_and_apart(crowd_scene):
    s = crowd_scene
    xy = s.people.xy_world_m
    assert s.people.present.all()
    assert s.layout.area.inside_distance(xy).min() > -0.02
    P = xy.shape[1]
    d = np.linalg.norm(xy[:, :, None] - xy[:, None], axis=-1)
    iu = np.triu_indices(P, 1)
    pair = d[:, iu[0], iu[1]]
    assert (pair < 0.30).mean() == 0.0
    assert (pair < 0.40).mean() < 0.01


def test_people_walk_and_pause(crowd_scene):
    s = crowd_scene
    speed = s.crowd.speed_mps
    assert speed.max() < 2.0
    moving = speed > 0.2
    assert 0.6 < moving.mean() < 0.97  # mostly walking, sometimes standing
    assert 0.35 < speed[moving].mean() < 1.4
    b = s.bodies
    assert (b.height_m >= 1.55).all() and (b.height_m <= 1.90).all()
    assert (b.body_width_m >= 0.38).all() and (b.body_width_m <= 0.50).all()
    assert (b.head_width_m >= 0.14).all() and (b.head_width_m <= 0.18).all()


def test_tag_pockets_bob_with_gait():
    rng = np.random.default_rng(3)
    s = simulate(SceneConfig(n_people=1, n_tags=1, duration_s=20.0), rng)
    z = s.tag_truth.xyz_world_m[:, 2]
    assert 0.85 < z.mean() < 1.15
    assert 0.01 < z.max() - z.min() < 0.08
    # Pocket 0.15-0.25 m from the body centre.
    st = s.crowd.sample(s.tag_truth.t_s)
    off = np.linalg.norm(s.tag_truth.xyz_world_m[:, :2] - st["xy_m"][:, 0], axis=1)
    assert ((off > 0.14) & (off < 0.27)).all()


def test_leaving_and_coming_back():
    params = CrowdParams(exit_rate_per_min=3.0)
    rng = np.random.default_rng(5)
    lay = make_layout(SceneConfig(), rng)
    bodies = draw_bodies(rng, 6, params)
    tr = simulate_crowd(lay.area, bodies, 60.0, 0.05, params, rng)
    assert not tr.present.all()
    # Someone who left came back.
    came_back = (np.diff(tr.present.astype(int), axis=0) == 1).any()
    assert came_back
