"""Pre-flight compass calibration: the ground dance (sitl.compass_dance), the hard-iron fit
(quadsitl.compass_cal), the core's start from it (CoreConfig.mag_offsets_t) and the command
(docs/compass_cal.md)."""

from __future__ import annotations

import json
import math
import pickle
import tomllib

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.stats import chi2

from quadsitl import evaluation as ev
from quadsitl.cli import main
from quadsitl.compass_cal import T_PER_MGAUSS, calibrate_readings, calibrate_scenario, read_offsets_toml
from quadsitl.estimation import MAG_PREFLIGHT_SIGMA_T, CoreConfig, EstimatorCore
from quadsitl.frames import quat_to_dcm
from quadsitl.samples import ImuSample, MagSample
from sitl.compass_dance import DOWN_AXES_B, DanceParams, compass_dance, dance_rng
from sitl.scenario import load_scenario

FILTERS = ("dcm", "madgwick", "suh", "ferrarese")


@pytest.fixture(scope="module")
def bias10():
    return load_scenario("thesis-bias10")


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    az = math.pi * (1.0 + math.sqrt(5.0)) * i
    return np.c_[np.cos(az) * np.sin(polar), np.sin(az) * np.sin(polar), np.cos(polar)]


# ------------------------------------------------------------------------------------ the dance


def test_dance_is_deterministic_per_seed(bias10):
    a = compass_dance(bias10)
    b = compass_dance(bias10)
    assert np.array_equal(a.mag_b, b.mag_b) and np.array_equal(a.q_nb, b.q_nb) and np.array_equal(a.t_s, b.t_s)
    c = compass_dance(bias10.replace(seed=bias10.seed + 1))
    assert np.array_equal(a.q_nb, c.q_nb)  # the same motions...
    assert not np.array_equal(a.mag_b, c.mag_b)  # ...other noise
    # 60 s at the HMR3300's 8 Hz, sample k at k / 8 s, as the flight's schedule
    assert a.mag_b.shape == (480, 3) and np.allclose(a.t_s, np.arange(480) / 8.0)
    assert np.allclose(np.linalg.norm(a.q_nb, axis=1), 1.0, atol=1e-12)


