"""UWB model of the scene simulator: rates, LoS/NLoS geometry, noise, features."""

from __future__ import annotations

import math

import lightgbm as lgb
import numpy as np
import pytest

from optincam.geometry import angle_residual
from optincam.sim import SceneConfig, UwbSimParams, make_layout, simulate
from optincam.sim.crowd import Bodies, CrowdTrajectory
from optincam.sim.uwb_model import body_chords, simulate_uwb, true_ukf_noise


@pytest.fixture(scope="module")
def scene():
    return simulate(SceneConfig(n_people=12, n_tags=3, duration_s=60.0),
                    np.random.default_rng(21))


def _bodies(n: int) -> Bodies:
    """Fixed, average bodies."""
    return Bodies(height_m=np.full(n, 1.75), body_width_m=np.full(n, 0.45),
                  body_depth_m=np.full(n, 0.25), hip_width_m=np.full(n, 0.36),
                  waist_height_m=np.full(n, 1.1), head_width_m=np.full(n, 0.16),
                  speed_mps=np.full(n, 1.0), pocket_height_m=np.full(n, 1.0),
                  pocket_offset_m=np.tile([0.2, 0.02], (n, 1)))


def _standing(xy: np.ndarray, heading: np.ndarray, seconds: float = 4.0) -> CrowdTrajectory:
    """People standing still at ``xy`` (P, 2) facing ``heading`` (P,)."""
    t = np.arange(0.0, seconds + 0.1, 0.05)
    T, P = len(t), len(xy)
    return CrowdTrajectory(t_s=t, xy_m=np.broadcast_to(xy, (T, P, 2)).copy(),
                           heading_rad=np.broadcast_to(heading, (T, P)).copy(),
                           speed_mps=np.zeros((T, P)), gait_phase_rad=np.zeros((T, P)),
                           bob_amp_m=np.zeros((T, P)), present=np.ones((T, P), bool))


def test_rate_is_5hz_per_tag(scene):
    u = scene.uwb
    assert u.tag_ids == ["tag0", "tag1", "tag2"]
    for tag in u.tag_ids:
        t = np.sort(u.t_s[u.tag_id == tag])
        rate = len(t) / scene.config.duration_s
        assert 4.8 <= rate <= 5.2
        dt = np.diff(t)
        assert abs(np.median(dt) - 0.2) < 0.01
        assert dt.min() > 0.1
    # Independent phases: the tags are not read at the same instants.
    t0 = np.sort(u.t_s[u.tag_id == "tag0"])[:20]
    t1 = np.sort(u.t_s[u.tag_id == "tag1"])[:20]
    assert np.abs(t0 - t1).mean() > 0.005


def test_los_accurate_nlos_biased(scene):
    u, truth = scene.uwb, scene.tag_truth
    pol = scene.calibration.anchor.world_to_polar(truth.xyz_world_m)
    err = u.range_m - pol[:, 0]
    los = (u.nlos_true == 0) & ~u.failed
    nlos = (u.nlos_true == 1) & ~u.failed
    assert los.sum() > 100 and nlos.sum() > 100
    assert np.std(err[los]) < 0.1
    assert abs(np.mean(err[los])) < 0.06
    assert np.mean(err[nlos]) > 0.2
    assert (err[nlos] > 0).mean() > 0.95
    az = np.degrees(angle_residual(u.azimuth_rad, pol[:, 1]))
    ok = np.isfinite(az)
    assert np.std(az[los & ok]) < 4.0
    assert np.median(np.abs(az[nlos & ok])) > 5.0
    # Failed rounds and range-only readings exist, more of both in NLoS.
    assert 0 < u.failed.mean() < 0.2
    assert 0 < u.range_only.mean() < 0.15
    assert u.failed[u.nlos_true == 1].mean() > u.failed[u.nlos_true == 0].mean()


def test_true_calibration_reproduces_measurements(scene):
    cal, u = scene.calibration, scene.uwb
    pol = cal.anchor.world_to_polar(scene.tag_truth.xyz_world_m)
    los = (u.nlos_true == 0) & ~u.failed & ~u.range_only
    r_err = u.range_m[los] - pol[los, 0]
    a_err = angle_residual(u.azimuth_rad[los], pol[los, 1])
    e_err = u.elevation_rad[los] - pol[los, 2]
    # Second moments as the true UKF noise says (within sampling error).
    assert np.mean(r_err**2) == pytest.approx(cal.ukf.R_los[0], rel=0.3)
    assert np.mean(a_err**2) == pytest.approx(cal.ukf.R_los[1], rel=0.4)
    assert np.mean(e_err**2) == pytest.approx(cal.ukf.R_los[2], rel=0.4)
    nl = (u.nlos_true == 1) & ~u.failed
    assert np.mean((u.range_m[nl] - pol[nl, 0]) ** 2) == pytest.approx(cal.ukf.R_nlos[0],
                                                                        rel=0.5)
    assert cal.ukf.R_nlos[1] > 10 * cal.ukf.R_los[1]
    assert cal.tag_height_m == pytest.approx(scene.tag_truth.xyz_world_m[:, 2].mean())
    assert cal.nlos_model is None


def test_true_ukf_noise_matches_parameters():
    p = UwbSimParams()
    n = true_ukf_noise(p)
    assert n.R_los[0] == pytest.approx(p.los_range_sigma_m**2 + p.los_range_bias_m**2)
    assert n.R_los[1] == pytest.approx(math.radians(p.los_azimuth_sigma_deg) ** 2)
    assert n.R_nlos[0] > 0.2  # (>0.45 m rms)


