"""The HIL messages of the sensor link and the estimator's answers, built from and to the shared
sample types of :mod:`quadsitl.samples`.

Encoders return the pymavlink message object (turn it into bytes with
:func:`protocol.mavlink.encode`, which advances the sequence number); decoders take a parsed
message and return SI samples.  Every unit conversion goes through :mod:`protocol.units`.
The fields, bits and what each decoder cannot give back are in docs/protocol.md.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from quadsitl.frames import G_N, geodetic_to_ned, isa_altitude, quat_from_euler, quat_to_dcm, quat_to_euler
from quadsitl.samples import BaroSample, GpsFix, ImuSample, MagSample, TruthState

from protocol import units
from protocol.mavlink import MAVLink, dialect

# HIL_SENSOR.fields_updated (MAVLink HIL_SENSOR_UPDATED_FLAGS)
ACCEL_BITS = 0x7  # xacc, yacc, zacc
GYRO_BITS = 0x38  # xgyro, ygyro, zgyro
MAG_BITS = 0x1C0  # xmag, ymag, zmag
ABS_PRESSURE_BIT = 0x200
DIFF_PRESSURE_BIT = 0x400
PRESSURE_ALT_BIT = 0x800
TEMPERATURE_BIT = 0x1000
BARO_BITS = ABS_PRESSURE_BIT | PRESSURE_ALT_BIT | TEMPERATURE_BIT  # 0x1A00
RESET_BIT = 1 << 31
IMU_BITS = ACCEL_BITS | GYRO_BITS

TIME_BOOT_MS_MAX = 2**32 - 1


class HilDecodeError(ValueError):
    """A message that parsed but cannot be turned into a sample (a required group is missing)."""


def _to(msg_name: str):
    """``conv(field, si_value)``: SI -> wire for one message, through :data:`units.FIELDS`."""

    def conv(field_name: str, si_value):
        return units.to_wire(msg_name, field_name, si_value)

    return conv


def _vec3(v, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"{what}: expected a 3-vector, got shape {a.shape}")
    return a


# ----------------------------------------------------------------------------- HIL_SENSOR

_S = _to("HIL_SENSOR")


def encode_hil_sensor(
    mav: MAVLink,
    imu: ImuSample,
    mag: MagSample | None,
    baro: BaroSample | None,
    time_usec: int,
    reset: bool = False,
):
    """HIL_SENSOR of one frame.  ``fields_updated`` has the IMU bits always, the mag bits only
    if ``mag`` is given, the baro bits (abs pressure, pressure altitude, temperature) only if
    ``baro`` is given, and bit 31 if ``reset``.  ``temperature`` carries the baro temperature, or
    the IMU temperature (without its bit) when there is no baro sample.  A baro sample whose
    ``pressure_alt_m`` is NaN gets the standard-atmosphere altitude of its pressure."""
    del mav  # the message does not depend on the sender; kept for a uniform encoder signature
    time_usec = _check_time_usec(time_usec)
    accel = _vec3(imu.accel_b, "imu.accel_b")
    gyro = _vec3(imu.gyro_b, "imu.gyro_b")
    bits = IMU_BITS
    if mag is not None:
        mag_g = _vec3(mag.mag_b, "mag.mag_b")
        bits |= MAG_BITS
    else:
        mag_g = np.zeros(3)
    if baro is not None:
        pressure_pa = float(baro.pressure_pa)
        temperature_k = float(baro.temperature_k)
        alt_m = float(baro.pressure_alt_m)
        if math.isnan(alt_m):
            alt_m = float(isa_altitude(pressure_pa))
        bits |= BARO_BITS
    else:
        pressure_pa, alt_m = 0.0, 0.0
        temperature_k = float(imu.temperature_k)
    if reset:
        bits |= RESET_BIT
    return dialect.MAVLink_hil_sensor_message(
        time_usec,
        _S("xacc", accel[0]),
        _S("yacc", accel[1]),
        _S("zacc", accel[2]),
        _S("xgyro", gyro[0]),
        _S("ygyro", gyro[1]),
        _S("zgyro", gyro[2]),
        _S("xmag", mag_g[0]),
        _S("ymag", mag_g[1]),
        _S("zmag", mag_g[2]),
        _S("abs_pressure", pressure_pa),
        0.0,  # diff_pressure: no pitot on a quadrotor, bit 0x400 never set
        _S("pressure_alt", alt_m),
        _S("temperature", temperature_k),
        bits,
        0,
    )


def decode_hil_sensor(msg) -> tuple[ImuSample, MagSample | None, BaroSample | None, bool]:
    """``(imu, mag or None, baro or None, reset)`` of a HIL_SENSOR; groups whose bits are not
    all set come back as ``None``.  Raises :class:`HilDecodeError` without the IMU bits."""
    bits = int(msg.fields_updated)
    if bits & IMU_BITS != IMU_BITS:
        raise HilDecodeError(
            f"HIL_SENSOR: expected the accel and gyro bits 0x{IMU_BITS:x} in fields_updated, got 0x{bits:x}"
        )
    f = units.FIELDS["HIL_SENSOR"]
    t_s = f["time_usec"].from_wire(msg.time_usec)
    temperature_k = f["temperature"].from_wire(msg.temperature)
    imu = ImuSample(
        t_s=t_s,
        gyro_b=np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float),
        accel_b=np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float),
        temperature_k=temperature_k,
    )
    mag = None
    if bits & MAG_BITS == MAG_BITS:
        mag = MagSample(t_s=t_s, mag_b=np.array([f["xmag"].from_wire(x) for x in (msg.xmag, msg.ymag, msg.zmag)]))
    baro = None
    if bits & BARO_BITS == BARO_BITS:
        baro = BaroSample(
            t_s=t_s,
            pressure_pa=f["abs_pressure"].from_wire(msg.abs_pressure),
            temperature_k=temperature_k,
            pressure_alt_m=float(msg.pressure_alt),
        )
    return imu, mag, baro, bool(bits & RESET_BIT)


# ----------------------------------------------------------------------------- the plan's mission start

MISSION_START_NAME = "MIS_START"
"""NAMED_VALUE_FLOAT the simulator sends with its first frame: s from that frame at which the
plan's mission starts (take-off and settling done), the moment `fly` scores from; a replay of the
recording scores from it by default. Estimators ignore it."""


def encode_mission_start(mav: MAVLink, mission_start_s: float, time_usec: int):
    time_usec = _check_time_usec(time_usec)
    return dialect.MAVLink_named_value_float_message(time_boot_ms_of_frame(time_usec),
                                                     MISSION_START_NAME.encode("ascii"), float(mission_start_s))


# ----------------------------------------------------------------------------- the NMEA second's marker

NMEA_SECOND_NAME = "NMEA_B"
"""NAMED_VALUE_INT the simulator adds to a frame in lock-step when it wrote a GPS second to its
NMEA serial line (unpaced) just before that frame: the value is the second's byte count. An
estimator reading that line (`estimate --gps-serial`) waits for the second's GGA + VTG before
it processes the frame, because a pty delivers a write up to milliseconds later (docs/nmea_serial.md,
"Lock-step over a pty"). Others ignore it."""


def encode_nmea_second(mav: MAVLink, n_bytes: int, time_usec: int):
    time_usec = _check_time_usec(time_usec)
    if not (isinstance(n_bytes, int) and 0 < n_bytes < 2**31):
        raise ValueError(f"n_bytes must be an int in [1, 2^31), got {n_bytes!r}")
    return dialect.MAVLink_named_value_int_message(time_boot_ms_of_frame(time_usec),
                                                   NMEA_SECOND_NAME.encode("ascii"), n_bytes)


def is_nmea_second(msg) -> bool:
    """True for the simulator's NMEA second marker (:data:`NMEA_SECOND_NAME`)."""
    name = msg.name if isinstance(msg.name, str) else msg.name.decode("ascii", "replace")
    return msg.get_type() == "NAMED_VALUE_INT" and name.split("\0", 1)[0] == NMEA_SECOND_NAME


