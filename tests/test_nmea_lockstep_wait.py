"""Lock-step over the NMEA serial line: a frame that follows a GPS second gets that second's fix.

A Linux pty hands a master write to the slave through a work queue: a read straight after the
write misses the bytes (session-13 audit, kernel 6.18: 20 000 of 20 000; delivered after a
median 10 us, at most 4.9 ms). The simulator therefore marks the frame that follows an unpaced
second (NAMED_VALUE_INT ``hil.NMEA_SECOND_NAME``, the second's byte count) and the estimator
waits, up to ``NMEA_WAIT_S`` of wall time, for that second's GGA + VTG before it processes the
frame: the fix is fused on its own frame whatever the delivery delay."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import hil
from protocol.mavlink import Decoder, encode, make_mav
from protocol.nmea import checksum
from protocol.serial_link import open_nmea_port
from quadsitl.nodes.nmea_in import NmeaGpsInput


def s(body: str) -> bytes:
    return b"$" + body.encode() + b"*%02X\r\n" % checksum(body.encode())


SECOND = (s("GPGGA,120001.00,4413.2040,N,01202.4180,E,1,08,1.2,30.0,M,0.0,M,,")
          + s("GPVTG,90.0,T,,M,3.888,N,7.200,K,A"))  # 2 m/s east


class _SlowReader:
    """A line whose bytes come off after ``empty_reads`` empty reads; ``wait_readable`` moves
    the fake clock on by the time it was asked to wait."""

    def __init__(self, data: bytes, empty_reads: int, clock):
        self.data, self.left, self.clock = data, empty_reads, clock
        self.waits = 0

    def read_available(self) -> bytes:
        if self.left > 0:
            self.left -= 1
            return b""
        data, self.data = self.data, b""
        return data

    def wait_readable(self, timeout_s: float) -> bool:
        self.waits += 1
        self.clock.t += timeout_s
        return False

    def close(self):
        pass


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_an_announced_second_is_waited_for_and_fused_on_its_frame():
    clock = _Clock()
    reader = _SlowReader(SECOND, empty_reads=3, clock=clock)
    said = []
    inp = NmeaGpsInput("fake", reader=reader, warn=said.append, clock=clock)
    fix = inp.poll(1.0, wait_s=1.0)
    assert fix is not None and fix.t_s == 1.0  # stamped with the frame it belongs to
    assert np.allclose(fix.v_n[:2], [0.0, 7.2 / 3.6], atol=1e-9)
    assert reader.waits == 3 and inp.late == 0 and said == []


def test_without_the_announcement_the_poll_does_not_wait():
    # a real receiver's line (no simulator, no marker): what has arrived, at once
    clock = _Clock()
    reader = _SlowReader(SECOND, empty_reads=3, clock=clock)
    inp = NmeaGpsInput("fake", reader=reader, warn=lambda t: None, clock=clock)
    assert inp.poll(1.0) is None and reader.waits == 0
    assert [inp.poll(1.004 + 0.004 * k) for k in range(3)][-1] is not None  # the 4th read has it


def test_a_second_that_never_comes_is_counted_late_said_once_and_does_not_stop_the_flight():
    clock = _Clock()
    reader = _SlowReader(b"", empty_reads=10**9, clock=clock)
    said = []
    inp = NmeaGpsInput("fake", reader=reader, warn=said.append, clock=clock)
    assert inp.poll(1.0, wait_s=1.0) is None
    assert inp.poll(2.0, wait_s=1.0) is None
    assert inp.late == 2 and len(said) == 1 and "had not arrived after 1 s" in said[0]
    assert clock.t == pytest.approx(2.0, abs=0.06)  # each wait ended at its deadline (0.05 s steps)


def test_on_a_real_pty_the_fix_comes_in_the_poll_right_after_the_write():
    # the race itself: the write and the poll back to back, as the simulator and the estimator
    # do in lock-step (the frame's UDP hop is the only thing between them)
    with open_nmea_port("pty", 4800, paced=False) as line:
        inp = NmeaGpsInput(line.device_path, 4800, warn=lambda t: None)
        for k in range(20):
            line.write(SECOND)
            assert line.drain()
            fix = inp.poll(float(k), wait_s=1.0)
            assert fix is not None and fix.t_s == float(k), k
        assert inp.late == 0 and inp.fixes == 20
        inp.close()


class _RecordingInput:
    def __init__(self):
        self.calls = []

    def poll(self, t_s, wait_s=0.0):
        self.calls.append((t_s, wait_s))
        return None


def _frame(mav, t_us: int, nmea_bytes: int = 0) -> bytes:
    from quadsitl.samples import BaroSample, ImuSample

    imu = ImuSample(t_us * 1e-6, np.zeros(3), np.array([0.0, 0.0, -9.80665]))
    baro = BaroSample(t_us * 1e-6, 101325.0, 288.15, 0.0)
    pk = [encode(mav, hil.encode_hil_sensor(mav, imu, None, baro, t_us, t_us == 0))]
    if nmea_bytes:
        pk.append(encode(mav, hil.encode_nmea_second(mav, nmea_bytes, t_us)))
    return b"".join(pk)


def test_the_estimator_waits_only_on_a_frame_the_simulator_marked():
    from quadsitl.estimation import CoreConfig, EstimatorCore
    from quadsitl.nodes.estimate_node import NMEA_WAIT_S, EstimateNode

    gps = _RecordingInput()
    node = EstimateNode(EstimatorCore(CoreConfig(declination_deg=0.0)), link=None, gps_in=gps)
    mav = make_mav(100, 1)
    for k, marked in enumerate([False, True, False]):
        assert node.handle_datagram(_frame(mav, 4000 * k, len(SECOND) if marked else 0)) is not None
    assert gps.calls == [(0.0, 0.0), (0.004, NMEA_WAIT_S), (0.008, 0.0)]
    # the marker decodes as what it is, and nothing else is taken for it
    msg = Decoder().decode_datagram(_frame(mav, 4000, 109))[1]
    assert hil.is_nmea_second(msg) and msg.value == 109
    with pytest.raises(ValueError, match="n_bytes"):
        hil.encode_nmea_second(mav, 0, 4000)
