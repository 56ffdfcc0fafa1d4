"""One simulated flight: vehicle + controller + plan + wind + sensors, frame by frame.

``sense()`` samples the sensors at the current frame time and returns the
:class:`~quadsitl.samples.SensorFrame` to send; ``advance(nav)`` runs the controller on ``nav``
(an estimate, or the truth when ``nav`` is None) and integrates the physics to the next frame.
Time is the frame index over the frame rate; randomness comes from the scenario's seed, one
independent stream per component (``numpy.random.SeedSequence.spawn``), so adding a sensor
read never changes the wind, and the same seed gives the same bytes.
"""

from __future__ import annotations

import math

import numpy as np

from quadsitl.frames import ned_to_geodetic
from quadsitl.samples import SensorFrame, TruthState
from sitl.control import Controller
from sitl.dynamics import Vehicle
from sitl.scenario import Scenario
from sitl.sensors import Barometer, Gps, Imu, Magnetometer
from sitl.wind import WindModel

_STREAMS = ("imu", "mag", "gps", "baro", "wind", "plan")


class Simulation:
    def __init__(self, scenario: Scenario, record: bool = True):
        self.scenario = scenario
        seeds = np.random.SeedSequence(scenario.seed).spawn(len(_STREAMS))
        rng = {name: np.random.default_rng(s) for name, s in zip(_STREAMS, seeds)}
        self.dt = 1.0 / scenario.frame_rate_hz
        self.n_frames = scenario.n_frames
        self.vehicle = Vehicle(scenario.airframe)
        self.controller = Controller(scenario.airframe, scenario.control)
        self.plan = scenario.build_plan(rng["plan"])
        self.wind = WindModel(scenario.wind, rng["wind"])
        s = scenario.sensors
        self.origin = scenario.environment.origin
        self.imu = Imu(s.imu, rng["imu"])
        self.mag = Magnetometer(s.mag, None, rng["mag"])
        self.gps = Gps(s.gps, self.origin, rng["gps"])
        self.baro = Barometer(s.baro, rng["baro"])
        self.state = self.plan.initial_state(self.vehicle)
        self.k = 0
        self._wind_n = (0.0, 0.0, 0.0)
        self._reset_sent = False
        self.record = record
        # the truth of every frame, for evaluation (a recorder, not part of the physics)
        self.truth_q = []
        self.truth_p = []
        self.truth_v = []
        self.setpoint_p = []
        self.gyro_bias = []
        self.accel_bias = []

    @property
    def t_s(self) -> float:
        return self.k * self.dt

    @property
    def done(self) -> bool:
        return self.k >= self.n_frames

    def truth(self) -> TruthState:
        st = self.state
        p_n = st.p_n
        lat, lon, alt = ned_to_geodetic(p_n, self.origin)
        return TruthState(
            t_s=self.t_s,
            p_n=p_n,
            v_n=st.v_n,
            a_n=st.a_n,
            q_nb=st.q_nb,
            omega_b=st.omega_b,
            lat_deg=float(lat),
            lon_deg=float(lon),
            alt_m=float(alt),
            wind_n=tuple(float(w) for w in self._wind_n),  # the air of the step that led here
        )

    def sense(self) -> SensorFrame:
        t = self.t_s
        truth = self.truth()
        imu = self.imu.sample(truth, self.state.omega_dot_b, self.dt)
        mag = self.mag.update(t, truth)
        baro = self.baro.update(t, truth)
        gps = self.gps.update(t, truth)
        reset = not self._reset_sent
        self._reset_sent = True
        if self.record:
            self.truth_q.append(truth.q_nb)
            self.truth_p.append(truth.p_n)
            self.truth_v.append(truth.v_n)
            self.setpoint_p.append(self.plan.setpoint(t).p_n)
            self.gyro_bias.append(self.imu.gyro_bias_b.copy())
            self.accel_bias.append(self.imu.accel_bias_b.copy())
        return SensorFrame(index=self.k, imu=imu, truth=truth, mag=mag, baro=baro, gps=gps, reset=reset)

    def advance(self, nav=None) -> None:
        """Control on ``nav`` (the truth when None), then physics to the next frame."""
        st = self.state
        t = self.t_s
        sp = self.plan.setpoint(t)
        volts = self.controller.update(st if nav is None else nav, sp, self.dt)
        v = st.x[3:6]
        w = self._wind_n
        rel = math.sqrt((v[0] - w[0]) ** 2 + (v[1] - w[1]) ** 2 + (v[2] - w[2]) ** 2)
        self._wind_n = self.wind.sample(t, -st.x[2], rel)
        self.state = self.vehicle.step(st, volts, self._wind_n, self.dt)
        self.k += 1

    def arrays(self) -> dict:
        """The recorded truth as arrays (frames x ...)."""
        return {
            "t_s": np.arange(len(self.truth_q)) * self.dt,
            "q_nb": np.array(self.truth_q),
            "p_n": np.array(self.truth_p),
            "v_n": np.array(self.truth_v),
            "setpoint_p_n": np.array(self.setpoint_p, dtype=float),
            "gyro_bias_b": np.array(self.gyro_bias),
            "accel_bias_b": np.array(self.accel_bias),
        }
