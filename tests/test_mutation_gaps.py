"""Behaviours a session-16 mutation survey found unpinned (no test failed when they were broken);
each test below names the survey's mutant ids it pins.

1. Dryden turbulence (sitl/wind.py): the MIL-F-8785C u/v scale lengths and intensities
   (W02, W03) and the correlation time of u and of w (W09, W12).
2. ``std_from_density`` and the iris preset's IMU noise (S07).
3. The Kalman baro-rate gate statistic ``nu^2 / S / chi2_1(p)`` (K16).
4. The GPS Gauss-Markov error drawn from its stationary law at the first fix (S26).
5. tlog damage statistics: the bytes of in-chain bad records, and the resync counted for
   leading garbage (T04, T09, T10).
6. Kalman with ``gps_delay_s``: the first fix carried forward by its age (K14); the baro
   warm-up measured in time constants (K21).
7. NMEA render and parse limits (N17, N09, N20, N23, N11, N02, N18).
8. The barometer's ISA ground temperature at an elevated site (S18).
9. HIL: an accuracy of 0 m on the wire (U07); a HIL_SENSOR with only some baro bits (H13).

Statistical bounds are derived from the model in each test; seeds are fixed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from estimators.position_kalman import Params, PositionKalman
from protocol import hil
from protocol.mavlink import dialect, encode, make_mav
from protocol.nmea import GgaSentence, NmeaParser, RangeError, VtgSentence, render_gga
from protocol.tlog import TIMESTAMP_LEN
from quadsitl.frames import GRAVITY, LAPSE_K_PER_M, P0_PA, R_AIR, T0_K, geodetic_to_ned, isa_pressure, ned_to_geodetic
from quadsitl.samples import BaroSample, GpsFix, ImuSample
from sitl.sensor_presets import iris
from sitl.sensors import Barometer, BaroParams, Gps, GpsParams, std_from_density
from sitl.wind import FT, WindModel, WindParams, dryden_scales
from test_nmea import frame, make_fix
from test_sensors import ORIGIN, truth, var_bounds
from test_tlog import frames, read_all

# ============================================================================ 1. Dryden


def test_dryden_scales_match_mil_f_8785c_by_hand():
    # W02, W03. MIL-F-8785C low altitude, h in ft: L_w = h, L_u = L_v = h / (0.177 + 0.000823 h)^1.2,
    # sigma_w = 0.1 W20, sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4.
    # By hand at h = 10 m = 32.808 ft, W20 = 7.7 m/s: c = 0.177 + 0.000823 * 32.808 = 0.20400,
    # c^1.2 = 0.14845 -> L_u = 221.0 ft = 67.37 m; c^0.4 = 0.52950 -> sigma_u = 0.77 / 0.5295 = 1.454 m/s.
    lu, lv, lw, su, sv, sw = dryden_scales(10.0, 7.7)
    assert (lu, lv) == pytest.approx((67.37, 67.37), abs=0.01)
    assert (su, sv) == pytest.approx((1.454, 1.454), abs=0.001)
    assert (lw, sw) == pytest.approx((10.0, 0.77), abs=1e-9)
    # h = 100 m = 328.08 ft: c = 0.44701, c^1.2 = 0.38053 -> L_u = 862.2 ft = 262.79 m;
    # c^0.4 = 0.72466 -> sigma_u = 0.77 / 0.72466 = 1.0626 m/s
    lu, lv, lw, su, sv, sw = dryden_scales(100.0, 7.7)
    assert (lu, lv) == pytest.approx((262.79, 262.79), abs=0.01)
    assert (su, sv) == pytest.approx((1.0626, 1.0626), abs=0.0001)
    assert (lw, sw) == pytest.approx((100.0, 0.77), abs=1e-9)
    # the formula in feet evaluated independently (the same standard, not the module's code path)
    for alt in (3.0, 10.0, 50.0, 200.0):
        h = alt / FT
        c = 0.177 + 0.000823 * h
        assert dryden_scales(alt, 15.4)[0] == pytest.approx(h / c**1.2 * FT, rel=1e-12)
        assert dryden_scales(alt, 15.4)[3] == pytest.approx(1.54 / c**0.4, rel=1e-12)


def _rho_u(xi):
    """Dryden longitudinal autocorrelation (first order): exp(-V tau / L)."""
    return np.exp(-np.abs(xi))


def _rho_vw(xi):
    """Dryden lateral/vertical autocorrelation (MIL-F-8785C, transfer function
    (1 + sqrt(3) L s / V) / (1 + L s / V)^2): (1 - V tau / (2 L)) exp(-V tau / L)."""
    a = np.abs(xi)
    return (1.0 - 0.5 * a) * np.exp(-a)


def _bartlett_std(rho, xi_step, k, n, terms=4000):
    """Bartlett's large-sample std of the lag-k sample autocorrelation of n samples of a
    stationary process of autocorrelation rho (lag in units of xi_step):
    var r_k = (1/n) sum_{j>=1} (rho_{j+k} + rho_{j-k} - 2 rho_k rho_j)^2."""
    j = np.arange(1, terms)
    rk, rp, rm, rj = rho(k * xi_step), rho((j + k) * xi_step), rho((j - k) * xi_step), rho(j * xi_step)
    return math.sqrt(np.sum((rp + rm - 2.0 * rk * rj) ** 2) / n)


def test_dryden_correlation_times_of_u_v_w_and_horizontal_intensity():
    # W09 (u correlation time), W12 (w correlated over L_v instead of L_w), W03 (sigma_u).
    # The filters are discretised exactly for any step, so sample at dt = 1 s (V = 5 m/s, h = 10 m):
    # xi_u = xi_v = V dt / L_u = 5 / 67.37 = 0.0742, xi_w = V dt / L_w = 0.5. The sample
    # autocorrelation at lags 1 and 2 must match the standard's correlation functions within 5
    # Bartlett standard deviations; the sample std within 5 of its standard errors.
    alt, v, dt, n = 10.0, 5.0, 1.0, 20_000
    lu, lv, lw = dryden_scales(alt, 7.7)[:3]
    wm = WindModel(WindParams(turbulence_w20_mps=7.7), np.random.default_rng(16))
    w = np.array([wm.sample(k * dt, alt, v) for k in range(n)])  # no steady wind: u north, v east, w down
    for comp, rho, scale, sig in ((0, _rho_u, lu, 1.454), (1, _rho_vw, lv, 1.454), (2, _rho_vw, lw, 0.77)):
        x = w[:, comp]  # zero-mean by the model: no mean removed
        xi = v * dt / scale
        for k in (1, 2):
            r_k = np.dot(x[:-k], x[k:]) / np.dot(x, x)
            tol = 5.0 * _bartlett_std(rho, xi, k, n)
            assert abs(r_k - rho(k * xi)) < tol, (comp, k, r_k, rho(k * xi), tol)
        # var(s^2) / sigma^4 = (2 / n) sum_j rho_j^2 (j over all integers) for a Gaussian process
        j = np.arange(-4000, 4001)
        rel_sd_var = math.sqrt(2.0 * np.sum(rho(j * xi) ** 2) / n)
        assert np.var(x) == pytest.approx(sig**2, rel=5.0 * rel_sd_var)


# ============================================================================ 2. IMU density


def test_std_from_density_and_iris_imu_noise():
    # S07. White noise of density d (unit/sqrt(Hz)) sampled at f: per-sample sigma = d sqrt(f)
    # (the discrete-time std of a continuous white process averaged over 1/f: d / sqrt(dt)).
    assert std_from_density(1.0, 400.0) == pytest.approx(20.0, rel=1e-15)
    assert std_from_density(3.0e-3, 100.0) == pytest.approx(3.0e-2, rel=1e-15)
    s = iris()
    # sensor_presets.iris: gyro 2 x 35 deg/h/sqrt(Hz) = 3.3937e-4 rad/s/sqrt(Hz), accel 2 x 2e-3 =
    # 4e-3 m/s^2/sqrt(Hz), at 250 Hz: 3.3937e-4 * 15.811 = 5.366e-3 rad/s, 4e-3 * 15.811 = 6.325e-2 m/s^2
    assert s.imu.rate_hz == 250.0
    np.testing.assert_allclose(s.imu.gyro_noise_std, [5.366e-3] * 3, rtol=1e-3)
    np.testing.assert_allclose(s.imu.accel_noise_std, [6.325e-2] * 3, rtol=1e-3)


# ============================================================================ 3./6. Kalman baro

KF_ORIGIN = (44.2, 12.05, 30.0)
BARO_DT = 0.05  # 20 Hz


def _hovering_filter(params: Params, seconds: float):
    """A filter initialised by one fix at the origin (at rest), then predictions with zero
    acceleration and baro samples of a constant altitude at 20 Hz for ``seconds``. Returns the
    filter, the next sample index and the times of the fused baro samples."""
    flt = PositionKalman(params)
    lat, lon, alt = ned_to_geodetic(np.zeros(3), KF_ORIGIN)
    r = flt.fuse_gps(GpsFix(0.0, 3, float(lat), float(lon), float(alt), np.zeros(3), eph_m=1.0, epv_m=1.0))
    assert r.reason == "init"
    fused = []
    p = float(isa_pressure(KF_ORIGIN[2]))
    k = 0
    while k * BARO_DT < seconds - 1e-9:
        if k:
            flt.predict(np.zeros(3), BARO_DT)
        res = flt.fuse_baro(BaroSample(k * BARO_DT, p, 288.15))
        if res.accepted:
            fused.append(k * BARO_DT)
        k += 1
    return flt, k, fused


@pytest.mark.parametrize("factor", [0.7, 1.4])
def test_kalman_baro_gate_is_the_normalised_innovation_against_chi2_1(factor):
    # K16. The gate statistic of one scalar v_down measurement is nu^2 / S, S = P_vd + r with
    # r = 2 (1 - alpha) sigma_h^2 / dt^2 (the filter's stated measurement variance); it is
    # chi-square with 1 dof, so the test ratio is nu^2 / S / chi2.ppf(0.9999, 1) and the sample
    # is accepted iff that is <= 1. A step dh in one sample moves the low-passed rate by
    # (1 - alpha) dh / dt (the rest state is exactly 0: constant altitude, zero acceleration),
    # so dh is chosen to put |nu| at 0.7 and 1.4 times the threshold sqrt(S chi2).
    pr = Params()
    flt, k, fused = _hovering_filter(pr, 5.0)
    assert fused and flt.state[5] == 0.0
    alpha = math.exp(-BARO_DT / pr.baro_rate_tau_s)
    r_baro = 2.0 * (1.0 - alpha) * pr.baro_alt_noise_m**2 / BARO_DT**2
    s_expect = flt.covariance[5, 5] + pr.accel_noise_psd * BARO_DT + r_baro  # P_vd after the predict, + r
    thr = chi2.ppf(pr.gate_probability, 1)
    dh = factor * math.sqrt(s_expect * thr) * BARO_DT / (1.0 - alpha)
    flt.predict(np.zeros(3), BARO_DT)
    res = flt.fuse_baro(BaroSample(k * BARO_DT, float(isa_pressure(KF_ORIGIN[2] + dh)), 288.15))
    nu, s = float(res.innovation[0]), float(res.innovation_variance[0])
    assert s == pytest.approx(s_expect, rel=1e-9)
    assert nu == pytest.approx(-(1.0 - alpha) * dh / BARO_DT, rel=1e-6)  # climb = negative v_down
    assert res.test_ratio == pytest.approx(nu * nu / s / thr, rel=1e-9)
    assert res.test_ratio == pytest.approx(factor**2, rel=1e-5)
    assert res.accepted == (factor < 1.0)
    assert flt.counters["baro_rejected"] == (0 if factor < 1.0 else 1)


def test_kalman_baro_warmup_is_counted_in_time_constants():
    # K21. The rate is fused only after the low-pass has run baro_warmup_tau time constants:
    # with tau = 2 s and the default 3, the first fused sample is the one at 6 s of running (the
    # differentiator starts at t = 0, runs from the second sample; one sample of slack for the
    # floating-point sum of the steps).
    pr = Params(baro_rate_tau_s=2.0)
    assert pr.baro_warmup_tau == 3.0
    _, _, fused = _hovering_filter(pr, 8.0)
    assert 6.0 - 1e-9 <= fused[0] <= 6.0 + BARO_DT + 1e-9
    _, _, fused = _hovering_filter(Params(baro_rate_tau_s=0.5), 3.0)
    assert 1.5 - 1e-9 <= fused[0] <= 1.5 + BARO_DT + 1e-9


def test_kalman_first_fix_is_carried_forward_by_its_age():
    # K14. With gps_delay_s the fix describes the state gps_delay_s ago; with no history yet the
    # first one is carried to now at its own velocity: p = p_fix + v delay = 10 m/s x 0.2 s = 2 m north.
    flt = PositionKalman(Params(gps_delay_s=0.2))
    lat, lon, alt = ned_to_geodetic(np.zeros(3), KF_ORIGIN)
    r = flt.fuse_gps(GpsFix(0.0, 3, float(lat), float(lon), float(alt), np.array([10.0, 0.0, -1.0])))
    assert r.reason == "init"
    np.testing.assert_allclose(flt.p_n, [2.0, 0.0, -0.2], atol=1e-9)
    np.testing.assert_allclose(flt.state[3:], [10.0, 0.0, -1.0], atol=0)
    # without a delay the state is the fix itself
    flt0 = PositionKalman(Params())
    flt0.fuse_gps(GpsFix(0.0, 3, float(lat), float(lon), float(alt), np.array([10.0, 0.0, -1.0])))
    np.testing.assert_allclose(flt0.p_n, [0.0, 0.0, 0.0], atol=1e-9)


# ============================================================================ 4. GPS first fix


def test_gps_first_fix_error_is_drawn_from_the_stationary_law():
    # S26. Module docstring: the Gauss-Markov error is drawn from its stationary law at the first
    # epoch, so the very first fix already has the per-axis std eph_m = hypot(sigma_gm, sigma_white)
    # (thesis default: sqrt(8 + 2) = 3.162 m; without the GM part it would be sqrt(2) = 1.414 m).
    # Over n = 2000 seeds the sample variance lies within the chi-square 1e-5 quantiles of
    # sigma^2 (about +-10 %), and the GM part alone within those of sigma_gm^2.
    p = GpsParams()
    n = 2000
    err = np.empty((n, 3))
    gm = np.empty((n, 3))
    for seed in range(n):
        gps = Gps(p, ORIGIN, np.random.default_rng(seed))
        fix = gps.update(0.0, truth(0.0))
        assert fix.fix_type == 3
        err[seed] = geodetic_to_ned(fix.lat_deg, fix.lon_deg, fix.alt_m, ORIGIN)
        gm[seed] = gps.correlated_error_n
    for axis, sigma, sigma_gm in ((0, p.eph_m, p.pos_gm_sigma_h), (1, p.eph_m, p.pos_gm_sigma_h),
                                  (2, p.epv_m, p.pos_gm_sigma_v)):
        lo, hi = var_bounds(sigma, n)
        assert lo < np.var(err[:, axis], ddof=1) < hi, axis
        lo, hi = var_bounds(sigma_gm, n)
        assert lo < np.var(gm[:, axis], ddof=1) < hi, axis


# ============================================================================ 5. tlog


def test_tlog_bad_records_in_chain_count_their_bytes(tmp_path):
    # T04. A CRC-damaged but well-framed record is skipped whole without losing sync: its bytes
    # (8-byte timestamp + packet) are what skipped_bytes counts, and no resync is needed.
    recs = frames(50)
    blob = bytearray()
    bad = (10, 11, 30)
    for i, (t, p, _) in enumerate(recs):
        p = bytearray(p)
        if i in bad:
            p[14] ^= 0x55  # corrupt the payload, keep the framing
        blob += t.to_bytes(8, "big") + p
    path = tmp_path / "crc.tlog"
    path.write_bytes(bytes(blob))
    items, stats = read_all(path)
    assert items == [(t, ty) for i, (t, _, ty) in enumerate(recs) if i not in bad]
    assert stats.bad_packets == 3 and stats.resyncs == 0
    assert stats.skipped_bytes == sum(TIMESTAMP_LEN + len(recs[i][1]) for i in bad)
    assert stats.corrupted


def test_tlog_leading_garbage_is_one_resync_and_corrupts(tmp_path):
    # T09, T10. Bytes before the first record: the reader resynchronised once to find it, the
    # bytes are skipped, and the file is reported damaged.
    recs = frames(10)
    garbage = b"\x00garbage\x01"  # 9 bytes, no magic byte among them
    assert len(garbage) == 9 and b"\xfd" not in garbage and b"\xfe" not in garbage
    path = tmp_path / "lead.tlog"
    path.write_bytes(garbage + b"".join(t.to_bytes(8, "big") + p for t, p, _ in recs))
    items, stats = read_all(path)
    assert items == [(t, ty) for t, _, ty in recs]
    assert (stats.resyncs, stats.skipped_bytes, stats.bad_packets, stats.corrupted) == (1, 9, 0, True)


# ============================================================================ 7. NMEA


@pytest.mark.parametrize("kw, body", [
    # N17: HDOP beyond the 4-character field (docs/nmea.md byte budget) is printed at RENDER_HDOP_MAX
    ({"hdop": 150.0}, "GPGGA,123456.78,4413.2000,N,01202.4000,E,1,07,99.9,35.0,M,0.0,M,,"),
    # N02: a coordinate that rounds to 0.0000' has no sign: N and E, not S and W
    ({"lat": -1e-9, "lon": -1e-9}, "GPGGA,123456.78,0000.0000,N,00000.0000,E,1,07,1.2,35.0,M,0.0,M,,"),
    # N18: an altitude that rounds to zero prints 0.0, never -0.0
    ({"alt": -0.01}, "GPGGA,123456.78,4413.2000,N,01202.4000,E,1,07,1.2,0.0,M,0.0,M,,"),
], ids=["N17-hdop-capped", "N02-no-negative-zero-hemisphere", "N18-no-minus-zero-alt"])
def test_nmea_render_limits(kw, body):
    assert render_gga(make_fix(**kw)) == frame(body)


GGA = "GPGGA,123456.78,4413.2000,N,01202.4000,E,1,07,1.2,35.0,M,0.0,M,,"


@pytest.mark.parametrize("body, cls, check", [
    # N09: seconds 60.x is a leap second (NMEA allows it; nmea.py comment): 23:59:60.50 = 86400.5 s
    (GGA.replace("123456.78", "235960.50"), GgaSentence, lambda s: s.utc_s == 86400.5),
    # N20: altitudes outside PARSE_ALT_RANGE_M (-1000 .. 100000 m) are refused
    (GGA.replace("35.0,M", "150000.0,M"), RangeError, lambda e: "altitude" in str(e)),
    (GGA.replace("35.0,M", "-1500.0,M"), RangeError, lambda e: "altitude" in str(e)),
    # N23: a course of exactly 360.0 deg is north (0 deg), accepted; only > 360 is refused
    ("GPVTG,360.0,T,,M,9.72,N,18.00,K,A", VtgSentence, lambda s: s.course_true_deg == 0.0),
    # N11: 1.00 kn = 0.51444 m/s, 1.88 km/h = 0.52222 m/s: they differ by 0.00778 m/s, within
    # one last digit of each (0.01 kn + 0.01 km/h = 0.00514 + 0.00278 = 0.00792 m/s): accepted
    ("GPVTG,306.9,T,,M,1.00,N,1.88,K,A", VtgSentence, lambda s: s.speed_mps == pytest.approx(0.01 / 3.6 * 188)),
], ids=["N09-leap-second", "N20-alt-high", "N20-alt-low", "N23-course-360", "N11-speed-tolerance-sum"])
def test_nmea_parse_limits(body, cls, check):
    out = NmeaParser().feed(frame(body))
    assert len(out) == 1 and type(out[0]) is cls, out
    assert check(out[0])


# ============================================================================ 8. baro ISA ground


def test_baro_elevated_site_defaults_to_the_isa_temperature_there():
    # S18. BaroParams without t_ground_k: the ISA temperature at alt_ground_m,
    # T = 288.15 - 0.0065 x 1500 = 278.40 K; the atmosphere is then the standard one, so at
    # 2000 m the pressure is the ISA's: 101325 (1 - 0.0065 x 2000 / 288.15)^(g / (R L)) = 79495 Pa,
    # and the thermometer reads 288.15 - 13 = 275.15 K.
    p = BaroParams(pressure_noise_pa=0.0, temperature_noise_k=0.0, alt_ground_m=1500.0)
    assert p.ground_temperature_k == pytest.approx(278.40, abs=1e-9)
    baro = Barometer(p, np.random.default_rng(0))
    s = baro.update(0.0, truth(alt_m=2000.0))
    p_isa = P0_PA * (1.0 - LAPSE_K_PER_M * 2000.0 / T0_K) ** (GRAVITY / (R_AIR * LAPSE_K_PER_M))
    assert 79490.0 < p_isa < 79500.0
    assert s.pressure_pa == pytest.approx(p_isa, rel=1e-9)
    assert s.temperature_k == pytest.approx(275.15, abs=1e-9)
    assert s.pressure_alt_m == pytest.approx(2000.0, abs=1e-6)


# ============================================================================ 9. HIL


def test_hil_gps_zero_accuracy_is_zero_cm():
    # U07. A perfect receiver (eph = epv = 0 m) is 0 cm on the wire, not an error; 0 is a valid
    # uint16 accuracy (65535 is "unknown").
    fix = GpsFix(1.0, 3, 44.2, 12.05, 30.0, np.array([1.0, 0.0, 0.0]), eph_m=0.0, epv_m=0.0)
    mav = make_mav(1, 1)
    msg = hil.encode_hil_gps(mav, fix, 1_000_000)
    assert (msg.eph, msg.epv) == (0, 0)
    parsed = dialect.MAVLink(None).parse_buffer(encode(mav, msg))[0]
    back = hil.decode_hil_gps(parsed)
    assert (back.eph_m, back.epv_m) == (0.0, 0.0)


@pytest.mark.parametrize("bits", [hil.ABS_PRESSURE_BIT, hil.PRESSURE_ALT_BIT, hil.TEMPERATURE_BIT,
                                  hil.ABS_PRESSURE_BIT | hil.PRESSURE_ALT_BIT,
                                  hil.ABS_PRESSURE_BIT | hil.TEMPERATURE_BIT,
                                  hil.PRESSURE_ALT_BIT | hil.TEMPERATURE_BIT])
def test_hil_sensor_partial_baro_bits_give_no_baro(bits):
    # H13. The baro group is pressure + pressure altitude + temperature; a foreign HIL_SENSOR that
    # updates only some of them carries no baro sample (decode_hil_sensor: "groups whose bits are
    # not all set come back as None"). Decoded from the wire by an independent pymavlink parser.
    mav = make_mav(1, 1)
    imu = ImuSample(0.5, np.array([0.01, 0.02, 0.03]), np.array([0.0, 0.0, -GRAVITY]))
    msg = hil.encode_hil_sensor(mav, imu, None, BaroSample(0.5, 95000.0, 280.0, 540.0), 500_000)
    assert msg.fields_updated & hil.BARO_BITS == hil.BARO_BITS
    msg.fields_updated = hil.IMU_BITS | bits
    parsed = dialect.MAVLink(None).parse_buffer(encode(mav, msg))[0]
    assert parsed.fields_updated == hil.IMU_BITS | bits
    _, mag2, baro2, reset = hil.decode_hil_sensor(parsed)
    assert baro2 is None and mag2 is None and not reset
    # all three bits: the sample is there
    msg.fields_updated = hil.IMU_BITS | hil.BARO_BITS
    parsed = dialect.MAVLink(None).parse_buffer(encode(mav, msg))[0]
    assert hil.decode_hil_sensor(parsed)[2].pressure_pa == pytest.approx(95000.0, rel=1e-6)
