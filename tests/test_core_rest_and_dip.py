"""EstimatorCore: the close of the at-rest gyro calibration restarts each filter's own bias
estimate at zero (docs/position_and_calibration.md, "In the core"), and a first fix at a site whose
IGRF dip is a few degrees off the configured one rebuilds the filters on the local dip."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadsitl.estimation import CoreConfig, EstimatorCore
from sitl.scenario import Environment, load_scenario
from sitl.simulation import Simulation


def _frames(sc):
    sim = Simulation(sc)
    out = []
    while not sim.done:
        out.append(sim.sense())
        sim.advance(None)
    return out


@pytest.fixture(scope="module")
def rest_run():
    # bias x10 gyro (0.03, 0.02, 0.04) rad/s, 2 s; the vehicle sits on the ground until the take-off
    # lifts it (~0.83 s): the 2 s window closes early there, on 208 samples
    frames = _frames(load_scenario("thesis-bias10").replace(duration_s=2.0))
    core = EstimatorCore(CoreConfig(declination_deg=2.5, rest_calibration_s=2.0))
    own, total, close = [], [], None
    for i, fr in enumerate(frames):
        core.process(fr.imu, fr.mag, fr.baro, fr.gps)
        own.append({k: np.array(f.gyro_bias_b, dtype=float) for k, f in core.filters.items()})
        total.append({k: core.gyro_bias_b(k) for k in core.filters})
        if close is None and core.counters.get("rest_calibrated", 0) > 0:
            close = i
    return core, own, total, close


def test_rest_calibration_close_restarts_the_filters_own_bias(rest_run):
    core, own, total, close = rest_run
    assert close is not None and close > 0 and core.counters.get("rest_calibrated") == close
    # the mean at rest is the true bias to a few noise sigmas (0.0032 rad/s / sqrt(208) ~ 2e-4)
    assert np.allclose(core.gyro_offset_b, [0.03, 0.02, 0.04], atol=1e-3)
    checked = 0
    for k in own[0]:
        b = np.array([o[k] for o in own])
        step = np.max(np.linalg.norm(np.diff(b[:close], axis=0), axis=1))  # largest one-sample change at rest
        before = np.linalg.norm(b[close - 1])
        if before <= 10.0 * step:
            continue  # learnt nothing measurable at rest (DCM: its estimate stays 0 here)
        checked += 1
        # at the close the filter's own estimate is set to zero, then the frame's one update
        # moves it by one sample's learning: at most ~ the largest rest step (measured 0.15-1.0x
        # of it); bound 2x. Kept instead of reset it would stay ~ `before`, > 10 steps.
        after = np.linalg.norm(b[close])
        assert after <= 2.0 * step, (k, before, after, step)
        # the total the core reports = the rest mean + what the filter learnt after the close
        assert np.allclose(total[close][k], core.gyro_offset_b + b[close], rtol=0, atol=1e-15)
        assert np.linalg.norm(total[close][k] - core.gyro_offset_b) <= 2.0 * step, k
    assert checked >= 3  # madgwick, suh, ferrarese


def test_dip_a_few_degrees_off_rebuilds_the_filters_on_the_local_field():
    # lat 40 N, lon 12.04 E (thesis epoch): IGRF dip 55.89 deg, 4.8 deg below the filters' default
    # 60.7 deg (the thesis site's). The core rebuilds past a 1 deg mismatch; a 1 rad
    # (57 deg) threshold would keep the 60.7 deg field.
    env = Environment(lat_deg=40.0, lon_deg=12.04, ground_alt_m=30.0)
    frames = _frames(load_scenario("hover").replace(duration_s=2.0, environment=env))
    core = EstimatorCore(CoreConfig())  # declination None: IGRF at the first fix
    for fr in frames:
        core.process(fr.imu, fr.mag, fr.baro, fr.gps)
    assert core.counters["gps_fixes"] >= 1
    dip = core.field[1]
    assert abs(math.degrees(dip) - 55.89) < 0.05
    assert math.radians(1.0) < abs(dip - math.radians(60.7)) < 1.0  # the window the rule must see
    assert core.counters["field_reinit"] == 1
    assert core.inclination_rad == dip
    for name, f in core.filters.items():
        assert f.params.mag_inclination_rad == pytest.approx(dip, abs=1e-12), name
