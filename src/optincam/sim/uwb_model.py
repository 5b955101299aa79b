"""The UWB anchor's view of the tags: reading times, LoS/NLoS, noisy polar measurements
and signal-quality features.

A reading is non-line-of-sight (NLoS) when the straight anchor-tag segment passes through
at least ``block_chord_m`` of some body: bodies are stacked vertical cylinders (hips
below the waist, the torso up to the shoulders, the head above). The
carrier's own body counts: a tag in the right trouser pocket is blocked when the
carrier's body is between it and the anchor, i.e. the anchor is to the carrier's left.

Measurement model, per reading (angles in the anchor's local frame):

* LoS: range + small bias + Gaussian noise; azimuth and elevation + Gaussian noise, which
  grows outside the antenna's field of view (+-60 degrees by default).
* NLoS: range + a positive, heavy-tailed excess delay (``min + Gamma``) + noise; angle
  errors of tens of degrees, and with some probability an outlier drawn uniformly over the
  field of view.
* Failed rounds (range and angles empty) and range-only readings (angles empty), both more
  likely in NLoS.
* Features ``snr_db``, ``rssi_dbm``, ``fp_power_dbm`` and ``cir_peak`` from a path-loss
  model: the first-path power drops by 7-13 dB in NLoS, less when a body only grazes the
  path, and also falls with range; multipath fading and a per-tag transmit-power offset
  blur the picture, so NLoS is predictable from them, but not perfectly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from optincam.geometry.anchor import AnchorPose
from optincam.io.calibration import UkfNoise
from optincam.io.tables import UwbReadings
from optincam.sim.crowd import Bodies, CrowdTrajectory, pocket_positions

__all__ = ["UwbSimParams", "UwbSimResult", "body_chords", "reading_times", "simulate_uwb",
           "true_ukf_noise"]


@dataclass(frozen=True)
class UwbSimParams:
    """Parameters of the simulated UWB anchor.

    Attributes:
        rate_hz: Readings per second per tag.
        jitter_s: Standard deviation of each reading's time around its slot.
        los_range_sigma_m: LoS range noise.
        los_range_bias_m: LoS range bias.
        los_azimuth_sigma_deg: LoS azimuth noise inside the field of view.
        los_elevation_sigma_deg: LoS elevation noise inside the field of view.
        fov_azimuth_deg: Half-width of the azimuth field of view.
        fov_elevation_deg: Half-width of the elevation field of view.
        fov_growth_per_10deg: Outside the field of view the angle noise is multiplied by
            ``1 + fov_growth_per_10deg * excess / 10 deg``.
        nlos_bias_min_m: Smallest NLoS range excess.
        nlos_bias_shape: Gamma shape of the NLoS range excess above the minimum.
        nlos_bias_scale_m: Gamma scale of the NLoS range excess above the minimum.
        nlos_range_sigma_m: NLoS range noise on top of the excess.
        nlos_azimuth_sigma_deg: NLoS azimuth error (Gaussian part).
        nlos_elevation_sigma_deg: NLoS elevation error (Gaussian part).
        nlos_outlier_prob: Probability that an NLoS reading's angles are uniform over the
            field of view.
        fail_prob_los: Probability of a failed round in LoS (grows beyond 6 m).
        fail_prob_nlos: Probability of a failed round in NLoS.
        range_only_prob_los: Probability of a range-only reading in LoS (much higher
            outside the field of view).
        range_only_prob_nlos: Probability of a range-only reading in NLoS.
        block_chord_m: Path length through a body that makes a reading NLoS.
        graze_margin_m: Bodies within this of the path (but not blocking it) attenuate the
            first path a little (features only; the reading stays LoS).
        tx_power_sigma_db: Spread of the per-tag transmit-power offsets.
        fading_sigma_db: Multipath fading of the first-path power.
        offset_sd_m: Per-axis sd of a slowly varying ground-plane offset of each tag's
            measured position (an Ornstein-Uhlenbeck process per tag: multipath and a
            worn tag's position on the body, the ~0.3 m a real tag keeps off its carrier
            for seconds). Default 0: none (and no random draws for it).
        offset_tau_s: Its correlation time. Default 10 s.
    """

    rate_hz: float = 5.0
    jitter_s: float = 0.008
    los_range_sigma_m: float = 0.04
    los_range_bias_m: float = 0.03
    los_azimuth_sigma_deg: float = 2.5
    los_elevation_sigma_deg: float = 3.0
    fov_azimuth_deg: float = 60.0
    fov_elevation_deg: float = 60.0
    fov_growth_per_10deg: float = 2.0
    nlos_bias_min_m: float = 0.15
    nlos_bias_shape: float = 1.6
    nlos_bias_scale_m: float = 0.3
    nlos_range_sigma_m: float = 0.10
    nlos_azimuth_sigma_deg: float = 20.0
    nlos_elevation_sigma_deg: float = 15.0
    nlos_outlier_prob: float = 0.08
    fail_prob_los: float = 0.02
    fail_prob_nlos: float = 0.12
    range_only_prob_los: float = 0.02
    range_only_prob_nlos: float = 0.08
    block_chord_m: float = 0.05
    graze_margin_m: float = 0.08
    tx_power_sigma_db: float = 1.0
    fading_sigma_db: float = 2.0
    offset_sd_m: float = 0.0
    offset_tau_s: float = 10.0


def true_ukf_noise(p: UwbSimParams) -> UkfNoise:
    """The UKF observation noise that matches the simulator: second moments of the
    measurement errors about the truth (bias included), per LoS/NLoS, inside the field of
    view. For NLoS angles the outliers are counted with a typical true angle of a third of
    the field of view."""
    r_los = p.los_range_sigma_m**2 + p.los_range_bias_m**2
    mean_b = p.nlos_bias_min_m + p.nlos_bias_shape * p.nlos_bias_scale_m
    var_b = p.nlos_bias_shape * p.nlos_bias_scale_m**2
    r_nlos = mean_b**2 + var_b + p.nlos_range_sigma_m**2

    def nlos_angle(sigma_deg: float, fov_deg: float) -> float:
        f = math.radians(fov_deg)
        out = f * f / 3.0 + (f / 3.0) ** 2
        return (1 - p.nlos_outlier_prob) * math.radians(sigma_deg) ** 2 + \
            p.nlos_outlier_prob * out

    return UkfNoise(
        R_los=(r_los, math.radians(p.los_azimuth_sigma_deg) ** 2,
               math.radians(p.los_elevation_sigma_deg) ** 2),
        R_nlos=(r_nlos, nlos_angle(p.nlos_azimuth_sigma_deg, p.fov_azimuth_deg),
                nlos_angle(p.nlos_elevation_sigma_deg, p.fov_elevation_deg)),
    )


def _cylinder_chords(A: np.ndarray, T: np.ndarray, xy_m: np.ndarray, fwd: np.ndarray,
                     right: np.ndarray, a: np.ndarray, b: np.ndarray, z_lo: np.ndarray,
                     z_hi: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Chords of segments A-T (N) through elliptic cylinders (N, P) spanning [z_lo, z_hi]."""
    p0 = A[:2] - xy_m  # (N, P, 2)
    d = (T[:, :2] - A[:2])[:, None, :]  # (N, 1, 2)
    q0 = np.stack([(p0 * right).sum(-1) / a, (p0 * fwd).sum(-1) / b], -1)
    dq = np.stack([(d * right).sum(-1) / a, (d * fwd).sum(-1) / b], -1)
    qa = (dq * dq).sum(-1)
    qb = 2.0 * (q0 * dq).sum(-1)
    qc = (q0 * q0).sum(-1) - 1.0
    disc = qb * qb - 4 * qa * qc
    hit = (disc > 0) & (qa > 1e-12) & ok
    sq = np.sqrt(np.where(hit, disc, 0.0))
    qa_safe = np.where(qa > 1e-12, qa, 1.0)
    lo = np.maximum(0.0, (-qb - sq) / (2 * qa_safe))
    hi = np.minimum(1.0, (-qb + sq) / (2 * qa_safe))
    # The part of the segment between the two heights.
    dz = (T[:, 2] - A[2])[:, None]
    dz_safe = np.where(np.abs(dz) > 1e-12, dz, 1.0)
    s_lo = (z_lo[None, :] - A[2]) / dz_safe
    s_hi = (z_hi[None, :] - A[2]) / dz_safe
    flat = np.abs(dz) <= 1e-12
    lo = np.where(flat, lo, np.maximum(lo, np.minimum(s_lo, s_hi)))
    hi = np.where(flat, hi, np.minimum(hi, np.maximum(s_lo, s_hi)))
    inside_flat = (A[2] >= z_lo[None, :]) & (A[2] <= z_hi[None, :])
    hit &= ~flat | inside_flat
    length = np.linalg.norm(T - A, axis=1)[:, None]
    return np.where(hit, np.maximum(hi - lo, 0.0) * length, 0.0)


