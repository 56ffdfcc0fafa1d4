"""Sensor models (sitl.sensors) against their stated error models.

Statistical bounds: a mean of N iid samples of std sigma is checked within 4 sigma / sqrt(N)
(two-sided false-alarm rate 6e-5); a sample variance against sigma^2 within the chi-square
quantiles at 1e-5 / 1e-5 (scipy.stats.chi2); correlated sequences use the effective sample
sizes derived in each test. Seeds are fixed, so the tests are deterministic; the bounds are
what the model implies, not tuned to the seeds.
"""

from __future__ import annotations

import datetime
import math
import tomllib

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from quadsitl.frames import GRAVITY, LAPSE_K_PER_M, R_AIR, T0_K, geodetic_to_ned, isa_altitude, isa_pressure
from quadsitl.samples import TruthState
from sitl.sensor_presets import PRESETS, SensorSet, iris, preset, thesis, thesis_bias10
from sitl.sensors import (
    FORLI_DECLINATION_DEG,
    FORLI_INCLINATION_DEG,
    FORLI_INTENSITY_T,
    Barometer,
    BaroParams,
    Gps,
    GpsParams,
    Imu,
    ImuParams,
    Magnetometer,
    MagParams,
)

ORIGIN = (44.22, 12.04, 30.0)
LEVEL_Q = np.array([1.0, 0.0, 0.0, 0.0])


def truth(t_s=0.0, q_nb=LEVEL_Q, omega_b=(0.0, 0.0, 0.0), a_n=(0.0, 0.0, 0.0), p_n=(0.0, 0.0, 0.0),
          v_n=(0.0, 0.0, 0.0), alt_m=ORIGIN[2]):
    return TruthState(t_s=t_s, p_n=np.array(p_n, float), v_n=np.array(v_n, float), a_n=np.array(a_n, float),
                      q_nb=np.asarray(q_nb, float), omega_b=np.array(omega_b, float),
                      lat_deg=ORIGIN[0], lon_deg=ORIGIN[1], alt_m=alt_m)


def q_from_scipy(rot: Rotation) -> np.ndarray:
    return rot.as_quat(scalar_first=True)


def var_bounds(sigma: float, n: int, alpha: float = 1e-5) -> tuple[float, float]:
    """Bounds on the unbiased sample variance of n iid N(0, sigma^2) samples."""
    dof = n - 1
    return sigma**2 * chi2.ppf(alpha, dof) / dof, sigma**2 * chi2.ppf(1 - alpha, dof) / dof


def assert_std(samples: np.ndarray, sigma: float):
    v = np.var(samples, ddof=1, axis=0)
    lo, hi = var_bounds(sigma, samples.shape[0])
    assert np.all((v > lo) & (v < hi)), (v, lo, hi)


def noiseless_imu(**kw) -> Imu:
    p = ImuParams(gyro_noise_std=0.0, accel_noise_std=0.0, **kw)
    return Imu(p, np.random.default_rng(0))


# ------------------------------------------------------------------------------------ IMU


def test_imu_at_rest_reads_minus_g_plus_bias_within_noise():
    p = thesis().imu
    imu = Imu(p, np.random.default_rng(1))
    n = 5000
    s = [imu.sample(truth(k / p.rate_hz)) for k in range(n)]
    acc = np.array([x.accel_b for x in s])
    gyr = np.array([x.gyro_b for x in s])
    # mean of n samples: expected [0, 0, -g] + b_a, std sigma / sqrt(n) per axis
    exp_a = np.array([0.0, 0.0, -GRAVITY]) + np.array(p.accel_bias_b)
    assert np.all(np.abs(acc.mean(0) - exp_a) < 4 * np.array(p.accel_noise_std) / math.sqrt(n))
    assert np.all(np.abs(gyr.mean(0) - np.array(p.gyro_bias_b)) < 4 * np.array(p.gyro_noise_std) / math.sqrt(n))
    # per-sample std is the parameter (R_a = 0.004, R_g = 1e-5 per sample)
    assert_std(acc, math.sqrt(0.004))
    assert_std(gyr, math.sqrt(1e-5))
    np.testing.assert_array_equal(imu.accel_bias_b, p.accel_bias_b)
    np.testing.assert_array_equal(imu.gyro_bias_b, p.gyro_bias_b)


