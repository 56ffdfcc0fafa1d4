"""Position filters (THESIS.md section 4): the 6-state Kalman filter and the ArduPilot-style
third-order complementary filter, driven by a small sensor generator defined here:

* truth: smooth sinusoids per axis (|a| < 1 m/s^2), vertical starting at rest;
* accelerometer input a_n = a_true + b_a + white N(0, sigma_a^2) at 50 Hz;
* GPS at 1 Hz: first-order Gauss-Markov (sigma_gm, tau_gm) + white (sigma_w) position error,
  white velocity error (sigma_v), as geodetic fixes about Forli;
* barometer at 25 Hz: ISA pressure of the true altitude + white N(0, sigma_pa^2).

Bounds come from the model: a linear covariance analysis of the estimation error (the filter's
own gains applied to the true error sources, GM state included) for the Kalman filter and of
the complementary filter's closed loop (exact matrix exponential of its ODE), and exact
kinematics for the blackouts.
"""

import math
import time

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from estimators import position_ardupilot, position_kalman
from estimators.base import MAX_DT_S, BadTimeStep
from estimators.position import MAX_ACCEL_N, FuseResult, baro_altitude_ln, earth_accel
from estimators.position_ardupilot import Params as APParams
from estimators.position_ardupilot import PositionArduPilot, gains
from estimators.position_kalman import Params, PositionKalman, predict_axis
from quadsitl.frames import GRAVITY, geodetic_to_ned, isa_pressure, ned_to_geodetic
from quadsitl.samples import BaroSample, GpsFix

ORIGIN = (44.22, 12.04, 30.0)
DT = 0.02
AMP = np.array([20.0, 15.0, 5.0])
OMEGA = np.array([0.2, 0.15, 0.3])
SIG_W, SIG_GM, TAU_GM, SIG_V = 2.5, 1.5, 20.0, 0.2
SIG_A = 0.1
PA_PER_M = 11.8  # dp/dh of the ISA near 30 m, Pa/m (rho g = 1.2 * 9.81)


def trajectory(t):
    """Horizontal sin(w t) per axis, vertical -A (1 - cos(w t)) (a climb starting at rest)."""
    w, A = OMEGA, AMP
    s, c = np.sin(w * t[:, None]), np.cos(w * t[:, None])
    p = np.column_stack([A[0] * s[:, 0], A[1] * s[:, 1], -A[2] * (1 - c[:, 2])])
    v = np.column_stack([A[0] * w[0] * c[:, 0], A[1] * w[1] * c[:, 1], -A[2] * w[2] * s[:, 2]])
    a = np.column_stack([-A[0] * w[0] ** 2 * s[:, 0], -A[1] * w[1] ** 2 * s[:, 1], -A[2] * w[2] ** 2 * c[:, 2]])
    return p, v, a


def fix_at(t_s, p_n, v_n, eph, fix_type=3):
    lat, lon, alt = ned_to_geodetic(p_n, ORIGIN)
    return GpsFix(t_s, fix_type, float(lat), float(lon), float(alt), np.asarray(v_n, float), eph_m=eph, epv_m=eph)


def fly(flt, T=300.0, bias=(0.02, -0.03, 0.02), seed=1, blackout=None, baro_pa=None, record=None):
    """Run one flight; errors returned in the filter's own frame (truth re-expressed about the
    filter's origin, which is the first noisy fix). Returns t, pos error, vel error, GPS error
    of the fused fixes, dead_reckoning flags and the true NED trajectory."""
    rng = np.random.default_rng(seed)
    n = int(round(T / DT))
    t = np.arange(n + 1) * DT
    p, v, a = trajectory(t)
    am = a + np.asarray(bias) + SIG_A * rng.standard_normal(a.shape)
    phi = math.exp(-1.0 / TAU_GM)
    gm = SIG_GM * rng.standard_normal(3)
    eph = math.hypot(SIG_W, SIG_GM)
    est_p, est_v = np.zeros_like(p), np.zeros_like(v)
    dr = np.zeros(n + 1, bool)
    gps_err = []
    for k in range(n + 1):
        if k > 0:
            flt.predict(am[k - 1], DT)
        if baro_pa is not None and k % 2 == 0:
            pr = float(isa_pressure(ORIGIN[2] - p[k, 2])) + baro_pa * rng.standard_normal()
            flt.fuse_baro(BaroSample(t[k], pr, 288.15))
        if k % 50 == 0:
            gm = phi * gm + math.sqrt(1 - phi * phi) * SIG_GM * rng.standard_normal(3)
            ep = gm + SIG_W * rng.standard_normal(3)
            ev = SIG_V * rng.standard_normal(3)
            if not (blackout and blackout[0] <= t[k] < blackout[1]):
                res = flt.fuse_gps(fix_at(t[k], p[k] + ep, v[k] + ev, eph))
                if record is not None:
                    record.append(res)
                gps_err.append(ep)
        est_p[k], est_v[k], dr[k] = flt.p_n, flt.v_n, flt.dead_reckoning
    o = flt.origin
    p_in_filter = geodetic_to_ned(*ned_to_geodetic(p, ORIGIN), (o.lat_deg, o.lon_deg, o.alt_m))
    return t, est_p - p_in_filter, est_v - v, np.array(gps_err), dr, p


