"""Cost per update of every filter, of the physics and of the MAVLink codec, beside the thesis's
MATLAB figures and beside peer libraries measured in the same run on the same data.

The data is made once (:func:`make_data`): a short thesis-scenario flight, the controller on the
truth, sampled at the frame rate (250 Hz) with the magnetometer at its own rate (8 Hz, rows of
NaN / ``None`` elsewhere) and the GPS at 1 Hz.  Every measurement (:func:`run_bench`) replays
that same data; each is repeated ``repeats`` times, the repeats interleaved (repeat 1 of every
item, then repeat 2, ...) so that a change of machine load hits every item alike, and reported
as the median and the spread (min, max) of the per-unit cost over the repeats.  The garbage
collector is off inside a timed loop, as ``timeit`` does.  Nothing here asserts a timing; the
targets are reported as met or missed (docs/bench.md).

This module is wiring (it sees ``sitl``, ``estimators`` and ``protocol``); the peers (``ahrs``,
``vqf``) are optional: when one is not importable its entry says "not installed".
"""

from __future__ import annotations

import gc
import math
import os
import platform
import time
from dataclasses import dataclass, field

import numpy as np

THESIS_S = {
    # cost per update in MATLAB R2013a on an Intel i3 Sandy Bridge (thesis section 3.1.6, 3.2)
    "dcm": 3.3e-5,
    "madgwick": 8.1e-5,
    "suh": 7.2e-4,
    "ferrarese": 5.0e-5,
    "kalman": 2.6e-5,
    "ardupilot": 9.7e-6,
}

ATTITUDE = ("dcm", "madgwick", "suh", "ferrarese")
RUNS_FILTERS = ("dcm", "madgwick")
POSITION = ("kalman", "ardupilot")
PEER_OF = {"dcm": "ahrs_madgwick", "madgwick": "ahrs_madgwick", "suh": "ahrs_ekf", "ferrarese": "ahrs_ekf"}
"""The ``ahrs`` filter each of ours is compared with: complementary / gradient filters with
ahrs's Madgwick, the Kalman filters with ahrs's EKF."""

BATCH_RUNS_TARGET_S = 2e-6
"""Target cost of the batch-runs form per sample per run (issue 6)."""
BATCH_RUNS_TARGET_RUNS = 1000
"""The number of runs the batch-runs target is stated at (issue 6: R = 1000)."""

MAX_RUNS_SAMPLES = 1000
"""The batch-runs form replays the first ``min(samples, MAX_RUNS_SAMPLES)`` samples of the data
R times (its cost per sample per run does not depend on the length; this bounds the bench's
wall time and memory at R = 1000)."""

MIN_GPS_FIXES = 3
"""The data flight lasts long enough for this many GPS fixes (the first one initialises the
position filters, the others are the timed ``fuse_gps`` calls)."""

START_S = 20.0
"""Where the data starts in the flight, s (after the thesis flight's level climb)."""

MIN_FUSE_CALLS = 50
"""Timed ``fuse_gps`` calls per repeat (the GPS part of the flight is replayed, each pass with a
fresh filter, until at least this many)."""


# ----------------------------------------------------------------------------------- data


@dataclass
class BenchData:
    """The one data set every measurement replays (SI, FRD / NED).  Arrays over ``n`` samples;
    ``mag_b`` rows are NaN where the magnetometer had no new sample.  ``gps_*``: the whole
    flight (at least ``MIN_GPS_FIXES`` fixes, possibly longer than ``n`` samples)."""

    frame_rate_hz: float
    gyro_b: np.ndarray  # (n, 3) rad/s
    accel_b: np.ndarray  # (n, 3) m/s^2 specific force
    mag_b: np.ndarray  # (n, 3) T, NaN rows: no sample
    dt: np.ndarray  # (n,) s
    a_n: np.ndarray  # (n, 3) m/s^2 kinematic acceleration NED (truth attitude, accelerometer)
    q_true: np.ndarray  # (n, 4) the true q_nb (not given to any filter)
    frames: list  # SensorFrame of the first n frames (for the MAVLink codec)
    steps: list  # (VehicleState, volts, wind_n, dt) of every Vehicle.step of the flight
    gps_a_n: np.ndarray  # (m, 3) a_n of the whole flight
    gps_dt: np.ndarray  # (m,)
    gps_fix_at: dict = field(default_factory=dict)  # frame index -> GpsFix
    sim_snapshot: object = None  # the Simulation just before the first kept frame

    @property
    def n(self) -> int:
        return int(self.gyro_b.shape[0])

    @property
    def mag_rows(self) -> np.ndarray:
        return np.isfinite(self.mag_b[:, 0])

    def mag_rate_hz(self) -> float:
        """Magnetometer samples per second of the data."""
        return float(self.mag_rows.sum()) * self.frame_rate_hz / self.n


