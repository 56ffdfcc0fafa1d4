"""The one interface every attitude filter and position filter follows.

Attitude filters (``estimators.dcm``, ``.madgwick``, ``.suh``, ``.ferrarese``):

* ``Params``: a frozen dataclass, every field with unit and default, validated in
  ``__post_init__`` (``ValueError`` naming field, expected range and value received).
  Common fields: ``mag_declination_rad`` and ``mag_inclination_rad`` (the earth field the
  filter references, so that its yaw is true north), ``use_gps_accel`` (correct the gravity
  reference with the GPS-derived kinematic acceleration).
* ``Filter(params, q0=None)``: the streaming object. ``update(gyro_b, accel_b, mag_b, dt,
  accel_ref_n=None)`` consumes one sample: gyro rad/s FRD, accel specific force m/s^2 FRD,
  ``mag_b`` in any unit (normalised inside) or ``None`` when no fresh magnetometer sample,
  ``dt`` seconds since the previous sample, ``accel_ref_n`` the kinematic acceleration in NED
  (m/s^2) from GPS velocity when known. Properties ``q_nb`` (4,), ``gyro_bias_b`` (3,),
  ``covariance`` (ndarray or None), ``counters`` (dict of rejected/skipped samples).
  ``update``'s return value is not part of the interface (Suh and Ferrarese return ``q_nb``;
  DCM and Madgwick return nothing, which spares their hot path a DCM-to-quaternion conversion):
  read ``q_nb``.
* ``batch(params, gyro_b, accel_b, mag_b, dt, accel_ref_n=None, q0=None) -> q_nb[N, 4]``:
  arrays over N samples (``mag_b`` rows of NaN where no magnetometer sample), numerically
  identical to calling ``update`` N times.

Position filters (``estimators.position_kalman``, ``.position_ardupilot``; shared pieces in
``estimators.position``):

* ``Params``: a frozen dataclass as above.
* ``Filter(params=None)``: streaming, per sample ``predict(a_n, dt)`` (NED kinematic
  acceleration m/s^2, s), then ``fuse_gps(fix)`` / ``fuse_baro(baro)`` when a GpsFix /
  BaroSample arrives, each returning a ``FuseResult``. Properties ``state`` ``[p_n, v_n]`` (6,)
  m and m/s, ``p_n``, ``v_n``, ``covariance`` (6x6 or None), ``dead_reckoning``, ``origin``,
  ``counters``; ArduPilot's bias is ``accel_correction_n``.
* ``batch(params, a_n, dt, gps=None, baro=None) -> (state[N, 6], dead_reckoning[N])``: GPS
  and baro rows of NaN where no sample, identical to the streaming calls in that order.

Bad-input policy shared by all (docs/attitude_filters.md, "Common policies"; docs/position_and_calibration.md): a sample with a non-finite value is
rejected whole and counted (``counters['nonfinite']``), and so is one with a component beyond
``MAX_ABS_SAMPLE`` in magnitude; ``dt <= 0`` or ``dt > MAX_DT_S`` raises
:class:`BadTimeStep`; an accelerometer norm below ``MIN_ACCEL_NORM`` skips the accelerometer
correction (counted as ``'freefall'``) and a magnetometer norm of zero, or below
``estimators.common.MAG_MIN_RATIO`` (a tenth) of the filter's reference norm, skips the
magnetometer correction (``'mag_zero'``); the state never becomes non-finite.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np

MAX_DT_S = 0.5
"""Largest accepted step between samples, s: beyond it the caller starts a new filter (from the old one's
attitude as q0)."""

MIN_ACCEL_NORM = 0.5
"""Accelerometer norm (m/s^2) below which the sample is treated as free fall."""

MAX_ABS_SAMPLE = 1e9
"""Largest magnitude of any component of a usable sample (gyro rad/s, accel m/s^2, a GPS
acceleration m/s^2, a magnetometer reading in whatever unit it comes): no sensor reads that
(gyros top out near 35 rad/s, high-g accelerometers near 2000 m/s^2, the earth's field is 7e-5 T,
0.7 G, 7e4 nT, a few thousand raw counts). A larger value is a broken sample and is rejected
like a non-finite one: squared, it would overflow (tests/test_fuzz_filters.py found 1e300)."""


class EstimatorError(ValueError):
    """Base of the estimators' typed errors."""