def test_dance_holds_each_axis_down_and_covers_the_sphere(bias10):
    d = compass_dance(bias10)
    turn_s = DanceParams().duration_s / len(DOWN_AXES_B)
    down = np.array([0.0, 0.0, 1.0])
    for t, q in zip(d.t_s, d.q_nb):  # during turn i the body direction DOWN_AXES_B[i] points down
        axis = DOWN_AXES_B[int(t // turn_s)]
        assert np.allclose(quat_to_dcm(q) @ (axis / np.linalg.norm(axis)), down, atol=1e-12)
    # Coverage of the true field's body direction u = R' H / |H|.  During a turn about the
    # vertical u runs on a circle of radius 90 deg - dip = 29.3 deg around the body axis held down.
    # The 14 axes (6 faces, 8 corners of the cube) are 54.7 deg apart (face to corner); a direction
    # at angle a < 29.3 from an axis is 29.3 - a from that circle, so the worst is an axis itself,
    # 54.7 - 29.3 = 25.4 deg from its neighbours' circles; a direction farther than 29.3 from
    # every axis is within 35.3 - 29.3 = 6 deg of a circle (35.3 deg: the farthest any direction is
    # from the 14 axes, at the cube's edge midpoints).  The circles are sampled every
    # 360 / 34 = 10.6 deg of turn, at most 5.3 deg x sin(29.3 deg) = 2.6 deg off the curve: 28 deg.
    h_n = bias10.sensors.mag.field_n()
    u = np.array([quat_to_dcm(q).T @ h_n for q in d.q_nb])
    u /= np.linalg.norm(u, axis=1)[:, None]
    grid = _fibonacci_sphere(4000)
    gap_deg = np.degrees(np.arccos(np.clip((grid @ u.T).max(axis=1), -1.0, 1.0)))
    assert gap_deg.max() < 28.0
    # and every octant of the sphere holds readings
    octants = {tuple(np.sign(v) > 0) for v in u}
    assert len(octants) == 8


def test_dance_stream_is_not_a_flight_stream(bias10):
    # the flight's streams are SeedSequence(seed).spawn(6); the dance's entropy is [seed, tag]
    flight = [np.random.default_rng(s).standard_normal(4) for s in np.random.SeedSequence(bias10.seed).spawn(6)]
    dance = dance_rng(bias10.seed).standard_normal(4)
    assert all(not np.allclose(dance, f) for f in flight)


def test_flight_is_byte_identical_with_and_without_the_dance(bias10):
    sc = bias10.replace(duration_s=2.0)
    before = ev.record_flight(sc)
    calibrate_scenario(sc)  # the dance and the fit in between
    after = ev.record_flight(sc)
    assert pickle.dumps(before.frames) == pickle.dumps(after.frames)
    assert all(np.array_equal(before.truth[k], after.truth[k]) for k in before.truth)


# ------------------------------------------------------------------------------------ the fit


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fit_is_within_the_noise_bound_of_the_true_hard_iron(bias10, seed):
    sc = bias10.replace(seed=seed)
    d = compass_dance(sc)
    cal = calibrate_readings(d.mag_b)
    mp = sc.sensors.mag
    sigma = float(mp.noise_std[0])
    m = d.mag_b
    err = np.array(cal.offsets_b) - np.array(mp.hard_iron_b)
    # The linear model |m|^2 = 2 m'b + c has the equation error 2 (R H)'eps + |eps|^2 - E|eps|^2,
    # std 2 |H| sigma (the second term is 1e-4 of the first); least squares on A = [2m, 1] gives
    # Cov(b) = (2 |H| sigma)^2 (A'A)^-1 (the b block), i.e. ~ |H|^2 sigma^2 / (N var_dir(m)) =
    # 3 sigma^2 / N per axis for readings spread over the sphere: 7.9 nT here.  The error's
    # Mahalanobis norm is then chi-square with 3 degrees of freedom: below its 1 - 1e-6 quantile.
    a = np.hstack([2.0 * m, np.ones((len(m), 1))])
    cov = (2.0 * mp.intensity * sigma) ** 2 * np.linalg.inv(a.T @ a)[:3, :3]
    d2 = float(err @ np.linalg.solve(cov, err))
    assert d2 < chi2.ppf(1.0 - 1e-6, 3)
    assert np.all(np.abs(err) < 5.0 * math.sqrt(3.0) * sigma / math.sqrt(len(m)))
    # the fit's own predicted sigma (from its residual, no simulator parameter) agrees with it
    assert np.allclose(cal.sigma_offsets_t, np.sqrt(np.diag(cov)), rtol=0.15)
    # residual: the radial part of isotropic noise has std sigma; its sample RMS over N = 480
    # has relative std 1 / sqrt(2N) = 3.2 %: within 12 % (3.7 of those)
    assert abs(cal.residual_t / sigma - 1.0) < 0.12
    assert abs(cal.field_norm_t / mp.intensity - 1.0) < 5.0 * sigma / math.sqrt(len(m)) / mp.intensity
    assert cal.n_readings == 480
    # ArduPilot's sign: COMPASS_OFS is ADDED to the raw reading, in milligauss
    raw = m[0]
    corrected_ap = raw + np.array(cal.compass_ofs_mgauss) * T_PER_MGAUSS
    assert np.allclose(corrected_ap, raw - np.array(cal.offsets_b), rtol=0, atol=1e-15)


def test_refined_fit_agrees_with_the_linear_one(bias10):
    d = compass_dance(bias10)
    lin = calibrate_readings(d.mag_b)
    ref = calibrate_readings(d.mag_b, refine=True)
    assert ref.method == "lsq+crassidis"
    # both are estimates of one b from the same readings, each with ~8 nT 1-sigma
    assert np.all(np.abs(np.subtract(ref.offsets_b, lin.offsets_b)) < 2.0 * np.array(lin.sigma_offsets_t))


def test_fit_refuses_readings_that_do_not_span(bias10):
    with pytest.raises(ValueError, match="mag_b"):
        calibrate_readings(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="mag_b"):
        calibrate_readings(np.zeros((20, 2)))
    rng = np.random.default_rng(0)
    one_attitude = np.array([20e-6, 1e-6, 40e-6]) + 1e-7 * rng.standard_normal((50, 3))
    with pytest.raises(ValueError, match="span"):
        calibrate_readings(one_attitude)
    # a level yaw turn alone (the body z axis never moves): no spread along z
    psi = np.linspace(0.0, 2.0 * math.pi, 60)
    yaw_only = np.c_[23e-6 * np.cos(psi), 23e-6 * np.sin(psi), np.full(60, 41e-6)] + 1e-7 * rng.standard_normal((60, 3))
    with pytest.raises(ValueError, match="span"):
        calibrate_readings(yaw_only)


# ------------------------------------------------------------------------------------ the core


def test_core_config_validates_mag_offsets():
    assert CoreConfig().mag_offsets_t is None
    assert CoreConfig(mag_offsets_t=[1e-6, 2e-6, 3e-6]).mag_offsets_t == (1e-6, 2e-6, 3e-6)
    for bad in ((1e-6, 2e-6), (1e-6, 2e-6, 3e-6, 0.0), (float("nan"), 0.0, 0.0), (1e-4, 0.0, 0.0),
                (0.0, -2e-4, 0.0), ("a", 0.0, 0.0), (True, 0.0, 0.0), 1e-6):
        with pytest.raises(ValueError, match="mag_offsets_t"):
            CoreConfig(mag_offsets_t=bad)
    for bad in (0.0, -1e-7, 1e-3, float("nan"), "x"):
        with pytest.raises(ValueError, match="mag_offsets_sigma_t"):
            CoreConfig(mag_offsets_sigma_t=bad)


def _feed(core, mags):
    for k, m in enumerate(mags):
        core.process(ImuSample(t_s=k * 0.004, gyro_b=np.zeros(3), accel_b=np.array([0.0, 0.0, -9.80665])),
                     MagSample(t_s=k * 0.004, mag_b=np.asarray(m)))


def test_core_starts_each_calibrator_from_the_offsets():
    off = (10e-6, -5e-6, 15e-6)
    field_b = np.array([22.98e-6, 1.0e-6, 41.1e-6])
    raw = field_b + np.array(off)
    # crassidis: the EKF exists from the first reading, at the offsets, with the stated sigma
    core = EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5, mag_offsets_t=off))
    _feed(core, [raw])
    cal = core.mag_calibrator
    assert cal is not None
    assert np.allclose(cal.bias_b, off, atol=0.5 * MAG_PREFLIGHT_SIGMA_T)
    assert np.all(np.sqrt(np.diag(cal.covariance)[:3]) <= MAG_PREFLIGHT_SIGMA_T * (1 + 1e-9))
    # without offsets: the EKF waits for spread (MAG_START_SAMPLES readings at least)
    core0 = EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5))
    _feed(core0, [raw])
    assert core0.mag_calibrator is None
    # premerlani: the learner starts from them
    core = EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5, mag_calibration="premerlani",
                                    mag_offsets_t=off))
    _feed(core, [raw])
    assert np.allclose(core.mag_calibrator.offsets_b, off, rtol=0, atol=1e-15)
    # none: simply subtracted
    core = EstimatorCore(CoreConfig(attitude=("dcm",), declination_deg=2.5, mag_calibration="none",
                                    mag_offsets_t=off))
    assert np.allclose(core._calibrated_mag(raw), field_b, rtol=0, atol=1e-15)


