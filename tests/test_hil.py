"""HIL messages and estimator answers: bits, units, and encode -> bytes -> pymavlink parse ->
decode round trips within wire precision."""

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from protocol import hil
from protocol.mavlink import Decoder, dialect, encode, make_mav
from quadsitl.frames import GRAVITY, ned_to_geodetic, quat_normalize
from quadsitl.samples import BaroSample, GpsFix, ImuSample, MagSample, TruthState

F32_REL = 2.0**-24  # half an ulp of float32, relative: the wire precision of every float field


def f32(x):
    return np.asarray(x, dtype=np.float32).astype(float)


def through_pymavlink(msg, mav=None):
    """Encode with our helper, parse with a separate pymavlink instance (the oracle parser)."""
    mav = mav or make_mav(1, 1)
    buf = encode(mav, msg)
    parser = dialect.MAVLink(None)
    parsed = parser.parse_buffer(buf)
    assert parsed is not None and len(parsed) == 1
    assert parsed[0].get_type() == msg.get_type()
    return parsed[0]


@pytest.fixture
def rng():
    return np.random.default_rng(20140704)


def random_imu(rng, t_s=1.234):
    return ImuSample(t_s, rng.normal(0, 1.0, 3), rng.normal(0, 5.0, 3) + [0, 0, -GRAVITY], 300.0)


def random_q(rng):
    return quat_normalize(rng.normal(size=4))


# ----------------------------------------------------------------------------- HIL_SENSOR


@pytest.mark.parametrize(
    "with_mag, with_baro, reset, expected",
    [
        (False, False, False, 0x3F),
        (True, False, False, 0x1FF),
        (False, True, False, 0x1A3F),
        (True, True, False, 0x1BFF),
        (True, True, True, 0x80001BFF),
    ],
)
def test_fields_updated_bits(rng, with_mag, with_baro, reset, expected):
    imu = random_imu(rng)
    mag = MagSample(imu.t_s, np.array([2e-5, 1e-6, 4e-5])) if with_mag else None
    baro = BaroSample(imu.t_s, 100000.0, 290.0, 110.0) if with_baro else None
    msg = hil.encode_hil_sensor(make_mav(1, 1), imu, mag, baro, 1234000, reset=reset)
    assert msg.fields_updated == expected
    parsed = through_pymavlink(msg)
    imu2, mag2, baro2, reset2 = hil.decode_hil_sensor(parsed)
    assert (mag2 is not None, baro2 is not None, reset2) == (with_mag, with_baro, reset)


def test_hil_sensor_round_trip(rng):
    mav = make_mav(1, 1)
    for k in range(50):
        time_usec = 4000 * k + 17
        imu = random_imu(rng, time_usec / 1e6)
        mag = MagSample(imu.t_s, rng.normal(0, 3e-5, 3))
        baro = BaroSample(imu.t_s, rng.uniform(90000, 102000), rng.uniform(260, 310), rng.uniform(-100, 900))
        msg = through_pymavlink(hil.encode_hil_sensor(mav, imu, mag, baro, time_usec), mav)
        imu2, mag2, baro2, reset = hil.decode_hil_sensor(msg)
        assert imu2.t_s * 1e6 == pytest.approx(time_usec, abs=1e-6)
        np.testing.assert_array_equal(imu2.accel_b, f32(imu.accel_b))  # m/s/s, float32 on the wire
        np.testing.assert_array_equal(imu2.gyro_b, f32(imu.gyro_b))
        np.testing.assert_allclose(mag2.mag_b, mag.mag_b, rtol=2 * F32_REL)  # gauss float32, /1e4
        assert baro2.pressure_pa == pytest.approx(baro.pressure_pa, rel=2 * F32_REL)  # hPa float32
        # degC float32: absolute error at most half an ulp of |degC| < 64 -> 2**-19 K
        assert baro2.temperature_k == pytest.approx(baro.temperature_k, abs=2.0**-18)
        assert baro2.pressure_alt_m == pytest.approx(baro.pressure_alt_m, rel=F32_REL, abs=1e-6)
        assert imu2.temperature_k == baro2.temperature_k  # documented: one temperature field
        assert not reset