def test_imu_specific_force_at_rotated_attitude_matches_scipy():
    imu = noiseless_imu()
    rot = Rotation.from_euler("ZYX", [70.0, -15.0, 20.0], degrees=True)  # yaw, pitch, roll
    a_n = np.array([1.0, -2.0, 0.5])
    s = imu.sample(truth(q_nb=q_from_scipy(rot), a_n=a_n, omega_b=(0.1, -0.2, 0.3)))
    expected = rot.inv().apply(a_n - np.array([0.0, 0.0, GRAVITY]))
    np.testing.assert_allclose(s.accel_b, expected, atol=1e-12)
    np.testing.assert_allclose(s.gyro_b, [0.1, -0.2, 0.3], atol=1e-15)


def test_imu_lever_arm_adds_tangential_and_centripetal_terms():
    # rotation about body z at rate w with angular acceleration alpha; a point at radius r on
    # body x accelerates by -w^2 r (towards the axis) along x and alpha r along y
    w, alpha, r = 3.0, 2.0, 0.1
    imu = noiseless_imu(lever_arm_b=(r, 0.0, 0.0))
    s = imu.sample(truth(omega_b=(0.0, 0.0, w)), omega_dot_b=(0.0, 0.0, alpha))
    np.testing.assert_allclose(s.accel_b, [-w * w * r, alpha * r, -GRAVITY], atol=1e-12)
    # general case against the rigid-body formula written independently with numpy
    r_b = np.array([0.05, -0.03, 0.02])
    om = np.array([0.4, -1.2, 2.0])
    od = np.array([-3.0, 1.0, 0.5])
    imu = noiseless_imu(lever_arm_b=tuple(r_b))
    s = imu.sample(truth(omega_b=om), omega_dot_b=od)
    expect = np.array([0, 0, -GRAVITY]) + np.cross(od, r_b) + om * om.dot(r_b) - r_b * om.dot(om)
    np.testing.assert_allclose(s.accel_b, expect, atol=1e-12)


def test_imu_clipping_at_adis16350_range():
    imu = noiseless_imu()
    s = imu.sample(truth(omega_b=(10.0, -10.0, 1.0), a_n=(0.0, 200.0, 0.0)))
    assert s.gyro_b[0] == pytest.approx(math.radians(300)) and s.gyro_b[1] == pytest.approx(-math.radians(300))
    assert s.gyro_b[2] == pytest.approx(1.0)
    assert s.accel_b[1] == pytest.approx(10 * GRAVITY)
    unclipped = noiseless_imu(clip=False).sample(truth(omega_b=(10.0, 0.0, 0.0)))
    assert unclipped.gyro_b[0] == pytest.approx(10.0)


def test_imu_bias_random_walk_variance_grows_as_sigma2_t():
    sg, sa = 1e-3, 2e-3
    p = ImuParams(gyro_noise_std=0.0, accel_noise_std=0.0, gyro_bias_rw=sg, accel_bias_rw=(sa, sa, 2 * sa))
    dt, steps, runs = 0.04, 50, 400
    rng = np.random.default_rng(7)
    end_g, end_a = [], []
    for _ in range(runs):
        imu = Imu(p, rng)
        for k in range(steps):
            imu.sample(truth(k * dt), dt=dt)
        end_g.append(imu.gyro_bias_b)
        end_a.append(imu.accel_bias_b)
    t = steps * dt  # the bias after t is N(0, sigma_rw^2 t): chi-square bound over `runs` realisations
    for vals, sig in ((np.array(end_g), np.full(3, sg)), (np.array(end_a), np.array([sa, sa, 2 * sa]))):
        v = np.mean(vals**2, axis=0)  # known zero mean: runs degrees of freedom
        lo = sig**2 * t * chi2.ppf(1e-5, runs) / runs
        hi = sig**2 * t * chi2.ppf(1 - 1e-5, runs) / runs
        assert np.all((v > lo) & (v < hi)), (v, lo, hi)
    # and it is a random walk: the increments over dt are white with variance sigma^2 dt
    imu = Imu(p, np.random.default_rng(8))
    b = []
    for k in range(4000):
        imu.sample(truth(k * dt), dt=dt)
        b.append(imu.gyro_bias_b)
    b = np.array(b)
    inc = np.diff(b, axis=0)
    assert_std(inc, sg * math.sqrt(dt))
    lag1 = np.sum(inc[1:] * inc[:-1], axis=0) / np.sum(inc * inc, axis=0)
    assert np.all(np.abs(lag1) < 4 / math.sqrt(inc.shape[0]))  # white: lag-1 correlation ~ N(0, 1/N)


