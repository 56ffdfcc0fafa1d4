"""Monte Carlo tuning of the estimators' process noise and gains (THESIS.md sections 3-4;
method, costs and a measured run: docs/tune.md).

Fast evaluation: each tuning flight is simulated once per (scenario, seed, duration) and run
once through an :class:`~quadsitl.estimation.EstimatorCore` whose attitude filter is tapped, so
the cache (``<out>/cache/*.npz``) holds exactly what the live pipeline feeds its filters (gyro,
accelerometer, *calibrated* magnetometer with NaN rows where absent, dt), the declination the
core turns their output by, the position filter's inputs (earth-frame acceleration from the DCM
attitude, GPS fixes, barometer samples) and the truth.  A trial then only runs one filter over
those arrays: no sockets, no re-simulation, the same numbers as the core (tests/test_tune.py).

Costs (averaged over the flights; attitude in degrees, biases SI, ``|.|`` the norm over the
three axes of the per-axis RMSE vectors, metrics from ``t >= mission_start_s`` as
:mod:`quadsitl.evaluation`):

* suh: eq. 3.21, ``5 |att| + |b_a| + 20 |b_g|``
* ferrarese: ``5 |att| + 20 |b_g|``
* dcm, madgwick: ``|att| + 20 |b_g|`` (both estimate a gyro bias)
* kalman: ``|p|`` (m), position filter on the DCM attitude (the thesis's set-up)

``cost="thesis"`` (attitude filters) scores a flight instead by its worst axis against the
thesis: ``max over roll/pitch/yaw of RMSE / (thesis table 3.2 or 3.3 figure for the flight's
scenario and this filter)``, so a mean below 1 means the flights meet the report's target on
average; its space adds the filter's measurement noise (Suh ``accel_noise_var``, Ferrarese
``meas_var``), because with a multirotor's accelerometer (thrust, not gravity) that is the
quantity that sets the tilt error (docs/tune.md, "Against the thesis's tables").

Determinism: every trial's parameters are drawn up front from ``SeedSequence(seed, spawn_key=
(stage, index))`` (unit-cube samples mapped into log-space boxes that depend only on earlier
stages' results), the flights from ``SeedSequence(seed)``; workers only evaluate, results are
gathered by trial key, so the outcome does not depend on ``workers`` or the executor.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
import time
import zipfile
import zlib
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import numpy as np

TUNE_FORMAT = 1
CACHE_VERSION = 1
SCENARIOS = ("thesis", "thesis-bias10")
FILTER_NAMES = ("suh", "ferrarese", "dcm", "madgwick", "kalman")
METHODS = ("staged", "de", "both")
COSTS = ("filter", "thesis")
STAGE_SHARE = (0.4, 0.35, 0.25)  # fraction of the budget per stage of the staged search


class TuneError(ValueError):
    """Bad tuning request or an unusable results file (message says what and why)."""


# --------------------------------------------------------------------------- search spaces


@dataclass(frozen=True)
class Dim:
    """One tuned parameter: dataclass ``field``, log10 bounds of the search, short label."""

    field: str
    lo: float
    hi: float
    label: str
    unit: str


@dataclass(frozen=True)
class Space:
    dims: tuple
    # stage 2 and 3 of the staged search: (dimension indices varied, half-width in decades)
    stage2: tuple
    stage3: tuple


SPACES = {
    # Suh: q1 quaternion, q2 gyro bias, q3 accel bias (thesis section 3.1.4, "Calibrazione")
    "suh": Space(
        (Dim("att_process_var", -14.0, -3.0, "q1", "1/s"),
         Dim("gyro_bias_walk_var", -14.0, -3.0, "q2", "(rad/s)^2/s"),
         Dim("accel_bias_walk_var", -14.0, -3.0, "q3", "(m/s^2)^2/s")),
        ((0, 1), 2.0), ((2,), 2.0)),
    # Ferrarese: q1 quaternion, q2 gyro bias (figure 3.6)
    "ferrarese": Space(
        (Dim("q_att", -12.0, -1.0, "q1", "1/s"), Dim("q_gyro_bias", -14.0, -3.0, "q2", "(rad/s)^2/s")),
        ((0, 1), 2.0), ((0, 1), 0.5)),
    "dcm": Space(
        (Dim("kp", -2.0, 1.0, "kp", "1/s"), Dim("ki", -5.0, 0.0, "ki", "1/s^2"),
         Dim("kp_yaw", -2.0, 1.0, "kp_yaw", "1/s"), Dim("ki_yaw", -5.0, 0.0, "ki_yaw", "1/s^2")),
        ((0, 1), 1.0), ((2, 3), 1.0)),
    "madgwick": Space(
        (Dim("beta", -4.0, 0.0, "beta", "rad/s"), Dim("zeta", -6.0, -1.0, "zeta", "rad/s^2")),
        ((0, 1), 1.0), ((0, 1), 0.3)),
    # position Kalman: the one q of section 3.2.2 (figure 3.18)
    "kalman": Space((Dim("accel_noise_psd", -4.0, 3.0, "q", "m^2/s^3"),), ((0,), 1.0), ((0,), 0.3)),
}

_LOG_FERR_SCALE = 4.698970004336019  # log10(estimators.ferrarese.NOISE_SCALE), tested

# cost="thesis": the same boxes plus the measurement noise the tilt error depends on
SPACES_THESIS = {
    "suh": Space(SPACES["suh"].dims + (Dim("accel_noise_var", -3.0, 2.5, "R_a", "(m/s^2)^2"),),
                 ((0, 1), 2.0), ((2, 3), 1.0)),
    # Ferrarese's R on the scale of its Q (estimators.ferrarese.NOISE_SCALE, 10^4.7): 1e-3..10^1.5 on
    # the gyro-noise scale
    "ferrarese": Space(SPACES["ferrarese"].dims + (Dim("meas_var", -3.0 + _LOG_FERR_SCALE, 1.5 + _LOG_FERR_SCALE, "R", "1"),),
                       ((0, 2), 2.0), ((0, 1, 2), 0.5)),
    "dcm": SPACES["dcm"],
    "madgwick": SPACES["madgwick"],
}
THESIS_COST_TEXT = "max over axes of RMSE / thesis table 3.2-3.3 figure"


def space_for(name: str, cost: str = "filter") -> Space:
    if cost not in COSTS:
        raise TuneError(f"cost: expected one of {COSTS}, got {cost!r}")
    if cost == "thesis":
        if name not in SPACES_THESIS:
            raise TuneError(f"cost 'thesis' scores attitude filters against tables 3.2-3.3; {name!r} has none")
        return SPACES_THESIS[name]
    return SPACES[name]


def cost_text(name: str, cost: str = "filter") -> str:
    return THESIS_COST_TEXT if cost == "thesis" else COST_TEXT[name]


COST_TEXT = {
    "suh": "5|att_deg| + |b_a| + 20|b_g|  (eq. 3.21)",
    "ferrarese": "5|att_deg| + 20|b_g|",
    "dcm": "|att_deg| + 20|b_g|",
    "madgwick": "|att_deg| + 20|b_g|",
    "kalman": "|p_m|",
}


def params_class(name: str):
    from estimators import dcm, ferrarese, madgwick, suh
    from estimators.position_kalman import Params as KfParams

    return {"suh": suh.SuhParams, "ferrarese": ferrarese.FerrareseParams, "dcm": dcm.DcmParams,
            "madgwick": madgwick.MadgwickParams, "kalman": KfParams}[name]


def make_params(name: str, values: dict):
    """The filter's params dataclass: defaults with ``values`` (field -> number) replaced.
    An unknown field is an error (dataclasses.replace raises TypeError)."""
    cls = params_class(name)
    try:
        return dataclasses.replace(cls(), **values)
    except TypeError as exc:
        raise TuneError(f"params for {name}: {exc}") from None


def default_values(name: str, cost: str = "filter") -> dict:
    """The tuned fields' default values (Suh's q1 default is None = 0.25 R_g T_s: its value)."""
    p = params_class(name)()
    out = {}
    for d in space_for(name, cost).dims:
        v = getattr(p, d.field)
        if v is None:  # derived defaults: Suh's q1 = 0.25 R_g T_s, Madgwick's beta from eq. 3.12
            v = {"att_process_var": "q_att", "beta": "beta_eff"}[d.field]
            v = getattr(p, v)
        out[d.field] = float(v)
    return out


def load_params_file(path):
    """Read a ``best_<filter>.json`` written by :func:`run_tune`: ``(filter name, params)``."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # json.JSONDecodeError is a ValueError
        raise TuneError(f"not a best_<filter>.json written by `quadsitl tune` ({exc})") from None
    try:
        name, values = data["filter"], data["params"]
    except (KeyError, TypeError):
        raise TuneError(f"{path}: expected keys 'filter' and 'params'") from None
    if name not in FILTER_NAMES:
        raise TuneError(f"{path}: filter: expected one of {FILTER_NAMES}, got {name!r}")
    return name, make_params(name, values)


