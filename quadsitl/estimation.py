"""The estimator core: every chosen attitude filter and one position filter fed frame by frame.

This is what ``quadsitl estimate`` runs behind its socket, what ``replay`` runs on a recording
and what the in-process evaluations run, so that live, replay and offline give the same numbers.
It sees only ``estimators`` and the shared types; no I/O, no clock.

Magnetic field policy (docs/estimation.md): filters work in the *magnetic* frame (their
declination parameter is 0) and the core turns their output to true north with the declination
in force: fixed (``declination_deg``) or automatic, from the IGRF (ppigrf) at the first GPS fix,
as ArduPilot's automatic declination does.  Until a first fix, the automatic mode uses
``fallback_declination_deg``.  The inclination the filters reference is ``inclination_deg``
until the first fix; in automatic mode, if the IGRF dip there differs by more than 1 deg, the
attitude filters are rebuilt on it (they re-align from the next sample).

Calibration (docs/position_and_calibration.md, "In the core"): ``mag_calibration`` puts a
magnetometer calibrator in front of every filter ('crassidis': Crassidis-Lai-Harman EKF on the
field norm, the IGRF intensity once the first fix is in (in either declination mode),
``mag_field_norm_t`` before; 'premerlani': ArduPilot's
offset learning; 'none': the raw reading).  ``mag_offsets_t``, a pre-flight hard-iron fit
(quadsitl.compass_cal, docs/compass_cal.md), starts that calibrator from the first reading
instead (the EKF at the fit with ``mag_offsets_sigma_t``; 'none' subtracts it).
``rest_calibration_s`` > 0 averages the gyro over the first seconds at rest (thesis section 1.1,
running means; the window closes when the vehicle moves) and subtracts that bias from then on.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
from dataclasses import dataclass, field

import numpy as np

from estimators import dcm, ferrarese, madgwick, suh
from estimators.common import heading_turn, usable3, yaw_turned
from estimators.calibration import CrassidisMagCalibrator, ImuRestCalibrator, MagOffsetLearner, known_norm_start, linear_start
from estimators.base import MAX_DT_S
from estimators.position import earth_accel
from estimators.position_ardupilot import Params as ApParams
from estimators.position_ardupilot import PositionArduPilot
from estimators.position_kalman import Params as KfParams
from estimators.position_kalman import PositionKalman
from quadsitl.frames import GRAVITY, wrap_pi
from quadsitl.samples import BaroSample, GpsFix, ImuSample, MagSample

ATTITUDE_FILTERS = {
    # name: (params class, filter class, MAVLink component id of its estimates)
    "dcm": (dcm.DcmParams, dcm.DcmFilter, 201),
    "madgwick": (madgwick.MadgwickParams, madgwick.MadgwickFilter, 202),
    "suh": (suh.SuhParams, suh.SuhFilter, 203),
    "ferrarese": (ferrarese.FerrareseParams, ferrarese.FerrareseFilter, 204),
}
POSITION_FILTERS = {
    "kalman": (KfParams, PositionKalman, 211),
    "ardupilot": (ApParams, PositionArduPilot, 212),
}
PRIMARY_COMPONENT = 1

# Closed-loop flight tuning, for ``CoreConfig(params=FLIGHT_PARAMS)`` (not applied by default:
# quadsitl.tune evaluates the filters' own defaults against the core; docs/kalman_attitude.md
# section 3).  Suh's R_a: fused every 4 ms, the gravity measurement's error in
# flight is the vehicle's own acceleration (a multirotor's accelerometer sees thrust), a few
# tenths of m/s^2 correlated over ~1 s and below the adaptive scheme's threshold; its
# white-noise equivalent is sigma^2 2 tau / T_s ~ 0.45^2 * 2 / 0.004 ~ 50, we use 10.  With the
# sensor's 0.004 the bias states absorbed the closed-loop accelerations: flying on its estimate
# the vehicle was lost (hover, 20 deg attitude error; thesis 1208 m RMSE).
# Madgwick's beta (eq. 50, beta = sqrt(3/4) omega_beta) from this IMU's gyro error instead of
# the paper's sensor: omega_beta = |b_g| + sqrt(3) sigma_g = 0.0054 + 0.0055 ~ 0.011 rad/s for the
# thesis preset (ADIS16350 residual bias and per-sample noise), beta ~ 0.01 rad/s; the paper's
# 0.041 pulls the estimate toward the accelerometer (which sees thrust, not gravity) at
# 2.3 deg/s and its bias term absorbs that (thesis scenario on the estimate: 58 m RMSE).
FLIGHT_PARAMS = {
    "suh": suh.SuhParams(accel_noise_var=10.0),
    "madgwick": madgwick.MadgwickParams(beta=0.01),
}

THESIS_EPOCH = datetime.datetime(2014, 6, 1)
MAG_CALIBRATIONS = ("none", "premerlani", "crassidis")
REST_MIN_SAMPLES = 25  # gyro samples for a rest calibration (0.1 s at 250 Hz: noise / 5)
MAG_START_SAMPLES = 40  # at least this many readings in the linear solution (5 s at 8 Hz)
MAG_START_SIGMA_T = 0.5e-6  # T, its 1-sigma when the EKF starts: 1.2 deg of heading on 23 uT
# the known-norm fit starts the EKF only if its residual is noise: the RMS of |m - b| - |H| (each
# term the radial part of the noise, std sigma) at most this many of its own sampling standard
# deviations, sigma / sqrt(2 N), above sigma (estimators.calibration.known_norm_start)
MAG_START_RMS_SIGMAS = 4.0
MAG_BUFFER_MAX = 2000  # readings kept while waiting (4 min at 8 Hz)
MAG_P0_BIAS_T = 1.0e-6  # T, 1-sigma of the linear solution's hard iron
MAG_P0_SOFT_IRON = 1e-6  # D held at 0: the HMR3300 compensates soft iron (see docs)
# T, default 1-sigma per axis of a pre-flight hard iron (``mag_offsets_t``) for the EKF's start:
# 6x the 60 s dance's own statistical 1-sigma (sqrt(3) 0.1 uT / sqrt(480) = 7.9 nT,
# docs/compass_cal.md), the margin for what changes between the ground and the flight; 0.05 uT
# is 0.12 deg of heading on the 23 uT horizontal field.
MAG_PREFLIGHT_SIGMA_T = 0.05e-6
MAG_OFFSETS_MAX_T = 1e-4  # |b_i| below this (twice the strongest earth field)


def igrf_field(lat_deg: float, lon_deg: float, alt_m: float, date: datetime.datetime) -> tuple:
    """(intensity T, inclination rad, declination rad) of the IGRF main field at a point."""
    import ppigrf

    be, bn, bu = (float(np.asarray(c).ravel()[0]) for c in ppigrf.igrf(lon_deg, lat_deg, alt_m / 1000.0, date))
    h = math.hypot(bn, be)
    return math.sqrt(h * h + bu * bu) * 1e-9, math.atan2(-bu, h), math.atan2(be, bn)


def _yaw_rotate(angle: float, q) -> np.ndarray:
    """``q`` turned about the NED down axis by ``angle`` (estimators.common.yaw_turned)."""
    return np.array(yaw_turned(q, angle))


def params_with_gps_accel(params: dict, names, on: bool = True) -> dict:
    """``params`` with every attitude filter in ``names`` set to ``use_gps_accel=on`` (defaults
    where a filter has no entry): what "give the filters the GPS acceleration" means."""
    out = dict(params)
    for n in names:
        out[n] = dataclasses.replace(out.get(n, _params_class(n)()), use_gps_accel=on)
    return out


def _params_class(name: str):
    """The params dataclass of filter ``name``; ValueError naming the choices otherwise."""
    entry = ATTITUDE_FILTERS.get(name) or POSITION_FILTERS.get(name)
    if entry is None:
        raise ValueError(f"unknown filter {name!r}: expected one of {sorted(ATTITUDE_FILTERS)} "
                         f"or {sorted(POSITION_FILTERS)}")
    return entry[0]


def params_with_gps_delay(params: dict, position: str, delay_s: float, attitude=()) -> dict:
    """``params`` with the position filter ``position`` and the attitude filters ``attitude``
    told that fixes arrive ``delay_s`` old (``gps_delay_s``: the position filter fuses each at
    its epoch, an attitude filter compares its GPS acceleration with the specific force of
    those epochs); their defaults where they have no entry; unchanged for 0."""
    out = dict(params)
    if delay_s:
        for name in (position, *attitude):
            out[name] = dataclasses.replace(out.get(name, _params_class(name)()), gps_delay_s=float(delay_s))
    return out


def _feed(f, inputs) -> None:
    """One frame into filter ``f``: the GPS acceleration held between fixes, or only on the
    frame of a new fix for a filter that keys on its arrival (``accel_ref_on_fix``)."""
    gyro_b, accel_b, mag_b, dt, ref, fresh = inputs
    if ref is not None and not fresh and getattr(f, "accel_ref_on_fix", False):
        ref = None
    f.update(gyro_b, accel_b, mag_b, dt, ref)


@dataclass(frozen=True)
class CoreConfig:
    """What the core runs. ``attitude``: filter names, the first is primary. ``position``: one
    position filter name. ``params``: filter name -> its params dataclass (defaults otherwise).
    ``declination_deg``: None = automatic from IGRF at the first fix, else fixed (deg, east +).
    ``inclination_deg``: the field dip the filters reference (deg, down +).
    ``gps_accel``: give the filters the GPS-derived kinematic acceleration (their
    ``use_gps_accel`` then decides).  ``igrf_date``: epoch for the IGRF.
    ``mag_calibration``: 'none', 'premerlani' or 'crassidis' (the calibrated reading feeds the
    filters). ``mag_field_norm_t``: |H| (T) the Crassidis EKF uses until the IGRF intensity is
    known; ``mag_noise_std_t``: per-axis magnetometer noise (T) for it.
    ``rest_calibration_s``: at most this many seconds from the start over which the gyro is
    averaged at rest (0 = off); the window closes early when the vehicle moves (specific-force
    norm off g by ``rest_accel_tol_mps2``, or a gyro axis off its running mean by
    ``rest_gyro_tol_rad_s``); the mean is then subtracted from every gyro sample and from each
    filter's own bias estimate.
    ``mag_offsets_t``: a pre-flight hard-iron estimate (T, body FRD, SUBTRACTED from the raw
    reading; quadsitl.compass_cal), None = none: 'crassidis' starts its EKF there on the first
    reading, with ``mag_offsets_sigma_t`` (T, 1-sigma per axis) as its start covariance;
    'premerlani' starts learning from it; 'none' subtracts it.
    ``mag_soft_iron_m``: a pre-flight soft-iron correction M (3x3 rows, symmetric, with
    ``mag_offsets_t``; quadsitl.compass_cal ``soft_iron=True``): the calibrated reading is
    ``M (m - mag_offsets_t)``; 'crassidis' starts its EKF at ``D = M - I``, ``b = M
    mag_offsets_t`` and holds D there; 'premerlani' refuses it.
    ``mag_heading_realign``: when the in-flight calibration starts, turn every filter's heading
    onto the first calibrated reading (and, where its ``release_bias_on_realign`` parameter
    says so, release its body-z gyro bias; docs/kalman_attitude.md 1.11)."""

    attitude: tuple = ("dcm", "madgwick", "suh", "ferrarese")
    position: str = "kalman"
    params: dict = field(default_factory=dict)
    declination_deg: float | None = None
    fallback_declination_deg: float = 2.5
    inclination_deg: float = 60.7
    gps_accel: bool = False
    igrf_date: datetime.datetime = THESIS_EPOCH
    nominal_dt_s: float = 0.004
    mag_calibration: str = "crassidis"
    mag_field_norm_t: float = 47.1e-6
    mag_noise_std_t: float = 1.0e-7
    rest_calibration_s: float = 0.0
    rest_accel_tol_mps2: float = 0.5
    rest_gyro_tol_rad_s: float = 0.05
    mag_offsets_t: tuple | None = None
    mag_offsets_sigma_t: float = MAG_PREFLIGHT_SIGMA_T
    mag_heading_realign: bool = True
    mag_soft_iron_m: tuple | None = None

    def __post_init__(self):
        off = self.mag_offsets_t
        if off is not None:
            try:
                vals = tuple(off)
            except TypeError:
                vals = ()
            if not (len(vals) == 3 and all(isinstance(v, (int, float, np.floating)) and not isinstance(v, bool)
                                           and math.isfinite(v) and abs(v) < MAG_OFFSETS_MAX_T for v in vals)):
                raise ValueError(f"mag_offsets_t: expected None or 3 finite numbers of magnitude < "
                                 f"{MAG_OFFSETS_MAX_T:g} T, got {off!r}")
            object.__setattr__(self, "mag_offsets_t", tuple(float(v) for v in vals))
        if self.mag_soft_iron_m is not None:
            from quadsitl.compass_cal import check_soft_iron

            try:
                object.__setattr__(self, "mag_soft_iron_m", check_soft_iron(self.mag_soft_iron_m))
            except ValueError as exc:
                raise ValueError(f"mag_soft_iron_m: {exc}") from None
            if self.mag_offsets_t is None:
                raise ValueError("mag_soft_iron_m: needs mag_offsets_t (the fit's centre) too")
            if self.mag_calibration == "premerlani":
                raise ValueError("mag_soft_iron_m: the 'premerlani' offset learner has no soft iron; use "
                                 "'crassidis' or 'none'")
        sig = self.mag_offsets_sigma_t
        if not (isinstance(sig, (int, float)) and not isinstance(sig, bool) and 1e-10 <= sig <= 1e-5):
            raise ValueError(f"mag_offsets_sigma_t: expected a number in [1e-10, 1e-05] T, got {sig!r}")
        if self.mag_calibration not in MAG_CALIBRATIONS:
            raise ValueError(f"mag_calibration: expected one of {MAG_CALIBRATIONS}, got {self.mag_calibration!r}")
        for name, lo, hi in (("mag_field_norm_t", 1e-6, 1e-4), ("mag_noise_std_t", 1e-10, 1e-5)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise ValueError(f"{name}: expected a number in [{lo:g}, {hi:g}] T, got {v!r}")
        for name, lo, hi in (("rest_accel_tol_mps2", 0.01, 10.0), ("rest_gyro_tol_rad_s", 1e-4, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and lo <= v <= hi):
                raise ValueError(f"{name}: expected a number in [{lo:g}, {hi:g}], got {v!r}")
        r = self.rest_calibration_s
        if not (isinstance(r, (int, float)) and 0.0 <= r <= 600.0):
            raise ValueError(f"rest_calibration_s: expected a number in [0, 600] s, got {r!r}")
        att = tuple(self.attitude)
        if not att:
            raise ValueError("attitude: expected at least one filter name")
        for name in att:
            if name not in ATTITUDE_FILTERS:
                raise ValueError(f"attitude: unknown filter {name!r}; expected any of {sorted(ATTITUDE_FILTERS)}")
        if len(set(att)) != len(att):
            raise ValueError(f"attitude: a filter is named twice in {att}")
        object.__setattr__(self, "attitude", att)
        if self.position not in POSITION_FILTERS:
            raise ValueError(f"position: expected one of {sorted(POSITION_FILTERS)}, got {self.position!r}")
        for name, p in self.params.items():
            cls = (ATTITUDE_FILTERS.get(name) or POSITION_FILTERS.get(name) or (None,))[0]
            if cls is None:
                raise ValueError(f"params: unknown filter {name!r}")
            if not isinstance(p, cls):
                raise ValueError(f"params[{name!r}]: expected {cls.__name__}, got {type(p).__name__}")


@dataclass
class CoreOutput:
    """One frame's estimates: per attitude filter ``q_nb`` (true north), the primary's body rate
    (gyro minus its bias estimate), and the position filter's ``p_n``/``v_n``."""

    t_s: float
    attitude: dict
    omega_b: np.ndarray
    p_n: np.ndarray
    v_n: np.ndarray
    dead_reckoning: bool
    primary: str

    @property
    def q_nb(self) -> np.ndarray:
        return self.attitude[self.primary]


