"""protocol.logsource: real logs to SI/FRD samples, damaged and wrong files."""

from __future__ import annotations


import numpy as np
import pytest

from protocol.logsource import HilRecording, LogFormatError, SensorStream, open_log
from quadsitl.frames import GRAVITY

from helpers_data import real_log as _real


def _first_seconds(stream, kind, seconds=2.0):
    ev = stream.of_kind(kind)
    t0 = ev[0].t_s
    return [e.sample for e in ev if e.t_s - t0 <= seconds]


def test_ardupilot_tlog_units_and_frame():
    # fs-batt: a copter on the ground: specific force ~ [0, 0, -g] in FRD (zacc ~ -1000 mG);
    # 5 % allows for tilt of a few degrees and accelerometer calibration
    s = open_log(_real("dronekit_la_fs-batt.tlog"))
    assert isinstance(s, SensorStream) and s.kind == "ardupilot-tlog" and s.sources["imu"] == "RAW_IMU"
    acc = np.array([i.accel_b for i in _first_seconds(s, "imu")])
    assert abs(np.linalg.norm(acc.mean(0)) - GRAVITY) < 0.05 * GRAVITY
    assert acc.mean(0)[2] < -0.95 * GRAVITY
    # Canberra: |B| ~ 57 uT (IGRF), pointing up (southern hemisphere) -> z < 0 level in FRD;
    # 25 % for the uncalibrated vehicle field
    mag = s.of_kind("mag")[0].sample.mag_b
    assert 0.75 * 57e-6 < np.linalg.norm(mag) < 1.25 * 57e-6 and mag[2] < 0
    baro = s.of_kind("baro")[0].sample
    assert 90_000 < baro.pressure_pa < 100_000 and 273 < baro.temperature_k < 320
    ts = [e.t_s for e in s.events]
    assert ts == sorted(ts)


def test_dataflash_units_and_frame():
    s = open_log(_real("dronekit_la_log171.bin"))
    assert s.kind == "dataflash" and "Copter" in s.vehicle
    acc = np.array([i.accel_b for i in _first_seconds(s, "imu")])
    assert abs(np.linalg.norm(acc.mean(0)) - GRAVITY) < 0.05 * GRAVITY and acc.mean(0)[2] < -0.95 * GRAVITY
    gyr = np.array([i.gyro_b for i in _first_seconds(s, "imu")])
    assert np.all(np.abs(gyr.mean(0)) < 0.02)  # at rest: rad/s, not deg/s or mrad/s
    mag = s.of_kind("mag")[0].sample.mag_b
    assert 0.75 * 57e-6 < np.linalg.norm(mag) < 1.25 * 57e-6 and mag[2] < 0
    fixes = [e.sample for e in s.of_kind("gps") if e.sample.fix_type >= 3]
    assert fixes and abs(fixes[0].lat_deg + 35.36) < 0.1 and abs(fixes[0].lon_deg - 149.16) < 0.1
    assert s.utc_date is not None and s.utc_date.year == 2015
    ref = s.of_kind("reference")[0].sample
    assert np.all(np.abs(ref[:2]) < np.radians(10))  # ATT in rad after conversion


def test_gps_dilution_and_accuracy_are_read_apart():
    # GPS_RAW_INT eph is HDOP x 100 (common.xml; ArduPilot fills it with its HDOP): the fix's
    # hdop is eph / 100, and with no h_acc its accuracy is hdop x the NMEA path's 2 m UERE
    from pymavlink import mavutil

    from protocol.logsource import UERE_M

    path = _real("ardusub_small.tlog")
    raw = mavutil.mavlogfile(path)
    first = None
    while (m := raw.recv_match(type="GPS_RAW_INT")) is not None:
        if m.fix_type >= 3 and m.eph != 65535:
            first = m
            break
    assert first is not None and first.h_acc == 0
    fixes = [e.sample for e in open_log(path).of_kind("gps") if e.sample.fix_type >= 3 and np.isfinite(e.sample.hdop)]
    assert fixes[0].hdop == pytest.approx(first.eph / 100.0)
    assert fixes[0].eph_m == pytest.approx(first.eph / 100.0 * UERE_M) and UERE_M == 2.0
    # DataFlash GPS records HDop itself
    log = open_log(_real("dronekit_la_log171.bin"))
    fix = next(e.sample for e in log.of_kind("gps") if e.sample.fix_type >= 3)
    assert 0.5 < fix.hdop < 10 and fix.eph_m == pytest.approx(fix.hdop * UERE_M)