def test_calibrated_core_heading_in_the_first_seconds(bias10):
    sc = bias10.replace(duration_s=5.0)
    rec = ev.record_flight(sc)
    cal = calibrate_scenario(sc)
    mp = sc.sensors.mag
    true_b = np.array(mp.hard_iron_b)  # test oracle only: the calibration never sees it
    h_n = mp.field_n()
    h_h = math.hypot(h_n[0], h_n[1])  # horizontal field, 23.0 uT
    resid = float(np.linalg.norm(np.array(cal.offsets_b) - true_b))
    # A constant offset error d on the reading turns the horizontal field by at most
    # asin(|d| / H_h) whatever the attitude (|d| bounds its horizontal part): ~0.05 deg for the
    # ~20 nT fit, against asin(|b| / H_h) = 54 deg for bias x10's raw 18.7 uT.
    bound_deg = math.degrees(math.asin(resid / h_h))
    assert bound_deg < 0.1

    # the compass itself (readings levelled with the true attitude): raw vs calibrated heading
    frames = [f for f in rec.frames if f.mag is not None]

    def heading_err(off):
        e = []
        for f in frames:
            m_n = quat_to_dcm(f.truth.q_nb) @ (np.asarray(f.mag.mag_b) - off)
            e.append(math.atan2(m_n[1], m_n[0]) - math.atan2(h_n[1], h_n[0]))
        return np.degrees(np.abs((np.array(e) + math.pi) % (2.0 * math.pi) - math.pi))

    raw_err = heading_err(np.zeros(3))
    cal_err = heading_err(np.array(cal.offsets_b))
    # calibrated: the offset bound plus the noise across the horizontal field, per-reading std
    # sigma / H_h = 0.25 deg; 4.5 sigma over 40 readings (false alarm < 3e-4)
    noise_deg = math.degrees(4.5 * float(mp.noise_std[0]) / h_h)
    assert cal_err.max() < bound_deg + noise_deg
    assert np.sqrt(np.mean(raw_err**2)) > 5.0  # bias x10's raw field is degrees off at this heading

    res = {k: ev.replay(rec, CoreConfig(attitude=FILTERS, mag_offsets_t=off))
           for k, off in (("raw", None), ("cal", cal.offsets_b), ("oracle", tuple(true_b)))}
    mask = (rec.truth["t_s"] >= 0.5) & (rec.truth["t_s"] < 5.0)
    raw_rms_compass = float(np.sqrt(np.mean(raw_err**2)))
    for n in FILTERS:
        yaw = {k: ev.attitude_error_deg(r.q_est[n], r.q_true)[:, 2] for k, r in res.items()}
        # vs a core given the true hard iron: the filters turn a constant compass heading error
        # into their heading with unity gain at steady state; 2x covers a loop's overshoot
        assert np.abs(yaw["cal"] - yaw["oracle"]).max() < 2.0 * bound_deg, n
        # vs the raw field: each filter starts on its compass heading (TRIAD) and follows it, so
        # the raw core carries the compass's error; the calibration removes at least half of it
        rms = {k: float(np.sqrt(np.mean(v[mask] ** 2))) for k, v in yaw.items()}
        assert rms["raw"] - rms["cal"] > 0.5 * raw_rms_compass, (n, rms, raw_rms_compass)


