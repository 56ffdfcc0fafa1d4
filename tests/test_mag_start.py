"""The in-flight magnetometer calibration's start: the known-norm hard-iron fit
(`estimators.calibration.hard_iron_known_norm`) and the core's start rule
(`EstimatorCore._crassidis_start`; docs/position_and_calibration.md, "Crassidis start-up").

The readings are ``m_k = R_k' H + b + eps_k`` with the thesis's field (47.1 uT, dip 60.7 deg) and
HMR3300 noise (0.1 uT per axis), over the attitudes a multirotor flies: roll and pitch within
+-20 deg, yaw anywhere (a cone about body z, never upside down).
"""

import math

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from estimators.calibration import hard_iron_known_norm, hard_iron_least_squares

H_T = 47.1e-6
DIP = math.radians(60.7)
H_N = H_T * np.array([math.cos(DIP), 0.0, math.sin(DIP)])
NOISE_T = 0.1e-6
B_TRUE = np.array([10e-6, -5e-6, 15e-6])  # thesis-bias10's hard iron


def cone_readings(n, rng, tilt_deg=20.0, noise=NOISE_T, b=B_TRUE):
    eul = np.column_stack([rng.uniform(0, 360, n), rng.uniform(-tilt_deg, tilt_deg, n), rng.uniform(-tilt_deg, tilt_deg, n)])
    r_nb = Rotation.from_euler("ZYX", eul, degrees=True)
    return r_nb.inv().apply(H_N) + b + noise * rng.standard_normal((n, 3))


def test_known_norm_fit_equals_scipy_least_squares():
    """Oracle: scipy's trust-region least squares on the same residual |m - b| - |H| (the
    prior of 2 |H| moves the optimum by (sigma / 2|H|)^2 relative, 1e-9 of b: far below 1e-3 sigma)."""
    rng = np.random.default_rng(7)
    m = cone_readings(120, rng)
    b, cov, rms = hard_iron_known_norm(m, H_T, NOISE_T)
    ref = least_squares(lambda x: np.linalg.norm(m - x * 1e-6, axis=1) / 1e-6 - H_T / 1e-6, np.zeros(3),
                        xtol=1e-14, ftol=1e-14, gtol=1e-14).x * 1e-6
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(b - ref) < 1e-3 * sd), (b, ref, sd)
    assert abs(rms - np.sqrt(np.mean((np.linalg.norm(m - ref, axis=1) - H_T) ** 2))) < 1e-12


def test_known_norm_covariance_is_honest():
    """Monte Carlo over 300 noise draws of the same attitudes: the spread of b matches the
    returned covariance. The sample std of 300 draws has a relative std of 1/sqrt(600) = 4 %;
    bound 15 % (3.7 of those). The mean is within 4 sigma / sqrt(300) of the truth (the fit's
    bias is second order in the noise)."""
    rng = np.random.default_rng(11)
    clean = cone_readings(80, rng, noise=0.0)
    sols = []
    for _ in range(300):
        b, cov, _ = hard_iron_known_norm(clean + NOISE_T * rng.standard_normal(clean.shape), H_T, NOISE_T)
        sols.append(b)
    sols = np.array(sols)
    sd = np.sqrt(np.diag(cov))
    assert np.all(np.abs(sols.std(axis=0) / sd - 1.0) < 0.15), (sols.std(axis=0), sd)
    assert np.all(np.abs(sols.mean(axis=0) - B_TRUE) < 4 * sd / math.sqrt(300)), sols.mean(axis=0) - B_TRUE


def takeoff_then_arc(n_arc, rng):
    """The thesis flight's first readings: 100 at one attitude (12.5 s of take-off and settle at
    8 Hz), then ``n_arc`` while the vehicle yaws 40 deg and tilts by up to 10 deg."""
    s = np.linspace(0.0, 1.0, n_arc)
    eul = np.vstack([np.zeros((100, 3)), np.column_stack([40 * s, -8 * np.sin(3 * s), 10 * np.sin(2 * s)])])
    r_nb = Rotation.from_euler("ZYX", eul, degrees=True)
    return r_nb.inv().apply(H_N) + B_TRUE + NOISE_T * rng.standard_normal((len(eul), 3))


