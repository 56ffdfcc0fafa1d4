"""``quadsitl nmea``: the simulator's GPS alone, as a Lassen SQ on a serial line."""

from __future__ import annotations

import signal
import sys
import time

import click

from quadsitl.cli import DURATION, SEED, Finite, _load_scenario, check_output_file, nmea_config, nmea_rmc_options

HELP = """Send the simulator's GPS as a Trimble Lassen SQ does: $GPGGA then $GPVTG once a second,
8N1, on a pseudo-terminal or a serial port, for any NMEA consumer (gpsd, an autopilot, a logger).

The scenario's physics flies with the controller on the true state; each GPS fix (1 Hz) is
rendered as GGA+VTG (position 1e-4 arc-minute = 0.19 m, altitude 0.1 m MSL, speed 0.01 kn and
km/h, course 0.1 deg) and written when simulated time reaches it.

With --port pty the slave device path (e.g. /dev/pts/5) is the first line on stdout (flushed),
for scripts: `gpsd -N -n -b -s 4800 -S 2947 /dev/pts/5`.

Byte budget: a second with a fix takes 107-118 bytes (109 in the thesis scenario; up to 126
with a magnetic course and a 3-digit geoid), 64 without a fix. 8N1 spends 10 bits a byte, so
4800 baud carries 480 B/s: the pair fills 22-25 % of each second (0.22-0.25 s of line time).
Below 1200 baud a worst-case second no longer fits and the command refuses to start. Ctrl-C (or SIGTERM) stops cleanly and prints a summary on stderr.

--rmc adds an RMC first in each second (time, date, speed, course: at most 191 B a second with
GGA+VTG, 2400 baud at least), not the Lassen SQ's default output but what gpsd needs to report
time and velocity.

--replay FILE sends a recorded receiver's output instead (for example gpsd's regression
captures): the file's bytes as they are, cut into the receiver's output cycles at each new fix
time (GGA, RMC, GLL, GNS), one cycle at a time on the cycles' own clock (1 s apart where the
capture gives no time), at --speed; --scenario, --duration and --seed are then ignored. A
receiver that sent more than the line carries at --baud (a u-blox at 9600 sends up to 760 B a
second) falls behind, and whole cycles are dropped and counted."""


def _speed(ctx, param, value):
    if value == "max":
        return None
    try:
        v = float(value)
    except ValueError:
        raise click.BadParameter(f"expected 'max' or a positive number, got {value!r}")
    if not v > 0:
        raise click.BadParameter(f"expected 'max' or a positive number, got {value!r}")
    return v


@click.command(name="nmea", help=HELP)
@click.option("--port", "port", required=True,
              help="'pty' (create a pseudo-terminal and print its slave path) or a serial device path.")
@click.option("--baud", type=int, default=4800, show_default=True,
              help="Line rate in bit/s, 8N1 (standard rates 300..230400).")
@click.option("--scenario", "scenario_name", default="thesis", show_default=True,
              help="Scenario preset name or TOML file (docs/scenarios.md).")
@click.option("--duration", type=DURATION, default=None,
              help="Simulated seconds to run.  [default: the scenario's]")
@click.option("--seed", type=SEED, default=None, help="Random seed.  [default: the scenario's]")
@click.option("--speed", default="1", show_default=True, callback=_speed,
              help="Real-time factor (1 = real time, bytes paced at the baud rate); 'max' = as fast "
                   "as possible, each second written whole and drained before the next (tests).")
@click.option("--wait-consumer", "wait_s", type=Finite(min=0.0), default=0.0, show_default=True,
              help="pty only: wait up to this many wall-clock seconds for a program to open the "
                   "device before the first fix (0 = start at once).")
@click.option("--linger", "linger_s", type=Finite(min=0.0), default=2.0, show_default=True,
              help="At the end, wait up to this many wall-clock seconds for the consumer to read "
                   "what is queued before closing (a pty loses unread bytes when it closes).")
@click.option("--log", "log_path", type=click.Path(dir_okay=False, writable=True), default=None,
              help="Also write every byte sent to this file.")
