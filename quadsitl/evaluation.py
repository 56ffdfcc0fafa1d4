"""In-process flights (no sockets) and the thesis's comparison metrics (THESIS.md sections 3-4).

A flight is the simulator fed frame by frame into an :class:`~quadsitl.estimation.EstimatorCore`,
exactly what ``quadsitl fly`` does over UDP, minus the wire.  With the controller on the truth
(the thesis's set-up) the sensor stream does not depend on the estimator, so a flight can be
*recorded* once (:func:`record_flight`) and *replayed* through several core configurations
(:func:`replay`); :func:`run_flight` does one or the other.

Conventions (docs/report.md):

* Settling: every metric is taken over ``t >= settle_s``; the default is the plan's
  ``mission_start_s`` (end of the take-off plus its settle time: 12.375 s for ``thesis``).
* Attitude error per axis: :func:`quadsitl.frames.euler_error` (ZYX roll, pitch, yaw, each wrapped),
  RMS in degrees.
* Positions are compared in the scenario-origin NED frame: a position filter's estimate, which
  lives in the frame of its first GPS fix, is shifted back by that origin's offset; GPS alone is
  each fix converted with :func:`quadsitl.frames.geodetic_to_ned` from the scenario origin and
  scored at the fix epochs against the truth of the same frame.
* Suh's cost (eq. 3.21): ``e = 5 |rmse_att| + |rmse_bias_acc| + 20 |rmse_bias_gyro|`` with ``|.|``
  the Euclidean norm over the three axes of the per-axis RMSE vectors; attitude in degrees,
  accelerometer bias in m/s^2, gyro bias in rad/s (the units that reproduce table 3.1's costs).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import math

import numpy as np

from quadsitl.estimation import CoreConfig, EstimatorCore
from quadsitl.frames import euler_error, geodetic_to_ned
from quadsitl.samples import Estimate

AXES_ATT = ("roll", "pitch", "yaw")
AXES_POS = ("north", "east", "down")


@dataclass
class Recording:
    """One simulated flight's sensor frames and truth (controller on the truth)."""

    scenario: object
    frames: list
    truth: dict
    mission_start_s: float


@dataclass
class FlightResult:
    """Truth and estimates of one flight, frame-aligned (N frames; M GPS fixes)."""

    scenario_name: str
    seed: int
    config: CoreConfig
    mission_start_s: float
    t_s: np.ndarray
    q_true: np.ndarray
    p_true: np.ndarray
    v_true: np.ndarray
    gyro_bias_true: np.ndarray
    accel_bias_true: np.ndarray
    q_est: dict
    gyro_bias_est: dict
    accel_bias_est: dict = field(default_factory=dict)
    p_est: np.ndarray | None = None
    v_est: np.ndarray | None = None
    position_filter: str = "kalman"
    gps_t_s: np.ndarray | None = None
    gps_p_n: np.ndarray | None = None
    gps_v_n: np.ndarray | None = None
    gps_true_p_n: np.ndarray | None = None
    gps_true_v_n: np.ndarray | None = None
    # when the position filter refused a GPS fix (its innovation gate) and when repeated refusals
    # reset it onto the fix (s): what a jump in its estimate is
    gps_rejected_t_s: np.ndarray = field(default_factory=lambda: np.empty(0))
    gps_reset_t_s: np.ndarray = field(default_factory=lambda: np.empty(0))


def record_flight(scenario) -> Recording:
    """Fly ``scenario`` with the controller on the truth and keep every sensor frame."""
    from sitl.simulation import Simulation

    sim = Simulation(scenario)
    frames = []
    while not sim.done:
        frames.append(sim.sense())
        sim.advance(None)
    return Recording(scenario, frames, sim.arrays(), float(sim.plan.mission_start_s))


class _Collector:
    def __init__(self, core: EstimatorCore, n: int):
        self.core = core
        self.names = core.config.attitude
        self.q = {k: np.empty((n, 4)) for k in self.names}
        self.bg = {k: np.empty((n, 3)) for k in self.names}
        self.ba = {k: np.empty((n, 3)) for k in self.names if hasattr(core.filters[k], "accel_bias_b")}
        self.p = np.full((n, 3), np.nan)
        self.v = np.full((n, 3), np.nan)
        self.gps = []  # (frame index, fix)
        self.events = {"gps_rejected": [], "gps_reset": []}  # frame indices where the counter rose
        self._counts = {k: 0 for k in self.events}

    def step(self, i: int, frame):
        out = self.core.process(frame.imu, frame.mag, frame.baro, frame.gps)
        for k in self.names:
            self.q[k][i] = out.attitude[k]
            f = self.core.filters[k]
            self.bg[k][i] = self.core.gyro_bias_b(k)
            if k in self.ba:
                self.ba[k][i] = f.accel_bias_b
        self.p[i] = out.p_n
        self.v[i] = out.v_n
        if frame.gps is not None and frame.gps.fix_type >= 3:
            self.gps.append((i, frame.gps))
        counters = getattr(self.core.position, "counters", None)
        if counters:
            for k, seen in self._counts.items():
                if counters.get(k, 0) > seen:
                    self.events[k].append(i)
                    self._counts[k] = counters[k]
        return out