class EstimatorCore:
    def __init__(self, config: CoreConfig | None = None):
        self.config = config if config is not None else CoreConfig()
        import ppigrf  # noqa: F401 - now, not inside the frame of the first fix (0.3-0.5 s: a lock-step resend)

        self.counters = {"gaps_reset": 0, "resets": 0, "gps_fixes": 0, "nonfinite_imu": 0, "field_reinit": 0,
                         "rest_too_short": 0}
        self.reset()

    # ------------------------------------------------------------------------------ set-up

    def _attitude_params(self, name: str):
        cls = ATTITUDE_FILTERS[name][0]
        p = self.config.params.get(name, cls())
        return dataclasses.replace(p, mag_declination_rad=0.0, mag_inclination_rad=self.inclination_rad)

    def reset(self) -> None:
        """Forget everything (a new flight, or the sim's reset bit)."""
        cfg = self.config
        self.inclination_rad = math.radians(cfg.inclination_deg)
        self.filters = {name: ATTITUDE_FILTERS[name][1](self._attitude_params(name)) for name in cfg.attitude}
        pcls, fcls, _ = POSITION_FILTERS[cfg.position]
        self.position = fcls(cfg.params.get(cfg.position, pcls()))
        self.declination_rad = math.radians(
            cfg.declination_deg if cfg.declination_deg is not None else cfg.fallback_declination_deg
        )
        self.declination_source = "fixed" if cfg.declination_deg is not None else "fallback"
        self.field = None  # (intensity, inclination, declination) from IGRF once known
        self._t_prev = None
        self._gps_prev = None
        self._accel_ref_n = None
        self._accel_ref_fresh = False
        self.frames = 0
        self.mag_calibrator = None  # built on the first magnetometer sample
        self._mag_p0_bias = MAG_P0_BIAS_T  # the Crassidis EKF's start 1-sigma on b
        self._mag_buffer = []
        self._mag_start_b = None  # the known-norm fit's last solution (its next start)
        self._t_first_mag = None  # s, the first magnetometer sample since the reset
        self.mag_start_sigma_t = None  # the calibration start's 1-sigma per axis (T)
        self._t_now = None
        self._realign_heading = False
        self.rest_calibrator = ImuRestCalibrator() if cfg.rest_calibration_s > 0.0 else None
        self.gyro_offset_b = np.zeros(3)  # the at-rest gyro bias, subtracted before the filters
        self._t0 = None
        self._rest_done = False
        self.counters["resets"] += 1
        self._omega_b = np.zeros(3)  # the primary's body rate, held over a broken gyro sample
        self.last_fix: GpsFix | None = None  # the last 3D fix fused
        self.last_gps: GpsFix | None = None  # the receiver's last report, fix or not
        self.last_gps_at_s: float | None = None  # the frame time it came with (s)
        self._others_pending = None

    def set_declination(self, declination_rad: float, source: str) -> None:
        """Change the declination in force to ``declination_rad`` (``source`` names where it came
        from) without a jump of the output: every filter's heading is turned by the change the
        other way, so the true-north attitudes stay where they were and the compass then turns
        each filter onto the new reference at its own heading gain. This is what ArduPilot's
        DCM does when its automatic declination is set (its attitude is in the true frame, and
        only the earth-field reference changes). Between frames only: a frame's other filters
        still pending are run first. In automatic mode (``declination_deg`` None) the IGRF at
        the first fix still replaces a declination set before it, as ArduPilot's automatic
        declination replaces COMPASS_DEC."""
        if not math.isfinite(declination_rad):
            raise ValueError(f"declination_rad must be finite, got {declination_rad!r}")
        if self._others_pending is not None:
            self.process_others()
        delta = float(wrap_pi(declination_rad - self.declination_rad))
        for f in self.filters.values():
            f.turn_heading(-delta)
        self.declination_rad = float(declination_rad)
        self.declination_source = source

    # ------------------------------------------------------------------------------ frames

    def _on_gps(self, fix: GpsFix) -> None:
        if fix.fix_type < 3 or not all(math.isfinite(v) for v in (fix.lat_deg, fix.lon_deg, fix.alt_m)):
            return
        self.counters["gps_fixes"] += 1
        self.last_fix = fix
        if self.field is None:
            # the IGRF at the first fix: its intensity is what the compass calibration fits to in
            # either mode (until session 16 a fixed declination went without it, and the in-flight
            # calibration waited for the slower linear start: bias x10 yaw 3.1 -> 4.3 deg,
            # Ferrarese, seed 1); its declination and dip only in automatic mode
            self.field = igrf_field(fix.lat_deg, fix.lon_deg, fix.alt_m, self.config.igrf_date)
            if self.config.declination_deg is None:
                self.declination_rad = self.field[2]
                self.declination_source = "igrf"
                if abs(self.field[1] - self.inclination_rad) > math.radians(1.0):
                    # far from the configured field (another hemisphere, say): rebuild the filters
                    # on the local dip; they re-align from the next sample (TRIAD)
                    self.inclination_rad = self.field[1]
                    self.filters = {n: ATTITUDE_FILTERS[n][1](self._attitude_params(n)) for n in self.config.attitude}
                    self.counters["field_reinit"] += 1
                    self._t_first_mag = None  # the new filters fuse the field from the next sample
            cal = self.mag_calibrator
            if isinstance(cal, CrassidisMagCalibrator) and abs(cal.field_norm / self.field[0] - 1.0) > 0.005:
                # the EKF scales everything by |H|: carry its estimate over to the IGRF norm
                self.mag_calibrator = self._crassidis(cal.bias_b, cal.soft_iron_D, self._mag_p0_bias)
        v = np.asarray(fix.v_n, dtype=float)
        usable_v = v.shape == (3,) and usable3(v)
        if self._gps_prev is not None and usable_v:
            t0, v0 = self._gps_prev
            dt = fix.t_s - t0
            if 0.0 < dt <= 5.0:
                self._accel_ref_n = (v - v0) / dt
                self._accel_ref_fresh = True
        if usable_v:
            self._gps_prev = (fix.t_s, v)

    def _crassidis(self, bias0=None, soft_iron0=None, p0_bias=MAG_P0_BIAS_T) -> CrassidisMagCalibrator:
        norm = self.field[0] if self.field is not None else self.config.mag_field_norm_t
        # started from the linear solution: 1 uT on b, D held at 0 (docs/position_and_calibration.md);
        # from a pre-flight calibration: mag_offsets_sigma_t on b (docs/compass_cal.md)
        return CrassidisMagCalibrator(norm, self.config.mag_noise_std_t, bias0=bias0, soft_iron0=soft_iron0,
                                      p0_bias=p0_bias, p0_soft_iron=MAG_P0_SOFT_IRON)

    def _crassidis_start(self, m: np.ndarray) -> None:
        """Collect readings until they pin the hard iron down, then start the EKF there. The EKF
        alone, started at b = 0 with |b| ~ |H|/3 and the take-off's single attitude,
        over-converges along the one observed direction and then gates every later reading out
        (measured; docs/position_and_calibration.md, "Crassidis start-up").

        Every 8 readings (from MAG_START_SAMPLES on) two fits are tried, the first to pass wins:

        * once the IGRF intensity is known (the first fix), the known-norm Gauss-Newton fit
          (``hard_iron_known_norm``, the |H| the EKF will use) when ``known_norm_start`` passes
          it: |b| < |H|, its residual noise (RMS at most MAG_START_RMS_SIGMAS of its sampling
          std above the per-axis noise), its largest 1-sigma below MAG_START_SIGMA_T, and no
          mirror solution that fits as well (a level yaw turn has one: the data cannot choose);
        * else the linear step, when ``linear_start`` passes it: its implied field norm within
          50 % of |H| (readings from one attitude fit a noise-sized sphere), its
          residual noise (the same rule), and its 1-sigma ``|H| sigma / (spread sqrt(N))`` below
          MAG_START_SIGMA_T (session 8: before, the 1-sigma alone, which a real log at rest
          passed with a 48 uT "hard iron")."""
        buf = self._mag_buffer
        buf.append(m)
        n = len(buf)
        if n < MAG_START_SAMPLES or n % 8:
            return
        arr = np.array(buf)
        norm = self.field[0] if self.field is not None else self.config.mag_field_norm_t
        noise = self.config.mag_noise_std_t
        start = None
        if self.field is not None:
            b, cov, status = known_norm_start(arr, norm, noise, MAG_START_SIGMA_T, b0=self._mag_start_b,
                                              rms_sigmas=MAG_START_RMS_SIGMAS)
            # warm start the next fit only from a credible one (never from a refused mirror)
            self._mag_start_b = b if status in ("ok", "sigma") else None
            if status == "ok":
                start, how, sig = b, "mag_start_known_norm", np.sqrt(np.diag(cov))
        if start is None:
            bl, sl, status = linear_start(arr, norm, noise, MAG_START_SIGMA_T, rms_sigmas=MAG_START_RMS_SIGMAS)
            if status == "ok":
                start, how, sig = bl, "mag_start_linear", np.full(3, sl)
            elif status != "sigma":
                self.counters[f"mag_start_linear_{status}"] = self.counters.get(f"mag_start_linear_{status}", 0) + 1
        if start is not None:
            self.counters[how] = self.counters.get(how, 0) + 1
            self.mag_start_sigma_t = sig
            self.mag_calibrator = self._crassidis(bias0=start)
            self._mag_buffer = []
            self._mag_start_b = None
        elif n >= MAG_BUFFER_MAX:
            del buf[: n - MAG_BUFFER_MAX // 2]

    def _calibrated_mag(self, mag_b):
        """The reading the filters see (``mag_calibration``); readings the filters would refuse
        (non-finite, or beyond ``MAX_ABS_SAMPLE``) pass through uncorrected for them to reject
        and count, and never reach a calibrator."""
        kind = self.config.mag_calibration
        m = np.asarray(mag_b, dtype=float)
        off = self.config.mag_offsets_t
        if m.shape != (3,) or not usable3(m):
            return mag_b
        soft = self.config.mag_soft_iron_m
        if kind == "none":
            if off is None:
                return mag_b
            return m - np.asarray(off) if soft is None else np.asarray(soft) @ (m - np.asarray(off))
        if self.mag_calibrator is None:
            if kind == "premerlani":
                self.mag_calibrator = MagOffsetLearner(offsets0=off)
            elif off is not None:
                # a calibrated vehicle: the EKF starts at the pre-flight fit, no waiting for spread
                self._mag_p0_bias = self.config.mag_offsets_sigma_t
                if soft is None:
                    self.mag_calibrator = self._crassidis(bias0=np.asarray(off), p0_bias=self._mag_p0_bias)
                else:  # its model (I + D) m - b = M (m - off): D = M - I, b = M off
                    M = np.asarray(soft)
                    self.mag_calibrator = self._crassidis(bias0=M @ np.asarray(off), soft_iron0=M - np.eye(3),
                                                          p0_bias=self._mag_p0_bias)
            else:
                self._crassidis_start(m)
                if self.mag_calibrator is None:
                    return mag_b  # raw until the calibration has started
                # it starts now: the filters' headings still carry the raw field's hard iron
                self._realign_heading = self.config.mag_heading_realign
        self.mag_calibrator.update(m)
        out = self.mag_calibrator.correct(m)
        if self._realign_heading:
            self._realign_heading = False
            self._turn_headings_to(out)
        return out

    def _turn_headings_to(self, mag_b) -> None:
        """Turn every filter about the vertical so that its estimate puts the (calibrated)
        reading ``mag_b`` on magnetic north (the filters' frame): roll, pitch and every other
        state are kept.  Used when the in-flight calibration starts (``mag_heading_realign``),
        as ArduPilot re-aligns its yaw when the compass calibration changes."""
        m = np.asarray(mag_b, dtype=float)
        for f in self.filters.values():
            turn = heading_turn(f.q_nb, m)
            if turn is not None:
                f.turn_heading(turn)
                if getattr(getattr(f, "params", None), "release_bias_on_realign", False):
                    # the raw field's heading error, |turn| at the end, built up over the time
                    # the filter fused it: it can have taught a vertical bias error of about
                    # |turn| / that time (docs/kalman_attitude.md 1.11)
                    t_raw = max(self._t_now - self._t_first_mag, 1.0)
                    f.release_vertical_gyro_bias(abs(turn) / t_raw)
                self.counters["heading_realign"] = self.counters.get("heading_realign", 0) + 1

    @property
    def mag_offsets_b(self) -> np.ndarray:
        """The hard iron in force (T, body FRD, subtracted from the raw reading, ArduPilot's
        -COMPASS_OFS): the running calibration's estimate, else the pre-flight offsets, else
        zero. For the Crassidis EKF, whose model is ``(I + D) m - b``, that is the centre
        ``(I + D)^-1 b`` (b itself only while D = 0)."""
        cal = self.mag_calibrator
        if isinstance(cal, CrassidisMagCalibrator):
            return np.linalg.solve(np.eye(3) + cal.soft_iron_D, cal.bias_b)
        for attr in ("bias_b", "offsets_b"):
            if cal is not None and hasattr(cal, attr):
                return np.asarray(getattr(cal, attr), dtype=float).copy()
        off = self.config.mag_offsets_t
        return np.zeros(3) if off is None else np.asarray(off, dtype=float)

    def set_mag_offsets(self, offsets_t) -> None:
        """A new pre-flight hard-iron estimate (T, subtracted; e.g. COMPASS_OFS_* set from a
        ground station): the magnetometer calibration restarts from it on the next reading."""
        self.config = dataclasses.replace(self.config, mag_offsets_t=tuple(float(v) for v in offsets_t))
        self.mag_calibrator = None
        self._mag_buffer = []

    def _moving(self, imu: ImuSample, cal) -> bool:
        """The vehicle left rest: the specific force's norm is off g by more than
        ``rest_accel_tol_mps2`` (a lift-off), or a gyro axis is off the running mean by more than
        ``rest_gyro_tol_rad_s`` (a rotation; tested once the mean has REST_MIN_SAMPLES)."""
        cfg = self.config
        a = np.asarray(imu.accel_b, dtype=float)
        if abs(math.sqrt(float(a @ a)) - GRAVITY) > cfg.rest_accel_tol_mps2:
            return True
        if cal.n >= REST_MIN_SAMPLES:
            d = np.asarray(imu.gyro_b, dtype=float) - cal.gyro_bias_b
            return bool(np.max(np.abs(d)) > cfg.rest_gyro_tol_rad_s)
        return False

    def gyro_bias_b(self, name: str) -> np.ndarray:
        """Total gyro-bias estimate of filter ``name`` (rad/s): the at-rest calibration plus the
        filter's own estimate of what is left."""
        return self.gyro_offset_b + np.asarray(self.filters[name].gyro_bias_b, dtype=float)

    def process(
        self,
        imu: ImuSample,
        mag: MagSample | None = None,
        baro: BaroSample | None = None,
        gps: GpsFix | None = None,
    ) -> CoreOutput:
        """One frame through every filter: :meth:`process_primary` then :meth:`process_others`."""
        out = self.process_primary(imu, mag, baro, gps)
        self.process_others()
        return out

    def process_primary(
        self,
        imu: ImuSample,
        mag: MagSample | None = None,
        baro: BaroSample | None = None,
        gps: GpsFix | None = None,
        primary: str | None = None,
    ) -> CoreOutput:
        """The part of a frame a lock-step answer needs: the inputs' preparation (time step,
        GPS, calibrations), the ``primary`` attitude filter (default the first configured) and
        the position filter on its attitude.  The returned output holds only the primary's
        attitude until :meth:`process_others` runs the other filters on the same inputs (each
        filter sees only the inputs, so the split gives the numbers of one pass, exactly).
        A frame whose other filters are still pending has them run first: every filter sees
        every frame."""
        if self._others_pending is not None:
            self.process_others()
        cfg = self.config
        t = float(imu.t_s)
        if self._t_prev is None:
            dt = cfg.nominal_dt_s
        else:
            dt = t - self._t_prev
            if not (0.0 < dt <= MAX_DT_S):
                # a gap or time running backwards: the filters cannot bridge it, start again
                self.counters["gaps_reset"] += 1
                self.reset()
                dt = cfg.nominal_dt_s
        self._t_prev = t
        self.frames += 1
        self._accel_ref_fresh = False
        if gps is not None:
            self.last_gps, self.last_gps_at_s = gps, t
            self._on_gps(gps)
        # the GPS acceleration in the filters' (magnetic) frame
        ref = None
        if cfg.gps_accel and self._accel_ref_n is not None:
            c, s = math.cos(self.declination_rad), math.sin(self.declination_rad)
            a = self._accel_ref_n
            ref = np.array([c * a[0] + s * a[1], -s * a[0] + c * a[1], a[2]])
        if mag is not None and self._t_first_mag is None:
            self._t_first_mag = t
        self._t_now = t
        mag_b = None if mag is None else self._calibrated_mag(mag.mag_b)
        gyro_b = imu.gyro_b
        if self.rest_calibrator is not None:
            if self._t0 is None:
                self._t0 = t
            if not self._rest_done:
                cal = self.rest_calibrator
                if t - self._t0 < cfg.rest_calibration_s and not self._moving(imu, cal):
                    # running means at rest (thesis section 1.1); the filters run on the raw gyro
                    cal.update(imu.gyro_b, imu.accel_b)
                else:
                    # the window is over or the vehicle moves: from now on the gyro is corrected
                    # by the mean, and each filter's own bias estimate restarts at zero (what it
                    # learnt meanwhile is in the mean); the attitudes are kept, no re-alignment
                    # in the air (docs/position_and_calibration.md, "In the core")
                    self._rest_done = True
                    if cal.n >= REST_MIN_SAMPLES:
                        self.gyro_offset_b = cal.gyro_bias_b
                        for f in self.filters.values():
                            f.shift_gyro_bias(f.gyro_bias_b)
                        self.counters["rest_calibrated"] = cal.n
                    else:
                        self.counters["rest_too_short"] += 1
            gyro_b = np.asarray(imu.gyro_b, dtype=float) - self.gyro_offset_b
        if primary is None:
            primary = cfg.attitude[0]
        elif primary not in self.filters:
            raise ValueError(f"primary: {primary!r} is not one of the running filters {tuple(self.filters)}")
        inputs = (gyro_b, imu.accel_b, mag_b, dt, ref, self._accel_ref_fresh)
        f = self.filters[primary]
        _feed(f, inputs)
        q = _yaw_rotate(self.declination_rad, f.q_nb)
        pf = self.position
        gyro_ok = usable3(imu.gyro_b)
        if not (gyro_ok and usable3(imu.accel_b)):
            self.counters["nonfinite_imu"] += 1
        # a non-finite acceleration too: the position filter holds its last valid one (counted)
        # and its clock keeps the frame's time, as estimators' batch functions do
        pf.predict(earth_accel(q, imu.accel_b), dt)
        if gps is not None:
            pf.fuse_gps(gps)
        if baro is not None:
            pf.fuse_baro(baro)
        if gyro_ok:  # a broken gyro sample (rejected by the filters): the last rate holds
            self._omega_b = np.asarray(imu.gyro_b, dtype=float) - self.gyro_bias_b(primary)
        omega = self._omega_b.copy()
        out = CoreOutput(
            t_s=t,
            attitude={primary: q},
            omega_b=omega,
            p_n=np.asarray(pf.p_n, dtype=float),
            v_n=np.asarray(pf.v_n, dtype=float),
            dead_reckoning=bool(pf.dead_reckoning),
            primary=primary,
        )
        self._others_pending = (out, inputs)
        return out

    def process_others(self) -> CoreOutput | None:
        """Run the filters :meth:`process_primary` left out on that frame's inputs and add their
        attitudes to its output (in the configured order); None when nothing is pending."""
        pending = self._others_pending
        if pending is None:
            return None
        self._others_pending = None
        out, inputs = pending
        att = {}
        for name, f in self.filters.items():
            if name in out.attitude:
                att[name] = out.attitude[name]
            else:
                _feed(f, inputs)
                att[name] = _yaw_rotate(self.declination_rad, f.q_nb)
        out.attitude = att
        return out
