"""Madgwick's held magnetometer sample (estimators/madgwick.py, ``mag_hold_s``;
docs/attitude_filters.md, "slow magnetometer") expires: once the last field sample is older
than ``mag_hold_s`` the filter runs the paper's IMU-only gradient (eq. 25-26, 34 without the
field terms) until a new sample comes.

Why a heading *error* and not a gyro bias shows it: the held sample is turned with the
(bias-corrected) gyro, as the estimate is, so with a biased gyro the held field stays consistent
with the drifting estimate and pulls nothing either way. A heading error left when the samples
stop is different: with an exact gyro the held sample stays the true field, and a hold that
never expired would keep pulling the heading onto it at up to the gradient's speed 2 beta
(4.7 deg/s); the IMU-only gradient turns about a horizontal earth axis only and leaves it.
"""

from __future__ import annotations

import math

import numpy as np
from helpers_attitude import heading_error, rotated, sinusoid_attitude, synth_imu, tilt_error

from estimators import madgwick as mw

DT = 0.01
STATIC_EULER = np.radians([10.0, -5.0, 40.0])
GYRO_SIGMA = math.sqrt(1e-5)  # thesis R_g
ACCEL_SIGMA = math.sqrt(0.004)  # thesis R_a
MAG_SIGMA = 0.005
STOP = 100  # the first sample without a field reading (t = 1 s)


def _expected_imu_only(f, g, a, dt):
    """The module's own step with no field, from the filter's current state."""
    return mw.madgwick_step(f.params, tuple(f.q_magnetic), tuple(f.gyro_bias_b), tuple(g), tuple(a), None, dt, None)


def test_after_mag_hold_s_every_step_is_the_imu_only_step():
    # GIVEN a slowly turning vehicle with thesis noise, the default parameters (bias learning
    # on, hold 0.25 s) and a field reading on every sample until t = 1 s, none after
    t = np.arange(0.0, 2.0, DT)
    q = sinusoid_attitude(t, np.radians([10.0, 8.0, 30.0]), (0.2, 0.15, 0.05), STATIC_EULER)
    imu = synth_imu(t, q, rng=np.random.default_rng(21), gyro_noise=GYRO_SIGMA, accel_noise=ACCEL_SIGMA,
                    mag_noise=MAG_SIGMA)
    p = mw.MadgwickParams()
    f = mw.MadgwickFilter(p, q0=q[0])
    n_hold = round(p.mag_hold_s / DT)  # 25 samples of held field after the last reading
    same = []
    for k in range(1, len(t)):
        exp_q, exp_b, _ = _expected_imu_only(f, imu.gyro_b[k], imu.accel_b[k], imu.dt[k])
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k] if k < STOP else None, imu.dt[k])
        same.append(np.array_equal(f.q_magnetic, exp_q) and np.array_equal(f.gyro_bias_b, exp_b))
    same = np.array([False] + same)  # index = sample
    # THEN while the held sample is younger than mag_hold_s it is fused (not the IMU-only
    # step; one sample of slack at the boundary, where the age sum meets 0.25 s in rounding) ...
    assert not same[STOP:STOP + n_hold - 1].any()
    # ... and from then on every step is the IMU-only step bit for bit
    assert same[STOP + n_hold + 1:].all()
    assert f.counters["heading_stale"] == 0  # all within MAG_STALE_S: nothing else changed


def test_heading_is_left_where_it_was_once_the_hold_expires():
    # GIVEN a static vehicle, exact readings, a 20 deg heading error at start, no bias learning
    # (zeta = 0: a bias learnt from the heading pull would turn the heading afterwards) and the
    # field for 1 s only: the heading is still ~17 deg off when the samples stop
    t = np.arange(0.0, 4.0, DT)
    q = sinusoid_attitude(t, offset_rad=STATIC_EULER)
    imu = synth_imu(t, q)
    p = mw.MadgwickParams(zeta=0.0)
    f = mw.MadgwickFilter(p, q0=rotated(q[0], np.radians([0.0, 0.0, 20.0])))
    yaw = np.empty(len(t))
    tilt = np.empty(len(t))
    yaw[0], tilt[0] = heading_error(f.q_nb, q[0]), tilt_error(f.q_nb, q[0])
    for k in range(1, len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k] if k < STOP else None, imu.dt[k])
        yaw[k], tilt[k] = heading_error(f.q_nb, q[k]), tilt_error(f.q_nb, q[k])
    yaw = np.degrees(np.abs(yaw))
    n_hold = round(p.mag_hold_s / DT)
    expired = STOP + n_hold + 1
    assert yaw[STOP - 1] > 15.0
    # THEN during the hold the heading is still pulled (the held sample is the same field, so
    # at the same speed: at least half of what it fell in the 0.25 s before the stop) ...
    assert yaw[STOP - 1] - yaw[expired - 2] > 0.5 * (yaw[STOP - 1 - n_hold] - yaw[STOP - 1])
    # ... and after it the heading stays: the IMU-only gradient turns about a horizontal earth
    # axis, which moves ZYX yaw only through the attitude's own tilt, by at most the tilt it
    # corrects (the MARG transient's < 4 deg) times tan(11 deg) (roll 10, pitch -5): 0.8 deg.
    # A held sample still fused would take > 5 deg of the 16 in these 2.75 s
    assert np.degrees(tilt[expired]) < 4.0
    assert np.abs(yaw[expired:] - yaw[expired]).max() < 1.0
    # the tilt, which the IMU-only gradient does observe, is brought back (< 0.1 deg)
    assert np.degrees(tilt[-1]) < 0.1
