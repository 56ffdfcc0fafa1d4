"""The estimator node: the sensor link in, the estimator core, the answers out.

Each sensor datagram is one frame (HIL_SENSOR, optional HIL_GPS, HIL_STATE_QUATERNION).  The
answer to frame k is one datagram: from component 1 (the primary filter) ATTITUDE_QUATERNION,
ATTITUDE, LOCAL_POSITION_NED and GLOBAL_POSITION_INT with ``time_boot_ms`` of frame k, the
primary's ATTITUDE_QUATERNION from its own component id (201 dcm, 202 madgwick, 203 suh,
204 ferrarese) and the position filter's LOCAL_POSITION_NED from 211 (kalman) or 212
(ardupilot).  The other attitude filters are off the lock-step's critical path: they run after
the answer is sent (while the sim steps its physics) and their ATTITUDE_QUATERNION, stamped
with frame k's ``time_boot_ms``, ride in the answer to frame k+1 (docs/lockstep.md,
"Pipelined answers").  A repeated frame (the sim resent it after a loss, or to collect the last
frame's estimates) is answered from the cache, with that frame's own other-filter estimates
appended once they exist, so losses never change an estimate; a frame with the reset bit, or
whose time runs backwards, re-initialises the core; a byte-for-byte copy of one of the run's
last RECENT_FRAMES frames after its first (late, on a link that reorders) is counted and
dropped.
Before the first fix (no local origin) the answer carries no position messages.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from protocol import hil
from protocol.mavlink import Decoder, dialect, encode, make_mav
from quadsitl.frames import ned_to_geodetic, quat_to_euler
from quadsitl.estimation import ATTITUDE_FILTERS, POSITION_FILTERS, PRIMARY_COMPONENT, EstimatorCore

SYSTEM_ID = 1
RECENT_FRAMES = 1000
"""Datagrams of the run kept to recognise a late copy (4 s at 250 Hz): one equal to any of them is
dropped."""
_FRAME_MSGIDS = frozenset((dialect.MAVLINK_MSG_ID_HIL_SENSOR, dialect.MAVLINK_MSG_ID_HIL_GPS,
                           dialect.MAVLINK_MSG_ID_NAMED_VALUE_INT))  # the NMEA second's marker

NMEA_WAIT_S = 1.0
"""Wall-clock seconds the estimator waits, on a frame whose NMEA second was announced
(hil.NMEA_SECOND_NAME), for that second's GGA + VTG to come off its serial input; measured pty
delivery: median 10 us, at most 4.9 ms. A second not complete by then is taken late (counted,
said once) rather than stopping the flight."""


def _wanted(compid: int, msgid: int) -> bool:
    return msgid in _FRAME_MSGIDS


@dataclass
class EstimateStats:
    frames: int = 0
    duplicates: int = 0
    resets: int = 0
    stale: int = 0
    undecodable: int = 0


class EstimateNode:
    def __init__(self, core: EstimatorCore, link, tlog=None, face=None, gcs_links=(), gps_in=None):
        self.core = core
        self.link = link
        self.tlog = tlog
        self.face = face
        self.gcs_links = list(gcs_links)
        self.gps_in = gps_in  # quadsitl.nodes.nmea_in.NmeaGpsInput: GPS from NMEA instead of HIL_GPS
        self.stats = EstimateStats()
        self.mav_primary = make_mav(SYSTEM_ID, PRIMARY_COMPONENT)
        self.mav_filter = {name: make_mav(SYSTEM_ID, ATTITUDE_FILTERS[name][2]) for name in core.config.attitude}
        pos = core.config.position
        self.mav_position = make_mav(SYSTEM_ID, POSITION_FILTERS[pos][2])
        # the tlog's copy of the bytes read off the NMEA serial input (hil.encode_serial_gps), from
        # the UART bridge's component: its own sequence numbers, so --tlog changes no answer's bytes
        self.mav_serial = make_mav(SYSTEM_ID, hil.SERIAL_GPS_READ_COMPONENT)
        self.primary = core.config.attitude[0]
        self._decoder = Decoder()
        self._last_usec = None
        self._last_answer = b""
        self._last_datagram = b""  # the sensor datagram _last_answer answers
        self._recent: dict = {}  # the run's last RECENT_FRAMES datagrams answered, oldest first
        self._deferred = b""  # the other filters' packets of the last frame, for the next answer
        self._pending = None  # (output, time_usec) whose other filters have not run yet
        self.last_output = None
        self._stop = False

    @property
    def last_time_usec(self):
        return self._last_usec

    def stop(self) -> None:
        self._stop = True

    # --------------------------------------------------------------------------------- frames

    def answer_packets(self, out, time_usec: int) -> list[bytes]:
        """The lock-step answer's packets for ``out`` (the primary's estimates and position)."""
        ms = hil.time_boot_ms_of_frame(time_usec)
        mp = self.mav_primary
        pk = [
            encode(mp, hil.encode_attitude_quaternion(mp, ms, out.q_nb, out.omega_b)),
            encode(mp, hil.encode_attitude(mp, ms, out.q_nb, out.omega_b)),
        ]
        origin = self.core.position.origin
        if origin is not None:
            # no position before the local origin (the first 3D fix), as ArduPilot sends none
            # without one (until session 16 zeros went out, and the simulator flew on them)
            pk.append(encode(mp, hil.encode_local_position_ned(mp, ms, out.p_n, out.v_n)))
            # the absolute position, so a consumer can compare in its own frame (the local
            # origin is the first GPS fix, itself off by that fix's error)
            lat, lon, alt = ned_to_geodetic(out.p_n, (origin.lat_deg, origin.lon_deg, origin.alt_m))
            heading = float(quat_to_euler(out.q_nb)[2])
            pk.append(encode(mp, hil.encode_global_position_int(mp, ms, float(lat), float(lon), float(alt),
                                                                -float(out.p_n[2]), out.v_n, heading)))
        pk.extend(self.filter_packets(out, time_usec, (out.primary,)))
        if origin is not None:
            mv = self.mav_position
            pk.append(encode(mv, hil.encode_local_position_ned(mv, ms, out.p_n, out.v_n)))
        return pk

    def filter_packets(self, out, time_usec: int, names) -> list[bytes]:
        """ATTITUDE_QUATERNION of each filter in ``names`` from its own component id."""
        ms = hil.time_boot_ms_of_frame(time_usec)
        pk = []
        for name in names:
            mav = self.mav_filter[name]
            pk.append(encode(mav, hil.encode_attitude_quaternion(mav, ms, out.attitude[name], out.omega_b)))
        return pk

    def handle_datagram(self, data: bytes) -> bytes | None:
        """Decode what the estimator reads (HIL_SENSOR, HIL_GPS; the truth and anything else
        stay raw, for the tlog) and process the frame. A datagram equal to the last one is the
        simulator resending it: answered from the cache, also when it carries the reset bit
        (frame 0 does: re-initialising on each resend would re-encode the answer under new
        sequence numbers, and the recording would miss the ones the simulator dropped)."""
        if data and data == self._last_datagram and self._last_answer:
            self.stats.duplicates += 1
            return self._last_answer
        if data and data in self._recent:
            # a copy of a frame of this run answered before the last one: late, on a link that
            # reorders datagrams (never on loopback). Its answer went out; processing it again
            # would take its older time for a new run and re-initialise the core. Byte for
            # byte, so a new run over the same times is not taken for one. The run's first
            # frame (the reset bit) is not kept: a new run of the same seed starts with the
            # same bytes, and is the likelier of the two (docs/lockstep.md)
            self.stats.stale += 1
            return None
        resets = self.stats.resets
        msgs, rest = self._decoder.decode_selected(data, _wanted)
        answer = self.handle_frame(msgs, rest)
        if answer is not None:
            self._last_datagram = data
            if self.stats.resets != resets:  # a new run: its own frames from here
                self._recent.clear()
            else:
                self._recent[data] = None
                if len(self._recent) > RECENT_FRAMES:
                    del self._recent[next(iter(self._recent))]
        return answer

    def handle_frame(self, msgs, raw=()) -> bytes | None:
        """Process one sensor datagram's messages (``raw``: its packets left undecoded, recorded
        as they are); returns the answer datagram (or None).  Call :meth:`finish_frame` once the
        answer is on its way: it runs the other filters of this frame."""
        sensor = None
        gps_msgs = []
        nmea_second = False
        for m in msgs:
            t = m.get_type()
            if t == "HIL_SENSOR":
                sensor = m
            elif t == "HIL_GPS":
                gps_msgs.append(m)
            elif t == "NAMED_VALUE_INT" and hil.is_nmea_second(m):
                nmea_second = True
        if sensor is None:
            return None
        t_us = int(sensor.time_usec)
        try:
            imu, mag, baro, reset = hil.decode_hil_sensor(sensor)
        except hil.HilDecodeError:
            # legal MAVLink this link cannot use as a frame (no IMU sample: a sender that puts
            # its compass in a HIL_SENSOR of its own): counted and dropped, never fatal
            self.stats.undecodable += 1
            return None
        if t_us == self._last_usec and not reset:
            self.stats.duplicates += 1
            return self._last_answer
        self.finish_frame()  # normally done already, right after the previous answer was sent
        if reset or (self._last_usec is not None and t_us < self._last_usec):
            self.stats.resets += 1
            self.core.reset()
            self._deferred = b""  # the previous flight's estimates are not this flight's
        gps = None
        if self.gps_in is not None:
            # a second announced by the simulator is waited for: on the frame it precedes, every run
            gps = self.gps_in.poll(imu.t_s, wait_s=NMEA_WAIT_S if nmea_second else 0.0)
        else:
            for g in gps_msgs:
                if int(g.time_usec) == t_us:
                    gps = hil.decode_hil_gps(g)
        if self.face is not None:
            self.face.apply_pending(self)
        out = self.core.process_primary(imu, mag, baro, gps, self.primary)
        self.last_output = out
        packets = self.answer_packets(out, t_us)
        datagram = b"".join(packets) + self._deferred
        self._deferred = b""
        self._pending = (out, t_us)
        self._last_usec = t_us
        self._last_answer = datagram
        self.stats.frames += 1
        if self.tlog is not None:
            for m in msgs:
                self.tlog.write(t_us, m.get_msgbuf())
            for p in raw:
                self.tlog.write(t_us, p)
            if self.gps_in is not None and self.gps_in.last_read:
                # what this frame read off the serial line: replay feeds it back frame by frame
                for m in hil.encode_serial_gps(self.mav_serial, self.gps_in.last_read, self.gps_in.baud):
                    self.tlog.write(t_us, encode(self.mav_serial, m))
            for p in packets:
                self.tlog.write(t_us, p)
        return datagram

    def finish_frame(self) -> None:
        """Run the other attitude filters of the last frame answered; their estimates go out
        with the next answer (and with a repeat of this frame's)."""
        if self._pending is None:
            return
        out, t_us = self._pending
        self._pending = None
        self.core.process_others()
        others = [n for n in self.mav_filter if n != out.primary]
        packets = self.filter_packets(out, t_us, others)
        self._deferred = b"".join(packets)
        self._last_answer += self._deferred
        if self.tlog is not None:
            for p in packets:
                self.tlog.write(t_us, p)

    def answer(self, data: bytes) -> bytes | None:
        """:meth:`handle_datagram` and :meth:`finish_frame` in one call, for in-process use."""
        ans = self.handle_datagram(data)
        self.finish_frame()
        return ans

    def run(self, idle_exit_s: float | None = None) -> EstimateStats:
        last_rx = time.monotonic()
        while not self._stop:
            data = self.link.recv(0.05)
            now = time.monotonic()
            if data:
                last_rx = now
                ans = self.handle_datagram(data)
                if ans:
                    self.link.send(ans)
                self.finish_frame()
                if self.face is not None:
                    self.face.after_frame(self)
            elif idle_exit_s is not None and now - last_rx > idle_exit_s:
                break
            if self.face is not None:
                self.face.poll(self)
        return self.stats