@click.option("--replay", "replay_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Send this recorded NMEA capture instead of the simulator's GPS (see above).")
@nmea_rmc_options
def command(port, baud, scenario_name, duration, seed, speed, wait_s, linger_s, log_path, replay_path, rmc, rmc_date):
    from protocol.serial_link import SerialLinkError
    from quadsitl.nodes.nmea_out import attach_nmea
    from sitl.simulation import Simulation

    cycles = None
    if replay_path is not None:
        from protocol.nmea import capture_seconds
        from quadsitl.commands.estimate import _given

        with open(replay_path, "rb") as f:
            cycles = capture_seconds(f.read())
        if not any(data.lstrip().startswith(b"$") or b"\n$" in data for _, data in cycles):
            click.echo(f"quadsitl nmea: --replay {replay_path}: no NMEA sentence in the file (a line beginning "
                       "with $)", err=True)
            sys.exit(2)
        unused = [opt for opt, name in (("--scenario", "scenario_name"), ("--duration", "duration"),
                                        ("--seed", "seed"), ("--rmc", "rmc"), ("--date", "rmc_date")) if _given(name)]
        if unused:
            click.echo(f"quadsitl nmea: {', '.join(unused)}: ignored with --replay (the capture is sent as it is)",
                       err=True)
    else:
        sc = _load_scenario(scenario_name, duration, seed)
    check_output_file(log_path, "--log", "nmea")
    log = open(log_path, "wb") if log_path else None
    try:
        # a replay sends the capture as it is: --rmc plays no part (said above), not even in the budget
        from protocol.nmea import NmeaConfig

        cfg = nmea_config(rmc, rmc_date, "nmea") if cycles is None else NmeaConfig()
        out, device = attach_nmea(port, baud, paced=speed is not None, log=log, config=cfg)
    except SerialLinkError as exc:
        click.echo(f"quadsitl nmea: {exc}", err=True)
        sys.exit(2)
    click.echo(device)
    sys.stdout.flush()

    def on_term(signum, frame):
        raise KeyboardInterrupt

    old_term = signal.signal(signal.SIGTERM, on_term)
    interrupted = False
    sim = Simulation(sc, record=False) if cycles is None else None
    wall0 = None
    try:
        if wait_s > 0 and not out.line.wait_consumer(wait_s):
            click.echo(f"quadsitl nmea: nobody opened {device} within {wait_s:g} s; sending anyway",
                       err=True)
        wall0 = time.monotonic()
        if cycles is not None:
            _send_capture(out, cycles, speed, wall0, log)
        while sim is not None and not sim.done:
            frame = sim.sense()
            if frame.gps is not None:
                if speed is not None:
                    lag = frame.gps.t_s / speed - (time.monotonic() - wall0)
                    if lag > 0:
                        time.sleep(lag)
                out.on_gps(frame.gps)
            sim.advance()
        out.close(linger_s)
    except KeyboardInterrupt:
        from quadsitl.progress import ignore_further_interrupts

        ignore_further_interrupts()  # a second Ctrl-C must not cut the log's close short
        interrupted = True
        out.close()
    except SerialLinkError as exc:
        click.echo(f"quadsitl nmea: {exc}", err=True)
        out.close()
        sys.exit(1)
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if log is not None:
            log.close()
    c = out.counters
    wall = time.monotonic() - wall0 if wall0 is not None else 0.0
    line = out.line.counters
    what = "seconds" if cycles is None else f"of the capture's {len(cycles)} cycles"
    click.echo(
        f"quadsitl nmea: {c['seconds']} {what}, {c['bytes']} B at {baud} baud in {wall:.1f} s wall"
        + (f", {line['writes_dropped']} {'seconds' if cycles is None else 'cycles'} dropped"
           if line["writes_dropped"] else "")
        + (" (interrupted)" if interrupted else ""), err=True)
    if interrupted:
        sys.exit(130)


MAX_CYCLE_GAP_S = 5.0
"""A capture's cycles more than this far apart in fix time (or out of order: a receiver's clock
jump) are sent 1 s apart instead; a time of day that wraps at midnight keeps its own step."""


def _send_capture(out, cycles, speed, wall0, log) -> None:
    """Write ``cycles`` (protocol.nmea.capture_seconds) to the line, each at its own time on the
    capture's clock divided by ``speed`` (None: at once, each drained before the next)."""
    due, prev = 0.0, None
    for k, (t, data) in enumerate(cycles):
        if k:
            gap = (t - prev) % 86400.0 if prev is not None and t is not None else None  # across midnight too
            due += gap if gap is not None and 0.0 < gap <= MAX_CYCLE_GAP_S else 1.0
        prev = t
        if speed is not None:
            lag = due / speed - (time.monotonic() - wall0)
            if lag > 0:
                time.sleep(lag)
        out.line.write(data)
        if not out.line.paced:
            out.line.drain()
        if log is not None:
            log.write(data)
            log.flush()
        out.counters["seconds"] += 1
        out.counters["bytes"] += len(data)