def rms(x, axis=0):
    return np.sqrt(np.mean(np.square(x), axis=axis))


# ------------------------------------------------------------------------------ oracles


def kf_error_analysis(q, bias, T=300.0, t_from=20.0):
    """Expected mean-square position error per axis of the Kalman filter, by propagating the
    mean and covariance of y = [e_p, e_v, g, b] (estimate error, GPS Gauss-Markov state, accel
    bias) through the filter's own gains (recomputed here from A, Q, H = I, R)."""
    r_p, r_v = SIG_W**2 + SIG_GM**2, SIG_V**2
    R = np.diag([r_p, r_v])
    A = np.array([[1.0, DT], [0.0, 1.0]])
    Q = q * np.array([[DT**3 / 3, DT**2 / 2], [DT**2 / 2, DT]])
    F = np.eye(4)
    F[0, 1] = DT
    F[1, 3] = DT
    Wa = np.zeros((4, 4))
    Wa[1, 1] = (DT * SIG_A) ** 2
    phi = math.exp(-1.0 / TAU_GM)
    out = []
    for b in bias:
        P = R.copy()
        C = np.zeros((4, 4))  # first fix: e = measurement error, g stationary
        C[2, 2] = SIG_GM**2
        C[0, 0] = SIG_GM**2 + SIG_W**2
        C[0, 2] = C[2, 0] = SIG_GM**2
        C[1, 1] = SIG_V**2
        m = np.array([0.0, 0.0, 0.0, b])
        mse, n = 0.0, int(round(T / DT))
        for k in range(1, n + 1):
            P = A @ P @ A.T + Q
            C = F @ C @ F.T + Wa
            m = F @ m
            if k % 50 == 0:
                Fg = np.eye(4)
                Fg[2, 2] = phi
                C = Fg @ C @ Fg.T
                C[2, 2] += (1 - phi**2) * SIG_GM**2
                m = Fg @ m
                K = P @ np.linalg.inv(P + R)
                M = np.eye(4)
                M[:2, :2] = np.eye(2) - K
                M[:2, 2] = K[:, 0]
                C = M @ C @ M.T
                C[:2, :2] += K @ np.diag([SIG_W**2, SIG_V**2]) @ K.T
                m = M @ m
                P = (np.eye(2) - K) @ P @ (np.eye(2) - K).T + K @ R @ K.T
            if k * DT > t_from:
                mse += C[0, 0] + m[0] ** 2
        out.append(mse / (n - int(t_from / DT)))
    return np.array(out)


def cf_error_analysis(tc, bias, period=1.0, sub=50):
    """Expected steady-state mean-square position error of the third-order complementary filter
    driven by the 1 Hz GPS (white + GM), from the exact solution of its ODE with the error held
    over each period: x = [acc_corr, v, corr, base], e held, b the input bias."""
    k1, k2, k3 = gains(tc)
    # d/dt [acc, v, corr, base, e, b]
    Ac = np.zeros((6, 6))
    Ac[0, 4] = k3
    Ac[1, 4], Ac[1, 0], Ac[1, 5] = k2, 1.0, 1.0
    Ac[2, 4] = k1
    Ac[3, 1] = 1.0
    Phis = [expm(Ac * period * j / sub) for j in range(sub)]
    Phi = expm(Ac * period)
    phi = math.exp(-period / TAU_GM)
    # augmented z = [x (4), e, b, g]; e is reset at each fix: e = g + w - (base + corr)
    out = []
    for b in bias:
        C = np.zeros((7, 7))
        C[6, 6] = SIG_GM**2
        m = np.zeros(7)
        m[5] = b
        mse = 0.0
        for epoch in range(400):
            # fix: g advances, then e = g + w - (base + corr)
            G = np.eye(7)
            G[6, 6] = phi
            C = G @ C @ G.T
            C[6, 6] += (1 - phi**2) * SIG_GM**2
            E = np.eye(7)
            E[4, :] = 0.0
            E[4, 6], E[4, 2], E[4, 3] = 1.0, -1.0, -1.0
            C = E @ C @ E.T
            C[4, 4] += SIG_W**2
            m = E @ m
            for j, Pj in enumerate(Phis):
                T7 = np.eye(7)
                T7[:6, :6] = Pj
                Cj = T7 @ C @ T7.T
                mj = T7 @ m
                if epoch >= 100:
                    h = np.zeros(7)
                    h[2] = h[3] = 1.0
                    mse += h @ Cj @ h + (h @ mj) ** 2
            T7 = np.eye(7)
            T7[:6, :6] = Phi
            C = T7 @ C @ T7.T
            m = T7 @ m
        out.append(mse / (300 * sub))
    return np.array(out)


# ------------------------------------------------------------------------------ earth_accel


def test_earth_accel_matches_scipy_rotation():
    rots = Rotation.random(50, random_state=3)
    q = rots.as_quat(scalar_first=True)
    f = np.random.default_rng(3).normal(size=(50, 3))
    want = rots.apply(f) + np.array([0, 0, GRAVITY])
    np.testing.assert_allclose(earth_accel(q, f), want, atol=1e-12)
    for i in range(5):  # scalar fast path
        np.testing.assert_allclose(earth_accel(q[i], f[i]), want[i], atol=1e-12)
    # GIVEN a level vehicle at rest THEN the kinematic acceleration is zero
    np.testing.assert_allclose(earth_accel([1, 0, 0, 0], [0, 0, -GRAVITY]), 0.0, atol=1e-15)