def body_chords(anchor_m: np.ndarray, tag_m: np.ndarray, xy_m: np.ndarray,
                heading_rad: np.ndarray, bodies: Bodies, present: np.ndarray,
                inflate_m: float = 0.0) -> np.ndarray:
    """Length of the anchor-tag segment inside each body.

    A body is three stacked vertical cylinders (see :class:`Bodies`): hips and legs (hip
    width by depth) up to the waist, the torso (shoulder width by depth) up to the
    shoulders, head and neck (a circle of the head width) up to the top of the head.

    Args:
        anchor_m: (3,) anchor position.
        tag_m: (N, 3) tag positions.
        xy_m: (N, P, 2) body centres.
        heading_rad: (N, P) headings.
        bodies: The P people.
        present: (N, P) bool; absent people block nothing.
        inflate_m: Grow every body by this much (for "near the path" tests).

    Returns:
        (N, P) chord lengths in metres (0 where the segment misses the body).
    """
    A = np.asarray(anchor_m, float)
    T = np.asarray(tag_m, float)
    fwd = np.stack([np.cos(heading_rad), np.sin(heading_rad)], -1)
    right = np.stack([np.sin(heading_rad), -np.cos(heading_rad)], -1)
    b = bodies.body_depth_m / 2 + inflate_m
    zero = np.zeros_like(bodies.height_m)
    legs = _cylinder_chords(A, T, xy_m, fwd, right, bodies.hip_width_m / 2 + inflate_m, b,
                            zero, bodies.waist_height_m, present)
    torso = _cylinder_chords(A, T, xy_m, fwd, right, bodies.body_width_m / 2 + inflate_m, b,
                             bodies.waist_height_m, bodies.shoulder_height_m, present)
    r_head = bodies.head_width_m / 2 + inflate_m
    head = _cylinder_chords(A, T, xy_m, fwd, right, r_head, r_head, bodies.shoulder_height_m,
                            bodies.height_m + inflate_m, present)
    return legs + torso + head