def read_results(path) -> dict:
    """A ``tune_<filter>.json`` results file for ``--resume``; :class:`TuneError` naming the file
    when it is not one (unreadable, not JSON, or without the config and trials it records)."""
    path = Path(path)
    hint = "delete it, or run without --resume to start afresh (that overwrites it)"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:  # json.JSONDecodeError is a ValueError
        raise TuneError(f"{path}: not a valid tune results file ({exc}); {hint}") from None
    trials = data.get("trials") if isinstance(data, dict) else None
    if not (isinstance(data, dict) and isinstance(data.get("config"), dict) and isinstance(trials, list)
            and all(isinstance(t, dict) and isinstance(t.get("key"), str) and isinstance(t.get("params"), dict)
                    and isinstance(t.get("cost"), (int, float)) and "method" in t for t in trials)):
        raise TuneError(f"{path}: not a valid tune results file (expected 'config' and 'trials' with each "
                        f"trial's key, method, params and cost); {hint}")
    return data


# ------------------------------------------------------------------------------- flights


def flight_specs(seed: int, n_flights: int, duration_s: float | None, cache_dir) -> list:
    """The tuning flights: scenarios alternate thesis / thesis-bias10, seeds from
    ``SeedSequence(seed)`` (common to every trial: common random numbers)."""
    if n_flights < 1:
        raise TuneError(f"flights: expected >= 1, got {n_flights}")
    children = np.random.SeedSequence(int(seed)).spawn(n_flights)
    out = []
    for i, ss in enumerate(children):
        out.append({
            "scenario": SCENARIOS[i % len(SCENARIOS)],
            "seed": int(ss.generate_state(1)[0]),
            "duration_s": None if duration_s is None else float(duration_s),
            "cache_dir": str(cache_dir),
        })
    return out


def _core_config():
    """The core the cache is recorded with.  The cache replays a filter over its recorded inputs,
    so core-level edits of a filter's state cannot be replayed: the heading re-alignment at the
    start of the in-flight magnetometer calibration (``mag_heading_realign``) is off here, and
    tuning evaluates the filters without it (docs/tune.md).  The declination is the simulated
    world's, as in the report (docs/report.md, Definitions; the IGRF's until session 16)."""
    from quadsitl.estimation import CoreConfig
    from sitl.scenario import load_scenario

    decl = {load_scenario(n).sensors.mag.declination_deg for n in SCENARIOS}
    if len(decl) != 1:
        raise ValueError(f"the tuning scenarios {SCENARIOS} disagree on the declination: {sorted(decl)}")
    return CoreConfig(attitude=("dcm",), position="kalman", mag_heading_realign=False, declination_deg=decl.pop())


CODE_DIGEST_SOURCES = ("sitl", "estimators", "quadsitl/estimation.py", "quadsitl/evaluation.py",
                       "quadsitl/frames.py", "quadsitl/samples.py", "quadsitl/tune.py")
"""What a cached flight's arrays (and a trial's metrics) are computed by: their digest is part of
the cache key and of --resume's identity, so that a changed simulator, preset, filter or core
never serves flights recorded by another (until session 16 the key held the scenario's name
only: an edited preset or another version on a cluster worker reused stale flights)."""


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """sha1 (12 hex) over the bytes of every .py and .toml file of CODE_DIGEST_SOURCES, in path
    order (the same source gives the same digest on every machine)."""
    root = Path(__file__).resolve().parent.parent
    files = []
    for src in CODE_DIGEST_SOURCES:
        p = root / src
        files += sorted(q for q in p.rglob("*") if q.suffix in (".py", ".toml")) if p.is_dir() else [p]
    h = hashlib.sha1()
    for f in files:
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def cache_path(flight: dict) -> Path:
    key = json.dumps([CACHE_VERSION, flight["scenario"], flight["seed"], flight["duration_s"], repr(_core_config()),
                      repr(scenario_for(flight)), code_digest()])
    h = hashlib.sha1(key.encode()).hexdigest()[:10]
    d = "full" if flight["duration_s"] is None else f"{flight['duration_s']:g}s"
    return Path(flight["cache_dir"]) / f"{flight['scenario']}_{flight['seed']}_{d}_{h}.npz"


