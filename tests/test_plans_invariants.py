"""Waypoint-leg invariants (sitl/plans.py, Waypoints): the velocity feed-forward is the time
derivative of the position set-point, a flown leg stops at its waypoint, and the heading is
turned the short way round."""

import math

import numpy as np
import pytest

from sitl.airframe import iris_airframe, thesis_airframe
from sitl.control import Controller
from sitl.dynamics import Vehicle
from sitl.plans import Waypoints, fly


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def test_waypoint_velocity_feed_forward_is_the_derivative_of_the_position_set_point():
    # GIVEN legs of 10 m, 14.1 m (diagonal) and 5 m up (durations 1.875 D / 2 m/s = 9.4, 13.3,
    # 4.7 s). THEN at every sampled instant v_n equals the central difference of p_n to
    # 1e-3 m/s: the difference's own error is h^2 / 6 max|p'''| = h^2 / 6 * 60 D / T^3 < 1e-8 m/s
    # for h = 1e-4 s (plus ~1e-11 of rounding), while a feed-forward off by the leg's duration
    # is wrong by metres per second.
    plan = Waypoints([((10.0, 0.0, -10.0), 0.0, 1.0), ((0.0, 10.0, -10.0), 1.0, 1.0),
                      ((0.0, 10.0, -15.0), 1.0, 0.0)], takeoff=False)
    h = 1e-4
    peak = 0.0
    for t in np.arange(0.05, plan.end_s, 0.1):
        sp = plan.setpoint(t)
        fd = (np.array(plan.setpoint(t + h).p_n) - np.array(plan.setpoint(t - h).p_n)) / (2 * h)
        np.testing.assert_allclose(sp.v_n, fd, rtol=0, atol=1e-3, err_msg=f"t = {t}")
        peak = max(peak, float(np.linalg.norm(sp.v_n)))
    # the min-jerk peak speed is 1.875 D / T = speed_mps on every leg longer than 1 s
    assert peak == pytest.approx(2.0, abs=0.01)


@pytest.mark.parametrize("af", [thesis_airframe(), iris_airframe()], ids=lambda a: a.name)
def test_a_flown_leg_does_not_overshoot_its_waypoint(af):
    # GIVEN a 10 m leg north from hover (min-jerk, T = 1.875 * 10 / 2 = 9.375 s) with its
    # velocity feed-forward, flown on the truth, then held. The reference p_ref rises
    # monotonically to the waypoint, so the overshoot max(p - 10) is at most the lead
    # max(p - p_ref). With the feed-forward exact, the horizontal loop (kp 1.5, kd 2.0) sees only
    # the reference acceleration: e'' + kd e' + kp e = a_ref, so |e| <= ||h||_1 max|a_ref| with h
    # the impulse response of 1 / (s^2 + 2 s + 1.5) (||h||_1 = 0.6825, slightly over 1/kp for
    # its damping ratio 0.82) and max|a_ref| = 10 sqrt(3) / 3 D / T^2 = 0.657 m/s^2: 0.448 m
    # (the linear model's own peak is 0.39 m, as flown). The cross-track and vertical
    # errors see no reference at all: < 1 cm. A feed-forward too large by the leg's duration
    # drives the vehicle metres past.
    plan = Waypoints([((10.0, 0.0, -10.0), 0.0, 4.0)], takeoff=False)
    states = fly(Vehicle(af), Controller(af), plan, plan.end_s, every=1)
    t = np.array([s.t_s for s in states])
    p = np.array([s.p_n for s in states])
    ref = np.array([plan.setpoint(x).p_n for x in t])
    dur = plan.legs[0][1]
    assert dur == pytest.approx(9.375)
    bound = 0.6825 * 10 * math.sqrt(3) / 3 * 10.0 / dur**2
    assert (p[:, 0] - ref[:, 0]).max() < bound
    assert p[:, 0].max() - 10.0 < bound
    assert np.abs(p[:, 1]).max() < 0.01 and np.abs(p[:, 2] + 10.0).max() < 0.01
    assert abs(p[-1, 0] - 10.0) < 0.05  # and it arrives (held 4 s after the leg)


def test_waypoint_yaw_turns_the_short_way():
    # GIVEN a leg from yaw 3 pi / 4 to -3 pi / 4 (90 deg apart across +-pi, 270 deg the other
    # way). THEN the leg's yaw change is +pi / 2, and along the leg the set-point's heading is
    # never more than 90 deg from the start (min-jerk s in [0, 1]: y0 + s dy between the ends)
    # and ends on -3 pi / 4.
    y0, y1 = 0.75 * math.pi, -0.75 * math.pi
    plan = Waypoints([((5.0, 0.0, -10.0), y1, 1.0)], yaw=y0, takeoff=False)
    assert plan.legs[0][4] == y0
    assert plan.legs[0][5] == pytest.approx(math.pi / 2, abs=1e-12)
    for t in np.linspace(0.0, plan.end_s, 201):
        d = _wrap(plan.setpoint(t).yaw - y0)
        assert -1e-12 <= d <= math.pi / 2 + 1e-12, (t, math.degrees(d))
    assert _wrap(plan.setpoint(plan.end_s).yaw - y1) == pytest.approx(0.0, abs=1e-12)
    # a second leg back: -pi / 2 (short way again), the headings chain across legs
    plan = Waypoints([((5.0, 0.0, -10.0), y1, 0.0), ((5.0, 5.0, -10.0), y0, 0.0)], yaw=y0, takeoff=False)
    assert [lg[5] for lg in plan.legs] == pytest.approx([math.pi / 2, -math.pi / 2], abs=1e-12)
