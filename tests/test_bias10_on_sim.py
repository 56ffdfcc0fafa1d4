"""Closed-loop check on `thesis-bias10` (residual biases x 10: b_g = [0.03, 0.02, 0.04] rad/s,
hard iron [10, -5, 15] uT on a 47.1 uT field) of the core's calibrations, controller on the truth.

Bounds from the sensor model (sitl/sensor_presets.py), not from the run:

* at-rest gyro calibration over the first 1 s (250 samples; the take-off is a vertical climb
  with no commanded rotation): per-axis gyro noise sqrt(1e-5) = 3.2e-3 rad/s per sample, so the
  mean's sigma is 3.2e-3 / sqrt(250) = 2.0e-4 rad/s; 5 sigma = 1.0e-3 rad/s.
* Crassidis calibration (started from the linear least-squares solution): a residual hard
  iron |db| across the 23.0 uT horizontal field gives a heading error atan(|db| / 23.0); the
  thesis's own calibrated residual is 1.8 uT (seed b_m): we require |db| < 1.0 uT (2.5 deg),
  about 10x the 0.1 uT per-axis noise, which a 40-sample least squares beats by sqrt(40).
  Without calibration the 15 uT vertical and 11 uT horizontal offsets are 26 deg of heading.
* Madgwick without rest calibration: zeta = 3.0e-3 rad/s^2 bounds how fast the bias estimate
  moves, so the 0.04 rad/s z bias takes >= 13 s; by 40 s into the mission its z error must be
  below a quarter of the bias (0.01 rad/s), where with zeta = 0 it stays 0.04.
* Suh with `mag_bias_update=True`: the compass's yaw pseudo-measurement feeds the z bias. What
  limits it is not the compass noise (0.1 uT on the 23 uT horizontal field, 4.3e-3 rad at 8 Hz:
  a slope over 40 s is known to ~2e-5 rad/s) but the core feeding the raw, hard-iron-biased field
  until its calibrator starts (t ~ 26 s, a heading step of up to atan(11/23) = 26 deg the filter
  must unlearn). Same criterion as Madgwick: by 40 s into the mission its z error is below a
  quarter of the bias; before the 2026-12 fix (the bias correction of the compass update was
  computed, shrank P_bg, and was dropped) it stayed at the full 0.04 rad/s.
"""

import numpy as np
import pytest

from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.evaluation import record_flight, replay
from sitl.scenario import load_scenario

DURATION_S = 60.0
HARD_IRON_T = np.array([10e-6, -5e-6, 15e-6])


@pytest.fixture(scope="module")
def rec():
    return record_flight(load_scenario("thesis-bias10").replace(duration_s=DURATION_S))


@pytest.fixture(scope="module")
def calibrated(rec):
    cfg = CoreConfig(mag_calibration="crassidis", rest_calibration_s=1.0, attitude=("dcm", "madgwick", "ferrarese"))
    core = EstimatorCore(cfg)
    for f in rec.frames:
        core.process(f.imu, f.mag, f.baro, f.gps)
    return core, replay(rec, cfg)


def test_rest_gyro_calibration_within_five_sigma(calibrated, rec):
    core, _ = calibrated
    err = core.gyro_offset_b - rec.truth["gyro_bias_b"][0]
    assert np.all(np.abs(err) < 1.0e-3), err


def test_crassidis_hard_iron_within_one_microtesla(calibrated):
    core, _ = calibrated
    assert core.mag_calibrator is not None, "the calibration never started"
    assert np.linalg.norm(core.mag_calibrator.bias_b - HARD_IRON_T) < 1.0e-6, core.mag_calibrator.bias_b


def test_without_mag_calibration_the_hard_iron_reaches_the_filter(rec):
    # the core passes the raw reading: its norm keeps the 15 uT offset (|m| - 47.1 uT >> noise)
    core = EstimatorCore(CoreConfig(mag_calibration="none", attitude=("dcm",)))
    m = next(f.mag.mag_b for f in rec.frames if f.mag is not None)
    assert core._calibrated_mag(m) is m