SERIAL_GPS_CHUNK = 70  # SERIAL_CONTROL's data[70]
SERIAL_GPS_WRITE_COMPONENT = dialect.MAV_COMP_ID_GPS
"""Source component of the simulator's tlog copy: the bytes the GPS wrote to its line, each
second's just before the frame it belongs to."""
SERIAL_GPS_READ_COMPONENT = dialect.MAV_COMP_ID_UART_BRIDGE
"""Source component of the estimator's tlog copy (`estimate --tlog`): the bytes its serial input
read on each frame, stamped with that frame's time."""


def encode_serial_gps(mav: MAVLink, data: bytes, baud: int) -> list:
    """NMEA serial line bytes as SERIAL_CONTROL records (device GPS1, flag REPLY: data coming
    from the device; ``baud`` the line's; 70 B each): what a tlog keeps of that line, never sent
    on the sensor link, so that a flight whose estimator read the GPS from the line (`--gps
    nmea`, `--gps-serial`) can be replayed with the fixes it got (docs/replay.md). The simulator
    records what it wrote (from :data:`SERIAL_GPS_WRITE_COMPONENT`), the estimator what it read
    (from :data:`SERIAL_GPS_READ_COMPONENT`); ``mav`` is not used (the caller encodes)."""
    del mav
    if not isinstance(data, (bytes, bytearray)):
        raise ValueError(f"data must be bytes, got {type(data).__name__}")
    if isinstance(baud, bool) or not (isinstance(baud, int) and 0 < baud < 2**32):
        raise ValueError(f"baud must be an int in [1, 2^32), got {baud!r}")
    out = []
    for k in range(0, len(data), SERIAL_GPS_CHUNK):
        chunk = bytes(data[k:k + SERIAL_GPS_CHUNK])
        out.append(dialect.MAVLink_serial_control_message(
            dialect.SERIAL_CONTROL_DEV_GPS1, dialect.SERIAL_CONTROL_FLAG_REPLY, 0, baud, len(chunk),
            list(chunk) + [0] * (SERIAL_GPS_CHUNK - len(chunk))))
    return out