def _finish(col: _Collector, scenario, truth: dict, mission_start_s: float) -> FlightResult:
    origin = scenario.environment.origin
    pf = col.core.position
    p_est = col.p.copy()
    if getattr(pf, "origin", None) is not None:
        o = pf.origin
        p_est = p_est + geodetic_to_ned(o.lat_deg, o.lon_deg, o.alt_m, origin)
    idx = np.array([i for i, _ in col.gps], dtype=int)
    fixes = [f for _, f in col.gps]
    if fixes:
        gps_p = geodetic_to_ned(np.array([f.lat_deg for f in fixes]), np.array([f.lon_deg for f in fixes]),
                                np.array([f.alt_m for f in fixes]), origin)
        gps_v = np.array([f.v_n for f in fixes], dtype=float)
        gps_t = np.array([f.t_s for f in fixes])
    else:
        gps_p = gps_v = np.empty((0, 3))
        gps_t = np.empty(0)
    return FlightResult(
        scenario_name=scenario.name, seed=int(scenario.seed), config=col.core.config,
        mission_start_s=mission_start_s, t_s=truth["t_s"], q_true=truth["q_nb"], p_true=truth["p_n"],
        v_true=truth["v_n"], gyro_bias_true=truth["gyro_bias_b"], accel_bias_true=truth["accel_bias_b"],
        q_est=col.q, gyro_bias_est=col.bg, accel_bias_est=col.ba, p_est=p_est, v_est=col.v,
        position_filter=col.core.config.position, gps_t_s=gps_t, gps_p_n=gps_p, gps_v_n=gps_v,
        gps_true_p_n=truth["p_n"][idx] if len(idx) else np.empty((0, 3)),
        gps_true_v_n=truth["v_n"][idx] if len(idx) else np.empty((0, 3)),
        gps_rejected_t_s=np.asarray(truth["t_s"])[np.array(col.events["gps_rejected"], dtype=int)],
        gps_reset_t_s=np.asarray(truth["t_s"])[np.array(col.events["gps_reset"], dtype=int)],
    )


def replay(rec: Recording, core_config: CoreConfig | None = None, on_frame=None) -> FlightResult:
    """Run a core over a recorded flight; ``on_frame(i, core)``, when given, is called after
    frame ``i`` (a diagnostic's look at the core's state, e.g. when its calibration started)."""
    core = EstimatorCore(core_config)
    col = _Collector(core, len(rec.frames))
    for i, frame in enumerate(rec.frames):
        col.step(i, frame)
        if on_frame is not None:
            on_frame(i, core)
    return _finish(col, rec.scenario, rec.truth, rec.mission_start_s)


def run_flight(scenario, core_config: CoreConfig | None = None, control_source: str = "truth") -> FlightResult:
    """One in-process flight. ``control_source`` 'truth' (the thesis) or 'estimate' (the
    controller flies on the core's primary attitude, body rate, position and velocity; on the
    true position and velocity while the core has no origin, before its first fix, as
    ``SimNode`` does; the position is the core's local one, whose origin is the first fix,
    where the live node's answer is absolute, in the simulator's frame)."""
    if control_source not in ("truth", "estimate"):
        raise ValueError(f"control_source: expected 'truth' or 'estimate', got {control_source!r}")
    if control_source == "truth":
        return replay(record_flight(scenario), core_config)
    from sitl.simulation import Simulation

    sim = Simulation(scenario)
    core = EstimatorCore(core_config)
    col = _Collector(core, sim.n_frames)
    i = 0
    while not sim.done:
        frame = sim.sense()
        out = col.step(i, frame)
        # no position yet (no origin): the truth's, as SimNode flies it (zeros until session 16)
        pos = out if core.position.origin is not None else sim.state
        nav = Estimate(t_s=out.t_s, q_nb=out.q_nb, omega_b=out.omega_b, p_n=pos.p_n, v_n=pos.v_n)
        sim.advance(nav)
        i += 1
    return _finish(col, scenario, sim.arrays(), float(sim.plan.mission_start_s))


# ------------------------------------------------------------------------------------ metrics


