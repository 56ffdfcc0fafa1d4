"""ArduPilot's own DCM on real logs: the DcmParams options that follow AP_AHRS_DCM's code paths
(``yaw_gain_accel``, ``accel_yaw``, ``accel_average_s``), which logged attitude is ArduPilot's DCM,
and replay's comparison of our DCM set up as the autopilot's with it (docs/replay.md, "ArduPilot's
own DCM")."""

from __future__ import annotations

import math

import numpy as np
import pytest

from estimators import dcm
from protocol.logsource import autopilot_dcm_kind, open_log
from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.frames import GRAVITY, quat_from_euler, quat_to_euler
from quadsitl.replay import replay
from quadsitl.samples import ImuSample, MagSample

from helpers_data import real_log as _real


def _heading_correction(p, accel_b, yaw_err_deg=10.0):
    # one step of a level filter whose heading is yaw_err_deg off a compass reading due north
    q = quat_from_euler(0.0, 0.0, math.radians(yaw_err_deg))
    s = dcm.dcm_initial_state(tuple(q))
    mag = (math.cos(math.radians(60.0)), 0.0, math.sin(math.radians(60.0)))
    new, _ = dcm.dcm_step(p, s, (0.0, 0.0, 0.0), accel_b, mag, 0.004, None)
    return np.linalg.norm(new.omega_yaw_P)


def test_yaw_gain_follows_ardupilots_law():
    # AP_AHRS_DCM::_yaw_gain(): 0.2 (4.5 - |a_xy|) for |a_xy| <= 4 m/s^2 of horizontal
    # earth-frame specific force, 0.1 above; the heading P term scales with it
    base = dcm.DcmParams(mag_declination_rad=0.0)
    on = dcm.DcmParams(mag_declination_rad=0.0, yaw_gain_accel=True)
    for a_xy, gain in ((0.0, 0.9), (2.0, 0.5), (4.0, 0.1), (6.0, 0.1)):
        f = (a_xy, 0.0, -GRAVITY)  # level: body x is north, so |a_xy| is the body-x reading
        assert _heading_correction(on, f) == pytest.approx(gain * _heading_correction(base, f), rel=1e-12)


def test_accel_yaw_factor_modes():
    # the weight of the earth-z part of a GPS-referenced accelerometer error: ArduPilot's
    # sin|roll| with a compass, whole without ('ardupilot'); sin|roll| always ('sin_roll')
    # roll = atan2(R21, R22): a 30 deg roll (no pitch) gives R21 = sin 30, R22 = cos 30
    r21, r22 = math.sin(math.radians(30.0)), math.cos(math.radians(30.0))
    for mode, known, want in (("none", True, 0.0), ("none", False, 0.0), ("ardupilot", True, 0.5),
                              ("ardupilot", False, 1.0), ("sin_roll", True, 0.5), ("sin_roll", False, 0.5)):
        p = dcm.DcmParams(accel_yaw=mode)
        assert dcm._accel_yaw_factor(p, 0.0, r21, r22, known) == pytest.approx(want, abs=1e-15)
    with pytest.raises(ValueError, match="accel_yaw"):
        dcm.DcmParams(accel_yaw="yes")


def _circling(yaw_deg, seconds, dt=0.004, a=4.0, period=10.0):
    # a multirotor at a constant heading whose acceleration turns in the horizontal plane (4
    # m/s^2, 10 s period): thrust along body z, so the body z axis lies along -(a_n - g_n) and
    # the vehicle tilts ~22 deg toward its acceleration; exact readings (synth_imu), no
    # compass; the GPS acceleration every 0.2 s as the core forms it (velocity difference over
    # the interval)
    from scipy.spatial.transform import Rotation

    from helpers_attitude import synth_imu

    w = 2.0 * math.pi / period
    n = int(round(seconds / dt))
    t = np.arange(n) * dt
    a_n = a * np.stack([np.cos(w * t), np.sin(w * t), np.zeros(n)], axis=1)
    z_b = -(a_n - np.array([0.0, 0.0, GRAVITY]))
    z_b /= np.linalg.norm(z_b, axis=1)[:, None]
    x_c = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg)), 0.0])
    y_b = np.cross(z_b, x_c)
    y_b /= np.linalg.norm(y_b, axis=1)[:, None]
    x_b = np.cross(y_b, z_b)
    xyzw = Rotation.from_matrix(np.stack([x_b, y_b, z_b], axis=2)).as_quat()
    q = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    imu = synth_imu(t, q, a_n=a_n)

    def v(tt):
        return (a / w) * np.array([math.sin(w * tt), -math.cos(w * tt), 0.0])

    ref = [(v(tt) - v(tt - 0.2)) / 0.2 if k % 50 == 49 else None for k, tt in enumerate(t)]
    return q, imu, ref


