"""Controller invariants the step and hover flights do not pin down: the yaw error is taken the
short way round, the thrust is compensated for tilt, and the integrators' conditional
integration (anti-windup) stops only in the saturated direction (sitl/control.py)."""

import math

import numpy as np
import pytest

from quadsitl.frames import GRAVITY, quat_from_euler, quat_to_euler
from sitl.airframe import iris_airframe, thesis_airframe
from sitl.control import Controller, Pid, Setpoint, _Integrator
from sitl.dynamics import Vehicle

PRESETS = [thesis_airframe(), iris_airframe()]


@pytest.mark.parametrize("af", PRESETS, ids=lambda a: a.name)
def test_yaw_across_the_pi_seam_turns_the_short_way(af):
    # GIVEN a hover at yaw 3.1 rad commanded to -3.1 rad: the two headings are
    # 2 pi - 6.2 = 0.083 rad (4.8 deg) apart across +-pi, 355 deg apart the other way.
    # THEN the vehicle turns the short way: its unwrapped yaw travels less than 10 deg (the arc
    # plus at most as much again of overshoot; the yaw loop kp 16, kd 8 is critically damped,
    # (s + 4)^2, so it barely overshoots), and after 10 s (the loop's 5 % settling is ~1.2 s)
    # it is within 1 deg of -3.1 rad.
    veh, ctl = Vehicle(af), Controller(af)
    st = veh.initial_state(p_n=(0.0, 0.0, -10.0), yaw=3.1)
    sp = Setpoint(p_n=(0.0, 0.0, -10.0), yaw=-3.1)
    yaws = [3.1]
    for _ in range(2500):
        st = veh.step(st, ctl.update(st, sp, 0.004), (0, 0, 0), 0.004)
        yaws.append(float(quat_to_euler(st.q_nb)[2]))
    u = np.unwrap(yaws)
    arc = 2 * math.pi - 6.2
    assert np.degrees(np.ptp(u)) < 10.0
    assert np.degrees(u[-1] - u[0]) == pytest.approx(np.degrees(arc), abs=1.0)  # +4.8 deg, not -355
    err = (yaws[-1] + 3.1 + math.pi) % (2 * math.pi) - math.pi
    assert abs(math.degrees(err)) < 1.0


@pytest.mark.parametrize("af", PRESETS, ids=lambda a: a.name)
@pytest.mark.parametrize("roll_deg, pitch_deg", [(20.0, 0.0), (0.0, -20.0), (20.0, 10.0)])
def test_thrust_is_tilt_compensated_at_the_hover_point(af, roll_deg, pitch_deg):
    # GIVEN the vehicle exactly at its position set-point (p = p_sp, v = v_sp = 0, first frame:
    # integrators 0) but tilted. Every position-loop term is then zero (kp e = kd e_v = I = 0),
    # so the vertical acceleration command a_d is 0 and the controller's thrust is
    # T = m (g - a_d) / (cos roll cos pitch) = m g / (cos roll cos pitch): the thrust whose
    # vertical component holds the weight. The tilt is under 60 deg (the cos-product floor 0.5
    # does not act) and T is under thrust_max_frac * max_thrust_n (no clamp), so the equality
    # is exact up to the rounding of the Euler angles recovered from the quaternion.
    ctl = Controller(af)
    r, p = math.radians(roll_deg), math.radians(pitch_deg)
    st = Vehicle(af).initial_state(p_n=(3.0, -2.0, -10.0), q_nb=quat_from_euler(r, p, 0.7))
    ctl.update(st, Setpoint(p_n=(3.0, -2.0, -10.0), yaw=0.7), 0.004)
    expected = af.mass_kg * GRAVITY / (math.cos(r) * math.cos(p))
    assert expected < ctl.gains.thrust_max_frac * af.max_thrust_n
    assert ctl.last_thrust_n == pytest.approx(expected, rel=1e-12)


def test_integrator_stops_only_when_saturated_in_the_direction_of_its_error():
    # Conditional integration (module docstring): the integral stops while the loop's output is
    # saturated in the direction its error pushes (sign(err) == saturated_sign), and runs
    # otherwise, by ki err dt per step: 2 * 0.5 * 0.1 = 0.1 here (no zone, no clamp reached).
    pid = Pid(1.0, ki=2.0, i_limit=10.0)
    dt = 0.1
    for err, sat, grows in ((0.5, +1, False), (0.5, -1, True), (0.5, 0, True),
                            (-0.5, -1, False), (-0.5, +1, True), (-0.5, 0, True)):
        integ = _Integrator(pid)
        integ.value = 1.0
        out = integ.update(err, dt, sat)
        want = 1.0 + (pid.ki * err * dt if grows else 0.0)
        assert out == pytest.approx(want, abs=1e-15) and integ.value == out, (err, sat)
    # repeated: saturated high with a positive error, the integral never moves off its value
    integ = _Integrator(pid)
    for _ in range(100):
        integ.update(0.5, dt, +1)
    assert integ.value == 0.0
    # saturated low with the same error it winds up, to the clamp i_limit
    for _ in range(100):
        integ.update(0.5, dt, -1)
    assert integ.value == pytest.approx(pid.i_limit, abs=1e-12)
