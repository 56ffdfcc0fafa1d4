"""The session-15 review of the ground-station face (a reviewer's bench with two ground
stations, MAVProxy and pymavlink, over loopback UDP): one MAVLink channel per link, TIMESYNC on
the time_boot_ms clock, a vehicle that says when its sensor data stopped, truthful intervals,
and the `estimate` option checks. Each test failed on the code before the fix."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time

import numpy as np

from protocol.gcs import GEOFENCE_BIT, SENSORS_PRESENT, M, ParamSpec, ParamTable, VehicleFace
from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.nodes.estimate_node import EstimateNode
from quadsitl.nodes.gcs_bridge import GcsBridge
from quadsitl.nodes.sim_node import SimNode
from sitl.scenario import load_scenario
from sitl.simulation import Simulation

from test_gcs import Gcs, set_msg, snap, specs
from test_gcs_bridge import _Link




class _Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def _bench(n_links=2, frames=5):
    """A bridge with ``n_links`` links on a fake wall clock, fed 250 Hz hover frames (4 ms of
    wall time per frame: --speed 1)."""
    clock = _Clock()
    links = [_Link() for _ in range(n_links)]
    core = EstimatorCore(CoreConfig(attitude=("dcm", "madgwick"), declination_deg=2.5))
    bridge = GcsBridge(links, clock=clock)
    node = EstimateNode(core, None, face=bridge)
    sim = Simulation(load_scenario("hover").replace(duration_s=60.0))
    sn = SimNode(sim)

    def step(n=1):
        for _ in range(n):
            node.answer(sn._encode_frame(sim.sense())[0])
            bridge.after_frame(node)
            bridge.poll(node)
            sim.advance(None)
            clock.t += 0.004

    step(frames)
    return bridge, node, links, clock, step


def _decode(gcs, link):
    return gcs.decode(link.sent)


def _command(gcs, command, *params):
    p = list(params) + [0.0] * (7 - len(params))
    return gcs.msg(M.MAVLink_command_long_message(1, 1, command, 0, *p))


# ------------------------------------------------------------------ 1. one channel per link


def test_stream_rates_are_per_link():
    bridge, node, (a, b), clock, step = _bench()
    ga, gb = Gcs(), Gcs()
    # A asks every stream at 1 Hz and turns ATTITUDE off; B asked nothing
    a.inbox.append(ga.msg(M.MAVLink_request_data_stream_message(1, 1, M.MAV_DATA_STREAM_ALL, 1, 1)))
    a.inbox.append(_command(ga, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1))
    step()
    a.sent.clear(), b.sent.clear()
    step(500)  # 2 s
    ca = [m.get_type() for m in _decode(ga, a)]
    cb = [m.get_type() for m in _decode(gb, b)]
    assert ca.count("ATTITUDE") == 0 and ca.count("GLOBAL_POSITION_INT") <= 3
    # B keeps the defaults: ATTITUDE 10 Hz, GLOBAL_POSITION_INT 5 Hz (until session 15: A's)
    assert abs(cb.count("ATTITUDE") - 20) <= 1 and abs(cb.count("GLOBAL_POSITION_INT") - 10) <= 1
    assert bridge.face.rate_hz("ATTITUDE", link=1) == 10.0 and bridge.face.rate_hz("ATTITUDE", link=0) == 0.0


def test_answers_to_one_link_leave_no_sequence_gap_on_another():
    bridge, node, (a, b), clock, step = _bench()
    ga, gb = Gcs(), Gcs()
    b.sent.clear()
    for k in range(30):  # TIMESYNCs, reads and a command on A, as the reviewer's probe
        a.inbox.append(ga.msg(M.MAVLink_timesync_message(0, k + 1)))
        a.inbox.append(ga.msg(M.MAVLink_param_request_read_message(1, 1, b"AHRS_RP_P", -1)))
        a.inbox.append(_command(ga, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
        step(10)
    seqs = [m.get_seq() for m in _decode(gb, b)]
    assert len(seqs) > 20
    assert all((y - x) % 256 == 1 for x, y in zip(seqs, seqs[1:]))  # 90 answers on A: none counted on B
    seqs_a = [m.get_seq() for m in _decode(ga, a)]
    assert all((y - x) % 256 == 1 for x, y in zip(seqs_a, seqs_a[1:]))  # A's own: no gap either


def test_a_param_set_is_heard_on_every_link():
    bridge, node, (a, b), clock, step = _bench()
    ga, gb = Gcs(), Gcs()
    a.sent.clear(), b.sent.clear()
    a.inbox.append(set_msg(ga, "AHRS_YAW_P", 0.35))
    step()
    pa = [(m.param_id, m.param_value, m.param_index) for m in _decode(ga, a) if m.get_type() == "PARAM_VALUE"]
    pb = [(m.param_id, m.param_value, m.param_index) for m in _decode(gb, b) if m.get_type() == "PARAM_VALUE"]
    index = bridge.face.params.index("AHRS_YAW_P")
    assert pa == [("AHRS_YAW_P", np.float32(0.35), index)]  # the answer keeps its real index
    # the other link hears the new value, unsolicited (index 65535: no entry of a list it may fetch)
    assert pb == [("AHRS_YAW_P", np.float32(0.35), 65535)]
    # a list request is the asking link's: B gets no list
    a.inbox.append(ga.msg(M.MAVLink_param_request_list_message(1, 1)))
    b.sent.clear()
    step(100)
    assert [m for m in _decode(gb, b) if m.get_type() in ("PARAM_VALUE", "STATUSTEXT")] == []
    assert len([m for m in _decode(ga, a) if m.get_type() == "PARAM_VALUE"]) >= len(bridge.face.params)


def test_each_link_signs_as_its_own_stream():
    from protocol.gcs import SigningConfig, key_from_text

    key = key_from_text("quadsitl")
    face = VehicleFace(params=ParamTable(specs()), signing=SigningConfig(key, link_id=3), links=2)
    ids = []
    for link in (0, 1):
        buf = face.tick(0.0, snap(), link=link)[0]
        ids.append(buf[-13])
    assert ids == [3, 4]  # as ArduPilot's link_id = channel: a GCS on both links takes both


# ------------------------------------------------------------------ 2. TIMESYNC


def test_timesync_tc1_is_on_the_time_boot_ms_clock():
    bridge, node, (a,), clock, step = _bench(n_links=1, frames=250)  # 1 s of flight
    clock.t += 7.0  # the estimator started 7 s before the simulator (wall since start: 8 s)
    step()
    ga = Gcs()
    a.sent.clear()
    a.inbox.append(ga.msg(M.MAVLink_timesync_message(0, 42)))
    a.inbox.append(_command(ga, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME))
    bridge.poll(node)
    got = {m.get_type(): m for m in _decode(ga, a)}
    boot_ms = got["SYSTEM_TIME"].time_boot_ms
    assert 990 <= boot_ms <= 1010
    # tc1 in ns on the clock of time_boot_ms (until session 15: the wall time since start, 8 s)
    assert got["TIMESYNC"].tc1 == boot_ms * 1_000_000 and got["TIMESYNC"].ts1 == 42


# ------------------------------------------------------------------ 3. the flight has ended


def test_the_vehicle_says_when_its_sensor_data_stopped():
    bridge, node, (a,), clock, step = _bench(n_links=1, frames=250)
    ga = Gcs()
    a.sent.clear()
    for _ in range(20):  # 0.9 s without a frame: still within STALE_AFTER_S
        clock.t += 0.045
        bridge.poll(node)
    hb = [m for m in _decode(ga, a) if m.get_type() == "HEARTBEAT"][-1]
    assert hb.base_mode == 209 and hb.system_status == M.MAV_STATE_ACTIVE  # frames flowing: armed
    # no frame for 3 s (the simulator ended): polled at 20 Hz as the node does
    a.sent.clear()
    for _ in range(60):
        clock.t += 0.05
        bridge.poll(node)
    msgs = _decode(ga, a)
    hb = [m for m in msgs if m.get_type() == "HEARTBEAT"][-1]
    assert hb.base_mode == 81 and hb.system_status == M.MAV_STATE_STANDBY  # disarmed, not ACTIVE
    ss = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    assert ss.onboard_control_sensors_present == SENSORS_PRESENT
    assert ss.onboard_control_sensors_health & SENSORS_PRESENT == 0  # gyro, accel, mag, baro, GPS, AHRS
    assert ss.onboard_control_sensors_health & GEOFENCE_BIT
    assert [m.fix_type for m in msgs if m.get_type() == "GPS_RAW_INT"][-1] < 3
    texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
    assert texts == ["No sensor data: sensors unhealthy, disarmed"]  # said once
    # arming is refused while there is no flight
    a.sent.clear()
    a.inbox.append(_command(ga, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    bridge.poll(node)
    assert [m.result for m in _decode(ga, a) if m.get_type() == "COMMAND_ACK"] == [M.MAV_RESULT_FAILED]
    # frames again: armed and healthy, and said
    a.sent.clear()
    step(300)
    msgs = _decode(ga, a)
    assert [m.text for m in msgs if m.get_type() == "STATUSTEXT"] == ["Sensor data back"]
    assert [m.base_mode for m in msgs if m.get_type() == "HEARTBEAT"][-1] == 209
    ss = [m for m in msgs if m.get_type() == "SYS_STATUS"][-1]
    assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_3D_GYRO


# ------------------------------------------------------------------ 4, 5, 6: intervals, capabilities


def _face():
    return VehicleFace(params=ParamTable(specs())), Gcs()


def _interval(face, gcs, msg_id, now=0.0):
    r = gcs.decode(face.handle(_command(gcs, M.MAV_CMD_GET_MESSAGE_INTERVAL, msg_id), now))
    assert r[0].result == M.MAV_RESULT_ACCEPTED
    return r[1].interval_us


def test_get_message_interval_reports_what_the_ticks_carry():
    face, gcs = _face()
    r = gcs.decode(face.handle(_command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 2000), 0))
    assert r[0].result == M.MAV_RESULT_ACCEPTED
    assert _interval(face, gcs, M.MAVLINK_MSG_ID_ATTITUDE) == 2000  # nothing sent yet: the one set
    for k in range(250):  # 1 s of 250 Hz frames: one ATTITUDE a tick at most
        face.tick(k * 0.004, snap(k * 0.004))
    assert abs(_interval(face, gcs, M.MAVLINK_MSG_ID_ATTITUDE, 1.0) - 4000) <= 40  # not 2000
    # a rate the ticks carry is reported as set
    face.handle(_command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 20000), 1.0)
    for k in range(250, 500):
        face.tick(k * 0.004, snap(k * 0.004))
    assert _interval(face, gcs, M.MAVLINK_MSG_ID_ATTITUDE, 2.0) == 20000


def test_heartbeat_interval_is_taken_as_ardupilot_does():
    face, gcs = _face()
    r = gcs.decode(face.handle(_command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 500000), 0))
    assert r[0].result == M.MAV_RESULT_ACCEPTED  # DENIED until session 15
    assert _interval(face, gcs, M.MAVLINK_MSG_ID_HEARTBEAT) == 500000
    n = sum(m.get_type() == "HEARTBEAT" for k in range(500) for m in gcs.decode(face.tick(k * 0.02, snap(k * 0.02))))
    assert abs(n - 20) <= 1  # 10 s at 2 Hz
    face.handle(_command(gcs, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_HEARTBEAT, 0), 10.0)
    assert _interval(face, gcs, M.MAVLINK_MSG_ID_HEARTBEAT) == 1_000_000  # 0: the default again


def test_autopilot_version_advertises_command_int_and_mission_int():
    face, gcs = _face()
    r = gcs.decode(face.handle(_command(gcs, M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION), 0))
    caps = r[1].capabilities
    assert caps & M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT and caps & M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert not caps & M.MAV_PROTOCOL_CAPABILITY_FTP


# ------------------------------------------------------------------ 9. STATUSTEXT ranges


def test_a_refused_range_is_never_cut_inside_a_number():
    table = ParamTable([ParamSpec("COMPASS_DEC", 0.0, min=-math.pi, max=math.pi),
                        ParamSpec("FERR_R", 1.0, min=1e-12, max=1e9),
                        ParamSpec("ABCDEFGHIJKLMNOP", 0.0, min=-1.234567e-6, max=9.87654e-7)])
    face, gcs = VehicleFace(params=table), Gcs()
    for name, value in (("COMPASS_DEC", 4.0), ("FERR_R", 1e10), ("ABCDEFGHIJKLMNOP", 1.0)):
        text = [m.text for m in gcs.decode(face.handle(set_msg(gcs, name, value), 0)) if m.get_type() == "STATUSTEXT"][0]
        assert len(text) <= 50 and name in text, text
        lo, hi = text.rsplit("outside ", 1)[1].split("..")
        spec = table.spec(name)
        # the bounds as said are the bounds, to the digits said (3.1415 read as 3.14159 was wrong)
        assert math.isclose(float(lo), spec.min, rel_tol=5e-3) and math.isclose(float(hi), spec.max, rel_tol=5e-3), text
    assert text != "" and [m.text for m in gcs.decode(face.handle(set_msg(gcs, "COMPASS_DEC", 4.0), 0))
                           if m.get_type() == "STATUSTEXT"] == ["COMPASS_DEC denied: outside -3.14159..3.14159"]


# ------------------------------------------------------------------ 7, 8, 10: `estimate` options


def _free_port(kind=socket.SOCK_DGRAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _estimate(*args, timeout=30):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run([sys.executable, "-m", "quadsitl.cli", "estimate", "--attitude", "dcm", *args],
                          capture_output=True, text=True, timeout=timeout, env=env)


def test_gcs_on_the_listen_port_is_named_as_such():
    port = _free_port()
    r = _estimate("--listen", f"udp:127.0.0.1:{port}", "--gcs", f"udpin:127.0.0.1:{port}", "--idle-exit", "0.5")
    assert r.returncode == 2
    assert "--listen port" in r.stderr and "another process" not in r.stderr, r.stderr


def test_a_gcs_given_twice_is_one_link(tmp_path):
    gport = _free_port()
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", gport))
    rx.settimeout(0.2)
    key = tmp_path / "phrase.txt"
    key.write_text("correct horse battery staple\n")
    try:
        r = subprocess.Popen([sys.executable, "-m", "quadsitl.cli", "estimate", "--attitude", "dcm", "--listen",
                              f"udp:127.0.0.1:{_free_port()}", "--gcs", f"udpout:127.0.0.1:{gport}",
                              "--gcs", f"udpout:localhost:{gport}", "--idle-exit", "2.5", "--signing-key", str(key)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        from protocol.mavlink import Decoder

        # everything it sends until it idles out (2.5 s after its start-up, which on a loaded
        # machine can itself take seconds: a fixed 2 s window once heard nothing)
        dec, seqs, t_end = Decoder(), [], time.monotonic() + 60.0
        while time.monotonic() < t_end and r.poll() is None:
            try:
                data = rx.recv(65536)
            except socket.timeout:
                continue
            seqs += [m.get_seq() for m in dec.feed(data)]
        out, err = r.communicate(timeout=30)
    finally:
        rx.close()
    assert r.returncode == 0, err
    assert "ignored: --gcs udpout:localhost" in err, err
    assert seqs and len(set(seqs)) == len(seqs), seqs  # every packet once (twice until session 15)
    # the passphrase with spaces: a note on how MAVProxy reads one (its first word only, unquoted)
    assert "double quotes" in err, err


def test_a_param_set_heard_on_another_link_keeps_that_links_sequence_in_order():
    """Found in the review of this session's change: the value a PARAM_SET on link A broadcasts
    to link B was encoded at the set, taking B's next sequence number, and sent at B's next tick,
    after replies B's own requests got in the same frame: B saw seq 8 before 7. It is now kept as
    a message and encoded at B's tick."""
    bridge, node, (a, b), clock, step = _bench()
    ga, gb = Gcs(), Gcs()
    b.sent.clear()
    a.inbox.append(set_msg(ga, "AHRS_YAW_P", 0.35))  # a PARAM_SET on link A ...
    b.inbox.append(gb.msg(M.MAVLink_param_request_read_message(1, 1, b"AHRS_RP_P", -1)))  # ... a read on B
    step(3)
    ms = _decode(gb, b)
    values = [m for m in ms if m.get_type() == "PARAM_VALUE"]
    assert {m.param_id for m in values} >= {"AHRS_YAW_P", "AHRS_RP_P"}
    seqs = [m.get_seq() for m in ms]
    assert all((y - x) % 256 == 1 for x, y in zip(seqs, seqs[1:])), seqs