class _Tap:
    """Stands in for the core's filter: records exactly what the core feeds it, forwards."""

    def __init__(self, inner, n: int):
        self._inner = inner
        self.g = np.full((n, 3), np.nan)
        self.a = np.full((n, 3), np.nan)
        self.m = np.full((n, 3), np.nan)
        self.r = np.full((n, 3), np.nan)
        self.dt = np.full(n, np.nan)
        self.k = 0

    def update(self, gyro_b, accel_b, mag_b, dt, accel_ref_n=None):
        k = self.k
        self.g[k] = gyro_b
        self.a[k] = accel_b
        if mag_b is not None:
            self.m[k] = mag_b
        if accel_ref_n is not None:
            self.r[k] = accel_ref_n
        self.dt[k] = dt
        self.k += 1
        return self._inner.update(gyro_b, accel_b, mag_b, dt, accel_ref_n)

    def turn_heading(self, delta_rad):
        raise RuntimeError("the tuning cache cannot replay a core-level heading turn (mag_heading_realign)")

    def shift_gyro_bias(self, delta_b):
        raise RuntimeError("the tuning cache cannot replay a core-level gyro-bias shift (rest_calibration_s)")

    def __getattr__(self, name):
        return getattr(self._inner, name)


def scenario_for(flight: dict):
    from sitl.scenario import load_scenario

    sc = load_scenario(flight["scenario"])
    ch = {"seed": int(flight["seed"])}
    if flight["duration_s"] is not None:
        ch["duration_s"] = float(flight["duration_s"])
    return sc.replace(**ch)


def record_cached_flight(flight: dict) -> dict:
    """Simulate one flight, run the live core over it and return the arrays the cache keeps."""
    from estimators.position import earth_accel
    from quadsitl.estimation import EstimatorCore
    from quadsitl.evaluation import record_flight

    sc = scenario_for(flight)
    rec = record_flight(sc)
    n = len(rec.frames)
    core = EstimatorCore(_core_config())
    tap = _Tap(core.filters["dcm"], n)
    core.filters["dcm"] = tap
    decl = np.empty(n)
    q_dcm = np.empty((n, 4))
    a_n = np.full((n, 3), np.nan)
    p_core = np.empty((n, 3))
    gps_rows, baro_rows = [], []
    for i, fr in enumerate(rec.frames):
        out = core.process(fr.imu, fr.mag, fr.baro, fr.gps)
        if core.filters.get("dcm") is not tap or tap.k != i + 1:
            raise RuntimeError(
                f"flight {flight}: the core rebuilt its filters at frame {i} (counters {core.counters}); "
                "the tuning cache assumes one uninterrupted filter run")
        decl[i] = core.declination_rad
        q_dcm[i] = out.attitude["dcm"]
        if np.all(np.isfinite(fr.imu.accel_b)):
            a_n[i] = earth_accel(q_dcm[i], fr.imu.accel_b)
        p_core[i] = out.p_n
        if fr.gps is not None:
            g = fr.gps
            gps_rows.append([i, g.t_s, g.fix_type, g.lat_deg, g.lon_deg, g.alt_m, *np.asarray(g.v_n, float),
                             g.eph_m, g.epv_m, g.satellites, g.hdop, g.utc_s])
        if fr.baro is not None:
            b = fr.baro
            baro_rows.append([i, b.t_s, b.pressure_pa, b.temperature_k, b.pressure_alt_m])
    pf = core.position
    o = getattr(pf, "origin", None)
    tr = rec.truth
    return {
        "t_s": tr["t_s"], "q_true": tr["q_nb"], "p_true": tr["p_n"], "v_true": tr["v_n"],
        "bg_true": tr["gyro_bias_b"], "ba_true": tr["accel_bias_b"],
        "gyro_b": tap.g, "accel_b": tap.a, "mag_b": tap.m, "ref_n": tap.r, "dt": tap.dt,
        "declination_rad": decl, "inclination_rad": np.array(core.inclination_rad),
        "q_dcm": q_dcm, "a_n": a_n, "p_core": p_core,
        "gps": np.array(gps_rows, float).reshape(-1, 14), "baro": np.array(baro_rows, float).reshape(-1, 5),
        "origin": np.array(sc.environment.origin, float),
        "pf_origin": np.array([o.lat_deg, o.lon_deg, o.alt_m] if o is not None else [np.nan] * 3),
        "mission_start_s": np.array(rec.mission_start_s),
    }


_LOADED: dict = {}
# the arrays a cache file holds (record_cached_flight's keys): a file without one is damaged
CACHE_ARRAYS = ("t_s", "q_true", "p_true", "v_true", "bg_true", "ba_true", "gyro_b", "accel_b", "mag_b", "ref_n",
                "dt", "declination_rad", "inclination_rad", "q_dcm", "a_n", "p_core", "gps", "baro", "origin",
                "pf_origin", "mission_start_s")
# what numpy and zipfile raise on a truncated or overwritten .npz
_BAD_NPZ = (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, zlib.error)


def _cache_problem(path: Path) -> str | None:
    """Why the cache file at ``path`` is unusable (truncated, not a zip, a member damaged or
    missing), or None when it is sound. Reads the members' checksums, not the arrays."""
    try:
        with zipfile.ZipFile(path) as zf:
            damaged = zf.testzip()
            names = set(zf.namelist())
    except _BAD_NPZ as exc:
        return f"{type(exc).__name__}: {exc}"
    if damaged is not None:
        return f"member {damaged} fails its checksum"
    missing = [k for k in CACHE_ARRAYS if f"{k}.npy" not in names]
    return f"without the array(s) {', '.join(missing)}" if missing else None


def _warn_rebuild(path: Path, why: str) -> None:
    import sys

    print(f"quadsitl tune: warning: cache file {path} is damaged ({why}); rebuilding it", file=sys.stderr)