# ------------------------------------------------------------------------------ magnetometer


def dip_dec_deg(b_n):
    return math.degrees(math.atan2(b_n[2], math.hypot(b_n[0], b_n[1]))), math.degrees(math.atan2(b_n[1], b_n[0]))


def noiseless_mag(**kw) -> Magnetometer:
    return Magnetometer(MagParams(noise_std=0.0, **kw), None, np.random.default_rng(0))


def test_mag_field_matches_dip_and_declination_level_and_rotated():
    mag = noiseless_mag()
    m = mag.measure(truth())
    dip, dec = dip_dec_deg(m)
    assert dip == pytest.approx(60.7, abs=1e-9) and dec == pytest.approx(2.5, abs=1e-9)
    assert np.linalg.norm(m) == pytest.approx(FORLI_INTENSITY_T, rel=1e-12)
    rot = Rotation.from_euler("ZYX", [135.0, 25.0, -40.0], degrees=True)
    m_b = mag.measure(truth(q_nb=q_from_scipy(rot)))
    dip, dec = dip_dec_deg(rot.apply(m_b))  # body -> NED with scipy's rotation
    assert dip == pytest.approx(60.7, abs=1e-9) and dec == pytest.approx(2.5, abs=1e-9)
    # level, yawed by psi: the horizontal field seen in body is at angle (declination - psi)
    for psi in (-170.0, -45.0, 30.0, 135.0):
        m_b = mag.measure(truth(q_nb=q_from_scipy(Rotation.from_euler("Z", psi, degrees=True))))
        ang = math.degrees(math.atan2(m_b[1], m_b[0]))
        assert (ang - (2.5 - psi) + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-9)
        assert m_b[2] == pytest.approx(FORLI_INTENSITY_T * math.sin(math.radians(60.7)), rel=1e-12)


def test_mag_default_field_is_consistent_with_igrf_at_forli():
    import ppigrf  # a runtime dependency: never skipped
    for year in (2014, 2025):
        be, bn, bu = (float(np.ravel(x)[0]) for x in ppigrf.igrf(12.04, 44.22, 0.03, datetime.datetime(year, 1, 1)))
        h = math.hypot(be, bn)
        f_t = math.hypot(h, bu) * 1e-9
        # the default (2014.0 intensity, the thesis's angles) is within the secular change
        # 2014-2025: 1.2 % in intensity, 0.3 deg in dip, 1.5 deg in declination
        assert abs(f_t / FORLI_INTENSITY_T - 1) < 0.012
        assert abs(math.degrees(math.atan2(-bu, h)) - FORLI_INCLINATION_DEG) < 0.3
        assert abs(math.degrees(math.atan2(be, bn)) - FORLI_DECLINATION_DEG) < 1.6