def make_data(samples: int, scenario: str = "thesis", seed: int | None = None, start_s: float = START_S) -> BenchData:
    """Fly ``scenario`` (controller on the truth) and keep ``samples`` frames of sensor data from
    ``start_s`` on (the thesis flight climbs level to its hover point first; its random attitude
    history is under way by 20 s)."""
    import copy

    from estimators.position import earth_accel
    from sitl.scenario import load_scenario
    from sitl.simulation import Simulation

    if samples < 2:
        raise ValueError(f"samples: expected at least 2, got {samples!r}")
    sc = load_scenario(scenario)
    rate = sc.frame_rate_hz
    skip = int(round(start_s * rate))
    n_sim = max(int(samples), int(math.ceil((MIN_GPS_FIXES - 1) * rate)) + 1)
    changes = {"control_source": "truth"}
    if seed is not None:
        changes["seed"] = int(seed)
    if sc.n_frames < skip + n_sim:
        changes["duration_s"] = (skip + n_sim) / rate
    sim = Simulation(sc.replace(**changes), record=False)
    for _ in range(skip):
        sim.sense()
        sim.advance()
    snapshot = copy.deepcopy(sim)
    steps = []
    vehicle_step = sim.vehicle.step

    def recording_step(state, volts, wind_n=(0.0, 0.0, 0.0), dt=0.004):
        steps.append((state, np.array(volts, dtype=float), tuple(float(w) for w in wind_n), float(dt)))
        return vehicle_step(state, volts, wind_n, dt)

    sim.vehicle.step = recording_step  # this Simulation's own instance: record the physics inputs
    gyro, accel, mag, q_true, frames, fixes = [], [], [], [], [], {}
    nan3 = np.full(3, np.nan)
    for k in range(n_sim):
        f = sim.sense()
        gyro.append(f.imu.gyro_b)
        accel.append(f.imu.accel_b)
        mag.append(f.mag.mag_b if f.mag is not None else nan3)
        q_true.append(f.truth.q_nb)
        if f.gps is not None:
            fixes[k] = f.gps
        if k < samples:
            frames.append(f)
        sim.advance()
    del sim.vehicle.step
    gyro, accel, mag = np.array(gyro), np.array(accel), np.array(mag)
    a_n = earth_accel(np.array(q_true), accel)
    dt = np.full(len(gyro), 1.0 / rate)
    n = int(samples)
    return BenchData(
        frame_rate_hz=rate, gyro_b=gyro[:n].copy(), accel_b=accel[:n].copy(), mag_b=mag[:n].copy(),
        dt=dt[:n].copy(), a_n=a_n[:n].copy(), q_true=np.array(q_true[:n]), frames=frames, steps=steps[:n],
        gps_a_n=a_n, gps_dt=dt, gps_fix_at=fixes, sim_snapshot=snapshot,
    )


# ----------------------------------------------------------------------------------- timing