@pytest.mark.parametrize("mode", ["ardupilot", "none"])
def test_without_a_compass_the_gps_acceleration_turns_the_heading_only_in_ardupilot_mode(mode):
    # GIVEN no compass (the filter aligns its tilt at heading 0, unknown) on a vehicle heading
    # 30 deg whose acceleration turns: ArduPilot fuses the GPS acceleration through the heading
    # it has, and the error's earth-z part turns it (AP_AHRS_DCM::drift_correction: not zeroed
    # without use_compass()). That part is |m_h| |e_h| sin(heading error) of the two unit
    # specific forces, so the heading loop's gain is kp (|a_h| / |f|)^2 = 0.2 x (4 / 10.6)^2 =
    # 0.028 1/s, a 35 s time constant: after 150 s e^-4.2 of 30 deg = 0.4 deg is left of the
    # start. Measured besides: the correction held over each 0.2 s GPS interval lags an error
    # turning with a 10 s period, the integrator learns a spurious 0.8 mrad/s vertical rate from
    # it, and the heading settles 1.6 deg off (1.94 deg at 150 s, 1.6 from 200 s on); bound 3 deg
    q, imu, ref = _circling(30.0, 150.0)
    p = dcm.DcmParams.ardupilot(accel_yaw=mode, mag_declination_rad=0.0)
    filt = dcm.DcmFilter(p)
    for k in range(len(ref)):
        filt.update(imu.gyro_b[k], imu.accel_b[k], None, imu.dt[k], ref[k])
    err = math.degrees(abs(math.remainder(quat_to_euler(filt.q_nb)[2] - quat_to_euler(q[-1])[2], 2 * math.pi)))
    if mode == "ardupilot":
        assert err < 3.0
    else:
        # the common policy: no GPS acceleration while the heading is unknown, and the
        # accelerometer alone pulls the tilt toward level: the heading wanders (102 deg off measured)
        assert err > 20.0


def test_accelerometer_average_without_gps_holds_the_correction_between_averages():
    # accel_average_s 0.2: without a GPS the tilt correction is computed every 0.2 s on the
    # averaged specific force and held in between (ArduPilot: _ra_deltat >= 0.2 s)
    p = dcm.DcmParams(accel_average_s=0.2, mag_declination_rad=0.0)
    filt = dcm.DcmFilter(p, q0=quat_from_euler(math.radians(5.0), 0.0, 0.0))
    seen = []
    for _ in range(150):
        filt.update((0.0, 0.0, 0.0), (0.0, 0.0, -GRAVITY), None, 0.004)
        seen.append(filt.state.omega_P)
    changes = [k + 1 for k, (a, b) in enumerate(zip(seen, seen[1:])) if a != b]
    # 150 samples of 4 ms: a new correction on the 50th, 100th and 150th (0.2, 0.4, 0.6 s), held between
    assert changes == [49, 99, 149] and seen[0] == (0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="batch_runs"):
        dcm.batch_runs(p, np.zeros((1, 2, 3)), np.tile([0.0, 0.0, -GRAVITY], (1, 2, 1)), None, np.full(2, 0.004))


def test_which_logged_attitude_is_ardupilots_dcm():
    # the rule (checked on the logs, docs/replay.md): ATT when the EKF was off, else AHR2 / AHRS2
    kinds = {"reference", "reference2"}
    assert autopilot_dcm_kind({"AHRS_EKF_USE": 0.0}, kinds) == "reference"
    assert autopilot_dcm_kind({"AHRS_EKF_TYPE": 0.0}, kinds) == "reference"
    assert autopilot_dcm_kind({"AHRS_EKF_TYPE": 3.0}, kinds) == "reference2"
    assert autopilot_dcm_kind({}, kinds) == "reference2"  # Copter 3.3: the EKF always primary
    assert autopilot_dcm_kind({}, {"reference"}) is None
    assert autopilot_dcm_kind({"AHRS_EKF_USE": 0.0}, {"reference2"}) is None