def serial_gps_bytes(msg) -> bytes | None:
    """The line bytes of one :func:`encode_serial_gps` record; None for any other message
    (another device, a request rather than a reply, another type)."""
    if msg.get_type() != "SERIAL_CONTROL" or msg.device != dialect.SERIAL_CONTROL_DEV_GPS1:
        return None
    if not msg.flags & dialect.SERIAL_CONTROL_FLAG_REPLY:
        return None
    n = max(0, min(int(msg.count), SERIAL_GPS_CHUNK))
    return bytes(msg.data[:n])  # a list of ints or bytes, as the dialect decodes it


# ----------------------------------------------------------------------------- HIL_GPS

_G = _to("HIL_GPS")


def encode_hil_gps(mav: MAVLink, fix: GpsFix, time_usec: int):
    """HIL_GPS of a fix: degE7, alt mm MSL, eph/epv cm (65535 if NaN), vel = ground speed cm/s,
    vn/ve/vd cm/s, cog centidegrees in [0, 35999] (65535 when the ground speed rounds to
    0 cm/s and the course is undefined), satellites, fix_type as given.

    A report without a position (fix_type 0 or 1: before the first fix, in a blackout; the
    simulator's are NaN) goes out with common.xml's "unknown" values: lat, lon, alt and the
    velocity components 0, vel, eph, epv and cog 65535, the fix type and satellites as given.
    A 2D/3D fix with a non-finite position is refused (a fix must say where it is)."""
    del mav
    time_usec = _check_time_usec(time_usec)
    if int(fix.fix_type) < 2:
        u = units.UINT16_UNKNOWN
        return dialect.MAVLink_hil_gps_message(
            time_usec, int(fix.fix_type), 0, 0, 0, u, u, u, 0, 0, 0, u,
            _G("satellites_visible", fix.satellites), 0, 0,
        )
    v_n = _vec3(fix.v_n, "fix.v_n")
    vel_cms = _G("vel", fix.ground_speed)
    course = fix.course_rad if vel_cms > 0 else None
    return dialect.MAVLink_hil_gps_message(
        time_usec,
        int(fix.fix_type),
        _G("lat", fix.lat_deg),
        _G("lon", fix.lon_deg),
        _G("alt", fix.alt_m),
        _G("eph", fix.eph_m),
        _G("epv", fix.epv_m),
        vel_cms,
        _G("vn", v_n[0]),
        _G("ve", v_n[1]),
        _G("vd", v_n[2]),
        _G("cog", course),
        _G("satellites_visible", fix.satellites),
        0,  # id: the first GPS
        0,  # yaw: 0 = not available
    )


