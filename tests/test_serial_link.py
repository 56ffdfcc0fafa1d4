"""The NMEA serial line: pty round trip, pacing at the baud rate, consumer behaviour, errors,
the byte budget."""

from __future__ import annotations

import os
import time
import warnings

import numpy as np
import pytest
import serial

from protocol.nmea import NmeaConfig, NmeaParser, GgaVtgPairer, render_second
from protocol.serial_link import (
    NmeaReader,
    SerialLinkError,
    line_bytes_per_s,
    open_nmea_port,
)
from quadsitl.nodes.nmea_out import (
    NmeaBudgetError,
    NmeaOutput,
    attach_nmea,
    check_budget,
    worst_case_second_bytes,
)
from quadsitl.samples import GpsFix
from sitl.scenario import load_scenario
from sitl.simulation import Simulation


def sim_fixes(duration_s=3.0, seed=1):
    sim = Simulation(load_scenario("thesis").replace(duration_s=duration_s, seed=seed), record=False)
    out = []
    while not sim.done:
        f = sim.sense()
        if f.gps is not None:
            out.append(f.gps)
        sim.advance()
    return out


def read_until(reader_read, n_bytes, timeout_s=3.0):
    got = b""
    deadline = time.monotonic() + timeout_s
    while len(got) < n_bytes and time.monotonic() < deadline:
        got += reader_read()
        time.sleep(0.005)
    return got


def assert_fix_close(a: GpsFix, b: GpsFix):
    # printed precision (docs/nmea.md): 1e-4 arc-minute rounded -> half of it = 8.3e-7 deg;
    # altitude 0.1 m rounded -> 0.05 m; speed 0.01 km/h -> 1.4 mm/s rounded, plus the course's
    # 0.05 deg at the speed (s * 8.7e-4)
    assert abs(a.lat_deg - b.lat_deg) <= 0.5e-4 / 60 + 1e-12
    assert abs(a.lon_deg - b.lon_deg) <= 0.5e-4 / 60 + 1e-12
    assert abs(a.alt_m - b.alt_m) <= 0.05 + 1e-9
    tol_v = 0.005 / 3.6 + b.ground_speed * np.radians(0.05) + 1e-9
    assert abs(a.v_n[0] - b.v_n[0]) <= tol_v + 0.005 / 3.6
    assert abs(a.v_n[1] - b.v_n[1]) <= tol_v + 0.005 / 3.6
    assert a.satellites == b.satellites
    assert abs(a.utc_s - b.utc_s) <= 0.005 + 1e-9


def test_pty_round_trip_with_pyserial_consumer():
    fixes = sim_fixes(3.0)
    with open_nmea_port("pty", 4800, paced=False) as line:
        assert line.device_path.startswith("/dev/")
        # pyserial as the independent consumer (what a user's script would open)
        ser = serial.Serial(line.device_path, 4800, timeout=0)
        try:
            data = b"".join(render_second(f) for f in fixes)
            for f in fixes:
                line.write(render_second(f))
                assert line.drain()
            got = read_until(lambda: ser.read(4096), len(data))
        finally:
            ser.close()
    assert got == data  # raw mode: no CR/LF translation, no echo, nothing lost
    parser, pairer = NmeaParser(), GgaVtgPairer()
    back = [fx for item in parser.feed(got) if (fx := pairer.push(item)) is not None]
    assert len(back) == len(fixes)
    for a, b in zip(back, fixes):
        assert a.fix_type == 3
        assert_fix_close(a, b)


def test_consumer_may_close_and_reopen():
    fixes = sim_fixes(3.0)
    with open_nmea_port("pty", 4800, paced=False) as line:
        for f in fixes:
            r = NmeaReader(line.device_path)
            want = render_second(f)
            line.write(want)
            got = read_until(r.read_available, len(want))
            r.close()  # the last outside fd on the slave closes; the line must survive it
            assert got == want
        assert line.counters["bytes_written"] == sum(len(render_second(f)) for f in fixes)


def test_paced_write_takes_the_line_time():
    fixes = sim_fixes(2.0)
    data = b"".join(render_second(f) for f in fixes)
    with open_nmea_port("pty", 4800, paced=True) as line:
        r = NmeaReader(line.device_path)
        line_time_s = len(data) * 10 / 4800  # 8N1: 10 bit times per byte
        t0 = time.monotonic()
        for f in fixes:
            line.write(render_second(f))  # returns at once: a UART's transmit buffer
        t_write = time.monotonic() - t0
        time.sleep(line_time_s / 2)
        half = r.read_available()
        assert line.drain(timeout_s=5.0)
        wall_s = time.monotonic() - t0
        rest = read_until(r.read_available, len(data) - len(half))
        r.close()
    assert t_write < line_time_s / 4
    # lower bound only (a busy machine can only make it slower)
    assert wall_s >= line_time_s
    # at half the line time at most half the bytes can have left, plus one 8-byte chunk
    assert len(half) <= len(data) / 2 + 8
    assert half + rest == data


def test_unpaced_write_never_blocks_without_consumer():
    # 200 s of sentences = ~22 kB, more than a pty buffers; nobody reads: the stale input is
    # discarded (a real line does not keep old seconds) and the writer never stalls
    data = render_second(sim_fixes(1.0)[0])
    with open_nmea_port("pty", 4800, paced=False) as line:
        t0 = time.monotonic()
        for _ in range(200):
            line.write(data)
        assert time.monotonic() - t0 < 5.0
        assert line.counters["stale_flushes"] >= 1
        assert line.counters["bytes_written"] == 200 * len(data)


