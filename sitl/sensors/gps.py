"""GPS receiver, Trimble Lassen SQ class (THESIS.md sections 1 and 4).

At each epoch (k / rate_hz) the position error per NED axis is a first-order Gauss-Markov
part ``e_k = phi e_{k-1} + sigma sqrt(1 - phi^2) w``, ``phi = exp(-dt / tau)`` (stationary
std ``sigma``, drawn from the stationary law at the first epoch) plus a white part; velocity
error is white. Before ``ttff_s`` and inside blackout windows the receiver outputs a no-fix
solution (``fix_type`` 1, position/velocity NaN). The correlated state keeps evolving through
no-fix epochs. ``eph_m``/``epv_m`` are the configured per-axis 1-sigma horizontal/vertical
position errors. With ``latency_s`` > 0 a fix delivered at t describes the truth at
t - latency_s (linear interpolation between the frames seen), as a receiver's solution is
output after its measurement epoch; its ``utc_s`` is the epoch's. docs/sensors.md explains
the figures.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from quadsitl.frames import ned_to_geodetic
from quadsitl.samples import GpsFix, TruthState

from ._common import Schedule, as_float, as_int, as_vec3, as_windows, build_from_mapping

FIX_NONE = 1
"""MAVLink GPS_FIX_TYPE_NO_FIX: receiver present, no solution."""
FIX_3D = 3
"""MAVLink GPS_FIX_TYPE_3D_FIX."""
NO_FIX_HDOP = 99.99
"""HDOP reported without a fix (the NMEA convention for "unknown")."""
SECONDS_PER_DAY = 86400.0
MAX_LATENCY_S = 2.0
"""s, the largest ``latency_s`` accepted (receivers output within a second; two solution
periods at 1 Hz is already a broken link)."""


@dataclass(frozen=True)
class GpsParams:
    """GPS error model; ``_h`` per horizontal axis (north, east), ``_v`` vertical (down)."""

    rate_hz: float = 1.0  # Hz, solution rate (Lassen SQ: 1 Hz)
    pos_gm_sigma_h: float = math.sqrt(8.0)  # m, stationary std of the correlated position error, per horizontal axis
    pos_gm_sigma_v: float = math.sqrt(8.0)  # m, same, vertical
    pos_gm_tau_h_s: float = 5.0  # s, correlation time of the horizontal correlated error
    pos_gm_tau_v_s: float = 5.0  # s, correlation time of the vertical correlated error
    pos_white_sigma_h: float = math.sqrt(2.0)  # m, std of the white position error, per horizontal axis
    pos_white_sigma_v: float = math.sqrt(2.0)  # m, same, vertical
    vel_sigma_h: float = 0.1  # m/s, std of the white velocity error, per horizontal axis
    vel_sigma_v: float = 0.1  # m/s, same, vertical
    ttff_s: float = 0.0  # s, time to first fix from t = 0
    blackouts: tuple = ()  # [[start_s, end_s], ...] no-fix windows, start inclusive, end exclusive
    satellites: int = 8  # satellites used, reported with a fix
    hdop: float = 1.2  # horizontal dilution of precision reported with a fix
    utc_start_s: float = 36000.0  # s, UTC seconds of day at t_s = 0 (10:00:00)
    latency_s: float = 0.0  # s, age of the solution when it is output (0: the thesis's ideal receiver)

    def __post_init__(self):
        s = object.__setattr__
        s(self, "rate_hz", as_float("rate_hz", self.rate_hz, lo=0.0, hi=100.0, lo_open=True))
        for name in ("pos_gm_sigma_h", "pos_gm_sigma_v", "pos_white_sigma_h", "pos_white_sigma_v"):
            s(self, name, as_float(name, getattr(self, name), lo=0.0, hi=1e4))
        for name in ("pos_gm_tau_h_s", "pos_gm_tau_v_s"):
            s(self, name, as_float(name, getattr(self, name), lo=0.0, hi=1e7, lo_open=True))
        for name in ("vel_sigma_h", "vel_sigma_v"):
            s(self, name, as_float(name, getattr(self, name), lo=0.0, hi=1e3))
        s(self, "ttff_s", as_float("ttff_s", self.ttff_s, lo=0.0))
        s(self, "blackouts", as_windows("blackouts", self.blackouts))
        s(self, "satellites", as_int("satellites", self.satellites, 4, 64))
        s(self, "hdop", as_float("hdop", self.hdop, lo=0.5, hi=99.0))
        s(self, "utc_start_s", as_float("utc_start_s", self.utc_start_s, lo=0.0, hi=SECONDS_PER_DAY, hi_open=True))
        s(self, "latency_s", as_float("latency_s", self.latency_s, lo=0.0, hi=MAX_LATENCY_S))

    @classmethod
    def from_mapping(cls, d: dict, where: str, base: GpsParams | None = None) -> GpsParams:
        """From a TOML table (e.g. ``[sensors.gps]``); keys not given keep ``base``'s values."""
        return build_from_mapping(cls, d, where, base)

    @property
    def eph_m(self) -> float:
        """Per-axis 1-sigma horizontal position error, m (correlated and white parts)."""
        return math.hypot(self.pos_gm_sigma_h, self.pos_white_sigma_h)

    @property
    def epv_m(self) -> float:
        """1-sigma vertical position error, m."""
        return math.hypot(self.pos_gm_sigma_v, self.pos_white_sigma_v)