def reading_times(rng: np.random.Generator, n_tags: int, duration_s: float,
                  p: UwbSimParams) -> tuple[np.ndarray, np.ndarray]:
    """Reading times on the camera clock, per tag at ``rate_hz`` with independent phases
    and jitter, within ``[0, duration_s)``.

    Returns:
        ``(t_s, tag_index)``: (N,) times sorted, and (N,) tag index of each reading.
    """
    period = 1.0 / p.rate_hz
    n_slots = int(math.ceil(duration_s / period)) + 1
    phase = rng.uniform(0.0, period, n_tags)
    jitter = np.clip(rng.normal(0.0, p.jitter_s, (n_tags, n_slots)), -0.3 * period,
                     0.3 * period)
    t = phase[:, None] + period * np.arange(n_slots)[None, :] + jitter
    tag = np.broadcast_to(np.arange(n_tags)[:, None], t.shape)
    keep = (t >= 0.0) & (t < duration_s)
    t, tag = t[keep], tag[keep]
    order = np.lexsort((tag, t))
    return t[order], tag[order]


@dataclass(frozen=True)
class UwbSimResult:
    """Simulated readings and their truth.

    Attributes:
        readings: The UWB readings (UWB clock: camera time minus the clock offset).
        t_camera_s: (N,) reading times on the camera clock.
        tag_xyz_m: (N, 3) true tag positions at the reading times.
        polar_true: (N, 3) true ``(range_m, azimuth_rad, elevation_rad)``.
        chord_m: (N,) total path length through bodies.
    """

    readings: UwbReadings
    t_camera_s: np.ndarray
    tag_xyz_m: np.ndarray
    polar_true: np.ndarray
    chord_m: np.ndarray


