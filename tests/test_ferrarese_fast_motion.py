"""Ferrarese's two fast-motion options (off by default, the thesis's filter unchanged):
``accel_norm_std`` (the TRIAD's variance grows with | |f| - g |) and ``bias_learn_max_rate``
(no gyro-bias correction above a spin rate). Derivations: docs/kalman_attitude.md 2.9."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from estimators.base import MAX_PARAM
from estimators.ferrarese import FerrareseFilter, FerrareseParams
from quadsitl import frames as F

from helpers_kalman import run, simulate

SEED = 20261213


@pytest.mark.parametrize("field, value", [("accel_norm_std", 0.0), ("accel_norm_std", -1.0),
                                          ("accel_norm_std", math.nan), ("bias_learn_max_rate", 0.0),
                                          ("bias_learn_max_rate", math.inf),
                                          ("accel_norm_std", 1e300)])
def test_options_refuse_non_positive_or_non_finite_values(field, value):
    with pytest.raises(ValueError, match=field):
        FerrareseParams(**{field: value})


def _shove(n, dt):
    """1 s of 4 m/s^2 north and 4 m/s^2 up from t = 1 s: the apparent vertical tilts by
    atan(4 / 13.8) = 16 deg and |f| = 14.4 m/s^2, 4.6 above g."""
    a_n = np.zeros((n, 3))
    a_n[int(1 / dt):int(2 / dt)] = (4.0, 0.0, -4.0)
    return a_n


def test_accel_norm_std_keeps_the_tilt_through_a_shove_that_changes_the_norm():
    # GIVEN a static vehicle shoved for 1 s (above) with the thesis's noise, compass every 12th
    # sample, the filter started at the truth.
    # The filter's gain on the TRIAD is K ~ P / (P + s r) with P << r here, so scaling R by
    # s = 1 + (d / sigma)^2 (d = 4.6, sigma = 0.5: s = 85) divides the per-sample gain by ~s.
    # Over the N = 100 disturbed samples the error the measurement pulls in is
    # theta (1 - (1 - K)^N): without the option at least theta N K / (1 + N K), with it at
    # most theta N K / s, so the ratio is below (1 + N K) / s: 0.02 for the N K ~ 0.5 that the
    # run without the option shows (6.7 of 16 deg pulled in), plus the noise floor (~0.07 deg).
    # THEN the tilt error with the option is under a tenth of the one without (which exceeds
    # 3 deg; measured 0.17 against 6.7), and on the undisturbed samples (|f| = g within noise: d ~ 0.1, s ~ 1.04)
    # the option changes the error by less than 0.1 deg.
    dt = 0.01
    n = int(4 / dt)
    q_true = F.quat_from_euler(0.05, 0.1, 0.3)
    errs = {}
    for std in (None, 0.5):
        rng = np.random.default_rng(SEED)
        q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_var=1e-5, accel_var=0.004,
                                       mag_std=0.005, mag_every=12, a_n=_shove(n, dt))
        f = FerrareseFilter(FerrareseParams(accel_norm_std=std), q0=q_true)
        errs[std] = np.degrees(np.abs(F.euler_error(run(f, gyro, accel, mag, dt), q)[:, :2])).max(axis=1)
    before = slice(0, int(1 / dt))
    assert errs[None].max() > 3.0
    assert errs[0.5].max() < 0.1 * errs[None].max(), (errs[0.5].max(), errs[None].max())
    assert np.abs(errs[0.5][before] - errs[None][before]).max() < 0.1


def _tumble(n, dt, scale):
    t = np.arange(n) * dt
    return scale * np.column_stack([0.6 * np.sin(1.3 * t), 0.5 * np.cos(0.9 * t), np.full(n, 0.8)])


def test_bias_learn_max_rate_freezes_the_bias_above_the_rate_only():
    # GIVEN a tumbling vehicle with a gyro bias; its rate is 0.8-1.1 rad/s throughout.
    # THEN with the limit at 0.5 rad/s the bias estimate never moves from its start (exactly:
    # its gain rows are zero) while the default filter's does; the covariance stays symmetric
    # positive semi-definite (the Joseph form holds for any gain); and with the limit above
    # every rate the run is bit-identical to the default.
    dt = 0.004
    n = int(10 / dt)
    w = _tumble(n, dt, 1.0)
    assert np.linalg.norm(w, axis=1).min() > 0.75
    rng = np.random.default_rng(SEED + 1)
    bias = np.array([0.01, -0.02, 0.015])
    q, gyro, accel, mag = simulate(w, F.quat_from_euler(0.0, 0.0, 0.0), dt, rng, gyro_bias=bias, gyro_var=1e-5,
                                   accel_var=0.004, mag_std=0.005, mag_every=31)
    frozen = FerrareseFilter(FerrareseParams(bias_learn_max_rate=0.5), q0=q[0])
    moved = []
    for k in range(n):
        m = None if np.isnan(mag[k, 0]) else mag[k]
        frozen.update(gyro[k], accel[k], m, dt)
        moved.append(np.abs(frozen.gyro_bias_b).max())
    assert max(moved) == 0.0
    P = frozen.covariance
    np.testing.assert_array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-12 * np.abs(P).max()
    default = FerrareseFilter(q0=q[0])
    est_default = run(default, gyro, accel, mag, dt)
    assert np.abs(default.gyro_bias_b).max() > 0.005
    loose = FerrareseFilter(FerrareseParams(bias_learn_max_rate=2.0), q0=q[0])
    np.testing.assert_array_equal(run(loose, gyro, accel, mag, dt), est_default)
    np.testing.assert_array_equal(loose.gyro_bias_b, default.gyro_bias_b)


def test_both_options_inert_are_the_thesis_filter_bit_for_bit():
    # The options' code paths with values that cannot act (a norm tolerance so wide that the
    # scale is exactly 1.0, a spin-rate limit no sample reaches) give the thesis filter's
    # numbers bit for bit: the scaled R, the Joseph form's R block and the gain are the same
    # arithmetic. (The defaults, None, skip those paths; checked against the pre-option code on
    # the thesis flights in review.)
    dt = 0.004
    n = int(3 / dt)
    rng = np.random.default_rng(SEED + 2)
    q, gyro, accel, mag = simulate(_tumble(n, dt, 0.5), F.quat_from_euler(0.1, 0.0, 0.2), dt, rng,
                                   gyro_var=1e-5, accel_var=0.004, mag_std=0.005, mag_every=31,
                                   a_n=_shove(n, dt))
    a = run(FerrareseFilter(q0=q[0]), gyro, accel, mag, dt)
    inert = FerrareseFilter(FerrareseParams(accel_norm_std=MAX_PARAM, bias_learn_max_rate=MAX_PARAM), q0=q[0])
    b = run(inert, gyro, accel, mag, dt)
    assert inert._r_scale == 1.0
    np.testing.assert_array_equal(a, b)
    heading = FerrareseParams(meas_var_yaw=100.0)
    c = run(FerrareseFilter(heading, q0=q[0]), gyro, accel, mag, dt)
    d = run(FerrareseFilter(dataclasses.replace(heading, accel_norm_std=MAX_PARAM), q0=q[0]), gyro, accel, mag, dt)
    np.testing.assert_array_equal(c, d)
    assert np.abs(c - a).max() > 1e-6  # meas_var_yaw does act, so the second check means something


def test_every_shipped_params_file_loads_with_its_stated_values():
    # params/**/*.json are what the docs tell users to pass to --params: each must load, and
    # every field it names must reach the params object unchanged.
    import json
    from pathlib import Path

    from quadsitl.tune import load_params_file

    files = sorted((Path(__file__).resolve().parents[1] / "params").rglob("*.json"))
    assert any(f.name == "ferrarese_fast_motion.json" for f in files)
    for f in files:
        doc = json.loads(f.read_text(encoding="utf-8"))
        name, params = load_params_file(f)
        assert name == doc["filter"]
        for field, value in doc["params"].items():
            assert getattr(params, field) == pytest.approx(value), (f, field)


def test_accel_norm_std_expects_the_gps_norm_when_the_gps_acceleration_corrects_the_reference():
    # GIVEN the shove above with its acceleration given as a per-sample GPS acceleration
    # (use_gps_accel without averaging: the reference is g_n - a_n, exact here). THEN the
    # measured |f| is what that reference expects: the variance scale stays within noise of 1
    # through the shove (accelerometer noise 0.063 m/s^2 per axis against a sigma of 0.5: the
    # 4-sigma norm error 0.25 gives s = 1.25), where against g it would be ~85.
    dt = 0.01
    n = int(4 / dt)
    q_true = F.quat_from_euler(0.05, 0.1, 0.3)
    a_n = _shove(n, dt)
    rng = np.random.default_rng(SEED)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_var=1e-5, accel_var=0.004,
                                   mag_std=0.005, mag_every=12, a_n=a_n)
    f = FerrareseFilter(FerrareseParams(accel_norm_std=0.5, use_gps_accel=True, gps_accel_average=False), q0=q_true)
    scale = []
    for k in range(n):
        m = None if np.isnan(mag[k, 0]) else mag[k]
        f.update(gyro[k], accel[k], m, dt, a_n[k])
        scale.append(f._r_scale)
    shove = slice(int(1 / dt), int(2 / dt))
    assert max(scale[shove]) < 1.25, max(scale[shove])
    assert np.degrees(np.abs(F.euler_error(f.q_nb, q[-1])[:2])).max() < 0.5