def test_madgwick_learns_the_z_gyro_bias(rec):
    res = replay(rec, CoreConfig(attitude=("madgwick",), mag_calibration="crassidis"))
    t_end = res.t_s >= res.mission_start_s + 40.0
    err = res.gyro_bias_est["madgwick"][t_end] - res.gyro_bias_true[t_end]
    assert np.all(np.abs(err[:, 2]) < 0.01), np.abs(err[:, 2]).max()


def test_suh_learns_the_z_gyro_bias_through_the_compass(rec):
    res = replay(rec, CoreConfig(attitude=("suh",), mag_calibration="crassidis"))
    t_end = res.t_s >= res.mission_start_s + 40.0
    err = res.gyro_bias_est["suh"][t_end] - res.gyro_bias_true[t_end]
    assert np.all(np.abs(err[:, 2]) < 0.01), np.abs(err[:, 2]).max()


def _dcm_yaw_after_calibration_start(rec, realign: bool):
    from quadsitl.frames import euler_error, quat_to_dcm

    core = EstimatorCore(CoreConfig(attitude=("dcm",), mag_heading_realign=realign))  # true north (IGRF)
    errs, t_start, tilt_deg = [], None, None
    for k, f in enumerate(rec.frames):
        o = core.process(f.imu, f.mag, f.baro, f.gps)
        if t_start is None and core.mag_calibrator is not None:
            t_start = f.imu.t_s
            # the angle between the estimate's and the truth's earth down, in the body
            d_est, d_true = quat_to_dcm(o.q_nb)[2], quat_to_dcm(rec.truth["q_nb"][k])[2]
            tilt_deg = float(np.degrees(np.arccos(np.clip(d_est @ d_true, -1.0, 1.0))))
        if t_start is not None and f.imu.t_s - t_start <= 2.0:
            errs.append(abs(np.degrees(euler_error(o.q_nb, rec.truth["q_nb"][k]))[2]))
    return t_start, np.array(errs), core, tilt_deg


def test_heading_is_realigned_when_the_calibration_starts(rec):
    """Until the in-flight calibration starts the filters steer on the raw field; at the start
    the core turns each filter about the vertical onto the calibrated reading.
    Bound on the heading right after the turn: the calibration starts at 1-sigma 0.5 uT on the
    23 uT horizontal field (1.2 deg), the reading has 0.1 uT of noise (0.25 deg), and the turn
    projects the reading through the filter's own tilt: a tilt error e moves the horizontal
    field's direction by up to e tan(60.7 deg) (the DCM's e when the known-norm fit starts the
    calibration, ~16 s, is several degrees: its roll still carries the ten-times gyro bias).
    Over the 2 s after, the DCM without the re-alignment still carries most of the raw field's
    error: the mean with it is below half of that."""
    import math

    t_on, with_it, core, tilt = _dcm_yaw_after_calibration_start(rec, True)
    t_off, without, _, _ = _dcm_yaw_after_calibration_start(rec, False)
    assert t_on is not None and t_on == t_off and core.counters.get("heading_realign") == 1
    assert with_it[0] < 1.2 + 0.25 + tilt * math.tan(math.radians(60.7)), (with_it[0], tilt)
    assert np.mean(with_it) < 0.5 * np.mean(without)


def _calibration_start(rec, gps=True, **cfg):
    core = EstimatorCore(CoreConfig(attitude=("dcm",), **cfg))
    mags = []
    for f in rec.frames:
        core.process(f.imu, f.mag, f.baro, f.gps if gps else None)
        if f.mag is not None:
            mags.append(f.mag.mag_b)
        if core.mag_calibrator is not None:
            return core, f.imu.t_s, np.array(mags)
    return core, None, np.array(mags)