def test_nlos_grows_with_crowd():
    def frac(n_people: int, seed: int) -> float:
        s = simulate(SceneConfig(n_people=n_people, n_tags=3, duration_s=30.0),
                     np.random.default_rng(seed))
        return s.nlos_fraction

    few = np.mean([frac(8, seed) for seed in (1, 2)])
    many = np.mean([frac(23, seed) for seed in (1, 2)])
    assert many > few + 0.1


def test_own_body_blocks_pocket():
    lay = make_layout(SceneConfig(), np.random.default_rng(0))
    bodies = _bodies(1)
    xy = np.array([[0.0, 0.0]])
    d = lay.anchor.position_m[:2] - xy[0]
    left_to_anchor = math.atan2(-d[0], d[1])  # the anchor on the carrier's left
    rng = np.random.default_rng(1)
    blocked = simulate_uwb(lay.anchor, _standing(xy, np.array([left_to_anchor])), bodies,
                           np.array([0]), ["tag0"], 4.0, 0.0, UwbSimParams(), rng)
    assert (blocked.readings.nlos_true == 1).all()
    assert (blocked.chord_m > 0.2).all()  # through the hips
    free = simulate_uwb(lay.anchor, _standing(xy, np.array([left_to_anchor + math.pi])),
                        bodies, np.array([0]), ["tag0"], 4.0, 0.0, UwbSimParams(), rng)
    assert (free.readings.nlos_true == 0).all()
    # Facing the anchor (pocket on the side): line of sight.
    facing = math.atan2(d[1], d[0])
    side = simulate_uwb(lay.anchor, _standing(xy, np.array([facing])), bodies,
                        np.array([0]), ["tag0"], 4.0, 0.0, UwbSimParams(), rng)
    assert (side.readings.nlos_true == 0).all()


def test_person_between_anchor_and_tag_blocks():
    lay = make_layout(SceneConfig(), np.random.default_rng(0))
    bodies = _bodies(2)
    carrier = np.array([0.5, 1.0])
    d = lay.anchor.position_m[:2] - carrier
    h_free = math.atan2(-d[0], d[1]) + math.pi  # pocket towards the anchor
    tag = carrier + 0.2 * np.array([math.sin(h_free), -math.cos(h_free)])
    # The other person 0.7 m from the tag, on the line towards the anchor.
    other = tag + 0.7 * (lay.anchor.position_m[:2] - tag) / np.linalg.norm(d)
    tr = _standing(np.stack([carrier, other]), np.array([h_free, 0.3]))
    res = simulate_uwb(lay.anchor, tr, bodies, np.array([0]), ["tag0"], 4.0, 0.0,
                       UwbSimParams(), np.random.default_rng(2))
    assert (res.readings.nlos_true == 1).all()
    # The same person 1.5 m to the side blocks nothing.
    side = other + 1.5 * np.array([-d[1], d[0]]) / np.linalg.norm(d)
    tr = _standing(np.stack([carrier, side]), np.array([h_free, 0.3]))
    res = simulate_uwb(lay.anchor, tr, bodies, np.array([0]), ["tag0"], 4.0, 0.0,
                       UwbSimParams(), np.random.default_rng(2))
    assert (res.readings.nlos_true == 0).all()


def test_body_chords_geometry():
    bodies = _bodies(1)
    anchor = np.array([-3.0, 0.0, 1.0])
    tags = np.array([[3.0, 0.0, 1.0], [3.0, 2.0, 1.0], [3.0, 0.0, 1.0]])
    xy = np.zeros((3, 1, 2))
    heading = np.zeros((3, 1))  # facing +x: the segment runs along the body depth
    present = np.array([[True], [True], [False]])
    ch = body_chords(anchor, tags, xy, heading, bodies, present)[:, 0]
    assert ch[0] == pytest.approx(0.25)  # hips: 2 * depth / 2 at z = 1.0 < waist
    assert ch[1] == 0.0
    assert ch[2] == 0.0  # absent people block nothing
    # Over the head: nothing.
    high = body_chords(np.array([-3.0, 0.0, 2.5]), np.array([[3.0, 0.0, 2.5]]),
                       np.zeros((1, 1, 2)), np.zeros((1, 1)), bodies,
                       np.ones((1, 1), bool))
    assert high[0, 0] == 0.0


def test_features_predict_nlos_but_not_perfectly(scene):
    u = scene.uwb
    ok = ~u.failed
    X, _ = u.feature_matrix(["snr_db", "rssi_dbm", "fp_power_dbm", "cir_peak"])
    X, y = X[ok], u.nlos_true[ok]
    fp = u.features["fp_power_dbm"][ok]
    assert np.mean(fp[y == 0]) - np.mean(fp[y == 1]) > 4.0
    assert np.isnan(u.features["snr_db"][u.failed]).all()
    idx = np.random.default_rng(0).permutation(len(y))
    tr, te = idx[: len(y) // 2], idx[len(y) // 2:]
    params = {"objective": "binary", "num_leaves": 15, "learning_rate": 0.05,
              "verbose": -1, "num_threads": 1, "seed": 0}
    model = lgb.train(params, lgb.Dataset(X[tr], y[tr]), 150)
    acc = np.mean((model.predict(X[te]) > 0.5) == y[te])
    assert 0.75 < acc < 0.97
