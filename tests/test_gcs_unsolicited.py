"""Session 14: a PARAM_VALUE the bridge sends on its own (the first fix's automatic
COMPASS_DEC, the in-flight compass calibration's offsets) carries param_index -1 (65535 on the
wire), as ArduPilot's GCS::send_parameter_value does, so that MAVProxy does not count it as one of
the list it has yet to fetch (it then fetched 18 of 19 one by one and never sent
PARAM_REQUEST_LIST: no banner)."""

from __future__ import annotations

import math
import types

import pytest

from test_gcs import Gcs
from test_gcs_bridge import _flying


def _announced_compass_dec():
    core, node, bridge, link, step = _flying(attitude=("dcm",))
    link.sent.clear()
    core.set_declination(math.radians(4.0), "igrf")  # what the core does at the first fix
    step()
    got = [m for m in Gcs().decode(link.sent) if m.get_type() == "PARAM_VALUE"]
    return bridge, got


def test_an_announced_value_is_no_list_entry():
    bridge, got = _announced_compass_dec()
    assert [(m.param_id, m.param_index, m.param_count) for m in got] == [("COMPASS_DEC", 65535, len(bridge.face.params))]


def test_mavproxy_still_asks_for_the_list_after_an_announced_value():
    from MAVProxy.modules import mavproxy_param as mp  # in the test extra: missing, it fails
    from pymavlink import mavparm

    bridge, got = _announced_compass_dec()
    asked = []
    master = types.SimpleNamespace(param_fetch_all=lambda: asked.append("list"),
                                   param_fetch_one=lambda i: asked.append(i),
                                   time_since=lambda kind: 10.0)
    mpstate = types.SimpleNamespace(settings=types.SimpleNamespace(param_ftp=False))
    ps = mp.ParamState(mavparm.MAVParmDict(), None, "quadsitl", "mav.parm", mpstate, (1, 1))
    for m in got:  # MAVProxy's own handling of the announce, before its first parameter check
        ps.handle_mavlink_packet(master, m)
    ps.fetch_check(master, force=True)
    assert asked == ["list"]  # was [0, 2, 3, ...]: the announce was taken as parameter 1 of the list
    assert ps.mav_param["COMPASS_DEC"] == pytest.approx(math.radians(4.0), abs=1e-6)  # the value is still taken
