"""Ferrarese's TRIAD-measurement EKF (estimators.ferrarese) on synthetic data from its own small
generator (the same sensor model as tests/test_suh.py: exact gyro integration,
``y_a = R_nb' (a_n - g_n) + b_a + v_a``, ``y_m = R_nb' m_n + v_m``)."""

from __future__ import annotations


import math

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.spatial.transform import Rotation

from estimators.base import BadTimeStep
from estimators.ferrarese import (
    NOISE_SCALE,
    FerrareseFilter,
    FerrareseParams,
    batch,
    discrete_noise,
    f_state,
    jacobian,
    transition,
    triad_measurement,
    yaw_tangent,
)
from estimators.triad import triad_quat
from quadsitl import frames as F

from helpers_kalman import north_burst, run, simulate, static_start

SEED = 2014
P_DEF = FerrareseParams()
M_N = F.mag_field_ned(1.0, P_DEF.mag_inclination_rad, P_DEF.mag_declination_rad)
FIELD = 0.47  # gauss
BIAS_G = np.array([0.003, 0.002, 0.004])  # rad/s, thesis section 3.1.5






def test_params_validation_names_field_range_and_value():
    with pytest.raises(ValueError, match=r"q_att.*\(0, 1e\+09\].*0"):
        FerrareseParams(q_att=0.0)
    with pytest.raises(ValueError, match=r"init_att_std.*\(0, 1e\+09\].*1e\+300"):
        FerrareseParams(init_att_std=1e300)  # was an OverflowError at the filter's construction
    with pytest.raises(ValueError, match=r"triad_min_sin.*\(0, 1\)"):
        FerrareseParams(triad_min_sin=1.5)
    with pytest.raises(TypeError):
        FerrareseParams(q3=1.0)
    th = FerrareseParams.thesis()
    assert (th.q_att, th.q_gyro_bias) == (0.0005, 4e-6)  # thesis Monte Carlo values
    assert th == P_DEF  # ... and the defaults (issue 3)
    # the scale: the thesis's q1 over the gyro noise density 0.25 R_g T_s; R and P0 carry it
    assert NOISE_SCALE == pytest.approx(P_DEF.q_att / (0.25 * 1e-5 * 0.004))
    assert P_DEF.meas_var == pytest.approx(0.1 * NOISE_SCALE)
    assert P_DEF.init_att_std**2 == pytest.approx(0.05**2 * NOISE_SCALE)