def test_our_dcm_set_up_as_ardupilots_follows_it_on_the_compassless_erle_copter():
    # erle_pxf_Loiter_RTL: ArduCopter 3.3 with AHRS_EKF_USE 0, so ATT is its DCM (kp 0.1,
    # kp_yaw 0.1, GPS on, COMPASS_USE 1 with a compass reading zero). Bounds: roll and pitch
    # within 1.0 deg RMS, under the 1.43 / 2.01 deg the same filter scores against it with the
    # thesis's gains (kp 0.2), so taking the log's settings is what the test checks; yaw within
    # 3 deg over 220 s from the seeded heading, where a gyro-only heading drifts away (our main
    # run, unseeded, is 83 deg off). Measured: 0.84 / 0.81 / 1.78 deg (session 10).
    res = replay(_real("erle_pxf_Loiter_RTL.bin"), CoreConfig(attitude=("dcm",)))
    ap = res.autopilot_dcm
    assert ap["reference"] == "ATT" and ap["settings"]["kp"] == pytest.approx(0.1, rel=1e-6)
    assert ap["settings"]["accel_yaw"] == "sin_roll" and ap["compared_samples"] > 10000
    v = ap["attitude_rmse_deg"]
    assert v["roll"] < 1.0 and v["pitch"] < 1.0 and v["yaw"] < 3.0
    main = ap["main_dcm_rmse_deg"]
    assert main["roll"] > v["roll"] and main["pitch"] > v["pitch"]


def test_our_dcm_set_up_as_ardupilots_is_closer_to_its_dcm_than_to_its_ekf_settings_on_log171():
    # dronekit_la_log171: Copter 3.3-dev with the EKF primary, so AHR2 is its DCM (kp 0.1).
    # Our DCM set up as it must be closer to it than our thesis-gain DCM (2.72 / 3.16 deg
    # measured) by at least half on roll and pitch: 50 Hz point samples against ArduPilot's
    # 400 Hz delta angles leave the rest. Yaw: ArduPilot turned to COMPASS_DEC (0) until it set
    # its home (49.8 s into the log) and to its automatic declination (12.4 deg) only then, at
    # its heading gain; with the IGRF declination from the first fix (33.6 s) the heading was
    # 12.8 deg RMS off over 30-50 s and 5.36 over the window (session 9). The 2.5 deg bound is
    # half of that. Measured: 1.49 / 1.09 / 1.45 deg.
    res = replay(_real("dronekit_la_log171.bin"), CoreConfig(attitude=("dcm",)), until_s=215.0)
    ap = res.autopilot_dcm
    assert ap["reference"] == "AHR2"
    v, main = ap["attitude_rmse_deg"], ap["main_dcm_rmse_deg"]
    assert v["roll"] < 0.6 * main["roll"] and v["pitch"] < 0.5 * main["pitch"]
    assert v["yaw"] < 2.5
    st = ap["settings"]
    # autodec = (boot-clock time, deg): home set at 61.285 s after boot, i.e. 49.8 s after the
    # log's first IMU sample at 11.46 s (EV 25 in the log); the note below counts from the log
    assert st["declination_deg"] == 0.0 and st["autodec"][0] == pytest.approx(61.285, abs=0.05)
    assert st["autodec"][1] == pytest.approx(12.4, abs=0.2) and st["loop_hz"] == 400.0
    # and the main comparison says that the autopilot's heading changed reference at home
    assert any("until it set its home (49.8 s into the log)" in n for n in res.notes), res.notes
    assert res.autopilot_dcm is not None
    assert replay(_real("dronekit_la_log171.bin"), CoreConfig(attitude=("dcm",)), until_s=40.0,
                  autopilot_dcm=False).autopilot_dcm is None


def test_the_logs_say_when_home_was_set():
    # ArduPilot sets its automatic declination when it sets its home (docs/replay.md). log171:
    # DataFlash EV 25 (SET_HOME) between the 3D fix (EV 8, 33.6 s into the log) and arming
    # (EV 10, 61.1 s); a tlog: the first HOME_POSITION the vehicle sent; none in a log without
    # the event
    s = open_log(_real("dronekit_la_log171.bin"))
    t0 = next(e.t_s for e in s.events if e.kind == "imu")
    assert s.home_s - t0 == pytest.approx(49.8, abs=0.1)
    assert open_log(_real("ardusub_small.tlog")).home_s is not None
    assert open_log(_real("ardusub_small.BIN")).home_s is None


