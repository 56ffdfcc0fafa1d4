"""Alignment without a magnetometer, and a compass that comes up late (all four filters).

Policy (estimators.common.ALIGN_MAG_WAIT_S, docs/attitude_filters.md "Common policies"): DCM and
Madgwick align the tilt on the first accelerometer sample; Suh and Ferrarese wait up to
ALIGN_MAG_WAIT_S for a field sample, then align the tilt on the accelerometer with heading 0.
A first field sample later than ALIGN_MAG_WAIT_S after the alignment turns the heading onto it
and keeps the tilt (no re-alignment on one accelerometer sample, which in flight reads thrust).
Found on a real log without compass data (erle_pxf_Loiter_RTL.bin): Suh and Ferrarese never
started and answered the identity for the whole flight.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimators import dcm, ferrarese, madgwick, suh
from estimators.common import ALIGN_MAG_WAIT_S, heading_turn
from helpers_attitude import heading_error, sinusoid_attitude, synth_imu, tilt_error

FILTERS = {
    "dcm": lambda: dcm.DcmFilter(),
    "madgwick": lambda: madgwick.MadgwickFilter(),
    "suh": lambda: suh.SuhFilter(),
    "ferrarese": lambda: ferrarese.FerrareseFilter(),
}
DT = 0.004  # s, 250 Hz
T_MAG = 6.0  # s, the first magnetometer sample of the late-compass case
PULSE = (T_MAG - 0.1, T_MAG + 0.1)  # s, a 3 m/s^2 north acceleration around it
A_PULSE = 3.0  # m/s^2: the accelerometer's tilt then is atan(3 / 9.81) = 17 deg off gravity
YAW0 = math.radians(70.0)  # true heading about which the vehicle yaws (the filters start at 0)


def _flight(seed: int, t_mag: float):
    t = np.arange(0.0, 12.0, DT)
    q = sinusoid_attitude(t, amp_rad=(math.radians(10), math.radians(5), math.radians(20)),
                          freq_hz=(0.2, 0.13, 0.05), offset_rad=(0.0, 0.0, YAW0))
    a_n = np.zeros((len(t), 3))
    a_n[(t >= PULSE[0]) & (t < PULSE[1]), 0] = A_PULSE
    imu = synth_imu(t, q, a_n=a_n, rng=np.random.default_rng(seed), gyro_noise=0.003, accel_noise=0.02,
                    mag_noise=0.002)
    has_mag = (t >= t_mag) & (np.arange(len(t)) % 31 == 0)  # 8 Hz from t_mag
    return t, q, imu, has_mag


def _run(f, imu, has_mag):
    out = np.empty((len(imu.t_s), 4))
    for k in range(len(imu.t_s)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k] if has_mag[k] else None, DT)
        out[k] = f.q_nb
    return out


@pytest.mark.parametrize("name", list(FILTERS))
def test_runs_without_compass_and_turns_heading_onto_a_late_one(name):
    t, q, imu, has_mag = _flight(3, T_MAG)
    f = FILTERS[name]()
    est = _run(f, imu, has_mag)
    tilt = np.degrees(tilt_error(est, q))
    head = np.degrees(np.abs(heading_error(est, q)))
    c = f.counters
    if name in ("suh", "ferrarese"):
        # waited ALIGN_MAG_WAIT_S of usable samples, then aligned once without a compass
        assert c["unaligned"] == pytest.approx(ALIGN_MAG_WAIT_S / DT, abs=1)
        assert c["aligned_without_mag"] == 1
    # tilt without a compass, from the alignment to the pulse: the gyro is exact but for
    # 0.003 rad/s of noise and the accelerometer reads gravity (noise 0.02 m/s^2 = 0.12 deg per
    # sample): 1 deg is several times what noise gives; a wrong axis or sign gives ~10 deg
    flying = (t > ALIGN_MAG_WAIT_S + 0.5) & (t < PULSE[0])
    assert tilt[flying].max() < 1.0, (name, tilt[flying].max())
    # the heading is unknown before the compass: the filters start at 0 against a true 50-90
    assert head[(t > 2.0) & (t < T_MAG)].min() > 30.0
    k_mag = int(np.argmax(has_mag))
    assert c["heading_late"] == 1
    # right after the first field sample: the heading is the reading's through the estimate's
    # own tilt, error at most tilt * tan(dip) (1.78 at 60.7 deg) plus the reading's noise
    # (0.002 on a unit field: 0.25 deg on its 0.49 horizontal part)
    bound = tilt[k_mag - 1] * math.tan(math.radians(60.7)) + 0.5
    assert head[k_mag] < bound, (name, head[k_mag], bound)
    # and the tilt is kept: a re-alignment on that sample's accelerometer would put it ~17 deg off
    # (the 3 m/s^2 pulse); what the filters' own gains let the pulse do in its 0.2 s stays under
    # half of that
    snap = math.degrees(math.atan(A_PULSE / 9.80665))
    assert tilt[k_mag] < 0.5 * snap and tilt[k_mag] - tilt[k_mag - 1] < 0.5, (name, tilt[k_mag - 1], tilt[k_mag])
    # and the heading holds afterwards with the compass (2 deg: the tilt bound times tan(dip))
    assert head[t > T_MAG + 2.0].max() < 2.0, (name, head[t > T_MAG + 2.0].max())


@pytest.mark.parametrize("name", ["suh", "ferrarese"])
def test_compass_inside_the_wait_aligns_by_triad(name):
    # a compass slower than the IMU but inside ALIGN_MAG_WAIT_S: the TRIAD start, as before
    t, q, imu, has_mag = _flight(4, 0.5)
    f = FILTERS[name]()
    est = _run(f, imu, has_mag)
    c = f.counters
    assert c["aligned_without_mag"] == 0 and c["heading_late"] == 0
    assert c["unaligned"] == int(np.argmax(has_mag))
    # the TRIAD heading from one sample: the field's noise 0.002 on its 0.49 horizontal part
    # (0.23 deg, 1 sigma) and the accelerometer's 0.02 m/s^2 / g = 0.12 deg of tilt times
    # tan(dip) = 1.78 (0.21 deg): 0.31 deg combined, 3 sigma = 0.94; the filter then averages
    # it down. Measured max after 1 s: 0.35 Suh, 0.30 Ferrarese here, at most 0.82 (Ferrarese,
    # just after the alignment) on seeds 10-19
    assert np.degrees(np.abs(heading_error(est, q)))[t > 1.0].max() < 1.0


def test_heading_turn_matches_scipy():
    rng = np.random.default_rng(11)
    ref = np.array([math.cos(math.radians(60.7)) * math.cos(0.3), math.cos(math.radians(60.7)) * math.sin(0.3),
                    math.sin(math.radians(60.7))])
    for _ in range(50):
        r = Rotation.random(random_state=rng)
        m = rng.normal(size=3)
        x, y, z, w = r.as_quat()
        turn = heading_turn((w, x, y, z), m, ref)
        # the turned attitude puts the reading's horizontal part on the reference's
        h = (Rotation.from_euler("z", turn) * r).apply(m)
        assert abs(math.atan2(h[1], h[0]) - math.atan2(ref[1], ref[0])) < 1e-9
        assert -math.pi < turn <= math.pi
    # a reading along the vertical has no heading: None, and no turn
    assert heading_turn((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0)) is None


GPS_PARAMS = {
    "dcm": lambda: dcm.DcmFilter(dcm.DcmParams(use_gps_accel=True, gps_accel_average=False)),
    "madgwick": lambda: madgwick.MadgwickFilter(madgwick.MadgwickParams(use_gps_accel=True, gps_accel_average=False)),
    "suh": lambda: suh.SuhFilter(suh.SuhParams(use_gps_accel=True, gps_accel_average=False)),
    "ferrarese": lambda: ferrarese.FerrareseFilter(ferrarese.FerrareseParams(use_gps_accel=True,
                                                                             gps_accel_average=False)),
}


@pytest.mark.parametrize("name", list(GPS_PARAMS))
def test_no_gps_acceleration_while_the_heading_is_unknown(name):
    # an earth-frame (NED) acceleration can be turned into body axes only through the heading:
    # without a compass the filters' heading is 0 against a true 50-90 deg, so the GPS
    # acceleration would be applied 50-90 deg off. Until the first field sample it is ignored:
    # the run equals the run without it bit for bit; afterwards it is used (the runs differ)
    t, q, imu, has_mag = _flight(5, T_MAG)
    a_n = np.zeros((len(t), 3))
    a_n[(t >= 3.0) & (t < 3.5), 0] = A_PULSE  # what a GPS would report, any value will do
    with_ref, without = GPS_PARAMS[name](), GPS_PARAMS[name]()
    k_mag = int(np.argmax(has_mag))
    out_a, out_b = np.empty((len(t), 4)), np.empty((len(t), 4))
    for k in range(len(t)):
        m = imu.mag_b[k] if has_mag[k] else None
        with_ref.update(imu.gyro_b[k], imu.accel_b[k], m, DT, a_n[k] if k < k_mag else a_n[k] + [1.0, 0.0, 0.0])
        without.update(imu.gyro_b[k], imu.accel_b[k], m, DT)
        out_a[k], out_b[k] = with_ref.q_nb, without.q_nb
    assert np.array_equal(out_a[:k_mag], out_b[:k_mag])
    assert not np.array_equal(out_a[k_mag + 1:], out_b[k_mag + 1:])


@pytest.mark.parametrize("name", ["suh", "ferrarese"])
def test_no_vertical_gyro_bias_learning_without_a_compass(name):
    # Without a heading reference the gyro bias about the earth's vertical is observed only
    # through its weak coupling into the tilt, which kinematic accelerations swamp: Suh's and
    # Ferrarese's bias states then wander (found on erle_pxf_Loiter_RTL.bin: Ferrarese's heading
    # ran off by 150 deg in 60 s and its pitch by 5 deg). Until a field sample comes, the
    # vertical part of each update's bias correction is dropped (DCM's and Madgwick's
    # accelerometer corrections have none by construction). 60 s of +-12 deg attitude, 2 m/s^2
    # horizontal accelerations, a horizontal gyro bias: the bias estimate's error along the earth
    # vertical stays below 0.05 rad/s (measured 0.025-0.028: horizontal corrections made at one
    # tilt have a vertical part at another); without the rule, measured 0.08 (Ferrarese) and
    # 0.25 rad/s (Suh).
    t = np.arange(0.0, 60.0, DT)
    q = sinusoid_attitude(t, amp_rad=(math.radians(12), math.radians(10), math.radians(30)), freq_hz=(0.11, 0.07, 0.03))
    a_n = np.column_stack([2.0 * np.sin(2 * np.pi * 0.05 * t), 2.0 * np.cos(2 * np.pi * 0.04 * t), np.zeros_like(t)])
    bias = np.array([0.004, -0.003, 0.0])
    imu = synth_imu(t, q, a_n=a_n, rng=np.random.default_rng(2), gyro_noise=0.003, accel_noise=0.05, gyro_bias_b=bias)
    f = FILTERS[name]()
    worst = 0.0
    for k in range(len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], None, DT)
        if f.aligned:
            r_nb = Rotation.from_quat(np.roll(q[k], -1)).as_matrix()
            worst = max(worst, abs((r_nb @ (f.gyro_bias_b - bias))[2]))
    assert f.counters["aligned_without_mag"] == 1
    assert worst < 0.05, (name, worst)


@pytest.mark.parametrize("delay_s", [0.0, 0.3], ids=["on-time", "delayed"])
@pytest.mark.parametrize("name", ["dcm", "madgwick", "suh", "ferrarese"])
def test_heading_turn_is_a_change_of_earth_frame(name, delay_s):
    # Equivariance: a filter turned about the vertical by d in the middle of a GPS interval, and
    # fed from then on the GPS accelerations turned by d (the same world in a frame turned by d),
    # must give the unturned filter's attitude turned by d, to rounding. It fails if a turn drops
    # a correction held between fixes (DCM's omega_P, zeroed before session 8) or leaves an
    # earth-frame integral of the averaged GPS window (ra_sum, the delayed window's history) in
    # the old frame. No compass: the earth field would not be turned with the world.
    from estimators.common import yaw_turned

    t = np.arange(0.0, 20.0, DT)
    q = sinusoid_attitude(t, amp_rad=(math.radians(10), math.radians(8), math.radians(30)),
                          freq_hz=(0.13, 0.09, 0.05), offset_rad=(0.0, 0.0, 0.7))
    a_n = np.column_stack([2.5 * np.sin(2 * np.pi * 0.11 * t), 2.0 * np.cos(2 * np.pi * 0.07 * t), np.zeros_like(t)])
    imu = synth_imu(t, q, a_n=a_n, rng=np.random.default_rng(9), gyro_noise=0.003, accel_noise=0.05)
    fix = np.arange(len(t)) % 50 == 0  # 5 Hz GPS accelerations, exact
    k_turn, d = int(np.argmin(np.abs(t - 9.33))), 0.6  # mid-interval (fixes every 0.2 s)
    kw = dict(use_gps_accel=True, gps_accel_average=True, gps_delay_s=delay_s)
    make = {"dcm": lambda: dcm.DcmFilter(dcm.DcmParams(**kw), q0=q[0]),
            "madgwick": lambda: madgwick.MadgwickFilter(madgwick.MadgwickParams(**kw), q0=q[0]),
            "suh": lambda: suh.SuhFilter(suh.SuhParams(**kw), q0=q[0]),
            "ferrarese": lambda: ferrarese.FerrareseFilter(ferrarese.FerrareseParams(**kw), q0=q[0])}[name]
    a, b = make(), make()
    c, s = math.cos(d), math.sin(d)
    worst = 0.0
    for k in range(len(t)):
        ref = a_n[k] if fix[k] and k > 0 else None
        a.update(imu.gyro_b[k], imu.accel_b[k], None, DT, ref)
        if k == k_turn:
            b.turn_heading(d)
        ref_b = None if ref is None else (np.array([c * ref[0] - s * ref[1], s * ref[0] + c * ref[1], ref[2]])
                                          if k > k_turn else ref)
        b.update(imu.gyro_b[k], imu.accel_b[k], None, DT, ref_b)
        if k > k_turn:
            qa = np.array(yaw_turned(a.q_nb, d))
            qb = b.q_nb
            worst = max(worst, min(np.abs(qa - qb).max(), np.abs(qa + qb).max()))
    # to rounding: 1e-6 in the quaternion. Measured below 1e-9 but for Madgwick, 5e-7 (its
    # normalised gradient step amplifies rounding where the gradient is small); the two
    # mistakes above give 1.5e-4 (DCM's omega_P zeroed) to 2.5e-2 (Madgwick's window unturned)
    assert worst < 1e-6, (name, delay_s, worst)


@pytest.mark.parametrize("name", ["suh", "ferrarese"])
def test_the_dropped_bias_direction_is_the_earth_vertical(name):
    # The rule above, step by step: with the heading unknown, each update's gyro-bias change has
    # no part along the estimated earth down axis in body axes (R_nb' e_down), at tilts of
    # 20-30 deg where that axis is far from body z, and with a vertical bias present (a test with
    # a zero vertical bias cannot tell body z from the earth's vertical). The axis used is the
    # predicted attitude's, one gyro step from the one read here: |db . d| / |db| below 0.01
    # (measured 4e-4 and 4e-5; body z or the transposed matrix: 0.5-0.95).
    t = np.arange(0.0, 20.0, DT)
    q = sinusoid_attitude(t, amp_rad=(math.radians(5), math.radians(5), math.radians(30)), freq_hz=(0.11, 0.07, 0.03),
                          offset_rad=(math.radians(20), math.radians(-18), 0.0))
    a_n = np.column_stack([2.0 * np.sin(2 * np.pi * 0.05 * t), 2.0 * np.cos(2 * np.pi * 0.04 * t), np.zeros_like(t)])
    imu = synth_imu(t, q, a_n=a_n, rng=np.random.default_rng(4), gyro_noise=0.003, accel_noise=0.05,
                    gyro_bias_b=(0.004, -0.003, 0.01))
    f = FILTERS[name]()
    worst, n = 0.0, 0
    for k in range(len(t)):
        b0, q0 = f.gyro_bias_b, f.q_nb
        f.update(imu.gyro_b[k], imu.accel_b[k], None, DT)
        db = f.gyro_bias_b - b0
        if f.counters["aligned_without_mag"] and k > 0 and np.linalg.norm(db) > 1e-12:
            d = Rotation.from_quat(np.roll(q0, -1)).as_matrix()[2]  # R_nb's third row: down in body
            worst = max(worst, abs(db @ d) / np.linalg.norm(db))
            n += 1
    assert n > 1000 and worst < 0.01, (name, n, worst)


@pytest.mark.parametrize("name", list(FILTERS))
def test_a_compass_that_drops_out_makes_the_heading_unknown_until_it_returns(name):
    # compass on from the start, off from 4 s to 20 s, on again. MAG_STALE_S after the last
    # field sample the heading counts as unknown: a GPS acceleration given only then (12-12.5 s)
    # is not used, so the run equals the run without it bit for bit. The first sample back turns
    # the heading onto it: its error right after is at most the tilt error times tan(dip) plus
    # the reading's noise (0.5 deg), as for a late compass, after a gyro-only drift
    t = np.arange(0.0, 26.0, DT)
    q = sinusoid_attitude(t, amp_rad=(math.radians(10), math.radians(5), math.radians(20)),
                          freq_hz=(0.2, 0.13, 0.05), offset_rad=(0.0, 0.0, YAW0))
    imu = synth_imu(t, q, rng=np.random.default_rng(6), gyro_noise=0.003, accel_noise=0.02, mag_noise=0.002,
                    gyro_bias_b=(0.0, 0.0, 0.01))  # a vertical bias the gyro-only heading drifts by
    has_mag = ((t < 4.0) | (t >= 20.0)) & (np.arange(len(t)) % 31 == 0)
    ref_on = (t >= 12.0) & (t < 12.5)
    with_ref, without = GPS_PARAMS[name](), GPS_PARAMS[name]()
    out_a, out_b = np.empty((len(t), 4)), np.empty((len(t), 4))
    for k in range(len(t)):
        m = imu.mag_b[k] if has_mag[k] else None
        with_ref.update(imu.gyro_b[k], imu.accel_b[k], m, DT, (1.0, 0.5, 0.0) if ref_on[k] else None)
        without.update(imu.gyro_b[k], imu.accel_b[k], m, DT)
        out_a[k], out_b[k] = with_ref.q_nb, without.q_nb
    c = without.counters
    assert c["heading_stale"] == 1 and c["heading_late"] == 1, c
    assert np.array_equal(out_a, out_b)
    k_back = int(np.argmax(has_mag & (t >= 20.0)))
    tilt = np.degrees(tilt_error(out_b, q))
    head = np.degrees(np.abs(heading_error(out_b, q)))
    # (the 16 s on the gyro alone drifted 2-6 deg for DCM, Madgwick, Ferrarese; Suh had learnt
    # the 0.01 rad/s vertical bias in the first 4 s and drifted 0.4)
    assert head[k_back] < tilt[k_back - 1] * math.tan(math.radians(60.7)) + 0.5, (name, head[k_back - 1], head[k_back])


@pytest.mark.parametrize("name", list(FILTERS))
def test_a_compass_that_stops_after_the_alignment_goes_stale(name):
    # one field sample only, the first (the TRIAD alignment): it counts as the last one used
    t = np.arange(0.0, 8.0, DT)
    q = sinusoid_attitude(t, amp_rad=(0.1, 0.1, 0.0), freq_hz=(0.2, 0.13, 0.0), offset_rad=(0.0, 0.0, YAW0))
    imu = synth_imu(t, q, rng=np.random.default_rng(8), gyro_noise=0.003, accel_noise=0.02, mag_noise=0.002)
    f = FILTERS[name]()
    for k in range(len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k] if k == 0 else None, DT)
    assert f.counters["heading_stale"] == 1