def test_gains_are_invariant_under_a_common_scale_of_q_r_p0():
    # K = M (M + R)^-1 and the Joseph update are homogeneous of degree 0 / 1 in (Q, R, P0):
    # scaling all three by c leaves every estimate unchanged (to rounding) and scales the
    # covariance by c. This is what lets the thesis's q1, q2 be the defaults with R and P0 on
    # their scale. A flight with tumbling, compass at 8 Hz and a biased gyro exercises the
    # compass update, the tilt pseudo-measurement and the bias states.
    dt = 0.004
    n = int(20 / dt)
    t = np.arange(n) * dt
    rates = np.column_stack([0.3 * np.sin(0.7 * t), 0.2 * np.cos(0.5 * t), 0.4 * np.sin(0.3 * t)])
    rng = np.random.default_rng(SEED + 11)
    q, gyro, accel, mag = simulate(rates, F.quat_from_euler(0.1, -0.1, 0.5), dt, rng, gyro_var=1e-5,
                                   accel_var=0.004, mag_std=0.002, mag_every=31)
    gyro = gyro + BIAS_G
    c = 1e-3
    p = FerrareseParams(meas_var_yaw=0.02 * NOISE_SCALE)
    pc = FerrareseParams(q_att=c * p.q_att, q_gyro_bias=c * p.q_gyro_bias, meas_var=c * p.meas_var,
                         meas_var_yaw=c * p.meas_var_yaw, init_att_std=math.sqrt(c) * p.init_att_std,
                         init_gyro_bias_std=math.sqrt(c) * p.init_gyro_bias_std)
    f, fc = FerrareseFilter(p, q0=q[0]), FerrareseFilter(pc, q0=q[0])
    a, ac = run(f, gyro, accel, mag, dt), run(fc, gyro, accel, mag, dt)
    np.testing.assert_allclose(ac, a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(fc.gyro_bias_b, f.gyro_bias_b, rtol=0, atol=1e-11)
    np.testing.assert_allclose(fc.covariance, c * f.covariance, rtol=1e-6, atol=0)
    # and the filter did work here: the bias is learnt (so the check is not on a frozen state)
    assert np.abs(f.gyro_bias_b - BIAS_G).max() < 0.5 * np.abs(BIAS_G).max()


@pytest.mark.parametrize("seed", range(5))
def test_jacobian_matches_finite_differences(seed):
    # F = df/dx; f is bilinear in (q, b), so central differences are exact up to rounding
    rng = np.random.default_rng(SEED + seed)
    x = np.concatenate([F.quat_normalize(rng.normal(size=4)), rng.normal(0, 0.05, 3)])
    gyro = rng.normal(0, 1.0, 3)
    h = 1e-6
    num = np.column_stack([(f_state(x + h * e, gyro) - f_state(x - h * e, gyro)) / (2 * h) for e in np.eye(7)])
    Fj = jacobian(x[:4], gyro - x[4:])
    np.testing.assert_allclose(Fj, num, atol=1e-9)
    # and f itself is 1/2 q (x) [0, w - b] (the kinematics, eq. 3.30)
    qdot = 0.5 * F.quat_mul(x[:4], np.concatenate([[0.0], gyro - x[4:]]))
    np.testing.assert_allclose(f_state(x, gyro)[:4], qdot, atol=1e-15)
    np.testing.assert_allclose(transition(x[:4], gyro - x[4:], 0.01), np.eye(7) + 0.01 * Fj, atol=1e-15)


def test_discrete_noise_is_the_integral_of_eq_3_26():
    rng = np.random.default_rng(SEED)
    q, rate, dt = F.quat_normalize(rng.normal(size=4)), np.array([1.2, -0.7, 2.0]), 0.05
    qd = np.array([5e-4] * 4 + [4e-6] * 3)
    Fj = jacobian(q, rate)
    Q = np.diag(qd)
    num, _ = quad_vec(lambda t: (np.eye(7) + Fj * t) @ Q @ (np.eye(7) + Fj * t).T, 0.0, dt, epsabs=1e-16)
    np.testing.assert_allclose(discrete_noise(transition(q, rate, dt), dt, qd), num, rtol=1e-10, atol=1e-18)


def test_structured_noise_equals_the_generic_closed_form():
    # the filter adds Q_k using Omega Omega' = |w|^2 I and Xi Xi' = I - q q' (unit q)
    from estimators.ferrarese import _add_discrete_noise

    rng = np.random.default_rng(SEED + 9)
    for _ in range(5):
        q = tuple(F.quat_normalize(rng.normal(size=4)))
        rate, dt = tuple(rng.normal(0, 2, 3)), 0.05
        phi = transition(q, rate, dt)
        M = np.zeros((7, 7))
        _add_discrete_noise(M, phi, q, rate, dt, 5e-4, 4e-6)
        np.testing.assert_allclose(M, discrete_noise(phi, dt, np.array([5e-4] * 4 + [4e-6] * 3)), rtol=1e-12, atol=1e-20)


def test_fast_triad_matches_reference_triad():
    # the unrolled TRIAD against estimators.triad (itself checked against scipy in test_frames)
    rots = Rotation.random(100, random_state=SEED)
    for r in rots:
        R = r.as_matrix()
        f_b = R.T @ (-F.G_N)
        m_b = R.T @ M_N * 0.5
        got = np.array(triad_measurement(-f_b, m_b, (0.0, 0.0, 1.0), tuple(M_N)))
        ref = triad_quat(f_b, m_b, M_N)
        assert min(np.abs(got - ref).max(), np.abs(got + ref).max()) < 1e-12
        assert F.quat_angle(got, r.as_quat(scalar_first=True)) < 1e-7
    with pytest.raises(ValueError, match="parallel"):
        triad_measurement((0, 0, 1.0), (0, 0, 2.0), (0, 0, 1.0), tuple(M_N))


def test_yaw_tangent_is_the_heading_direction():
    q = F.quat_from_euler(0.3, -0.2, 0.5)
    h = 1e-6
    num = (F.quat_from_euler(0.3, -0.2, 0.5 + h) - F.quat_from_euler(0.3, -0.2, 0.5 - h)) / (2 * h)
    # a ZYX yaw change is a rotation about NED down applied on the left: d q / d psi = t / 2
    np.testing.assert_allclose(0.5 * np.array(yaw_tangent(q)), num, atol=1e-9)


# --- behaviour -----------------------------------------------------------------------------------


def test_aligns_by_triad_on_first_accel_and_mag():
    q_true = F.quat_from_euler(0.3, -0.2, 2.0)
    _, gyro, accel, mag = simulate(np.zeros((3, 3)), q_true, 0.01, mag_every=2)
    f = FerrareseFilter()
    f.update(gyro[1], accel[1], None, 0.01)
    assert not f.aligned and f.counters["unaligned"] == 1
    f.update(gyro[0], accel[0], mag[0], 0.01)
    np.testing.assert_allclose(f.q_nb, triad_quat(accel[0], mag[0], M_N), atol=1e-12)


def test_converges_from_30_deg_on_static_data():
    # a 30 deg initial error (half-angle 0.26, so an init_att_std of 0.3 on the gyro-noise scale
    # covers it) with thesis noise; the full TRIAD quaternion is measured every 31st sample and a
    # tilt pseudo-measurement otherwise. On the gyro-noise scale the start is P0 = 0.09 against
    # r = 0.1: the first updates take about half the error, and the error left decays as Q
    # keeps P from collapsing; 5 s are 1250 updates. The steady state is noise-driven and mostly
    # heading: with a calibrated compass (mag_std 0.002 of a 0.47 field) TRIAD's yaw noise is
    # mag_std / (|m| cos(dip)) = 0.5 deg per sample, smoothed by the gain and by the gyro (the
    # bias estimate wanders too, since q2 lets it); a 0.005 compass (1.2 deg per sample) gives
    # excursions just above 1 deg, so it is not used here.
    # THEN after 5 s the error stays below 1 deg.
    dt, q, gyro, accel, mag, q0 = static_start(10.0, SEED, mag_std=0.002)
    f = FerrareseFilter(FerrareseParams(init_att_std=0.3 * math.sqrt(NOISE_SCALE)), q0=q0)
    err = np.degrees(F.quat_angle(run(f, gyro, accel, mag, dt), q))
    assert np.degrees(F.quat_angle(q0, q[0])) > 29.0
    assert err[int(5 / dt):].max() < 1.0


def test_finds_gyro_bias_on_static_data():
    # the TRIAD quaternion measures the full attitude, so all three bias components are
    # observable without motion (unlike Suh's yaw-only compass). The bias estimate is the
    # integral of attitude innovations with the slow gain set by q2 = 4e-6 against q1 = 5e-4
    # (filter bias time constant of ~10-20 s here); 60 s is three or more time constants.
    # THEN at 60 s the bias is within 20% or 5e-4 rad/s per axis.
    dt = 0.004
    n = int(60 / dt)
    rng = np.random.default_rng(SEED + 1)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), F.quat_from_euler(0.2, -0.1, 1.0), dt, rng,
                                   gyro_bias=BIAS_G, gyro_var=1e-5, accel_var=0.004, mag_std=0.005,
                                   mag_every=31)
    f = FerrareseFilter(q0=q[0])
    run(f, gyro, accel, mag, dt)
    assert np.all(np.abs(f.gyro_bias_b - BIAS_G) <= np.maximum(0.2 * BIAS_G, 5e-4)), f.gyro_bias_b