def test_mag_8hz_schedule_gives_exactly_8_samples_per_second():
    mag = Magnetometer(thesis().mag, None, np.random.default_rng(2))
    seconds, frame_hz = 300, 250
    times = []
    for n in range(seconds * frame_hz):
        t = n / frame_hz
        s = mag.update(t, truth(t))
        if s is not None:
            times.append(s.t_s)
    times = np.array(times)
    counts = np.bincount(np.floor(times + 1e-9).astype(int), minlength=seconds)
    assert np.all(counts == 8) and len(times) == 8 * seconds
    # each sample is the first frame at or after k / 8
    k = np.arange(len(times))
    assert np.all(times >= k / 8 - 1e-9) and np.all(times - k / 8 < 1 / frame_hz)
    # an accumulated (rounding-prone) clock gives the same count
    mag2 = Magnetometer(thesis().mag, None, np.random.default_rng(2))
    t, frames = 0.0, []
    for n in range(100 * frame_hz):
        if mag2.update(t, truth(t)) is not None:
            frames.append(n)
        t += 1.0 / frame_hz
    assert len(frames) == 800
    # sample k at the first frame n with n / 250 >= k / 8, even where the accumulated clock
    # lands a hair below k / 8 (the scheduler's 1e-6-period tolerance)
    np.testing.assert_array_equal(frames, np.ceil(np.arange(800) * frame_hz / 8).astype(int))


def test_mag_hard_and_soft_iron_follow_eq_3_33():
    d = ((0.05, 0.01, -0.02), (0.01, -0.03, 0.015), (-0.02, 0.015, 0.04))
    b = (2e-6, -1e-6, 3e-6)
    mag = noiseless_mag(hard_iron_b=b, soft_iron=d)
    for eul in ([0, 0, 0], [90, 10, 5], [-60, -30, 45], [170, 70, -120]):
        rot = Rotation.from_euler("ZYX", eul, degrees=True)
        m = mag.measure(truth(q_nb=q_from_scipy(rot)))
        h_b = rot.inv().apply(MagParams().field_n())
        np.testing.assert_allclose((np.eye(3) + np.array(d)) @ m, h_b + np.array(b), atol=1e-18)
    # a hard iron alone shifts every reading by b whatever the attitude
    mag_b = noiseless_mag(hard_iron_b=b)
    mag_0 = noiseless_mag()
    rot = Rotation.from_euler("ZYX", [33, -12, 8], degrees=True)
    tr = truth(q_nb=q_from_scipy(rot))
    np.testing.assert_allclose(mag_b.measure(tr) - mag_0.measure(tr), b, atol=1e-18)


def test_mag_noise_std_matches_parameter():
    p = MagParams(noise_std=(0.1e-6, 0.2e-6, 0.3e-6))
    mag = Magnetometer(p, None, np.random.default_rng(3))
    m = np.array([mag.measure(truth()) for _ in range(4000)])
    err = m - p.field_n()
    for i, sig in enumerate(p.noise_std):
        lo, hi = var_bounds(sig, len(err))
        assert lo < np.var(err[:, i], ddof=1) < hi
    assert np.all(np.abs(err.mean(0)) < 4 * np.array(p.noise_std) / math.sqrt(len(err)))


def test_mag_explicit_field_is_used():
    f = np.array([2e-5, 0.0, 4e-5])
    mag = Magnetometer(MagParams(noise_std=0.0), f, np.random.default_rng(0))
    np.testing.assert_array_equal(mag.measure(truth()), f)


# ------------------------------------------------------------------------------- barometer


def test_isa_altitude_inverts_eq_1_1():
    h = np.linspace(-300.0, 5000.0, 101)
    np.testing.assert_allclose(isa_altitude(isa_pressure(h)), h, atol=1e-8)
    np.testing.assert_allclose(isa_altitude(isa_pressure(h, 99000.0, 280.0, 50.0), 99000.0, 280.0, 50.0), h, atol=1e-8)


def test_baro_altitude_noise_is_20pa_over_rho_g_and_thermometer_noise_1k():
    alt = 150.0
    baro = Barometer(thesis().baro, np.random.default_rng(4))
    n = 4000
    s = [baro.update(k / 20.0, truth(k / 20.0, alt_m=alt)) for k in range(n)]
    assert all(x is not None for x in s)
    h = np.array([x.pressure_alt_m for x in s])
    temp = np.array([x.temperature_k for x in s])
    t_true = T0_K - LAPSE_K_PER_M * alt
    rho = isa_pressure(alt) / (R_AIR * t_true)
    sigma_h = 20.0 / (rho * GRAVITY)  # dh = -dp / (rho g); 20 Pa is about 1.7 m here
    assert 1.6 < sigma_h < 1.8
    assert abs(h.mean() - alt) < 4 * sigma_h / math.sqrt(n)
    lo, hi = var_bounds(sigma_h, n)
    assert lo < np.var(h, ddof=1) < hi
    assert abs(temp.mean() - t_true) < 4 * 1.0 / math.sqrt(n)
    lo, hi = var_bounds(1.0, n)
    assert lo < np.var(temp, ddof=1) < hi