def decode_hil_gps(msg) -> GpsFix:
    """GpsFix of a HIL_GPS.  HIL_GPS has no HDOP of its own (eph is the accuracy), so ``hdop``
    comes back NaN; ``utc_s`` is not carried and stays 0.  A report without a fix (fix_type 0
    or 1) comes back with NaN position, velocity and accuracies."""
    f = units.FIELDS["HIL_GPS"]
    if int(msg.fix_type) < 2:
        # no position (the zeros are MAVLink's "unknown"): NaN, as the simulator's no-fix report
        nan = math.nan
        return GpsFix(
            t_s=f["time_usec"].from_wire(msg.time_usec), fix_type=int(msg.fix_type), lat_deg=nan, lon_deg=nan,
            alt_m=nan, v_n=np.full(3, nan), eph_m=nan, epv_m=nan, satellites=int(msg.satellites_visible), hdop=nan,
        )
    return GpsFix(
        t_s=f["time_usec"].from_wire(msg.time_usec),
        fix_type=int(msg.fix_type),
        lat_deg=f["lat"].from_wire(msg.lat),
        lon_deg=f["lon"].from_wire(msg.lon),
        alt_m=f["alt"].from_wire(msg.alt),
        v_n=np.array([f["vn"].from_wire(msg.vn), f["ve"].from_wire(msg.ve), f["vd"].from_wire(msg.vd)]),
        eph_m=f["eph"].from_wire(msg.eph),
        epv_m=f["epv"].from_wire(msg.epv),
        satellites=int(msg.satellites_visible),
        hdop=math.nan,
    )


# ----------------------------------------------------------------------------- HIL_STATE_QUATERNION

_T = _to("HIL_STATE_QUATERNION")


def specific_force_b(truth: TruthState) -> np.ndarray:
    """``f_b = R_nb^T (a_n - g_n)`` (m/s^2): what an ideal accelerometer at the centre of mass
    reads, the quantity HIL_STATE_QUATERNION's x/y/zacc carry (in mG)."""
    r_nb = quat_to_dcm(truth.q_nb)
    return r_nb.T @ (_vec3(truth.a_n, "truth.a_n") - G_N)


