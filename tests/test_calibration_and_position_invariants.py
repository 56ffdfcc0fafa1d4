"""Invariants of the calibration (estimators/calibration.py, quadsitl/compass_cal.py) and of the
Kalman position filter (estimators/position_kalman.py) that the end-to-end tests do not pin
down: ArduPilot's offset-learning constants, the Crassidis EKF's noise model (mean and
variance of eq. 3.33's scalar measurement), the compass fit's predicted sigma and field norm,
the GPS Joseph update, the fix-accuracy floor/cap and the baro-rate gate. Synthetic data from
seeded generators; each bound is derived beside its assertion."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from estimators.calibration import CrassidisMagCalibrator, MagOffsetLearner, crassidis_measurement
from estimators.position_kalman import MAX_GPS_POS_NOISE_M, Params, PositionKalman, gps_innovation, gps_update
from quadsitl.compass_cal import calibrate_readings
from quadsitl.frames import isa_pressure, mag_field_ned, ned_to_geodetic
from quadsitl.samples import BaroSample, GpsFix

SEED = 20140301
H_N = mag_field_ned(47e-6, math.radians(60.7), math.radians(2.5))  # Forli, tesla
ORIGIN = (44.22, 12.04, 30.0)
T_PER_MGAUSS = 1e-7


def sphere_readings(rng, n, bias, sigma):
    """Hard iron only: ``m_k = R_k' H + b + eps`` on uniformly random attitudes."""
    R = Rotation.random(n, random_state=rng.integers(2**31))
    return R.inv().apply(H_N) + bias + sigma * rng.standard_normal((n, 3))


def fix_at(t_s, p_n, v_n, eph, epv=None):
    lat, lon, alt = ned_to_geodetic(p_n, ORIGIN)
    return GpsFix(t_s, 3, float(lat), float(lon), float(alt), np.asarray(v_n, float), eph_m=eph,
                  epv_m=eph if epv is None else epv)


# ------------------------------------------------------------------------------ ArduPilot offsets


def test_mag_offset_learner_defaults_are_ardupilots_milligauss_in_tesla():
    """AP_Compass learn_offsets: gain 0.01, max_change 10 mG, min_diff 50 mG; 1 mG = 1e-7 T.
    A wild reading (|B2| - |B1| = 1 mT, an unclipped step of 0.01 * 1 mT = 10 uT) must move the
    offsets by exactly max_change = 10 mG = 1 uT, along dB."""
    lr = MagOffsetLearner()
    assert lr.history_size == 20
    assert lr.gain == pytest.approx(0.01)
    assert lr.max_change == pytest.approx(10 * T_PER_MGAUSS, rel=1e-12)
    assert lr.min_diff == pytest.approx(50 * T_PER_MGAUSS, rel=1e-12)
    m0 = np.array([20e-6, 0.0, 40e-6])
    lr.update(m0)
    m1 = m0 + np.array([0.0, 0.0, 1e-3])
    off = lr.update(m1)
    assert lr.counters["steps"] == 1
    assert float(np.linalg.norm(off)) == pytest.approx(10 * T_PER_MGAUSS, rel=1e-9)
    np.testing.assert_allclose(off / np.linalg.norm(off), [0.0, 0.0, 1.0], atol=1e-12)


# ------------------------------------------------------------------------------ Crassidis EKF