def test_hil_sensor_wire_units(rng):
    # accel m/s^2 specific force FRD as is, mag gauss, pressure hPa, temperature degC
    imu = ImuSample(0.0, np.zeros(3), np.array([0.0, 0.0, -GRAVITY]))
    msg = hil.encode_hil_sensor(
        make_mav(1, 1), imu, MagSample(0.0, np.array([2.3e-5, 0.0, 4.1e-5])), BaroSample(0.0, 101325.0, 288.15), 0
    )
    assert msg.zacc == -GRAVITY
    assert (msg.xmag, msg.zmag) == pytest.approx((0.23, 0.41), rel=1e-12)
    assert msg.abs_pressure == pytest.approx(1013.25, rel=1e-12)
    assert msg.temperature == pytest.approx(15.0, abs=1e-12)
    # NaN pressure altitude is filled with the ISA altitude of the pressure: 0 m at 101325 Pa
    assert msg.pressure_alt == pytest.approx(0.0, abs=1e-9)
    assert msg.diff_pressure == 0.0


def test_hil_sensor_without_imu_bits_is_an_error(rng):
    msg = hil.encode_hil_sensor(make_mav(1, 1), random_imu(rng), None, None, 0)
    msg.fields_updated = hil.MAG_BITS
    with pytest.raises(hil.HilDecodeError, match="0x3f"):
        hil.decode_hil_sensor(msg)


def test_time_usec_must_be_integer(rng):
    with pytest.raises(ValueError, match="time_usec"):
        hil.encode_hil_sensor(make_mav(1, 1), random_imu(rng), None, None, 0.004)


# ----------------------------------------------------------------------------- HIL_GPS


def test_hil_gps_round_trip(rng):
    mav = make_mav(1, 1)
    for _ in range(50):
        fix = GpsFix(
            t_s=rng.uniform(0, 1000),
            fix_type=3,
            lat_deg=rng.uniform(-89, 89),
            lon_deg=rng.uniform(-179, 179),
            alt_m=rng.uniform(-100, 3000),
            v_n=rng.normal(0, 8, 3),
            eph_m=rng.uniform(0.5, 20),
            epv_m=rng.uniform(0.5, 30),
            satellites=int(rng.integers(4, 15)),
        )
        time_usec = int(round(fix.t_s * 1e6))
        fix2 = hil.decode_hil_gps(through_pymavlink(hil.encode_hil_gps(mav, fix, time_usec), mav))
        assert abs(fix2.lat_deg - fix.lat_deg) <= 0.5e-7 + 1e-12  # degE7, rounded
        assert abs(fix2.lon_deg - fix.lon_deg) <= 0.5e-7 + 1e-12
        assert abs(fix2.alt_m - fix.alt_m) <= 0.5e-3 + 1e-12  # mm
        assert np.all(np.abs(fix2.v_n - fix.v_n) <= 0.005 + 1e-12)  # cm/s
        assert abs(fix2.eph_m - fix.eph_m) <= 0.005 + 1e-12  # cm
        assert abs(fix2.epv_m - fix.epv_m) <= 0.005 + 1e-12
        assert (fix2.fix_type, fix2.satellites) == (3, fix.satellites)
        assert math.isnan(fix2.hdop)  # not carried by HIL_GPS


def test_hil_gps_pitfalls():
    fix = GpsFix(0.0, 3, 44.22, 12.04, 35.0, np.array([3.0, 3.0 * math.tan(math.radians(12.347)), 0.1]), 1.0, 1.5)
    msg = hil.encode_hil_gps(make_mav(1, 1), fix, 0)
    assert (msg.eph, msg.epv) == (100, 150)  # cm, not m (1 would mean 1 cm)
    assert msg.cog == 1235  # centidegrees, rounded; not 1200 (whole degrees) nor 1234 (truncated)
    assert msg.vel == round(100 * fix.ground_speed)  # ground speed, horizontal only
    assert msg.alt == 35000  # mm MSL
    assert (msg.lat, msg.lon) == (442200000, 120400000)


def test_hil_gps_course_unknown_at_rest():
    fix = GpsFix(0.0, 3, 44.22, 12.04, 35.0, np.array([0.001, -0.002, 0.3]))
    msg = hil.encode_hil_gps(make_mav(1, 1), fix, 0)
    assert msg.vel == 0 and msg.cog == 65535


# ----------------------------------------------------------------------------- HIL_STATE_QUATERNION


def random_truth(rng, t_s=2.0):
    origin = (44.22, 12.04, 30.0)
    p_n = rng.uniform(-500, 500, 3)
    lat, lon, alt = ned_to_geodetic(p_n, origin)
    return (
        TruthState(
            t_s,
            p_n,
            rng.normal(0, 5, 3),
            rng.normal(0, 3, 3),
            random_q(rng),
            rng.normal(0, 1, 3),
            float(lat),
            float(lon),
            float(alt),
        ),
        origin,
    )