def encode_hil_state_quaternion(
    mav: MAVLink, truth: TruthState, time_usec: int, true_airspeed_mps: float | None = None
):
    """HIL_STATE_QUATERNION of the true state: quaternion, body rates, lat/lon degE7, ``alt`` =
    MSL altitude in mm (``truth.alt_m``, not the local down coordinate), NED velocity cm/s,
    airspeeds cm/s (default: |v_n - wind_n|, the speed through the air; indicated = true) and x/y/zacc = body specific
    force in mG (see :func:`specific_force_b`)."""
    del mav
    time_usec = _check_time_usec(time_usec)
    q = np.asarray(truth.q_nb, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"truth.q_nb: expected a quaternion of shape (4,), got {q.shape}")
    w = _vec3(truth.omega_b, "truth.omega_b")
    v = _vec3(truth.v_n, "truth.v_n")
    f_b = specific_force_b(truth)
    # through the simulated air (v - 0 is v exactly: still air gives |v_n| bit for bit)
    tas = float(np.linalg.norm(v - np.asarray(truth.wind_n, dtype=float))) if true_airspeed_mps is None \
        else float(true_airspeed_mps)
    return dialect.MAVLink_hil_state_quaternion_message(
        time_usec,
        [float(x) for x in q],
        _T("rollspeed", w[0]),
        _T("pitchspeed", w[1]),
        _T("yawspeed", w[2]),
        _T("lat", truth.lat_deg),
        _T("lon", truth.lon_deg),
        _T("alt", truth.alt_m),
        _T("vx", v[0]),
        _T("vy", v[1]),
        _T("vz", v[2]),
        _T("ind_airspeed", tas),
        _T("true_airspeed", tas),
        _T("xacc", f_b[0]),
        _T("yacc", f_b[1]),
        _T("zacc", f_b[2]),
    )


def decode_hil_state_quaternion(msg, origin: tuple[float, float, float] | None = None) -> TruthState:
    """TruthState of a HIL_STATE_QUATERNION.

    ``p_n`` is not on the wire: it is rebuilt from lat/lon/alt relative to ``origin``
    ((lat deg, lon deg, alt m MSL), flat earth as in :func:`quadsitl.frames.geodetic_to_ned`),
    or NaN without an origin.  ``a_n = R_nb f_b + g_n`` from the mG specific force: good to the
    mG quantisation (about 0.01 m/s^2 per axis) and only within +-32.767 g; it is not the
    simulator's a_n bit for bit."""
    f = units.FIELDS["HIL_STATE_QUATERNION"]
    q = np.array(msg.attitude_quaternion, dtype=float)
    lat = f["lat"].from_wire(msg.lat)
    lon = f["lon"].from_wire(msg.lon)
    alt = f["alt"].from_wire(msg.alt)
    f_b = np.array([f["xacc"].from_wire(a) for a in (msg.xacc, msg.yacc, msg.zacc)])
    a_n = quat_to_dcm(q) @ f_b + G_N
    p_n = np.full(3, np.nan) if origin is None else geodetic_to_ned(lat, lon, alt, origin)
    return TruthState(
        t_s=f["time_usec"].from_wire(msg.time_usec),
        p_n=p_n,
        v_n=np.array([f["vx"].from_wire(msg.vx), f["vy"].from_wire(msg.vy), f["vz"].from_wire(msg.vz)]),
        a_n=a_n,
        q_nb=q,
        omega_b=np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
        lat_deg=lat,
        lon_deg=lon,
        alt_m=alt,
    )


# ----------------------------------------------------------------------------- estimator answers


class AttitudeAnswer(NamedTuple):
    time_boot_ms: int
    q_nb: np.ndarray
    omega_b: np.ndarray


class PositionAnswer(NamedTuple):
    time_boot_ms: int
    p_n: np.ndarray
    v_n: np.ndarray


def time_boot_ms_of_frame(time_usec: int) -> int:
    """The lock-step key of a frame: ``time_usec // 1000``.  The answer for frame k carries it as
    ``time_boot_ms``; unique per frame while frames are at least 1 ms apart (<= 1 kHz; the
    default 250 Hz frames are 4 ms apart)."""
    ms = _check_time_usec(time_usec) // 1000
    if ms > TIME_BOOT_MS_MAX:
        raise ValueError(f"time_usec: expected at most {TIME_BOOT_MS_MAX} ms (uint32, 49.7 days), got {ms} ms")
    return ms


def _check_ms(time_boot_ms: int) -> int:
    if isinstance(time_boot_ms, bool) or not isinstance(time_boot_ms, (int, np.integer)):
        raise ValueError(f"time_boot_ms: expected an integer, got {time_boot_ms!r}")
    if not 0 <= time_boot_ms <= TIME_BOOT_MS_MAX:
        raise ValueError(f"time_boot_ms: expected an integer in [0, {TIME_BOOT_MS_MAX}], got {time_boot_ms}")
    return int(time_boot_ms)


