"""``quadsitl tune``: Monte Carlo tuning of one filter over cached simulated flights
(quadsitl/tune.py; docs/tune.md)."""

from __future__ import annotations

import sys

import click

from quadsitl.cli import SEED, Finite, json_text

COSTS_HELP = (
    "Costs (mean over the flights; |.| = norm over the 3 axes of the per-axis RMSE from the end of "
    "take-off; attitude deg, biases SI): suh 5|att| + |b_a| + 20|b_g| (thesis eq. 3.21); ferrarese "
    "5|att| + 20|b_g|; dcm, madgwick |att| + 20|b_g|; kalman |p| (m, on the DCM attitude). "
    "--cost thesis (attitude filters): per flight the worst axis's RMSE / the thesis's table 3.2 "
    "(thesis) or 3.3 (thesis-bias10) figure for that filter, "
    "so below 1 = the report's target met on average; it also searches the measurement noise "
    "(Suh R_a, Ferrarese meas_var)."
)


@click.command(
    "tune",
    short_help="Monte Carlo search of a filter's noise / gains.",
    help=(
        "Tune a filter's process noise / gains by Monte Carlo search over cached flights "
        "(thesis, thesis-bias10 alternately, seeds from --seed). 'staged' is the thesis's "
        "three-stage log-uniform random search, 'de' scipy differential evolution on the same "
        "budget, 'both' runs each with --trials evaluations and compares. Writes "
        "OUT/tune_FILTER.json (every trial, after every batch; --resume continues it), "
        "OUT/best_FILTER.json (params: dataclasses.replace(Params(), **params)) and PNG landscapes. "
        + COSTS_HELP
    ),
)
@click.option("--filter", "filter_name", type=click.Choice(["suh", "ferrarese", "dcm", "madgwick", "kalman"]),
              required=True, help="Filter to tune.")
@click.option("--trials", type=click.IntRange(min=5), default=60, show_default=True,
              help="Evaluations per search method (each = one filter run per flight).")
@click.option("--workers", type=click.IntRange(1, 256), default=1, show_default=True,
              help="Local worker processes (or threads of dask:local). The result does not depend on it.")
@click.option("--seed", type=SEED, default=0, show_default=True,
              help="Seeds the flights and every trial (an integer >= 0).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="tune", show_default=True,
              help="Output directory (results, best params, plots, cache/ of flights).")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON (no wall-clock values).")
@click.option("--executor", default="local", show_default=True,
              help="'local' (process pool), 'dask:local' (in-process LocalCluster) or 'dask:ADDRESS' "
                   "(a running dask scheduler, e.g. dask:tcp://10.0.0.5:8786; needs quadsitl[cluster]).")
@click.option("--resume", is_flag=True, help="Continue OUT/tune_FILTER.json without redoing its trials.")
@click.option("--method", type=click.Choice(["staged", "de", "both"]), default="both", show_default=True,
              help="Search method. 'staged': the thesis's three-stage log-uniform random search (40 % of "
                   "--trials over the whole box, then 35 % and 25 % in narrower boxes around the best so "
                   "far). 'de': scipy differential evolution in log10 space over the same box, at most "
                   "--trials evaluations (whole generations of its population). 'both' (the default): "
                   "each of the two on its own budget of --trials over the same flights, the better one "
                   "kept; the progress then counts --trials x 2.")
@click.option("--duration", type=Finite(min=15.0, max=1e6), default=None,
              help="Flight length, s, finite, 15 to 1e6 (default: the scenario's, 250 s).")
@click.option("--flights", type=click.IntRange(1, 100), default=2, show_default=True,
              help="Flights each trial is averaged over.")
@click.option("--stop-after", type=click.IntRange(min=0), default=None, hidden=True,
              help="Stop as if interrupted after this many new trials (tests).")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="Directory of the cached flights (.npz)  [default: OUT/cache].")
@click.option("--no-plots", is_flag=True, help="Skip the PNG figures.")
@click.option("--cost", type=click.Choice(["filter", "thesis"]), default="filter", show_default=True,
              help="'filter': the filter's own cost (above); 'thesis': worst axis / thesis figure.")