def _write_cache(flight: dict, path: Path) -> None:
    data = record_cached_flight(flight)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    np.savez(tmp, **data)
    os.replace(tmp, path)


def prepare_flight(flight: dict) -> str:
    """Make sure the flight's cache file exists and is sound (simulate it if not, and again over
    a damaged file, with a one-line warning on stderr: it is a cache); returns its path.
    Top-level and picklable: what a worker runs when the cache is not on its file system."""
    path = cache_path(flight)
    if path.exists():
        why = _cache_problem(path)
        if why is None:
            return str(path)
        _warn_rebuild(path, why)
    _write_cache(flight, path)
    return str(path)


def _read_cache(path: Path) -> dict:
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    missing = [k for k in CACHE_ARRAYS if k not in data]
    if missing:
        raise KeyError(f"without the array(s) {', '.join(missing)}")
    return data


def load_flight(flight: dict) -> dict:
    key = str(cache_path(flight))
    if key not in _LOADED:
        path = Path(prepare_flight(flight))
        try:
            data = _read_cache(path)
        except _BAD_NPZ as exc:  # damaged in a way the checksums do not show: rebuild once
            _warn_rebuild(path, f"{type(exc).__name__}: {exc}")
            _write_cache(flight, path)
            data = _read_cache(path)
        if len(_LOADED) >= 8:
            _LOADED.pop(next(iter(_LOADED)))
        _LOADED[key] = data
    return _LOADED[key]


# ------------------------------------------------------------------------------ evaluation


def _rms(x) -> np.ndarray:
    return np.sqrt(np.nanmean(np.square(x), axis=0))


def _yaw_rotate_v(decl, q) -> np.ndarray:
    """``[cos(d/2), 0, 0, sin(d/2)] (x) q`` per row: magnetic-frame attitude to true north."""
    c, s = np.cos(0.5 * decl), np.sin(0.5 * decl)
    w, x, y, z = q.T
    return np.stack([c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w], axis=1)


def _attitude_filter(name: str, params, inclination_rad: float):
    from quadsitl.estimation import ATTITUDE_FILTERS

    p = dataclasses.replace(params, mag_declination_rad=0.0, mag_inclination_rad=float(inclination_rad))
    return ATTITUDE_FILTERS[name][1](p)


def run_attitude(name: str, params, fl: dict) -> tuple:
    """The streaming filter over a cached flight as the core runs it: ``(q_true_north[N,4],
    gyro_bias[N,3], accel_bias[N,3] or None)``."""
    f = _attitude_filter(name, params, fl["inclination_rad"])
    g, a, m, r, dt = fl["gyro_b"], fl["accel_b"], fl["mag_b"], fl["ref_n"], fl["dt"]
    n = len(dt)
    has_m = ~np.all(np.isnan(m), axis=1)
    has_r = ~np.all(np.isnan(r), axis=1)
    q = np.empty((n, 4))
    bg = np.empty((n, 3))
    ba = np.empty((n, 3)) if hasattr(f, "accel_bias_b") else None
    for k in range(n):
        f.update(g[k], a[k], m[k] if has_m[k] else None, float(dt[k]), r[k] if has_r[k] else None)
        q[k] = f.q_nb
        bg[k] = f.gyro_bias_b
        if ba is not None:
            ba[k] = f.accel_bias_b
    return _yaw_rotate_v(fl["declination_rad"], q), bg, ba


def run_attitude_runs(name: str, params, flights: list) -> np.ndarray:
    """DCM / Madgwick over several cached flights at once (``batch_runs``, leading run axis):
    ``q_true_north[R, N, 4]``. The flights must share their dt series."""
    from estimators import dcm, madgwick

    mod = {"dcm": dcm, "madgwick": madgwick}[name]
    incl = {float(fl["inclination_rad"]) for fl in flights}
    if len(incl) != 1:
        raise TuneError(f"run_attitude_runs: flights reference different inclinations {sorted(incl)}")
    dt = flights[0]["dt"]
    for fl in flights[1:]:
        if fl["dt"].shape != dt.shape or not np.array_equal(fl["dt"], dt):
            raise TuneError("run_attitude_runs: flights do not share one dt series")
    p = dataclasses.replace(params, mag_declination_rad=0.0, mag_inclination_rad=incl.pop())
    ref = np.stack([fl["ref_n"] for fl in flights])
    q = mod.batch_runs(p, np.stack([fl["gyro_b"] for fl in flights]), np.stack([fl["accel_b"] for fl in flights]),
                       np.stack([fl["mag_b"] for fl in flights]), dt,
                       None if np.all(np.isnan(ref)) else ref)
    return np.stack([_yaw_rotate_v(fl["declination_rad"], q[i]) for i, fl in enumerate(flights)])


def run_position(params, fl: dict) -> np.ndarray:
    """The position Kalman filter over a cached flight as the core runs it (DCM attitude):
    ``p_n[N, 3]`` in the scenario-origin NED frame."""
    from estimators.position_kalman import PositionKalman
    from quadsitl.frames import geodetic_to_ned
    from quadsitl.samples import BaroSample, GpsFix

    pf = PositionKalman(params)
    a_n, dt = fl["a_n"], fl["dt"]
    n = len(dt)
    gps = {int(r[0]): GpsFix(t_s=float(r[1]), fix_type=int(r[2]), lat_deg=float(r[3]), lon_deg=float(r[4]),
                             alt_m=float(r[5]), v_n=np.array(r[6:9]), eph_m=float(r[9]), epv_m=float(r[10]),
                             satellites=int(r[11]), hdop=float(r[12]), utc_s=float(r[13]))
           for r in fl["gps"]}
    baro = {int(r[0]): BaroSample(t_s=float(r[1]), pressure_pa=float(r[2]), temperature_k=float(r[3]),
                                  pressure_alt_m=float(r[4])) for r in fl["baro"]}
    fin = np.all(np.isfinite(a_n), axis=1)
    p = np.empty((n, 3))
    for k in range(n):
        if fin[k]:
            pf.predict(a_n[k], float(dt[k]))
        if k in gps:
            pf.fuse_gps(gps[k])
        if k in baro:
            pf.fuse_baro(baro[k])
        p[k] = pf.p_n
    o = pf.origin
    if o is not None:
        p = p + geodetic_to_ned(o.lat_deg, o.lon_deg, o.alt_m, tuple(fl["origin"]))
    return p


