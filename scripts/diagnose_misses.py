"""Diagnostics behind the report's remaining misses (docs/report.md, "Where the misses come from").

On the report's own flights (seeds 1..N, controller on the truth, the thesis's setting):

1. Bias x10 yaw (table 3.3): every filter's yaw RMSE split at the moment the core's in-flight
   compass calibration starts, and the same flights replayed with an oracle for each suspected
   cause: the true hard iron (``CoreConfig.mag_offsets_t`` = the simulator's, 1 nT sigma), the
   gyro bias removed by the 2 s at-rest average (thesis section 1.1; within ~1e-4 rad/s of the
   truth on these flights), and both.
2. Nominal pitch (table 3.2): the roll/pitch error of an accelerometer-only tilt (what each
   filter's gravity reference says, raw and averaged over 1 s, about the filters' bandwidth)
   beside the filters' errors, on the report's flights and on the same flights with the pitch
   history halved (``RandomAttitude(pitch_scale=0.5)``, a diagnostic variant: same random draws,
   roll and yaw commands identical).

Usage: python scripts/diagnose_misses.py [--seeds 10] [--workers 2] [--json FILE]
About 15 min with 2 workers on a 2-core machine (850 s measured: 30 flights recorded, 60 replays).
"""

from __future__ import annotations

import argparse
from functools import partial
import json
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

FILTERS = ("dcm", "madgwick", "suh", "ferrarese")
CONFIGS = ("thesis_setting", "true_hard_iron", "gyro_rest_cal", "both")


def _core(kind: str, sc):
    from quadsitl.estimation import CoreConfig

    hard_iron = tuple(float(v) for v in sc.sensors.mag.hard_iron_b)
    # the simulated world's declination, as the report gives it (the IGRF's until session 16)
    Core = partial(CoreConfig, declination_deg=sc.sensors.mag.declination_deg)
    if kind == "thesis_setting":
        return Core()
    if kind == "true_hard_iron":
        return Core(mag_offsets_t=hard_iron, mag_offsets_sigma_t=1e-9)
    if kind == "gyro_rest_cal":
        return Core(rest_calibration_s=2.0)
    return Core(mag_offsets_t=hard_iron, mag_offsets_sigma_t=1e-9, rest_calibration_s=2.0)


def _accel_tilt_error_deg(rec, m):
    """Roll/pitch of an accelerometer-only tilt minus the truth's, per frame (deg), and the
    same after a 1 s moving average of the specific force."""
    from quadsitl.frames import quat_to_euler

    f = np.array([fr.imu.accel_b for fr in rec.frames], dtype=float)
    eul = quat_to_euler(rec.truth["q_nb"])

    def tilt(fb):
        roll = np.arctan2(-fb[:, 1], -fb[:, 2])
        pitch = np.arctan2(fb[:, 0], np.hypot(fb[:, 1], fb[:, 2]))
        return np.degrees(np.column_stack([roll - eul[:, 0], pitch - eul[:, 1]]))

    k = 250  # 1 s at 250 Hz
    kern = np.ones(k) / k
    fs = np.column_stack([np.convolve(f[:, i], kern, mode="same") for i in range(3)])
    raw, avg = tilt(f)[m], tilt(fs)[m]
    rms = lambda x: np.sqrt(np.mean(np.square(x), axis=0))  # noqa: E731
    return {"raw": dict(zip(("roll", "pitch"), rms(raw).tolist())),
            "avg_1s": dict(zip(("roll", "pitch"), rms(avg).tolist()))}


def _bias10(seed: int) -> dict:
    from quadsitl import evaluation as ev
    from sitl.scenario import load_scenario

    sc = load_scenario("thesis-bias10").replace(seed=seed)
    rec = ev.record_flight(sc)
    out = {"seed": seed}
    t_cal = None
    for kind in CONFIGS:
        started = []

        def look(i, core, started=started):
            if not started and core.mag_calibrator is not None:
                started.append(float(rec.truth["t_s"][i]))

        res = ev.replay(rec, _core(kind, sc), on_frame=look)
        if kind == "thesis_setting":
            t_cal = started[0] if started else float("nan")
            out["t_cal_start_s"] = t_cal
        m_all = res.t_s >= res.mission_start_s
        m_pre = m_all & (res.t_s < t_cal)
        m_post = res.t_s >= t_cal
        row = {}
        for f in FILTERS:
            e = ev.attitude_error_deg(res.q_est[f], res.q_true)
            y = e[:, 2]
            row[f] = {"roll": float(ev.rms(e[m_all, 0])), "pitch": float(ev.rms(e[m_all, 1])),
                      "yaw": float(ev.rms(y[m_all])), "yaw_before_cal": float(ev.rms(y[m_pre])),
                      "yaw_after_cal": float(ev.rms(y[m_post])),
                      "gyro_bias_z_err_at_cal": float(res.gyro_bias_est[f][np.argmax(res.t_s >= t_cal), 2]
                                                      - res.gyro_bias_true[np.argmax(res.t_s >= t_cal), 2])}
        out[kind] = row
    out["fraction_before_cal"] = float(np.mean((res.t_s[m_all] < t_cal)))
    return out