def test_baro_altitude_ln_close_to_isa():
    # eq. 3.35 is the isothermal-layer form; against the ISA (lapse 6.5 K/km) the relative
    # altitude error is about L h / (2 T) = 1.1e-3 at 100 m: bound 0.15 m at 100 m.
    p = float(isa_pressure(130.0, alt_ground_m=30.0))
    h = baro_altitude_ln(p, float(isa_pressure(30.0, alt_ground_m=30.0)), 288.15)
    assert abs(h - 100.0) < 0.15
    assert baro_altitude_ln(101325.0, 101325.0, 288.15) == 0.0


# ------------------------------------------------------------------------------ Kalman


def test_params_validated():
    with pytest.raises(ValueError, match="accel_noise_psd"):
        Params(accel_noise_psd=-1.0)
    with pytest.raises(ValueError, match="gate_probability"):
        Params(gate_probability=1.0)
    with pytest.raises(ValueError, match="max_gps_rejects"):
        Params(max_gps_rejects=0)
    with pytest.raises(ValueError, match="time_constant_xy_s"):
        APParams(time_constant_xy_s=float("nan"))
    # a finite but huge value was an OverflowError at construction (a gain 1/tau^3, a variance
    # std^2); every such parameter now says its range, up to 1e9
    with pytest.raises(ValueError, match=r"time_constant_xy_s.*\[0, 1e\+09\].*1e\+300"):
        APParams(time_constant_xy_s=1e300)
    with pytest.raises(ValueError, match=r"gps_vel_noise_m_s.*\(0, 1e\+09\]"):
        Params(gps_vel_noise_m_s=1e300)
    with pytest.raises(TypeError):
        PositionKalman(APParams())


def test_decoupled_filter_equals_dense_6x6_textbook():
    """The per-axis implementation against a dense 6x6 filter written from eq. 3.36-3.38."""
    rng = np.random.default_rng(7)
    q = 0.3
    flt = PositionKalman(Params(accel_noise_psd=q, use_fix_accuracy=False))
    r_h, r_a, r_v = 2.5**2, 3.5**2, 0.2**2
    I3 = np.eye(3)
    R = np.diag([r_h, r_h, r_a, r_v, r_v, r_v])
    x = P = None
    for k in range(400):
        if k % 25 == 0:
            fx = fix_at(k * DT, rng.normal(scale=5, size=3), rng.normal(size=3), 1.0)
            res = flt.fuse_gps(fx)
            o = flt.origin
            z = np.concatenate([geodetic_to_ned(fx.lat_deg, fx.lon_deg, fx.alt_m, (o.lat_deg, o.lon_deg, o.alt_m)), fx.v_n])
            if x is None:
                x, P = z.copy(), R.copy()
            else:
                S = P + R
                K = P @ np.linalg.inv(S)
                nu = z - x
                np.testing.assert_allclose(res.innovation, nu, atol=1e-9)
                np.testing.assert_allclose(res.innovation_variance, np.diag(S), rtol=1e-12)
                ratio = nu @ np.linalg.solve(S, nu) / chi2.ppf(0.9999, 6)
                assert res.test_ratio == pytest.approx(ratio, rel=1e-7)
                assert res.accepted == (ratio <= 1)
                if ratio <= 1:
                    x = x + K @ nu
                    IK = np.eye(6) - K
                    P = IK @ P @ IK.T + K @ R @ K.T
        dt = DT * rng.uniform(0.5, 1.5)
        a = rng.normal(size=3)
        flt.predict(a, dt)
        A = np.block([[I3, dt * I3], [0 * I3, I3]])
        B = np.vstack([0 * I3, dt * I3])
        Q = q * np.block([[dt**3 / 3 * I3, dt**2 / 2 * I3], [dt**2 / 2 * I3, dt * I3]])
        x = A @ x + B @ a
        P = A @ P @ A.T + Q
    np.testing.assert_allclose(flt.state, x, atol=1e-9)
    np.testing.assert_allclose(flt.covariance, P, rtol=1e-9, atol=1e-12)


def test_inlined_predict_equals_pure_predict_axis():
    flt = PositionKalman(Params(accel_noise_psd=0.7))
    flt.fuse_gps(fix_at(0.0, np.zeros(3), np.array([1.0, -2.0, 0.3]), 2.0))
    before = [flt.state, flt.covariance]
    a = np.array([0.4, -0.1, 2.0])
    flt.predict(a, 0.013)
    for i in range(3):
        p, v, p00, p01, p11 = predict_axis(
            before[0][i], before[0][i + 3], before[1][i, i], before[1][i, i + 3], before[1][i + 3, i + 3], a[i], 0.013, 0.7
        )
        assert (flt.p_n[i], flt.v_n[i]) == pytest.approx((p, v), rel=1e-14)
        P = flt.covariance
        assert (P[i, i], P[i, i + 3], P[i + 3, i + 3]) == pytest.approx((p00, p01, p11), rel=1e-14)


