"""The ground-station face fuzzed (hypothesis): whatever a ground station (or anything else on the
link) sends, with any value the fields carry (float32 NaN and infinities, the integer fields'
whole ranges, unknown names and ids), interleaved with the face's own ticks, must never raise
out of it; every parameter stays finite and inside its range; every packet the face sends
decodes, with finite values; and no request can make it flood the link."""

from __future__ import annotations

import math

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from protocol.gcs import M, VehicleFace
from protocol.mavlink import Decoder

from test_gcs import GCS_SYS, Gcs, face_and_gcs, snap, specs  # noqa: F401

# the special values first: hypothesis draws NaN from floats() only rarely
F32 = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -1.0, 1.0, 511.0, 512.0, 33.0, 1e-3, 1e9,
                                 3.4e38]),
                st.floats(width=32, allow_nan=True, allow_infinity=True))
U8 = st.integers(0, 255)
NAMES = st.one_of(st.sampled_from([s.name for s in specs()]), st.binary(max_size=16))
CMDS = st.sampled_from([M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAV_CMD_REQUEST_MESSAGE,
                        M.MAV_CMD_GET_HOME_POSITION, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_DO_SET_MODE,
                        M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 65535])
U32 = st.integers(0, 2**32 - 1)


def _name(n):
    return n.encode() if isinstance(n, str) else n


request = st.one_of(
    st.builds(lambda n, v, t, ts: M.MAVLink_param_set_message(ts, 1, _name(n), v, t), NAMES, F32, U8,
              st.sampled_from([1, 0, 7])),
    st.builds(lambda n, i: M.MAVLink_param_request_read_message(1, 1, _name(n), i), NAMES, st.integers(-32768, 32767)),
    st.just(M.MAVLink_param_request_list_message(1, 1)),
    st.builds(lambda sid, rate, ss: M.MAVLink_request_data_stream_message(1, 1, sid, rate, ss), U8,
              st.integers(0, 65535), U8),
    st.builds(lambda c, ps, tc: M.MAVLink_command_long_message(1, tc, c, 0, *ps), CMDS,
              st.lists(F32, min_size=7, max_size=7), st.sampled_from([1, 0, 9])),
    st.builds(lambda c, ps: M.MAVLink_command_int_message(1, 1, 0, c, 0, 0, *ps[:4], 0, 0, ps[4]), CMDS,
              st.lists(F32, min_size=5, max_size=5)),
    st.builds(lambda p: M.MAVLink_file_transfer_protocol_message(0, 1, 1, list(p.ljust(251, b"\0"))),
              st.binary(max_size=251)),
    st.builds(lambda t: M.MAVLink_mission_request_list_message(1, 1, t), U8),
    st.builds(lambda n, t: M.MAVLink_mission_count_message(1, 1, n, t), st.integers(0, 65535), U8),
    st.builds(lambda t: M.MAVLink_mission_clear_all_message(1, 1, t), U8),
    st.builds(lambda b, c: M.MAVLink_set_mode_message(1, b, c), U8, U32),
    st.just(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)),
)


def _finite(msgs, where):
    for m in msgs:
        for k, v in m.to_dict().items():
            if isinstance(v, float):
                assert math.isfinite(v), (where, m.get_type(), k, v)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(reqs=st.lists(st.tuples(request, st.floats(0.0, 0.5)), min_size=20, max_size=60))
def test_no_request_breaks_the_face(reqs):
    face, gcs, table, _changes = face_and_gcs()
    rx = Decoder()
    now = 0.0
    for i, (m, dt) in enumerate(reqs):
        msg = gcs.msg(m)
        _finite(rx.feed(b"".join(face.handle(msg, now))), (i, m.get_type()))
        for name in table.names:
            v, spec = table[name], table.spec(name)
            assert math.isfinite(v) and spec.min <= v <= spec.max, (name, v)
        t_end = now + dt
        sent = 0
        while now < t_end:  # the face ticked at 50 Hz for dt seconds
            now += 0.02
            out = face.tick(now, snap(now))
            sent += len(out)
            _finite(rx.feed(b"".join(out)), (i, "tick"))
        # no request floods the link: every stream at its cap and the parameter list paced still
        # send a bounded number of packets per second
        assert sent <= max(1, int(dt / 0.02) + 1) * 60, (i, m.get_type(), sent)
    assert rx.stats.bad_crc == 0 and rx.stats.bad_data == 0


def test_a_message_the_face_cannot_handle_does_not_stop_the_estimator(capsys):
    # the bridge's safety net for faults of ours the fuzz has not found: the message is dropped,
    # counted and said once per type on stderr; the frames go on being answered
    from quadsitl.estimation import CoreConfig, EstimatorCore
    from quadsitl.nodes.estimate_node import EstimateNode
    from quadsitl.nodes.gcs_bridge import GcsBridge
    from quadsitl.nodes.sim_node import SimNode
    from sitl.scenario import load_scenario
    from sitl.simulation import Simulation

    gcs = Gcs()
    hb = gcs.msg(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))

    class Link:  # two heartbeats waiting on every poll
        def recv_messages(self, timeout_s):
            self.n = getattr(self, "n", 0) + 1
            return [hb, hb] if self.n % 2 else []

        def send(self, data):
            pass

    bridge = GcsBridge([Link()])
    node = EstimateNode(EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5)), None, face=bridge)
    bridge._ensure_face(node).handle = lambda m, now: 1 / 0  # a fault in the face
    sim = Simulation(load_scenario("hover").replace(duration_s=0.2))
    sn = SimNode(sim)
    answered = 0
    for _ in range(5):
        answered += node.answer(sn._encode_frame(sim.sense())[0]) is not None
        bridge.after_frame(node)
        sim.advance(None)
    assert answered == 5 and bridge.handler_errors == {"HEARTBEAT": 10}  # two a frame, all dropped
    err = capsys.readouterr().err
    assert err.count("could not be handled") == 1 and "ZeroDivisionError" in err

