"""Barometer-rate fusion of the Kalman position filter (estimators/position_kalman.py,
docs/position_and_calibration.md "Barometer rate"): the v_down update against a dense textbook
Kalman update, and the measurement variance against the statistics of the chain it models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators.position_kalman import Params, PositionKalman, fuse_velocity_axis
from quadsitl.frames import isa_pressure, ned_to_geodetic
from quadsitl.samples import BaroSample, GpsFix

ORIGIN = (44.2, 12.05, 30.0)


def _dense_update(x, P, H, z, r):
    """Textbook scalar Kalman update, Joseph form: K = P H' / (H P H' + r),
    P+ = (I - K H) P (I - K H)' + K r K'."""
    S = float(H @ P @ H) + r
    K = P @ H / S
    x = x + K * (z - H @ x)
    IK = np.eye(len(x)) - np.outer(K, H)
    return x, IK @ P @ IK.T + r * np.outer(K, K), K


def test_velocity_update_equals_dense_joseph_and_standard_form_on_random_covariances():
    # GIVEN random SPD 2x2 covariances (strongly correlated p/v included), random r and
    # measurements; the optimal-gain Joseph form equals P - K H P exactly in exact arithmetic,
    # so both references must agree with the per-axis closed form to rounding (1e-10 relative
    # of the entries' scale: the 2x2 products lose at most a few ulps)
    rng = np.random.default_rng(11)
    H = np.array([0.0, 1.0])
    for _ in range(300):
        L = rng.normal(size=(2, 2)) * rng.uniform(0.01, 10.0, size=2)
        P = L @ L.T + 1e-6 * np.eye(2)
        r = float(rng.uniform(1e-3, 10.0)) * P[1, 1] + 1e-9
        x = rng.normal(size=2)
        z = float(rng.normal(scale=3.0))
        (p, v, n00, n01, n11), (nu, s) = fuse_velocity_axis(x[0], x[1], P[0, 0], P[0, 1], P[1, 1], z, r)
        xd, Pd, K = _dense_update(x, P, H, z, r)
        scale = np.abs(P).max()
        assert nu == pytest.approx(z - x[1], abs=1e-12) and s == pytest.approx(P[1, 1] + r, rel=1e-12)
        np.testing.assert_allclose([p, v], xd, rtol=1e-10, atol=1e-10 * (1 + np.abs(xd).max()))
        np.testing.assert_allclose([[n00, n01], [n01, n11]], Pd, rtol=0, atol=1e-10 * scale)
        Pstd = P - np.outer(K, H @ P)  # the standard form, for the optimal gain
        np.testing.assert_allclose([[n00, n01], [n01, n11]], 0.5 * (Pstd + Pstd.T), rtol=0, atol=1e-10 * scale)


def test_baro_fusion_in_the_filter_equals_dense_6x6_update():
    # GIVEN a filter initialised by a fix, then predictions and barometer samples at 50 Hz on a
    # noisy climbing altitude; the barometer rate is a v_down measurement, H = e_6 (index 5)
    # with the filter's own R; a dense 6x6 filter run alongside must match to rounding
    rng = np.random.default_rng(12)
    q, dt, tau = 0.3, 0.02, 1.0
    pr = Params(accel_noise_psd=q, use_fix_accuracy=False, baro_warmup_tau=0.0, baro_rate_tau_s=tau)
    flt = PositionKalman(pr)
    lat, lon, alt = ned_to_geodetic(np.zeros(3), ORIGIN)
    flt.fuse_gps(GpsFix(0.0, 3, float(lat), float(lon), float(alt), np.array([0.5, -0.2, -1.0]), eph_m=1.0, epv_m=1.0))
    x = flt.state.copy()
    P = flt.covariance.copy()
    I3 = np.eye(3)
    H = np.zeros(6)
    H[5] = 1.0
    fused = 0
    for k in range(1, 300):
        a = rng.normal(size=3)
        flt.predict(a, dt)
        A = np.block([[I3, dt * I3], [0 * I3, I3]])
        Q = q * np.block([[dt**3 / 3 * I3, dt**2 / 2 * I3], [dt**2 / 2 * I3, dt * I3]])
        x = A @ x + np.concatenate([np.zeros(3), dt * a])
        P = A @ P @ A.T + Q
        h = 30.0 + 1.0 * k * dt + 0.3 * rng.standard_normal()
        res = flt.fuse_baro(BaroSample(k * dt, float(isa_pressure(h)), 288.15))
        if res.accepted:
            r = flt.baro_rate_variance(dt, math.exp(-dt / tau))
            x, P, _ = _dense_update(x, P, H, flt.baro_rate_down, r)
            fused += 1
    assert fused > 250  # the comparison covers the baro updates, not just predictions
    np.testing.assert_allclose(flt.state, x, atol=1e-9)
    np.testing.assert_allclose(flt.covariance, P, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("dt,tau", [(0.02, 1.0), (0.1, 0.3)])
def test_baro_rate_variance_matches_the_chain_statistics_on_white_noise(dt, tau):
    # GIVEN white pressure-altitude noise sigma_h (the model of baro_alt_noise_m) fed through
    # the filter's own chain (fuse_baro: r_k = (h_k - h_k-1)/dt, y_k = a y_k-1 + (1-a) r_k,
    # a = exp(-dt/tau)). Its impulse response is c, -c(1-a)a^(n-1) (n >= 1), c = (1-a)/dt, so
    # var y = sigma^2 c^2 (1 + (1-a)^2/(1-a^2)) = 2 (1-a)^2 sigma^2 / ((1+a) dt^2), and the
    # autocorrelation is rho_k = -(1-a) a^(k-1) / 2 (k >= 1).
    # Statistical bound: y has zero mean, so m = mean(y^2) over N samples has relative standard
    # deviation sqrt(2 sum_k rho_k^2 / N), sum_k rho_k^2 = 1 + (1-a)/(2(1+a)) <= 1.1 for
    # a in (0, 1); with N = 100000: <= 0.0047. A 5-sigma band, 2.4 %, fails by chance with
    # probability < 1e-6 and cannot hide the factor 2 the documented R hinges on.
    rng = np.random.default_rng(13)
    sigma = 0.5
    pr = Params(baro_alt_noise_m=sigma, baro_rate_tau_s=tau, baro_max_gap_s=1.0)
    flt = PositionKalman(pr)  # no fix: the chain still runs (only the fusion waits for a fix)
    settle = int(20 * tau / dt)  # the zero start decays as a^(2k): e^-40 after 20 tau
    n = 100_000
    h = sigma * rng.standard_normal(settle + n)
    p = isa_pressure(h)
    y = np.empty(settle + n)
    for k in range(settle + n):
        flt.fuse_baro(BaroSample(k * dt, float(p[k]), 288.15))
        y[k] = flt.baro_rate_down
    y = y[settle:]
    a = math.exp(-dt / tau)
    m = float(np.mean(y * y))
    sum_rho2 = 1 + (1 - a) / (2 * (1 + a))
    band = 5 * math.sqrt(2 * sum_rho2 / n)
    var_chain = 2 * (1 - a) ** 2 * sigma**2 / ((1 + a) * dt * dt)
    assert m == pytest.approx(var_chain, rel=band)
    # THEN the R given to each sample is that output variance times (1+a)/(1-a) (docs: R =
    # 2 (1-a) sigma^2 / dt^2, a measured choice that covers the low-pass lag; the white noise
    # alone would take the variance itself), checked against the empirical variance, not
    # against the formula itself
    R = flt.baro_rate_variance(dt, a)
    assert R * (1 - a) / (1 + a) == pytest.approx(m, rel=band)
