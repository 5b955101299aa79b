"""The multi-tag UWB tracker: bookkeeping, NLoS switching, robustness, accuracy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from optincam.geometry import AnchorPose, CameraModel, angle_residual, circular_mean
from optincam.io.calibration import Calibration, UkfNoise
from optincam.io.errors import InputFileError
from optincam.io.tables import TagTracks, UwbReadings
from optincam.uwb import (
    TagTracker,
    UwbTrackerConfig,
    raw_inversion,
    track_tags,
    track_tags_with_report,
)

R_LOS = (0.05**2, math.radians(3.0) ** 2, math.radians(3.0) ** 2)
R_NLOS = (0.6**2, math.radians(20.0) ** 2, math.radians(20.0) ** 2)


def make_calibration(clock_offset_s: float = 0.0, yaw: float = 0.0) -> Calibration:
    cam = CameraModel(K=np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]]),
                      dist=np.zeros(5), R=np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
                      t=np.array([0, 1.5, 0.0]), image_size=(1280, 720))
    anchor = AnchorPose.from_yaw_pitch_roll([0.0, 0.0, 1.5], yaw, 0.1)
    return Calibration(camera=cam, anchor=anchor, tag_height_m=1.0,
                       clock_offset_s=clock_offset_s,
                       ukf=UkfNoise(R_los=R_LOS, R_nlos=R_NLOS))


def walk_readings(cal: Calibration, rng: np.random.Generator, n_tags: int = 3,
                  duration_s: float = 30.0, rate_hz: float = 5.0, p_nlos: float = 0.0
                  ) -> tuple[UwbReadings, np.ndarray]:
    """Random walks in front of the anchor; returns readings and (N, 3) true positions."""
    t_all, tags, zs, nl, truth = [], [], [], [], []
    sd = np.sqrt(np.array(R_LOS))
    for k in range(n_tags):
        n = int(duration_s * rate_hz)
        dt = rng.uniform(0.6, 1.4, n) / rate_hz
        pos, vel = np.array([rng.uniform(3, 7), rng.uniform(-2, 2)]), rng.normal(size=2)
        xy = []
        for d in dt:
            vel = np.clip(0.95 * vel + 0.3 * rng.normal(size=2), -1.5, 1.5)
            pos = np.clip(pos + vel * d, [2.0, -4.0], [10.0, 4.0])
            xy.append(pos.copy())
        xyz = np.column_stack([np.array(xy), np.full(n, 1.0)])
        z = cal.anchor.world_to_polar(xyz) + rng.normal(size=(n, 3)) * sd
        bad = rng.random(n) < p_nlos
        z[bad, 0] += rng.exponential(1.0, bad.sum())
        z[bad, 1:] += rng.normal(size=(bad.sum(), 2)) * math.radians(15)
        t_all.append(np.cumsum(dt))
        tags.append(np.full(n, f"tag{k}"))
        zs.append(z)
        nl.append(bad.astype(float))
        truth.append(xyz)
    z = np.concatenate(zs)
    snr = np.where(np.concatenate(nl) > 0, 5.0, 20.0)
    rd = UwbReadings(t_s=np.concatenate(t_all), tag_id=np.concatenate(tags), range_m=z[:, 0],
                     azimuth_rad=z[:, 1], elevation_rad=z[:, 2],
                     nlos_true=np.concatenate(nl), features={"snr_db": snr})
    return rd, np.concatenate(truth)


class SnrDetector:
    """A stand-in NLoS detector: NLoS probability from the SNR feature."""

    feature_names = ["snr_db"]
    threshold = 0.5

    def __init__(self, proba_nlos: float = 1.0) -> None:
        self.proba_nlos = proba_nlos

    def predict_proba(self, features: np.ndarray) -> np.ndarray:
        return np.where(features[:, 0] < 10.0, self.proba_nlos, 0.0)


def readings(t, r, az=None, el=None, tag="a", features=None) -> UwbReadings:
    t = np.asarray(t, float)
    n = t.size
    az = np.zeros(n) if az is None else np.asarray(az, float)
    el = np.full(n, -0.05) if el is None else np.asarray(el, float)
    tag_arr = np.full(n, tag, dtype=object) if isinstance(tag, str) else np.asarray(tag)
    return UwbReadings(t_s=t, tag_id=tag_arr, range_m=np.asarray(r, float), azimuth_rad=az,
                       elevation_rad=el, features=features or {})


def rmse_xy(tracks, truth) -> float:
    ok = np.isfinite(tracks.xyz_world_m[:, 0])
    e = tracks.xyz_world_m[ok, :2] - truth[tracks.extra["reading_index"][ok], :2]
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))


# --------------------------------------------------------------------------- accuracy


def test_filtered_track_beats_raw_inversion():
    cal = make_calibration()
    rd, truth = walk_readings(cal, np.random.default_rng(0), n_tags=4, p_nlos=0.1)
    tracks = track_tags(rd, cal)
    raw = raw_inversion(rd, cal)
    assert len(tracks) == len(rd) == len(raw)
    assert np.isfinite(tracks.xyz_world_m).all()
    assert rmse_xy(tracks, truth) < 0.8 * rmse_xy(raw, truth)
    with_det = track_tags(rd, cal, nlos=SnrDetector())
    assert rmse_xy(with_det, truth) < rmse_xy(tracks, truth)
    assert with_det.nlos.sum() == rd.nlos_true.sum()
    for col in ("vx_mps", "vy_mps", "nlos_prob", "used", "cov_max_eig_m2", "cov_zz",
                "segment", "reading_index"):
        assert col in tracks.extra
    ev = np.linalg.eigvalsh(tracks.cov_xy_m2)
    np.testing.assert_allclose(tracks.extra["cov_max_eig_m2"], ev[:, 1], rtol=1e-9)
    assert (ev[:, 0] > 0).all()


def test_matches_filterpy_for_one_tag():
    """After the tracker's own start, its rows equal filterpy 2.0.0's filter."""
    from filterpy.common import Q_discrete_white_noise
    from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
    from scipy.linalg import block_diag

    cal = make_calibration(clock_offset_s=0.5)
    rd, _ = walk_readings(cal, np.random.default_rng(1), n_tags=1, duration_s=20.0,
                          p_nlos=0.2)
    det = SnrDetector()
    tracker = TagTracker(cal, nlos=det)
    first = tracker.update(rd.select(slice(0, 1)))
    assert first.extra["used"][0] == 1
    x0, P0, t0 = tracker.state("tag0")
    assert t0 == rd.t_s[0] and tracker.state("nope") is None
    rest = tracker.update(rd.select(slice(1, None)))
    anchor = cal.anchor

    def hx(s):
        return anchor.world_to_polar(s[[0, 2, 4]])

    def fx(s, dt):
        s = s.copy()
        s[0] += dt * s[1]
        s[2] += dt * s[3]
        return s

    def zmean(sig, Wm):
        return np.r_[Wm @ sig[:, 0], circular_mean(sig[:, 1:], Wm, axis=0)]

    def resid(a, b):
        d = a - b
        d[1:] = angle_residual(a[1:], b[1:])
        return d

    f = UnscentedKalmanFilter(5, 3, 0.2, hx, fx, MerweScaledSigmaPoints(5, 1.0, 2.0, 0.0),
                              z_mean_fn=zmean, residual_z=resid)
    f.x, f.P = x0, P0
    t_prev = rd.t_s[0]
    g = det.predict_proba(rd.features["snr_db"][:, None]) >= 0.5
    for i in range(1, len(rd)):
        dt = rd.t_s[i] - t_prev
        t_prev = rd.t_s[i]
        f.Q = block_diag(Q_discrete_white_noise(2, dt, 4.0, block_size=2), 0.25 * dt / 0.2)
        f.predict(dt=dt)
        f.update(np.array([rd.range_m[i], rd.azimuth_rad[i], rd.elevation_rad[i]]),
                 R=np.diag(R_NLOS if g[i] else R_LOS))
        np.testing.assert_allclose(rest.xyz_world_m[i - 1], f.x[[0, 2, 4]], atol=1e-6)
        np.testing.assert_allclose(rest.cov_xy_m2[i - 1], f.P[np.ix_([0, 2], [0, 2])],
                                   atol=1e-6)
        np.testing.assert_allclose(rest.extra["cov_zz"][i - 1], f.P[4, 4], atol=1e-6)
    np.testing.assert_allclose(rest.t_s, rd.t_s[1:] + 0.5)


# --------------------------------------------------------------------------- bookkeeping


def test_failed_rounds_are_counted_and_not_used():
    cal = make_calibration()
    r = np.array([5.0, 5.0, np.nan, np.inf, 5.0, np.nan])
    tracks, rep = track_tags_with_report(readings(np.arange(6) * 0.2, r), cal)
    assert len(tracks) == 6
    np.testing.assert_array_equal(tracks.extra["used"], [1, 1, 0, 0, 1, 0])
    assert rep.n_failed == 3 and rep.n_used == 3 and rep.n_rows == 6
    assert np.isfinite(tracks.xyz_world_m).all()
    # a failed round carries the prediction: uncertainty grows and is not committed
    cxx = tracks.cov_xy_m2[:, 0, 0]
    assert cxx[3] > cxx[2] > cxx[1]
    assert cxx[4] < cxx[3]
    # the filter skipped the failed rounds: same as the log without them
    ok = np.isfinite(r)
    clean = track_tags(readings(np.arange(6)[ok] * 0.2, r[ok]), cal)
    np.testing.assert_allclose(tracks.xyz_world_m[ok], clean.xyz_world_m, atol=1e-12)


def test_out_of_order_and_duplicates_are_handled_and_reported():
    cal = make_calibration()
    rd, _ = walk_readings(cal, np.random.default_rng(2), n_tags=3, duration_s=10.0)
    ref, rep0 = track_tags_with_report(rd, cal)
    assert rep0.n_out_of_order == 0 and rep0.n_duplicates == 0
    rng = np.random.default_rng(3)
    dup_idx = rng.choice(len(rd), 7, replace=False)
    messy = UwbReadings.concat([rd, rd.select(dup_idx)])
    # duplicates carry a different range: the first (original) must win
    messy = UwbReadings(**{**{k: getattr(messy, k) for k in
                              ("t_s", "tag_id", "azimuth_rad", "elevation_rad", "features")},
                           "range_m": np.r_[rd.range_m, rd.range_m[dup_idx] + 3.0]})
    perm = rng.permutation(len(rd))
    messy = messy.select(np.r_[perm, np.arange(len(rd), len(messy))])
    out, rep = track_tags_with_report(messy, cal)
    assert rep.n_duplicates == 7
    assert rep.n_out_of_order > 0
    assert len(out) == len(rd)
    assert (np.diff(out.t_s) >= 0).all()
    np.testing.assert_allclose(out.xyz_world_m, ref.xyz_world_m, atol=1e-12)
    np.testing.assert_array_equal(out.tag_id, ref.tag_id)
    # with keep_stateless_rows every reading has a row: the duplicates too, each right
    # after its original, without a state; the smoothed states are those without them
    every, rep2 = track_tags_with_report(messy, cal, UwbTrackerConfig(keep_stateless_rows=True))
    assert len(every) == len(messy) == rep2.n_rows
    assert sorted(every.extra["reading_index"].tolist()) == list(range(len(messy)))
    is_dup = every.extra["reading_index"] >= len(rd)
    assert (~every.has_state == is_dup).all() and (every.extra["used"][is_dup] == 0).all()
    assert (np.diff(every.t_s) >= 0).all()
    before = np.flatnonzero(is_dup) - 1
    assert (every.t_s[before] == every.t_s[is_dup]).all() and every.has_state[before].all()
    np.testing.assert_array_equal(every.tag_id[before], every.tag_id[is_dup])
    kept = every.with_state()
    np.testing.assert_allclose(kept.xyz_world_m, ref.xyz_world_m, atol=1e-12)
    for k in ("x_smooth_m", "cov_smooth_xx"):
        np.testing.assert_allclose(kept.extra[k], ref.extra[k], atol=1e-12)
        assert np.isnan(every.extra[k][is_dup]).all()
    # reading_index points into the messy input
    np.testing.assert_array_equal(messy.t_s[out.extra["reading_index"]], out.t_s)


def test_track_ends_after_silence_and_restarts():
    cal = make_calibration()
    t = np.r_[np.arange(10) * 0.2, 5.0 + np.arange(5) * 0.2]
    r = np.r_[np.full(10, 5.0), np.full(5, 7.0)]
    r[10] = np.nan  # the first reading after the gap is a failed round: no track yet
    cfg = UwbTrackerConfig(max_silence_s=2.0, keep_stateless_rows=True)
    tracks, rep = track_tags_with_report(readings(t, r), cal, cfg)
    seg = tracks.extra["segment"]
    np.testing.assert_array_equal(seg, [0] * 10 + [-1] + [1] * 4)
    assert rep.n_tracks_ended == 1 and rep.n_tracks_started == 2
    assert rep.n_without_track == 1
    assert np.isnan(tracks.xyz_world_m[10]).all()
    assert tracks.extra["cov_max_eig_m2"][10] == np.inf
    # by default the stateless row is dropped (tag_tracks.csv needs finite positions)
    dropped = track_tags(readings(t, r), cal, UwbTrackerConfig(max_silence_s=2.0))
    assert len(dropped) == 14 and 10 not in dropped.extra["reading_index"]
    # the new track starts from its reading, not from the old state
    new = tracks.xyz_world_m[11]
    raw = cal.anchor.polar_to_world(np.array([7.0, 0.0, -0.05]))
    assert np.linalg.norm(new[:2] - raw[:2]) < 0.1
    assert raw[2] < new[2] < cal.tag_height_m  # the height pulled toward the tag height
    longer = track_tags(readings(t, r), cal, UwbTrackerConfig(max_silence_s=10.0))
    assert (longer.extra["segment"] == 0).all()


def test_online_batches_equal_offline():
    cal = make_calibration()
    rd, _ = walk_readings(cal, np.random.default_rng(4), n_tags=3, duration_s=10.0)
    rd = rd.sorted_by_time()
    offline = track_tags(rd, cal)
    tracker = TagTracker(cal)
    parts = [tracker.update(rd.select(slice(a, a + 7))) for a in range(0, len(rd), 7)]
    online = type(offline).concat(parts)
    np.testing.assert_allclose(online.xyz_world_m, offline.xyz_world_m, atol=1e-12)
    np.testing.assert_allclose(online.cov_xy_m2, offline.cov_xy_m2, atol=1e-12)
    # a reading older than what was processed is late: not used, no state of its own
    # (the newer state stamped with its older time would bend the track back in time)
    late = tracker.update(rd.select([5]))
    assert len(late) == 0 and tracker.report.n_late == 1
    again = tracker.update(rd.select([len(rd) - 1]))
    assert len(again) == 0 and tracker.report.n_duplicates == 1
    tracker.reset()
    assert tracker.report.n_rows == 0
    np.testing.assert_allclose(tracker.update(rd).xyz_world_m, offline.xyz_world_m)


def test_range_only_readings_start_and_update_tracks():
    cal = make_calibration()
    n = 12
    t = np.arange(n) * 0.2
    az = np.r_[np.full(3, np.nan), np.full(n - 3, 0.3)]
    az[8] = np.nan  # one range-only reading inside the walk
    el = np.full(n, -0.05)
    tracks, rep = track_tags_with_report(readings(t, np.full(n, 6.0), az=az, el=el), cal)
    assert rep.n_range_only == 4 and (tracks.extra["used"] == 1).all()
    p0 = tracks.xyz_world_m[0]
    assert p0[2] == pytest.approx(cal.tag_height_m, abs=1e-6)  # started at the tag height
    assert np.linalg.norm(p0 - cal.anchor.position_m) == pytest.approx(6.0, abs=1e-6)
    ranges = np.linalg.norm(tracks.xyz_world_m - cal.anchor.position_m, axis=1)
    np.testing.assert_allclose(ranges[:3], 6.0, atol=0.05)
    eig = tracks.extra["cov_max_eig_m2"]
    assert eig[2] > 1.0  # the azimuth is unknown: wide across the range
    assert eig[3] < 0.1 * eig[2]  # until the first full reading
    truth = cal.anchor.polar_to_world(np.array([6.0, 0.3, -0.05]))
    assert np.linalg.norm(tracks.xyz_world_m[-1, :2] - truth[:2]) < 0.15
    assert abs(ranges[8] - 6.0) < 0.05


# --------------------------------------------------------------------------- NLoS


def test_hard_and_soft_nlos_switching():
    """An NLoS-flagged outlier moves the state less under R_NLoS; soft lies in between."""
    cal = make_calibration()
    n = 20
    t = np.arange(n) * 0.2
    r = np.full(n, 5.0)
    r[15] = 8.0  # the outlier
    snr = np.full(n, 20.0)
    snr[15] = 3.0
    rd = readings(t, r, features={"snr_db": snr})
    plain = track_tags(rd, cal)
    hard = track_tags(rd, cal, UwbTrackerConfig(nlos_mode="hard"), SnrDetector())
    soft = track_tags(rd, cal, UwbTrackerConfig(nlos_mode="soft"), SnrDetector(0.6))

    def jump(tr):
        return np.linalg.norm(tr.xyz_world_m[15] - tr.xyz_world_m[14])

    assert jump(hard) < 0.5 * jump(plain)
    assert jump(hard) < jump(soft) < jump(plain)
    np.testing.assert_array_equal(hard.nlos, (snr < 10).astype(int))
    np.testing.assert_array_equal(soft.nlos, (snr < 10).astype(int))  # 0.6 >= threshold
    assert (plain.nlos == 0).all() and np.isnan(plain.extra["nlos_prob"]).all()
    assert soft.extra["nlos_prob"][15] == pytest.approx(0.6)
    np.testing.assert_allclose(hard.xyz_world_m[:15], plain.xyz_world_m[:15])


def test_missing_detector_features_raise_a_clear_error():
    cal = make_calibration()

    class Det(SnrDetector):
        feature_names = ["snr_db", "cir_peak", "rssi_dbm"]

    rd = readings([0.0, 0.2], [5.0, 5.0], features={"snr_db": np.array([1.0, 2.0])})
    with pytest.raises(ValueError, match="'cir_peak', 'rssi_dbm'"):
        track_tags(rd, cal, nlos=Det())


def test_gating_rejects_gross_outliers_and_restarts_when_stuck():
    cal = make_calibration()
    t = np.arange(30) * 0.2
    r = np.full(30, 5.0)
    r[10] = 50.0
    r[20:] = 9.0  # the tag really is elsewhere from here on
    cfg = UwbTrackerConfig(gate_probability=0.9999, max_consecutive_gated=3)
    tracks, rep = track_tags_with_report(readings(t, r), cal, cfg)
    assert tracks.extra["used"][10] == 0
    assert rep.n_gated >= 3 and rep.n_tracks_started == 2
    ranges = np.linalg.norm(tracks.xyz_world_m - cal.anchor.position_m, axis=1)
    assert abs(ranges[11] - 5.0) < 0.1 and abs(ranges[-1] - 9.0) < 0.1


def test_heavy_tailed_update_resists_outliers_and_leaves_clean_readings_alone():
    # NLoS-like readings the detector misses (range +1.5 m, angles 15 degrees off, 15 %):
    # Huber's weight cuts the filtered error; on clean readings it changes little
    cal = make_calibration()
    rng = np.random.default_rng(5)
    rd, truth = walk_readings(cal, rng, n_tags=2, duration_s=60.0, p_nlos=0.15)
    gauss = track_tags(rd, cal, UwbTrackerConfig())
    robust = track_tags(rd, cal, UwbTrackerConfig(robust_probability=0.95))
    assert rmse_xy(robust, truth) < 0.9 * rmse_xy(gauss, truth)
    clean, truth_c = walk_readings(cal, np.random.default_rng(6), n_tags=2, duration_s=60.0)
    g, r = track_tags(clean, cal, UwbTrackerConfig()), track_tags(
        clean, cal, UwbTrackerConfig(robust_probability=0.95))
    assert rmse_xy(r, truth_c) < 1.1 * rmse_xy(g, truth_c)
    with pytest.raises(ValueError, match="robust_probability"):
        UwbTrackerConfig(robust_probability=1.0)


def test_the_calibrations_nlos_range_bias_is_subtracted_from_nlos_readings():
    # every reading NLoS with a 0.8 m excess range: the calibration's bias brings the
    # track 0.8 m nearer; a config value overrides it
    cal = make_calibration()
    n = 40
    t = np.arange(n) * 0.2
    rd = readings(t, np.full(n, 5.8), features={"snr_db": np.full(n, 5.0)})
    biased = cal.with_(ukf=UkfNoise(R_los=R_LOS, R_nlos=R_NLOS, nlos_range_bias_m=0.8))

    def last_range(c: Calibration, cfg: UwbTrackerConfig) -> float:
        tr = track_tags(rd, c, cfg, SnrDetector())
        return float(np.linalg.norm(tr.xyz_world_m[-1] - c.anchor.position_m))

    with_bias = last_range(biased, UwbTrackerConfig())
    without = last_range(cal, UwbTrackerConfig())
    assert abs((without - with_bias) - 0.8) < 0.1
    assert last_range(biased, UwbTrackerConfig(nlos_range_bias_m=0.0)) == pytest.approx(
        without, abs=1e-9)


# --------------------------------------------------------------------------- robustness


def test_reader_rejects_garbage_rows(tmp_path):
    head = "t_s,tag_id,range_m,azimuth_deg,elevation_deg\n"
    cases = {
        "text_range.csv": head + "0.0,a,5.0,0,0\n0.2,a,abc,0,0\n",
        "negative.csv": head + "0.0,a,5.0,0,0\n0.2,a,-3.0,0,0\n",
        "no_time.csv": head + "0.0,a,5.0,0,0\n,a,5.0,0,0\n",
        "short_row.csv": head + "0.0,a,5.0\n",
        "nlos_label.csv": head.strip() + ",nlos\n0.0,a,5.0,0,0,7\n",
    }
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        with pytest.raises(InputFileError) as e:
            UwbReadings.from_csv(p)
        assert name in str(e.value)
    # inf range and empty angles are readable: a failed round and a range-only reading
    p = tmp_path / "ok.csv"
    p.write_text(head + "0.0,a,5.0,10,-3\n0.2,a,inf,0,0\n0.4,a,5.1,,\n0.6,a,1e300,0,0\n")
    rd = UwbReadings.from_csv(p)
    tracks, rep = track_tags_with_report(rd, make_calibration())
    assert rep.n_failed == 1 and rep.n_range_only == 1 and rep.n_implausible_range == 1
    assert np.isfinite(tracks.xyz_world_m).all()
    back = TagTracks.from_csv(tracks.to_csv(tmp_path / "tag_tracks.csv"))
    np.testing.assert_allclose(back.xyz_world_m, tracks.xyz_world_m, atol=1e-4)
    np.testing.assert_array_equal(back.extra["used"], tracks.extra["used"])


def test_adversarial_inputs_do_not_crash():
    cal = make_calibration()
    n = 40
    rng = np.random.default_rng(9)
    t = np.sort(rng.uniform(0, 8, n))
    t[5] = t[4]  # a duplicate time
    t[7] = np.nan
    t[8] = np.inf
    r = rng.uniform(2, 8, n)
    r[[10, 11]] = [np.nan, 1e9]
    r[12] = 0.0  # at the anchor
    r[13] = 1e-12
    r[14] = -1.0
    r[15] = 150.0
    az = rng.uniform(-np.pi, np.pi, n)
    az[[16, 17]] = [np.inf, 1e6]
    el = rng.uniform(-0.5, 0.5, n)
    el[[18, 19]] = [np.nan, 5.0]
    tags = np.array(["x", "y"] * (n // 2), dtype=object)
    feats = {"snr_db": rng.normal(15, 10, n)}
    feats["snr_db"][[20, 21]] = [np.nan, np.inf]
    rd = UwbReadings(t_s=t, tag_id=tags, range_m=r, azimuth_rad=az, elevation_rad=el,
                     features=feats)
    for cfg in (UwbTrackerConfig(), UwbTrackerConfig(nlos_mode="soft", gate_probability=0.999),
                UwbTrackerConfig(sigma_mode="propagate", alpha=0.1, kappa=-1.0)):
        tracks, rep = track_tags_with_report(rd, cal, cfg, SnrDetector(0.7))
        assert rep.n_invalid_time == 2 and len(tracks) == n - 2 - rep.n_duplicates
        live = tracks.extra["segment"] >= 0
        assert live.all()
        assert np.isfinite(tracks.xyz_world_m).all() and np.isfinite(tracks.cov_xy_m2).all()
        assert (np.linalg.eigvalsh(tracks.cov_xy_m2)[:, 0] > 0).all()
    # a single reading, an empty log, a tag with failed rounds only
    one = track_tags(readings([1.0], [4.0]), cal)
    assert len(one) == 1 and np.isfinite(one.xyz_world_m).all()
    empty = track_tags(readings([], []), cal)
    assert len(empty) == 0 and "used" in empty.extra
    dead_log = readings([0.0, 0.2, 0.4], [np.nan, np.inf, np.nan], tag="d")
    dead, rep = track_tags_with_report(dead_log, cal)
    assert len(dead) == 0 and rep.n_failed == 3 and rep.n_without_track == 3
    dead = track_tags(dead_log, cal, UwbTrackerConfig(keep_stateless_rows=True))
    assert len(dead) == 3 and (dead.extra["used"] == 0).all()
    assert np.isnan(dead.xyz_world_m).all() and (dead.extra["segment"] == -1).all()
    # huge and negative time steps between tags sorted out
    far = track_tags(readings([-1e9, 0.0, 1e9], [5.0, 5.0, 5.0]), cal)
    assert np.isfinite(far.xyz_world_m).all() and list(far.extra["segment"]) == [0, 1, 2]


def test_config_validation_and_raw_inversion_is_exact_without_noise():
    with pytest.raises(ValueError):
        UwbTrackerConfig(nlos_mode="maybe")
    with pytest.raises(ValueError):
        UwbTrackerConfig(max_silence_s=0.0)
    with pytest.raises(ValueError):
        UwbTrackerConfig(gate_probability=1.0)
    cal = make_calibration(clock_offset_s=-2.0, yaw=0.5)
    p = np.array([[4.0, 1.0, 1.0], [6.0, -2.0, 1.2], [3.0, 3.0, 0.9]])
    pol = cal.anchor.world_to_polar(p)
    rd = UwbReadings(t_s=[2.0, 1.0, 3.0], tag_id=["a", "b", "a"], range_m=pol[:, 0],
                     azimuth_rad=pol[:, 1], elevation_rad=pol[:, 2])
    raw = raw_inversion(rd, cal)
    np.testing.assert_allclose(raw.t_s, [-1.0, 0.0, 1.0])
    np.testing.assert_allclose(raw.xyz_world_m, p[[1, 0, 2]], atol=1e-12)
    assert (raw.extra["used"] == 1).all()


def test_adaptive_noise_restores_consistency_and_never_shrinks_r():
    """Readings noisier than R: the fixed filter is overconfident (NIS far above the
    chi-square median), the adaptive one scales R up until it is about consistent. With R
    already conservative, adaptation hardly changes anything (the scale never goes below
    1, so it only briefly leaves it)."""
    from optincam.io.calibration import UkfNoise

    cal = make_calibration()
    rng = np.random.default_rng(11)
    rd, truth = walk_readings(cal, rng, n_tags=2, duration_s=60.0)
    noisy = UwbReadings(t_s=rd.t_s, tag_id=rd.tag_id,
                        range_m=rd.range_m + rng.normal(0, 0.25, len(rd)),
                        azimuth_rad=rd.azimuth_rad + rng.normal(0, math.radians(9), len(rd)),
                        elevation_rad=rd.elevation_rad)
    fixed = track_tags(noisy, cal, UwbTrackerConfig(smoother="none"))
    adapt = track_tags(noisy, cal, UwbTrackerConfig(smoother="none", adaptive_noise=True))
    med = np.nanmedian
    assert med(fixed.extra["nis"]) > 4 * 2.366
    assert med(adapt.extra["nis"][len(adapt) // 2:]) < 2.0 * 2.366

    def nees(tr):
        e = tr.xyz_world_m[:, :2] - truth[tr.extra["reading_index"], :2]
        return np.einsum("ni,nij,nj->n", e, np.linalg.inv(tr.cov_xy_m2), e)

    assert med(nees(adapt)) < 0.5 * med(nees(fixed))
    # conservative R (readings quieter than R): identical to the fixed filter
    loose = cal.with_(ukf=UkfNoise(R_los=tuple(4 * np.array(R_LOS)), R_nlos=R_NLOS))
    a = track_tags(rd, loose, UwbTrackerConfig(adaptive_noise=True))
    b = track_tags(rd, loose)
    assert med(b.extra["nis"]) < 2.366
    assert np.median(np.abs(a.xyz_world_m - b.xyz_world_m)) < 0.01
    ratio = np.trace(a.cov_xy_m2, axis1=1, axis2=2) / np.trace(b.cov_xy_m2, axis1=1, axis2=2)
    assert np.median(ratio) < 1.1 and (ratio > 1 - 1e-6).mean() > 0.95


def test_a_duplicate_row_follows_its_own_reading_where_another_tag_shares_the_time():
    cal = make_calibration()
    t = np.arange(10) * 0.2
    both = UwbReadings.concat([readings(t, np.full(10, 5.0), tag="a"),
                               readings(t, np.full(10, 6.0), tag="b")])
    messy = UwbReadings.concat([both, both.select(np.array([3]))])  # a's 4th reading again
    out = track_tags(messy, cal, UwbTrackerConfig(keep_stateless_rows=True))
    i = int(np.flatnonzero(~out.has_state)[0])
    assert out.tag_id[i] == "a" and out.tag_id[i - 1] == "a" and out.t_s[i - 1] == out.t_s[i]
    assert len(out) == 21 and (~out.has_state).sum() == 1


def test_a_late_reading_online_gets_a_row_without_a_state():
    cal = make_calibration()
    rd, _ = walk_readings(cal, np.random.default_rng(4), n_tags=2, duration_s=6.0)
    rd = rd.sorted_by_time()
    tracker = TagTracker(cal, UwbTrackerConfig(keep_stateless_rows=True))
    first = tracker.update(rd.select(slice(0, 20)))
    late = tracker.update(UwbReadings.concat([rd.select([3]), rd.select(slice(20, 25))]))
    assert tracker.report.n_late == 1 and len(late) == 6
    row = np.flatnonzero(late.extra["reading_index"] == 0)[0]
    assert not late.has_state[row] and late.extra["used"][row] == 0
    assert late.t_s[row] == rd.t_s[3] and late.has_state.sum() == 5
    assert first.has_state.all()