def test_known_norm_pins_the_hard_iron_down_where_the_linear_step_cannot():
    """Why the core tries it first: 5 s of manoeuvre after the take-off. The linear step's free
    c = |H|^2 - |b|^2 trades against b along the readings' mean direction; knowing |H| removes
    that. Against the core's 0.5 uT start threshold (MAG_START_SIGMA_T): the known-norm fit's
    1-sigma is below it and its error within 4 of its sigma, the linear step's own criterion
    |H| sigma / (spread sqrt(N)) is 7 times above it."""
    from quadsitl.estimation import MAG_START_SIGMA_T

    m = takeoff_then_arc(40, np.random.default_rng(3))
    b, cov, rms = hard_iron_known_norm(m, H_T, NOISE_T)
    sd = np.sqrt(np.diag(cov))
    assert np.max(sd) < MAG_START_SIGMA_T and np.all(np.abs(b - B_TRUE) < 4 * sd), (b - B_TRUE, sd)
    assert rms < NOISE_T * (1 + 4 / math.sqrt(2 * len(m)))  # the core's residual rule
    _, _, spread = hard_iron_least_squares(m)
    assert H_T * NOISE_T / (spread * math.sqrt(len(m))) > 5 * MAG_START_SIGMA_T


def test_known_norm_covariance_on_the_takeoff_geometry():
    """The same covariance check as above on the narrow geometry where the problem is most
    nonlinear (100 level readings and a 3 s arc), 200 noise draws: std within 15 %."""
    rng = np.random.default_rng(21)
    sols, sds = [], []
    for _ in range(200):
        b, cov, _ = hard_iron_known_norm(takeoff_then_arc(24, rng), H_T, NOISE_T)
        sols.append(b)
        sds.append(np.sqrt(np.diag(cov)))
    assert np.all(np.abs(np.std(sols, axis=0) / np.mean(sds, axis=0) - 1.0) < 0.15)


def test_known_norm_cannot_start_on_one_attitude():
    """One attitude: the norm fixes b along the reading's direction only. On the other two the
    covariance has the noise floor |H| / sqrt(N) (the noise turns the readings' directions by
    sigma / |H|, which the linearisation reads as information); with MAG_BUFFER_MAX readings,
    the most the core keeps, that is 1.05 uT, above the 0.5 uT start threshold."""
    from quadsitl.estimation import MAG_BUFFER_MAX, MAG_START_SIGMA_T

    rng = np.random.default_rng(5)
    n = MAG_BUFFER_MAX
    m = Rotation.from_euler("ZYX", [30, 5, -3], degrees=True).inv().apply(H_N) + B_TRUE + NOISE_T * rng.standard_normal((n, 3))
    _, cov, _ = hard_iron_known_norm(m, H_T, NOISE_T)
    ev = np.sort(np.sqrt(np.linalg.eigvalsh(cov)))
    assert ev[0] < 0.01e-6
    assert ev[1] > MAG_START_SIGMA_T and abs(ev[1] / (H_T / math.sqrt(n)) - 1.0) < 0.3, ev


def test_known_norm_bad_input():
    m = cone_readings(10, np.random.default_rng(1))
    for bad in (m[:3], np.vstack([m, [np.nan, 0, 0]])):
        with pytest.raises(ValueError, match="mag_b"):
            hard_iron_known_norm(bad, H_T, NOISE_T)
    for kw in ({"field_norm": 0.0}, {"field_norm": math.inf}, {"noise_std": -1.0}):
        args = {"field_norm": H_T, "noise_std": NOISE_T} | kw
        with pytest.raises(ValueError, match=next(iter(kw))):
            hard_iron_known_norm(m, **args)
    with pytest.raises(ValueError, match="prior_std"):
        hard_iron_known_norm(m, H_T, NOISE_T, prior_std=0.0)
    with pytest.raises(ValueError, match="b0"):
        hard_iron_known_norm(m, H_T, NOISE_T, b0=[np.nan, 0, 0])


