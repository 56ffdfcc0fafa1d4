"""Calibration (THESIS.md 1.1 and 3.1.1): rest IMU biases/variances, ArduPilot/Premerlani
magnetometer offsets, Crassidis-Lai-Harman EKF. Synthetic data from seeded generators with
known truth; bounds from the noise statistics, stated beside each assertion."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from estimators.calibration import (
    CrassidisMagCalibrator,
    ImuRestCalibrator,
    MagOffsetLearner,
    crassidis_measurement,
)
from quadsitl.frames import GRAVITY, mag_field_ned

SEED = 20140301
H_N = mag_field_ned(47e-6, math.radians(60.7), math.radians(2.5))  # Forli, tesla


# ------------------------------------------------------------------------------ IMU at rest


def test_imu_rest_bias_and_variance():
    """n = 5000 samples: the mean is within 4 sigma/sqrt(n) of the true bias, the variance
    within 4 sigma^2 sqrt(2/n) (the sampling sd of a Gaussian variance); both equal numpy's."""
    rng = np.random.default_rng(SEED)
    n = 5000
    bg, ba = np.array([0.003, 0.002, 0.004]), np.array([0.004, 0.005, 0.001]) * 10
    sg, sa = np.sqrt(1e-5), np.sqrt(0.004) * np.array([1.0, 1.5, 2.0])
    gyro = bg + sg * rng.standard_normal((n, 3))
    acc = np.array([0, 0, -GRAVITY]) + ba + sa * rng.standard_normal((n, 3))
    cal = ImuRestCalibrator()
    for g, a in zip(gyro, acc):
        cal.update(g, a)
    assert cal.n == n
    assert np.all(np.abs(cal.gyro_bias_b - bg) < 4 * sg / math.sqrt(n))
    assert np.all(np.abs(cal.accel_bias_b - ba) < 4 * sa / math.sqrt(n))
    assert np.all(np.abs(cal.gyro_var - sg**2) < 4 * sg**2 * math.sqrt(2 / n))
    assert np.all(np.abs(cal.accel_var - sa**2) < 4 * sa**2 * math.sqrt(2 / n))
    np.testing.assert_allclose(cal.accel_bias_b, acc.mean(0) + [0, 0, GRAVITY], atol=1e-12)
    np.testing.assert_allclose(cal.accel_var, acc.var(0), rtol=1e-9)
    np.testing.assert_allclose(cal.gyro_var_sample, gyro.var(0, ddof=1), rtol=1e-9)


def test_imu_rest_welford_is_stable_and_rejects_nan():
    """A large common offset (1e4 m/s^2, noise 1e-3): Welford keeps the variance to ~1e-6
    relative; the naive E[x^2] - E[x]^2 in float64 would lose ~(1e4/1e-3)^2 * 1e-16 = 1e-2 of
    it. Non-finite samples are counted and do not enter the statistics."""
    rng = np.random.default_rng(SEED + 1)
    x = 1e4 + 1e-3 * rng.standard_normal((2000, 3))
    cal = ImuRestCalibrator(accel_rest_b=(0.0, 0.0, 0.0))
    for row in x:
        cal.update(row, row)
    cal.update([np.nan, 0, 0], [0, 0, 0])
    assert cal.counters["nonfinite"] == 1 and cal.n == 2000
    np.testing.assert_allclose(cal.gyro_var, x.var(0), rtol=1e-6)
    assert np.isnan(ImuRestCalibrator().gyro_var).all()
    with pytest.raises(ValueError, match="accel_rest_b"):
        ImuRestCalibrator(accel_rest_b=(0, 0))


# ------------------------------------------------------------------------------ magnetometer data


def random_walk_attitudes(rng, n, step_rad=0.15):
    """A tumbling vehicle: a random walk of rotations (steps of ~step_rad), so that successive
    readings are correlated like a real flight's."""
    rots = [Rotation.random(random_state=rng.integers(1 << 31))]
    for _ in range(n - 1):
        rots.append(Rotation.from_rotvec(step_rad * rng.standard_normal(3)) * rots[-1])
    return Rotation.concatenate(rots)


