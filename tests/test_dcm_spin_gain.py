"""DCM's spin-rate-dependent proportional gain (estimators/dcm.py, ``p_gain``: ArduPilot's
``_P_gain``) as the filter runs it: the tilt loop's decay rate must scale with it.

Model (docs/attitude_filters.md, "DCM"): integrator off, exact gyro, the accelerometer reading
gravity, the tilt error obeys d(theta)/dt = -k sin(theta), i.e. tan(theta/2) decays as
exp(-k t), with k = p_gain(spin) kp. One more, purely numerical, term at a fast spin: the
first-order step R <- R (I + [g x]) with g = w dt about body z scales the x-y part of every row
of R by sqrt(1 + g^2) and leaves its z part, so Z = X x Y (the estimated down, in body axes)
has its x-y part shrunk by 1/sqrt(1 + g^2) relative to its z part: tan(tilt) falls by that
factor per step, a rate ln(1 + g^2) / (2 dt) ~ w^2 dt / 2 (0.034 /s at 300 deg/s, 400 Hz). So

    k = p_gain(w) kp + ln(1 + (w dt)^2) / (2 dt).

Tolerance 1 %: what is left is the one-sample lag of the correction (computed from sample k,
applied at k + 1), a relative k dt / 2 <= 0.15 % at k = 1.2 /s and 400 Hz, and second-order
tilt terms of the renormalisation (10 deg start).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_attitude import rotated, synth_imu, tilt_error

from estimators import dcm
from quadsitl.frames import quat_from_euler

DT = 0.0025  # 400 Hz, a Copter's main loop
TILT0 = math.radians(10.0)


def _tilt_history(rate_deg_s, params, duration_s=2.0):
    """Level vehicle spinning about body (= earth) z at a constant rate, exact readings
    (accel = gravity in the turning body axes, gyro exact, compass exact), the filter started
    with a 10 deg error about north (pure tilt)."""
    t = np.arange(0.0, duration_s + DT / 2, DT)
    q = quat_from_euler(np.zeros_like(t), np.zeros_like(t), np.radians(rate_deg_s) * t)
    imu = synth_imu(t, q)
    f = dcm.DcmFilter(params, q0=rotated(q[0], TILT0 * np.array([1.0, 0.0, 0.0])))
    tilt = np.empty(len(t))
    tilt[0] = tilt_error(f.q_nb, q[0])
    for k in range(1, len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k], imu.dt[k])
        tilt[k] = tilt_error(f.q_nb, q[k])
    return t, tilt


@pytest.mark.parametrize("rate_deg_s", [40.0, 150.0, 300.0])
def test_tilt_decay_rate_is_p_gain_of_the_spin_times_kp(rate_deg_s):
    # GIVEN the integrators off (ki = ki_yaw = 0: nothing but the P terms acts) and a spin below
    # (40 deg/s: p_gain 1) or above (150, 300 deg/s: p_gain 3, 6) the 50 deg/s knee
    p = dcm.DcmParams(ki=0.0, ki_yaw=0.0)
    w = math.radians(rate_deg_s)
    t, tilt = _tilt_history(rate_deg_s, p)
    assert tilt[0] == pytest.approx(TILT0, abs=1e-9)
    # WHEN the decay rate of tan(theta/2) is measured between 0.25 s and 2 s
    i1, i2 = int(round(0.25 / DT)), len(t) - 1
    k_meas = math.log(math.tan(tilt[i1] / 2) / math.tan(tilt[i2] / 2)) / (t[i2] - t[i1])
    # THEN it is p_gain(spin) kp plus the integration term, within 1 %
    integ = math.log(1.0 + (w * DT) ** 2) / (2 * DT)
    k_model = dcm.p_gain(w) * p.kp + integ
    assert k_meas == pytest.approx(k_model, rel=0.01), (k_meas, k_model)
    if rate_deg_s > 50.0:
        # and measurably not kp alone (the gain ignored: k = kp + integ, 2.9x / 5.3x slower)
        assert k_meas > 2.5 * (p.kp + integ)
        # the tilt left after 2 s follows the tan law with k_model (1 % of k over 2 s: 2.4 %)
        expected = 2 * math.atan(math.tan(TILT0 / 2) * math.exp(-k_model * t[i2]))
        assert tilt[i2] == pytest.approx(expected, rel=0.03)
