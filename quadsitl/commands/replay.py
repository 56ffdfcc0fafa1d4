"""``quadsitl replay FILE``: drive the estimators from a recording and score them (docs/replay.md)."""

from __future__ import annotations

import math
import os
import sys
import time

import click

from quadsitl.cli import Finite, json_text


def _names(value: str) -> tuple:
    return tuple(x.strip() for x in value.split(",") if x.strip())


class Declination(Finite):
    """deg east in [-180, 180], or 'auto' (None: the automatic declination), as fly and estimate take it."""

    name = "auto|deg"

    def convert(self, value, param, ctx):
        if isinstance(value, str) and value.strip().lower() == "auto":
            return None
        return super().convert(value, param, ctx)


def _fmt(x: float) -> str:
    return "     nan" if not math.isfinite(x) else f"{x:8.3f}"


@click.command("replay", short_help="A tlog, DataFlash .bin or ULog back through the filters.")
@click.argument("file", type=click.Path(dir_okay=True))
@click.option("--attitude", default="dcm,madgwick,suh,ferrarese", show_default=True,
              help="Attitude filters to run, comma separated; the first is primary.")
@click.option("--position", type=click.Choice(["kalman", "ardupilot"]), default="kalman", show_default=True,
              help="Position filter (scored on our own tlogs only: a real log has no position truth).")
@click.option("--skip", "skip_s", type=Finite(min=0.0), default=None,
              help="Seconds at the start left out of the scores (alignment).  [default: our tlogs from the plan's "
                   "mission start the simulator recorded (0 without it); real logs 30, or a quarter of the span of a "
                   "log shorter than 120 s]")
@click.option("--until", "until_s", type=Finite(min=0.0, min_open=True), default=None,
              help="Score only up to this many seconds after the first IMU sample (the same origin as --skip, "
                   "so --skip 30 --until 215 scores 30-215 s; it must exceed --skip).  [default: to the end]")
@click.option("--format", "fmt", type=click.Choice(["auto", "tlog", "dataflash", "ulog"]), default="auto",
              show_default=True,
              help="Insist on a file kind: tlog (MAVLink), dataflash (ArduPilot .bin), ulog (PX4 ULog .ulg); "
                   "auto: decide from the file's bytes.")
@click.option("--declination", "declination_deg", type=Declination(-180.0, 180.0), default=None,
              help="Fixed magnetic declination, deg east, or 'auto' (as fly's).  [default, auto: IGRF at the first GPS fix; before it, "
                   "or without one, the log's own setting (ArduPilot COMPASS_DEC, PX4 EKF2_MAG_DECL / "
                   "ATT_MAG_DECL), else 2.5]")
@click.option("--params", "params_files", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="Filter parameters from `quadsitl tune` result files (best_<filter>.json), repeatable.")
@click.option("--tuning", type=click.Choice(["flight", "defaults"]), default="flight", show_default=True,
              help="As `estimate --tuning`: flight = the closed-loop tuning `fly` and `estimate` use by "
                   "default; defaults = every filter's own defaults.")
@click.option("--gps-accel/--no-gps-accel", default=False, show_default=True,
              help="Give the filters the GPS-velocity acceleration (as `estimate --gps-accel`).")
@click.option("--gyro-cal", "gyro_cal_s", type=Finite(0.0, 600.0), default=2.0, show_default=True,
              help="At most this many seconds of at-rest gyro calibration from the first sample, as "
                   "`estimate --gyro-cal` (closes when the vehicle moves; 0 = none).")
@click.option("--compass-offsets", "compass_offsets", type=click.Path(exists=True, dir_okay=False), default=None,
              help="Pre-flight compass calibration file, as `estimate --compass-offsets`.")
@click.option("--gps-delay", "gps_delay_s", type=Finite(0.0, 2.0), default=0.0, show_default=True,
              help="Age of each GPS fix when it arrives, s, as `estimate --gps-delay` (give the live run's "
                   "value for the bit-for-bit check; on a real log it acts only with --gps-accel).")
@click.option("--mag-noise", "mag_noise_ut", type=Finite(min=1e-4, max=10.0), default=0.1,
              show_default=True,
              help="Per-axis magnetometer noise, uT (1e-4 to 10), that the in-flight compass calibration's start rules "
                   "assume (0.1: the simulated HMR3300). A real compass is often noisier (PX4's sample log: "
                   "0.7); with the default its fits are refused and the field is used as logged.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Write replay_attitude.png (the filters and the reference over time) and replay_error.png "
                   "(each filter minus the reference) into this directory, and on an ArduPilot log "
                   "replay_autopilot_dcm.png (our DCM set up as the autopilot's against its own) (needs matplotlib: "
                   "pip install 'quadsitl[plot]').  [default: no figures]")
@click.option("--autopilot-dcm/--no-autopilot-dcm", default=True, show_default=True,
              help="ArduPilot logs holding its DCM's attitude (ATT when the EKF was off, else AHR2 / AHRS2): "
                   "also run our DCM set up as that one (the log's AHRS_RP_P / AHRS_YAW_P, AHRS_GPS_USE, "
                   "COMPASS_USE, COMPASS_DEC and the moment its automatic declination took over; heading "
                   "seeded from it) and score it against it.")