def test_hil_state_quaternion_round_trip(rng):
    mav = make_mav(1, 1)
    for _ in range(50):
        truth, origin = random_truth(rng)
        msg = through_pymavlink(hil.encode_hil_state_quaternion(mav, truth, 2_000_000), mav)
        t2 = hil.decode_hil_state_quaternion(msg, origin=origin)
        np.testing.assert_array_equal(t2.q_nb, f32(truth.q_nb))
        np.testing.assert_array_equal(t2.omega_b, f32(truth.omega_b))
        assert np.all(np.abs(t2.v_n - truth.v_n) <= 0.005 + 1e-12)
        assert abs(t2.alt_m - truth.alt_m) <= 0.5e-3 + 1e-9
        # p_n from degE7: half an LSB is 0.5e-7 deg * 111.3 km/deg = 5.6 mm north, less east
        assert np.all(np.abs(t2.p_n[:2] - truth.p_n[:2]) <= 6e-3)
        assert abs(t2.p_n[2] - truth.p_n[2]) <= 0.5e-3 + 1e-9
        # a_n back from mG: each body axis within half an mG (4.9e-3 m/s^2); a rotation keeps the
        # error vector's norm, so each NED axis is within sqrt(3) * 4.9e-3, plus float32 q error
        assert np.all(np.abs(t2.a_n - truth.a_n) <= math.sqrt(3) * 0.5e-3 * GRAVITY + 1e-4)


def test_hil_state_alt_is_msl_and_accel_is_milli_g_specific_force():
    # level, at rest, 20 m above an origin at 100 m MSL
    truth = TruthState(
        t_s=0.0,
        p_n=np.array([0, 0, -20.0]),
        v_n=np.zeros(3),
        a_n=np.zeros(3),
        q_nb=np.array([1.0, 0, 0, 0]),
        omega_b=np.zeros(3),
        lat_deg=44.22,
        lon_deg=12.04,
        alt_m=120.0,
    )
    msg = hil.encode_hil_state_quaternion(make_mav(1, 1), truth, 0)
    assert msg.alt == 120000  # MSL mm, not the local down coordinate (-20 m)
    assert (msg.xacc, msg.yacc, msg.zacc) == (0, 0, -1000)  # specific force of rest: -1 g along body z
    assert math.isnan(hil.decode_hil_state_quaternion(msg).p_n[0])  # no origin, no p_n


def test_hil_state_specific_force_against_scipy(rng):
    truth, _ = random_truth(rng)
    r = Rotation.from_quat(truth.q_nb, scalar_first=True)  # body -> NED
    expected = r.inv().apply(truth.a_n - np.array([0, 0, GRAVITY]))
    np.testing.assert_allclose(hil.specific_force_b(truth), expected, atol=1e-12)


# ----------------------------------------------------------------------------- answers


def test_attitude_quaternion_round_trip(rng):
    q, w = random_q(rng), rng.normal(size=3)
    msg = through_pymavlink(hil.encode_attitude_quaternion(make_mav(1, 1), 1234, q, w))
    ans = hil.decode_attitude_quaternion(msg)
    assert ans.time_boot_ms == 1234
    np.testing.assert_array_equal(ans.q_nb, f32(q))
    np.testing.assert_array_equal(ans.omega_b, f32(w))


def test_attitude_euler_against_scipy(rng):
    for _ in range(20):
        q, w = random_q(rng), rng.normal(size=3)
        msg = through_pymavlink(hil.encode_attitude(make_mav(1, 1), 40, q, w))
        yaw, pitch, roll = Rotation.from_quat(q, scalar_first=True).as_euler("ZYX")
        np.testing.assert_allclose([msg.roll, msg.pitch, msg.yaw], [roll, pitch, yaw], rtol=F32_REL, atol=1e-6)
        ans = hil.decode_attitude(msg)
        # float32 angles: the rotation comes back within ~1e-6 rad
        err = Rotation.from_quat(ans.q_nb, scalar_first=True) * Rotation.from_quat(q, scalar_first=True).inv()
        assert err.magnitude() < 2e-6


