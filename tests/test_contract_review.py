"""The session-16 review of the system against ARCHITECTURE.md's contract, and of its speed.
A GPS without a fix (time to first fix, blackouts) crashed the simulator; a legal HIL_SENSOR
without an IMU sample killed the estimator; a late copy of an older frame wiped it; before its
first fix it answered a position of zeros the simulator flew on; home was only said when asked;
the default control source differed between the contract, `sim` and `fly`. Each test failed on
the code before the fix. The speed changes (a scalar quat_to_dcm, a float finite_sample, the
chi-square gates without scipy.stats) keep every number: tested bit for bit against the old
expressions."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from protocol import hil, units
from protocol.gcs import M
from protocol.mavlink import Decoder, encode, make_mav
from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.nodes.estimate_node import EstimateNode
from quadsitl.nodes.gcs_bridge import GPS_REPORT_TIMEOUT_S, GcsBridge
from quadsitl.nodes.sim_node import SimNode
from quadsitl.samples import GpsFix
from sitl.scenario import load_scenario
from sitl.simulation import Simulation

from test_gcs import Gcs
from test_gcs_bridge import _Link


def _scenario(ttff_s=0.0, blackouts=(), duration_s=20.0, name="hover"):
    sc = load_scenario(name).replace(duration_s=duration_s)
    gps = dataclasses.replace(sc.sensors.gps, ttff_s=ttff_s, blackouts=tuple(blackouts))
    return sc.replace(sensors=dataclasses.replace(sc.sensors, gps=gps))


class _Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def _bench(sc):
    """The estimator node with a ground-station link, fed the simulator's frames in-process (the
    controller on the truth), 4 ms of fake wall time per frame."""
    clock = _Clock()
    link = _Link()
    core = EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5))
    bridge = GcsBridge([link], clock=clock)
    node = EstimateNode(core, None, face=bridge)
    sim = Simulation(sc)
    sn = SimNode(sim)
    answers = []

    def step(n=1, drop_gps=False):
        for _ in range(n):
            frame = sim.sense()
            if drop_gps:
                frame = dataclasses.replace(frame, gps=None)
            answers.append(node.answer(sn._encode_frame(frame)[0]))
            bridge.after_frame(node)
            bridge.poll(node)
            sim.advance(None)
            clock.t += 0.004

    return node, link, step, answers


# ------------------------------------------------------------------ a GPS without a fix


def test_a_no_fix_report_goes_out_with_mavlinks_unknown_values_and_comes_back_as_none():
    # what sitl/sensors/gps.py emits before its first fix or in a blackout (NaN by design);
    # encode_hil_gps raised "expected a finite value for an integer wire field" on it
    nan = math.nan
    fix = GpsFix(t_s=1.0, fix_type=1, lat_deg=nan, lon_deg=nan, alt_m=nan, v_n=np.full(3, nan), eph_m=nan,
                 epv_m=nan, satellites=0)
    msg = hil.encode_hil_gps(make_mav(1, 51), fix, 1_000_000)
    u = units.UINT16_UNKNOWN
    assert (msg.fix_type, msg.lat, msg.lon, msg.alt, msg.vn, msg.ve, msg.vd) == (1, 0, 0, 0, 0, 0, 0)
    assert (msg.eph, msg.epv, msg.vel, msg.cog, msg.satellites_visible) == (u, u, u, u, 0)
    back = hil.decode_hil_gps(Decoder().decode_datagram(encode(make_mav(1, 51), msg))[0])
    assert back.fix_type == 1 and math.isnan(back.lat_deg) and np.isnan(back.v_n).all()
    # a 3D fix must say where it is: NaN there is refused, not sent as 0 deg
    with pytest.raises(ValueError):
        hil.encode_hil_gps(make_mav(1, 51), dataclasses.replace(fix, fix_type=3), 1_000_000)


def test_a_flight_through_a_late_first_fix_and_a_blackout_flies_and_says_what_it_flew_on(tmp_path):
    # ttff 2 s, blackout 4-5 s: both crashed `fly` (and `sim`) at the first no-fix epoch. The
    # estimator has no position for the 2 s before its first fix (500 frames at 250 Hz): the
    # simulator flies those on the true position (it flew on the zeros the estimator answered)
    path = tmp_path / "ttff.toml"
    path.write_text('[scenario]\nbase = "hover"\n[sensors.gps]\nttff_s = 2.0\nblackouts = [[4.0, 5.0]]\n')
    r = subprocess.run([sys.executable, "-m", "quadsitl.cli", "fly", "--scenario", str(path), "--duration", "6",
                        "--attitude", "dcm", "--json", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    res = out["results"][0] if "results" in out else out
    assert res["frames_without_position"] == 500, res
    assert "without a position" in res["note"]
    # scored from the first fix on: the hover's position error is the GPS's, metres not tens
    assert max(res["position_rmse_m"].values()) < 10.0, res


def test_gps_raw_int_follows_the_receiver_through_a_blackout_and_a_silence():
    node, link, step, _ = _bench(_scenario(ttff_s=1.0, blackouts=((3.0, 4.0),)))
    gcs = Gcs()
    link.inbox.append(gcs.msg(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1)))

    def fix_types(n, **kw):
        link.sent.clear()
        step(n, **kw)
        return {m.fix_type for m in gcs.decode(link.sent) if m.get_type() == "GPS_RAW_INT"}

    # 1 Hz reports at whole seconds, GPS_RAW_INT at 4 Hz: windows clear of the changes
    assert fix_types(200) == {1}  # 0-0.8 s: no fix yet, as the receiver says (not "no GPS")
    fix_types(300)
    assert fix_types(200) == {3}  # 2.0-2.8 s
    fix_types(100)
    assert fix_types(150) == {1}  # 3.2-3.8 s: in the blackout (until session 16: the last 3D fix)
    fix_types(150)
    assert fix_types(250) == {3}  # 4.4-5.4 s: after it
    # the receiver goes silent (no HIL_GPS at all): its last report stands for
    # GPS_REPORT_TIMEOUT_S, then NO_GPS with 0 satellites, as ArduPilot's AP_GPS clears the
    # receiver's state after its GPS_TIMEOUT_MS (4 s)
    kinds = fix_types(int(GPS_REPORT_TIMEOUT_S * 250) + 250, drop_gps=True)
    assert kinds == {3, M.GPS_FIX_TYPE_NO_GPS}
    msgs = [m for m in gcs.decode(link.sent) if m.get_type() == "GPS_RAW_INT"]
    assert msgs[-1].fix_type == 0 and msgs[-1].satellites_visible == 0 and msgs[-1].lat == 0


def test_gps_raw_int_carries_a_fix_without_altitude_or_course_and_the_tick_its_other_messages():
    # a GGA with a fix and no altitude pairs to a 2D fix (alt NaN); a VTG with an empty course
    # to a 3D fix with no velocity (every 3D fix of four stored gpsd captures, neo-m8n's among
    # them): either raised in GPS_RAW_INT, and the tick lost every message due, heartbeat too
    from protocol.gcs import _gps_raw_int

    nan = math.nan
    two_d = GpsFix(t_s=1.0, fix_type=2, lat_deg=44.2, lon_deg=12.0, alt_m=nan, v_n=np.array([1.0, 0.0, nan]))
    m = _gps_raw_int(two_d)
    assert (m.fix_type, m.lat, m.alt, m.vel) == (2, units.deg_to_e7(44.2), 0, 100)
    m = _gps_raw_int(dataclasses.replace(two_d, fix_type=3, alt_m=30.0, v_n=np.full(3, nan)))
    assert (m.fix_type, m.alt, m.vel, m.cog) == (3, 30000, units.UINT16_UNKNOWN, units.UINT16_UNKNOWN)
    node, link, step, _ = _bench(_scenario())
    gcs = Gcs()
    link.inbox.append(gcs.msg(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 4, 1)))
    step(250)
    node.core.last_gps = two_d  # the NMEA path's 2D fix, as the receiver's last report
    node.core.last_gps_at_s = node.last_output.t_s
    link.sent.clear()
    step(250, drop_gps=True)
    kinds = [x.get_type() for x in gcs.decode(link.sent)]
    assert kinds.count("HEARTBEAT") >= 1 and kinds.count("GPS_RAW_INT") >= 3 and kinds.count("ATTITUDE") >= 3


def test_home_is_announced_once_it_is_set_and_no_position_goes_out_before():
    node, link, step, answers = _bench(_scenario(ttff_s=1.0))
    link.inbox.append(Gcs().msg(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_POSITION, 4, 1)))
    gcs = Gcs()
    dec = Decoder()
    link.inbox.append(gcs.msg(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_GET_HOME_POSITION, 0, 0, 0, 0, 0,
                                                             0, 0, 0)))
    step(100)
    msgs = gcs.decode(link.sent)
    ack = [m for m in msgs if m.get_type() == "COMMAND_ACK"]
    assert ack and ack[0].result == M.MAV_RESULT_FAILED  # asked before the first fix
    assert not any(m.get_type() in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN") for m in msgs)
    # nor a local position on the ground-station link (it streamed zeros)
    assert not any(m.get_type() in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT") for m in msgs)
    # the lock-step answers carry no position without an origin (they carried zeros)
    types = {m.get_type() for a in answers for m in dec.decode_datagram(a)}
    assert "ATTITUDE_QUATERNION" in types and not types & {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"}
    link.sent.clear()
    answers.clear()
    step(500)  # past the first fix at 1 s
    msgs = gcs.decode(link.sent)
    home = [m for m in msgs if m.get_type() == "HOME_POSITION"]
    origin = [m for m in msgs if m.get_type() == "GPS_GLOBAL_ORIGIN"]
    assert len(home) == 1 and len(origin) == 1  # unasked, once
    lat0 = node.core.position.origin.lat_deg
    assert home[0].latitude == origin[0].latitude == units.deg_to_e7(lat0)
    last = {m.get_type() for m in dec.decode_datagram(answers[-1])}
    assert {"LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"} <= last
    assert any(m.get_type() == "LOCAL_POSITION_NED" for m in msgs)
    # a reset (a restarted sim of the same seed) brings the same origin back: announced again
    # (it was not: the link remembered having said it)
    from protocol.gcs import VehicleFace

    from test_gcs import snap

    face = VehicleFace(params=None)
    said = []
    for t, origin in ((1.0, (44.22, 12.04, 30.0)), (2.0, None), (3.0, (44.22, 12.04, 30.0))):
        s = dataclasses.replace(snap(t), origin=origin)
        said.append([m.get_type() for m in Gcs().rx.decode_datagram(b"".join(face.tick(t, s)))
                     if m.get_type() in ("HOME_POSITION", "GPS_GLOBAL_ORIGIN")])
    assert said == [["HOME_POSITION", "GPS_GLOBAL_ORIGIN"], [], ["HOME_POSITION", "GPS_GLOBAL_ORIGIN"]]


# ------------------------------------------------------------------ the sensor link's edge cases


def _frames(n, sc=None):
    sim = Simulation(sc or _scenario())
    sn = SimNode(sim)
    out = []
    for _ in range(n):
        out.append(sn._encode_frame(sim.sense())[0])
        sim.advance(None)
    return out


def test_a_hil_sensor_without_an_imu_sample_is_counted_and_dropped():
    # legal MAVLink (a sender with its compass in a HIL_SENSOR of its own): it raised
    # HilDecodeError out of the node and `estimate` exited 1
    node = EstimateNode(EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5)), None)
    frames = _frames(3)
    assert node.answer(frames[0]) is not None
    mag_only = encode(make_mav(1, 51), M.MAVLink_hil_sensor_message(
        4500, 0, 0, 0, 0, 0, 0, 0.2, 0.0, 0.4, 1013.0, 0, 0, 15.0, hil.MAG_BITS, 0))
    assert node.answer(mag_only) is None
    assert node.stats.undecodable == 1 and node.stats.resets == 1
    assert node.answer(frames[1]) is not None and node.stats.frames == 2


def test_a_late_copy_of_an_older_frame_is_dropped_and_a_real_restart_still_resets():
    node = EstimateNode(EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5)), None)
    frames = _frames(6)
    for f in frames[:4]:
        node.answer(f)
    origin = node.core.position.origin
    q_before = node.core.filters["dcm"].q_nb
    assert node.answer(frames[2]) is None  # reordered on the link: it reset the core (origin lost)
    assert node.answer(frames[1]) is None
    assert node.stats.stale == 2 and node.stats.resets == 1
    assert np.array_equal(node.core.filters["dcm"].q_nb, q_before)
    node.answer(frames[4])
    assert node.core.position.origin is origin and node.stats.resets == 1
    # frame 0 again (the reset bit) is a new run: a run of the same seed starts with the same
    # bytes, at once in a script (a late copy of it on a reordering link cannot be told apart)
    assert node.answer(frames[0]) is not None and node.stats.resets == 2
    assert node.answer(frames[1]) is not None and node.stats.stale == 2  # the new run's own frame 1
    # a sender whose time went back without the reset bit (another seed: other bytes): a new run
    node2 = EstimateNode(EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5)), None)
    run1 = _frames(150)  # 0.6 s, shorter than the copies kept
    for f in run1:
        node2.answer(f)
    run2 = _frames(3, _scenario().replace(seed=2))
    resets = node2.stats.resets
    for f in run2[1:]:  # its frame 0 (the reset bit) lost
        assert node2.answer(f) is not None
    assert node2.stats.resets == resets + 1 and node2.stats.stale == 0


# ------------------------------------------------------------------ the commands


def test_every_preset_flies_on_the_estimate_by_default_and_a_scenario_can_say_truth(tmp_path):
    # ARCHITECTURE.md: the controller flies on the estimate by default. `sim` took the thesis
    # preset's "truth" and `fly` ignored the scenario's key, which docs/scenarios.md says sets it
    from sitl.scenario import preset_names

    assert preset_names()
    for name in preset_names():
        assert load_scenario(name).control_source == "estimate", name
    path = tmp_path / "open_loop.toml"
    path.write_text('[scenario]\nbase = "hover"\ncontrol_source = "truth"\n')
    r = subprocess.run([sys.executable, "-m", "quadsitl.cli", "fly", "--scenario", str(path), "--duration", "1",
                        "--attitude", "dcm", "--json", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["run"]["control_source"] == "truth"


def test_fly_refuses_a_duration_its_plan_cannot_fly_before_any_work(tmp_path):
    # --duration 0.05 passed the option's range; the plan refused it after the estimator had
    # started and the tlog was created (a traceback, exit 1; `sim` said it in a line, exit 2)
    tlog = tmp_path / "tiny.tlog"
    r = subprocess.run([sys.executable, "-m", "quadsitl.cli", "fly", "--duration", "0.05", "--tlog", str(tlog),
                        "--quiet"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert "--duration 0.05" in r.stderr and not tlog.exists()


# ------------------------------------------------------------------ speed, the same numbers


def test_the_scalar_quat_to_dcm_is_the_array_path_bit_for_bit():
    from quadsitl.frames import quat_to_dcm

    rng = np.random.default_rng(16)
    q = rng.standard_normal((20000, 4))
    q[:10000] /= np.linalg.norm(q[:10000], axis=1)[:, None]
    q[-3] = [np.nan, 0, 0, 1]
    batch = quat_to_dcm(q)  # the array path
    assert all(np.array_equal(quat_to_dcm(a), b, equal_nan=True) for a, b in zip(q, batch))


def test_finite_sample_is_the_old_numpy_predicate():
    from estimators.base import MAX_ABS_SAMPLE, finite_sample

    def old(*arrays):
        return all(a is None or bool(np.all(np.abs(a) <= MAX_ABS_SAMPLE)) for a in arrays)

    specials = [0.0, -0.0, 1.0, MAX_ABS_SAMPLE, -MAX_ABS_SAMPLE, np.nextafter(MAX_ABS_SAMPLE, np.inf), np.nan,
                np.inf, -np.inf, 5e-324]
    rng = np.random.default_rng(3)
    for _ in range(3000):
        a = rng.choice(specials, 3)
        b = rng.normal(0, 10, 3) if rng.random() < 0.5 else None
        assert finite_sample(a, b) == old(a, b)
        assert finite_sample(list(a)) == old(list(a))


def test_the_kalman_gates_are_scipys_chi_square_quantiles():
    from scipy.stats import chi2

    from estimators.position_kalman import Params, PositionKalman

    for p in (0.9, 0.99, 0.999, 0.9999):
        f = PositionKalman(Params(gate_probability=p))
        assert f._chi2_gps == float(chi2.ppf(p, 6)) and f._chi2_baro == float(chi2.ppf(p, 1))


def test_the_truths_airspeed_is_through_the_air():
    # HIL_STATE_QUATERNION's airspeeds were the ground speed in the iris preset's steady wind
    # ([1, 2, 0] m/s plus turbulence): hovering, 1 cm/s instead of about 2.2 m/s
    sim = Simulation(load_scenario("iris").replace(duration_s=20.0))
    sn = SimNode(sim)
    dec = Decoder()
    for _ in range(int(12.0 * sim.scenario.frame_rate_hz)):  # past the take-off, hovering
        sim.advance(None)
    frame = sim.sense()
    msg = next(m for m in dec.decode_datagram(sn._encode_frame(frame)[0]) if m.get_type() == "HIL_STATE_QUATERNION")
    air = np.linalg.norm(np.asarray(frame.truth.v_n) - frame.truth.wind_n)
    assert np.linalg.norm(frame.truth.wind_n) > 1.0
    assert msg.true_airspeed == round(air * 100) and abs(msg.true_airspeed - np.linalg.norm(frame.truth.v_n) * 100) > 50


def test_the_report_gives_the_filters_the_simulated_worlds_declination(monkeypatch):
    # the thesis's filters reference their simulation's field; the report left the declination
    # automatic, and the IGRF's 2.66 deg (Forli, 2014) turned every filter 0.16 deg off the
    # simulated world's 2.5 deg
    import quadsitl.estimation as est
    from quadsitl.commands.report import fly_one

    seen = []
    real = est.CoreConfig

    def recording(*a, **k):
        cfg = real(*a, **k)
        seen.append(cfg.declination_deg)
        return cfg

    monkeypatch.setattr(est, "CoreConfig", recording)
    fly_one(("thesis", 1, 14.0, False))
    world = load_scenario("thesis").sensors.mag.declination_deg
    assert world == 2.5 and len(seen) >= 5 and set(seen) == {world}, seen


def test_the_in_process_closed_loop_holds_on_the_truth_until_the_first_fix():
    # evaluation.run_flight(control_source='estimate') flew on the core's zeros before its first
    # fix: with a 2 s time to first fix the hover's take-off climbed on an altitude loop that saw
    # 0 m; the truth position until then keeps it on its plan (as SimNode flies it)
    from quadsitl.evaluation import run_flight

    sc = _scenario(ttff_s=2.0, duration_s=4.0)
    cfg = CoreConfig(attitude=("dcm",), declination_deg=2.5)
    late = run_flight(sc, cfg, control_source="estimate")
    truth = run_flight(sc, cfg, control_source="truth")
    k = int(2.0 * sc.frame_rate_hz) - 1  # the frame before the first fix
    # until then both fly the position loop on the truth; the late one's attitude loop on DCM's
    # estimate, whose tilt error on this hover stays below 0.5 deg: at most
    # g sin(0.5 deg) (2 s)^2 / 2 = 0.17 m apart horizontally, and a thrust off the vertical by
    # that much changes the climb by 1 - cos(0.5 deg), 4e-5 of it: 1 cm. On zeros its altitude
    # loop saw 0 m all along
    d = np.abs(late.p_true[k] - truth.p_true[k])
    assert d[:2].max() < 0.2 and d[2] < 0.01, (late.p_true[k], truth.p_true[k])