def test_a_level_yaw_turn_has_a_mirror_solution_that_the_start_rule_refuses():
    """Readings on a circle (a level yaw turn) lie on two spheres of radius |H|: about the true
    centre and about its mirror image through the circle's plane, 2 |H| cos(90 deg - dip) =
    82 uT away along body z. Gauss-Newton from zero finds the true one; started beyond the
    plane it finds the mirror, which fits as well (residual = noise). known_norm_start, the
    core's rule, refuses either as 'ambiguous': it fits again from the mirror image and finds
    a second solution as good."""
    from estimators.calibration import known_norm_start

    rng = np.random.default_rng(9)
    yaw = np.linspace(0.0, 360.0, 96, endpoint=False)
    r_nb = Rotation.from_euler("ZYX", np.column_stack([yaw, np.zeros(96), np.zeros(96)]), degrees=True)
    m = r_nb.inv().apply(H_N) + B_TRUE + NOISE_T * rng.standard_normal((96, 3))
    b, _, rms = hard_iron_known_norm(m, H_T, NOISE_T)
    assert np.linalg.norm(b - B_TRUE) < 0.1e-6 and rms < 3 * NOISE_T
    mirror = B_TRUE + np.array([0.0, 0.0, 2 * H_T * math.sin(DIP)])
    bm, _, rms_m = hard_iron_known_norm(m, H_T, NOISE_T, b0=mirror + 5e-6)
    assert np.linalg.norm(bm - mirror) < 0.1e-6 and rms_m < 3 * NOISE_T
    assert known_norm_start(m, H_T, NOISE_T, 0.5e-6)[2] == "ambiguous"
    assert known_norm_start(m, H_T, NOISE_T, 0.5e-6, b0=mirror + 5e-6)[2] in ("ambiguous", "implausible")


def test_at_low_dip_the_mirror_is_refused_where_the_norm_rule_alone_would_pass_it():
    """The review's case: dip 20 deg, |H| 35 uT, hard iron (5, -3, -15) uT, a level yaw turn.
    From zero, Gauss-Newton lands on the mirror (24 uT off, |b| < |H|, 1-sigma 0.03 uT, so the
    |b| < |H| rule alone would pass it). On an exact circle it fits as well as the truth and the
    mirror check refuses it ('ambiguous'); with +-0.5 deg of wobble its residual is ~1.6 sigma
    and the residual rule (4 sampling sigmas: 1.22 sigma at N = 160) refuses it first. With the
    vehicle tilting +-20 deg the data choose, and the start is accepted near the truth."""
    from estimators.calibration import known_norm_start

    h, dip, b_true = 35e-6, math.radians(20.0), np.array([5e-6, -3e-6, -15e-6])
    h_n = h * np.array([math.cos(dip), 0.0, math.sin(dip)])
    rng = np.random.default_rng(13)
    n = 160
    eul = np.column_stack([np.linspace(0, 360, n, endpoint=False), rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n)])
    m = Rotation.from_euler("ZYX", eul, degrees=True).inv().apply(h_n) + b_true + NOISE_T * rng.standard_normal((n, 3))
    b, cov, status = known_norm_start(m, h, NOISE_T, 0.5e-6)
    assert status == "residual" and abs(b[2] - b_true[2]) > 20e-6, (status, b - b_true)
    circle = eul.copy()
    circle[:, 1:] = 0.0
    mc = Rotation.from_euler("ZYX", circle, degrees=True).inv().apply(h_n) + b_true + NOISE_T * rng.standard_normal((n, 3))
    assert known_norm_start(mc, h, NOISE_T, 0.5e-6)[2] == "ambiguous"
    eul[:, 1:] = rng.uniform(-20, 20, (n, 2))
    m = Rotation.from_euler("ZYX", eul, degrees=True).inv().apply(h_n) + b_true + NOISE_T * rng.standard_normal((n, 3))
    b, cov, status = known_norm_start(m, h, NOISE_T, 0.5e-6)
    assert status == "ok" and np.all(np.abs(b - b_true) < 4 * np.sqrt(np.diag(cov))), (status, b - b_true)