def test_origin_is_first_valid_fix():
    flt = PositionKalman()
    assert flt.origin is None and not flt.initialized and not flt.dead_reckoning
    flt.predict(np.zeros(3), DT)  # before a fix: only the clock moves
    assert flt.counters["uninitialized"] == 1
    r = flt.fuse_gps(GpsFix(0.0, 2, 44.0, 12.0, 10.0, np.zeros(3)))  # 2D fix: not fused
    assert not r.accepted and r.reason == "no_fix" and flt.origin is None
    r = flt.fuse_gps(GpsFix(0.0, 3, float("nan"), 12.0, 10.0, np.zeros(3)))
    assert not r.accepted and r.reason == "nonfinite" and flt.counters["gps_nonfinite"] == 1
    r = flt.fuse_gps(GpsFix(0.1, 3, 44.5, 12.5, 40.0, np.array([1.0, 2.0, 0.5])))
    assert r.accepted and r.reason == "init"
    assert (flt.origin.lat_deg, flt.origin.lon_deg, flt.origin.alt_m) == (44.5, 12.5, 40.0)
    np.testing.assert_allclose(flt.p_n, 0.0)
    np.testing.assert_allclose(flt.v_n, [1.0, 2.0, 0.5])


def test_kalman_beats_gps_as_the_covariance_analysis_predicts():
    """GIVEN 1 Hz GPS (white 2.5 m + GM 1.5 m / 20 s, velocity 0.2 m/s) and a 50 Hz
    accelerometer (0.1 m/s^2 white, 0.02-0.03 m/s^2 bias) WHEN the filter runs 300 s THEN the
    position RMSE is below the GPS's own, and the pooled RMSE is within 25 % of the linear
    covariance analysis (the error decorrelates over ~10 s: ~90 independent samples over 3
    axes, relative sigma of an RMS ~ 1/sqrt(2*90) = 7.5 %, 25 % ~ 3.3 sigma)."""
    q = 0.01
    bias = (0.02, -0.03, 0.02)
    t, ep, ev, ge, dr, _ = fly(PositionKalman(Params(accel_noise_psd=q)), bias=bias)
    sl = t > 20.0
    kf = rms(ep[sl])
    gps = rms(ge)
    predicted = np.sqrt(kf_error_analysis(q, bias))
    print("KF RMSE", kf, "GPS RMSE", gps, "predicted", predicted, "ratio", kf / gps)
    assert np.all(kf < gps)
    assert np.sqrt(np.mean(kf**2)) == pytest.approx(np.sqrt(np.mean(predicted**2)), rel=0.25)
    assert not dr[sl].any()


def test_gross_gps_outlier_rejected_and_counted():
    flt = PositionKalman()
    rec = []
    p0 = np.zeros(3)
    for k in range(20):
        flt.fuse_gps(fix_at(float(k), p0, np.zeros(3), 2.0))
        for _ in range(50):
            flt.predict(np.zeros(3), DT)
    # a 100 m jump: NIS ~ 100^2 / (S ~ 4 m^2) >> chi2(0.9999, 6) = 27.9
    r = flt.fuse_gps(fix_at(20.0, p0 + [100.0, 0, 0], np.zeros(3), 2.0))
    rec.append(r)
    assert isinstance(r, FuseResult) and not r.accepted and r.reason == "gate" and r.test_ratio > 1
    assert flt.counters["gps_rejected"] == 1
    assert abs(flt.p_n[0]) < 1.0
    # the jump persists: after max_gps_rejects the filter follows the GPS (reset)
    for k in range(1, 5):
        for _ in range(50):
            flt.predict(np.zeros(3), DT)
        r = flt.fuse_gps(fix_at(20.0 + k, p0 + [100.0, 0, 0], np.zeros(3), 2.0))
    assert r.reason == "reset" and flt.counters["gps_reset"] == 1
    assert flt.p_n[0] == pytest.approx(100.0, abs=1e-6)


def test_bad_inputs_rejected_and_counted():
    flt = PositionKalman()
    flt.fuse_gps(fix_at(0.0, np.zeros(3), np.ones(3), 2.0))
    flt.predict(np.array([0.1, 0.0, 0.0]), DT)
    flt.predict(np.array([np.nan, 0.0, 0.0]), DT)  # held at the last valid input
    assert flt.counters["nonfinite"] == 1
    assert np.all(np.isfinite(flt.state)) and np.all(np.isfinite(flt.covariance))
    assert flt.v_n[0] == pytest.approx(1.0 + 2 * 0.1 * DT)
    for bad in (0.0, -0.01, float("nan"), 0.6):
        with pytest.raises(BadTimeStep):
            flt.predict(np.zeros(3), bad)
    r = flt.fuse_baro(BaroSample(0.0, float("nan"), 288.15))
    assert not r.accepted and flt.counters["baro_nonfinite"] == 1
    r = flt.fuse_baro(BaroSample(0.0, -5.0, 288.15))
    assert not r.accepted and flt.counters["baro_nonfinite"] == 2
    flt.fuse_baro(BaroSample(1.0, 101000.0, 288.15))
    r = flt.fuse_baro(BaroSample(3.0, 101000.0, 288.15))  # 2 s gap > baro_max_gap_s
    assert r.reason == "gap" and flt.counters["baro_gap"] == 1
    with pytest.raises(ValueError):
        flt.predict(np.zeros(2), DT)


