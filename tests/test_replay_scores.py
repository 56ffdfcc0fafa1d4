"""replay_hil's scores against the in-process evaluation on the same flight: the yaw error is
wrapped across +-180 deg, and the position error is taken in the right frame (the estimate's
first-fix origin added back with its sign).

The recording is held in memory (the simulator's frames as a :class:`HilRecording`, no tlog on
disk), so the replayed core sees exactly the float64 inputs evaluation.replay's core sees."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.logsource import HilRecording, LogStats
from quadsitl import evaluation as ev
from quadsitl.estimation import CoreConfig
from quadsitl.replay import replay_hil
from sitl.scenario import load_scenario

CFG = CoreConfig(declination_deg=2.5)  # fixed: no IGRF look-up
YAW0 = math.radians(150.0)


@pytest.fixture(scope="module")
def flight():
    # the hover vehicle taking off at heading 150 deg, then turning 150 -> -150 -> 150 -> -150 deg
    # (each a 60 deg turn the short way, through 180, held 1 s): the true yaw crosses +-180 deg
    # three times inside the scored window (from the mission start, 12.375 s, to 20 s)
    wps = [[[0.0, 0.0, -10.0], -YAW0, 1.0], [[0.0, 0.0, -10.0], YAW0, 1.0], [[0.0, 0.0, -10.0], -YAW0, 1.0]]
    sc = load_scenario("hover").replace(duration_s=20.0, plan_kind="waypoints",
                                        plan_args={"yaw": YAW0, "waypoints": wps})
    rec = ev.record_flight(sc)
    res = ev.replay(rec, CFG)
    hil = HilRecording(path="<memory>", frames=rec.frames, answers={}, stats=LogStats("hil-tlog"))
    rr = replay_hil(hil, CFG, skip_s=rec.mission_start_s)
    return rec, res, rr


def test_the_flight_crosses_180_deg_of_yaw(flight):
    _, _, rr = flight
    s = rr.series["scored"]
    y = rr.series["reference_deg"][s, 2]
    assert np.sum(np.abs(np.diff(y)) > 180.0) >= 3  # the test below is about something


def test_yaw_rmse_is_wrapped_across_180_deg(flight):
    _, res, rr = flight
    n = rr.compared_samples
    assert n == 1906  # (20 - 12.375) s at 250 Hz, plus the frame at 12.375
    # Bound 5 deg: on this flight every filter's wrapped yaw error stays below 3 deg at every
    # scored frame (measured max 1.3-3.0 deg; RMSE 0.8-2.4 deg), so its RMSE is below that max.
    # An unwrapped difference is ~360 deg at each frame where truth and estimate sit on opposite
    # sides of +-180; one such frame alone makes the RMSE >= 360 / sqrt(1906) = 8.2 deg > 5.
    assert 360.0 / math.sqrt(n) > 5.0
    for name, v in rr.attitude_rmse_deg.items():
        assert v["yaw"] < 5.0, (name, v)
        # and the same as evaluation's (frames.euler_error, wrapped) on the same frames
        e = ev.attitude_rmse_deg(res, name)
        assert v["yaw"] == pytest.approx(e["yaw"], abs=1e-6), (name, v, e)


def test_position_rmse_agrees_with_evaluation(flight):
    _, res, rr = flight
    assert rr.compared_samples == int(np.sum(res.t_s >= res.mission_start_s))
    ref = ev.position_rmse_m(res, "filter")
    # both score the same core on the same inputs over the same frames; evaluation shifts the
    # estimate by its first-fix origin's NED offset, replay converts it to geodetic and back at
    # the true position: the two agree to 1e-4 m (docs/report.md; measured 6e-7 m here), while a
    # first fix is metres from the scenario origin (GPS sigma ~ metres), so a wrong or missing
    # origin offset moves the RMSE by metres
    for ax in ("north", "east", "down"):
        assert rr.position_rmse_m[ax] == pytest.approx(ref[ax], abs=1e-4), (ax, rr.position_rmse_m, ref)