def test_baro_ground_conditions_and_schedule():
    p = BaroParams(pressure_noise_pa=0.0, temperature_noise_k=0.0, alt_ground_m=40.0, p_ground_pa=99500.0,
                   t_ground_k=295.0)
    baro = Barometer(p, np.random.default_rng(0))
    s = baro.update(0.0, truth(alt_m=40.0))
    assert s.pressure_pa == pytest.approx(99500.0) and s.temperature_k == pytest.approx(295.0)
    # pressure altitude is against the standard sea level, so a low-pressure day reads high
    assert s.pressure_alt_m == pytest.approx(float(isa_altitude(99500.0)))
    s = baro.update(0.05, truth(0.05, alt_m=140.0))
    assert s.pressure_pa == pytest.approx(float(isa_pressure(140.0, 99500.0, 295.0, 40.0)))
    assert s.temperature_k == pytest.approx(295.0 - 0.65)
    assert baro.update(0.06, truth(0.06)) is None  # next due at 0.10 s (20 Hz)
    count = sum(baro.update(t / 250, truth(t / 250)) is not None for t in range(25, 250 * 10))
    assert count == 20 * 10 - 2  # samples 2..199 within (0.1, 10) s


def test_baro_ground_drift_is_a_random_walk():
    q = 0.5
    p = BaroParams(pressure_noise_pa=0.0, temperature_noise_k=0.0, p_ground_rw=q, rate_hz=10.0)
    baro = Barometer(p, np.random.default_rng(5))
    pg = []
    for k in range(5000):
        baro.update(k / 10.0, truth(k / 10.0))
        pg.append(baro.p_ground_pa)
    inc = np.diff(pg)
    lo, hi = var_bounds(q * math.sqrt(0.1), len(inc))  # increments N(0, q^2 dt)
    assert lo < np.var(inc, ddof=1) < hi


# -------------------------------------------------------------------------------------- GPS


def run_gps(params: GpsParams, seconds: float, seed: int = 6, frame_hz: float | None = None, p_n=(0.0, 0.0, 0.0),
            v_n=(0.0, 0.0, 0.0)):
    gps = Gps(params, ORIGIN, np.random.default_rng(seed))
    step = 1.0 / (frame_hz or params.rate_hz)
    fixes, gm = [], []
    for n in range(int(round(seconds / step))):
        t = n * step
        f = gps.update(t, truth(t, p_n=p_n, v_n=v_n))
        if f is not None:
            fixes.append(f)
            gm.append(gps.correlated_error_n)
    return fixes, np.array(gm)