def test_follows_a_fast_rotation_through_the_sign_flip():
    # rates up to ~1 rad/s including a full yaw turn, so q crosses w = 0 where TRIAD's
    # canonical sign (w >= 0) flips: the measurement is re-signed to the prediction, so the
    # filter must not jump. Noise-driven steady state ~0.3 deg: rms < 0.5, max < 1.5 deg
    # after the first second.
    dt = 0.004
    n = int(10 / dt)
    t = np.arange(n) * dt
    w = np.column_stack([0.6 * np.sin(1.3 * t), 0.5 * np.cos(0.9 * t), np.full(n, 0.8)])
    rng = np.random.default_rng(SEED + 2)
    q, gyro, accel, mag = simulate(w, F.quat_from_euler(0.0, 0.0, 0.0), dt, rng, gyro_var=1e-5,
                                   accel_var=0.004, mag_std=0.005, mag_every=31)
    assert (np.diff(np.sign(q[:, 0])) != 0).any()  # the true quaternion does cross w = 0
    f = FerrareseFilter(q0=q[0])
    err = np.degrees(F.quat_angle(run(f, gyro, accel, mag, dt), q))
    tail = err[int(1 / dt):]
    assert np.sqrt(np.mean(tail**2)) < 0.5 and tail.max() < 1.5


