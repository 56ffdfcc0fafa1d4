"""The estimator core fuzzed (hypothesis): what ``quadsitl estimate`` and ``replay`` run on every
frame, with the calibrations, the GPS acceleration, the position filters and the declination
look-up behind it. Random streams mix good frames with broken ones (NaN, infinite or absurd
IMU / magnetometer / barometer values, GPS fixes with impossible coordinates, speeds or fix
types, time running backwards or jumping past MAX_DT_S); after every frame no exception may
have escaped and every output must be finite: unit quaternions for every filter, the body rate,
the position and the velocity (a broken gyro sample holds the last rate: before session 10 the
core passed it on as NaN, which this test found)."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.frames import GRAVITY
from quadsitl.samples import BaroSample, GpsFix, ImuSample, MagSample

CONFIGS = {
    "defaults": CoreConfig(declination_deg=2.5),
    "igrf+gps-accel+rest-cal": CoreConfig(gps_accel=True, rest_calibration_s=1.0),
    "premerlani+ardupilot-position": CoreConfig(declination_deg=0.0, mag_calibration="premerlani",
                                                position="ardupilot"),
}

WEIRD = (math.nan, math.inf, -math.inf, 1e300, 1e30, 1e6)
N_FRAMES = 700

frame = st.one_of(
    st.just(("good", None, None)),
    st.tuples(st.just("imu"), st.sampled_from(["gyro", "accel"]), st.sampled_from(WEIRD)),
    st.tuples(st.just("mag"), st.just(""), st.sampled_from(WEIRD + (0.0,))),
    st.tuples(st.just("baro"), st.sampled_from(["pressure", "temperature", "time"]),
              st.sampled_from(WEIRD + (0.0, -1.0))),
    st.tuples(st.just("gps"), st.sampled_from(["lat", "lon", "alt", "speed", "fix", "time"]),
              st.sampled_from(WEIRD + (95.0, -1.0, 0.0))),
    st.tuples(st.just("time"), st.just(""), st.sampled_from([-0.004, 0.0, 0.7, 100.0])),
)


def _check(out, where):
    for name, q in out.attitude.items():
        q = np.asarray(q, dtype=float)
        assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-6, (where, name, q)
    assert np.all(np.isfinite(out.omega_b)), where
    p, v = np.asarray(out.p_n, dtype=float), np.asarray(out.v_n, dtype=float)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(v)), (where, p, v)


@pytest.mark.parametrize("name", sorted(CONFIGS))
@settings(max_examples=8, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(events=st.dictionaries(st.integers(0, N_FRAMES - 1), frame, max_size=40), seed=st.integers(0, 2**32 - 1))
def test_no_stream_of_broken_frames_breaks_the_core(name, events, seed):
    # N_FRAMES frames (2.8 s at 250 Hz: the 1 s rest calibration closes, 28 GPS fixes give the
    # GPS acceleration, 23 compass readings) with up to 40 of them broken by the drawn events
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    core = EstimatorCore(CONFIGS[name])
    stream = [events.get(i, ("good", None, None)) for i in range(N_FRAMES)]
    t = 0.0
    mag_b = np.array([0.49, 0.0, 0.87]) * 47e-6
    for i, (kind, what, value) in enumerate(stream):
        t += 0.004
        t_frame = t
        gyro = rng.normal(0.0, 0.02, 3)
        acc = np.array([0.0, 0.0, -GRAVITY]) + rng.normal(0.0, 0.05, 3)
        mag = MagSample(t, mag_b + rng.normal(0.0, 1e-7, 3)) if i % 31 == 0 else None
        baro = BaroSample(t, 101000.0 + rng.normal(0.0, 20.0), 288.0) if i % 12 == 0 else None
        gps = None
        if i % 25 == 0:
            gps = GpsFix(t, 3, 44.22 + rng.normal(0, 1e-5), 12.04 + rng.normal(0, 1e-5), 30.0,
                         rng.normal(0.0, 0.2, 3), satellites=7, hdop=1.4)
        if kind == "imu":
            (gyro if what == "gyro" else acc)[rng.integers(3)] = value
        elif kind == "mag":
            mag = MagSample(t, mag_b * value if value in (0.0, 1e6) else np.array([value, 0.0, 1e-5]))
        elif kind == "baro":
            if what == "pressure":
                baro = BaroSample(t, value, 288.0)
            elif what == "temperature":
                baro = BaroSample(t, 101000.0, value)
            else:
                baro = BaroSample(value, 101000.0, 288.0)
        elif kind == "gps":
            f = dict(t_s=t, fix_type=3, lat_deg=44.22, lon_deg=12.04, alt_m=30.0, v_n=np.zeros(3))
            if what == "lat":
                f["lat_deg"] = value
            elif what == "lon":
                f["lon_deg"] = value
            elif what == "alt":
                f["alt_m"] = value
            elif what == "speed":
                f["v_n"] = np.array([value, 0.0, 0.0])
            elif what == "fix":
                f["fix_type"] = 0 if not math.isfinite(value) else int(min(max(value, -5), 5))
            else:
                f["t_s"] = value
            gps = GpsFix(**f)
        elif kind == "time":
            t_frame = t + value  # backwards, repeated, or a gap the filters cannot bridge
            t = max(t, t_frame)
        out = core.process(ImuSample(t_frame, gyro, acc), mag, baro, gps)
        _check(out, (name, i, kind, what, value))


@pytest.mark.parametrize("kind, extra", [("premerlani", {}), ("crassidis", {"mag_offsets_t": (0.0, 0.0, 0.0)})])
@pytest.mark.parametrize("huge", [1e200, 1e300])
def test_one_huge_compass_reading_does_not_cost_the_compass(kind, extra, huge):
    # session 13 audit: one finite reading of 1e200-1e300 T went into the core's calibrator
    # (Premerlani's clip computed inf * 0, Crassidis fused it), its offsets became NaN and every
    # later reading was corrected to NaN: each filter counted 55 rejected samples of 56 and flew
    # on without a compass. Now the reading is refused before the calibrator, once per filter.
    core = EstimatorCore(CoreConfig(declination_deg=0.0, mag_calibration=kind, **extra))
    accel = np.array([0.0, 0.0, -GRAVITY])
    field = np.array([2e-5, 0.0, 4e-5])
    n_mag = 0
    for k in range(2000):
        mag = None
        if k % 31 == 0:
            n_mag += 1
            mag = MagSample(k * 0.004, np.array([huge, huge, 0.0]) if k == 310 else field)
        core.process(ImuSample(k * 0.004, np.zeros(3), accel), mag)
    offsets = core.mag_calibrator.offsets_b if kind == "premerlani" else core.mag_calibrator.bias_b
    assert np.all(np.isfinite(offsets)), offsets
    assert n_mag == 65
    for name, f in core.filters.items():
        assert f.counters["nonfinite"] == 1, (name, f.counters)