def test_gps_gauss_markov_white_and_velocity_statistics():
    p = GpsParams(pos_gm_sigma_h=2.0, pos_gm_sigma_v=3.0, pos_gm_tau_h_s=5.0, pos_gm_tau_v_s=10.0,
                  pos_white_sigma_h=0.8, pos_white_sigma_v=1.2, vel_sigma_h=0.1, vel_sigma_v=0.2)
    n = 20000
    p_true, v_true = np.array([10.0, -20.0, -5.0]), np.array([1.0, 2.0, -0.5])
    fixes, gm = run_gps(p, n, p_n=p_true, v_n=v_true)
    assert len(fixes) == n and all(f.fix_type == 3 for f in fixes)
    pos = np.array([geodetic_to_ned(f.lat_deg, f.lon_deg, f.alt_m, ORIGIN) for f in fixes])
    err = pos - p_true
    sig = np.array([2.0, 2.0, 3.0])
    phi = np.exp(-1.0 / np.array([5.0, 5.0, 10.0]))
    # AR(1) sample variance: var(s^2) ~ 2 sigma^4 (1 + phi^2) / (N (1 - phi^2)); 4-sigma bound
    rel = 4 * np.sqrt(2 * (1 + phi**2) / (n * (1 - phi**2)))
    v_gm = np.var(gm, axis=0)
    assert np.all(np.abs(v_gm / sig**2 - 1) < rel), (v_gm, rel)
    # lag-1 autocorrelation exp(-dt / tau); its estimate has std ~ sqrt((1 - phi^2) / N)
    g = gm - gm.mean(0)
    r1 = np.sum(g[1:] * g[:-1], axis=0) / np.sum(g * g, axis=0)
    assert np.all(np.abs(r1 - phi) < 4 * np.sqrt((1 - phi**2) / n) + 2 / n), (r1, phi)
    # white part = total - correlated: iid, std as configured, uncorrelated in time
    white = err - gm
    for i, s in enumerate((0.8, 0.8, 1.2)):
        lo, hi = var_bounds(s, n)
        assert lo < np.var(white[:, i], ddof=1) < hi
    w1 = np.sum(white[1:] * white[:-1], axis=0) / np.sum(white * white, axis=0)
    assert np.all(np.abs(w1) < 4 / math.sqrt(n))
    verr = np.array([f.v_n for f in fixes]) - v_true
    for i, s in enumerate((0.1, 0.1, 0.2)):
        lo, hi = var_bounds(s, n)
        assert lo < np.var(verr[:, i], ddof=1) < hi
    assert fixes[0].eph_m == pytest.approx(math.hypot(2.0, 0.8)) and fixes[0].epv_m == pytest.approx(math.hypot(3.0, 1.2))


def test_gps_thesis_preset_rms_per_axis_is_about_3_1_m():
    # table 3.4 "GPS alone": 3.14, 3.16, 3.17 m; the preset's total variance is 10 m^2 per axis
    p = thesis().gps
    n = 20000
    fixes, _ = run_gps(p, n, seed=11)
    err = np.array([geodetic_to_ned(f.lat_deg, f.lon_deg, f.alt_m, ORIGIN) for f in fixes])
    rms = np.sqrt(np.mean(err**2, axis=0))
    phi = math.exp(-1.0 / 5.0)
    # variance of the mean square: the GM part (8 m^2) correlated, the white part (2 m^2) iid
    sd_ms = math.sqrt((2 * 64 * (1 + phi**2) / (1 - phi**2) + 2 * 4) / n)
    assert np.all(np.abs(rms**2 - 10.0) < 4 * sd_ms), rms
    assert np.all(np.abs(rms - 3.15) < 0.1)


def test_gps_rate_ttff_and_blackouts():
    p = GpsParams(ttff_s=12.5, blackouts=((20.0, 25.0), (40.5, 41.0)), utc_start_s=86390.0)
    fixes, _ = run_gps(p, 60.0, frame_hz=250.0)
    assert len(fixes) == 60  # 1 Hz, due at whole seconds, from frames at 250 Hz
    t = np.array([f.t_s for f in fixes])
    np.testing.assert_allclose(t, np.arange(60), atol=1e-9)
    no_fix = {int(round(f.t_s)) for f in fixes if f.fix_type == 1}
    assert no_fix == set(range(0, 13)) | set(range(20, 25))  # 40.5-41 holds no whole second
    for f in fixes:
        if f.fix_type == 1:
            assert math.isnan(f.lat_deg) and np.all(np.isnan(f.v_n)) and f.satellites == 0
        else:
            assert f.fix_type == 3 and math.isfinite(f.lat_deg) and f.satellites == p.satellites
            assert f.hdop == p.hdop
    assert fixes[15].utc_s == pytest.approx(5.0)  # 86390 + 15 wraps past midnight
    p2 = GpsParams(blackouts=((40.5, 41.5),))
    fixes, _ = run_gps(p2, 45.0)
    assert [f.fix_type for f in fixes][40:43] == [3, 1, 3]


# ----------------------------------------------------------------------- determinism, params