def mag_readings(rng, n, bias, D, sigma, step_rad=0.15):
    """Eq. 3.33: B = (I + D)^-1 (R_bn H + b + eps)."""
    R_nb = random_walk_attitudes(rng, n, step_rad)
    h_b = R_nb.inv().apply(H_N)
    eps = sigma * rng.standard_normal((n, 3))
    M = np.linalg.inv(np.eye(3) + D)
    return (h_b + bias + eps) @ M.T


# ------------------------------------------------------------------------------ ArduPilot / Premerlani


def test_mag_offset_learner_converges():
    """Hard iron only (D = 0), offsets (20, -10, 30) uT, noise 0.1 uT. Per accepted step the
    residual e contracts by about gain |dB| cos^2 / |H| (mean cos^2 = 1/3 for a random walk of
    attitudes, |dB| ~ |H| sqrt(2) over 20 steps): ~0.5 % per step, so 4000 steps leave
    exp(-20) of the initial 39 uT; the noise floor is ~gain sigma / sqrt(0.01) ~ 0.01 uT. Assert
    |e| < 0.5 uT (1 % of |H|) and a > 50x reduction."""
    rng = np.random.default_rng(SEED + 2)
    bias = np.array([20e-6, -10e-6, 30e-6])
    B = mag_readings(rng, 6000, bias, np.zeros((3, 3)), 0.1e-6)
    learner = MagOffsetLearner()
    for m in B:
        learner.update(m)
    err = np.linalg.norm(learner.offsets_b - bias)
    print("Premerlani/ArduPilot offset error", err, learner.counters)
    assert err < 0.5e-6
    assert err < np.linalg.norm(bias) / 50
    assert learner.counters["steps"] > 1000
    np.testing.assert_allclose(np.linalg.norm(learner.correct(B[-200:]), axis=1).mean(), 47e-6, rtol=0.01)


def test_mag_offset_learner_waits_for_rotation_and_rejects_nan():
    """A vehicle that does not rotate gives readings within noise (0.1 uT << min_diff 5 uT):
    no step is taken, the offsets stay put."""
    rng = np.random.default_rng(SEED + 3)
    still = np.array([20e-6, 5e-6, 40e-6]) + 0.1e-6 * rng.standard_normal((500, 3))
    learner = MagOffsetLearner()
    for m in still:
        learner.update(m)
    learner.update([np.nan, 0.0, 0.0])
    assert learner.counters["steps"] == 0 and learner.counters["nonfinite"] == 1
    np.testing.assert_array_equal(learner.offsets_b, 0.0)
    # one wild reading moves the offsets by at most max_change
    learner.update([1e-3, 0.0, 0.0])
    assert np.linalg.norm(learner.offsets_b) <= learner.max_change * (1 + 1e-12)
    with pytest.raises(ValueError, match="gain"):
        MagOffsetLearner(gain=0.0)



def test_mag_offset_learner_compares_with_the_reading_20_samples_back():
    """The issue's "buffers of 20": by default each reading is compared with the one stored 20
    updates earlier (AP_Compass's 20 sample streams). After the fill with m0, a reading m1 far
    from it (|m1 - m0| = 20 uT >> min_diff) is a step and replaces stream 0; 19 readings equal
    to m0 visit streams 1..19, match them and are skipped; the next m1 comes back to stream 0,
    meets itself (difference 0) and is skipped too: 1 step. With 19 streams the last m0 wraps
    round to stream 0 and steps against m1, and the last m1 then steps against m0 (3 steps);
    with 21 the last m1 meets m0 in stream 20 and steps (2)."""
    m0 = np.array([20e-6, 5e-6, 40e-6])
    m1 = m0 + np.array([0.0, 20e-6, 0.0])

    def steps(learner):
        for m in [m0, m1] + [m0] * 19 + [m1]:
            learner.update(m)
        return learner.counters["steps"], learner.counters["skipped"]

    assert MagOffsetLearner().history_size == 20
    assert steps(MagOffsetLearner()) == (1, 20)
    assert steps(MagOffsetLearner(history_size=19))[0] == 3
    assert steps(MagOffsetLearner(history_size=21))[0] == 2


