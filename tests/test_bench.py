"""`quadsitl bench`: the JSON shape, the data every measurement replays, the peer fallbacks.

No timing is asserted anywhere (the machine is shared); only that every figure is a positive
finite number and that every measured thing is fed the same data."""

import importlib.util
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from quadsitl import bench
from quadsitl.cli import main
from quadsitl.frames import quat_to_dcm

STAT_KEYS = {"median_s", "min_s", "max_s"}
ATTITUDE_FORMS = {"dcm": {"streaming", "batch", "batch_runs"}, "madgwick": {"streaming", "batch", "batch_runs"},
                  "suh": {"streaming", "batch"}, "ferrarese": {"streaming", "batch"}}
POSITION_FORMS = {"kalman": {"predict", "fuse_gps"}, "ardupilot": {"predict", "fuse_gps"}}


def _check_stats(entry, where):
    assert set(entry) == STAT_KEYS, where
    for k in STAT_KEYS:
        v = entry[k]
        assert isinstance(v, float) and math.isfinite(v) and v > 0.0, (where, k, v)
    assert entry["min_s"] <= entry["median_s"] <= entry["max_s"], where


@pytest.fixture(scope="module")
def data():
    return bench.make_data(200)


@pytest.fixture(scope="module")
def cli_result():
    r = CliRunner().invoke(main, ["bench", "--repeats", "1", "--samples", "200", "--runs", "10", "--json"])
    assert r.exit_code == 0, (r.output, r.exception)
    return json.loads(r.stdout)


def test_json_shape(cli_result):
    out = cli_result
    assert set(out) >= {"filters", "physics_step", "sim_frame", "mavlink", "peers", "thesis_s", "machine"}
    assert set(out["filters"]) == set(ATTITUDE_FORMS) | set(POSITION_FORMS)
    for name, forms in {**ATTITUDE_FORMS, **POSITION_FORMS}.items():
        got = set(out["filters"][name])
        # the documented forms; an informational variant (e.g. batch_runs_mag_hold0) may be added
        assert got >= forms and all(g.startswith(tuple(forms)) for g in got), name
        for form in got:
            _check_stats(out["filters"][name][form], f"{name}.{form}")
    _check_stats(out["physics_step"], "physics_step")
    _check_stats(out["sim_frame"], "sim_frame")
    _check_stats(out["mavlink"]["encode"], "encode")
    _check_stats(out["mavlink"]["decode"], "decode")
    for peer in ("ahrs_madgwick", "ahrs_ekf", "vqf"):
        entry = out["peers"][peer]
        if entry == {"status": "not installed"}:
            continue
        _check_stats(entry, peer)
    assert out["thesis_s"] == {"dcm": 3.3e-5, "madgwick": 8.1e-5, "suh": 7.2e-4, "ferrarese": 5.0e-5,
                               "kalman": 2.6e-5, "ardupilot": 9.7e-6}
    assert "cores" in out["machine"] and "Python" in out["machine"]
    assert out["config"]["samples"] == 200 and out["config"]["runs"] == 10 and out["config"]["repeats"] == 1
    # every target is reported with a verdict (met, missed, or None when the peer is absent)
    assert len(out["targets"]) == 12
    assert all(t["met"] in (True, False, None) for t in out["targets"])


def test_peers_measured_when_installed(cli_result):
    for mod, peers in (("ahrs", ("ahrs_madgwick", "ahrs_ekf")), ("vqf", ("vqf", "vqf_batch"))):
        installed = importlib.util.find_spec(mod) is not None
        for p in peers:
            assert ("median_s" in cli_result["peers"][p]) == installed, p


def test_crc_report_matches_pymavlink():
    # pymavlink's generated dialect uses fastcrc exactly when it imports
    has_fastcrc = importlib.util.find_spec("fastcrc") is not None
    assert bench.mavlink_crc().startswith("fastcrc") == has_fastcrc


def test_data_rates_and_shapes(data):
    n = data.n
    assert n == 200
    for a in (data.gyro_b, data.accel_b, data.a_n):
        assert a.shape == (n, 3) and np.all(np.isfinite(a))
    assert np.allclose(data.dt, 1.0 / 250.0)
    # magnetometer at 8 Hz in 250 Hz frames: new samples 250/8 = 31.25 frames apart -> gaps 31 or 32,
    # and rows of NaN in between (no zero-filled rows that a filter would take as a sample)
    rows = np.flatnonzero(data.mag_rows)
    assert len(rows) >= 6
    assert set(np.diff(rows)) <= {31, 32}
    assert np.all(np.isnan(data.mag_b[~data.mag_rows]))
    # a mag sample is the earth field (about 47 uT at Forli, plus bias/noise of a few uT)
    assert np.all(np.abs(np.linalg.norm(data.mag_b[rows], axis=1) - 47e-6) < 15e-6)
    # GPS at 1 Hz over at least MIN_GPS_FIXES fixes for the fuse_gps timing
    fix_frames = sorted(data.gps_fix_at)
    assert len(fix_frames) >= bench.MIN_GPS_FIXES and set(np.diff(fix_frames)) == {250}
    # the physics inputs: one Vehicle.step per kept frame
    assert len(data.steps) == n and len(data.frames) == n