def attitude_metrics(name: str, fl: dict, q, bg, ba) -> dict:
    from quadsitl.frames import euler_error

    m = fl["t_s"] >= float(fl["mission_start_s"])
    att = _rms(np.degrees(euler_error(q[m], fl["q_true"][m])))
    g = _rms(bg[m] - fl["bg_true"][m])
    out = {"att_rmse_deg": att.tolist(), "gyro_bias_rmse": g.tolist()}
    if ba is not None:
        out["accel_bias_rmse"] = _rms(ba[m] - fl["ba_true"][m]).tolist()
    return out


def cost_of(name: str, metrics: dict, cost: str = "filter", scenario: str | None = None) -> float:
    """The filter's tuning cost from one flight's metrics (module docstring); ``cost="thesis"``
    needs the flight's ``scenario``."""
    if cost == "thesis":
        from quadsitl.thesis_tables import THESIS_ATTITUDE_RMSE_DEG

        try:
            ref = THESIS_ATTITUDE_RMSE_DEG[scenario][name]
        except KeyError:
            raise TuneError(f"cost 'thesis': no thesis figure for {name!r} on scenario {scenario!r}") from None
        return float(max(a / ref[k] for a, k in zip(metrics["att_rmse_deg"], ("roll", "pitch", "yaw"))))
    if name == "kalman":
        return float(np.linalg.norm(metrics["pos_rmse_m"]))
    att = np.linalg.norm(metrics["att_rmse_deg"])
    bg = np.linalg.norm(metrics["gyro_bias_rmse"])
    if name == "suh":
        from quadsitl.evaluation import suh_cost

        return suh_cost(metrics["att_rmse_deg"], metrics["accel_bias_rmse"], metrics["gyro_bias_rmse"])
    if name == "ferrarese":
        return float(5.0 * att + 20.0 * bg)
    return float(att + 20.0 * bg)


def evaluate_task(filter_name: str, params: dict, flight: dict, cost: str = "filter") -> dict:
    """One (trial, flight) evaluation: ``{'cost': float, 'metrics': dict}``. Top-level and
    picklable: the function every executor (process pool, dask) runs unchanged."""
    fl = load_flight(flight)
    p = make_params(filter_name, params)
    if filter_name == "kalman":
        pos = run_position(p, fl)
        m = fl["t_s"] >= float(fl["mission_start_s"])
        metrics = {"pos_rmse_m": _rms(pos[m] - fl["p_true"][m]).tolist()}
    else:
        q, bg, ba = run_attitude(filter_name, p, fl)
        metrics = attitude_metrics(filter_name, fl, q, bg, ba)
    c = cost_of(filter_name, metrics, cost, flight["scenario"])
    if not math.isfinite(c):
        c = 1e9  # a diverged filter: worst, but still comparable and JSON-safe
    return {"cost": c, "metrics": metrics, "code": code_digest()}  # the worker's: checked by the client


# ------------------------------------------------------------------------------ executors


class SerialExecutor:
    """In-process executor with the concurrent.futures ``submit`` / ``shutdown`` interface."""

    def submit(self, fn, *args, **kwargs) -> Future:
        fut = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except Exception as exc:  # handed to the caller through the future, as a pool does
            fut.set_exception(exc)
        return fut

    def shutdown(self, wait=True, cancel_futures=False):
        pass


def make_executor(spec: str, workers: int):
    """``'local'``: a ProcessPoolExecutor of ``workers`` (in-process for 1);
    ``'dask:local'``: an in-process dask LocalCluster; ``'dask:ADDRESS'``: a running scheduler.
    Returns ``(executor, close)``."""
    if spec == "local":
        if workers <= 1:
            ex = SerialExecutor()
            return ex, ex.shutdown
        from concurrent.futures import ProcessPoolExecutor

        ex = ProcessPoolExecutor(max_workers=workers)
        return ex, lambda: ex.shutdown(wait=True, cancel_futures=True)
    if spec.startswith("dask:"):
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError:
            raise TuneError("--executor dask:...: dask is not installed (pip install 'quadsitl[cluster]')") from None
        addr = spec[5:]
        if addr == "local":
            cluster = LocalCluster(n_workers=1, threads_per_worker=max(1, workers), processes=False,
                                   dashboard_address=None)
            client = Client(cluster)
        else:
            cluster = None
            client = Client(addr)
        ex = client.get_executor()

        def close():
            client.close()
            if cluster is not None:
                cluster.close()

        return ex, close
    raise TuneError(f"executor: expected 'local', 'dask:local' or 'dask:ADDRESS', got {spec!r}")


# ----------------------------------------------------------------------------- the ledger


class _Stop(Exception):
    """The ``stop_after`` limit of new trials was reached (a simulated interruption)."""


