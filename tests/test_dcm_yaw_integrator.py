"""The DCM heading loop learns the gyro's z bias through a slow compass at the rate ki_yaw sets
(estimators/dcm.py; docs/attitude_filters.md "DCM").

Level vehicle, heading estimate error e, residual yaw-rate bias beta = b_z - b_hat_z. The compass
correction is kp_yaw sin(e) (held between compass samples), the integrator adds
ki_yaw sin(e) mag_dt at each compass sample, i.e. ki_yaw * integral of sin(e) dt whatever the
compass rate. Linearised: e' = beta - kp e, beta' = -ki e, characteristic s^2 + kp s + ki; with
ArduPilot's kp = 0.2 /s, ki = 0.01 /s^2 it is (s + a)^2, a = 0.1 /s (critically damped). From
e(0) = 0, beta(0) = b: e = b t exp(-a t), beta = b (1 + a t) exp(-a t).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_attitude import sinusoid_attitude, synth_imu

from estimators import dcm


@pytest.mark.parametrize("imu_hz", [100.0, 200.0])
def test_z_gyro_bias_is_learnt_through_an_8_hz_compass_at_the_ki_yaw_rate(imu_hz):
    dt = 1.0 / imu_hz
    every = int(round(imu_hz / 8.0))  # compass every 12 or 25 IMU samples: 8 Hz, h = 0.125 s
    h = every * dt
    T = 60.0
    t = np.arange(0.0, T, dt)
    q = sinusoid_attitude(t, offset_rad=(0.0, 0.0, 0.7))  # level: body z is the earth vertical
    b = 0.01  # rad/s on the body z gyro
    imu = synth_imu(t, q, gyro_bias_b=(0.0, 0.0, b))
    # integrator applied every sample (the 5 s staircase would add a 5 s delay to the loop) and
    # the heading correction held unchanged between compass samples (a plain sampled PI loop)
    p = dcm.DcmParams(integrator_period_s=dt / 2, yaw_p_decay_tau_s=1e9)
    assert (p.kp_yaw, p.ki_yaw) == (0.2, 0.01)
    a = math.sqrt(p.ki_yaw)
    assert p.kp_yaw == pytest.approx(2 * a)  # critically damped, as derived above
    f = dcm.DcmFilter(p, q0=q[0])
    beta = np.empty(len(t))
    for k in range(len(t)):
        f.update(imu.gyro_b[k], imu.accel_b[k], imu.mag_b[k] if k % every == 0 else None, imu.dt[k])
        beta[k] = (b - f.gyro_bias_b[2]) / b
    expected = (1 + a * t) * np.exp(-a * t)
    # Bound: (i) sampling: the loop acts on a heading measured up to one compass period h earlier,
    # a relative change of the loop's time scale of about kp h = 0.025; beta/b = (1 + x) e^-x,
    # x = a t, moves by x^2 e^-x <= 4/e^2 = 0.54 per unit relative change of a: 0.0135 of b.
    # (ii) sin(e) vs e: e peaks at b / (a e) = 0.037 rad, relative error e^2/6 = 2e-4. (iii) the
    # drift limit is not binding: ki |e| <= 3.7e-4 rad/s^2 < 0.01.
    bound = 4 / math.e**2 * p.kp_yaw * h + 2e-4
    assert np.max(np.abs(beta - expected)) < bound
    # the time scale itself: after 3/a = 30 s, 20 % of the bias is left; after 60 s, 1.7 %
    i30 = int(round(30.0 / dt))
    assert beta[i30] == pytest.approx(4 * math.exp(-3), abs=bound)
    assert abs(beta[-1]) < 7 * math.exp(-6) + bound