def test_data_is_the_flight_not_the_climb(data):
    # the thesis flight climbs level (tilt exactly 0) for its first ~12 s; at START_S the random
    # attitude history (up to 20 deg) is under way, so the tilt is not zero
    tilt = np.degrees(np.arccos(np.clip([quat_to_dcm(q)[2, 2] for q in data.q_true], -1, 1)))
    assert tilt.max() > 1.0
    # a_n is the kinematic acceleration: R_nb f_b + g with the true attitude; hovering, it is far
    # below g (the specific force itself is about g)
    assert np.all(np.linalg.norm(data.a_n, axis=1) < 0.5 * 9.80665)
    # and the specific force f = R' (a_n - g): | |f| - g | <= |a_n| (triangle inequality), plus
    # the thesis accelerometer's noise (3 sigma on each axis, 3 sqrt(3) 0.063 = 0.33 m/s^2) and
    # bias (0.0065 m/s^2): 0.35; measured slack 0.72 m/s^2 (max dev 0.49, max |a_n| 2.9)
    dev = np.abs(np.linalg.norm(data.accel_b, axis=1) - 9.80665)
    assert np.all(dev <= np.linalg.norm(data.a_n, axis=1) + 0.35)


def test_everyone_gets_the_same_data(data):
    ctx = bench._context(data, 3, "thesis", None)
    n = data.n
    assert np.array_equal(np.array(ctx["g"]), data.gyro_b)
    assert np.array_equal(np.array(ctx["a"]), data.accel_b)
    assert np.array_equal(np.array(ctx["neg_a"]), -data.accel_b)
    flu = np.array([1.0, -1.0, -1.0])
    assert np.array_equal(np.array(ctx["flu_g"]), data.gyro_b * flu)
    assert np.array_equal(np.array(ctx["flu_a"]), data.accel_b * flu)
    for k in range(n):
        present = bool(data.mag_rows[k])
        for key, scale, axes in (("m", 1.0, 1.0), ("m_nT", 1e9, 1.0), ("flu_m", 1e6, flu), ("flu_m_mT", 1e3, flu)):
            m = ctx[key][k]
            assert (m is not None) == present, (key, k)
            if present:
                np.testing.assert_allclose(m, data.mag_b[k] * axes * scale, rtol=1e-15)
    G, A, M, D = ctx["runs_arrays"]
    assert G.shape == (3, n, 3)
    for r in range(3):
        assert np.array_equal(G[r], data.gyro_b) and np.array_equal(A[r], data.accel_b)
        assert np.array_equal(M[r], data.mag_b, equal_nan=True)
    vg, va, vm = ctx["vqf_batch"]
    assert np.array_equal(vg, data.gyro_b * flu) and np.array_equal(va, data.accel_b * flu)
    # VQF's batch takes [0, 0, 0] as "no sample": zeros exactly where the data has no mag sample
    assert np.array_equal(np.all(vm == 0.0, axis=1), ~data.mag_rows)
    # one HIL_SENSOR datagram per frame, each carrying the mag bits exactly when the frame has a mag
    from protocol.hil import decode_hil_sensor
    from protocol.mavlink import Decoder

    dec = Decoder()
    assert len(ctx["datagrams"]) == n
    for k, buf in enumerate(ctx["datagrams"]):
        imu, mag, _baro, _reset = decode_hil_sensor(dec.decode_datagram(buf)[0])
        assert (mag is not None) == bool(data.mag_rows[k])
        np.testing.assert_allclose(imu.gyro_b, data.gyro_b[k], rtol=1e-6, atol=1e-7)  # float32 on the wire


def test_peer_not_installed_is_reported(data, monkeypatch):
    monkeypatch.setattr(bench, "peer_status", lambda: {"ahrs": "not installed", "vqf": "not installed"})
    out = bench.run_bench(data, repeats=1, runs=2)
    for p in ("ahrs_madgwick", "ahrs_ekf", "vqf"):
        assert out["peers"][p] == {"status": "not installed"}
    assert [t["met"] for t in out["targets"] if "ahrs" in t["target"]] == [None] * 4
    text = bench.table(out)
    assert "not installed" in text and "n/a (peer not installed)" in text
    json.dumps(out)  # serialisable as is


def test_bad_arguments_are_refused():
    r = CliRunner().invoke(main, ["bench", "--repeats", "0"])
    assert r.exit_code == 2 and "repeats" in r.output
    with pytest.raises(ValueError, match="samples"):
        bench.make_data(1)