def command(filter_name, trials, workers, seed, out_dir, as_json, executor, resume, method, duration, flights,
            stop_after, cache_dir, no_plots, cost):
    from quadsitl import tune

    try:
        cfg = tune.TuneConfig(filter=filter_name, trials=trials, seed=seed, flights=flights, duration_s=duration,
                              method=method, out_dir=out_dir, cache_dir=cache_dir, cost=cost)
        ex, close = tune.make_executor(executor, workers)
    except tune.TuneError as exc:
        raise click.UsageError(str(exc)) from None
    from quadsitl.cli import check_output_dir

    try:  # before any flight: a folder that cannot be written would lose the search
        check_output_dir(out_dir, "--out", "tune")
    except SystemExit:
        close()
        raise
    if resume and not cfg.results_path.exists():
        click.echo(f"quadsitl tune: --resume: no {cfg.results_path} yet: starting afresh", err=True)
    done = 0
    if resume and cfg.results_path.exists():  # checked before any flight is simulated
        try:
            data = tune.read_results(cfg.results_path)
        except tune.TuneError as exc:
            close()
            click.echo(f"quadsitl tune: {exc}", err=True)
            sys.exit(2)
        was, now = data.get("config") or {}, cfg.identity()
        if was != now:
            # before any flight: a search's draws depend on its whole configuration (the staged
            # search's stages and DE's population follow the budget), so only the same one resumes
            close()
            diff = ", ".join(f"{k} {was.get(k)!r} (now {now.get(k)!r})" for k in sorted(set(was) | set(now))
                             if was.get(k) != now.get(k))
            click.echo(f"quadsitl tune: --resume: {cfg.results_path} was written with {diff}; a search's draws "
                       "depend on its configuration: resume with the same options, or run without --resume to "
                       "start afresh (that overwrites it)", err=True)
            sys.exit(2)
        done = sum(1 for k in data["trials"] if not k["key"].startswith("ref/"))
    n_methods = 2 if method == "both" else 1
    total = trials * n_methods
    from quadsitl.progress import ignore_further_interrupts, progress as progress_bar

    bar = progress_bar(total, f"tune {filter_name}", show_eta=True, show_pos=True, item_show_func=lambda s: s)
    state = {"best": None}

    def progress(n, best):
        state["best"] = best
        bar.update(n, None if best is None else f"best {best['cost']:.5g}")

    def flights_progress(n, of):
        # before the first trial: each flight not in the cache is simulated once (a 250 s flight
        # takes ~10 s), which used to be silent
        if not as_json:
            click.echo(f"\rquadsitl tune: simulating the flights for the cache: {n}/{of} ", err=True,
                       nl=n == of)

    def _stamp():
        try:
            return cfg.results_path.stat().st_mtime_ns
        except OSError:
            return None

    before = _stamp()  # a results file of an earlier run is not this run's trials
    summary = None
    try:
        with bar:
            if done:
                bar.update(min(done, total))
            summary = tune.run_tune(cfg, ex, resume=resume, stop_after=stop_after, progress=progress,
                                    flights_progress=flights_progress)
    except tune._Stop:
        click.echo(f"quadsitl tune: stopped after {stop_after} new trials; {cfg.results_path} kept "
                   "(--resume to continue)", err=True)
        close()
        sys.exit(3)
    except KeyboardInterrupt:
        ignore_further_interrupts()  # at once: a second Ctrl-C must not cost the results file
        if _stamp() is not None and (resume or _stamp() != before):
            click.echo(f"\nquadsitl tune: interrupted; trials so far kept in {cfg.results_path} "
                       "(--resume to continue)", err=True)
        else:
            click.echo("\nquadsitl tune: interrupted before the first trial (while the flights were simulated); "
                       "no results to keep: the flights finished so far are in the cache", err=True)
        close()
        sys.exit(130)
    except tune.TuneError as exc:
        close()
        raise click.ClickException(str(exc)) from None
    close()
    if not no_plots:
        try:
            summary["plots"] = tune.plot_landscape(cfg, summary)
        except KeyboardInterrupt:
            ignore_further_interrupts()
            click.echo(f"\nquadsitl tune: interrupted while plotting; the results are complete in "
                       f"{cfg.results_path} and {out_dir}/{summary['best_params_file']}", err=True)
            sys.exit(130)
    before, after = summary["cost_before"], summary["cost_after"]
    best_file = f"{out_dir}/{summary['best_params_file']}"
    no_gain = None
    if not summary["beat_defaults"]:
        no_gain = (f"no trial beat the defaults: best {after:.5g} against {before:.5g} ({_change(after, before)}); "
                   f"{best_file} holds that best trial, not an improvement: keep the defaults")
    if as_json:
        if no_gain:
            click.echo(f"quadsitl tune: {no_gain}", err=True)
        click.echo(json_text(summary, indent=1, sort_keys=True))
        return
    click.echo(f"{filter_name}: cost {summary['cost_function']} over {summary['n_flights']} flight(s)")
    click.echo(f"  before (defaults): {before:.5g}")
    for k, r in summary.get("references", {}).items():
        if k != "default":
            click.echo(f"  reference {k}: {r['cost']:.5g}  {r['params']}")
    for k, m in summary["methods"].items():
        click.echo(f"  {k:7s}: {m['best_cost']:.5g} ({_change(m['best_cost'], before)}) after "
                   f"{m['evaluations']} evaluations  {m['best_params']}")
    if no_gain:
        click.echo(f"  {no_gain}")
        click.echo(f"  all trials: {cfg.results_path}")
    else:
        click.echo(f"  best params: {best_file}; all trials: {cfg.results_path}")


def _change(cost: float, before: float) -> str:
    """'35.8 % lower' / '35.8 % higher' than the defaults' cost, the sign in the word."""
    if cost == before:
        return "the same as the defaults"
    pct = 100.0 * abs(1.0 - cost / before) if before else float("inf")
    return f"{pct:.1f} % {'lower' if cost < before else 'higher'}"