def _check_time_usec(time_usec: int) -> int:
    if isinstance(time_usec, bool) or not isinstance(time_usec, (int, np.integer)):
        raise ValueError(f"time_usec: expected an integer number of microseconds, got {time_usec!r}")
    if not 0 <= time_usec < 2**64:
        raise ValueError(f"time_usec: expected an integer in [0, 2**64), got {time_usec}")
    return int(time_usec)


def encode_attitude_quaternion(mav: MAVLink, time_boot_ms: int, q_nb, omega_b):
    """ATTITUDE_QUATERNION: q1..q4 = w, x, y, z of ``q_nb``; body rates rad/s; no repr offset."""
    del mav
    q = np.asarray(q_nb, dtype=float)
    if q.shape != (4,):
        raise ValueError(f"q_nb: expected a quaternion of shape (4,), got {q.shape}")
    w = _vec3(omega_b, "omega_b")
    return dialect.MAVLink_attitude_quaternion_message(
        _check_ms(time_boot_ms), q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
    )


def decode_attitude_quaternion(msg) -> AttitudeAnswer:
    return AttitudeAnswer(
        int(msg.time_boot_ms),
        np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float),
        np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
    )


def encode_attitude(mav: MAVLink, time_boot_ms: int, q_nb, omega_b):
    """ATTITUDE: ZYX Euler angles of ``q_nb`` (rad, :func:`quadsitl.frames.quat_to_euler`)."""
    del mav
    roll, pitch, yaw = quat_to_euler(q_nb)
    w = _vec3(omega_b, "omega_b")
    return dialect.MAVLink_attitude_message(_check_ms(time_boot_ms), roll, pitch, yaw, w[0], w[1], w[2])


def decode_attitude(msg) -> AttitudeAnswer:
    """ATTITUDE back to ``q_nb`` (via :func:`quadsitl.frames.quat_from_euler`, scalar part >= 0)."""
    return AttitudeAnswer(
        int(msg.time_boot_ms),
        quat_from_euler(msg.roll, msg.pitch, msg.yaw),
        np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
    )


def encode_local_position_ned(mav: MAVLink, time_boot_ms: int, p_n, v_n):
    """LOCAL_POSITION_NED: position m and velocity m/s in the local NED frame."""
    del mav
    p = _vec3(p_n, "p_n")
    v = _vec3(v_n, "v_n")
    return dialect.MAVLink_local_position_ned_message(_check_ms(time_boot_ms), p[0], p[1], p[2], v[0], v[1], v[2])


def decode_local_position_ned(msg) -> PositionAnswer:
    return PositionAnswer(
        int(msg.time_boot_ms),
        np.array([msg.x, msg.y, msg.z], dtype=float),
        np.array([msg.vx, msg.vy, msg.vz], dtype=float),
    )


def encode_global_position_int(mav: MAVLink, time_boot_ms: int, lat_deg: float, lon_deg: float, alt_m: float,
                               relative_alt_m: float, v_n, heading_rad: float):
    """GLOBAL_POSITION_INT: degE7, alt mm MSL, relative_alt mm above home, velocity cm/s NED,
    heading cdeg (0..35999)."""
    del mav
    g = "GLOBAL_POSITION_INT"
    v = _vec3(v_n, "v_n")
    w = units.to_wire
    return dialect.MAVLink_global_position_int_message(
        int(time_boot_ms), w(g, "lat", lat_deg), w(g, "lon", lon_deg), w(g, "alt", alt_m),
        w(g, "relative_alt", relative_alt_m), w(g, "vx", float(v[0])), w(g, "vy", float(v[1])),
        w(g, "vz", float(v[2])), w(g, "hdg", heading_rad),
    )