def test_blackout_coasts_with_kinematic_error_growth():
    """GIVEN a 30 s GPS blackout and an accelerometer bias of 0.05 m/s^2 per axis, no baro
    WHEN the filter predicts only THEN dead_reckoning is set after gps_timeout_s, and the
    horizontal error at the end obeys the kinematics e(T) = e_p0 + e_v0 T + b T^2 / 2 +
    integrated noise, within 3 sigma of that noise (sigma_a^2 dt T^3 / 3) plus the Euler
    discretisation allowance a_max dt T / 2; recovery within max_gps_rejects fixes."""
    b = np.array([0.05, -0.05, 0.05])
    T0, T = 100.0, 30.0
    rec = []
    flt = PositionKalman(Params(accel_noise_psd=0.01))
    t, ep, ev, ge, dr, _ = fly(flt, T=200.0, bias=b, blackout=(T0, T0 + T), record=rec)
    i0 = int(round(T0 / DT))
    i1 = int(round((T0 + T) / DT)) - 1  # the last step before the first fix after the blackout
    Tb = (i1 - i0) * DT
    predicted = ep[i0] + ev[i0] * Tb + 0.5 * b * Tb**2
    noise3 = 3 * SIG_A * math.sqrt(DT * Tb**3 / 3)
    disc = 0.5 * 1.0 * DT * Tb
    assert np.all(np.abs(ep[i1] - predicted) < noise3 + disc), (ep[i1], predicted)
    assert np.all(np.abs(ep[i1]) < np.abs(ep[i0]) + np.abs(ev[i0]) * Tb + 0.5 * np.abs(b) * Tb**2 + noise3 + disc)
    in_blackout = (t >= T0 + 2.5 + DT) & (t < T0 + T)
    assert dr[in_blackout].all()
    assert not dr[(t > 20) & (t < T0)].any()
    assert not dr[t > T0 + T + 5 * 1.0 + 0.5].any()  # back within max_gps_rejects = 5 fixes
    assert rms(ep[t > T0 + T + 40]).max() < 3.0


def test_baro_rate_improves_vertical_velocity():
    """GIVEN a vertical accelerometer bias of 0.05 m/s^2 WHEN a 30 s GPS blackout happens THEN
    predict-only v_down grows as b t (RMSE over the blackout b T / sqrt(3) = 0.87 m/s, asserted
    as > half of it); with a 3 Pa (0.25 m) baro at 25 Hz the low-passed rate has noise about
    sigma_h / tau = 0.25 m/s plus a lag error tau |a_z| <= 0.45 m/s, whose RMS is under half
    the predict-only figure: assert < 0.5 x. With the thesis's 20 Pa (1.7 m/s of rate noise per
    correlated sample) it must still help over the blackout and over the whole flight, and the
    end-of-blackout altitude error must be smaller in both cases."""
    b = (0.05, -0.05, 0.05)
    res = {}
    for pa in (None, 3.0, 20.0):
        use = pa is not None
        flt = PositionKalman(Params(accel_noise_psd=0.01, use_baro=use, baro_alt_noise_m=(pa or 1.0) / PA_PER_M))
        t, ep, ev, ge, dr, _ = fly(flt, T=200.0, bias=b, blackout=(100.0, 130.0), baro_pa=pa)
        bl = (t >= 100) & (t < 130)
        res[pa] = (rms(ev[bl, 2]), rms(ev[t > 20, 2]), abs(ep[int(130 / DT) - 1, 2]))
    print("vz blackout / all / end pos", res)
    assert res[None][0] > 0.5 * 0.05 * 30 / math.sqrt(3)
    assert res[3.0][0] < 0.5 * res[None][0]
    for pa in (3.0, 20.0):
        assert res[pa][0] < res[None][0]
        assert res[pa][1] < res[None][1]
        assert res[pa][2] < res[None][2]


# ------------------------------------------------------------------------------ ArduPilot


def test_ardupilot_tracks_as_its_closed_loop_predicts():
    """GIVEN the same GPS and IMU WHEN the complementary filter runs THEN its horizontal RMSE
    is within 30 % of the exact closed-loop analysis (same statistics argument as for the
    Kalman filter, fewer independent samples because its error correlates over ~tc) and,
    as in the thesis's table 3.4, it is not much better than the GPS alone (an independent
    check that the analysis and the filter agree on the held-error loop)."""
    pr = APParams()
    bias = (0.02, -0.03, 0.02)
    t, ep, ev, ge, dr, p_true = fly(PositionArduPilot(pr), bias=bias, baro_pa=3.0)
    sl = t > 30.0
    ap = rms(ep[sl, :2])
    gps = rms(ge[:, :2])
    predicted = np.sqrt(cf_error_analysis(pr.time_constant_xy_s, bias[:2]))
    print("AP RMSE", ap, "GPS", gps, "predicted", predicted)
    assert np.sqrt(np.mean(ap**2)) == pytest.approx(np.sqrt(np.mean(predicted**2)), rel=0.3)
    assert np.all(ap < 1.5 * gps)


