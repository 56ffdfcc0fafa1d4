"""Suh's adaptive external-acceleration covariance (estimators/suh.py, S.30-S.35): only the
directions where the residuals' spread exceeds what the filter expects (lambda_i > mu_i) are
inflated; a direction with lambda_i < mu_i contributes nothing (max(., 0), not |.|)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers_kalman import north_burst, simulate
from scipy.spatial.transform import Rotation

from estimators.suh import SuhFilter, SuhParams, external_accel_cov
from quadsitl import frames as F


def _residuals_with(lam, vec):
    """6 residual rows whose mean outer product is exactly sum lam_i u_i u_i'
    (rows +-sqrt(3 lam_i) u_i: (1/6) * 2 * 3 lam_i = lam_i)."""
    rows = [s * np.sqrt(3.0 * l) * vec[:, i] for i, l in enumerate(lam) for s in (1.0, -1.0)]
    return np.array(rows)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_direction_with_lambda_below_mu_contributes_nothing(seed):
    rng = np.random.default_rng(seed)
    vec = Rotation.random(random_state=rng).as_matrix()  # eigenvectors u_i (columns), any frame
    lam = np.array([2.0, 0.5, 0.003])  # (m/s^2)^2
    # H P H' + R_a: isotropic 0.01 plus a part along u_0 only, so mu_i = u_i' M u_i is known
    mu = np.array([0.06, 0.01, 0.01])
    M = vec @ np.diag(mu) @ vec.T
    Qa, excess_max = external_accel_cov(_residuals_with(lam, vec), M)
    # S.35: sum max(lambda_i - mu_i, 0) u_i u_i' = 1.94 u0 u0' + 0.49 u1 u1' + 0 u2 u2'
    expected = vec @ np.diag(np.maximum(lam - mu, 0.0)) @ vec.T
    # rounding of a 3x3 eigen-decomposition of entries ~2: 1e-12 absolute is ~1e4 ulps
    np.testing.assert_allclose(Qa, expected, atol=1e-12)
    u2 = vec[:, 2]
    assert abs(u2 @ Qa @ u2) < 1e-12  # lambda_2 = 0.003 < mu_2 = 0.01: nothing added there
    assert np.linalg.norm(Qa @ u2) < 1e-12
    assert excess_max == pytest.approx(1.94, abs=1e-12)  # S.33's test statistic


def test_all_directions_below_mu_give_zero_covariance():
    # residuals smaller than expected in every direction (a quiet vehicle): mode 1, Qa = 0
    vec = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    lam = np.array([0.002, 0.001, 0.0005])
    Qa, excess_max = external_accel_cov(_residuals_with(lam, vec), 0.004 * np.eye(3))
    np.testing.assert_allclose(Qa, 0.0, atol=1e-15)
    assert excess_max == pytest.approx(0.002 - 0.004, abs=1e-15)


def test_burst_inflates_only_the_burst_direction_in_the_filter():
    # GIVEN the static 4 m/s^2 north burst of tests/test_suh.py, noise-free: during the burst
    # the accelerometer residuals of Suh's M1 = 3 sample window all point (nearly) along the
    # unmodelled acceleration seen in body axes, so U has one large eigenvalue (~16 (m/s^2)^2)
    # and two that only the filter's own small correction between samples creates, far below
    # mu_i >= R_a = 0.004 (m/s^2)^2 (H P H' >= 0).
    # THEN on every mode-2 sample Qa is rank one: its two smaller eigenvalues are zero to
    # rounding (1e-12 of the largest), and its large one is along the burst direction; a Qa
    # with |lambda - mu| would carry ~mu (>= 0.004) in those two directions as well.
    dt, n, a_n, q_true = north_burst(4, 200, 300)
    _, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, None, mag_every=12, a_n=a_n)
    f = SuhFilter(SuhParams(), q0=q_true)
    burst_b = F.quat_to_dcm(q_true).T @ np.array([1.0, 0.0, 0.0])
    checked = 0
    for k in range(n):
        before = f.counters["ext_acc"]
        f.update(gyro[k], accel[k], None if np.isnan(mag[k, 0]) else mag[k], dt)
        if f.counters["ext_acc"] == before:
            continue
        Qa = f.external_accel_cov_b
        ev, vec = np.linalg.eigh(Qa)
        if ev[2] == 0.0:
            continue  # held mode 2 after the burst, nothing in excess now
        assert np.max(np.abs(ev[:2])) <= 1e-12 * ev[2], (k, ev)
        assert abs(vec[:, 2] @ burst_b) > np.cos(np.radians(5.0))  # along the burst (tilt error < 5 deg)
        checked += 1
    assert checked >= 90  # the burst lasts 100 samples
