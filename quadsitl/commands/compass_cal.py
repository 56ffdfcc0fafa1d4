"""``quadsitl compass-cal``: the pre-flight compass calibration of a scenario's vehicle
(quadsitl/compass_cal.py; docs/compass_cal.md)."""

from __future__ import annotations

import sys

import click

from quadsitl.cli import SEED, Finite, _load_scenario, check_output_file, json_text

HELP = """Calibrate the scenario's compass on the ground before flight, as ArduPilot's onboard
calibration ("compass dance") does: the vehicle is turned kinematically at the take-off point,
14 full turns about the vertical with each face and corner of the body down in turn, while its
magnetometer model (the scenario's hard/soft iron and noise, at the sensor's rate, its own random
stream from the seed) is read; the hard iron is fitted to those readings alone (linear least
squares on |m|^2 = 2 m.b + c).

Prints the offsets b (uT, body FRD, SUBTRACTED from a raw reading: CoreConfig.mag_offsets_t),
ArduPilot's COMPASS_OFS_X/Y/Z (milligauss, ADDED to the raw reading: -b / 0.1 uT), the fit's
residual RMS (uT), its predicted 1-sigma per axis (uT), the fitted field norm (uT) and the number
of readings. The soft iron is not fitted (COMPASS_DIA_* = 1, COMPASS_ODI_* = 0) unless
--soft-iron: then an ellipsoid is fitted and the calibrated reading is M (raw - b), M symmetric
with determinant 1 (ArduPilot's COMPASS_DIA/ODI; the dance cannot tell the soft iron's overall
scale from the field's strength)."""


@click.command(name="compass-cal", help=HELP, short_help="A ground compass calibration (hard/soft iron) to fly with.")
@click.option("--scenario", "scenario_name", default="thesis", show_default=True,
              help="Scenario preset name or TOML file (docs/scenarios.md).")
@click.option("--seed", type=SEED, default=None,
              help="Seed of the dance's noise stream (as the flight's).  [default: the scenario's]")
@click.option("--duration", type=Finite(5.0, 3600.0), default=60.0, show_default=True,
              help="Dance length, simulated seconds (readings = seconds x the magnetometer rate, 8 Hz "
                   "for the thesis's HMR3300).")
@click.option("--refine/--no-refine", default=False, show_default=True,
              help="After the least squares, one pass of the Crassidis-Lai-Harman EKF (hard iron only).")
@click.option("--soft-iron/--no-soft-iron", default=False, show_default=True,
              help="Fit hard and soft iron (an ellipsoid) instead of the hard iron alone.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False, writable=True), default=None,
              help="Also write a TOML params file: COMPASS_OFS_X/Y/Z (mG), COMPASS_DIA/ODI_*, and "
                   "[quadsitl] mag_offsets_t (T).  [default: none]")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON (SI units).")
def command(scenario_name, seed, duration, refine, soft_iron, out_path, as_json):
    from quadsitl.compass_cal import calibrate_scenario, params_toml

    sc = _load_scenario(scenario_name, None, seed)
    check_output_file(out_path, "--out", "compass-cal")
    if refine and soft_iron:  # the refinement is a hard-iron EKF: the ellipsoid fit stands as it is
        click.echo("quadsitl compass-cal: ignored: --refine (it refines the hard iron alone; --soft-iron fits "
                   "the ellipsoid)", err=True)
    try:
        cal = calibrate_scenario(sc, duration_s=duration, refine=refine, soft_iron=soft_iron)
    except ValueError as exc:
        click.echo(f"quadsitl compass-cal: calibration failed: {exc}", err=True)
        sys.exit(1)
    if out_path is not None:
        header = f"quadsitl compass-cal --scenario {scenario_name} (seed {sc.seed}, {duration:g} s dance, {cal.method})"
        with open(out_path, "w", encoding="utf-8") as fh:
            fh.write(params_toml(cal, header))
    if as_json:
        doc = {"scenario": sc.name, "seed": int(sc.seed), "dance_s": duration, "method": cal.method,
               "offsets_b_t": list(cal.offsets_b), "sigma_offsets_t": list(cal.sigma_offsets_t),
               "residual_t": cal.residual_t, "field_norm_t": cal.field_norm_t, "n_readings": cal.n_readings,
               "ardupilot": cal.ardupilot_params(),
               "soft_iron_m": None if cal.soft_iron_m is None else [list(r) for r in cal.soft_iron_m]}
        click.echo(json_text(doc, indent=2, sort_keys=True))
    else:
        ut = 1e6
        click.echo(f"compass calibration of {sc.name} (seed {sc.seed}): {cal.n_readings} readings over "
                   f"{duration:g} s, {cal.method}")
        click.echo("offsets b (uT, FRD, subtracted): " + " ".join(f"{v * ut:+.4f}" for v in cal.offsets_b))
        click.echo("predicted 1-sigma (uT):           " + " ".join(f"{v * ut:.4f}" for v in cal.sigma_offsets_t))
        click.echo(f"fit residual RMS {cal.residual_t * ut:.4f} uT, field norm {cal.field_norm_t * ut:.3f} uT")
        for k, v in cal.ardupilot_params().items():
            # COMPASS_OFS_* are milligauss (compass_ofs_mgauss: -b / 1e-7 T), added to the raw
            # reading; DIA/ODI are a dimensionless matrix. --out's file keeps its own format
            click.echo(f"{k} {v:.1f} mG (added)" if k.startswith("COMPASS_OFS") else f"{k} {v:.5f}")
        if out_path is not None:
            click.echo(f"written: {out_path}")