def test_ardupilot_vertical_on_baro():
    """Vertical channel: baro white noise 3 Pa ~ 0.25 m at 25 Hz through a loop of tc = 5 s
    (noise bandwidth ~ 1/tc << 25 Hz): the altitude RMSE must be below that per-sample 0.25 m;
    the third integrator absorbs the 0.02 m/s^2 vertical bias (a type-3 loop has no steady
    error to a constant input), so the bias estimate approaches -b."""
    pr = APParams()
    flt = PositionArduPilot(pr)
    rng = np.random.default_rng(5)
    n = int(120 / DT)
    t = np.arange(n + 1) * DT
    p, v, a = trajectory(t)
    err = []
    for k in range(n + 1):
        if k:
            flt.predict(a[k - 1] + [0, 0, 0.02] + SIG_A * rng.standard_normal(3), DT)
        if k % 2 == 0:
            pr_pa = float(isa_pressure(ORIGIN[2] - p[k, 2])) + 3.0 * rng.standard_normal()
            flt.fuse_baro(BaroSample(t[k], pr_pa, 288.15))
        err.append(flt.p_n[2] - p[k, 2])
    err = np.array(err)
    assert rms(err[t > 40]) < 3.0 / PA_PER_M
    assert flt.accel_correction_n[2] == pytest.approx(-0.02, abs=0.01)
    assert flt.p_ground_pa == pytest.approx(float(isa_pressure(ORIGIN[2])), abs=3.0)


def test_ardupilot_blackout_and_bad_input():
    flt = PositionArduPilot()
    t, ep, ev, ge, dr, _ = fly(flt, T=120.0, bias=(0.05, -0.05, 0.0), blackout=(50.0, 80.0))
    assert dr[(t > 50 + 1.5 + DT) & (t < 80)].all()
    assert not dr[(t > 20) & (t < 50)].any() and not dr[t >= 80].any()
    assert flt.counters["gps_reset"] == 1  # the first fix after the loss restarts the channel
    # after the restart the loop settles again: back to GPS-level error (table 3.4 scale)
    assert rms(ep[t > 100, :2]).max() < 2 * math.hypot(SIG_W, SIG_GM)
    flt.predict(np.array([np.inf, 0, 0]), DT)
    assert flt.counters["nonfinite"] == 1 and np.all(np.isfinite(flt.p_n))
    with pytest.raises(BadTimeStep):
        flt.predict(np.zeros(3), 0.0)
    r = flt.fuse_gps(GpsFix(0.0, 1, 44.0, 12.0, 0.0, np.zeros(3)))
    assert not r.accepted and flt.counters["gps_no_fix"] == 1
    # a 200 m jump fails the glitch test (radius 10 m + 10 * 1^2 / 2)
    for _ in range(50):
        flt.predict(np.zeros(3), DT)
    p = flt.p_n
    o = flt.origin
    lat, lon, alt = ned_to_geodetic(p + [200.0, 0, 0], (o.lat_deg, o.lon_deg, o.alt_m))
    r = flt.fuse_gps(GpsFix(0.0, 3, float(lat), float(lon), float(alt), np.zeros(3)))
    assert not r.accepted and r.test_ratio > 1 and flt.counters["gps_rejected"] == 1


def test_fix_without_vertical_speed_fuses_the_rest():
    """NMEA GGA+VTG carry no vertical speed (v_down = NaN): the fix is still fused, the
    horizontal velocity and the position are corrected, the vertical velocity is left to the
    prediction (and the barometer), and nothing becomes NaN."""
    from quadsitl.samples import GpsFix
    from estimators.position_kalman import PositionKalman

    kf = PositionKalman()
    kf.fuse_gps(GpsFix(0.0, 3, 44.22, 12.04, 30.0, np.array([1.0, 0.0, np.nan])))
    assert np.all(np.isfinite(kf.p_n)) and np.all(np.isfinite(kf.v_n))
    for k in range(1, 251):
        kf.predict(np.zeros(3), 0.004)
    r = kf.fuse_gps(GpsFix(1.0, 3, 44.22, 12.04, 30.0, np.array([2.0, 0.0, np.nan])))
    assert r.accepted and kf.counters["gps_partial_velocity"] == 2
    assert 1.0 < kf.v_n[0] < 2.0  # pulled toward the measured 2 m/s
    assert np.all(np.isfinite(kf.covariance))


# ------------------------------------------------------------------------------ batch

FILTERS = [(position_kalman, PositionKalman, Params), (position_ardupilot, PositionArduPilot, APParams)]


def batch_flight(T=60.0, seed=4, blackout=(20.0, 35.0)):
    """Arrays for ``batch``: 50 Hz a_n with jittered dt, GPS rows at 1 Hz (NaN rows between
    fixes and during the blackout), baro rows at 25 Hz; a few odd samples on purpose (a NaN
    a_n row, a fix without vertical speed, a fix with a NaN latitude)."""
    rng = np.random.default_rng(seed)
    n = int(round(T / DT))
    dt = DT * rng.uniform(0.9, 1.1, n)
    t = np.cumsum(dt)
    p, v, a = trajectory(t)
    a_n = a + SIG_A * rng.standard_normal(a.shape)
    a_n[100] = np.nan
    gps = np.full((n, 8), np.nan)
    for k in range(0, n, 50):
        if not blackout[0] <= t[k] < blackout[1]:
            lat, lon, alt = ned_to_geodetic(p[k] + 2.0 * rng.standard_normal(3), ORIGIN)
            gps[k] = [lat, lon, alt, *(v[k] + 0.2 * rng.standard_normal(3)), 2.5, 3.5]
    gps[500, 5] = np.nan
    gps[2000, 0] = np.nan  # after the blackout
    baro = np.full((n, 3), np.nan)
    for k in range(0, n, 2):
        baro[k] = [t[k], float(isa_pressure(ORIGIN[2] - p[k, 2])) + 3.0 * rng.standard_normal(), 288.15]
    return t, a_n, dt, gps, baro


