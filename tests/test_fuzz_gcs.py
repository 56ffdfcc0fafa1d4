"""The ground-station face fuzzed (hypothesis): whatever a ground station (or anything else on the
link) sends, with any value the fields carry (float32 NaN and infinities, the integer fields'
whole ranges, unknown names and ids), interleaved with the face's own ticks, must never raise
out of it; every parameter stays finite and inside its range; every packet the face sends
decodes, with finite values; and no request can make it flood the link."""

from __future__ import annotations

import math

import numpy as np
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
                        M.MAV_CMD_GET_HOME_POSITION, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 65535])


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
    st.just(M.MAVLink_mission_request_list_message(1, 1, 0)),
    st.just(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)),
)


def _finite(msgs, where):
    for m in msgs:
        for k, v in m.to_dict().items():
            if isinstance(v, float):
                assert math.isfinite(v), (where, m.get_type(), k, v)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(reqs=st.lists(st.tuples(request, st.floats(0.0, 2.0)), min_size=1, max_size=60))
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