# ------------------------------------------------------------------------------------ the command


def test_command_help_states_units_and_defaults():
    r = CliRunner().invoke(main, ["compass-cal", "--help"])
    assert r.exit_code == 0, r.output
    for word in ("milligauss", "uT", "[default: thesis]", "[default: 60.0", "SUBTRACTED", "ADDED"):
        assert word in r.output, word
    r = CliRunner().invoke(main, ["report", "--help"])
    flat = " ".join(r.output.split())
    assert r.exit_code == 0 and "--compass-cal / --no-compass-cal" in flat and "[default: compass-cal]" in flat


def test_command_runs_and_writes_params(tmp_path, bias10):
    out = tmp_path / "compass.toml"
    r = CliRunner().invoke(main, ["compass-cal", "--scenario", "thesis-bias10", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "COMPASS_OFS_X" in r.output
    cal = calibrate_scenario(bias10)
    assert np.allclose(read_offsets_toml(out), cal.offsets_b, rtol=1e-6, atol=0)
    doc = tomllib.loads(out.read_text())
    # COMPASS_OFS (mG, added) = -b / 1e-7 T
    assert doc["COMPASS_OFS_X"] == pytest.approx(-cal.offsets_b[0] / 1e-7, abs=1e-3)
    assert doc["COMPASS_DIA_X"] == 1.0 and doc["COMPASS_ODI_Z"] == 0.0
    r = CliRunner().invoke(main, ["compass-cal", "--scenario", "thesis", "--seed", "3", "--json", "--duration", "30"])
    assert r.exit_code == 0, r.output
    j = json.loads(r.output)
    assert j["seed"] == 3 and j["n_readings"] == 240 and len(j["offsets_b_t"]) == 3
    r = CliRunner().invoke(main, ["compass-cal", "--scenario", "no-such-scenario"])
    assert r.exit_code != 0


def test_estimator_commands_take_the_offsets_file(tmp_path, bias10):
    """`estimate` / `fly` / `replay --compass-offsets FILE` build the core from the file; a file of
    the wrong kind is a clear error (exit 2), not a traceback."""
    from quadsitl.commands.estimate import build_core_config

    out = tmp_path / "compass.toml"
    assert CliRunner().invoke(main, ["compass-cal", "--scenario", "thesis-bias10", "--out", str(out)]).exit_code == 0
    cfg = build_core_config("dcm", "kalman", "auto", False, (), "flight", 2.0, str(out))
    assert np.allclose(cfg.mag_offsets_t, calibrate_scenario(bias10).offsets_b, rtol=1e-6, atol=0)
    assert cfg.rest_calibration_s == 2.0
    bad = tmp_path / "bad.toml"
    bad.write_text("this is = = not toml\n")
    with pytest.raises(SystemExit) as exc:
        build_core_config("dcm", "kalman", "auto", False, (), "flight", 0.0, str(bad))
    assert exc.value.code == 2
    empty = tmp_path / "empty.toml"
    empty.write_text("[other]\nx = 1\n")
    with pytest.raises(SystemExit) as exc:
        build_core_config("dcm", "kalman", "auto", False, (), "flight", 0.0, str(empty))
    assert exc.value.code == 2


def test_compass_offsets_are_ardupilot_parameters():
    """The ground-station face shows the hard iron in force as COMPASS_OFS_X/Y/Z (mG, added to
    the raw reading, ArduPilot's sign); a PARAM_SET restarts the calibration from it, an
    out-of-range one changes nothing."""
    from protocol.gcs import SetResult
    from quadsitl.estimation import CoreConfig, EstimatorCore
    from quadsitl.nodes.estimate_node import EstimateNode
    from quadsitl.nodes.gcs_bridge import GcsBridge
    from quadsitl.nodes.sim_node import SimNode
    from sitl.simulation import Simulation

    sim = Simulation(load_scenario("thesis-bias10").replace(duration_s=2.0))
    core = EstimatorCore(CoreConfig(attitude=("dcm",), mag_offsets_t=(1e-5, -5e-6, 1.5e-5)))
    bridge = GcsBridge([])
    node = EstimateNode(core, None, face=bridge)
    sn = SimNode(sim)

    def step():
        f = sim.sense()
        node.answer(sn._encode_frame(f)[0])
        bridge.after_frame(node)
        sim.advance(None)

    step()
    table = bridge.face.params
    # b = (10, -5, 15) uT subtracted = COMPASS_OFS (-100, 50, -150) mG added; the table shows the
    # estimate in force, which the first reading has already refined within the EKF's start
    # 1-sigma (0.05 uT = 0.5 mG): 4 sigma = 2 mG
    assert [table[f"COMPASS_OFS_{a}"] for a in "XYZ"] == pytest.approx([-100.0, 50.0, -150.0], abs=2.0)
    assert table.set("COMPASS_OFS_Y", 80.0) == SetResult.ACCEPTED
    # the other axes as shown when the set was made (the table follows the core's estimate
    # since session 12, so read them now, not after the calibration has moved on)
    set_x, set_z = (table[f"COMPASS_OFS_{a}"] * -1e-7 for a in "XZ")
    for _ in range(40):  # 0.16 s: at least one 8 Hz magnetometer reading after the set
        step()
    assert core.config.mag_offsets_t == pytest.approx((set_x, -8e-6, set_z), rel=1e-5)
    assert core.mag_calibrator is not None  # restarted from the new offsets on a reading
    assert np.allclose(core.mag_offsets_b, (1e-5, -8e-6, 1.5e-5), atol=0.2e-6)  # 4 sigma of its 0.05 uT start
    assert table.set("COMPASS_OFS_Z", 5000.0) == SetResult.OUT_OF_RANGE
    step()
    assert core.config.mag_offsets_t[2] == pytest.approx(set_z, rel=1e-5)