def stream(flt, a_n, dt, gps, baro):
    """The streaming caller batch() stands for, written out: predict, then the fix, then baro."""
    x, dr = [], []
    for k in range(len(a_n)):
        flt.predict(a_n[k], dt[k])
        if not np.all(np.isnan(gps[k])):
            g = gps[k]
            flt.fuse_gps(GpsFix(flt.t_s, 3, g[0], g[1], g[2], g[3:6].copy(), eph_m=g[6], epv_m=g[7]))
        if not np.all(np.isnan(baro[k])):
            flt.fuse_baro(BaroSample(*baro[k]))
        x.append(np.concatenate([flt.p_n, flt.v_n]))
        dr.append(flt.dead_reckoning)
    return np.array(x), np.array(dr)


@pytest.mark.parametrize("mod, cls, pcls", FILTERS)
def test_batch_equals_streaming_bit_for_bit(mod, cls, pcls):
    """GIVEN 1 Hz GPS with a 15 s blackout, 25 Hz baro and a few bad samples WHEN batch() and
    the streaming predict / fuse_gps / fuse_baro run on the same arrays THEN the states and
    dead-reckoning flags are equal to the bit, and the flight did reach dead reckoning."""
    t, a_n, dt, gps, baro = batch_flight()
    x, dr = mod.batch(pcls(), a_n, dt, gps, baro)
    flt = cls(pcls())
    xs, drs = stream(flt, a_n, dt, gps, baro)
    assert x.shape == (len(t), 6) and dr.shape == (len(t),) and dr.dtype == bool
    assert np.array_equal(x, xs) and np.array_equal(dr, drs)
    assert np.array_equal(x[-1], flt.state)
    assert np.all(np.isfinite(x))
    assert dr[(t > 20.0 + 3.0) & (t < 35.0)].all() and not dr[(t > 5.0) & (t < 20.0)].any()
    assert flt.counters["nonfinite"] == 1 and flt.counters["gps_nonfinite"] == 1
    assert flt.counters["gps_partial_velocity"] == 1
    # params=None is the defaults; six GPS columns take GpsFix's eph/epv defaults (2 m, 3 m)
    assert np.array_equal(mod.batch(None, a_n, dt, gps, baro)[0], x)
    g6 = gps.copy()
    g6[~np.isnan(g6[:, 6]), 6:] = [2.0, 3.0]
    x6, _ = mod.batch(pcls(), a_n, dt, g6[:, :6], baro)
    assert np.array_equal(x6, mod.batch(pcls(), a_n, dt, g6, baro)[0])
    # no GPS, no baro: prediction only (the Kalman state stays undefined, zeros)
    x0, dr0 = mod.batch(pcls(), a_n, DT)
    assert np.all(np.isfinite(x0)) and not dr0.any()


@pytest.mark.parametrize("mod, cls, pcls", FILTERS)
def test_batch_input_validation(mod, cls, pcls):
    t, a_n, dt, gps, baro = batch_flight()
    n = len(t)
    cases = [
        ((a_n[:, :2], dt, gps, baro), rf"a_n must have shape \(N, 3\), got \({n}, 2\)"),
        ((a_n[0], dt, gps, baro), r"a_n must have shape \(N, 3\), got \(3,\)"),
        ((a_n, dt[:-1], gps, baro), rf"dt must be a scalar or have shape \({n},\), got \({n - 1},\)"),
        ((a_n, dt, gps[:-1], baro), rf"gps must have shape \({n}, 8\) or \({n}, 6\).*got \({n - 1}, 8\)"),
        ((a_n, dt, gps[:, :7], baro), rf"gps must have shape .*got \({n}, 7\)"),
        ((a_n, dt, gps[:, 0], baro), rf"gps must have shape .*got \({n},\)"),
        ((a_n, dt, gps, baro[:, :2]), rf"baro must have shape \({n}, 3\).*got \({n}, 2\)"),
    ]
    for args, msg in cases:
        with pytest.raises(ValueError, match=msg):
            mod.batch(pcls(), *args)
    bad_dt = dt.copy()
    bad_dt[10] = 0.0
    with pytest.raises(BadTimeStep):
        mod.batch(pcls(), a_n, bad_dt, gps, baro)
    with pytest.raises(TypeError):
        mod.batch(FILTERS[0][2]() if pcls is APParams else APParams(), a_n, dt, gps, baro)


# ------------------------------------------------------------------------------ bad input


