"""Mixer saturation near full thrust (sitl/mixer.py, docs/vehicle.md "Mixer and its signs").

The promise (Mixer docstring and docs/vehicle.md): when ``A^-1 [T, tau]`` leaves
``[0, w_max^2]`` the allocator gives up yaw first, then roll/pitch *scaled together so the
torque direction is kept*, and never thrust; thrust itself is clipped to ``[0, 4 b w_max^2]``.
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl.airframe import iris_airframe, thesis_airframe
from sitl.mixer import Mixer

PRESETS = [thesis_airframe(), iris_airframe()]
# float rounding of a 4x4 inverse and its re-multiplication: a few ulps of the ~1e4-1e6 squared
# speeds; 1e-9 relative is far above that and far below any saturation effect (>= 1 %)
RTOL = 1e-9


@pytest.mark.parametrize("af", PRESETS, ids=lambda a: a.name)
@pytest.mark.parametrize("frac", [0.8, 0.95])
def test_roll_pitch_saturation_at_high_thrust_keeps_thrust_and_torque_direction(af, frac):
    # GIVEN a thrust of frac * T_max (each rotor at frac * w_max^2 before any torque, so only
    # (1 - frac) w_max^2 of head-room) and a roll/pitch demand several times what fits in that
    # head-room: b d w_max^2 is the torque of one rotor at full speed on a lever d (plus) or
    # d/sqrt2 (x), and the demanded (0.6, -0.4) of it needs |dw^2| >= 0.2 w_max^2 > head-room
    mx = Mixer(af)
    hi = mx.w2_max
    t_max = af.max_thrust_n
    thrust = frac * t_max
    unit = af.thrust_coeff * af.arm_m * hi
    tau = np.array([0.6 * unit, -0.4 * unit, 0.0])
    # the unsaturated solution really leaves the box (the test exercises the upper scaling)
    raw = mx.inverse @ np.array([thrust, *tau])
    assert raw.max() > hi * (1 + 1e-3)
    w2 = np.array(mx.allocate(thrust, tau))
    # THEN every rotor is inside [0, w_max^2] ...
    assert w2.min() >= 0.0 and w2.max() <= hi * (1 + RTOL)
    f = mx.forces(w2)
    # ... thrust is kept exactly (the roll/pitch columns of A^-1 sum to zero: they move no thrust)
    assert f[0] == pytest.approx(thrust, rel=RTOL)
    # ... the achieved roll/pitch torque is s * demand with 0 < s < 1: parallel, same sense
    s = float(f[1:3] @ tau[:2] / (tau[:2] @ tau[:2]))
    assert 0.0 < s < 1.0
    cross = f[1] * tau[1] - f[2] * tau[0]
    assert abs(cross) <= RTOL * np.linalg.norm(f[1:3]) * np.linalg.norm(tau[:2])
    # ... and s is the largest that fits: the most loaded rotor sits exactly at w_max^2
    assert w2.max() == pytest.approx(hi, rel=RTOL)
    # ... with s = (w_max^2 - base) / part on that rotor, base = T / (4 b) on every rotor
    base = thrust / (4 * af.thrust_coeff)
    part = mx.inverse[:, 1:3] @ tau[:2]
    assert s == pytest.approx(np.min((hi - base) / part[part > 0]), rel=1e-7)
    assert abs(f[3]) <= RTOL * t_max * af.arm_m  # no yaw demanded, none produced


@pytest.mark.parametrize("af", PRESETS, ids=lambda a: a.name)
def test_thrust_demand_above_maximum_is_clipped_to_all_rotors_at_full_speed(af):
    # GIVEN twice the maximum thrust and no torque; the docs clip thrust to [0, 4 b w_max^2]
    mx = Mixer(af)
    w2 = np.array(mx.allocate(2.0 * af.max_thrust_n, (0.0, 0.0, 0.0)))
    # THEN T = 4 b w_max^2 shared equally: every rotor exactly at w_max^2 (rounding only)
    np.testing.assert_allclose(w2, mx.w2_max, rtol=RTOL)
    assert mx.forces(w2)[0] == pytest.approx(af.max_thrust_n, rel=RTOL)
