"""Synthetic sensor histories for the Kalman attitude filters' tests (tests/test_suh.py,
tests/test_ferrarese.py): exact gyro integration, ``y_a = R_nb' (a_n - g_n) + b_a + v_a``,
``y_m = R_nb' m_n + v_m``; the earth field at Forli's default dip and declination."""

from __future__ import annotations

import math

import numpy as np

from quadsitl import frames as F

M_N = F.mag_field_ned(1.0, math.radians(60.7), math.radians(2.5))
FIELD = 0.47  # gauss; the filters normalise, any unit works


START_Q = F.quat_from_euler(0.2, -0.1, 1.0)  # the static attitude of the 30 deg start tests
START_ERR_DEG = (20.0, 15.0, 15.0)  # the start's rotation vector error: 29.2 deg


def static_start(seconds: float, seed: int, mag_std: float, dt: float = 0.004):
    """``(dt, q, gyro, accel, mag, q0)`` of the 30 deg start tests: a vehicle at rest at
    :data:`START_Q` for ``seconds`` with the thesis IMU noise (gyro 1e-5 (rad/s)^2, accel 0.004
    (m/s^2)^2), an 8 Hz compass of ``mag_std``, and a start ``q0`` :data:`START_ERR_DEG` off."""
    n = int(seconds / dt)
    rng = np.random.default_rng(seed)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), START_Q, dt, rng, gyro_var=1e-5, accel_var=0.004,
                                   mag_std=mag_std, mag_every=31)
    q0 = F.quat_mul(START_Q, F.quat_from_rotvec(np.radians(START_ERR_DEG)))
    return dt, q, gyro, accel, mag, q0


BURST_DT = 0.01
BURST_Q = F.quat_from_euler(0.05, 0.1, 0.3)  # the static attitude the burst tests hold


def north_burst(seconds: float, start: int, stop: int, a: float = 4.0):
    """``(dt, n, a_n, q_true)`` of the burst tests: a vehicle held at :data:`BURST_Q` for
    ``seconds`` at 100 Hz, shaken by an unmodelled ``a`` m/s^2 north acceleration over samples
    ``start:stop`` (4 m/s^2 tilts the apparent vertical by atan(4/9.8) = 22 deg)."""
    n = int(seconds / BURST_DT)
    a_n = np.zeros((n, 3))
    a_n[start:stop, 0] = a
    return BURST_DT, n, a_n, BURST_Q


def simulate(omega_b, q0, dt, rng=None, *, gyro_bias=0.0, accel_bias=0.0, gyro_var=0.0, accel_var=0.0,
             mag_std=0.0, mag_every=1, a_n=None, m_n=M_N):
    """Sensor histories for body rates ``omega_b[N, 3]`` from ``q0``; sample k sees the attitude
    ``q_k = q_{k-1} (x) exp(omega_k dt)`` (the rate held over the interval ending at k, as the
    filters integrate). ``mag`` rows are NaN where no magnetometer sample."""
    omega_b = np.asarray(omega_b, float)
    n = len(omega_b)
    q = np.empty((n, 4))
    qk = np.asarray(q0, float)
    for k in range(n):
        qk = F.quat_mul(qk, F.quat_from_rotvec(omega_b[k] * dt))
        q[k] = qk
    R = F.quat_to_dcm(q)
    a = np.zeros((n, 3)) if a_n is None else np.asarray(a_n, float)
    accel = np.einsum("kji,kj->ki", R, a - F.G_N) + accel_bias
    mag = FIELD * np.einsum("kji,j->ki", R, m_n)
    gyro = omega_b + gyro_bias
    if rng is not None:
        gyro = gyro + rng.normal(0.0, math.sqrt(gyro_var), (n, 3)) if gyro_var else gyro
        accel = accel + rng.normal(0.0, math.sqrt(accel_var), (n, 3)) if accel_var else accel
        mag = mag + rng.normal(0.0, mag_std, (n, 3)) if mag_std else mag
    mag[np.arange(n) % mag_every != 0] = np.nan
    return q, gyro, accel, mag


def run(f, gyro, accel, mag, dt, accel_ref_n=None):
    """Stream the histories through filter ``f``; the attitude after every sample."""
    out = np.empty((len(gyro), 4))
    for k in range(len(gyro)):
        m = None if np.isnan(mag[k, 0]) else mag[k]
        out[k] = f.update(gyro[k], accel[k], m, dt, None if accel_ref_n is None else accel_ref_n[k])
    return out
