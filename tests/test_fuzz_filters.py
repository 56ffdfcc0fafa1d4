"""The shared bad-input policy of estimators/base.py, fuzzed: random streams that mix good samples
with every kind of bad one (NaN and infinities in any axis of any sensor, huge finite values, a
zero or tiny accelerometer or magnetometer, a non-finite GPS acceleration, bad time steps) go
through every attitude filter, and after every call the state must be finite with a unit
quaternion, every non-finite sample must be rejected and counted, and a bad dt must raise
BadTimeStep and leave the state as it was. The per-filter tests (test_dcm.py and the others)
check each case by hand; this one looks for the combinations nobody wrote down. The examples are
derandomized (the same every run: a suite must not fail by chance); to hunt, run it locally with
a larger ``max_examples`` (3000 per filter found nothing more in session 10)."""

from __future__ import annotations

import math
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from estimators import dcm, ferrarese, madgwick, suh
from estimators.base import MAX_ABS_SAMPLE, BadTimeStep
from quadsitl.frames import GRAVITY

FILTERS = {
    "dcm": lambda: dcm.DcmFilter(dcm.DcmParams()),
    "dcm-ardupilot": lambda: dcm.DcmFilter(dcm.DcmParams.ardupilot(accel_yaw="ardupilot")),
    "dcm-gps-delay": lambda: dcm.DcmFilter(dcm.DcmParams(gps_delay_s=0.3)),
    "madgwick": lambda: madgwick.MadgwickFilter(madgwick.MadgwickParams()),
    "suh": lambda: suh.SuhFilter(suh.SuhParams(use_gps_accel=True)),
    "ferrarese": lambda: ferrarese.FerrareseFilter(ferrarese.FerrareseParams(use_gps_accel=True)),
}

GOOD_MAG = np.array([0.49, 0.0, 0.87]) * 47e-6  # a field at 60 deg dip, tesla
N_SAMPLES = 300
GOOD = ("good", "", 0, 0.0)
GOOD_ACC = np.array([0.0, 0.0, -GRAVITY])

# what may go wrong with one sample: (kind, sensor, axis, value)
BAD_VALUES = (math.nan, math.inf, -math.inf)
HUGE = (1e3, 1e6, -1e6, 5e8)  # physically absurd, yet within MAX_ABS_SAMPLE: taken
BROKEN = (1e30, -1e300)  # beyond MAX_ABS_SAMPLE: rejected like a non-finite value

sample = st.one_of(
    st.tuples(st.just("good"), st.just(""), st.just(0), st.just(0.0)),
    st.tuples(st.just("nonfinite"), st.sampled_from(["gyro", "accel", "mag"]), st.integers(0, 2),
              st.sampled_from(BAD_VALUES)),
    st.tuples(st.just("huge"), st.sampled_from(["gyro", "accel", "mag"]), st.integers(0, 2), st.sampled_from(HUGE)),
    st.tuples(st.just("nonfinite"), st.sampled_from(["gyro", "accel", "mag"]), st.integers(0, 2),
              st.sampled_from(BROKEN)),
    st.tuples(st.just("zero"), st.sampled_from(["accel", "mag"]), st.just(0), st.sampled_from([0.0, 1e-3])),
    st.tuples(st.just("ref"), st.just(""), st.integers(0, 2), st.sampled_from([math.nan, math.inf, 1e6, 1e30])),
    st.tuples(st.just("dt"), st.just(""), st.just(0), st.sampled_from([0.0, -0.004, 0.6, math.nan, math.inf])),
    st.tuples(st.just("spin"), st.just(""), st.integers(0, 2), st.sampled_from([30.0, -30.0])),
)


def _state(f):
    cov = f.covariance
    return (np.array(f.q_nb, dtype=float), np.array(f.gyro_bias_b, dtype=float),
            None if cov is None else np.array(cov, dtype=float))


def _assert_sane(f, where):
    q, b, cov = _state(f)
    assert np.all(np.isfinite(q)) and abs(np.linalg.norm(q) - 1.0) < 1e-6, (where, q)
    assert np.all(np.isfinite(b)), (where, b)
    if cov is not None:
        assert np.all(np.isfinite(cov)), where