def test_crassidis_one_step_equals_the_papers_ekf_update():
    """One EKF step against the update written out from Crassidis, Lai, Harman (2005), in units
    of |H|: z = |B|^2 - 1, nu = z - h(x) - mu with mu = -tr(Sigma) = -3 s^2, the measurement
    variance r = 4 X' Sigma X + 2 tr(Sigma^2) = 4 s^2 |X|^2 + 6 s^4, K = P H' / (H P H' + r),
    x+ = x + K nu, P+ = (I - K H) P (rounding: rtol 1e-9). The noise is large (5 uT on 47 uT,
    s^2 = 0.011) so that mu and the s^4 term move the step by far more than rounding.
    The paper's mu is kept on purpose although the true mean of z - h is +tr(Sigma) (the
    calibrated reading is not independent of the noise; docs/position_and_calibration.md,
    "Crassidis's noise mean": -1.4e-5 on D at our noise, kept so the thesis flights stay bit for
    bit); this test pins that documented choice, and a change of it must change this line."""
    rng = np.random.default_rng(SEED + 11)
    field, noise = 47e-6, 5e-6
    b0 = np.array([3e-6, -2e-6, 1e-6])
    cal = CrassidisMagCalibrator(field, noise, bias0=b0, p0_bias=1e-6, p0_soft_iron=0.01)
    s2 = (noise / field) ** 2
    x = np.concatenate([b0 / field, np.zeros(6)])
    P = np.diag([(1e-6 / field) ** 2] * 3 + [0.01**2] * 6)
    for m in sphere_readings(rng, 5, b0 + 1e-6, 0.0):
        B = m / field
        h, Hj, X = crassidis_measurement(x, B)
        nu = (B @ B - 1.0) - h - (-3.0 * s2)
        r = 4.0 * s2 * (X @ X) + 6.0 * s2**2
        S = Hj @ P @ Hj + r
        assert nu * nu <= cal.gate_sigma**2 * S  # the reference step is inside the gate
        K = P @ Hj / S
        x = x + K * nu
        P = (np.eye(9) - np.outer(K, Hj)) @ P
        assert cal.update(m)
        np.testing.assert_allclose(cal.bias_b, x[:3] * field, rtol=1e-9, atol=1e-18)
        np.testing.assert_allclose(cal.covariance[:3, :3], P[:3, :3] * field**2, rtol=1e-9, atol=1e-9 * P[0, 0] * field**2)
        np.testing.assert_allclose(cal.covariance[3:, 3:], P[3:, 3:], rtol=1e-9, atol=1e-9 * P[3, 3])


# ------------------------------------------------------------------------------ compass dance fit


def test_compass_fit_predicted_sigma_matches_theory_and_scatter():
    """Linear fit |m|^2 = 2 m' b + c on N readings uniformly over the sphere: the equation error
    2 (R H)' eps has std 2 |H| sigma and A'A ~ 4 N |H|^2 / 3 on b, so sigma_b = sigma sqrt(3 / N)
    per axis (to the sampling of the attitudes, ~10 % at N = 300; asserted within 20 %). The
    predicted sigma must also match the actual scatter of b over 100 seeded fits: the sample sd
    of 300 axis errors is within 4 / sqrt(2 * 300) = 16 % of the truth (asserted 25 %)."""
    rng = np.random.default_rng(SEED + 12)
    bias, sigma, n = np.array([12e-6, -7e-6, 20e-6]), 0.1e-6, 300
    errs, preds = [], []
    for _ in range(100):
        cal = calibrate_readings(sphere_readings(rng, n, bias, sigma))
        errs.append(np.array(cal.offsets_b) - bias)
        preds.append(cal.sigma_offsets_t)
    preds = np.array(preds)
    theory = sigma * math.sqrt(3.0 / n)
    assert np.all(np.abs(preds.mean(axis=0) / theory - 1.0) < 0.2), (preds.mean(axis=0), theory)
    scatter = float(np.sqrt(np.mean(np.square(errs))))
    assert abs(scatter / preds.mean() - 1.0) < 0.25, (scatter, preds.mean())


def test_compass_fit_refined_field_norm_is_about_the_offsets():
    """After the EKF refinement the reported |H| is the mean |m - b|, not |m|: with b = 25 uT
    and sigma 0.1 uT on 1000 readings it is within 5 sigma / sqrt(N) + sigma^2 / |H| (16 nT)
    of the true 47 uT (|m| would average ~50 uT)."""
    rng = np.random.default_rng(SEED + 13)
    bias, sigma, n = np.array([15e-6, -10e-6, 17e-6]), 0.1e-6, 1000
    cal = calibrate_readings(sphere_readings(rng, n, bias, sigma), refine=True)
    assert cal.method == "lsq+crassidis"
    np.testing.assert_allclose(cal.offsets_b, bias, atol=5 * sigma * math.sqrt(3.0 / n))
    assert abs(cal.field_norm_t - 47e-6) < 5 * sigma / math.sqrt(n) + sigma**2 / 47e-6


# ------------------------------------------------------------------------------ position Kalman