def _pitch(args) -> dict:
    seed, scale = args
    from quadsitl import evaluation as ev
    from sitl.scenario import load_scenario

    sc = load_scenario("thesis").replace(seed=seed)
    if scale != 1.0:
        sc = sc.replace(plan_args={**dict(sc.plan_args), "pitch_scale": scale})
    rec = ev.record_flight(sc)
    res = ev.replay(rec)
    m = res.t_s >= res.mission_start_s
    from quadsitl.frames import quat_to_euler

    eul = np.degrees(quat_to_euler(res.q_true[m]))
    out = {"seed": seed, "pitch_scale": scale,
           "truth_rms_deg": {"roll": float(ev.rms(eul[:, 0])), "pitch": float(ev.rms(eul[:, 1]))},
           "accel_tilt_error_deg": _accel_tilt_error_deg(rec, m)}
    for f in FILTERS:
        out[f] = ev.attitude_rmse_deg(res, f)
    return out


def _mean(rows, path):
    vals = []
    for r in rows:
        v = r
        for k in path:
            v = v[k]
        vals.append(v)
    return float(np.mean(vals))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 1..N (default 10, the report's)")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    ap.add_argument("--json", metavar="FILE", help="also write every per-seed figure here")
    a = ap.parse_args(argv)
    seeds = list(range(1, a.seeds + 1))
    t0 = time.time()
    with ProcessPoolExecutor(a.workers) as ex:
        fb = [ex.submit(_bias10, s) for s in seeds]
        fp = [ex.submit(_pitch, (s, sc)) for s in seeds for sc in (1.0, 0.5)]
        b10, done = [], 0
        for fu in fb + fp:
            fu.result()
            done += 1
            print(f"diagnose: {done}/{len(fb) + len(fp)} flights, {time.time() - t0:.0f} s", file=sys.stderr, flush=True)
        b10 = [f.result() for f in fb]
        pit = [f.result() for f in fp]

    print(f"# Diagnostics, seeds 1-{a.seeds} (means of per-flight RMSE, deg)\n")
    print(f"Bias x10: the in-flight compass calibration starts at {_mean(b10, ['t_cal_start_s']):.1f} s on average "
          f"(min {min(r['t_cal_start_s'] for r in b10):.1f}, max {max(r['t_cal_start_s'] for r in b10):.1f}); "
          f"{100 * _mean(b10, ['fraction_before_cal']):.1f} % of the scored frames are before it.\n")
    print("| filter | yaw, thesis's setting | before cal | after cal | true hard iron | gyro rest cal | both |")
    print("|---|---|---|---|---|---|---|")
    for f in FILTERS:
        cells = [_mean(b10, ["thesis_setting", f, "yaw"]), _mean(b10, ["thesis_setting", f, "yaw_before_cal"]),
                 _mean(b10, ["thesis_setting", f, "yaw_after_cal"]), _mean(b10, ["true_hard_iron", f, "yaw"]),
                 _mean(b10, ["gyro_rest_cal", f, "yaw"]), _mean(b10, ["both", f, "yaw"])]
        print(f"| {f} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")
    print("\nBias x10, z gyro-bias error when the calibration starts (rad/s, thesis's setting; truth 0.04):")
    print(", ".join(f"{f} {_mean(b10, ['thesis_setting', f, 'gyro_bias_z_err_at_cal']):+.4f}" for f in FILTERS))
    print("\nNominal flight: roll / pitch, deg")
    print("| pitch history | truth RMS | accel-only tilt error, raw | accel-only, 1 s mean | "
          + " | ".join(FILTERS) + " |")
    print("|---|---|---|---|" + "---|" * len(FILTERS))
    for scale in (1.0, 0.5):
        rows = [r for r in pit if r["pitch_scale"] == scale]

        def rp(path):
            return f"{_mean(rows, path + ['roll']):.2f} / {_mean(rows, path + ['pitch']):.2f}"

        cells = [rp(["truth_rms_deg"]), rp(["accel_tilt_error_deg", "raw"]), rp(["accel_tilt_error_deg", "avg_1s"])]
        cells += [rp([f]) for f in FILTERS]
        print(f"| x{scale:g} | " + " | ".join(cells) + " |")
    print(f"\nmachine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}; {time.time() - t0:.0f} s with {a.workers} workers")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump({"bias10": b10, "pitch": pit}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
