"""The pre-flight soft-iron fit (estimators.calibration.ellipsoid_fit, `compass-cal --soft-iron`)
and the core's use of it (CoreConfig.mag_soft_iron_m); docs/compass_cal.md, "Soft iron"."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation

from estimators.calibration import ellipsoid_fit
from quadsitl import evaluation as ev
from quadsitl.cli import main
from quadsitl.compass_cal import calibrate_scenario, check_soft_iron, params_toml, read_calibration_toml
from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.samples import ImuSample, MagSample
from sitl.scenario import load_scenario

D_IRIS = np.array([[0.02, 0.005, -0.003], [0.005, -0.015, 0.004], [-0.003, 0.004, 0.01]])  # the iris preset's
UT = 1e-6


def _readings(n, D, b, noise, seed):
    """Eq. 3.33 readings B = (I + D)^-1 (R H + b + eps) at n uniformly random attitudes."""
    rng = np.random.default_rng(seed)
    H = np.array([22.9, 1.0, 41.1]) * UT
    R = Rotation.random(n, random_state=seed).as_matrix()
    x = np.einsum("kji,j->ki", R, H) + b + rng.normal(0.0, noise, (n, 3))
    return np.linalg.solve(np.eye(3) + D, x.T).T, float(np.linalg.norm(H))


def test_ellipsoid_fit_recovers_the_soft_and_hard_iron():
    # GIVEN 600 readings over the sphere with the iris preset's soft iron, a 19 uT hard iron and
    # 0.1 uT of noise. THEN the fit returns, with M normalised to det 1 (the overall scale is the
    # field's): M = (I + D) / det(I + D)^(1/3) to 1e-3 (the noise over the field, 2e-3, over
    # sqrt(N / 9 unknowns) ~ 8: 3e-4, with a 3x margin); the centre (I + D)^-1 b within 5 of
    # the fit's own propagated 1-sigma on every axis, that sigma near the hard-iron fit's
    # sqrt(3) sigma / sqrt(N) = 7 nT (within a factor 2); the radius |H| / det^(1/3) to 0.1 %;
    # and a residual of the radial noise, 0.1 uT to 10 %.
    b = np.array([10.0, -5.0, 15.0]) * UT
    m, h = _readings(600, D_IRIS, b, 0.1 * UT, 1)
    c, M, r, sigma_c = ellipsoid_fit(m)
    g = np.linalg.det(np.eye(3) + D_IRIS) ** (1 / 3)
    assert np.abs(M - (np.eye(3) + D_IRIS) / g).max() < 1e-3
    assert np.linalg.det(M) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(M, M.T, atol=1e-15)
    assert np.all(np.abs(c - np.linalg.solve(np.eye(3) + D_IRIS, b)) < 5 * sigma_c)
    assert np.all((sigma_c > 3.5e-9) & (sigma_c < 14e-9)), sigma_c
    assert r == pytest.approx(h / g, rel=1e-3)
    res = np.sqrt(np.mean((np.linalg.norm((m - c) @ M.T, axis=1) - r) ** 2))
    assert res == pytest.approx(0.1 * UT, rel=0.1)


def test_soft_iron_fit_refuses_readings_on_part_of_the_sphere():
    # a hemisphere of attitudes: the algebraic fit is biased far beyond its sigma there, so the
    # calibration refuses it rather than write a plausible-looking wrong M
    from quadsitl.compass_cal import calibrate_readings

    H = np.array([22.9, 1.0, 41.1]) * UT
    R = Rotation.random(20000, random_state=5).as_matrix()
    x = np.einsum("kji,j->ki", R, H)
    x = x[x[:, 2] > 0.0][:3000]
    m = np.linalg.solve(np.eye(3) + D_IRIS, (x + np.random.default_rng(5).normal(0, 0.3 * UT, x.shape)).T).T
    with pytest.raises(ValueError, match="too little of the sphere"):
        calibrate_readings(m, soft_iron=True)
    assert calibrate_readings(m).method == "lsq"  # the hard iron alone is still fitted


def test_ellipsoid_fit_refuses_readings_that_are_not_on_an_ellipsoid():
    # one attitude's readings (a point cloud of noise) and a level yaw turn (a circle) do not
    # determine an ellipsoid
    rng = np.random.default_rng(3)
    point = np.array([20e-6, 5e-6, 40e-6]) + rng.normal(0, 1e-7, (200, 3))
    a = np.linspace(0, 2 * np.pi, 200)
    circle = np.c_[23e-6 * np.cos(a), 23e-6 * np.sin(a), np.full(200, 41e-6)] + rng.normal(0, 1e-7, (200, 3))
    for m in (point, circle):
        with pytest.raises(ValueError, match="ellipsoid"):
            ellipsoid_fit(m)


@pytest.fixture(scope="module")
def iris():
    return load_scenario("iris")


@pytest.fixture(scope="module")
def iris_cal(iris):
    return calibrate_scenario(iris, soft_iron=True), calibrate_scenario(iris)


def test_iris_dance_fits_its_soft_iron_and_the_residual_falls_to_the_noise(iris, iris_cal):
    # GIVEN the iris vehicle's 60 s dance (soft iron up to 2 %, 0.3 uT noise at 50 Hz).
    # THEN the ellipsoid fit's M is the preset's (I + D) / det^(1/3) to 2e-3 and its residual
    # is the noise (0.3 uT to 10 %), where the hard-iron-only fit leaves 1.5x the noise.
    soft, hard = iris_cal
    g = np.linalg.det(np.eye(3) + D_IRIS) ** (1 / 3)
    assert np.abs(np.array(soft.soft_iron_m) - (np.eye(3) + D_IRIS) / g).max() < 2e-3
    noise = iris.sensors.mag.noise_std[0]
    assert soft.residual_t == pytest.approx(noise, rel=0.1)
    assert hard.residual_t > 1.5 * noise
    assert soft.method == "ellipsoid" and hard.soft_iron_m is None


def test_soft_iron_round_trips_through_the_params_file(tmp_path, iris_cal):
    # our file, and a file with ArduPilot's COMPASS_* names only, give back the same M and b
    soft, _ = iris_cal
    f = tmp_path / "cal.toml"
    f.write_text(params_toml(soft))
    off, M = read_calibration_toml(f)
    np.testing.assert_allclose(off, soft.offsets_b, rtol=1e-6)
    np.testing.assert_allclose(M, soft.soft_iron_m, atol=1e-9)
    ap = tmp_path / "ap.toml"
    ap.write_text("\n".join(f"{k} = {v!r}" for k, v in soft.ardupilot_params().items()) + "\n")
    off2, M2 = read_calibration_toml(ap)
    np.testing.assert_allclose(off2, soft.offsets_b, rtol=1e-9)
    np.testing.assert_allclose(M2, soft.soft_iron_m, atol=1e-12)
    partial = tmp_path / "partial.toml"
    partial.write_text("COMPASS_OFS_X = 1.0\nCOMPASS_OFS_Y = 2.0\nCOMPASS_OFS_Z = 3.0\nCOMPASS_DIA_X = 1.01\n")
    with pytest.raises(ValueError, match="all six"):
        read_calibration_toml(partial)
    unit = tmp_path / "unit.toml"
    unit.write_text("COMPASS_OFS_X = 1.0\nCOMPASS_OFS_Y = 2.0\nCOMPASS_OFS_Z = 3.0\n"
                    + "".join(f"COMPASS_DIA_{a} = 1.0\nCOMPASS_ODI_{a} = 0.0\n" for a in "XYZ"))
    assert read_calibration_toml(unit)[1] is None
    bad = tmp_path / "bad.toml"
    bad.write_text(ap.read_text().replace("COMPASS_DIA_X = ", "COMPASS_DIA_X = 3.0 #"))
    with pytest.raises(ValueError, match="eigenvalues"):
        read_calibration_toml(bad)


def test_core_config_validates_the_soft_iron():
    M = ((1.01, 0.005, 0.0), (0.005, 0.99, 0.0), (0.0, 0.0, 1.0))
    CoreConfig(mag_offsets_t=(1e-6, 0.0, 0.0), mag_soft_iron_m=M)
    with pytest.raises(ValueError, match="needs mag_offsets_t"):
        CoreConfig(mag_soft_iron_m=M)
    with pytest.raises(ValueError, match="premerlani"):
        CoreConfig(mag_offsets_t=(1e-6, 0.0, 0.0), mag_soft_iron_m=M, mag_calibration="premerlani")
    with pytest.raises(ValueError, match="symmetric"):
        CoreConfig(mag_offsets_t=(1e-6, 0.0, 0.0), mag_soft_iron_m=((1.0, 0.1, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    with pytest.raises(ValueError, match="3x3"):
        check_soft_iron([[1.0, 0.0], [0.0, 1.0]])


def test_core_applies_m_to_the_offset_reading():
    # 'none': the filters see M (m - b) exactly; 'crassidis': its EKF starts at D = M - I and
    # b_ekf = M b, so its first corrected reading is the same M (m - b)
    M = np.array([[1.01, 0.005, -0.002], [0.005, 0.985, 0.003], [-0.002, 0.003, 1.005]])
    off = np.array([3e-6, -2e-6, 5e-6])
    m = np.array([25e-6, 2e-6, 40e-6])
    imu = ImuSample(t_s=0.004, gyro_b=np.zeros(3), accel_b=np.array([0.0, 0.0, -9.80665]))
    for kind in ("none", "crassidis"):
        core = EstimatorCore(CoreConfig(attitude=("dcm",), mag_calibration=kind, mag_offsets_t=tuple(off),
                                        mag_soft_iron_m=tuple(map(tuple, M)), declination_deg=2.5))
        if kind == "none":
            np.testing.assert_allclose(core._calibrated_mag(m), M @ (m - off), rtol=0, atol=1e-15)
            continue
        core.process(imu, MagSample(t_s=0.004, mag_b=m), None, None)  # builds the EKF on the first reading
        cal = core.mag_calibrator
        # its start, before any reading could move it (the first is gated out here: |M (m - off)|
        # is 41.8 uT against the 47.1 uT it expects), and the offsets a ground station sees
        np.testing.assert_allclose(cal.soft_iron_D, M - np.eye(3), atol=1e-12)
        np.testing.assert_allclose(cal.bias_b, M @ off, rtol=1e-12)
        np.testing.assert_allclose(cal.correct(m), M @ (m - off), rtol=0, atol=1e-15)
        np.testing.assert_allclose(core.mag_offsets_b, off, rtol=1e-12)


def test_iris_heading_is_better_with_the_soft_iron_calibrated(iris, iris_cal):
    # GIVEN a 40 s iris flight (controller on the truth) and the same core (defaults) started
    # from each pre-flight fit. The hard-iron-only fit leaves the 2 % soft iron: a heading error
    # of up to asin(0.02) ~ 1.1 deg that changes with the attitude, which the in-flight
    # calibrator (D held) cannot remove, and which is as large as these filters' whole yaw error
    # (1-1.8 deg). THEN with the soft iron DCM's, Madgwick's and Ferrarese's yaw RMSE are lower
    # by more than a fifth (measured 1.76 -> 1.15, 1.09 -> 0.78, 1.12 -> 0.54 deg). Suh is not
    # asserted: 0.50 -> 0.49 here, and on 120 s 2.85 -> 3.06 with its defaults (1.31 -> 0.52 with
    # the flight tuning in `fly`); its iris yaw is carried by something else, not pinned down.
    soft, hard = iris_cal
    rec = ev.record_flight(iris.replace(duration_s=40.0))
    names = ("dcm", "madgwick", "ferrarese")
    out = {}
    for label, cal in (("soft", soft), ("hard", hard)):
        cfg = CoreConfig(attitude=names, mag_offsets_t=cal.offsets_b, mag_soft_iron_m=cal.soft_iron_m)
        res = ev.replay(pickle.loads(pickle.dumps(rec)), cfg)
        out[label] = {k: ev.attitude_rmse_deg(res, k)["yaw"] for k in names}
    for k in names:
        assert out["soft"][k] < 0.8 * out["hard"][k], out


def test_compass_cal_command_fits_the_soft_iron_on_request(tmp_path):
    r = CliRunner().invoke(main, ["compass-cal", "--scenario", "iris", "--soft-iron", "--duration", "20",
                                  "--out", str(tmp_path / "c.toml")])
    assert r.exit_code == 0, r.output
    assert "ellipsoid" in r.output and "COMPASS_DIA_X 1.01" in r.output
    off, M = read_calibration_toml(tmp_path / "c.toml")
    assert M is not None and math.isclose(np.linalg.det(M), 1.0, abs_tol=1e-6)