def _static_frames(t0, n, yaw_deg=0.0, dip_deg=60.0, dt=0.004, mag_every=10):
    # a level vehicle at rest, heading yaw_deg from magnetic north; the field in body axes
    y, d = math.radians(yaw_deg), math.radians(dip_deg)
    mag = 50e-6 * np.array([math.cos(d) * math.cos(y), -math.cos(d) * math.sin(y), math.sin(d)])
    for k in range(n):
        t = t0 + k * dt
        yield ImuSample(t, np.zeros(3), np.array([0.0, 0.0, -GRAVITY])), (MagSample(t, mag) if k % mag_every == 0 else None)


def test_a_declination_change_keeps_the_output_and_the_compass_then_turns_it():
    # EstimatorCore.set_declination: the filters' headings turn the other way, so no output jumps
    # (ArduPilot's DCM attitude is in the true frame: only its earth-field reference changes);
    # the compass then brings the heading to the new declination at the filter's gains: DCM's
    # heading PI loop (kp_yaw 0.2, ki_yaw 0.01: e'' + 0.2 e' + 0.01 e = 0, critically damped at
    # 0.1 /s) leaves e(t) = E (1 - 0.1 t) exp(-0.1 t) of a step E, at 60 s an overshoot of
    # 5 exp(-6) E = 0.12 deg of the 10 deg change; bound 0.15.
    # "No jump": the frame after the change moves no heading by more than one 4 ms step of the
    # fastest correction, Madgwick's at most 2 beta dt = 0.019 deg (beta 0.041 rad/s), against
    # the 10 deg a jump would be
    cfg = CoreConfig(attitude=("dcm", "madgwick", "suh", "ferrarese"), declination_deg=0.0, mag_calibration="none",
                     rest_calibration_s=0.0)
    core = EstimatorCore(cfg)
    out = None
    for imu, mag in _static_frames(0.0, 5000):
        out = core.process(imu, mag)
    before = {k: quat_to_euler(np.asarray(q))[2] for k, q in out.attitude.items()}
    core.set_declination(math.radians(10.0), "test")
    assert core.declination_source == "test"
    frames = _static_frames(20.0, 15000)
    imu, mag = next(frames)
    out = core.process(imu, None)
    for k, q in out.attitude.items():
        assert math.degrees(abs(quat_to_euler(np.asarray(q))[2] - before[k])) < 0.019, k
    for imu, mag in frames:
        out = core.process(imu, mag)
    assert math.degrees(quat_to_euler(np.asarray(out.attitude["dcm"]))[2]) == pytest.approx(10.0, abs=0.15)
    with pytest.raises(ValueError, match="finite"):
        core.set_declination(float("nan"), "test")


def test_a_late_log_gets_the_drift_ardupilots_integrator_had_learnt():
    # ardusub_small.BIN begins 265 s after boot, the vehicle at rest: ArduPilot's DCM integrator
    # holds the gyro drift by then, ours would start without it (without the 2 s rest mean:
    # 1.74 / 1.34 / 5.96 deg, the roll / pitch means -1.7 / -1.3, i.e. an unlearnt 0.006 rad/s
    # against kp 0.2). With it, and with ArduPilot's declination (COMPASS_DEC 15.0 deg: no GPS,
    # so no automatic one), bounds 0.5 / 0.5 / 1.5 deg sit under those. Measured 0.17 / 0.11 / 0.88.
    res = replay(_real("ardusub_small.BIN"), CoreConfig(attitude=("dcm",)), skip_s=5.0)
    ap = res.autopilot_dcm
    st = ap["settings"]
    assert st["rest_calibration_s"] == 2.0 and st["log_start_boot_s"] > 60.0
    assert st["declination_deg"] == pytest.approx(15.0, abs=1e-4) and st["autodec"] is None
    assert st["loop_hz"] == 200.0  # SCHED_LOOP_RATE as logged
    v = ap["attitude_rmse_deg"]
    assert v["roll"] < 0.5 and v["pitch"] < 0.5 and v["yaw"] < 1.5
    # the main run too turns by the log's declination when there is no fix, not the 2.5 deg
    # fallback, which put 12.2 deg on its heading against ATT; with the CLI's 2 s gyro mean at
    # rest (the drift, above) measured 0.91 deg
    assert res.declination_source == "COMPASS_DEC"
    main = replay(_real("ardusub_small.BIN"), CoreConfig(attitude=("dcm",), rest_calibration_s=2.0), skip_s=5.0,
                  autopilot_dcm=False)
    assert main.attitude_rmse_deg["dcm"]["yaw"] < 1.5