def test_the_known_norm_fit_starts_the_calibration_earlier(rec):
    """With the IGRF intensity known (fix at t = 0), the core starts its Crassidis EKF on the
    known-norm fit (docs/position_and_calibration.md, "Crassidis start-up"): at that moment the
    linear step's own criterion on the same readings is still above the 0.5 uT threshold, and
    the start's hard iron is within 4 of the fit's own 1-sigma of the truth on every axis.
    Without a known norm (no fix, so no IGRF; until session 16 a fixed declination also went
    without it) the core falls back to the linear step, which starts later in the same 60 s
    flight; with a fixed declination it takes the known-norm start like the automatic one."""
    import math

    from estimators.calibration import hard_iron_least_squares
    from quadsitl.estimation import MAG_START_SIGMA_T

    core, t_known, mags = _calibration_start(rec)
    assert core.counters.get("mag_start_known_norm") == 1 and t_known is not None
    _, _, spread = hard_iron_least_squares(mags)
    assert core.field[0] * core.config.mag_noise_std_t / (spread * math.sqrt(len(mags))) > MAG_START_SIGMA_T
    sig = core.mag_start_sigma_t
    assert np.all(sig < MAG_START_SIGMA_T)
    assert np.all(np.abs(core.mag_calibrator.bias_b - HARD_IRON_T) < 4 * sig), (core.mag_calibrator.bias_b, sig)
    core_l, t_linear, _ = _calibration_start(rec, gps=False)
    assert core_l.counters.get("mag_start_linear") == 1 and "mag_start_known_norm" not in core_l.counters
    assert t_linear is not None and t_linear > t_known
    core_f, t_fixed, _ = _calibration_start(rec, declination_deg=2.5)
    assert core_f.counters.get("mag_start_known_norm") == 1 and t_fixed == t_known


def test_the_realignment_releases_ferrareses_vertical_bias_only(rec):
    """At the heading re-alignment the core calls release_vertical_gyro_bias(|turn| / t_raw) on
    the filters whose ``release_bias_on_realign`` says so (Ferrarese's default on, Suh's off;
    docs/kalman_attitude.md 1.11). Here the turn is ~18 deg after ~16 s of raw field, 0.02 rad/s,
    above Ferrarese's start std 0.01 rad/s, so its body-z bias variance goes back to the start
    value (one update later: within 10 %); Suh's stays where it had shrunk."""
    core = EstimatorCore(CoreConfig(attitude=("ferrarese", "suh")))
    before = None
    for f in rec.frames:
        prev = {k: core.filters[k].covariance for k in ("ferrarese", "suh")}
        core.process(f.imu, f.mag, f.baro, f.gps)
        if core.counters.get("heading_realign"):
            before = prev
            break
    assert before is not None, "no re-alignment in the flight"
    fe, su = core.filters["ferrarese"], core.filters["suh"]
    assert before["ferrarese"][6, 6] < 0.9 * fe._P0[6, 6]  # it had shrunk: something to release
    assert fe.covariance[6, 6] > 0.9 * fe._P0[6, 6]
    assert su.covariance[5, 5] < 0.5 * su._P0[5, 5] and abs(su.covariance[5, 5] / before["suh"][5, 5] - 1.0) < 0.1


def test_a_small_turn_releases_nothing():
    """On the nominal flight the raw field's hard iron is a tenth of bias x10's: the turn is
    ~2 deg after ~16 s, 0.0025 rad/s, below what Ferrarese's body-z bias std already is
    (~0.007 rad/s), so the release changes nothing (zeroing the correlations alone would only
    lose information): the flight equals, bit for bit, the one with the release off."""
    from estimators.ferrarese import FerrareseParams

    nominal = record_flight(load_scenario("thesis").replace(duration_s=25.0))
    on = replay(nominal, CoreConfig(attitude=("ferrarese",)))
    off = replay(nominal, CoreConfig(attitude=("ferrarese",), params={"ferrarese": FerrareseParams(release_bias_on_realign=False)}))
    assert np.array_equal(on.q_est["ferrarese"], off.q_est["ferrarese"])
    core = EstimatorCore(CoreConfig(attitude=("ferrarese",)))
    for f in nominal.frames:
        core.process(f.imu, f.mag, f.baro, f.gps)
    assert core.counters.get("heading_realign") == 1  # the re-alignment did happen in the flight