def test_magnet_moves_heading_not_roll_pitch():
    # GIVEN a static vehicle and, for 2 s, a magnet adding a body-fixed field as large as the
    # earth's (the compass reads ~50 deg off); TRIAD takes tilt from gravity alone, so the
    # measurement's roll/pitch stay right and, with R = r I4, the update moves the estimate
    # along the heading direction only (up to the off-diagonal covariance, which is small).
    # THEN roll/pitch errors stay < 1 deg while the heading error exceeds 10 deg.
    dt = 0.004
    n = int(4 / dt)
    q_true = F.quat_from_euler(0.15, -0.1, 0.7)
    rng = np.random.default_rng(SEED + 3)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_var=1e-5, accel_var=0.004,
                                   mag_std=0.005, mag_every=31)
    mag[250:750] += np.array([0.0, FIELD, 0.0])
    f = FerrareseFilter(q0=q_true)
    e = np.degrees(np.abs(F.euler_error(run(f, gyro, accel, mag, dt), q)))
    assert e[:, 0].max() < 1.0 and e[:, 1].max() < 1.0
    assert e[:, 2].max() > 10.0


def test_accel_only_update_holds_tilt_without_claiming_heading():
    # no magnetometer after alignment: the tilt pseudo-measurement keeps roll/pitch against a
    # gyro bias (predict-only drifts by b t = 0.003 * 20 s = 3.4 deg), while its yaw variance
    # (infinite along the yaw tangent) must not shrink the heading variance below what pure
    # prediction gives (both grow by q1 dt per step along the yaw tangent).
    dt = 0.01
    n = int(20 / dt)
    q_true = F.quat_from_euler(0.1, 0.05, 0.4)
    rng = np.random.default_rng(SEED + 4)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_bias=BIAS_G, gyro_var=1e-5,
                                   accel_var=0.004)
    mag[:] = np.nan
    res = {}
    for acc_only in (True, False):
        f = FerrareseFilter(FerrareseParams(accel_only_update=acc_only), q0=q_true)
        est = run(f, gyro, accel, mag, dt)
        t = np.array(yaw_tangent(f.q_nb))
        res[acc_only] = (np.degrees(np.abs(F.euler_error(est, q)[:, :2])).max(), t @ f.covariance[:4, :4] @ t)
    assert res[False][0] > 2.0 and res[True][0] < 1.0
    assert res[True][1] >= 0.9 * res[False][1]


@pytest.mark.parametrize("tilt", [(0.26, 0.0), (0.0, 0.26), (0.18, 0.18)])
def test_tilt_pseudo_measurement_turns_about_a_horizontal_axis_only(tilt):
    # A multirotor tilted by ~15 deg whose accelerometer reads thrust (body z: "level") gives a
    # 15 deg tilt innovation. The accel-only pseudo-measurement is then the prediction turned by
    # the smallest rotation onto the measured down: its axis is horizontal (no earth-z part, to
    # rounding), and it is exactly the tilt innovation (15 deg). The former TRIAD with the
    # predicted field as secondary turned ~tan(dip) times that about the measured down as well.
    roll, pitch = tilt
    qp = F.quat_from_euler(roll, pitch, 0.5)
    f = FerrareseFilter(q0=qp)
    down_b = (0.0, 0.0, 9.80665)  # -accel of a thrust-only reading
    z = np.array(f._tilt_measurement(tuple(qp), down_b, (0.0, 0.0, 1.0)))
    d = F.quat_mul(z, F.quat_conj(qp))  # earth-frame rotation from the prediction to z
    d *= np.sign(d[0])
    angle = 2.0 * np.arctan2(np.linalg.norm(d[1:]), d[0])
    tilt_angle = np.arccos(np.cos(roll) * np.cos(pitch))  # angle between body z and down
    assert angle == pytest.approx(tilt_angle, abs=1e-12)
    assert abs(d[3]) < 1e-15  # no rotation about earth down
    # and the result's body z is down: the measured down is honoured exactly
    R = Rotation.from_quat(np.r_[z[1:], z[0]]).as_matrix()
    np.testing.assert_allclose(R @ np.array([0.0, 0.0, 1.0]), [0.0, 0.0, 1.0], atol=1e-14)