def test_ardupilot_rejects_and_counts_bad_samples():
    """Non-finite (or out-of-range) fixes and baro samples are rejected, counted and leave the
    state as it was; a bad dt raises BadTimeStep before anything changes; a fix without
    horizontal velocity keeps the estimate's (it used to write NaN into v_n)."""
    flt = PositionArduPilot()
    r = flt.fuse_gps(GpsFix(0.0, 3, ORIGIN[0], ORIGIN[1], ORIGIN[2], np.array([np.nan, 1.0, np.nan])))
    assert r.reason == "init" and np.all(np.isfinite(flt.state)) and flt.v_n[0] == 0.0 and flt.v_n[1] == 1.0
    assert flt.counters["gps_partial_velocity"] == 1
    for k in range(12):
        flt.predict(np.array([0.1, 0.0, 0.0]), DT)
        flt.fuse_baro(BaroSample(k * DT, 101000.0, 5000.0 if k == 0 else 288.15))
    assert flt.counters["baro_bad_temperature"] == 1  # ground temperature: T0 used instead
    before = (flt.state, flt.t_s, dict(flt.counters))
    bad_fixes = [
        GpsFix(1.0, 3, float("nan"), ORIGIN[1], ORIGIN[2], np.zeros(3)),
        GpsFix(1.0, 3, ORIGIN[0], float("inf"), ORIGIN[2], np.zeros(3)),
        GpsFix(1.0, 3, ORIGIN[0], ORIGIN[1], float("nan"), np.zeros(3)),
        GpsFix(1.0, 3, ORIGIN[0], ORIGIN[1], ORIGIN[2], np.array([np.inf, 0.0, 0.0])),
        GpsFix(1.0, 3, ORIGIN[0], ORIGIN[1], 1e300, np.zeros(3)),
        GpsFix(1.0, 3, ORIGIN[0], ORIGIN[1], ORIGIN[2], np.array([0.0, 1e300, 0.0])),
    ]
    for fx in bad_fixes:
        r = flt.fuse_gps(fx)
        assert not r.accepted and r.reason == "nonfinite"
    bad_baro = [BaroSample(1.0, float("nan"), 288.15), BaroSample(1.0, float("inf"), 288.15),
                BaroSample(1.0, -5.0, 288.15), BaroSample(1.0, 0.0, 288.15), BaroSample(float("nan"), 101000.0, 288.15),
                BaroSample(1.0, 1e300, 288.15)]
    for b in bad_baro:
        r = flt.fuse_baro(b)
        assert not r.accepted and r.reason == "nonfinite"
    for bad in (0.0, -0.01, float("nan"), float("inf"), float(np.nextafter(MAX_DT_S, 1.0)), 0.6):
        with pytest.raises(BadTimeStep):
            flt.predict(np.zeros(3), bad)
    assert np.array_equal(flt.state, before[0]) and flt.t_s == before[1]
    assert flt.counters["gps_nonfinite"] == before[2]["gps_nonfinite"] + len(bad_fixes)
    assert flt.counters["baro_nonfinite"] == before[2]["baro_nonfinite"] + len(bad_baro)
    flt.predict(np.zeros(3), MAX_DT_S)  # the largest step is accepted
    assert flt.t_s == before[1] + MAX_DT_S


@pytest.mark.parametrize("cls", [PositionKalman, PositionArduPilot])
@pytest.mark.parametrize("huge", [1e300, float(np.finfo(float).max)])
def test_huge_finite_inputs_keep_the_state_finite(cls, huge):
    """GIVEN a vehicle at rest at the origin WHEN, for 10 s, the acceleration, the fixes'
    altitude, velocity and accuracy and the baro pressure and ground temperature are huge but
    finite THEN the state and covariance stay finite on every sample, the huge values are
    counted as bad input, and with good data again the estimate is back on the truth. (At the
    largest double the acceleration overflowed the velocity within 1 s, a fix's velocity
    the position, the ground pressure average the altitude, and an eph of 1e300 made the
    Kalman covariance NaN: the bounds in estimators.position and the eph cap stop that.)"""
    flt = cls()
    p_ok = float(isa_pressure(ORIGIN[2]))
    n_bad_accel = 0
    for k in range(int(40.0 / DT)):
        t = k * DT
        bad = 10.0 <= t < 20.0
        a = np.array([huge, -huge, huge]) if bad else np.zeros(3)
        n_bad_accel += bad
        flt.predict(a, DT)
        if k % 50 == 0:
            j = k // 50
            alt, v, eph = ORIGIN[2], np.zeros(3), 2.0
            if bad:
                alt, v, eph = [(huge, v, eph), (alt, np.full(3, huge), eph), (alt, v, huge)][j % 3]
            flt.fuse_gps(GpsFix(t, 3, ORIGIN[0], ORIGIN[1], alt, v, eph_m=eph, epv_m=eph))
        if k % 2 == 0:
            flt.fuse_baro(BaroSample(t, huge if bad else p_ok, huge if k < 20 else 288.15))
        assert np.all(np.isfinite(flt.state)), (k, flt.state)
        assert flt.covariance is None or np.all(np.isfinite(flt.covariance)), k
    assert flt.counters["nonfinite"] == n_bad_accel
    assert flt.counters["gps_nonfinite"] > 0 and flt.counters["baro_nonfinite"] == 250
    assert np.all(np.abs(flt.p_n) < 1.0) and np.all(np.abs(flt.v_n) < 0.2), flt.state