def run_all(seed: int, preset_name: str = "iris"):
    s = preset(preset_name)
    rngs = np.random.default_rng(seed).spawn(4)
    imu, mag = Imu(s.imu, rngs[0]), Magnetometer(s.mag, None, rngs[1])
    gps, baro = Gps(s.gps, ORIGIN, rngs[2]), Barometer(s.baro, rngs[3])
    out = []
    for n in range(500):
        t = n / 250
        tr = truth(t, q_nb=q_from_scipy(Rotation.from_euler("ZYX", [n * 0.1, 2, 3], degrees=True)),
                   omega_b=(0.1, 0.2, 0.3), alt_m=30 + 0.01 * n)
        out.append(imu.sample(tr, np.zeros(3), 1 / 250).accel_b)
        for x in (mag.update(t, tr), gps.update(t, tr), baro.update(t, tr)):
            if x is not None:
                out.append(np.array([v for v in vars(x).values() if np.ndim(v) <= 1], dtype=object))
    return out


def test_same_seed_gives_identical_samples():
    a, b, c = run_all(42), run_all(42), run_all(43)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert all(np.array_equal(np.asarray(u, dtype=float), np.asarray(v, dtype=float), equal_nan=True)
                   for u, v in zip(x, y))
    assert not np.array_equal(a[0], c[0])


def test_from_mapping_accepts_a_toml_table():
    doc = tomllib.loads("""
[sensors.imu]
rate_hz = 200
gyro_noise_std = 0.002
accel_bias_b = [0.01, -0.02, 0.03]
lever_arm_b = [0.1, 0, -0.05]
clip = false
[sensors.mag]
hard_iron_b = [1e-6, 0, 2e-6]
soft_iron = [[0.01, 0, 0], [0, -0.01, 0], [0, 0, 0.02]]
[sensors.gps]
ttff_s = 30
blackouts = [[100, 110], [200.5, 230]]
satellites = 9
[sensors.baro]
p_ground_pa = 101000.0
""")
    t = doc["sensors"]
    imu = ImuParams.from_mapping(t["imu"], "scenario.toml: [sensors.imu]")
    assert imu.rate_hz == 200.0 and imu.gyro_noise_std == (0.002,) * 3 and imu.clip is False
    assert imu.accel_bias_b == (0.01, -0.02, 0.03) and imu.accel_noise_std == ImuParams().accel_noise_std
    mag = MagParams.from_mapping(t["mag"], "scenario.toml: [sensors.mag]")
    assert mag.soft_iron[2] == (0.0, 0.0, 0.02)
    gps = GpsParams.from_mapping(t["gps"], "scenario.toml: [sensors.gps]")
    assert gps.blackouts == ((100.0, 110.0), (200.5, 230.0)) and gps.satellites == 9
    baro = BaroParams.from_mapping(t["baro"], "scenario.toml: [sensors.baro]")
    assert baro.ground_pressure_pa == 101000.0
    # keys not given keep the base's values
    over = ImuParams.from_mapping({"rate_hz": 100}, "x", base=thesis().imu)
    assert over.rate_hz == 100.0 and over.gyro_bias_b == thesis().imu.gyro_bias_b
    ss = SensorSet.from_mapping(t, "scenario.toml: [sensors]", base=thesis())
    assert ss.imu == imu.__class__.from_mapping(t["imu"], "x", base=thesis().imu) and ss.gps.ttff_s == 30.0


