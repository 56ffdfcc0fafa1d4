"""ArduPilot-style position filter (estimators/position_ardupilot.py) through a 30 s GPS
blackout: the error grows as the kinematics of what is injected, and no more.

Set-up, chosen so that every term of the error is known: the truth is integrated exactly as the
filter integrates (acceleration held over each 20 ms step: p += v dt + a dt^2/2, v += a dt),
the 1 Hz fixes are exact, the accelerometer carries a constant bias b from the start (which the
third integrator learns in the 80 s before the loss) and, from the last fix on, a constant
earth-frame acceleration error delta_a (a tilt error of ~0.2 deg, say). With e_p0, e_v0 the
errors and acc0 the acceleration correction at the last fix, the module's equations give

    e(tau) = e_p0 + e_v0 tau + (delta_a + b + acc0) tau^2 / 2 + k1 E1 + k2 E2 + k3 E3,

tau the time since the last fix, E1, E2, E3 the first three integrals of the held error fed in
after it. The held error e_h (the last innovation) is fed whole for gps_timeout_s, then decays
as exp(-lambda t), lambda = ln 10 / gps_loss_decay_s, so E1 <= |e_h| I with
I = gps_timeout_s + 1/lambda, E2 <= |e_h| I tau, E3 <= |e_h| I tau^2 / 2.
"""

from __future__ import annotations

import math

import numpy as np

from estimators.position_ardupilot import Params, PositionArduPilot, gains
from quadsitl.frames import ned_to_geodetic
from quadsitl.samples import GpsFix

ORIGIN = (44.22, 12.04, 30.0)
DT = 0.02
T_LAST_FIX = 79.0  # s; fixes at 0, 1, ..., 79, none in the blackout [80, 110)
T_END = 110.0  # s; the fix due at 110 is not given (it would reset the channel)
BIAS = np.array([0.05, -0.04, 0.0])  # m/s^2, accelerometer bias from the start
DELTA_A = np.array([0.03, 0.02, 0.0])  # m/s^2, the error injected from the last fix on
ROUND = 1e-6  # m: geodetic round trip (~1e-9 m) and float64 sums over 5500 steps


def fix_at(t_s, p_n, v_n):
    lat, lon, alt = ned_to_geodetic(np.asarray(p_n, float), ORIGIN)
    return GpsFix(t_s, 3, float(lat), float(lon), float(alt), np.asarray(v_n, float))


def _flight(glitch=(0.0, 0.0, 0.0)):
    """Fly the set-up; ``glitch`` (m, NED) is added to the last fix only. Returns position and
    velocity errors, the acceleration correction after every step, the last fix's result,
    its step index and the filter."""
    n = int(round(T_END / DT))
    k_last = int(round(T_LAST_FIX / DT))
    flt = PositionArduPilot()
    p, v = np.zeros(3), np.array([1.0, -0.5, 0.0])
    ep, ev, acc = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    last = None
    for k in range(n):
        t = k * DT
        if k > 0:
            a = np.array([-0.8 * math.sin(0.2 * t), 0.6 * math.cos(0.15 * t), 0.0])  # |a| < 1 m/s^2
            flt.predict(a + BIAS + (DELTA_A if k > k_last else 0.0), DT)
            p, v = p + v * DT + 0.5 * a * DT * DT, v + a * DT
        if k % 50 == 0 and k <= k_last:
            r = flt.fuse_gps(fix_at(t, p + (np.asarray(glitch) if k == k_last else 0.0), v))
            assert r.accepted
            last = r
        ep[k], ev[k], acc[k] = flt.p_n - p, flt.v_n - v, flt.accel_correction_n
    return ep, ev, acc, last, k_last, flt