# ------------------------------------------------------------------ the re-alignment's bias release


def test_release_direction_forgets_one_direction_and_keeps_the_rest():
    """release_direction(P, idx, u, v): u' P' u = v, no correlation of that component with any
    other state, every direction of idx orthogonal to u and every state outside idx as before,
    and P' positive semi-definite."""
    from estimators.common import release_direction

    rng = np.random.default_rng(4)
    a = rng.standard_normal((9, 9))
    P = a @ a.T
    u = np.array([0.2, -0.3, 0.93])
    u /= np.linalg.norm(u)
    idx = slice(3, 6)
    Q = release_direction(P, idx, u, 2.5)
    e = np.zeros(9)
    e[idx] = u
    assert abs(e @ Q @ e - 2.5) < 1e-12
    w = Q @ e - 2.5 * e  # the component's covariance with every state but itself
    assert np.abs(w).max() < 1e-12
    v = np.zeros(9)
    v[idx] = np.cross(u, [1.0, 0.0, 0.0])
    assert abs(v @ Q @ v - v @ P @ v) < 1e-9
    keep = np.r_[0:3, 6:9]
    assert np.array_equal(Q[np.ix_(keep, keep)], P[np.ix_(keep, keep)])
    assert np.linalg.eigvalsh(Q).min() > -1e-12


@pytest.mark.parametrize("name", ["suh", "ferrarese"])
def test_kalman_filters_release_the_body_z_gyro_bias(name):
    """After 30 s at rest, release_vertical_gyro_bias() sets the body-z gyro-bias
    variance back to its start value and its correlations to zero; the state and every other
    entry of P stay."""
    from quadsitl.estimation import ATTITUDE_FILTERS

    f = ATTITUDE_FILTERS[name][1](ATTITUDE_FILTERS[name][0]())
    rng = np.random.default_rng(2)
    for k in range(7500):  # 30 s at 250 Hz, the compass at ~8 Hz
        f.update([0.01, -0.02, 0.03] + 0.003 * rng.standard_normal(3), [0.0, 0.0, -9.80665] + 0.06 * rng.standard_normal(3),
                 [2.3e-5, 0.0, 4.1e-5] if k % 31 == 0 else None, 0.004)
    P0 = f.covariance
    q0, b0 = f.q_nb.copy(), f.gyro_bias_b.copy()
    z = {"suh": 5, "ferrarese": 6}[name]
    start_var = f._P0[z, z]
    assert P0[z, z] < 0.9 * start_var  # it had learnt something to forget
    f.release_vertical_gyro_bias()
    P1 = f.covariance
    assert P1[z, z] == start_var
    assert np.all(np.delete(P1[z], z) == 0.0)
    others = [i for i in range(P1.shape[0]) if i != z]
    assert np.array_equal(P1[np.ix_(others, others)], P0[np.ix_(others, others)])
    assert np.array_equal(f.q_nb, q0) and np.array_equal(f.gyro_bias_b, b0)
    # below the cap: the variance is scale x std^2 (Ferrarese's P is on NOISE_SCALE), and a std
    # below what the filter has changes nothing
    from estimators.ferrarese import NOISE_SCALE

    scale = {"suh": 1.0, "ferrarese": NOISE_SCALE}[name]
    f.release_vertical_gyro_bias(0.001)
    assert np.array_equal(f.covariance, P1)
    f._P = P0.copy()
    std = 0.5 * math.sqrt(start_var / scale)
    f.release_vertical_gyro_bias(std)
    assert f.covariance[z, z] == pytest.approx(scale * std * std, rel=1e-12)


