"""``quadsitl bench``: cost per update of the filters, the physics and the MAVLink codec."""

from __future__ import annotations

import sys

import click

from quadsitl.cli import json_text


@click.command("bench", short_help="Cost per filter update, beside the thesis's figures.")
@click.option("--repeats", type=click.IntRange(min=1), default=7, show_default=True,
              help="Repeats of every measurement (median and min/max are over these).")
@click.option("--samples", type=click.IntRange(min=2, max=250_000), default=2500, show_default=True,
              help="Samples of the thesis flight replayed by every measurement (250 Hz: 2500 = 10 s; at most "
                   "250000 = 1000 s).")
@click.option("--runs", type=click.IntRange(min=1, max=100_000), default=1000, show_default=True,
              help="Independent runs processed together by the batch-runs form (DCM, Madgwick), each over the "
                   "first min(--samples, 1000) samples; memory grows as their product (the defaults: about "
                   "0.35 GB for the whole bench, measured), so at most 100000 runs and a product of at most 1e7.")
@click.option("--scenario", "scenario_name", default="thesis", show_default=True,
              help="Scenario whose flight makes the data (preset name or TOML file).")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON (docs/bench.md).")
@click.option("--quiet", is_flag=True, help="No progress bar on stderr.")
def command(repeats, samples, runs, scenario_name, as_json, quiet):
    """Time every filter update (streaming, batch, batch-runs), a physics step, a simulator
    frame and a HIL_SENSOR encode/decode, beside the thesis's MATLAB figures and the peers
    (ahrs, vqf: `pip install quadsitl[peers]`) measured in the same run on the same data."""
    from quadsitl.bench import MAX_RUNS_SAMPLES

    per_call = runs * min(samples, MAX_RUNS_SAMPLES)  # the batch-runs form replays at most that many samples
    if per_call > 10_000_000:
        raise click.UsageError(f"--runs {runs} x min(--samples, {MAX_RUNS_SAMPLES}) = {per_call:.3g} samples per "
                               "batch-runs call: at most 1e7 (memory grows with it: the default 1000 x 1000 takes "
                               "about 0.35 GB in all)")
    from quadsitl import bench
    from sitl.scenario import ScenarioError, load_scenario

    try:  # before any work: a bad scenario is one line and exit 2, as in the other commands
        load_scenario(scenario_name)
    except ScenarioError as exc:
        click.echo(f"quadsitl: bad scenario: {exc}", err=True)
        sys.exit(2)
    if not quiet:
        click.echo(f"making the data: {samples} samples of the {scenario_name} flight ...", err=True)
    data = bench.make_data(samples, scenario_name)
    total = bench.n_measurements(repeats)
    if quiet:
        result = bench.run_bench(data, repeats=repeats, runs=runs, scenario=scenario_name)
    else:
        from quadsitl.progress import progress

        with progress(total, "measuring") as bar:
            result = bench.run_bench(data, repeats=repeats, runs=runs, scenario=scenario_name, progress=bar.update)
    if as_json:
        click.echo(json_text(result, indent=2))
    else:
        click.echo(bench.table(result))