def _kinematics_and_margin(ep, ev, acc, e_h, k_last):
    """The expected error (delta_a tau^2 / 2) and the margin for everything else (module
    docstring), per step from the last fix on, horizontal axes."""
    pr = Params()
    k1, k2, k3 = gains(pr.time_constant_xy_s)
    I = pr.gps_timeout_s + pr.gps_loss_decay_s / math.log(10.0)
    tau = (np.arange(len(ep)) - k_last)[k_last:, None] * DT
    e_p0, e_v0 = np.abs(ep[k_last, :2]), np.abs(ev[k_last, :2])
    a0 = np.abs(acc[k_last, :2] + BIAS[:2])  # what the learnt correction leaves of the bias
    expected = 0.5 * DELTA_A[:2] * tau**2
    margin = (e_p0 + e_v0 * tau + 0.5 * a0 * tau**2 + np.abs(e_h) * I * (k1 + k2 * tau + 0.5 * k3 * tau**2)
              + ROUND)
    return tau, expected, margin


def test_blackout_error_is_the_injected_acceleration_error_integrated_twice():
    # GIVEN exact fixes up to the loss, so the filter has converged (errors ~1e-10: the learnt
    # bias correction, the held error and e_p0, e_v0 all that small)
    ep, ev, acc, last, k_last, flt = _flight()
    e_h = last.innovation
    assert np.abs(e_h).max() < 1e-6 and np.abs(acc[k_last, :2] + BIAS[:2]).max() < 1e-6
    # WHEN 31 s pass with no fix, the input off by delta_a
    tau, expected, margin = _kinematics_and_margin(ep, ev, acc, e_h, k_last)
    # THEN the filter is dead reckoning after gps_timeout_s (1.5 s) ...
    assert flt.dead_reckoning
    # ... and its horizontal error is delta_a tau^2 / 2 (14.4 m and 9.6 m at 31 s) to within the
    # margin, here under 1e-5 m: the acceleration is integrated exactly once into position, with
    # its sign, and nothing else moves the estimate
    assert margin.max() < 1e-5
    err = ep[k_last:, :2]
    assert np.all(np.abs(err - expected) <= margin), np.abs(err - expected).max(0)
    assert np.all(np.abs(err) <= 0.5 * np.abs(DELTA_A[:2]) * tau**2 + margin)  # the growth bound


def test_blackout_stops_feeding_the_last_held_error():
    # GIVEN the last fix before the loss off by a 3.6 m glitch (inside the 15 m glitch radius:
    # accepted), so the held error the filter keeps is ~(3, -2) m
    ep, ev, acc, last, k_last, flt = _flight(glitch=(3.0, -2.0, 0.0))
    e_h = np.asarray(last.innovation)
    np.testing.assert_allclose(e_h, [3.0, -2.0], atol=1e-6)
    pr = Params()
    k1, k2, k3 = gains(pr.time_constant_xy_s)
    lam = math.log(10.0) / pr.gps_loss_decay_s
    # THEN the third integrator takes k3 e_h I in all, I the held error's integral: fed whole
    # until gps_timeout_s (1.5 s, to one 20 ms step), then decaying with 1/lambda = 0.87 s
    # (in steps: dt / (exp(lambda dt) - 1) = 1/lambda - dt/2)
    d_acc = acc[-1, :2] - acc[k_last, :2]
    i_lo, i_hi = pr.gps_timeout_s + 1.0 / lam - 2 * DT, pr.gps_timeout_s + 1.0 / lam
    assert np.all(d_acc / (k3 * e_h) >= i_lo) and np.all(d_acc / (k3 * e_h) <= i_hi), d_acc / (k3 * e_h)
    # and stops: over the last 20 s the held error is below 10^-(8.5/2) of e_h, what it can still
    # add is k3 |e_h| (1/lambda) 10^-4.25 (~1e-5 m/s^2); a stale error still applied adds k3 e_h 20 s
    i10 = k_last + int(round(10.0 / DT))
    late = np.abs(acc[-1, :2] - acc[i10, :2])
    assert np.all(late <= k3 * np.abs(e_h) / lam * 10.0 ** (-(10.0 - pr.gps_timeout_s) / pr.gps_loss_decay_s))
    # and the position error stays within the kinematics plus the bounded feed of e_h
    tau, expected, margin = _kinematics_and_margin(ep, ev, acc, e_h, k_last)
    assert np.all(np.abs(ep[k_last:, :2] - expected) <= margin)