def test_local_position_round_trip(rng):
    p, v = rng.normal(0, 100, 3), rng.normal(0, 5, 3)
    ans = hil.decode_local_position_ned(through_pymavlink(hil.encode_local_position_ned(make_mav(1, 1), 7, p, v)))
    assert ans.time_boot_ms == 7
    np.testing.assert_array_equal(ans.p_n, f32(p))
    np.testing.assert_array_equal(ans.v_n, f32(v))


def test_lockstep_key_unique_at_250_hz_not_at_2_khz():
    keys_250 = [hil.time_boot_ms_of_frame(4000 * k) for k in range(100_000)]
    assert len(set(keys_250)) == len(keys_250)
    keys_2k = [hil.time_boot_ms_of_frame(500 * k) for k in range(100)]
    assert len(set(keys_2k)) == 50  # two frames share each ms: the key needs frames >= 1 ms apart
    assert hil.time_boot_ms_of_frame(3999) == 3
    with pytest.raises(ValueError, match="uint32"):
        hil.time_boot_ms_of_frame(2**32 * 1000)


# ----------------------------------------------------------------------------- mavlink helpers


def test_encode_advances_sequence_but_pack_does_not():
    mav = make_mav(7, 1)
    msg = hil.encode_attitude_quaternion(mav, 0, [1, 0, 0, 0], [0, 0, 0])
    a, b = msg.pack(mav), msg.pack(mav)
    assert a[4] == b[4] == 0  # pitfall: pack() leaves seq alone
    seqs = [encode(mav, msg)[4] for _ in range(300)]
    assert seqs[:3] == [0, 1, 2] and seqs[256] == 0 and mav.seq == 300 % 256
    assert a[5] == 7  # source system in the header


def test_decoder_counts_and_skips_garbage(rng):
    mav = make_mav(1, 1)
    packets = [encode(mav, hil.encode_attitude_quaternion(mav, k, [1, 0, 0, 0], [0, 0, 0])) for k in range(200)]
    dec = Decoder()
    got = []
    for p in packets:
        garbage = rng.integers(0, 256, int(rng.integers(0, 20)), dtype=np.uint8).tobytes()
        garbage = garbage.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00")  # no fake frame starts
        got += dec.feed(garbage + p)
    assert [m.time_boot_ms for m in got] == list(range(200))
    assert dec.stats.bad_data > 0 and dec.stats.bad_crc == 0
    # a flipped payload byte is a bad CRC, counted; the next packet still decodes
    bad = bytearray(packets[0])
    bad[12] ^= 0xFF
    out = dec.feed(bytes(bad) + packets[1])
    assert [m.time_boot_ms for m in out] == [1] and dec.stats.bad_crc == 1
    # random bytes never raise
    for _ in range(50):
        dec.feed(rng.integers(0, 256, 300, dtype=np.uint8).tobytes())


def test_decode_datagram_drops_a_truncated_tail():
    mav = make_mav(1, 1)
    p = [encode(mav, hil.encode_attitude_quaternion(mav, k, [1, 0, 0, 0], [0, 0, 0])) for k in range(3)]
    dec = Decoder()
    assert [m.time_boot_ms for m in dec.decode_datagram(p[0] + p[1][:10])] == [0]
    assert dec.stats.truncated == 1
    assert [m.time_boot_ms for m in dec.decode_datagram(p[2])] == [2]  # not swallowed by the tail