def test_heading_variance_on_compass_samples():
    # R = r I + (r_yaw - r) t t' on compass samples: with r_yaw = r it is the thesis's R = r I4
    # bit for bit; with a smaller r_yaw a 10 deg heading error closes faster on the same data
    # while roll/pitch, exact in the measurement, stay put (the extra gain is along the heading
    # tangent only).
    dt = 0.01
    n = int(3 / dt)
    q_true = F.quat_from_euler(0.05, -0.04, 1.0)
    rng = np.random.default_rng(SEED + 7)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, mag_every=13)
    q0 = F.quat_from_euler(0.05, -0.04, 1.0 + np.radians(10.0))
    base = run(FerrareseFilter(FerrareseParams(), q0=q0), gyro, accel, mag, dt)
    same = run(FerrareseFilter(FerrareseParams(meas_var_yaw=P_DEF.meas_var), q0=q0), gyro, accel,
               mag, dt)
    assert np.array_equal(base, same)
    fast = run(FerrareseFilter(FerrareseParams(meas_var_yaw=1e-2 * P_DEF.meas_var), q0=q0), gyro, accel,
               mag, dt)
    e_base = np.degrees(np.abs(F.euler_error(base, q)))
    e_fast = np.degrees(np.abs(F.euler_error(fast, q)))
    # r (0.1 on the gyro-noise scale) at 7.7 compass samples/s: ~6 deg of the 10 left after
    # 3 s; r_yaw = r / 100 (100x the information per sample): below 0.1 deg
    assert e_base[-1, 2] > 3.0 and e_fast[-1, 2] < 0.1
    assert e_fast[:, :2].max() < 0.05  # noise-free accelerometer: tilt is measured exactly
    with pytest.raises(ValueError, match="meas_var_yaw"):
        FerrareseParams(meas_var_yaw=0.0)


def test_heading_variance_update_equals_the_full_matrix_kalman_update():
    # the Sherman-Morrison form against the textbook update with the 4x4 R written out: one
    # compass sample from a perturbed state, x = x_pred + M H' (H M H' + R)^-1 (z - q_pred)
    import copy

    from estimators import ferrarese as fe

    p = FerrareseParams(meas_var_yaw=2e-3, meas_var=0.1, q_att=1e-8, q_gyro_bias=1e-10, init_att_std=0.1)
    q_true = F.quat_from_euler(0.2, -0.1, 0.7)
    f = FerrareseFilter(p, q0=F.quat_from_euler(0.25, -0.05, 0.9))
    rng = np.random.default_rng(SEED + 8)
    gyro = np.array([0.01, -0.02, 0.03]) + 0.002 * rng.standard_normal(3)
    accel = -F.quat_to_dcm(q_true).T @ np.array([0.0, 0.0, 9.80665])
    mag = F.quat_to_dcm(q_true).T @ M_N
    g = copy.deepcopy(f)
    f.update(gyro, accel, mag, 0.01)
    rate = tuple(gyro - np.array(g._b))
    M = g._predict_cov(rate, 0.01)
    qp = np.array(fe.propagate(g._q, rate, 0.01))
    z = np.array(triad_measurement(tuple(-accel), tuple(mag), (0.0, 0.0, 1.0), g._m_n))
    z = z if z @ qp >= 0 else -z
    t = np.array(yaw_tangent(qp))
    R = p.meas_var * np.eye(4) + (p.meas_var_yaw - p.meas_var) * np.outer(t, t)
    K = M[:, :4] @ np.linalg.inv(M[:4, :4] + R)
    x = np.concatenate([qp, g._b]) + K @ (z - qp)
    np.testing.assert_allclose(f.q_nb, x[:4] / np.linalg.norm(x[:4]), atol=1e-13)
    np.testing.assert_allclose(f.gyro_bias_b, x[4:], atol=1e-15)