def test_dataflash_other_versions_read():
    # at rest the specific force is g up (FRD: z < 0). ArduSub: 5 % as above (measured 0.1 %
    # low, tilt 1.7 deg). The 2014 ArduPlane log reads 5.7 % high in its first 2 s (8 deg of
    # tilt, rolling at 3 deg/s: handled, not on a bench, uncalibrated): 10 %. A unit slip
    # (g, mG, cm/s^2) is a factor 10 or more, a sign or axis slip fails the z check (cos 8 deg)
    for name, tol in (("erle_pxf_plane_329.BIN", 0.10), ("ardusub_small.BIN", 0.05)):
        s = open_log(_real(name))
        assert s.stats.counts["IMU"] > 100
        acc = np.array([i.accel_b for i in _first_seconds(s, "imu")])
        assert abs(np.linalg.norm(acc.mean(0)) - GRAVITY) < tol * GRAVITY, name
        assert acc.mean(0)[2] < -0.95 * np.linalg.norm(acc.mean(0)), name


def test_corrupted_qgc_tlog_counts_skips():
    s = open_log(_real("ardusub_pymavlink_bug_2023-04-18.tlog"))
    # the file's documented 1967 corrupted packets
    assert s.stats.skipped_packets == 1967
    assert s.stats.counts["RAW_IMU"] > 100


def test_tlog_cut_mid_packet(tmp_path):
    src = _real("dronekit_la_fs-batt.tlog")
    data = open(src, "rb").read()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 5])
    whole = open_log(src)
    half = open_log(cut)
    assert 0 < half.stats.packets < whole.stats.packets
    assert half.stats.truncated_tail_bytes > 0 or half.stats.skipped_bytes > 0


def test_dataflash_cut_mid_packet(tmp_path):
    data = open(_real("ardusub_small.BIN"), "rb").read()
    cut = tmp_path / "cut.BIN"
    cut.write_bytes(data[: len(data) // 2 + 3])
    s = open_log(cut)
    assert 0 < s.stats.counts["IMU"] < open_log(_real("ardusub_small.BIN")).stats.counts["IMU"]


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n" + bytes(500), bytes(np.random.default_rng(1).integers(0, 256, 4000, dtype=np.uint8)), b""])
def test_wrong_kind_raises(tmp_path, content):
    p = tmp_path / "x.tlog"
    p.write_bytes(content)
    with pytest.raises(LogFormatError):
        open_log(p)


def test_dataflash_given_as_tlog(tmp_path):
    with pytest.raises(LogFormatError, match="dataflash"):
        open_log(_real("ardusub_small.BIN"), "tlog")


def test_missing_file():
    with pytest.raises(LogFormatError, match="no such file"):
        open_log("/nonexistent/file.tlog")


def test_own_tlog_is_hil(tmp_path):
    from test_replay import write_hil_tlog

    p = tmp_path / "f.tlog"
    n = write_hil_tlog(p, duration_s=0.5)
    rec = open_log(p)
    assert isinstance(rec, HilRecording) and len(rec.frames) == n
    assert rec.frames[0].gps is not None and rec.frames[0].truth is not None
    assert (1, "ATTITUDE_QUATERNION") in rec.answers and (202, "ATTITUDE_QUATERNION") in rec.answers


def test_a_dataflash_log_cut_inside_a_message_says_how_much_of_it_was_dropped(tmp_path):
    # cut log171 exactly at the start of an IMU message (taken from DFReader's index of the whole
    # file): the copy ends on a whole message, nothing is dropped; 5 bytes more and the copy
    # ends inside that message: its 5 bytes are reported (DFReader drops them silently)
    from pymavlink import DFReader

    src = _real("dronekit_la_log171.bin")
    whole = DFReader.DFReader_binary(src)
    imu = whole.name_to_id["IMU"]
    start = whole.offsets[imu][3000]
    data = open(src, "rb").read()
    for extra in (0, 5):
        p = tmp_path / f"cut_{extra}.bin"
        p.write_bytes(data[: start + extra])
        s = open_log(p)
        assert s.stats.truncated_tail_bytes == extra
        assert s.stats.counts["IMU"] == 3000  # the cut message is not read, every earlier one is
    assert open_log(src).stats.truncated_tail_bytes == 0