@dataclass
class TuneConfig:
    filter: str
    trials: int
    seed: int = 0
    flights: int = 2
    duration_s: float | None = None
    method: str = "both"
    out_dir: str = "tune"
    cache_dir: str | None = None  # flights cache; None = <out_dir>/cache
    cost: str = "filter"  # "filter" (the costs above) or "thesis" (worst axis / thesis figure)

    def __post_init__(self):
        if self.filter not in FILTER_NAMES:
            raise TuneError(f"filter: expected one of {FILTER_NAMES}, got {self.filter!r}")
        space_for(self.filter, self.cost)  # raises on an unknown cost or kalman with "thesis"
        if self.method not in METHODS:
            raise TuneError(f"method: expected one of {METHODS}, got {self.method!r}")
        if not (isinstance(self.trials, int) and self.trials >= 3):
            raise TuneError(f"trials: expected an integer >= 3 (one per stage), got {self.trials!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and 15.0 <= self.duration_s <= 1e6):
            raise TuneError(f"duration: expected a finite number of seconds in [15, 1e6] (take-off and settling "
                            f"last 12.4 s), got {self.duration_s}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise TuneError(f"seed: expected an integer >= 0, got {self.seed!r}")

    def identity(self) -> dict:
        """What must match for --resume to continue a results file."""
        out = {"format": TUNE_FORMAT, "filter": self.filter, "trials": self.trials, "seed": self.seed,
               "flights": self.flights, "duration_s": self.duration_s, "method": self.method,
               "code": code_digest()}
        if self.cost != "filter":  # results files written before the option stay resumable
            out["cost"] = self.cost
        return out

    @property
    def space(self) -> Space:
        return space_for(self.filter, self.cost)

    @property
    def results_path(self) -> Path:
        return Path(self.out_dir) / f"tune_{self.filter}.json"


class Runner:
    """Evaluates batches of trials through an executor, keeps every result by key, writes the
    results file after every batch; ``stop_after`` new trials then raises :class:`_Stop`."""

    def __init__(self, cfg: TuneConfig, executor, flights: list, resume: bool, stop_after=None, progress=None):
        self.cfg = cfg
        self.ex = executor
        self.flights = flights
        self.trials: dict = {}
        self.stop_after = stop_after
        self.new = 0
        self.progress = progress
        self.t0 = time.monotonic()
        path = cfg.results_path
        if resume and path.exists():
            data = read_results(path)
            got, want = data.get("config") or {}, cfg.identity()
            if {k: v for k, v in got.items() if k != "code"} == {k: v for k, v in want.items() if k != "code"} \
                    and got.get("code") != want["code"]:
                raise TuneError(f"{path}: written by other source code (digest {got.get('code', 'none: before session 16')}"
                                f", here {want['code']}): its trials cannot be resumed; start afresh in another --out")
            if got != want:
                raise TuneError(f"{path}: written for {got}, asked to resume {want}")
            self.trials = {t["key"]: t for t in data["trials"]}

    @property
    def best(self):
        done = [t for t in self.trials.values() if t["method"] != "reference"]
        return min(done, key=lambda t: (t["cost"], t["key"])) if done else None

    def evaluate(self, items: list, method: str, stage) -> list:
        """``items``: [(key, params dict)]; returns their trial records in order."""
        todo = [(k, p) for k, p in items if k not in self.trials]
        for k, p in items:
            if k in self.trials:
                old = self.trials[k]["params"]
                if any(not math.isclose(old[f], v, rel_tol=1e-12) for f, v in p.items()):
                    raise TuneError(f"results file: trial {k} was run with {old}, now drawn as {p}")
        stop = False
        counted = method != "reference"
        if counted and self.stop_after is not None and self.new + len(todo) > self.stop_after:
            todo = todo[: max(0, self.stop_after - self.new)]
            stop = True
        futs = [[self.ex.submit(evaluate_task, self.cfg.filter, p, fl, self.cfg.cost) for fl in self.flights]
                for _, p in todo]
        try:
            for (k, p), fs in zip(todo, futs):
                res = [f.result() for f in fs]
                other = {r.get("code", code_digest()) for r in res} - {code_digest()}
                if other:  # a worker (dask, another machine) with other source: its costs are not ours
                    raise TuneError(f"a worker runs other code (source digest {', '.join(sorted(other))}, here "
                                    f"{code_digest()}): install the same version of quadsitl on every worker")
                self.trials[k] = {
                    "key": k, "method": method, "stage": stage, "params": p,
                    "cost": float(np.mean([r["cost"] for r in res])),
                    "flight_costs": [r["cost"] for r in res],
                    "metrics": _mean_metrics([r["metrics"] for r in res]),
                }
                if counted:
                    self.new += 1
                if self.progress is not None and counted:
                    self.progress(1, self.best)
        finally:
            self.save()
        if stop:
            raise _Stop()
        return [self.trials[k] for k, _ in items]

    def save(self) -> None:
        path = self.cfg.results_path
        path.parent.mkdir(parents=True, exist_ok=True)
        trials = sorted(self.trials.values(), key=lambda t: t["key"])
        data = {"config": self.cfg.identity(), "flights": [_public(f) for f in self.flights],
                "cost": cost_text(self.cfg.filter, self.cfg.cost), "trials": trials,
                "elapsed_s_this_session": round(time.monotonic() - self.t0, 3)}
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(data, indent=1), encoding="utf-8")
        os.replace(tmp, path)


def _mean_metrics(ms: list) -> dict:
    return {k: np.mean([m[k] for m in ms], axis=0).tolist() for k in ms[0]}


def _public(flight: dict) -> dict:
    return {k: v for k, v in flight.items() if k != "cache_dir"}


# ------------------------------------------------------------------------------- searches


def _unit(seed: int, key: tuple, ndim: int) -> np.ndarray:
    ss = np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key))
    return np.random.default_rng(ss).random(ndim)


def _values(sp: Space, x_log10) -> dict:
    return {d.field: float(10.0 ** x) for d, x in zip(sp.dims, x_log10)}


def _log10_of(sp: Space, values: dict) -> np.ndarray:
    return np.array([math.log10(values[d.field]) for d in sp.dims])


def stage_budgets(n: int) -> tuple:
    n1 = max(1, int(round(STAGE_SHARE[0] * n)))
    n2 = max(1, int(round(STAGE_SHARE[1] * n)))
    n3 = n - n1 - n2
    if n3 < 1:
        n1, n2, n3 = n - 2, 1, 1
    return n1, n2, n3


def staged_search(run: Runner) -> dict:
    """The thesis's three-stage random search (section 3.1.4): (1) every parameter log-uniform
    over its whole box; (2) the ``stage2`` parameters log-uniform within +-w decades of the best
    so far, the others held at it; (3) the same for ``stage3``."""
    sp = run.cfg.space
    lo = np.array([d.lo for d in sp.dims])
    hi = np.array([d.hi for d in sp.dims])
    ndim = len(sp.dims)
    budgets = stage_budgets(run.cfg.trials)
    best_x = None
    best_cost = math.inf
    idx = 0
    for stage, nb in enumerate(budgets, start=1):
        if stage == 1:
            box_lo, box_hi = lo, hi
        else:
            dims, w = (sp.stage2, sp.stage3)[stage - 2]
            box_lo, box_hi = best_x.copy(), best_x.copy()
            for j in dims:
                box_lo[j] = max(lo[j], best_x[j] - w)
                box_hi[j] = min(hi[j], best_x[j] + w)
        items = []
        for i in range(nb):
            u = _unit(run.cfg.seed, (1, stage, i), ndim)
            x = box_lo + u * (box_hi - box_lo)
            items.append((f"staged/{stage}/{idx:05d}", _values(sp, x)))
            idx += 1
        for t in run.evaluate(items, "staged", stage):
            if t["cost"] < best_cost:
                best_cost, best_x, best_params = t["cost"], _log10_of(sp, t["params"]), t["params"]
    # the trial's own values: 10 ** log10(v) is off by an ulp for ~0.1 % of values, and the best
    # trial's lookup by its values then raised KeyError after the whole search (session 16)
    return {"best_params": best_params, "best_cost": best_cost, "evaluations": sum(budgets)}