def test_mag_offset_learner_skips_a_change_below_min_diff_and_keeps_the_old_reading():
    """A reading that differs from its stream's by just under min_diff (5 uT) is skipped: the
    offsets do not move and the stored reading stays, so one stream round later (20 updates) the
    comparison is again with the old reading and a change of just over min_diff there is a step.
    (If a skipped reading were stored, that second comparison would see only the 0.2 uT between
    the two and be skipped as well.)"""
    m0 = np.array([20e-6, 5e-6, 40e-6])
    learner = MagOffsetLearner()
    learner.update(m0)  # fill
    below = m0 + np.array([0.0, 0.0, 0.99 * learner.min_diff])
    above = m0 + np.array([0.0, 0.0, 1.03 * learner.min_diff])
    learner.update(below)  # stream 0
    assert learner.counters == {"nonfinite": 0, "skipped": 1, "steps": 0}
    np.testing.assert_array_equal(learner.offsets_b, 0.0)
    for _ in range(learner.history_size - 1):  # streams 1..19: equal readings, skipped
        learner.update(m0)
    assert learner.counters["steps"] == 0
    learner.update(above)  # stream 0 again: compared with m0, not with `below`
    assert learner.counters["steps"] == 1
    assert np.linalg.norm(learner.offsets_b) > 0.0


# ------------------------------------------------------------------------------ Crassidis


def test_crassidis_jacobian_matches_finite_differences():
    rng = np.random.default_rng(SEED + 4)
    x = np.concatenate([0.3 * rng.standard_normal(3), 0.05 * rng.standard_normal(6)])
    B = rng.standard_normal(3)
    h, H, X = crassidis_measurement(x, B)
    # the model identity: |B|^2 - |X|^2 = -B'EB + 2 B'(I+D) b - |b|^2
    b = x[:3]
    D = np.array([[x[3], x[6], x[7]], [x[6], x[4], x[8]], [x[7], x[8], x[5]]])
    E = 2 * D + D @ D
    assert h == pytest.approx(-B @ E @ B + 2 * B @ (np.eye(3) + D) @ b - b @ b, rel=1e-12)
    num = np.empty(9)
    for i in range(9):
        d = np.zeros(9)
        d[i] = 1e-6
        num[i] = (crassidis_measurement(x + d, B)[0] - crassidis_measurement(x - d, B)[0]) / 2e-6
    np.testing.assert_allclose(H, num, rtol=1e-6, atol=1e-9)


def test_crassidis_converges_on_random_attitudes():
    """b = (8, -5, 12) uT (17 % to 26 % of |H|), D with 5 % diagonal and 2 % off-diagonal
    terms, noise 0.3 uT per axis (0.64 % of |H|), 3000 readings from a tumbling attitude. The
    EKF's own 3-sigma must contain the error on every element, and that sigma must be small:
    the scalar measurement has noise ~ 2 |H| sigma = 28 uT^2, relative 1.3 %, so each of the 9
    parameters is known to ~1.3 % / sqrt(3000 / 9) ~ 0.07 % of |H| (0.03 uT) for b and 7e-4
    for D; bounds asserted: |b error| < 0.3 uT and |D error| < 0.01 (ten times looser, for
    the geometry factor of a random walk). After calibration the corrected norm equals |H|
    within the noise: the RMS of |correct(B)| - |H| is below 2 sigma."""
    rng = np.random.default_rng(SEED + 5)
    bias = np.array([8e-6, -5e-6, 12e-6])
    D = np.array([[0.05, 0.02, -0.01], [0.02, -0.04, 0.015], [-0.01, 0.015, 0.03]])
    sigma = 0.3e-6
    B = mag_readings(rng, 3000, bias, D, sigma)
    cal = CrassidisMagCalibrator(field_norm=47e-6, noise_std=sigma)
    for m in B:
        cal.update(m)
    sd = np.sqrt(np.diag(cal.covariance))
    err = np.concatenate([cal.bias_b - bias, (cal.soft_iron_D - D)[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]])
    print("Crassidis error b (uT)", (cal.bias_b - bias) * 1e6, "D", err[3:], "sd", sd, cal.counters)
    assert np.all(np.abs(err) < 3 * sd + 1e-12)
    assert np.all(np.abs(cal.bias_b - bias) < 0.3e-6)
    assert np.all(np.abs(err[3:]) < 0.01)
    resid = np.linalg.norm(cal.correct(B[-500:]), axis=1) - 47e-6
    assert rms_(resid) < 2 * sigma
    assert cal.counters["fused"] > 2900