@pytest.mark.parametrize(
    "cls, table, fragment",
    [
        (ImuParams, {"gyro_nosie_std": 0.1}, "unknown key gyro_nosie_std; valid keys: rate_hz, gyro_noise_std"),
        (ImuParams, {"rate_hz": "250"}, "rate_hz: expected a finite number"),
        (ImuParams, {"rate_hz": True}, "rate_hz: expected"),
        (ImuParams, {"rate_hz": 0}, "rate_hz: expected a finite number in (0, 100000], got 0.0"),
        (ImuParams, {"accel_bias_b": [0.1, 0.2]}, "accel_bias_b: expected a list of 3 numbers"),
        (ImuParams, {"accel_noise_std": -0.1}, "accel_noise_std: expected a finite number >= 0, got -0.1"),
        (ImuParams, {"gyro_bias_b": [0, float("nan"), 0]}, "gyro_bias_b[1]: expected a finite number, got nan"),
        (ImuParams, {"clip": 1}, "clip: expected true or false"),
        (MagParams, {"soft_iron": [[1, 0], [0, 1], [0, 0]]}, "soft_iron[0]: expected a list of 3 numbers"),
        (MagParams, {"soft_iron": [[-1, 0, 0], [0, 0, 0], [0, 0, 0]]}, "soft_iron: expected I + D to be invertible"),
        (MagParams, {"inclination_deg": 95}, "inclination_deg: expected a finite number in [-90, 90], got 95.0"),
        (GpsParams, {"pos_gm_tau_h_s": 0}, "pos_gm_tau_h_s: expected a finite number in (0, 1e+07]"),
        (GpsParams, {"satellites": 7.5}, "satellites: expected an integer in [4, 64], got 7.5"),
        (GpsParams, {"blackouts": [[10, 5]]}, "blackouts[0][1]: expected a finite number > 10, got 5.0"),
        (GpsParams, {"ttff_s": float("inf")}, "ttff_s: expected a finite number >= 0, got inf"),
        (BaroParams, {"p_ground_pa": 5}, "p_ground_pa: expected a finite number in [30000, 110000], got 5.0"),
        (BaroParams, {"pressure_noise": 20}, "unknown key pressure_noise; valid keys: rate_hz, pressure_noise_pa"),
    ],
)
def test_from_mapping_rejects_bad_tables(cls, table, fragment):
    where = "scenario.toml: [sensors.x]"
    with pytest.raises(ValueError) as exc:
        cls.from_mapping(table, where)
    msg = str(exc.value)
    assert msg.startswith(where + ": ") and fragment in msg, msg


def test_from_mapping_rejects_non_tables_and_toml_infinities():
    with pytest.raises(ValueError, match="expected a table"):
        ImuParams.from_mapping([1, 2], "w")
    with pytest.raises(ValueError, match="rate_hz: expected a finite number"):
        MagParams.from_mapping(tomllib.loads("rate_hz = inf"), "w")
    with pytest.raises(ValueError, match="unknown key\\(s\\) lidar; valid keys: imu, mag, gps, baro"):
        SensorSet.from_mapping({"lidar": {}}, "w")


def test_presets_carry_the_thesis_figures():
    s = thesis()
    assert s.imu.accel_noise_std[0] ** 2 == pytest.approx(0.004) and s.imu.gyro_noise_std[2] ** 2 == pytest.approx(1e-5)
    assert s.imu.accel_bias_b == (0.004, 0.005, 0.001) and s.imu.gyro_bias_b == (0.003, 0.002, 0.004)
    assert s.baro.pressure_noise_pa == 20.0 and s.baro.temperature_noise_k == 1.0
    assert s.mag.rate_hz == 8.0 and s.gps.rate_hz == 1.0
    assert s.gps.eph_m == pytest.approx(math.sqrt(10.0)) and s.gps.epv_m == pytest.approx(math.sqrt(10.0))
    b10 = thesis_bias10()
    np.testing.assert_allclose(b10.imu.accel_bias_b, 10 * np.array(s.imu.accel_bias_b))
    np.testing.assert_allclose(b10.imu.gyro_bias_b, 10 * np.array(s.imu.gyro_bias_b))
    np.testing.assert_allclose(b10.mag.hard_iron_b, 10 * np.array(s.mag.hard_iron_b))
    assert b10.imu.accel_noise_std == s.imu.accel_noise_std and b10.gps == s.gps
    assert iris().gps.rate_hz == 5.0 and set(PRESETS) == {"thesis", "thesis-bias10", "iris"}
    with pytest.raises(ValueError, match="expected one of thesis, thesis-bias10, iris, got 'px4'"):
        preset("px4")


def test_time_going_backwards_is_an_error():
    mag = Magnetometer(MagParams(), None, np.random.default_rng(0))
    mag.update(1.0, truth(1.0))
    with pytest.raises(ValueError, match="t_s: expected a time >="):
        mag.update(0.5, truth(0.5))