def test_released_var_is_bounded_by_the_start_variance_and_never_lowers():
    from estimators.common import released_var

    assert released_var(1e-8, 1e-4, None, 1.0) == 1e-4
    assert released_var(1e-8, 1e-4, 0.003, 1.0) == pytest.approx(9e-6)
    assert released_var(1e-8, 1e-4, 0.05, 1.0) == 1e-4  # capped at the start
    assert released_var(2e-5, 1e-4, 0.001, 1.0) is None  # not above what it is: nothing to release
    assert released_var(1e-8, 5.0, 0.003, 5e4) == pytest.approx(0.45)  # Ferrarese's scale
    with pytest.raises(ValueError, match="std_rad_s"):
        released_var(1e-8, 1e-4, float("nan"), 1.0)


def test_linear_start_refuses_one_attitude_whatever_the_noise():
    """Readings from one attitude are a cloud of noise; the linear step's free c fits them with a
    sphere of about the noise's radius centred near the reading, |b| ~ |H|. Found on a real PX4
    log at rest (noise 0.7 uT, 7x the configured 0.1): the 1-sigma rule alone passed at N = 216
    with a 48 uT "hard iron" and the start turned every heading ~100 deg. With the noise 7x the
    configured one the 1-sigma is below the start threshold at N = 2000 (what the old rule
    checked), and the start is still refused, as implausible: the implied field norm is tiny."""
    from estimators.calibration import linear_start
    from quadsitl.estimation import MAG_START_SIGMA_T

    rng = np.random.default_rng(21)
    r_nb = Rotation.from_euler("ZYX", [30.0, 5.0, -7.0], degrees=True)
    for noise in (NOISE_T, 7 * NOISE_T):
        for n in (40, 216, 2000):
            m = r_nb.inv().apply(H_N) + B_TRUE + noise * rng.standard_normal((n, 3))
            b, sigma, status = linear_start(m, H_T, NOISE_T, MAG_START_SIGMA_T)
            assert status == "implausible", (noise, n, status)
            if noise > NOISE_T and n == 2000:
                assert sigma < MAG_START_SIGMA_T  # the old rule would have started here


def test_linear_start_on_a_cone_and_with_more_noise_than_configured():
    """A full cone of attitudes (roll/pitch +-20 deg, yaw anywhere) with the configured noise:
    'ok', the hard iron within 0.2 uT (measured 0.02-0.06; its 1-sigma 0.03-0.07). The same
    geometry with 5x the configured noise: 'residual' (the RMS of |m - b| - |H| is 5 sigma, far
    above the rule's sigma (1 + 4 / sqrt(2 N)))."""
    from estimators.calibration import linear_start
    from quadsitl.estimation import MAG_START_SIGMA_T

    rng = np.random.default_rng(5)
    for n in (200, 1000):
        b, sigma, status = linear_start(cone_readings(n, rng), H_T, NOISE_T, MAG_START_SIGMA_T)
        assert status == "ok" and sigma < MAG_START_SIGMA_T
        assert np.max(np.abs(b - B_TRUE)) < 0.2e-6, b - B_TRUE
    # a hard iron larger than the field (86 uT; ArduPilot's COMPASS_OFFS_MAX allows 180) is a
    # hard iron all the same: the fit is as good (the sphere's centre does not care)
    big = np.array([50e-6, -40e-6, 55e-6])
    b, sigma, status = linear_start(cone_readings(400, rng, b=big), H_T, NOISE_T, MAG_START_SIGMA_T)
    assert status == "ok" and np.max(np.abs(b - big)) < 0.2e-6, (status, b - big)
    for n in (200, 1000):
        assert linear_start(cone_readings(n, rng, noise=5 * NOISE_T), H_T, NOISE_T, MAG_START_SIGMA_T)[2] == "residual"