class Gps:
    """Streaming GPS. ``origin`` = (lat_deg, lon_deg, alt_msl_m) of the truth's NED origin."""

    def __init__(self, params: GpsParams, origin, rng: np.random.Generator):
        if not isinstance(params, GpsParams):
            raise ValueError(f"params: expected GpsParams, got {type(params).__name__}")
        if not isinstance(rng, np.random.Generator):
            raise ValueError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
        lat, lon, alt = as_vec3("origin", origin)
        as_float("origin lat_deg", lat, lo=-89.0, hi=89.0)
        as_float("origin lon_deg", lon, lo=-180.0, hi=180.0)
        self.origin = (lat, lon, alt)
        self.params = params
        self._rng = rng
        self._schedule = Schedule(params.rate_hz)
        p = params
        self._gm_sigma = np.array([p.pos_gm_sigma_h, p.pos_gm_sigma_h, p.pos_gm_sigma_v])
        self._gm_tau = np.array([p.pos_gm_tau_h_s, p.pos_gm_tau_h_s, p.pos_gm_tau_v_s])
        self._white = np.array([p.pos_white_sigma_h, p.pos_white_sigma_h, p.pos_white_sigma_v])
        self._vel = np.array([p.vel_sigma_h, p.vel_sigma_h, p.vel_sigma_v])
        self._gm = None
        self._t_last = None
        self._hist = deque()  # (t, p_n, v_n) of the frames seen, latency_s > 0 only

    @property
    def correlated_error_n(self) -> np.ndarray | None:
        """Current Gauss-Markov position error, m NED (None before the first epoch)."""
        return None if self._gm is None else self._gm.copy()

    def has_fix(self, t_s: float) -> bool:
        if t_s < self.params.ttff_s:
            return False
        return not any(start <= t_s < end for start, end in self.params.blackouts)

    def _truth_at(self, t_s: float, truth: TruthState) -> tuple:
        """Position and velocity at ``t_s - latency_s``: linear interpolation between the two
        frames around it (the oldest seen before the history is long enough)."""
        lat = self.params.latency_s
        p, v = np.asarray(truth.p_n, dtype=float), np.asarray(truth.v_n, dtype=float)
        if lat == 0.0:
            return p, v
        h = self._hist
        h.append((t_s, p.copy(), v.copy()))
        te = t_s - lat
        while len(h) > 2 and h[1][0] <= te:
            h.popleft()
        t0, p0, v0 = h[0]
        if len(h) == 1 or te <= t0:
            return p0, v0
        t1, p1, v1 = h[1]
        w = (te - t0) / (t1 - t0)
        return p0 + w * (p1 - p0), v0 + w * (v1 - v0)

    def update(self, t_s: float, truth: TruthState) -> GpsFix | None:
        """``None`` when no epoch is due; else a 3D fix, or a no-fix GpsFix (fix_type 1)."""
        due = self._schedule.due(t_s)
        t_s = float(t_s)
        p_true, v_true = self._truth_at(t_s, truth)
        if not due:
            return None
        z = self._rng.standard_normal(9)  # fixed draws per epoch: streams stay aligned
        if self._gm is None:
            self._gm = self._gm_sigma * z[0:3]
        else:
            phi = np.exp(-(t_s - self._t_last) / self._gm_tau)
            self._gm = phi * self._gm + self._gm_sigma * np.sqrt(1.0 - phi * phi) * z[0:3]
        self._t_last = t_s
        utc_s = (self.params.utc_start_s + t_s - self.params.latency_s) % SECONDS_PER_DAY
        if not self.has_fix(t_s):
            nan = float("nan")
            return GpsFix(
                t_s=t_s, fix_type=FIX_NONE, lat_deg=nan, lon_deg=nan, alt_m=nan, v_n=np.full(3, nan),
                eph_m=nan, epv_m=nan, satellites=0, hdop=NO_FIX_HDOP, utc_s=utc_s,
            )
        p_n = p_true + self._gm + self._white * z[3:6]
        lat, lon, alt = ned_to_geodetic(p_n, self.origin)
        v_n = v_true + self._vel * z[6:9]
        return GpsFix(
            t_s=t_s, fix_type=FIX_3D, lat_deg=float(lat), lon_deg=float(lon), alt_m=float(alt), v_n=v_n,
            eph_m=self.params.eph_m, epv_m=self.params.epv_m, satellites=self.params.satellites,
            hdop=self.params.hdop, utc_s=utc_s,
        )