def _timed(fn, *args) -> float:
    """Wall time of ``fn(*args)`` in seconds, garbage collector off."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        t0 = time.perf_counter()
        fn(*args)
        return time.perf_counter() - t0
    finally:
        if enabled:
            gc.enable()


def stats(values) -> dict:
    v = sorted(float(x) for x in values)
    return {"median_s": float(np.median(v)), "min_s": v[0], "max_s": v[-1]}


def _rows(a: np.ndarray) -> list:
    """Per-sample 1-D arrays (what a caller holding one decoded sample passes)."""
    return [r.copy() for r in np.asarray(a, dtype=float)]


def _mag_list(mag_b: np.ndarray, scale: float = 1.0) -> list:
    return [None if not np.isfinite(r[0]) else r * scale for r in mag_b]


def _frd_to_flu(a: np.ndarray) -> np.ndarray:
    """FRD -> FLU body axes (x, -y, -z): the z-up convention of ahrs's Madgwick and of VQF, under
    which a level accelerometer at rest reads +g."""
    return a * np.array([1.0, -1.0, -1.0])


# each bench item: a function (data, ctx) -> seconds per unit of one repeat


def _streaming(name):
    def run(d: BenchData, ctx: dict) -> float:
        from quadsitl.estimation import ATTITUDE_FILTERS

        P, F, _ = ATTITUDE_FILTERS[name]
        f = F(P())
        g, a, m, dt = ctx["g"], ctx["a"], ctx["m"], ctx["dt"]

        def loop():
            up = f.update
            for k in range(len(g)):
                up(g[k], a[k], m[k], dt[k])

        return _timed(loop) / len(g)

    return run


def _batch(name):
    def run(d: BenchData, ctx: dict) -> float:
        import importlib

        from quadsitl.estimation import ATTITUDE_FILTERS

        P = ATTITUDE_FILTERS[name][0]
        mod = importlib.import_module(f"estimators.{name}")
        return _timed(mod.batch, P(), d.gyro_b, d.accel_b, d.mag_b, d.dt) / d.n

    return run


def _batch_runs(name, runs: int, **overrides):
    def run(d: BenchData, ctx: dict) -> float:
        import importlib

        from quadsitl.estimation import ATTITUDE_FILTERS

        P = ATTITUDE_FILTERS[name][0]
        mod = importlib.import_module(f"estimators.{name}")
        G, A, M, D = ctx["runs_arrays"]
        return _timed(mod.batch_runs, P(**overrides), G, A, M, D) / (G.shape[0] * G.shape[1])

    return run


def _position_filter(name):
    from quadsitl.estimation import POSITION_FILTERS

    P, F, _ = POSITION_FILTERS[name]
    return F(P())


def _predict(name):
    def run(d: BenchData, ctx: dict) -> float:
        f = _position_filter(name)
        first = min(d.gps_fix_at)
        f.fuse_gps(d.gps_fix_at[first])  # initialised: predict takes its real path
        a, dt = ctx["a_n"], ctx["dt"]

        def loop():
            pr = f.predict
            for k in range(len(a)):
                pr(a[k], dt[k])

        return _timed(loop) / len(a)

    return run


def _fuse_gps(name):
    def run(d: BenchData, ctx: dict) -> float:
        a, dt, fixes = ctx["gps_a_n"], ctx["gps_dt"], d.gps_fix_at
        first = min(fixes)
        total, calls = 0.0, 0
        clock = time.perf_counter
        while calls < MIN_FUSE_CALLS:
            f = _position_filter(name)
            pr, fuse = f.predict, f.fuse_gps
            for k in range(first, len(a)):
                fix = fixes.get(k)
                if fix is not None:
                    if k == first:
                        fuse(fix)  # the origin: not the steady-state cost
                    else:
                        t0 = clock()
                        fuse(fix)
                        total += clock() - t0
                        calls += 1
                pr(a[k], dt[k])
        return total / calls

    return run


def _physics_step(d: BenchData, ctx: dict) -> float:
    from sitl.dynamics import Vehicle

    veh = Vehicle(d.sim_snapshot.scenario.airframe)
    steps = d.steps

    def loop():
        st = veh.step
        for state, volts, wind, dt in steps:
            st(state, volts, wind, dt)

    return _timed(loop) / len(steps)


def _sim_frame(d: BenchData, ctx: dict) -> float:
    import copy

    sim = copy.deepcopy(d.sim_snapshot)  # the same flight, from the first frame of the data
    n = d.n

    def loop():
        sense, advance = sim.sense, sim.advance
        for _ in range(n):
            sense()
            advance()

    return _timed(loop) / n


def _hil_encode(d: BenchData, ctx: dict) -> float:
    from protocol.hil import encode_hil_sensor
    from protocol.mavlink import encode, make_mav

    mav = make_mav(1, 1)
    frames = d.frames

    def loop():
        for f in frames:
            encode(mav, encode_hil_sensor(mav, f.imu, f.mag, f.baro, int(round(f.imu.t_s * 1e6)) + 1, f.reset))

    return _timed(loop) / len(frames)


def _hil_decode(d: BenchData, ctx: dict) -> float:
    from protocol.hil import decode_hil_sensor
    from protocol.mavlink import Decoder

    dec = Decoder()
    datagrams = ctx["datagrams"]

    def loop():
        dd = dec.decode_datagram
        for buf in datagrams:
            decode_hil_sensor(dd(buf)[0])

    return _timed(loop) / len(datagrams)


def _ahrs_madgwick(d: BenchData, ctx: dict) -> float:
    from ahrs.filters import Madgwick

    f = Madgwick(frequency=d.frame_rate_hz)
    g, a, m, dt = ctx["flu_g"], ctx["flu_a"], ctx["flu_m_mT"], ctx["dt"]

    def loop():
        q = np.array([1.0, 0.0, 0.0, 0.0])
        marg, imu = f.updateMARG, f.updateIMU
        for k in range(len(g)):
            if m[k] is not None:
                q = marg(q, g[k], a[k], m[k], dt[k])
            else:
                q = imu(q, g[k], a[k], dt[k])

    return _timed(loop) / len(g)


def _ahrs_ekf(d: BenchData, ctx: dict) -> float:
    from ahrs.filters import EKF

    # NED, the field reference from the dip (degrees) so that no WMM is evaluated; ahrs's EKF
    # references gravity as +z in NED, i.e. it wants the gravity reading (minus specific force)
    f = EKF(frequency=d.frame_rate_hz, frame="NED", magnetic_ref=math.degrees(1.059414855960558))
    g, a, m, dt = ctx["g"], ctx["neg_a"], ctx["m_nT"], ctx["dt"]

    def loop():
        q = np.array([1.0, 0.0, 0.0, 0.0])
        up = f.update
        for k in range(len(g)):
            # ahrs's EKF picks its 3- or 6-row measurement model from the attribute ``mag``
            # (its batch input), not from the ``mag`` argument: keep the two in step
            f.mag = m[k]
            q = up(q, g[k], a[k], m[k], dt[k])

    return _timed(loop) / len(g)


def _vqf_streaming(d: BenchData, ctx: dict) -> float:
    from vqf import VQF

    ts = 1.0 / d.frame_rate_hz
    f = VQF(ts, -1.0, ctx["mag_ts"])
    g, a, m = ctx["flu_g"], ctx["flu_a"], ctx["flu_m"]

    def loop():
        up = f.update
        for k in range(len(g)):
            up(g[k], a[k], m[k])

    return _timed(loop) / len(g)


def _vqf_batch(d: BenchData, ctx: dict) -> float:
    from vqf import VQF

    f = VQF(1.0 / d.frame_rate_hz, -1.0, ctx["mag_ts"])
    G, A, M = ctx["vqf_batch"]
    return _timed(f.updateBatch, G, A, M) / G.shape[0]


def peer_status() -> dict:
    """Peer name -> version string, or "not installed"."""
    out = {}
    for name, mod in (("ahrs", "ahrs"), ("vqf", "vqf")):
        try:
            m = __import__(mod)
            out[name] = str(getattr(m, "__version__", "installed"))
        except ImportError:
            out[name] = "not installed"
    return out


def mavlink_crc() -> str:
    """Which CRC the generated pymavlink dialect uses: "fastcrc X" or "pure Python"."""
    from pymavlink.dialects.v20 import ardupilotmega as dialect

    if getattr(dialect, "mcrf4xx", None) is not None:
        try:
            from importlib.metadata import version

            return f"fastcrc {version('fastcrc')}"
        except Exception:  # metadata missing but the module imported: still fastcrc
            return "fastcrc"
    return "pure Python"


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}"


def _context(d: BenchData, runs: int, scenario: str, seed) -> dict:
    from protocol.hil import encode_hil_sensor
    from protocol.mavlink import encode, make_mav

    mav = make_mav(1, 1)
    datagrams = [
        encode(mav, encode_hil_sensor(mav, f.imu, f.mag, f.baro, int(round(f.imu.t_s * 1e6)) + 1, f.reset))
        for f in d.frames
    ]
    nr = min(d.n, MAX_RUNS_SAMPLES)
    runs_arrays = (
        np.ascontiguousarray(np.broadcast_to(d.gyro_b[:nr], (runs, nr, 3))),
        np.ascontiguousarray(np.broadcast_to(d.accel_b[:nr], (runs, nr, 3))),
        np.ascontiguousarray(np.broadcast_to(d.mag_b[:nr], (runs, nr, 3))),
        d.dt[:nr].copy(),
    )
    flu_g, flu_a, flu_m = _frd_to_flu(d.gyro_b), _frd_to_flu(d.accel_b), _frd_to_flu(d.mag_b)
    mag_ts = 1.0 / max(d.mag_rate_hz(), 1e-3)
    return {
        "scenario": scenario,
        "seed": seed,
        "g": _rows(d.gyro_b),
        "a": _rows(d.accel_b),
        "neg_a": _rows(-d.accel_b),
        "m": _mag_list(d.mag_b),
        "m_nT": _mag_list(d.mag_b, 1e9),  # ahrs EKF: nT
        "dt": d.dt.tolist(),
        "a_n": _rows(d.a_n),
        "gps_a_n": _rows(d.gps_a_n),
        "gps_dt": d.gps_dt.tolist(),
        "datagrams": datagrams,
        "runs_arrays": runs_arrays,
        "flu_g": _rows(flu_g),
        "flu_a": _rows(flu_a),
        "flu_m": _mag_list(flu_m, 1e6),  # VQF: any unit (uT here); None = no sample
        "flu_m_mT": _mag_list(flu_m, 1e3),  # ahrs Madgwick: mT
        "mag_ts": mag_ts,
        "vqf_batch": (
            np.ascontiguousarray(flu_g),
            np.ascontiguousarray(flu_a),
            np.ascontiguousarray(np.nan_to_num(flu_m * 1e6, nan=0.0)),  # VQF skips [0, 0, 0] rows
        ),
    }


def items(runs: int) -> list:
    """(path, function) of every measurement; ``path`` is where it goes in the result."""
    out = []
    for name in ATTITUDE:
        out.append((("filters", name, "streaming"), _streaming(name)))
        out.append((("filters", name, "batch"), _batch(name)))
        if name in RUNS_FILTERS:
            out.append((("filters", name, "batch_runs"), _batch_runs(name, runs)))
            if _has_field(name, "mag_hold_s"):
                # informational: the held-magnetometer option makes the runs form fall back to a
                # per-run loop when the magnetometer has gaps; without it the form is vectorised
                out.append((("filters", name, "batch_runs_mag_hold0"), _batch_runs(name, runs, mag_hold_s=0.0)))
    for name in POSITION:
        out.append((("filters", name, "predict"), _predict(name)))
        out.append((("filters", name, "fuse_gps"), _fuse_gps(name)))
    out.append((("physics_step",), _physics_step))
    out.append((("sim_frame",), _sim_frame))
    out.append((("mavlink", "encode"), _hil_encode))
    out.append((("mavlink", "decode"), _hil_decode))
    peers = peer_status()
    if peers["ahrs"] != "not installed":
        out.append((("peers", "ahrs_madgwick"), _ahrs_madgwick))
        out.append((("peers", "ahrs_ekf"), _ahrs_ekf))
    if peers["vqf"] != "not installed":
        out.append((("peers", "vqf"), _vqf_streaming))
        out.append((("peers", "vqf_batch"), _vqf_batch))
    return out


def _has_field(name: str, field_name: str) -> bool:
    import dataclasses

    from quadsitl.estimation import ATTITUDE_FILTERS

    return field_name in {f.name for f in dataclasses.fields(ATTITUDE_FILTERS[name][0])}


def _put(tree: dict, path: tuple, value) -> None:
    for key in path[:-1]:
        tree = tree.setdefault(key, {})
    tree[path[-1]] = value


def run_bench(data: BenchData, repeats: int = 7, runs: int = 1000, scenario: str = "thesis", seed=None,
              progress=None) -> dict:
    """Measure everything ``repeats`` times on ``data``; ``progress(n)`` is called after each
    measurement.  Returns the result tree (the ``--json`` document)."""
    if repeats < 1:
        raise ValueError(f"repeats: expected at least 1, got {repeats!r}")
    if runs < 1:
        raise ValueError(f"runs: expected at least 1, got {runs!r}")
    ctx = _context(data, runs, scenario, seed)
    todo = items(runs)
    samples = {path: [] for path, _ in todo}
    for _ in range(repeats):
        for path, fn in todo:
            samples[path].append(fn(data, ctx))
            if progress is not None:
                progress(1)
    result: dict = {"filters": {}, "physics_step": None, "sim_frame": None, "mavlink": {}, "peers": {}}
    for path, vals in samples.items():
        _put(result, path, stats(vals))
    peers = peer_status()
    if peers["ahrs"] == "not installed":
        result["peers"]["ahrs_madgwick"] = result["peers"]["ahrs_ekf"] = {"status": "not installed"}
    if peers["vqf"] == "not installed":
        result["peers"]["vqf"] = result["peers"]["vqf_batch"] = {"status": "not installed"}
    result["mavlink"]["crc"] = mavlink_crc()
    result["thesis_s"] = dict(THESIS_S)
    result["machine"] = machine()
    result["config"] = {
        "scenario": scenario,
        "samples": data.n,
        "repeats": repeats,
        "runs": runs,
        "runs_samples": min(data.n, MAX_RUNS_SAMPLES),
        "frame_rate_hz": data.frame_rate_hz,
        "mag_rate_hz": data.mag_rate_hz(),
        "peers": peers,
    }
    result["targets"] = targets(result)
    return result


def n_measurements(repeats: int) -> int:
    return repeats * len(items(1))


# ----------------------------------------------------------------------------------- report


def _median(entry) -> float | None:
    if isinstance(entry, dict) and "median_s" in entry:
        return entry["median_s"]
    return None


def targets(result: dict) -> list:
    """Each target of issue 6 with its figures and whether it was met."""
    out = []
    f = result["filters"]
    for name in ATTITUDE + POSITION:
        key = "streaming" if name in ATTITUDE else "predict"
        ours = f[name][key]["median_s"]
        out.append({"target": f"{name} {key} < thesis MATLAB", "ours_s": ours, "limit_s": THESIS_S[name],
                    "met": ours < THESIS_S[name]})
    for name in ATTITUDE:
        peer = PEER_OF[name]
        ref = _median(result["peers"].get(peer))
        ours = f[name]["streaming"]["median_s"]
        out.append({"target": f"{name} streaming < {peer}", "ours_s": ours, "limit_s": ref,
                    "met": None if ref is None else ours < ref})
    runs = result.get("config", {}).get("runs")
    for name in RUNS_FILTERS:
        ours = f[name]["batch_runs"]["median_s"]
        # the target is defined at R = 1000 runs (per-call overhead shared by fewer runs costs
        # more per run): not assessed at another R
        met = ours <= BATCH_RUNS_TARGET_S if runs in (None, BATCH_RUNS_TARGET_RUNS) else None
        out.append({"target": f"{name} batch_runs <= 2 us per sample per run (at {BATCH_RUNS_TARGET_RUNS} runs)",
                    "ours_s": ours, "limit_s": BATCH_RUNS_TARGET_S, "met": met})
    return out


def _fmt(s: float | None) -> str:
    if s is None:
        return "-"
    if s >= 1e-3:
        return f"{s * 1e3:.3g} ms"
    return f"{s * 1e6:.3g} us"


def _ratio(a, b) -> str:
    return "-" if a is None or b is None else f"{a / b:.3g}"


def table(result: dict) -> str:
    """The human-readable report: costs, spreads, ratios to the thesis and to the peers."""
    f, peers = result["filters"], result["peers"]
    vqf_s = _median(peers.get("vqf"))
    vqf_b = _median(peers.get("vqf_batch"))
    cfg = result["config"]
    lines = [
        f"quadsitl bench: {cfg['samples']} samples of the {cfg['scenario']} flight at {cfg['frame_rate_hz']:g} Hz "
        f"(mag {cfg['mag_rate_hz']:.3g} Hz), {cfg['repeats']} repeats, batch_runs {cfg['runs']} runs x "
        f"{cfg['runs_samples']} samples",
        f"machine: {result['machine']}",
        "",
        f"{'item':32s} {'median':>10s} {'min':>10s} {'max':>10s} {'thesis':>10s} {'/thesis':>8s} "
        f"{'peer':>14s} {'/peer':>7s} {'/vqf':>7s}",
    ]

    def row(label, entry, thesis=None, peer=None, vqf=None):
        m = _median(entry)
        pm = _median(peers.get(peer)) if peer else None
        lines.append(
            f"{label:32s} {_fmt(m):>10s} {_fmt(entry.get('min_s')):>10s} {_fmt(entry.get('max_s')):>10s} "
            f"{_fmt(thesis):>10s} {_ratio(m, thesis):>8s} {(peer or '-'):>14s} {_ratio(m, pm):>7s} "
            f"{_ratio(m, vqf):>7s}"
        )

    for name in ATTITUDE:
        row(f"{name} update", f[name]["streaming"], THESIS_S[name], PEER_OF[name], vqf_s)
        row(f"{name} batch /sample", f[name]["batch"], THESIS_S[name], PEER_OF[name], vqf_b)
        if "batch_runs" in f[name]:
            row(f"{name} batch_runs /sample/run", f[name]["batch_runs"], THESIS_S[name], None, vqf_b)
        if "batch_runs_mag_hold0" in f[name]:
            row("  same, mag_hold_s = 0", f[name]["batch_runs_mag_hold0"], THESIS_S[name], None, vqf_b)
    for name in POSITION:
        row(f"{name} predict", f[name]["predict"], THESIS_S[name])
        row(f"{name} fuse_gps", f[name]["fuse_gps"])
    row("physics step (4 ms)", result["physics_step"])
    row("sim frame (sense+advance)", result["sim_frame"])
    crc = result["mavlink"]["crc"]
    row("HIL_SENSOR encode", result["mavlink"]["encode"])
    row("HIL_SENSOR decode", result["mavlink"]["decode"])
    lines.append(f"  (pymavlink CRC: {crc})")
    lines.append("")
    lines.append("peers (same data, same run):")
    for name in ("ahrs_madgwick", "ahrs_ekf", "vqf", "vqf_batch"):
        e = peers.get(name, {})
        if "median_s" in e:
            lines.append(f"  {name:30s} {_fmt(e['median_s']):>10s} {_fmt(e['min_s']):>10s} {_fmt(e['max_s']):>10s}")
        else:
            lines.append(f"  {name:30s} {e.get('status', 'not installed')}")
    lines.append("")
    lines.append("targets:")
    for t in result["targets"]:
        met = {True: "met", False: "MISSED",
               None: "not assessed (another --runs)" if "batch_runs" in t["target"] else "n/a (peer not installed)"}[t["met"]]
        lines.append(f"  {t['target']:62s} {_fmt(t['ours_s']):>10s} vs {_fmt(t['limit_s']):>10s}  {met}")
    return "\n".join(lines)