def test_gps_acceleration_removes_the_disturbance():
    # an unmodelled 4 m/s^2 north acceleration for 1 s tilts the apparent vertical by 22 deg;
    # with accel_ref_n and use_gps_accel the TRIAD primary reference is g_n - a_n, exact, so
    # roll/pitch stay noise-driven (< 1 deg: accelerometer noise 0.063/9.8 rad = 0.4 deg per
    # sample, smoothed) against > 5 deg without. (Heading is compass-noise-driven either way.)
    dt, n, a_n, q_true = north_burst(4, 100, 200)
    errs = {}
    for use in (True, False):
        rng = np.random.default_rng(SEED + 5)
        q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_var=1e-5, accel_var=0.004,
                                       mag_std=0.005, mag_every=12, a_n=a_n)
        f = FerrareseFilter(FerrareseParams(use_gps_accel=use), q0=q_true)
        est = run(f, gyro, accel, mag, dt, accel_ref_n=a_n)
        errs[use] = np.degrees(np.abs(F.euler_error(est, q)[:, :2])).max()
    assert errs[True] < 1.0 and errs[False] > 5.0


def test_streaming_equals_batch_bit_for_bit():
    dt = 0.01
    n = 400
    rng = np.random.default_rng(SEED + 6)
    t = np.arange(n) * dt
    w = 0.8 * np.column_stack([np.sin(t), np.cos(0.7 * t), np.sin(0.3 * t)])
    q, gyro, accel, mag = simulate(w, F.quat_from_euler(0.1, 0.2, 0.3), dt, rng, gyro_bias=BIAS_G,
                                   gyro_var=1e-5, accel_var=0.004, mag_std=0.005, mag_every=3)
    accel[50] = np.nan
    accel[60] = 0.0
    mag[90] = 0.0
    a_ref = np.full((n, 3), np.nan)
    a_ref[100:150] = 0.3
    p = FerrareseParams(use_gps_accel=True)
    f = FerrareseFilter(p)
    stream = np.array([
        f.update(gyro[k], accel[k], None if np.isnan(mag[k, 0]) else mag[k], dt,
                 None if np.isnan(a_ref[k, 0]) else a_ref[k])
        for k in range(n)
    ])
    assert np.array_equal(stream, batch(p, gyro, accel, mag, dt, accel_ref_n=a_ref))
    assert f.counters["nonfinite"] == 1 and f.counters["freefall"] == 1 and f.counters["mag_zero"] == 1


def test_bad_inputs_follow_the_policy():
    q_true = F.quat_from_euler(0.1, 0.2, 0.3)
    accel = F.quat_to_dcm(q_true).T @ (-F.G_N)
    mag = F.quat_to_dcm(q_true).T @ M_N
    f = FerrareseFilter(q0=q_true)
    for bad_dt in (0.0, -0.01, 0.6, float("nan")):
        with pytest.raises(BadTimeStep):
            f.update(np.zeros(3), accel, mag, bad_dt)
    q_before, P_before = f.q_nb, f.covariance
    f.update([np.nan, 0, 0], accel, mag, 0.01)
    f.update(np.zeros(3), accel, [0, -np.inf, 0], 0.01)
    f.update(np.zeros(3), accel, mag, 0.01, accel_ref_n=[0, np.nan, 0])
    assert f.counters["nonfinite"] == 3
    assert np.array_equal(f.q_nb, q_before) and np.array_equal(f.covariance, P_before)
    f.update([0.1, 0.0, 0.0], [0.0, 0.1, 0.0], mag, 0.01)  # free fall: predict only
    assert f.counters["freefall"] == 1
    np.testing.assert_allclose(f.q_nb, F.quat_mul(q_before, F.quat_from_rotvec([0.001, 0, 0])), atol=1e-15)
    f.update(np.zeros(3), accel, np.zeros(3), 0.01)
    assert f.counters["mag_zero"] == 1 and f.counters["accel_only"] == 1
    # field parallel to gravity: TRIAD degenerate, counted, accelerometer-only update
    f.update(np.zeros(3), accel, accel, 0.01)
    assert f.counters["triad_degenerate"] == 1 and f.counters["accel_only"] == 2
    with pytest.raises(ValueError, match="shape"):
        f.update(np.zeros(3), accel, np.zeros(4), 0.01)
    for _ in range(50):
        f.update([1e3, -1e3, 1e3], [1e300, -1e6, 1e6], [1e-300, 1e300, 0.0], 0.5)
    assert np.all(np.isfinite(f.q_nb)) and np.all(np.isfinite(f.covariance)) and np.all(np.isfinite(f.gyro_bias_b))


