"""Madgwick MARG filter (estimators/madgwick.py) against the paper's dynamics, the independent
``ahrs`` package, and the shared bad-input policy.

The normalised gradient step moves q at speed beta on the unit sphere, i.e. the attitude at no
more than 2 beta rad/s (docs/attitude_filters.md, "Madgwick"): a 30 deg error cannot fall faster
than 30 deg - 2 beta t, and at convergence it chatters within one step, 2 beta dt.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_attitude import (
    FORLI_DIP_RAD,
    heading_error,
    rotated,
    sinusoid_attitude,
    synth_imu,
    tilt_error,
)

from estimators import madgwick as mw
from estimators.base import MAX_DT_S, BadTimeStep
from quadsitl.frames import GRAVITY, mag_field_ned, quat_angle

STATIC_EULER = np.radians([10.0, -5.0, 40.0])
GYRO_SIGMA = math.sqrt(1e-5)  # thesis R_g
ACCEL_SIGMA = math.sqrt(0.004)  # thesis R_a
MAG_SIGMA = 0.005
NO_GATE = dict(mag_norm_tol=math.inf, mag_dip_tol_rad=math.inf)

# ahrs works in a z-up world: accelerometer +g up, field reference [bx, 0, bz] with x north,
# i.e. earth NWU / body FLU. Both are ours turned 180 deg about x: T = diag(1, -1, -1) on
# vectors, (w, x, y, z) -> (w, x, -y, -z) on quaternions.
T_VEC = np.array([1.0, -1.0, -1.0])
T_Q = np.array([1.0, 1.0, -1.0, -1.0])


def test_beta_follows_eq_3_12_and_params_are_validated():
    assert mw.MadgwickParams(gyro_error_rad_s=0.1).beta_eff == pytest.approx(math.sqrt(0.75) * 0.1)
    assert mw.MadgwickParams(beta=0.2).beta_eff == 0.2
    assert mw.MadgwickParams().beta_eff == pytest.approx(0.041)  # the paper's MARG optimum
    with pytest.raises(ValueError, match=r"zeta must be in \[0, 100\], got -0.1"):
        mw.MadgwickParams(zeta=-0.1)
    with pytest.raises(ValueError, match="mag_norm_tol"):
        mw.MadgwickParams(mag_norm_tol=0.0)
    with pytest.raises(ValueError, match="use_gps_accel"):
        mw.MadgwickParams(use_gps_accel=1)


def _ahrs_history(p, imu, q0, with_mag=True):
    """ahrs' Madgwick in its own frames, mapped back to NED/FRD. The ``ahrs`` package is in the
    ``test`` extra: without it the comparison fails (until session 12 it skipped, which would
    have hidden the strongest independent check of our Madgwick behind a broken install)."""
    import ahrs.filters as ahrs_filters
    ah = ahrs_filters.Madgwick(frequency=1.0 / imu.dt[0], gain=p.beta_eff)
    q = np.asarray(q0) * T_Q
    out = np.empty((len(imu.dt), 4))
    for k in range(len(imu.dt)):
        if with_mag:
            q = ah.updateMARG(q, imu.gyro_b[k] * T_VEC, imu.accel_b[k] * T_VEC, imu.mag_b[k] * T_VEC, dt=imu.dt[k])
        else:
            q = ah.updateIMU(q, imu.gyro_b[k] * T_VEC, imu.accel_b[k] * T_VEC, dt=imu.dt[k])
        q = np.array(q, dtype=float)  # ahrs returns its Quaternion class, whose * is the product
        out[k] = q * T_Q
    return out * np.sign(out[:, :1])


@pytest.mark.parametrize("with_mag", [True, False])
def test_same_history_as_the_ahrs_package(with_mag):
    # GIVEN noisy rotating data (non-zero gyro: ahrs skips the whole update on an exactly zero
    # rate), the same beta, zero declination (ahrs references magnetic north) and no gate
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 8.0, 0.01)
    q = sinusoid_attitude(t, np.radians([20.0, 15.0, 60.0]), (0.3, 0.2, 0.05), np.radians([0, 0, 30]))
    imu = synth_imu(
        t, q, mag_n=mag_field_ned(1.0, FORLI_DIP_RAD, 0.0), rng=rng,
        gyro_noise=GYRO_SIGMA, accel_noise=ACCEL_SIGMA, mag_noise=MAG_SIGMA,
    )  # fmt: skip
    # zeta = 0: the ahrs package's Madgwick has no gyro-bias compensation (eqs. 47-48)
    p = mw.MadgwickParams(mag_declination_rad=0.0, zeta=0.0, **NO_GATE)
    q0 = rotated(q[0], np.radians([5.0, -4.0, 10.0]))
    mag = imu.mag_b if with_mag else None
    ours = mw.batch(p, imu.gyro_b, imu.accel_b, mag, imu.dt, q0=q0)
    theirs = _ahrs_history(p, imu, q0, with_mag)
    # THEN the same algorithm gives the same history to rounding (different summation order)
    assert np.max(np.abs(ours - theirs)) < 1e-12


def test_converges_from_30_deg_no_faster_than_2_beta():
    # zeta = 0: the 2 beta bound is the gradient step's alone; the bias feedback (default zeta)
    # adds an integral path that the bound does not cover
    p = mw.MadgwickParams(zeta=0.0)
    t = np.arange(0.0, 15.0, 0.02)
    q = sinusoid_attitude(t, offset_rad=STATIC_EULER)
    imu = synth_imu(t, q)
    rate = 2.0 * p.beta_eff  # rad/s, the largest attitude change per second of the gradient step
    for axis in ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]):
        axis = np.array(axis) / np.linalg.norm(axis)
        qe = mw.batch(p, imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt, q0=rotated(q[0], np.radians(30.0) * axis))
        err = quat_angle(qe, q)
        # never faster than the 2 beta rate (one step of slack)
        assert np.all(err >= math.radians(30.0) - rate * (t + 0.02) - 1e-9)
        # 30 deg at 4.7 deg/s takes 6.4 s; the gradient is not always aligned with the error,
        # allow 1.5x: by 9.6 s below 1 deg, and from then on within the chatter 2 beta dt
        assert np.max(err[t > 1.5 * math.radians(30.0) / rate]) < math.radians(1.0)
        assert np.max(err[t > 12.0]) < rate * 0.02


def test_follows_rotation_with_thesis_noise():
    # GIVEN roll 20 deg / 0.3 Hz, pitch 15 deg / 0.2 Hz, yaw 60 deg / 0.05 Hz, 250 Hz, all sensors
    # at the IMU rate (as in the paper), thesis noise and gyro bias [3, 2, 4] mrad/s
    rng = np.random.default_rng(7)
    t = np.arange(0.0, 25.0, 1 / 250)
    q = sinusoid_attitude(t, np.radians([20.0, 15.0, 60.0]), (0.3, 0.2, 0.05))
    imu = synth_imu(
        t, q, rng=rng, gyro_noise=GYRO_SIGMA, accel_noise=ACCEL_SIGMA, mag_noise=MAG_SIGMA,
        gyro_bias_b=(0.003, 0.002, 0.004),
    )  # fmt: skip
    qe = mw.batch(mw.MadgwickParams(), imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt)
    after = t > 10.0
    # THEN: the bias (< 2 beta) is overpowered by the gradient step, leaving the error where the
    # gradient direction becomes noise: the accelerometer's angle noise, 3 sigma_a / g = 1.1 deg
    # (the magnetometer's 3 * 0.005 = 0.9 deg in heading, plus the dip coupling 1.8x of tilt)
    assert np.degrees(np.max(tilt_error(qe[after], q[after]))) < 1.1
    assert np.degrees(np.max(np.abs(heading_error(qe[after], q[after])))) < 0.9 + 1.8 * 1.1


def test_gyro_bias_drift_compensation_learns_the_bias():
    t = np.arange(0.0, 60.0, 0.01)
    q = sinusoid_attitude(t, np.radians([20.0, 15.0, 60.0]), (0.3, 0.2, 0.05))
    bias = np.array([0.02, -0.01, 0.015])
    imu = synth_imu(t, q, gyro_bias_b=bias)
    f = mw.MadgwickFilter(mw.MadgwickParams(zeta=0.003))
    for k in range(len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k], imu.dt[k])
    # eq. 48 integrates zeta * omega_eps, |omega_eps| <= 2: 0.027 rad/s needs >= 4.5 s; after 60 s
    # (13x that) the residual must be below 10 % of |b|
    assert np.linalg.norm(f.gyro_bias_b - bias) < 0.1 * np.linalg.norm(bias)
    f0 = mw.MadgwickFilter(mw.MadgwickParams(zeta=0.0))
    f0.update(imu.gyro_b[0], imu.accel_b[0], imu.mag_b[0], imu.dt[0])
    f0.update(imu.gyro_b[1], imu.accel_b[1], imu.mag_b[1], imu.dt[1])
    assert np.array_equal(f0.gyro_bias_b, np.zeros(3))  # zeta = 0: off


def test_heading_is_true_north_when_declination_is_set():
    decl = math.radians(10.0)
    t = np.arange(0.0, 20.0, 0.02)
    q = sinusoid_attitude(t, offset_rad=STATIC_EULER)
    imu = synth_imu(t, q, mag_n=mag_field_ned(1.0, FORLI_DIP_RAD, decl))
    # zeta = 0: "chatter only" is the gradient step's 2 beta dt (no bias feedback)
    qe = mw.batch(mw.MadgwickParams(mag_declination_rad=decl, zeta=0.0), imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt)
    assert np.max(quat_angle(qe, q)) < 2 * mw.MadgwickParams().beta_eff * 0.02  # chatter only
    # the magnetic-frame state is the truth turned by -declination about down
    f = mw.MadgwickFilter(mw.MadgwickParams(mag_declination_rad=decl), q0=q[0])
    assert math.degrees(heading_error(f.q_magnetic, q[0])) == pytest.approx(-10.0, abs=1e-9)
    qe0 = mw.batch(mw.MadgwickParams(mag_declination_rad=0.0, zeta=0.0), imu.gyro_b, imu.accel_b, imu.mag_b,
                   imu.dt, q0=q[0])
    # static and noise-free (and zeta = 0, as the first assertion: no bias feedback), the filter
    # ends on the field's heading (10 deg east) to within its chatter 2 beta dt = 2 x 0.041 x
    # 0.02 rad = 0.094 deg; a declination applied as another angle (wrong unit, sign, scale) is
    # degrees off
    chatter = math.degrees(2 * mw.MadgwickParams().beta_eff * 0.02)
    assert math.degrees(heading_error(qe0[-1], q[-1])) == pytest.approx(-10.0, abs=chatter)


def test_gps_acceleration_correction_removes_tilt_error_in_sustained_acceleration():
    # GIVEN a level vehicle accelerating north at 3 m/s^2 for 20 s: apparent vertical 17.0 deg off
    t = np.arange(0.0, 20.0, 0.02)
    q = sinusoid_attitude(t, offset_rad=(0.0, 0.0, 0.3))
    a_n = np.array([3.0, 0.0, 0.0])
    imu = synth_imu(t, q, a_n=a_n)
    ref = np.broadcast_to(a_n, (len(t), 3))
    apparent = math.atan(3.0 / GRAVITY)
    p = mw.MadgwickParams()
    plain = mw.batch(p, imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt, q0=q[0])
    fixed = mw.batch(p, imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt, accel_ref_n=ref, q0=q[0])
    # WITHOUT: the gradient walks to the apparent vertical at <= 2 beta (17 deg in 3.6 s), so after
    # 20 s the tilt error is that of the apparent vertical (within 1 deg: heading coupling)
    assert abs(tilt_error(plain[-1], q[-1]) - apparent) < math.radians(1.0)
    # WITH: the observation is gravity again; only the chatter 2 beta dt is left
    assert np.max(tilt_error(fixed, q)) < 2 * p.beta_eff * 0.02


def test_magnet_near_the_compass_is_gated_and_does_not_flip_roll_pitch():
    # GIVEN a field 5x the earth's added for 10 s while rotating, with thesis noise
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 25.0, 0.01)
    q = sinusoid_attitude(t, np.radians([20.0, 15.0, 60.0]), (0.3, 0.2, 0.05))
    dist = np.zeros((len(t), 3))
    on = (t > 10.0) & (t < 20.0)
    dist[on] = 5.0 * np.array([0.3, -0.8, 0.52]) / np.linalg.norm([0.3, -0.8, 0.52])
    imu = synth_imu(t, q, disturbance_n=dist, rng=rng, gyro_noise=GYRO_SIGMA, accel_noise=ACCEL_SIGMA)
    f = mw.MadgwickFilter(mw.MadgwickParams())
    qe = np.empty((len(t), 4))
    for k in range(len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k], imu.dt[k])
        qe[k] = f.q_nb
    # THEN every disturbed sample is refused (|m| is 4-6x the reference, tolerance 20 %) ...
    assert f.counters["mag_rejected"] == np.count_nonzero(on)
    # ... the tilt stays at the noise bound of the rotation test (1.1 deg) and the heading,
    # on gyro alone for 10 s, drifts by at most sigma_g sqrt(10 s / 100 Hz) ~ 0.01 deg plus that
    assert np.degrees(np.max(tilt_error(qe[t > 5], q[t > 5]))) < 1.1
    assert np.degrees(np.max(np.abs(heading_error(qe[on], q[on])))) < 1.1 * 2
    # while the ungated filter, fed the same data, is pulled far off in roll/pitch (> 5 deg):
    # the gate is what protects it
    qu = mw.batch(mw.MadgwickParams(**NO_GATE), imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt)
    assert np.degrees(np.max(tilt_error(qu[on], q[on]))) > 5.0


def _messy_inputs(rng, n=1500):
    t = np.arange(n) * 0.004
    q = sinusoid_attitude(t, np.radians([20.0, 15.0, 60.0]), (0.3, 0.2, 0.05))
    a_n = np.zeros((n, 3))
    a_n[300:700, 1] = 2.0
    dist = np.zeros((n, 3))
    dist[800:1000] = [0.0, 0.0, 2.0]
    imu = synth_imu(
        t, q, a_n=a_n, disturbance_n=dist, rng=rng, gyro_noise=GYRO_SIGMA, accel_noise=ACCEL_SIGMA, mag_noise=MAG_SIGMA
    )
    g, a, m = imu.gyro_b.copy(), imu.accel_b.copy(), imu.mag_b.copy()
    m[np.arange(n) % 31 != 0] = np.nan
    ref = a_n.copy()
    ref[np.arange(n) % 50 != 0] = np.nan
    g[100, 0] = np.nan
    g[150, 1] = 1e30  # beyond MAX_ABS_SAMPLE: a broken sample, rejected like a non-finite one
    a[200, 2] = np.inf
    a[400:420] = 0.1  # free fall
    m[62] = 0.0
    m[93, 1] = np.nan
    return g, a, m, imu.dt, ref, q


@pytest.mark.parametrize("with_q0", [False, True])
def test_batch_is_identical_to_streaming(with_q0):
    g, a, m, dt, ref, q = _messy_inputs(np.random.default_rng(11))
    q0 = q[0] if with_q0 else None
    p = mw.MadgwickParams(zeta=0.01)
    qb = mw.batch(p, g, a, m, dt, accel_ref_n=ref, q0=q0)
    f = mw.MadgwickFilter(p, q0=q0)
    qs = np.empty_like(qb)
    for k in range(len(dt)):
        mk = None if np.all(np.isnan(m[k])) else m[k]
        rk = None if np.all(np.isnan(ref[k])) else ref[k]
        f.update(g[k], a[k], mk, dt[k], accel_ref_n=rk)
        qs[k] = f.q_nb
    assert np.array_equal(qb, qs)
    c = f.counters
    assert c["nonfinite"] == 4 and c["freefall"] == 20 and c["mag_zero"] == 1
    assert c["mag_rejected"] >= 6  # the 2x vertical disturbance spans 6-7 field samples


def test_batch_runs_matches_streaming():
    rng = np.random.default_rng(5)
    runs = [_messy_inputs(rng) for _ in range(4)]
    g, a, m, dt, ref = (np.stack([r[i] for r in runs]) for i in range(5))
    dt = dt[0]
    p = mw.MadgwickParams(zeta=0.01, gps_accel_average=False)  # batch_runs: per-sample reference only
    with pytest.raises(ValueError, match="gps_accel_average"):
        mw.batch_runs(mw.MadgwickParams(), g, a, m, dt, accel_ref_n=ref)
    for q0 in (None, runs[0][5][0]):
        qr = mw.batch_runs(p, g, a, m, dt, accel_ref_n=ref, q0=q0)
        for i in range(4):
            qs = mw.batch(p, g[i], a[i], m[i], dt, accel_ref_n=ref[i], q0=q0)
            assert np.max(np.abs(qr[i] - qs)) < 1e-12
    # without a magnetometer at all: IMU-only steps
    qr = mw.batch_runs(p, g, a, None, dt, q0=runs[0][5][0])
    qs = mw.batch(p, g[2], a[2], None, dt, q0=runs[0][5][0])
    assert np.max(np.abs(qr[2] - qs)) < 1e-12


def test_bad_inputs_follow_the_shared_policy():
    f = mw.MadgwickFilter(mw.MadgwickParams(mag_declination_rad=0.0))
    acc = np.array([0.0, 0.0, -GRAVITY])
    mag = mag_field_ned(1.0, FORLI_DIP_RAD, 0.0)
    f.update(np.zeros(3), acc, mag, 0.01)
    q_aligned = f.q_nb
    assert quat_angle(q_aligned, [1, 0, 0, 0]) < 1e-7
    for bad_dt in (0.0, -0.01, MAX_DT_S * 1.01, math.inf):
        with pytest.raises(BadTimeStep):
            f.update(np.zeros(3), acc, mag, bad_dt)
    f.update([math.nan, 0, 0], acc, mag, 0.01)
    f.update(np.zeros(3), acc, [0, -math.inf, 0], 0.01)
    assert f.counters["nonfinite"] == 2
    assert np.array_equal(f.q_nb, q_aligned)
    f.update([0.0, 0.0, 0.1], [0.0, 0.1, 0.0], mag, 0.01)  # free fall: gyro only, no field either
    assert f.counters["freefall"] == 1
    assert quat_angle(f.q_nb, q_aligned) == pytest.approx(0.001, rel=1e-6)
    f.update(np.zeros(3), acc, np.zeros(3), 0.01)
    assert f.counters["mag_zero"] == 1
    for _ in range(5):
        f.update([1e300, -1e300, 1e300], [1e300, 1e300, -1e300], [1e300, 0, 0], MAX_DT_S)
    assert np.all(np.isfinite(f.q_nb)) and np.all(np.isfinite(f.gyro_bias_b))
    assert f.covariance is None


def test_gate_takes_a_persistent_norm_change_with_the_earth_dip_as_the_new_reference():
    # GIVEN the field read 1.38x too strong (raw hard-iron reading, as the core passes it until
    # its calibrator starts) for 5 s, then the true norm with the same direction (calibrated),
    # a slow rotation, 100 Hz, every sample with a field reading;
    # THEN the gate refuses the changed norm (38 % > 20 % tolerance) while the dip agrees for
    # exactly common.MAG_REREF_S (2 s = 200 samples, +-1 for the step the streak starts on)
    # and then fuses again; before 2026-12 it refused every later sample (the reference was
    # the first, raw, sample) and the heading ran on the gyro alone.
    from estimators.common import MAG_REREF_S

    t = np.arange(0.0, 15.0, 0.01)
    q = sinusoid_attitude(t, np.radians([10.0, 8.0, 30.0]), (0.2, 0.15, 0.05))
    # thesis noise: on ideal data the normalised gradient (eq. 34) of a ~1e-16 error is rounding
    # and streaming / vectorised runs part after ~3 s, so noise keeps the comparison meaningful
    imu = synth_imu(t, q, rng=np.random.default_rng(11), gyro_noise=GYRO_SIGMA, accel_noise=ACCEL_SIGMA,
                    mag_noise=MAG_SIGMA)
    mag = imu.mag_b.copy()
    mag[t < 5.0] *= 1.38
    f = mw.MadgwickFilter(mw.MadgwickParams(mag_hold_s=0.0))
    for k in range(len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], mag[k], imu.dt[k])
    assert abs(f.counters["mag_rejected"] - MAG_REREF_S / 0.01) <= 1, f.counters
    # the vectorised gate of batch_runs makes the same decisions
    p = mw.MadgwickParams(mag_hold_s=0.0)
    one = mw.batch(p, imu.gyro_b, imu.accel_b, mag, imu.dt)
    runs = mw.batch_runs(p, imu.gyro_b[None], imu.accel_b[None], mag[None], imu.dt)
    assert np.max(np.abs(runs[0] - one)) < 1e-9