def test_library_does_not_import_mavutil():
    code = (
        "import os, sys; import protocol.mavlink, protocol.units, protocol.hil, protocol.tlog, protocol.transport; "
        "print('pymavlink.mavutil' in sys.modules, 'MAVLINK20' in os.environ, 'MAVLINK_DIALECT' in os.environ)"
    )
    env = {k: v for k, v in __import__("os").environ.items() if k not in ("MAVLINK20", "MAVLINK_DIALECT")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split() == ["False", "False", "False"]


def test_decode_selected_decodes_only_what_is_asked_and_falls_back_on_odd_datagrams():
    from protocol.mavlink import Decoder, dialect, encode, make_mav

    a, b = make_mav(1, 1), make_mav(1, 201)
    msg = dialect.MAVLink_attitude_quaternion_message(40, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3, [0, 0, 0, 0])
    data = encode(a, msg) + encode(b, msg)
    dec = Decoder()
    got, rest = dec.decode_selected(data, lambda comp, msgid: comp == 1)
    assert [m.get_srcComponent() for m in got] == [1] and len(rest) == 1
    assert Decoder().decode_datagram(b"".join(rest))[0].get_srcComponent() == 201
    # a corrupted packet is counted and skipped, the next one still decodes
    bad = bytearray(data)
    bad[12] ^= 0x55
    got, rest = dec.decode_selected(bytes(bad), lambda comp, msgid: True)
    assert [m.get_srcComponent() for m in got] == [201] and dec.stats.bad_crc == 1
    # garbage in front: not cleanly framed, so the robust full decoder takes it
    got, rest = dec.decode_selected(b"\x00\x01" + data, lambda comp, msgid: False)
    assert len(got) == 2 and rest == []


def test_serial_gps_records_round_trip_and_reach_their_frame(tmp_path):
    # the NMEA line's bytes kept in the simulator's tlog (SERIAL_CONTROL, device GPS1, flag REPLY,
    # 70 B per record) come back whole, in order, on the frame recorded at the same time; other
    # SERIAL_CONTROL traffic (another device, a request) is not taken for the line
    from protocol.logsource import open_log
    from protocol.mavlink import dialect, encode, make_mav
    from protocol.tlog import TlogWriter
    from quadsitl.samples import ImuSample

    mav = make_mav(1, 1)
    second = b"$GPGGA,100000.00,4413.0000,N,01202.0000,E,1,07,1.0,30.0,M,0.0,M,,*00\r\n" * 3 + b"$GP"
    assert len(second) == 210 + 3  # three records of 70 B and one of 3
    recs = hil.encode_serial_gps(mav, second, 4800)
    assert [r.count for r in recs] == [70, 70, 70, 3] and all(len(r.data) == 70 for r in recs)
    assert b"".join(hil.serial_gps_bytes(r) for r in recs) == second
    other = dialect.MAVLink_serial_control_message(dialect.SERIAL_CONTROL_DEV_TELEM1, dialect.SERIAL_CONTROL_FLAG_REPLY,
                                                   0, 57600, 3, [65] * 70)
    request = dialect.MAVLink_serial_control_message(dialect.SERIAL_CONTROL_DEV_GPS1, 0, 0, 4800, 3, [65] * 70)
    assert hil.serial_gps_bytes(other) is None and hil.serial_gps_bytes(request) is None
    path = tmp_path / "s.tlog"
    w = TlogWriter(str(path))
    for k in range(3):
        t_us = 4000 * (k + 1)
        imu = ImuSample(t_s=t_us * 1e-6, gyro_b=np.zeros(3), accel_b=np.array([0.0, 0.0, -9.81]))
        w.write(t_us, encode(mav, hil.encode_hil_sensor(mav, imu, None, None, t_us)))
        if k == 1:
            for r in recs + [other, request]:
                w.write(t_us, encode(mav, r))
    w.close()
    rec = open_log(str(path))
    assert [f.nmea for f in rec.frames] == [b"", second, b""]


def test_serial_gps_bytes_of_a_repeated_frame_are_not_read_twice(tmp_path):
    # two recordings of the same flight in one file (`cat a.tlog b.tlog`): the second copy of a
    # frame is dropped as a duplicate, and so are the line's bytes recorded with it (they used to
    # be appended: 216 B on a frame that carried 108, the second flight's fix fused with the
    # first's IMU). Marked seconds (NMEA_B) are counted: none means a paced line.
    from protocol.logsource import open_log
    from protocol.mavlink import encode, make_mav
    from protocol.tlog import TlogWriter
    from quadsitl.samples import ImuSample

    mav = make_mav(1, 1)
    path = tmp_path / "twice.tlog"
    w = TlogWriter(str(path))
    for copy in (b"A", b"B"):
        for k in range(2):
            t_us = 4000 * (k + 1)
            imu = ImuSample(t_s=t_us * 1e-6, gyro_b=np.zeros(3), accel_b=np.array([0.0, 0.0, -9.81]))
            w.write(t_us, encode(mav, hil.encode_hil_sensor(mav, imu, None, None, t_us)))
            w.write(t_us, encode(mav, hil.encode_nmea_second(mav, 80, t_us)))
            for r in hil.encode_serial_gps(mav, copy * 80, 4800):
                w.write(t_us, encode(mav, r))
    w.close()
    rec = open_log(str(path))
    assert [f.nmea for f in rec.frames] == [b"A" * 80, b"A" * 80]
    assert rec.stats.duplicate_frames == 2
    assert rec.stats.counts["SERIAL_CONTROL_repeated"] == 4  # 2 frames x 2 records
    assert rec.nmea_marked_seconds >= 2
