"""Ferrarese's EKF (estimators/ferrarese.py) at the level of its two unrolled internals that the
behaviour tests cannot pin: the sign alignment of the TRIAD measurement in ``_fuse`` (q and -q
are one attitude, the update must not care which one TRIAD returns) and the discrete process
noise ``Q_k`` that ``_predict_cov`` adds inline (docs/kalman_attitude.md 2.3), checked against
the module's own generic closed form :func:`discrete_noise` (itself checked against quadrature
in tests/test_ferrarese.py)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from estimators import ferrarese as fe
from estimators.ferrarese import FerrareseFilter, FerrareseParams, discrete_noise, transition, triad_measurement
from quadsitl import frames as F

from helpers_kalman import FIELD, M_N, run, simulate

SEED = 2015
P_DEF = FerrareseParams()


# --- the measurement's sign -----------------------------------------------------------------


def _spun_filter(params):
    """A filter run through 5.5 s of a 1 rad/s yaw turn with a tilted wobble (thesis noise,
    compass every 31st sample): 315 deg of yaw, so the internal quaternion, continued through
    the turn by propagate(), has w < 0 and z > 0 while TRIAD's canonical branch (trace largest,
    |yaw| < 90 deg) returns w > 0: the raw measurement lies on the far side of the prediction.
    Returns the filter before the last sample and that sample's readings."""
    dt = 0.01
    n = 550
    t = np.arange(n) * dt
    w = np.column_stack([0.2 * np.sin(1.1 * t), 0.15 * np.cos(0.8 * t), np.full(n, 1.0)])
    rng = np.random.default_rng(SEED)
    q, gyro, accel, mag = simulate(w, F.quat_from_euler(0.05, -0.03, 0.0), dt, rng, gyro_var=1e-5,
                                   accel_var=0.004, mag_std=0.005, mag_every=31)
    f = FerrareseFilter(params, q0=q[0])
    run(f, gyro[:-1], accel[:-1], mag[:-1], dt)
    # the last sample with a compass reading (simulate's field: the filter's dip and declination)
    m_last = FIELD * F.quat_to_dcm(q[-1]).T @ M_N + rng.normal(0.0, 0.005, 3)
    return f, gyro[-1], accel[-1], m_last, dt


def _state(f):
    return np.array(f._q), np.array(f._b), f._P.copy()


@pytest.mark.parametrize("case", ["compass", "compass_heading_var", "tilt_only"])
def test_update_is_identical_for_measurement_z_and_minus_z(case):
    # GIVEN the filter's own prediction (M = Phi P Phi' + Q_k, qp = propagate) at a state where
    # the sign matters: the raw TRIAD quaternion z has z . qp < 0 (for the tilt-only
    # pseudo-measurement, z = r (x) qp is on the near side, so -z is the far one)
    params = FerrareseParams(meas_var_yaw=0.02 * fe.NOISE_SCALE) if case == "compass_heading_var" else P_DEF
    f, g, a, m, dt = _spun_filter(params)
    b = f._b
    rate = (g[0] - b[0], g[1] - b[1], g[2] - b[2])
    M = f._predict_cov(rate, dt)
    qp = fe.propagate(f._q, rate, dt)
    yaw_free = case == "tilt_only"
    if yaw_free:
        z = np.array(f._tilt_measurement(qp, tuple(-a), f._down_n))
    else:
        z = np.array(triad_measurement(tuple(-a), tuple(m), f._down_n, f._m_n))
        assert z @ np.array(qp) < -0.5  # the raw measurement is on the far side (the case that matters)
        # and this hand-made step is the filter's: update() lands on the same state bit for bit
        ref = copy.deepcopy(f)
        ref.update(g, a, m, dt)
        mine = copy.deepcopy(f)
        mine._fuse(qp, b, M, tuple(z), False)
        for x, y in zip(_state(ref), _state(mine)):
            assert np.array_equal(x, y)
    # WHEN the same update is given z and -z
    f1, f2 = copy.deepcopy(f), copy.deepcopy(f)
    f1._fuse(qp, b, M.copy(), tuple(z), yaw_free)
    f2._fuse(qp, b, M.copy(), tuple(-z), yaw_free)
    # THEN state and covariance are identical bit for bit: the re-signing is an exact negation,
    # so every later operation sees the same numbers
    for x, y in zip(_state(f1), _state(f2)):
        assert np.array_equal(x, y), (x, y)
    # and the update is a small correction (the noise-level innovation), not a jump across
    # the sphere: the attitude moves by less than 2 deg
    assert F.quat_angle(np.array(f1._q), np.array(qp)) < np.radians(2.0)


# --- Q_k as _predict_cov adds it --------------------------------------------------------------


def _random_spd(rng, scale):
    A = rng.normal(size=(7, 7))
    return scale * (A @ A.T / 7.0 + 0.1 * np.eye(7))


@pytest.mark.parametrize("dt", [0.05, 0.004])
def test_predict_cov_is_phi_p_phi_t_plus_the_discrete_noise_closed_form(dt):
    # GIVEN random unit q, rate, q1, q2 and a random SPD P on the scale of q1 dt (a converged
    # filter's P is of the order of what one step adds; on that scale the smallest Q_k terms,
    # q2 dt^2/4 and (q1 |w|^2 + q2) dt^3/12, are >= 1e-9 of the largest entry and so visible)
    rng = np.random.default_rng(SEED + int(dt * 1000))
    for _ in range(20):
        q1 = 10.0 ** rng.uniform(-6.0, -2.0)
        q2 = 10.0 ** rng.uniform(-9.0, -5.0)
        q = F.quat_normalize(rng.normal(size=4))
        rate = tuple(rng.normal(0.0, 2.0, 3))
        f = FerrareseFilter(FerrareseParams(q_att=q1, q_gyro_bias=q2), q0=q)
        q_unit = np.array(f._q)  # the filter's own (canonical, unit) copy: Xi Xi' = I - q q' needs |q| = 1
        f._P = _random_spd(rng, q1 * dt)
        # WHEN the filter predicts its covariance
        M = f._predict_cov(rate, dt)
        # THEN it is Phi P Phi' + Q_k with Q_k = Q dt + (F Q + Q F') dt^2/2 + F Q F' dt^3/3
        # (eq. 3.26, discrete_noise) and Phi = I + F dt (transition). The two forms are the same
        # algebra in another order: float64 rounding of sums of O(max|M|) terms, a few ulp, so
        # 1e-13 of the largest entry; dropping any Q_k term moves entries by >= 1e-9 of it
        phi = transition(q_unit, rate, dt)
        ref = phi @ f._P @ phi.T + discrete_noise(phi, dt, np.array([q1] * 4 + [q2] * 3))
        tol = 1e-13 * np.abs(ref).max()
        np.testing.assert_allclose(M, ref, rtol=0, atol=tol)
        # the noise part alone, block by block (the subtraction adds an ulp of max|M|, far below
        # tol; the cross block q2 dt/2 Phi_qb, the smallest, is still >= 300 tol here)
        Qk = M - phi @ f._P @ phi.T
        Qref = discrete_noise(phi, dt, np.array([q1] * 4 + [q2] * 3))
        for blk in (np.s_[:4, :4], np.s_[:4, 4:], np.s_[4:, 4:]):
            np.testing.assert_allclose(Qk[blk], Qref[blk], rtol=0, atol=tol)