def rms_(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_crassidis_bad_input():
    cal = CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6)
    assert not cal.update([np.nan, 0, 0]) and cal.counters["nonfinite"] == 1
    np.testing.assert_array_equal(cal.bias_b, 0.0)
    with pytest.raises(ValueError, match="field_norm"):
        CrassidisMagCalibrator(field_norm=0.0, noise_std=1.0)


# ------------------------------------------------------------------ huge finite readings (session 13)

HUGE = (1e10, 1e150, 1e200, 1e300)  # finite, beyond estimators.base.MAX_ABS_SAMPLE (1e9)


@pytest.mark.parametrize("huge", HUGE)
def test_calibrators_reject_a_huge_finite_reading_and_stay_finite(huge):
    # one reading of 1e200 made the rest calibrator's variance infinite, Premerlani's offsets
    # NaN (inf * 0 in the max_change clip) and was fused by Crassidis's EKF (bias NaN); it is a
    # bad sample like NaN: refused, counted, the state unchanged
    rng = np.random.default_rng(SEED)
    rest = ImuRestCalibrator()
    for _ in range(50):
        rest.update(rng.normal(0, 1e-3, 3), [0.0, 0.0, -GRAVITY] + rng.normal(0, 0.05, 3))
    before = (rest.gyro_bias_b, rest.gyro_var, rest.accel_bias_b, rest.accel_var)
    rest.update([huge, 0.0, 0.0], [0.0, 0.0, -GRAVITY])
    rest.update([0.0, 0.0, 0.0], [0.0, -huge, -GRAVITY])
    assert rest.counters["nonfinite"] == 2 and rest.n == 50
    for a, b in zip(before, (rest.gyro_bias_b, rest.gyro_var, rest.accel_bias_b, rest.accel_var)):
        np.testing.assert_array_equal(a, b)

    learner = MagOffsetLearner()
    for R in Rotation.random(40, random_state=SEED):
        learner.update(R.inv().apply(H_N) + [10e-6, -5e-6, 15e-6])
    off = learner.offsets_b
    learner.update([huge, huge, 0.0])
    assert learner.counters["nonfinite"] == 1
    np.testing.assert_array_equal(learner.offsets_b, off)

    cal = CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6, bias0=[10e-6, -5e-6, 15e-6])
    assert not cal.update([huge, huge, 0.0]) and cal.counters == {"nonfinite": 1, "rejected": 0, "fused": 0}
    np.testing.assert_array_equal(cal.bias_b, [10e-6, -5e-6, 15e-6])
    assert np.all(np.isfinite(cal.covariance))


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e300])
def test_calibrators_refuse_a_non_finite_start(bad):
    # an initial value the state could not leave (NaN offsets reject nothing and correct every
    # reading to NaN) is a configuration error, said at construction
    with pytest.raises(ValueError, match="offsets0"):
        MagOffsetLearner(offsets0=[bad, 0.0, 0.0])
    with pytest.raises(ValueError, match="bias0"):
        CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6, bias0=[0.0, bad, 0.0])
    with pytest.raises(ValueError, match="soft_iron0"):
        CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6, soft_iron0=np.full((3, 3), bad))
    with pytest.raises(ValueError, match="p0_bias"):
        CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6, p0_bias=bad)
    with pytest.raises(ValueError, match="p0_bias"):
        CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6, p0_bias=-1.0)
    with pytest.raises(ValueError, match="soft_iron0"):
        CrassidisMagCalibrator(field_norm=47e-6, noise_std=0.3e-6, soft_iron0=np.zeros(3))  # not 3 x 3
