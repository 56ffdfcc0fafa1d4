"""GPS latency: the simulator's receiver that outputs old solutions (``[sensors.gps]
latency_s``) and the position filters told about it (``gps_delay_s``, ``--gps-delay``).
docs/sensors.md "Latency", docs/position_and_calibration.md "GPS latency"."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from estimators.position_ardupilot import Params as APParams
from estimators.position_ardupilot import PositionArduPilot
from estimators.position_kalman import Params, PositionKalman
from quadsitl import frames as F
from quadsitl.frames import geodetic_to_ned, isa_pressure, ned_to_geodetic
from quadsitl.samples import BaroSample, GpsFix, TruthState
from sitl.sensors.gps import Gps, GpsParams

ORIGIN = (44.22, 12.04, 30.0)
SEED = 20261213


def _truth(t, a=(0.8, -0.5, 0.1)):
    """Constant acceleration from rest at the origin: p = a t^2 / 2, v = a t."""
    a = np.asarray(a)
    return TruthState(t_s=t, p_n=0.5 * a * t * t, v_n=a * t, a_n=a, q_nb=np.array([1.0, 0, 0, 0]),
                      omega_b=np.zeros(3))


@pytest.mark.parametrize("bad", [-0.1, 2.5, math.nan])
def test_latency_refuses_values_outside_0_to_2_s(bad):
    with pytest.raises(ValueError, match="latency_s"):
        GpsParams(latency_s=bad)


LATENCY = 0.302  # s: 75.5 frames, so that every epoch falls between two frames


@pytest.mark.parametrize("latency, w", [(LATENCY, 0.5), (0.301, 0.75)], ids=["half-frame", "quarter-frame"])
def test_a_late_fix_describes_the_truth_of_its_epoch_with_the_same_errors(latency, w):
    # GIVEN the same seed with and without a latency, 250 Hz frames of a constantly accelerating
    # vehicle. The epoch t - latency lies at fraction w of a frame after the frame before it:
    # half-way for 0.302 s (75.5 frames), 3/4 for 0.301 s (75.25 frames; half-way, a weight and
    # its mirror image 1 - w coincide, so only this case sees which side the weight is taken
    # from). THEN every fix of the late receiver is the truth at t - latency plus exactly the
    # errors the prompt receiver adds at t (the draws are per epoch, so the streams stay
    # aligned): position to |a| / 2 w (1 - w) dt^2 per axis (linear interpolation of a parabola
    # at w: |a| dt^2 / 8 = 1.6e-6 m half-way, 3/32 |a| dt^2 at w = 3/4; plus 1e-7 for the
    # geodetic round trip; the mirror weight would be off by (1 - 2w) |v| dt, millimetres),
    # velocity to 1e-12 m/s (linear in t: the interpolation is exact); utc_s is the epoch's; the
    # fixes come on the same frames.
    dt = 0.004
    a = np.array([0.8, -0.5, 0.1])
    tol_p = np.abs(a) / 2 * w * (1 - w) * dt * dt + 1e-7
    out = {}
    for lat in (0.0, latency):
        gps = Gps(GpsParams(latency_s=lat), ORIGIN, np.random.default_rng(SEED))
        fixes = []
        for k in range(int(6 / dt) + 1):
            t = k * dt
            f = gps.update(t, _truth(t))
            if f is not None:
                fixes.append((k, t, f))
        out[lat] = fixes
    assert [k for k, _, _ in out[0.0]] == [k for k, _, _ in out[latency]]
    assert len(out[0.0]) == 7  # 1 Hz epochs at 0..6 s
    worst = np.zeros(3)
    for (_, t, f0), (_, _, f1) in zip(out[0.0], out[latency]):
        p0 = geodetic_to_ned(f0.lat_deg, f0.lon_deg, f0.alt_m, ORIGIN)
        p1 = geodetic_to_ned(f1.lat_deg, f1.lon_deg, f1.alt_m, ORIGIN)
        te = max(t - latency, 0.0)  # the first epoch: the oldest frame seen
        d = np.abs((p1 - _truth(te).p_n) - (p0 - _truth(t).p_n))
        assert np.all(d <= tol_p), (t, d, tol_p)
        worst = np.maximum(worst, d)
        np.testing.assert_allclose(f1.v_n - _truth(te).v_n, f0.v_n - _truth(t).v_n, rtol=0, atol=1e-12)
        assert f1.t_s == f0.t_s == t
        assert f1.utc_s == pytest.approx((f0.utc_s - latency) % 86400.0, abs=1e-9)
    assert worst[0] > 0.5 * tol_p[0]  # the epochs do fall between frames: the bound is reached


# ----------------------------------------------------------------------------- filters

DT = 0.01
DELAY = 0.3
LAG = int(round(DELAY / DT))  # 30 steps


def _run(flt, p, v, a_meas, deliver, fix_noise, baro_every=2, results=None, first_at_rest=False):
    """Steps k = 1..N-1 as the core orders a frame: predict, then the GPS fix due, then the
    barometer. ``deliver[k]``: the index of the epoch whose fix arrives on step k (or -1)."""
    rng = np.random.default_rng(SEED + 1)
    baro_noise = rng.standard_normal(len(p))
    est = np.zeros((len(p), 6))
    for k in range(1, len(p)):
        flt.predict(a_meas[k - 1], DT)
        e = deliver[k]
        if e >= 0:
            lat, lon, alt = ned_to_geodetic(p[e] + fix_noise[e, :3], ORIGIN)
            # first_at_rest: the first fix reports no velocity. A filter told a delay carries its
            # first fix over the delay at the fix's velocity (it has no history yet), so with
            # 0 a prompt and a late filter start alike
            v_fix = np.zeros(3) if (k == 1 and first_at_rest) else v[e] + fix_noise[e, 3:]
            res = flt.fuse_gps(GpsFix(t_s=k * DT, fix_type=3, lat_deg=float(lat), lon_deg=float(lon),
                                      alt_m=float(alt), v_n=v_fix, eph_m=1.5, epv_m=2.0, satellites=8, hdop=1.0,
                                      utc_s=0.0))
            if results is not None:
                results.append(res.reason)
        if k % baro_every == 0:
            pr = float(isa_pressure(ORIGIN[2] - p[k, 2])) + 3.0 * baro_noise[k]
            flt.fuse_baro(BaroSample(k * DT, pr, 288.15))
        est[k] = np.concatenate([flt.p_n, flt.v_n])
    return est


def _trajectory(T=40.0, speed=5.0):
    t = np.arange(int(round(T / DT)) + 1) * DT
    w = 2 * math.pi / 20.0
    p = np.column_stack([speed / w * np.sin(w * t), speed / w * (1 - np.cos(w * t)), -2.0 * np.sin(0.3 * t)])
    v = np.column_stack([speed * np.cos(w * t), speed * np.sin(w * t), -0.6 * np.cos(0.3 * t)])
    a = np.column_stack([-speed * w * np.sin(w * t), speed * w * np.cos(w * t), 0.18 * np.sin(0.3 * t)])
    return t, p, v, a


def _from_rest(T=40.0, amp=15.0):
    """A vehicle that starts at rest: p = amp (1 - cos w t) north-east, v = amp w sin w t."""
    t = np.arange(int(round(T / DT)) + 1) * DT
    w = 2 * math.pi / 15.0
    c = np.array([1.0, 0.6, -0.1])
    p = amp * np.outer(1 - np.cos(w * t), c)
    v = amp * w * np.outer(np.sin(w * t), c)
    a = amp * w * w * np.outer(np.cos(w * t), c)
    return t, p, v, a


def _schedule(n, lag):
    """Epochs every 1 s from step 100, delivered ``lag`` steps late; the first fix (epoch 0,
    step 1) initialises every filter the same way."""
    deliver = np.full(n, -1)
    deliver[1] = 0
    for e in range(100, n - lag, 100):
        deliver[e + lag] = e
    return deliver


def test_kalman_fuses_a_late_fix_exactly_as_on_time():
    # GIVEN one history of accelerometer, barometer and GPS samples. WHEN one filter gets each
    # fix on its epoch's step and another, told gps_delay_s = 0.3, gets it 30 steps later.
    # THEN from the late arrival on, the late filter's state and covariance equal the prompt
    # one's (the same steps applied in the same order: to 1e-9, in practice bit for bit), and
    # before it they differ (the late filter has not seen the fix yet).
    # (The vehicle starts at rest and the first fix reports zero velocity, so that both filters
    # start from the same state: see _run.)
    t, p, v, a = _from_rest()
    rng = np.random.default_rng(SEED)
    a_meas = a + 0.05 * rng.standard_normal(a.shape)
    noise = np.column_stack([1.5 * rng.standard_normal((len(t), 3)), 0.1 * rng.standard_normal((len(t), 3))])
    prompt, late = PositionKalman(), PositionKalman(Params(gps_delay_s=DELAY))
    deliver = _schedule(len(t), LAG)
    on_time = np.full(len(t), -1)
    on_time[1] = 0
    on_time[deliver[deliver > 0]] = deliver[deliver > 0]  # the same fixes, each on its epoch's step
    est0 = _run(prompt, p, v, a_meas, on_time, noise, first_at_rest=True)
    est1 = _run(late, p, v, a_meas, deliver, noise, first_at_rest=True)
    delivered = np.flatnonzero(deliver > 0)
    assert len(delivered) >= 35
    for k in delivered:
        np.testing.assert_allclose(est1[k], est0[k], rtol=0, atol=1e-9)
        assert np.abs(est1[k - 1] - est0[k - 1]).max() > 1e-6  # the step before it had not
    np.testing.assert_allclose(late.covariance, prompt.covariance, rtol=1e-12, atol=1e-15)
    assert late.counters["gps_rejected"] == prompt.counters["gps_rejected"] == 0


@pytest.mark.parametrize("kind", ["kalman", "ardupilot"])
def test_a_filter_told_the_delay_loses_the_lag_error(kind):
    # GIVEN a 5 m/s circle and a receiver whose fixes are 0.3 s old (position v L = 1.5 m
    # behind the vehicle), with 0.1 m of noise so that the lag dominates; the same fixes given
    # on their epochs' steps are the baseline. THEN the filter told gps_delay_s = 0.3 comes
    # within 0.1 v L of the baseline's horizontal RMSE (what it cannot have: the fix during the
    # 0.3 s before it arrives; ArduPilot's method also applies the epoch's error from the
    # arrival on; measured +0.004 m Kalman, +0.002 m ArduPilot), and the filter not
    # told is worse than the baseline by more than half of v L (it pulls towards a position
    # v L behind at every fix; measured +1.5 m and +1.6 m).
    t, p, v, a = _trajectory(T=60.0)
    rng = np.random.default_rng(SEED + 2)
    a_meas = a + 0.02 * rng.standard_normal(a.shape)
    noise = np.column_stack([0.1 * rng.standard_normal((len(t), 3)), 0.02 * rng.standard_normal((len(t), 3))])
    late = _schedule(len(t), LAG)
    on_time = np.full(len(t), -1)
    on_time[1] = 0
    on_time[late[late > 0]] = late[late > 0]
    rmse = {}
    for label, told, deliver in (("baseline", 0.0, on_time), ("told", DELAY, late), ("not told", 0.0, late)):
        flt = PositionKalman(Params(gps_delay_s=told)) if kind == "kalman" else PositionArduPilot(
            APParams(gps_delay_s=told))
        est = _run(flt, p, v, a_meas, deliver, noise)
        o = flt.origin
        p_f = geodetic_to_ned(*ned_to_geodetic(p, ORIGIN), (o.lat_deg, o.lon_deg, o.alt_m))
        m = t > 20.0
        rmse[label] = float(np.sqrt(np.mean(np.sum((est[m, :2] - p_f[m, :2]) ** 2, axis=1))))
    v_lag = 5.0 * DELAY
    assert rmse["told"] < rmse["baseline"] + 0.1 * v_lag, rmse
    assert rmse["not told"] > rmse["baseline"] + 0.5 * v_lag, rmse


@pytest.mark.parametrize("delay", [0.0, 0.9])
def test_a_reset_under_a_delay_lands_on_the_vehicle_not_behind_it(delay):
    # GIVEN a 10 m/s circle and five fixes in a row 200 m off (a receiver glitch), so that the
    # filter resets to the glitched fix (max_gps_rejects = 5) and then rejects the next until
    # it resets back. With fixes 0.9 s old a reset applied at arrival would put the state
    # v L = 9 m behind the vehicle, every later fix would be gated out and it would reset
    # again, for good. Applied at the fix's epoch and replayed, the reset is carried to now.
    # THEN after the glitches the filter resets the same number of times as without a delay
    # (twice: onto the glitch, then back) and fuses every later fix, and its horizontal RMSE
    # from 10 s after the glitches is within 1 m of the GPS noise (1.5 m per axis).
    t, p, v, a = _trajectory(T=60.0, speed=10.0)
    rng = np.random.default_rng(SEED)
    a_meas = a + 0.05 * rng.standard_normal(a.shape)
    noise = np.column_stack([1.5 * rng.standard_normal((len(t), 3)), 0.1 * rng.standard_normal((len(t), 3))])
    glitched = range(1500, 2000, 100)
    for e in glitched:
        noise[e, :2] += 200.0
    lag = int(round(delay / DT))
    reasons = []
    flt = PositionKalman(Params(gps_delay_s=delay))
    est = _run(flt, p, v, a_meas, _schedule(len(t), lag), noise, results=reasons)
    assert flt.counters["gps_reset"] == 2, (flt.counters, "".join(r[0] for r in reasons))
    after = reasons[len(reasons) - reasons[::-1].index("reset"):]
    assert len(after) >= 30 and all(r == "fused" for r in after), reasons
    o = flt.origin
    p_f = geodetic_to_ned(*ned_to_geodetic(p, ORIGIN), (o.lat_deg, o.lon_deg, o.alt_m))
    m = t > 30.0
    rmse = np.sqrt(np.mean((est[m, :2] - p_f[m, :2]) ** 2, axis=0))
    assert np.all(rmse < 1.5 + 1.0), rmse


@pytest.mark.parametrize("bad", [-0.1, 2.5, math.inf])
def test_gps_delay_refuses_values_outside_0_to_2_s(bad):
    with pytest.raises(ValueError, match="gps_delay_s"):
        Params(gps_delay_s=bad)
    with pytest.raises(ValueError, match="gps_delay_s"):
        APParams(gps_delay_s=bad)


def test_a_late_receiver_flight_replays_bit_for_bit_only_with_the_same_delay(tmp_path):
    # GIVEN a 12 s thesis flight from a receiver with 0.3 s of latency, answered live by a core
    # told --gps-delay 0.3. THEN `quadsitl replay --gps-delay 0.3` reproduces every answer, and
    # without the delay the position filter's answers differ (and only they: attitude is
    # untouched by the GPS in this configuration).
    from test_replay import write_hil_tlog

    from quadsitl.cli import main
    from quadsitl.estimation import CoreConfig, params_with_gps_delay
    from sitl.scenario import load_scenario

    sc = load_scenario("thesis")
    sc = sc.replace(sensors=dataclasses.replace(sc.sensors, gps=dataclasses.replace(sc.sensors.gps, latency_s=0.3)))
    cfg = CoreConfig(declination_deg=2.5, params=params_with_gps_delay({}, "kalman", 0.3))
    path = tmp_path / "late.tlog"
    n = write_hil_tlog(path, duration_s=12.0, cfg=cfg, scenario=sc)
    base = ["replay", str(path), "--json", "--quiet", "--declination", "2.5", "--tuning", "defaults", "--gyro-cal", "0"]
    same = json.loads(CliRunner().invoke(main, base + ["--gps-delay", "0.3"]).stdout)
    assert same["frames"] == n and same["answers"]["frames_differing"] == 0
    other = json.loads(CliRunner().invoke(main, base).stdout)
    per = other["answers"]["per_component"]
    assert per["211:LOCAL_POSITION_NED"]["differing"] > 0
    assert all(c["differing"] == 0 for key, c in per.items() if "ATTITUDE" in key)


def test_cli_passes_the_delay_to_the_position_and_attitude_filters():
    from quadsitl.commands.estimate import build_core_config

    for tuning in ("defaults", "flight"):
        cfg = build_core_config("dcm,madgwick,suh,ferrarese", "ardupilot", "2.5", False, tuning=tuning,
                                gps_delay_s=0.25)
        assert all(cfg.params[n].gps_delay_s == 0.25 for n in ("ardupilot", "dcm", "madgwick", "suh", "ferrarese"))
    cfg = build_core_config("dcm", "kalman", "2.5", False, tuning="defaults")
    assert "kalman" not in cfg.params and "dcm" not in cfg.params


def test_replay_refuses_an_unknown_filter_with_a_delay_cleanly(tmp_path):
    from quadsitl.cli import main

    f = tmp_path / "x.tlog"
    f.write_bytes(b"")
    r = CliRunner().invoke(main, ["replay", str(f), "--attitude", "foo", "--gps-delay", "0.3", "--quiet"])
    assert r.exit_code == 2 and "unknown filter 'foo'" in r.stderr, r.output


# ----------------------------------------------------------------------------- attitude filters


def test_delayed_integral_edges():
    # irregular take intervals and a delay off the sample grid: each window is the exact
    # integral of a piecewise-constant input (interpolated inside a sample), the windows tile
    # time; time without a sample (advance) is in the window but not in the time sampled; the
    # first take before delay_s has passed is empty; a window longer than window_max_s starts
    # at the oldest sample kept (delay + window_max before now).
    from estimators.common import DelayedIntegral

    dt, d = 0.004, 0.1234
    di = DelayedIntegral(d, window_max_s=2.0)
    assert di.take() == ((0.0, 0.0, 0.0), 0.0)
    vals, ends, last = [], [], 0.0
    rng = np.random.default_rng(SEED)
    for k in range(1, 1501):
        v = float(rng.normal())
        if k % 7 == 0:
            di.advance(dt)
            vals.append(None)
        else:
            di.add((v, 0.0, 1.0), dt)
            vals.append(v)
        if k in (200, 375, 700, 1000, 1325):  # 0.8, 0.7, 1.3, 1.2, 1.3 s apart
            (sx, _, sz), sampled = di.take()
            t1 = k * dt - d
            ref = ref_w = 0.0
            for i, vi in enumerate(vals):  # sample i covers [i dt, (i + 1) dt]
                lo, hi = max(i * dt, last), min((i + 1) * dt, t1)
                if hi > lo and vi is not None:
                    ref += vi * (hi - lo)
                    ref_w += hi - lo
            assert sx == pytest.approx(ref, abs=1e-12) and sampled == pytest.approx(ref_w, abs=1e-12)
            assert sz == pytest.approx(sampled, abs=1e-12)
            ends.append(t1)
            last = t1
    # 4 s without a take, then one: the window is clamped to window_max_s = 2 s
    for _ in range(1000):
        di.add((1.0, 0.0, 0.0), dt)
    (sx, _, _), sampled = di.take()
    assert sampled == pytest.approx(2.0, abs=dt) and sx == pytest.approx(sampled, abs=1e-9)


def test_dcm_told_a_delay_counts_no_false_free_fall_across_a_gps_gap():
    # GIVEN a flight whose GPS accelerations stop for 6 s (beyond the 2.5 s timeout) and resume:
    # THEN DCM told a delay counts exactly the free-fall events the prompt DCM counts (none:
    # the vehicle never falls), at the first fix and after the gap alike (an empty window is not
    # a free fall: the first window after a start or a gap is this sample's alone, as without
    # a delay)
    from helpers_kalman import simulate

    from estimators.dcm import DcmFilter, DcmParams

    dt = 0.004
    n = int(20 / dt)
    rng = np.random.default_rng(SEED)
    q_true = np.array([1.0, 0.0, 0.0, 0.0])
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_var=1e-6, accel_var=1e-4,
                                   mag_std=0.001, mag_every=32)
    fixes = [k for k in range(250, n, 250) if not (6.0 <= k * dt < 12.0)]
    counts = {}
    for told in (0.0, 0.3):
        f = DcmFilter(DcmParams(gps_delay_s=told), q0=q_true)
        shift = int(round(told / dt))
        arrive = {k + shift for k in fixes}
        for k in range(n):
            m = None if np.isnan(mag[k, 0]) else mag[k]
            f.update(gyro[k], accel[k], m, dt, np.zeros(3) if k in arrive else None)
        counts[told] = dict(f.counters)
        assert np.degrees(F.quat_angle(f.q_nb, q[-1])) < 1.0
    assert counts[0.3]["freefall"] == counts[0.0]["freefall"] == 0, counts


def test_delayed_integral_takes_contiguous_windows_of_the_integral():
    # GIVEN f(t) = (cos t, sin 2t, 1) integrated in 4 ms steps (rectangle rule: the value at the
    # end of each step), windows taken every 1 s with a 0.3 s delay. THEN each window is the
    # integral over [previous end, now - 0.3] to the rectangle rule's error (dt/2 |f'| T ~ 4e-3
    # per 1 s window) and the windows tile the time: their durations sum to the last end.
    from estimators.common import DelayedIntegral

    dt, d = 0.004, 0.3
    di = DelayedIntegral(d)
    ends, total = [], 0.0
    for k in range(1, 2501):
        t = k * dt
        di.add((math.cos(t), math.sin(2 * t), 1.0), dt)
        if k % 250 == 0:
            (sx, sy, sz), dur = di.take()
            t1 = t - d
            t0 = t1 - dur
            assert sx == pytest.approx(math.sin(t1) - math.sin(t0), abs=5e-3)
            assert sy == pytest.approx((math.cos(2 * t0) - math.cos(2 * t1)) / 2, abs=5e-3)
            assert sz == pytest.approx(dur, abs=1e-9)
            total += dur
            ends.append(t1)
    assert total == pytest.approx(ends[-1], abs=1e-9)


@pytest.mark.parametrize("name", ["dcm", "madgwick", "suh", "ferrarese"])
def test_an_attitude_filter_told_the_delay_compares_like_with_like(name):
    # GIVEN a level, non-rotating vehicle shoved north at 3 m/s^2 for 1.5 s (the accelerometer
    # alone would read a 17 deg tilt) and its GPS acceleration, the mean over each 1 s GPS
    # interval (the 1 Hz velocity difference), given on the fix's frame as the core does. WHEN
    # the fixes arrive 0.3 s late. THEN a filter told gps_delay_s = 0.3 keeps its tilt within
    # a tenth of the not-told filter's stray of the same filter given the fixes on time, while
    # the one not told compares a window 0.3 s off, a mismatch of 3 m/s^2 x 0.3 s / 1 s =
    # 0.9 m/s^2 at the shove's edges (5 deg of apparent tilt).
    # Bounds: a filter's tilt answers the window mismatch linearly (checked: told 0.2 s of the
    # 0.3 s, the 0.1 s left gives a third of the not-told stray for DCM and Ferrarese), so
    # diff_not / 10 is the stray of a residual misalignment of DELAY / 10 = 0.03 s (8 frames);
    # the told filter aligns exactly (75 frames), leaving only the noise floor (accel 0.01 m/s^2
    # per sample: measured diff_told 0.003-0.02 deg DCM, 0.01-0.07 Suh/Ferrarese, 0.09-0.30
    # Madgwick, whose beta gain passes the most noise, on seeds 1-10 and this one, against
    # diff_not / 10 = 0.10, 0.21, 0.20, 0.38). A delay under-applied by 0.1 s fails every filter.
    # The not-told stray must stand above the tilt noise floor of the on-time filters (at most
    # 0.28 deg, Madgwick, on those seeds): > 0.5 deg (measured 1.0 DCM to 3.8 Madgwick).
    from helpers_kalman import simulate

    from quadsitl.estimation import ATTITUDE_FILTERS

    dt = 0.004
    n = int(12 / dt)
    t = np.arange(n) * dt
    a_n = np.zeros((n, 3))
    a_n[(t >= 4.2) & (t < 5.7), 0] = 3.0
    q_true = np.array([1.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(SEED)
    q, gyro, accel, mag = simulate(np.zeros((n, 3)), q_true, dt, rng, gyro_var=1e-6, accel_var=1e-4,
                                   mag_std=0.001, mag_every=32, a_n=a_n)
    per = int(round(1.0 / dt))
    lag = int(round(DELAY / dt))
    ref = {k: a_n[k - per + 1:k + 1].mean(axis=0) for k in range(per, n, per)}  # mean over the epoch's interval
    pcls, fcls, _ = ATTITUDE_FILTERS[name]
    tilt = {}
    for label, told, shift in (("on time", 0.0, 0), ("told", DELAY, lag), ("not told", 0.0, lag)):
        p = dataclasses.replace(pcls(), use_gps_accel=True, gps_accel_average=True, gps_delay_s=told)
        f = fcls(p, q0=q_true)
        err = np.empty(n)
        for k in range(n):
            e = k - shift
            r = ref.get(e) if e in ref else None
            m = None if np.isnan(mag[k, 0]) else mag[k]
            f.update(gyro[k], accel[k], m, dt, r)
            err[k] = np.degrees(np.abs(F.euler_error(f.q_nb, q[k])[:2])).max()
        tilt[label] = err
    diff_told = np.abs(tilt["told"] - tilt["on time"]).max()
    diff_not = np.abs(tilt["not told"] - tilt["on time"]).max()
    assert diff_not > 0.5, (diff_told, diff_not)
    assert diff_told < diff_not / 10, (diff_told, diff_not)


def test_fly_says_when_the_estimator_is_not_told_the_scenarios_latency(tmp_path):
    # a scenario with a late receiver flown without --gps-delay: one line on stderr says so
    # and what would match; told the same delay, nothing is said
    from quadsitl.cli import main

    sc = tmp_path / "late.toml"
    sc.write_text('[scenario]\nbase = "thesis"\nduration_s = 2\n[sensors.gps]\nlatency_s = 0.3\n')
    args = ["fly", "--scenario", str(sc), "--quiet", "--tlog", str(tmp_path / "f.tlog")]
    r = CliRunner().invoke(main, args)
    assert r.exit_code == 0, r.output
    assert "GPS fixes are 0.3 s old and the estimator is told 0 s (--gps-delay 0.3 would match)" in r.stderr
    r = CliRunner().invoke(main, args + ["--gps-delay", "0.3"])
    assert r.exit_code == 0, r.output
    assert "--gps-delay" not in r.stderr