def _tag_offsets(t: np.ndarray, k: np.ndarray, p: UwbSimParams, rng: np.random.Generator
                 ) -> np.ndarray:
    """(n, 3) per-reading offsets (x, y; z = 0): an Ornstein-Uhlenbeck process per tag
    over its reading times (``offset_sd_m`` per axis, ``offset_tau_s``)."""
    out = np.zeros((len(t), 3))
    for tag in np.unique(k):
        idx = np.flatnonzero(k == tag)
        idx = idx[np.argsort(t[idx], kind="stable")]
        out[idx, :2] = ou_process(t[idx], p.offset_sd_m, p.offset_tau_s, rng)
    return out


def ou_process(t_s: np.ndarray, sd: float, tau_s: float, rng: np.random.Generator,
               dims: int = 2) -> np.ndarray:
    """A stationary Ornstein-Uhlenbeck process sampled at increasing times.

    Args:
        t_s: (n,) increasing sample times.
        sd: Stationary standard deviation per component.
        tau_s: Correlation time.
        rng: Random generator (one ``(n, dims)`` standard-normal draw).
        dims: Components.

    Returns:
        (n, dims) samples.
    """
    t = np.asarray(t_s, float)
    z = rng.standard_normal((len(t), dims))
    out = np.zeros((len(t), dims))
    if len(t) == 0:
        return out
    a = np.exp(-np.diff(t, prepend=t[0]) / tau_s)
    out[0] = sd * z[0]
    for j in range(1, len(t)):
        out[j] = a[j] * out[j - 1] + sd * np.sqrt(1.0 - a[j] ** 2) * z[j]
    return out