def de_search(run: Runner) -> dict:
    """scipy differential evolution in log10 space over the same boxes, fixed seed, at most
    ``trials`` evaluations (population ``S``, ``trials // S - 1`` generations, no polish);
    each generation is one batch through the executor (``workers=`` a map)."""
    from scipy.optimize import differential_evolution

    sp = run.cfg.space
    ndim = len(sp.dims)
    n = run.cfg.trials
    pop = max(5, min(5 * ndim, n // 4))
    if pop > n:
        raise TuneError(f"trials: differential evolution needs at least 5 evaluations, got {n}")
    gens = n // pop - 1
    counter = [0]

    def mapper(func, xs):
        xs = [np.asarray(x, float) for x in xs]
        items = []
        for x in xs:
            items.append((f"de/{counter[0]:05d}", _values(sp, x)))
            counter[0] += 1
        return [t["cost"] for t in run.evaluate(items, "de", None)]

    def objective(x):  # never called directly: the mapper evaluates through the executor
        raise AssertionError("objective called outside the mapper")

    from scipy.stats import qmc

    rng = np.random.default_rng(np.random.SeedSequence(int(run.cfg.seed), spawn_key=(2,)))
    lo = np.array([d.lo for d in sp.dims])
    hi = np.array([d.hi for d in sp.dims])
    # explicit Latin-hypercube population: exactly ``pop`` members (scipy's popsize is per dim)
    init = lo + qmc.LatinHypercube(d=ndim, rng=rng).random(pop) * (hi - lo)
    res = differential_evolution(
        objective, list(zip(lo, hi)), maxiter=max(gens, 0), init=init, rng=rng, polish=False,
        updating="deferred", workers=mapper, tol=0.0, atol=0.0,
    )
    # the best point evaluated (res.x is the best of the final population, the same point)
    de_trials = [t for k, t in run.trials.items() if k.startswith("de/") and int(k[3:]) < counter[0]]
    best = min(de_trials, key=lambda t: (t["cost"], t["key"]))
    del res
    return {"best_params": best["params"], "best_cost": best["cost"], "evaluations": counter[0]}


def run_tune(cfg: TuneConfig, executor, resume: bool = False, stop_after=None, progress=None,
             flights_progress=None) -> dict:
    """The whole tuning: flights, reference costs (defaults, and the thesis's values where it
    gives them), the chosen searches; writes ``tune_<filter>.json`` after every batch and
    ``best_<filter>.json``; returns the summary (no wall-clock values). ``flights_progress(done,
    total)`` is called as the flights not yet in the cache are simulated (before any trial)."""
    out = Path(cfg.out_dir)
    flights = flight_specs(cfg.seed, cfg.flights, cfg.duration_s, cfg.cache_dir or (out / "cache"))
    # simulate each flight once, in parallel, before any trial
    missing = [not cache_path(fl).exists() for fl in flights]
    if flights_progress is not None and any(missing):
        flights_progress(0, sum(missing))
    done = 0
    for was_missing, f in zip(missing, [executor.submit(prepare_flight, fl) for fl in flights]):
        f.result()
        if was_missing and flights_progress is not None:
            done += 1
            flights_progress(done, sum(missing))
    run = Runner(cfg, executor, flights, resume, stop_after, progress)
    name = cfg.filter
    refs = {"default": default_values(name, cfg.cost)}
    if name == "suh":
        from estimators.suh import SuhParams

        for label, p in (("suh_original", SuhParams.original()), ("thesis_monte_carlo", SuhParams.thesis_monte_carlo())):
            refs[label] = {d.field: float(p.q_att if d.field == "att_process_var" else getattr(p, d.field))
                           for d in cfg.space.dims}
    elif name == "ferrarese":
        from estimators.ferrarese import FerrareseParams

        p = FerrareseParams.thesis()
        refs["thesis"] = {d.field: float(getattr(p, d.field)) for d in cfg.space.dims}
    ref_trials = run.evaluate([(f"ref/{k}", v) for k, v in refs.items()], "reference", None)
    before = ref_trials[0]
    methods = {}
    if cfg.method in ("staged", "both"):
        methods["staged"] = staged_search(run)
    if cfg.method in ("de", "both"):
        methods["de"] = de_search(run)
    for m in methods.values():
        m["improvement_pct"] = round(100.0 * (1.0 - m["best_cost"] / before["cost"]), 3)
    best_method = min(methods, key=lambda k: (methods[k]["best_cost"], k))
    best = methods[best_method]
    summary = {
        "filter": name,
        "cost": cfg.cost,
        "cost_function": cost_text(name, cfg.cost),
        "seed": cfg.seed,
        "trials_per_method": cfg.trials,
        "flights": [_public(f) for f in flights],
        "n_flights": len(flights),
        "evaluations": {"trials": sum(m["evaluations"] for m in methods.values()), "references": len(refs),
                        "filter_runs": (sum(m["evaluations"] for m in methods.values()) + len(refs)) * len(flights)},
        "params_before": refs["default"],
        "cost_before": before["cost"],
        "references": {t["key"][4:]: {"params": t["params"], "cost": t["cost"], "metrics": t["metrics"]}
                       for t in ref_trials},
        "methods": methods,
        "best_method": best_method,
        "best_params": best["best_params"],
        "cost_after": best["best_cost"],
        "best_metrics": run.trials[_key_of(run, best["best_params"])]["metrics"],
    }
    # the best trial is written even when it is worse than the defaults (the search's result, for
    # the record), flagged so that nobody takes it for an improvement (docs/tune.md, "Output")
    beat = best["best_cost"] < before["cost"]
    summary["beat_defaults"] = beat
    best_file = out / f"best_{name}.json"
    record = {
        "filter": name, "params_class": f"{params_class(name).__module__}.{params_class(name).__name__}",
        "params": best["best_params"], "cost": best["best_cost"], "cost_before": before["cost"],
        "beat_defaults": beat,
        "cost_kind": cfg.cost, "cost_function": cost_text(name, cfg.cost),
        "usage": "dataclasses.replace(<params class>(), **params); quadsitl.tune.load_params_file(path)",
    }
    if not beat:
        record["note"] = (f"no trial beat the defaults (cost {before['cost']:.5g}): these are the best trial's "
                          f"params (cost {best['best_cost']:.5g}), not an improvement; keep the defaults")
    best_file.write_text(json.dumps(record, indent=1), encoding="utf-8")
    summary["best_params_file"] = best_file.name
    return summary


def _key_of(run: Runner, params: dict) -> str:
    for k, t in sorted(run.trials.items()):
        if t["params"] == params and t["method"] != "reference":
            return k
    raise KeyError(params)


# ---------------------------------------------------------------------------------- plots


def axis_label(d: Dim) -> str:
    """A parameter's axis label: its short name, the dataclass field where that differs (Suh's
    'q1 = att_process_var'), and the unit once: 'beta [rad/s]', not 'beta = beta [rad/s]'."""
    name = d.label if d.label == d.field else f"{d.label} = {d.field}"
    return f"{name} [{d.unit}]"


def fit_suptitle(fig, text: str, fontsize: float = 10.0, margin: float = 0.02):
    """``fig.suptitle(text)`` wrapped (textwrap, at word boundaries) so that every line fits the
    figure's width less ``margin`` on each side, then ``tight_layout`` with room for it. A
    one-parameter landscape is 4.2 in wide and a long title was cut off at both edges."""
    import textwrap

    get = getattr(fig.canvas, "get_renderer", None)
    if get is None:  # a canvas without a renderer of its own: measure on Agg's
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        get = FigureCanvasAgg(fig).get_renderer
    renderer = get()
    room = fig.bbox.width * (1.0 - 2.0 * margin)
    # first guess from the width: an average character of DejaVu Sans is about 0.6 em
    width = max(20, int(room / (0.6 * fontsize * fig.dpi / 72.0)))
    title = None
    while True:
        wrapped = "\n".join(textwrap.wrap(text, width=width)) or text
        if title is None:
            title = fig.suptitle(wrapped, fontsize=fontsize)
        else:
            title.set_text(wrapped)
        if title.get_window_extent(renderer).width <= room or width <= 20:
            break
        width -= 4
    fig.tight_layout()  # makes room above the axes for the title's lines
    return title


def plot_landscape(cfg: TuneConfig, summary: dict) -> list:
    """PNG figures of the cost landscape from the results file: cost vs each parameter (figures
    3.1, 3.2, 3.18), and for Ferrarese cost over (q1, q2) log-log (figure 3.6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = json.loads(cfg.results_path.read_text(encoding="utf-8"))
    trials = [t for t in data["trials"] if t["method"] != "reference"]
    name = cfg.filter
    dims = cfg.space.dims
    out = Path(cfg.out_dir)
    files = []
    groups = {}
    for t in trials:
        lab = "DE" if t["method"] == "de" else f"stage {t['stage']}"
        groups.setdefault(lab, []).append(t)
    fig, axes = plt.subplots(1, len(dims), figsize=(4.2 * len(dims), 3.8), squeeze=False)
    costs = np.array([t["cost"] for t in trials])
    top = np.nanpercentile(costs, 90) if len(costs) else 1.0
    for ax, d in zip(axes[0], dims):
        for (lab, ts), mk in zip(sorted(groups.items()), "o^sv"):
            ax.scatter([t["params"][d.field] for t in ts], [t["cost"] for t in ts], s=14, marker=mk,
                       alpha=0.7, label=lab)
        ax.axvline(summary["params_before"][d.field], color="grey", ls=":", label="default")
        ax.axhline(summary["cost_before"], color="grey", ls="--", lw=0.8, label="defaults' cost")
        ax.scatter([summary["best_params"][d.field]], [summary["cost_after"]], marker="*", s=160, color="k",
                   zorder=5, label="best")
        ax.set_xscale("log")
        ax.set_xlabel(axis_label(d))
        ax.set_ylim(min(costs.min() if len(costs) else 0, summary["cost_after"], summary["cost_before"]) * 0.95,
                    max(top, summary["cost_before"]) * 1.1)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel(f"cost {cost_text(name, cfg.cost)}")
    axes[0][-1].legend(fontsize=7)
    beat = summary["cost_after"] < summary["cost_before"]
    hidden = int(np.sum(costs > max(top, summary["cost_before"]) * 1.1)) if len(costs) else 0
    fit_suptitle(fig, f"{name}: cost over {summary['n_flights']} flight(s): defaults {summary['cost_before']:.4g}, "
                 + (f"best {summary['cost_after']:.4g}" if beat else
                    f"no trial beat them (best trial {summary['cost_after']:.4g})")
                 + (f"; {hidden} trial(s) above the axis (it ends at 1.1 x the larger of the 90th percentile and the defaults' cost)" if hidden else ""),
                 fontsize=10)
    p = out / f"tune_{name}_landscape.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    files.append(p.name)
    if len(dims) == 2:
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        x = [t["params"][dims[0].field] for t in trials]
        y = [t["params"][dims[1].field] for t in trials]
        sc = ax.scatter(x, y, c=np.minimum(costs, top), s=22, cmap="viridis_r")
        fig.colorbar(sc, ax=ax, label="cost")
        ax.scatter([summary["best_params"][dims[0].field]], [summary["best_params"][dims[1].field]], marker="*",
                   s=200, color="r", label="best")
        ax.scatter([summary["params_before"][dims[0].field]], [summary["params_before"][dims[1].field]], marker="x",
                   s=80, color="k", label="default")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{dims[0].label} [{dims[0].unit}]")
        ax.set_ylabel(f"{dims[1].label} [{dims[1].unit}]")
        ax.legend(fontsize=7)
        ax.set_title(f"{name}: cost over ({dims[0].label}, {dims[1].label})", fontsize=10)
        fig.tight_layout()
        p = out / f"tune_{name}_{dims[0].label}{dims[1].label}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        files.append(p.name)
    return files


__all__ = [
    "TuneError", "Dim", "Space", "SPACES", "SPACES_THESIS", "COSTS", "COST_TEXT", "space_for", "cost_text",
    "FILTER_NAMES", "TuneConfig", "Runner", "params_class",
    "make_params", "default_values", "load_params_file", "flight_specs", "cache_path", "record_cached_flight",
    "prepare_flight", "load_flight", "run_attitude", "run_attitude_runs", "run_position", "attitude_metrics",
    "cost_of", "evaluate_task", "SerialExecutor", "make_executor", "staged_search", "de_search", "run_tune",
    "plot_landscape", "stage_budgets",
]
