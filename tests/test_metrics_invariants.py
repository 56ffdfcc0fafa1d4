"""The comparison metrics on synthetic inputs whose answers are known in closed form
(quadsitl.evaluation's settling window and RMSEs, quadsitl.broad's RMSE)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quadsitl import broad
from quadsitl import evaluation as ev
from quadsitl.estimation import CoreConfig

DT = 0.25  # exact in binary: the frame times and the settle time compare exactly
N = 12
K0 = 5
T0 = K0 * DT  # the mission start falls exactly on frame K0


def _result(**over) -> ev.FlightResult:
    t = np.arange(N) * DT
    ident = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
    z = np.zeros((N, 3))
    p_true = np.column_stack([10.0 + t, -5.0 + 2 * t, -10.0 + 0 * t])  # far from v_true
    v_true = np.column_stack([1.0 + 0 * t, 2.0 + 0 * t, 0 * t])
    kw = dict(scenario_name="synthetic", seed=0, config=CoreConfig(), mission_start_s=T0, t_s=t,
              q_true=ident, p_true=p_true, v_true=v_true, gyro_bias_true=z, accel_bias_true=z,
              q_est={"f": ident.copy()}, gyro_bias_est={"f": z.copy()}, p_est=p_true.copy(),
              v_est=v_true.copy())
    kw.update(over)
    return ev.FlightResult(**kw)


def _roll_quat(a):
    return np.array([math.cos(a / 2), math.sin(a / 2), 0.0, 0.0])


def test_velocity_rmse_is_against_the_true_velocity():
    r = _result()
    r.v_est = r.v_true + 0.1
    v = ev.velocity_rmse_mps(r)
    for ax in ("north", "east", "down"):
        assert v[ax] == pytest.approx(0.1, abs=1e-12), v


def test_the_frame_at_the_settle_time_is_scored():
    # a 1 m north error on frame K0 only (t = settle time exactly), 100 m before it: the window
    # t >= settle holds N - K0 frames, so the RMSE is 1 / sqrt(N - K0); without frame K0, 0
    r = _result()
    r.p_est = r.p_true.copy()
    r.p_est[:K0, 0] += 100.0
    r.p_est[K0, 0] += 1.0
    assert r.t_s[K0] == r.mission_start_s
    got = ev.position_rmse_m(r, "filter")["north"]
    assert got == pytest.approx(1.0 / math.sqrt(N - K0), rel=1e-12)
    # the same on the attitude metric: 2 deg of roll at frame K0 only
    q = np.tile([1.0, 0.0, 0.0, 0.0], (N, 1))
    q[:K0] = _roll_quat(math.radians(50.0))
    q[K0] = _roll_quat(math.radians(2.0))
    r.q_est = {"f": q}
    assert ev.attitude_rmse_deg(r, "f")["roll"] == pytest.approx(2.0 / math.sqrt(N - K0), rel=1e-9)
    # and an explicit settle time on a frame
    assert ev.position_rmse_m(r, "filter", settle_s=T0)["north"] == pytest.approx(1.0 / math.sqrt(N - K0), rel=1e-12)


def test_gps_alone_is_scored_only_after_the_settle_time():
    # fixes every 0.5 s: those before the settle time (take-off) 50 m off, the later ones 1 m off
    gt = np.arange(0.0, N * DT, 0.5)
    true = np.column_stack([gt, gt, -gt])
    err = np.where(gt[:, None] < T0, 50.0, 1.0) * np.ones((1, 3))
    assert (gt < T0).any() and (gt == 1.5).any()
    r = _result(gps_t_s=gt, gps_true_p_n=true, gps_p_n=true + err)
    g = ev.position_rmse_m(r, "gps")
    for ax in ("north", "east", "down"):
        assert g[ax] == pytest.approx(1.0, abs=1e-12), g
    # a settle time of 0 takes them all: sqrt(mean(e^2)) with 3 of 6 fixes at 50 m
    n_before = int(np.sum(gt < T0))
    all_ = ev.position_rmse_m(r, "gps", settle_s=0.0)["north"]
    assert all_ == pytest.approx(math.sqrt((n_before * 2500.0 + (gt.size - n_before)) / gt.size), rel=1e-12)


def test_broad_rmse_is_a_root_mean_square():
    # two samples rotated 0.1 and 0.3 rad about x from the reference: total (and inclination)
    # errors 0.1, 0.3 rad, heading 0. RMS = sqrt((0.01 + 0.09) / 2) = sqrt(0.05) rad (the mean
    # |error| would be 0.2 rad: 11.46 deg vs 12.81 deg)
    q_est = np.array([_roll_quat(0.1), _roll_quat(0.3)])
    q_ref = np.tile([1.0, 0.0, 0.0, 0.0], (2, 1))
    out = broad.rmse_deg(q_est, q_ref, np.array([True, True]))
    assert out["total_rmse_deg"] == pytest.approx(math.degrees(math.sqrt(0.05)), rel=1e-9)
    assert out["inclination_rmse_deg"] == pytest.approx(math.degrees(math.sqrt(0.05)), rel=1e-9)
    assert out["heading_rmse_deg"] == pytest.approx(0.0, abs=1e-9)
    # samples outside the movement mask are not scored
    out1 = broad.rmse_deg(q_est, q_ref, np.array([False, True]))
    assert out1["total_rmse_deg"] == pytest.approx(math.degrees(0.3), rel=1e-9)