def test_gps_update_joseph_equals_optimal_form_on_correlated_axes():
    """With the optimal gain K = P S^-1 the Joseph form (I - K) P (I - K)' + K R K' equals
    (I - K) P exactly (rounding: rtol 1e-9), with x+ = x + K nu; checked on blocks whose
    P01 != 0. At that gain even a Joseph form missing its transposes gives the same P, so the
    form itself is checked with a suboptimal gain."""
    rng = np.random.default_rng(SEED + 14)
    P = np.empty((3, 2, 2))
    for a in range(3):
        L = rng.standard_normal((2, 2))
        P[a] = L @ L.T + 0.1 * np.eye(2)
    R = np.zeros((3, 2, 2))
    R[:, 0, 0], R[:, 1, 1] = (4.0, 4.0, 9.0), 0.04
    x, z = rng.standard_normal((3, 2)), rng.standard_normal((3, 2))
    nu, S, S_inv, _ = gps_innovation(x, P, z, R)
    x1, P1 = gps_update(x, P, nu, S_inv, R)
    for a in range(3):
        K = P[a] @ np.linalg.inv(P[a] + R[a])
        np.testing.assert_allclose(x1[a], x[a] + K @ (z[a] - x[a]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(P1[a], (np.eye(2) - K) @ P[a], rtol=1e-9, atol=1e-12)
    # the Joseph form holds for any gain (its reason to exist): with a suboptimal S^-1 (that of
    # an inflated S) it must equal the textbook (I - K) P (I - K)' + K R K', which (I - K) P and
    # the untransposed (I - K) P (I - K) + K R K no longer do
    S_bad = np.linalg.inv(S_inv) + np.array([[3.0, 0.5], [0.5, 0.2]])
    _, P2 = gps_update(x, P, nu, np.linalg.inv(S_bad), R)
    for a in range(3):
        K = P[a] @ np.linalg.inv(S_bad[a])
        M = np.eye(2) - K
        np.testing.assert_allclose(P2[a], M @ P[a] @ M.T + K @ R[a] @ K.T, rtol=1e-9, atol=1e-12)


def test_fix_accuracy_is_floored_and_capped():
    """eph/epv from the fix are clamped to [min_gps_pos_noise_m, MAX_GPS_POS_NOISE_M]: a fix
    claiming 1 cm gets 0.3 m (0.09 m^2), one claiming 1e6 m gets 1000 m; the first fix sets P
    to R, returned as the innovation variance."""
    flt = PositionKalman(Params())
    res = flt.fuse_gps(fix_at(0.0, np.zeros(3), np.zeros(3), 0.01, 0.01))
    assert res.reason == "init"
    np.testing.assert_allclose(res.innovation_variance[:3], [0.3**2] * 3, rtol=1e-12)
    np.testing.assert_allclose(flt.covariance.diagonal()[:3], [0.3**2] * 3, rtol=1e-12)
    flt = PositionKalman(Params())
    res = flt.fuse_gps(fix_at(0.0, np.zeros(3), np.zeros(3), 1e6, 1e6))
    np.testing.assert_allclose(res.innovation_variance[:3], [MAX_GPS_POS_NOISE_M**2] * 3, rtol=1e-12)


def test_baro_rate_outlier_is_gated_and_leaves_the_state():
    """After the warm-up (3 tau = 3 s of 10 Hz samples at constant pressure) a 50 m jump in one
    0.1 s step gives a low-passed climb of (1 - e^-0.1) 500 = 48 m/s against r = 2 (1 - alpha)
    0.5^2 / 0.01 = 4.8 (m/s)^2: NIS ~ 480, far beyond chi2(0.9999, 1) = 15.1. It is rejected,
    counted, and v_down and the covariance are untouched."""
    flt = PositionKalman(Params())
    flt.fuse_gps(fix_at(0.0, np.zeros(3), np.zeros(3), 2.0))
    t, h = 0.0, 30.0
    for _ in range(40):
        flt.predict(np.zeros(3), 0.1)
        t += 0.1
        res = flt.fuse_baro(BaroSample(t, float(isa_pressure(h)), 288.15))
    assert res.accepted and res.reason == "fused"
    flt.predict(np.zeros(3), 0.1)
    before = (flt.state.copy(), flt.covariance.copy())
    t += 0.1
    res = flt.fuse_baro(BaroSample(t, float(isa_pressure(h + 50.0)), 288.15))
    assert not res.accepted and res.reason == "gate"
    assert res.test_ratio > 10.0
    assert flt.counters["baro_rejected"] == 1
    np.testing.assert_array_equal(flt.state, before[0])
    np.testing.assert_array_equal(flt.covariance, before[1])
    assert chi2.ppf(0.9999, 1) == pytest.approx(15.13, abs=0.01)