def _mask(res: FlightResult, settle_s: float | None) -> np.ndarray:
    t0 = res.mission_start_s if settle_s is None else float(settle_s)
    m = res.t_s >= t0
    if not m.any():
        raise ValueError(f"settle_s: no frame at or after {t0} s (flight lasts {res.t_s[-1]:.2f} s)")
    return m


def rms(x, axis=0) -> np.ndarray:
    """Root mean square along ``axis`` (NaN ignored)."""
    return np.sqrt(np.nanmean(np.square(np.asarray(x, dtype=float)), axis=axis))


def attitude_error_deg(q_est, q_true) -> np.ndarray:
    """Per-frame [roll, pitch, yaw] error in degrees (frames.euler_error)."""
    return np.degrees(euler_error(q_est, q_true))


def attitude_rmse_deg(res: FlightResult, name: str, settle_s: float | None = None) -> dict:
    """RMS attitude error of filter ``name`` per axis (deg) over ``t >= settle_s``."""
    m = _mask(res, settle_s)
    e = rms(attitude_error_deg(res.q_est[name][m], res.q_true[m]))
    return dict(zip(AXES_ATT, (float(v) for v in e)))


def bias_rmse(res: FlightResult, name: str, settle_s: float | None = None) -> dict:
    """Per-axis RMS error of the filter's gyro-bias (rad/s) and, when it estimates one,
    accelerometer-bias (m/s^2) estimates; ``None`` where the filter has no such estimate."""
    m = _mask(res, settle_s)
    g = rms(res.gyro_bias_est[name][m] - res.gyro_bias_true[m])
    a = res.accel_bias_est.get(name)
    a = None if a is None else rms(a[m] - res.accel_bias_true[m])
    return {"gyro": g, "accel": a}


def suh_cost(att_rmse_deg, accel_bias_rmse, gyro_bias_rmse) -> float:
    """Eq. 3.21: ``5 |att| + |b_a| + 20 |b_g|``, norms over the axes (deg, m/s^2, rad/s)."""
    return float(5.0 * np.linalg.norm(att_rmse_deg) + np.linalg.norm(accel_bias_rmse)
                 + 20.0 * np.linalg.norm(gyro_bias_rmse))


def position_rmse_m(res: FlightResult, source: str = "filter", settle_s: float | None = None) -> dict:
    """RMS position error per NED axis (m): ``source`` 'filter' (every frame at ``t >= settle_s``)
    or 'gps' (GPS alone, at the fix epochs with ``t >= settle_s``)."""
    if source == "gps":
        t0 = res.mission_start_s if settle_s is None else float(settle_s)
        m = res.gps_t_s >= t0
        if not m.any():
            raise ValueError(f"settle_s: no GPS fix at or after {t0} s")
        e = rms(res.gps_p_n[m] - res.gps_true_p_n[m])
    elif source == "filter":
        m = _mask(res, settle_s)
        e = rms(res.p_est[m] - res.p_true[m])
    else:
        raise ValueError(f"source: expected 'filter' or 'gps', got {source!r}")
    return dict(zip(AXES_POS, (float(v) for v in e)))


def velocity_rmse_mps(res: FlightResult, settle_s: float | None = None) -> dict:
    m = _mask(res, settle_s)
    return dict(zip(AXES_POS, (float(v) for v in rms(res.v_est[m] - res.v_true[m]))))


def mean_dicts(dicts: list) -> dict:
    """Element-wise mean of equally shaped nested dicts of floats."""
    first = dicts[0]
    if isinstance(first, dict):
        return {k: mean_dicts([d[k] for d in dicts]) for k in first}
    vals = [d for d in dicts if d is not None]
    return float(np.mean(vals)) if vals else None


def se_dicts(dicts: list) -> dict:
    """Element-wise standard error of the mean (sample std with ``ddof=1`` over sqrt(n)) of
    equally shaped nested dicts of floats; ``None`` with fewer than two values."""
    first = dicts[0]
    if isinstance(first, dict):
        return {k: se_dicts([d[k] for d in dicts]) for k in first}
    vals = [d for d in dicts if d is not None]
    return float(np.std(vals, ddof=1) / math.sqrt(len(vals))) if len(vals) >= 2 else None


def gps_sigma_m(scenario) -> np.ndarray:
    """The sensor model's per-axis 1-sigma GPS position error (m): north, east, down."""
    g = scenario.sensors.gps
    return np.array([g.eph_m, g.eph_m, g.epv_m])


__all__ = [
    "AXES_ATT", "AXES_POS", "Recording", "FlightResult", "record_flight", "replay", "run_flight", "rms",
    "attitude_error_deg", "attitude_rmse_deg", "bias_rmse", "suh_cost", "position_rmse_m", "velocity_rmse_mps",
    "mean_dicts", "gps_sigma_m",
]
