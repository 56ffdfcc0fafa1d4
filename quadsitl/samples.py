"""Shared sample types: what the simulator's sensors produce, what the wire carries and what the
estimators consume, all in SI and in the frames of :mod:`quadsitl.frames`.

``sitl`` creates them, ``protocol`` converts them to and from MAVLink/NMEA units, the nodes hand
them to ``estimators``. They are plain frozen dataclasses holding numpy arrays (treat the arrays
as read-only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ImuSample:
    """One IMU frame. ``gyro_b`` rad/s FRD, ``accel_b`` specific force m/s^2 FRD."""

    t_s: float
    gyro_b: np.ndarray
    accel_b: np.ndarray
    temperature_k: float = 288.15


@dataclass(frozen=True)
class MagSample:
    """One magnetometer sample, ``mag_b`` in tesla, FRD."""

    t_s: float
    mag_b: np.ndarray


@dataclass(frozen=True)
class BaroSample:
    """One barometer + thermometer sample: static pressure in Pa, air temperature in K,
    and the pressure altitude (m) the sensor chip would report (standard atmosphere)."""

    t_s: float
    pressure_pa: float
    temperature_k: float
    pressure_alt_m: float = float("nan")


@dataclass(frozen=True)
class GpsFix:
    """One GPS solution. ``fix_type`` as MAVLink GPS_FIX_TYPE (0/1 no fix, 2 = 2D, 3 = 3D).
    ``alt_m`` above mean sea level; ``v_n`` NED m/s; ``eph_m``/``epv_m`` horizontal/vertical
    dilution-scaled accuracy in metres; ``course_rad`` over ground, true, in [0, 2 pi)."""

    t_s: float
    fix_type: int
    lat_deg: float
    lon_deg: float
    alt_m: float
    v_n: np.ndarray
    eph_m: float = 2.0
    epv_m: float = 3.0
    satellites: int = 8
    hdop: float = 1.0
    utc_s: float = 0.0  # seconds since midnight UTC

    @property
    def ground_speed(self) -> float:
        return float(np.hypot(self.v_n[0], self.v_n[1]))

    @property
    def course_rad(self) -> float:
        return float(np.arctan2(self.v_n[1], self.v_n[0]) % (2 * np.pi))


@dataclass(frozen=True)
class TruthState:
    """The simulator's true state at one frame (carried as HIL_STATE_QUATERNION).

    ``p_n`` NED metres from the scenario origin, ``v_n`` m/s, ``a_n`` kinematic acceleration
    m/s^2 (NED, gravity not included), ``q_nb`` unit quaternion, ``omega_b`` rad/s FRD,
    ``lat_deg``/``lon_deg``/``alt_m`` the geodetic position (alt above MSL), ``wind_n`` the
    air's velocity there (NED m/s; the airspeed is ``|v_n - wind_n|``)."""

    t_s: float
    p_n: np.ndarray
    v_n: np.ndarray
    a_n: np.ndarray
    q_nb: np.ndarray
    omega_b: np.ndarray
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    wind_n: tuple = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SensorFrame:
    """Everything one simulator frame emits: the IMU always, the others only when fresh."""

    index: int
    imu: ImuSample
    truth: TruthState
    mag: MagSample | None = None
    baro: BaroSample | None = None
    gps: GpsFix | None = None
    reset: bool = False


@dataclass(frozen=True)
class Estimate:
    """What an estimator node answers for one frame."""

    t_s: float
    q_nb: np.ndarray
    omega_b: np.ndarray = field(default_factory=lambda: np.zeros(3))
    p_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
    v_n: np.ndarray = field(default_factory=lambda: np.zeros(3))
