"""Madgwick's GPS-acceleration correction with a declination (estimators/madgwick.py): the
GPS acceleration is given in true NED and must be turned into the filter's magnetic frame,
``r_m = Rz(-decl) r_n``, on the per-sample path (gps_accel_average=False) as on the averaged one."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_attitude import FORLI_DIP_RAD, sinusoid_attitude, synth_imu, tilt_error

from estimators import madgwick as mw
from quadsitl.frames import GRAVITY, mag_field_ned

DECL = math.radians(10.0)


@pytest.mark.parametrize("average", [False, True])
@pytest.mark.parametrize("a_n", [(3.0, 0.0, 0.0), (0.0, -3.0, 0.0)], ids=["north", "west"])
def test_gps_acceleration_with_declination_removes_sustained_tilt_error(average, a_n):
    # GIVEN a level vehicle accelerating at 3 m/s^2 horizontally for 20 s (apparent vertical
    # atan(3/g) = 17 deg off), a 10 deg declination both in the earth field the IMU sees and in
    # the filter's parameters, the GPS acceleration given on every sample (true NED)
    t = np.arange(0.0, 20.0, 0.02)
    q = sinusoid_attitude(t, offset_rad=(0.0, 0.0, 0.3))
    a_n = np.array(a_n)
    imu = synth_imu(t, q, a_n=a_n, mag_n=mag_field_ned(1.0, FORLI_DIP_RAD, DECL))
    ref = np.broadcast_to(a_n, (len(t), 3))
    p = mw.MadgwickParams(mag_declination_rad=DECL, gps_accel_average=average)
    fixed = mw.batch(p, imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt, accel_ref_n=ref, q0=q[0])
    plain = mw.batch(p, imu.gyro_b, imu.accel_b, imu.mag_b, imu.dt, q0=q[0])
    # WITHOUT: the gradient walks (at <= 2 beta) to the apparent vertical: the case is real
    assert abs(tilt_error(plain[-1], q[-1]) - math.atan(3.0 / GRAVITY)) < math.radians(1.0)
    # WITH: the corrected observation R^T a_n - f_b is R^T g_n exactly (noise-free sensors),
    # so only the normalised gradient step's chatter 2 beta dt is left. A wrongly rotated GPS
    # acceleration (e.g. Rz(+decl) on one component) leaves an error of 2 sin(decl) |a| =
    # 1.04 m/s^2, an apparent vertical atan(1.04/g) = 6 deg off, reached at 2 beta in ~1.3 s
    assert np.max(tilt_error(fixed, q)) < 2 * p.beta_eff * 0.02