class BadTimeStep(EstimatorError):
    """A non-positive or too-large ``dt`` was given to a filter."""


def check_dt(dt: float) -> float:
    if isinstance(dt, (str, bytes)):
        raise BadTimeStep(f"dt must be a number of seconds, got {dt!r}")
    dt = float(dt)
    if not (0.0 < dt <= MAX_DT_S):
        raise BadTimeStep(f"dt must be in (0, {MAX_DT_S}] s, got {dt!r}; after a gap, start a new filter "
                          "(its start attitude q0 from the old one's q_nb)")
    return dt


def finite_sample(*arrays) -> bool:
    """True when every given array (``None`` skipped) is finite and within ``MAX_ABS_SAMPLE``.
    On Python floats: a 3-vector's check in a sixth of the time of numpy's reductions on it."""
    lim = MAX_ABS_SAMPLE
    for a in arrays:
        if a is None:
            continue
        vals = a.ravel().tolist() if isinstance(a, np.ndarray) else np.asarray(a, dtype=float).ravel().tolist()
        for v in vals:
            if not -lim <= v <= lim:  # NaN fails too
                return False
    return True


MAX_PARAM = 1e9
"""The largest value a positive filter parameter (a variance, a standard deviation, a time
constant) may take. Beyond it the squares and products the filters form at construction
overflow (``init_att_std_rad = 1e300`` raised an OverflowError); 1e9 is far above any physical
value in the parameters' units and its square is still exact to 1 part in 1e16 of itself."""


def is_real(value) -> bool:
    """A real number, Python's or numpy's (np.float32, np.int64...), not a bool."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def plain_numbers(params) -> None:
    """Replace, in a frozen parameters dataclass, every numpy scalar field by the Python number
    it holds (np.float32 -> float, np.int64 -> int), so that a value read from an array or a
    file is taken as it is written and the filters' arithmetic stays in double precision.
    Called first in each ``__post_init__``; the checks then see plain numbers."""
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        if isinstance(v, np.generic) and not isinstance(v, np.bool_):
            if isinstance(v, numbers.Integral):
                object.__setattr__(params, f.name, int(v))
            elif isinstance(v, numbers.Real):
                object.__setattr__(params, f.name, float(v))


def _number(value) -> bool:
    return is_real(value) and math.isfinite(value)


def check_positive(name: str, value, unit: str) -> None:
    """A filter parameter in ``(0, MAX_PARAM]`` (``unit`` for the message), else ``ValueError``."""
    if not (_number(value) and 0.0 < value <= MAX_PARAM):
        raise ValueError(f"{name} must be a number in (0, {MAX_PARAM:g}] {unit}, got {value!r}")


def check_nonneg(name: str, value, unit: str) -> None:
    """A filter parameter in ``[0, MAX_PARAM]``, else ``ValueError``."""
    if not (_number(value) and 0.0 <= value <= MAX_PARAM):
        raise ValueError(f"{name} must be a number in [0, {MAX_PARAM:g}] {unit}, got {value!r}")


MAX_GPS_DELAY_S = 2.0
"""s, the largest ``gps_delay_s`` a filter accepts (the simulator's largest GPS latency)."""


def check_gps_delay(value) -> float:
    """``gps_delay_s`` (the age of a GPS fix when it arrives, s) validated: in [0, 2]."""
    if not (_number(value) and 0.0 <= value <= MAX_GPS_DELAY_S):
        raise ValueError(f"gps_delay_s must be in [0, {MAX_GPS_DELAY_S:g}] s, got {value!r}")
    return float(value)