@click.option("--gps", "gps_source", type=click.Choice(["auto", "hil", "nmea"]), default="auto", show_default=True,
              help="Our tlogs: where the filters' fixes come from. hil: the frames' HIL_GPS; nmea: the NMEA "
                   "line's bytes the simulator recorded (a flight on --gps nmea), decoded as the "
                   "estimator's serial input decodes them (no vertical speed); auto: nmea when the tlog holds "
                   "them. Real logs use their own GPS messages.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("--quiet", is_flag=True, help="No progress on stderr.")
def command(file, attitude, position, skip_s, until_s, fmt, declination_deg, params_files, tuning, gps_accel,
            gyro_cal_s, compass_offsets, gps_delay_s, mag_noise_ut, out_dir, autopilot_dcm, gps_source, as_json, quiet):
    """Replay FILE (our own .tlog, an ArduPilot .tlog, a DataFlash .bin or a PX4 ULog .ulg) through the estimators.

    Our tlogs: RMSE against the recorded truth and a float32 bit-for-bit check against the
    recorded live answers.  Real logs: RMS difference from the autopilot's own attitude, and
    (ArduPilot) our DCM set up as the autopilot's against the autopilot's own DCM.
    """
    from protocol.logsource import LogFormatError
    from quadsitl.estimation import CoreConfig
    from quadsitl.replay import NothingToScore, replay

    if skip_s is not None and until_s is not None and until_s <= skip_s:
        click.echo(f"quadsitl replay: --until {until_s:g} must be greater than --skip {skip_s:g}: nothing would be "
                   "scored", err=True)
        sys.exit(2)
    if out_dir is not None:
        try:  # before the replay, so that a bad --out cannot lose it
            os.makedirs(out_dir, exist_ok=True)
        except OSError as exc:
            click.echo(f"quadsitl replay: --out {out_dir}: {exc.strerror or exc}", err=True)
            sys.exit(2)
    try:
        from quadsitl.commands.estimate import load_params
        from quadsitl.estimation import FLIGHT_PARAMS

        params = dict(FLIGHT_PARAMS) if tuning == "flight" else {}
        params.update(load_params(params_files))
        offsets = soft = None
        if compass_offsets is not None:
            from quadsitl.compass_cal import read_calibration_toml

            try:
                offsets, soft = read_calibration_toml(compass_offsets)
            except (ValueError, KeyError, OSError) as exc:  # tomllib's decode error is a ValueError
                raise ValueError(f"--compass-offsets {compass_offsets}: {exc}") from None
        if gps_accel:
            from quadsitl.estimation import params_with_gps_accel

            params = params_with_gps_accel(params, _names(attitude))
        from quadsitl.estimation import params_with_gps_delay

        params = params_with_gps_delay(params, position, gps_delay_s, _names(attitude))
        cfg = CoreConfig(attitude=_names(attitude), position=position, declination_deg=declination_deg,
                         params=params, gps_accel=gps_accel, rest_calibration_s=gyro_cal_s, mag_offsets_t=offsets,
                         mag_soft_iron_m=soft, mag_noise_std_t=mag_noise_ut * 1e-6)
    except ValueError as exc:
        click.echo(f"quadsitl replay: {exc}", err=True)
        sys.exit(2)

    def progress(i, n):
        if not quiet and n > 20000:
            click.echo(f"\r  {i}/{n} log samples ({100 * i / n:.0f}%) ", err=True, nl=False)

    wall0 = time.monotonic()
    try:
        res = replay(file, cfg, skip_s=skip_s, fmt=fmt, progress=progress, until_s=until_s,
                     autopilot_dcm=autopilot_dcm, gps=gps_source)
    except (LogFormatError, NothingToScore) as exc:
        click.echo(f"quadsitl replay: {exc}", err=True)
        sys.exit(2)
    except OSError as exc:
        click.echo(f"quadsitl replay: {file}: {exc.strerror or exc}", err=True)
        sys.exit(2)
    wall = time.monotonic() - wall0
    if gps_delay_s and res.reference != "truth" and (
            not gps_accel or any(n.startswith("--gps-accel had no effect") for n in res.notes)):
        res.notes.append(f"--gps-delay {gps_delay_s:g} had no effect: on a real log it acts only through "
                         "--gps-accel (the position filter it also tells has no score here)")
    options = {"tuning": tuning, "params": [str(p) for p in params_files], "attitude": list(cfg.attitude),
               "position": position, "gps_accel": gps_accel, "gyro_cal_s": gyro_cal_s, "gps_delay_s": gps_delay_s,
               "mag_noise_ut": mag_noise_ut, "declination": "auto" if declination_deg is None else declination_deg,
               "compass_offsets": compass_offsets}
    if not quiet:
        click.echo("\r" + " " * 30 + "\r", err=True, nl=False)
    figures = []
    if out_dir is not None:
        try:
            from quadsitl.replay_plot import plot_replay

            figures = plot_replay(res, out_dir)
        except ImportError:
            click.echo("quadsitl replay: matplotlib is missing, no figures (pip install 'quadsitl[plot]')", err=True)
        except OSError as exc:
            click.echo(f"quadsitl replay: cannot write the figures into {out_dir}: {exc.strerror or exc}", err=True)
            sys.exit(2)
    if as_json:
        d = res.as_dict()
        d["wall_time_s"] = round(wall, 3)
        d["options"] = options
        d["figures"] = figures
        click.echo(json_text(d))
        return
    st = res.stats
    click.echo(f"{res.path}: {res.kind}{' (' + res.vehicle + ')' if res.vehicle else ''}")
    click.echo(f"  tuning {tuning}" + (f", params {', '.join(str(p) for p in params_files)}" if params_files else
                                        ", no --params"))
    click.echo(f"  packets read {st['packets']}, skipped {st['skipped_packets']} ({st['skipped_bytes']} bytes, "
               f"{st['resyncs']} resyncs), duplicate frames {st['duplicate_frames']}"
               + (f"; its last {st['truncated_tail_bytes']} bytes form no whole message (a cut file), dropped"
                  if st.get("truncated_tail_bytes") else ""))
    click.echo(f"  frames {res.frames}, {res.duration_s:.1f} s; scored {res.compared_samples} after {res.skip_s:g} s"
               + (f" up to {res.until_s:g} s" if res.until_s is not None else "")
               + f"; declination {res.declination_deg:.2f} deg ({res.declination_source})")
    what = "vs truth" if res.reference == "truth" else f"vs the autopilot's {res.reference}"
    click.echo(f"  attitude RMSE {what}, deg:")
    mean = res.attitude_mean_deg
    click.echo(f"    {'filter':10s} {'roll':>8s} {'pitch':>8s} {'yaw':>8s}"
               + ("   mean of (ours - autopilot's): roll, pitch, yaw" if mean else ""))
    for name, v in res.attitude_rmse_deg.items():
        line = f"    {name:10s} {_fmt(v['roll'])} {_fmt(v['pitch'])} {_fmt(v['yaw'])}"
        if mean:
            m = mean[name]
            line += f"   {_fmt(m['roll'])} {_fmt(m['pitch'])} {_fmt(m['yaw'])}"
        click.echo(line)
    ap = res.autopilot_dcm
    if ap is not None and ap["compared_samples"]:
        v, m, st = ap["attitude_rmse_deg"], ap["attitude_mean_deg"], ap["settings"]
        click.echo(f"  our DCM set up as the autopilot's (kp {st['kp']:g}, kp_yaw {st['kp_yaw']:g}, GPS acceleration "
                   f"{'on' if st['gps_accel'] else 'off'}, heading seeded from it) vs the autopilot's own DCM "
                   f"({ap['reference']}), deg:")
        click.echo(f"    {'dcm-ap':10s} {_fmt(v['roll'])} {_fmt(v['pitch'])} {_fmt(v['yaw'])}"
                   f"   {_fmt(m['roll'])} {_fmt(m['pitch'])} {_fmt(m['yaw'])}")
        dec = st.get("declination_deg")
        if dec is not None:
            ad = st.get("autodec")
            when = ""
            if ad is not None:
                # the home time on the boot clock, shown from the log's first IMU sample, with
                # what it rests on (a tlog's HOME_POSITION or arming only bound it from above)
                rel = ad[0] - st["log_start_boot_s"]
                src = st.get("home_source")
                if src == "before the log":
                    when = (f", {ad[1]:.2f} deg (automatic) from the log's start (armed, with a 3D fix, when it "
                            "began: home was set before)")
                elif src in ("HOME_POSITION", "armed"):
                    by = "its first HOME_POSITION" if src == "HOME_POSITION" else "its arming with a 3D fix"
                    when = (f", {ad[1]:.2f} deg (automatic) from its home time, {rel:.1f} s into the log at the "
                            f"latest ({by})")
                else:
                    when = f", {ad[1]:.2f} deg (automatic) from its home time {rel:.1f} s into the log"
            click.echo(f"    its declination {dec:.2f} deg ({st['declination']}){when}; "
                       f"DCM loop {st['loop_hz']:g} Hz" + (f"; {st['rest_calibration_s']:g} s gyro mean at rest "
                       f"(the log begins {st['log_start_boot_s']:.0f} s after boot)" if st["rest_calibration_s"] else ""))
    if res.position_rmse_m is not None:
        p = res.position_rmse_m
        click.echo(f"  position RMSE vs truth, m ({position}): north {_fmt(p['north'])} east {_fmt(p['east'])} "
                   f"down {_fmt(p['down'])}")
    if res.answers is not None:
        a = res.answers
        click.echo(f"  live answers: {a['frames_answered']} frames answered, {a['frames_differing']} differ at float32")
    for note in res.notes:
        click.echo(f"  note: {note}")
    for path in figures:
        click.echo(f"  figure: {path}")