def test_paced_queue_is_bounded():
    data = render_second(sim_fixes(1.0)[0])
    with open_nmea_port("pty", 4800, paced=True) as line:
        for _ in range(40):  # 40 seconds of sentences at once: 4 s of line time fit (TX_BUFFER_S)
            line.write(data)
        assert line.queued_bytes <= 4.0 * line_bytes_per_s(4800)
        assert line.counters["writes_dropped"] > 0
        assert line.counters["bytes_dropped"] % len(data) == 0  # whole seconds only


def test_reader_sees_hang_up():
    line = open_nmea_port("pty", 4800)
    r = NmeaReader(line.device_path)
    line.close()
    with pytest.raises(SerialLinkError, match="hang-up|writer"):
        for _ in range(50):
            r.read_available()
            time.sleep(0.01)
    r.close()


def test_errors_are_typed(tmp_path):
    with pytest.raises(SerialLinkError, match="no such device"):
        open_nmea_port("/dev/does-not-exist")
    with pytest.raises(SerialLinkError, match="no such device"):
        NmeaReader("/dev/does-not-exist")
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    with pytest.raises(SerialLinkError, match="not a serial device"):
        NmeaReader(str(plain))
    with pytest.raises(SerialLinkError, match="baud"):
        open_nmea_port("pty", 4801)
    with pytest.raises(SerialLinkError, match="baud"):
        NmeaReader("/dev/null", 0)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to another user in a child")
def test_permission_denied_is_clear():
    with open_nmea_port("pty", 4800) as line:
        os.chmod(line.device_path, 0o600)  # owner root, as devpts creates it
        rfd, wfd = os.pipe()
        pid = os.fork()
        if pid == 0:  # child: become 'nobody' and try to open the device
            msg = b"opened"
            try:
                os.setuid(65534)
                NmeaReader(line.device_path)
            except SerialLinkError as e:
                msg = str(e).encode()
            except BaseException as e:  # report anything else to the parent
                msg = repr(e).encode()
            os.write(wfd, msg)
            os._exit(0)
        os.close(wfd)
        msg = os.read(rfd, 4096).decode()
        os.close(rfd)
        os.waitpid(pid, 0)
    assert "permission denied" in msg, msg


def test_byte_budget():
    # 8N1 at B baud carries B/10 bytes per second; the worst-case second is every field at its
    # widest (docs/nmea.md): 118 B with the default config, 126 B with a magnetic course and a
    # 3-digit geoid separation
    assert worst_case_second_bytes() == 118
    wide = NmeaConfig(geoid_sep_m=-200.0, declination_deg=-180.0)
    assert worst_case_second_bytes(wide) == 126
    assert check_budget(4800) == pytest.approx(118 / 480)
    assert check_budget(1200) == pytest.approx(118 / 120)  # fits, 98 % of the line
    with pytest.raises(NmeaBudgetError, match="120 B/s.*126"):
        check_budget(1200, wide)  # 1260 bit/s needed
    with pytest.raises(NmeaBudgetError, match="at least 1200"):  # 1180 bit/s: the next standard rate
        check_budget(600)
    with pytest.raises(NmeaBudgetError):
        attach_nmea("pty", 300)


def test_output_warns_when_fixes_outrun_the_line():
    fixes = sim_fixes(1.0)
    f0 = fixes[0]
    with open_nmea_port("pty", 1200, paced=False) as line:
        out = NmeaOutput(line)
        out.on_gps(f0)
        # 109 B take 0.91 s at 1200 baud: a fix 0.5 s later cannot fit
        fast = GpsFix(**{**f0.__dict__, "t_s": f0.t_s + 0.5})
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            out.on_gps(fast)
        assert out.counters["over_budget"] == 1
        assert any("falls behind" in str(x.message) for x in w)
        assert out.counters["seconds"] == 2


def test_attach_nmea_returns_the_device_path():
    out, path = attach_nmea("pty", 4800, paced=False)
    try:
        assert path == out.line.device_path and os.path.exists(path)
        r = NmeaReader(path)
        f = sim_fixes(1.0)[0]
        sent = out.on_gps(f)
        assert read_until(r.read_available, len(sent)) == sent == render_second(f)
        r.close()
    finally:
        out.close()


def test_sim_nmea_pty_prints_the_device_first_and_writes_sentences():
    """`quadsitl sim --nmea pty` prints the pseudo-terminal a consumer should open as its first
    line, then writes GGA+VTG for every GPS fix (3 simulated seconds: fixes at 0, 1, 2 s)."""
    import subprocess
    import sys

    from protocol.nmea import GgaSentence, NmeaParser, VtgSentence
    from protocol.serial_link import NmeaReader

    proc = subprocess.Popen([sys.executable, "-m", "quadsitl.cli", "sim", "--scenario", "hover", "--duration", "3",
                             "--estimator", "none", "--nmea", "pty", "--speed", "1", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        device = proc.stdout.readline().strip()
        assert device.startswith("/dev/pts/"), device
        reader = NmeaReader(device)
        data = b""
        import time

        from protocol.serial_link import SerialLinkError

        deadline = time.monotonic() + 20
        try:
            while time.monotonic() < deadline:
                data += reader.read_available()
                time.sleep(0.05)
        except SerialLinkError:
            pass  # the sim finished and closed the line: everything it wrote has been read
        reader.close()
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == 0, proc.stderr.read()
    items = NmeaParser().feed(data)
    assert sum(isinstance(i, GgaSentence) for i in items) >= 2
    assert sum(isinstance(i, VtgSentence) for i in items) >= 2