@pytest.mark.parametrize("name", sorted(FILTERS))
@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(events=st.dictionaries(st.integers(0, N_SAMPLES - 1), sample, max_size=40), seed=st.integers(0, 2**32 - 1))
def test_no_stream_of_bad_samples_breaks_a_filter(name, events, seed):
    # N_SAMPLES samples (1.2 s at 250 Hz: past the alignment, a compass every 3rd sample, a GPS
    # acceleration every 5th) with up to 40 of them replaced by the drawn events; the filter's
    # name varies the noise, so that each filter sees its own streams
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    f = FILTERS[name]()
    nonfinite = 0
    stream = [events.get(i, GOOD) for i in range(N_SAMPLES)]
    for i, (kind, sensor, axis, value) in enumerate(stream):
        gyro = rng.normal(0.0, 0.01, 3)
        acc = GOOD_ACC + rng.normal(0.0, 0.05, 3)
        mag = GOOD_MAG + rng.normal(0.0, 1e-7, 3) if i % 3 == 0 else None
        ref = rng.normal(0.0, 0.5, 3) if i % 5 == 0 else None
        dt = 0.004
        vecs = {"gyro": gyro, "accel": acc, "mag": mag if mag is not None else GOOD_MAG.copy()}
        if kind in ("nonfinite", "huge"):
            vecs[sensor][axis] = value
            if sensor == "mag":
                mag = vecs["mag"]
            nonfinite += kind == "nonfinite"
        elif kind == "zero":
            if sensor == "accel":
                acc = acc / np.linalg.norm(acc) * value
            else:
                mag = GOOD_MAG * value
        elif kind == "ref":
            ref = np.zeros(3)
            ref[axis] = value
            nonfinite += not abs(value) <= MAX_ABS_SAMPLE
        elif kind == "spin":
            gyro[axis] = value  # 30 rad/s: the spin-rate gains and limits
        elif kind == "dt":
            dt = value
        before = _state(f)
        if kind == "dt":
            with pytest.raises(BadTimeStep):
                f.update(gyro, acc, mag, dt, ref)
            after = _state(f)
            assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1]), (name, i)
            continue
        f.update(gyro, acc, mag, dt, ref)
        _assert_sane(f, (name, i, kind, sensor, axis, value))
    # every sample with a non-finite value (the GPS acceleration given with it included) was
    # rejected whole and counted
    assert f.counters.get("nonfinite", 0) == nonfinite, (name, dict(f.counters))


def test_suh_undoes_a_step_its_covariance_algebra_cannot_take():
    # an absurd but in-range sample can make Suh's innovation covariance singular (a 1e8 rad/s
    # gyro sample did on one state of this stream; which value does depends on the state), so the
    # undo is tested on a LinAlgError raised after the accelerometer update has written its
    # window: state, adaptive window and counters as before the step (but covariance_reset), the
    # covariance back to its start, and the filter runs on
    f = suh.SuhFilter(suh.SuhParams())
    rng = np.random.default_rng(3)
    for i in range(200):
        f.update(rng.normal(0, 0.01, 3), GOOD_ACC + rng.normal(0, 0.05, 3), GOOD_MAG if i % 3 == 0 else None, 0.004)
    q, n_res, res, counters = f.q_nb, f._n_res, f._res.copy(), dict(f.counters)
    real = f._fuse_accel

    def singular(*args, **kw):
        real(*args, **kw)
        raise np.linalg.LinAlgError("Singular matrix")

    f._fuse_accel = singular
    f.update(rng.normal(0, 0.01, 3), GOOD_ACC, GOOD_MAG, 0.004)
    del f._fuse_accel
    assert f.counters["covariance_reset"] == counters["covariance_reset"] + 1
    assert {k: v for k, v in f.counters.items() if k != "covariance_reset"} == \
        {k: v for k, v in counters.items() if k != "covariance_reset"}
    assert np.array_equal(f.q_nb, q) and f._n_res == n_res and np.array_equal(f._res, res)
    assert np.array_equal(f.covariance, f._P0)
    for i in range(50):
        f.update(rng.normal(0, 0.01, 3), GOOD_ACC, GOOD_MAG if i % 3 == 0 else None, 0.004)
        _assert_sane(f, i)