def simulate_uwb(anchor: AnchorPose, crowd: CrowdTrajectory, bodies: Bodies,
                 carriers: np.ndarray, tag_ids: list[str], duration_s: float,
                 clock_offset_s: float, p: UwbSimParams, rng: np.random.Generator,
                 ) -> UwbSimResult:
    """Simulate the anchor's readings of the tags carried by ``carriers``.

    Args:
        anchor: The true anchor pose.
        crowd: The people's trajectories.
        bodies: The people.
        carriers: (K,) index of the person carrying each tag.
        tag_ids: The K tag ids.
        duration_s: Length of the recording.
        clock_offset_s: ``t_camera = t_uwb + clock_offset_s``.
        p: The UWB model.
        rng: Random generator.

    Returns:
        Readings (sorted by time) with their truth.
    """
    carriers = np.asarray(carriers, np.int64)
    t, k = reading_times(rng, len(carriers), duration_s, p)
    n = len(t)
    st = crowd.sample(t)
    # The pocket of the carrier of each reading's tag.
    pockets = pocket_positions(st["xy_m"], st["heading_rad"], st["bob_m"], bodies, carriers)
    tag_xyz = pockets[np.arange(n), k]
    carrier_present = st["present"][np.arange(n), carriers[k]]

    chords = body_chords(anchor.position_m, tag_xyz, st["xy_m"], st["heading_rad"], bodies,
                         st["present"])
    chord = chords.sum(1)
    near = body_chords(anchor.position_m, tag_xyz, st["xy_m"], st["heading_rad"], bodies,
                       st["present"], inflate_m=p.graze_margin_m).sum(1)
    nlos = chord > p.block_chord_m
    graze = ~nlos & (near > p.block_chord_m)

    polar = anchor.world_to_polar(tag_xyz)
    if p.offset_sd_m > 0:  # the measurements see the tag off by a correlated offset
        polar_meas = anchor.world_to_polar(tag_xyz + _tag_offsets(t, k, p, rng))
    else:
        polar_meas = polar
    r, az, el = polar_meas[:, 0], polar_meas[:, 1], polar_meas[:, 2]
    fov_a, fov_e = math.radians(p.fov_azimuth_deg), math.radians(p.fov_elevation_deg)
    excess = np.maximum(np.abs(az) - fov_a, 0.0) + np.maximum(np.abs(el) - fov_e, 0.0)
    growth = 1.0 + p.fov_growth_per_10deg * np.degrees(excess) / 10.0

    z = rng.standard_normal((n, 3))
    u = rng.random((n, 6))
    gam = rng.gamma(p.nlos_bias_shape, p.nlos_bias_scale_m, n)
    feat_z = rng.standard_normal((n, 5))
    tx_off = rng.normal(0.0, p.tx_power_sigma_db, len(carriers))[k]

    # ---- polar measurements
    rng_los = r + p.los_range_bias_m + p.los_range_sigma_m * z[:, 0]
    rng_nlos = r + p.nlos_bias_min_m + gam + p.nlos_range_sigma_m * z[:, 0]
    az_los = az + math.radians(p.los_azimuth_sigma_deg) * growth * z[:, 1]
    el_los = el + math.radians(p.los_elevation_sigma_deg) * growth * z[:, 2]
    az_nlos = az + math.radians(p.nlos_azimuth_sigma_deg) * np.sqrt(growth) * z[:, 1]
    el_nlos = el + math.radians(p.nlos_elevation_sigma_deg) * np.sqrt(growth) * z[:, 2]
    outlier = nlos & (u[:, 0] < p.nlos_outlier_prob)
    az_nlos = np.where(outlier, fov_a * (2 * u[:, 1] - 1), az_nlos)
    el_nlos = np.where(outlier, fov_e * (2 * u[:, 2] - 1), el_nlos)
    range_m = np.maximum(np.where(nlos, rng_nlos, rng_los), 0.05)
    az_m = np.where(nlos, az_nlos, az_los)
    el_m = np.where(nlos, el_nlos, el_los)
    az_m = (az_m + np.pi) % (2 * np.pi) - np.pi
    el_m = np.clip(el_m, -np.pi / 2, np.pi / 2)

    p_fail = np.where(nlos, p.fail_prob_nlos,
                      p.fail_prob_los + 0.02 * np.maximum(r - 6.0, 0.0) / 4.0)
    failed = (u[:, 3] < p_fail) | ~carrier_present
    p_ro = np.where(nlos, p.range_only_prob_nlos, p.range_only_prob_los)
    p_ro = np.minimum(p_ro + 0.25 * np.minimum(np.degrees(excess) / 10.0, 2.0), 0.9)
    range_only = ~failed & (u[:, 4] < p_ro)
    range_m = np.where(failed, np.nan, range_m)
    az_m = np.where(failed | range_only, np.nan, az_m)
    el_m = np.where(failed | range_only, np.nan, el_m)

    # ---- signal-quality features
    severity = np.where(nlos, 7.0 + 6.0 * u[:, 5] + 4.0 * np.clip(chord - 0.3, 0.0, 0.5),
                        np.where(graze, 1.5 + 3.5 * u[:, 5], 0.0))
    path_loss = 20.0 * np.log10(np.maximum(r, 0.3))
    far = 0.6 * np.maximum(r - 5.0, 0.0) + 0.15 * np.degrees(excess)
    fading = p.fading_sigma_db * feat_z[:, 0]
    p0 = -58.0 + tx_off
    fp = p0 - path_loss - severity - far + fading + 1.0 * feat_z[:, 1]
    rssi = p0 - path_loss + 2.5 - 0.35 * severity + 0.3 * fading + 1.2 * feat_z[:, 2]
    rssi = np.maximum(rssi, fp + 0.5)  # total power is never below the first path
    snr = fp + 100.0 + 1.5 * feat_z[:, 3]
    cir_peak = 10.0 ** ((rssi + 112.0 + 1.5 * feat_z[:, 4]) / 20.0)
    features = {
        "snr_db": np.where(failed, np.nan, snr),
        "rssi_dbm": np.where(failed, np.nan, rssi),
        "fp_power_dbm": np.where(failed, np.nan, fp),
        "cir_peak": np.where(failed, np.nan, cir_peak),
    }
    tag_arr = np.asarray(tag_ids, dtype=object)[k]
    readings = UwbReadings(t_s=t - clock_offset_s, tag_id=tag_arr, range_m=range_m,
                           azimuth_rad=az_m, elevation_rad=el_m,
                           nlos_true=nlos.astype(float), features=features)
    return UwbSimResult(readings=readings, t_camera_s=t, tag_xyz_m=tag_xyz, polar_true=polar,
                        chord_m=chord)
