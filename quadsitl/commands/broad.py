"""``quadsitl broad``: every attitude filter on the BROAD real-data trials, BROAD's metric,
beside BROAD's published Madgwick and Mahony results (docs/report.md)."""

from __future__ import annotations

import json

import click


@click.command("broad")
@click.argument("directory", required=False, type=click.Path(file_okay=False))
@click.option("--samples", type=click.IntRange(min=100), default=None,
              help="Use only the first N samples of each trial (quick look; the published figures are whole trials).")
@click.option("--workers", type=click.IntRange(1, 64), default=2, show_default=True, help="Worker processes.")
@click.option("--params", "params_files", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="A filter's parameters from a `quadsitl tune` or scripts/tune_broad.py result file "
                   "(params/broad/best_<filter>.json: BROAD's protocol, one set tuned for all trials); "
                   "repeat for several filters. Default: each filter's defaults (Madgwick with zeta 0).")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON.")
def command(directory, samples, workers, params_files, as_json):
    """Run dcm, madgwick, suh and ferrarese on every BROAD trial in DIRECTORY (default
    ../shared/data/broad next to the repository, or /work/shared/data/broad) and print total /
    heading / inclination RMSE (deg) per trial and the mean, beside BROAD's published figures."""
    from functools import partial

    from quadsitl import broad
    from quadsitl.commands.estimate import load_params

    params, sources = {}, {}
    for f in params_files:  # a later file for the same filter wins
        for name, prm in load_params([f]).items():
            params[name], sources[name] = prm, str(f)
    d = broad.default_dir() if directory is None else directory
    paths = broad.trial_paths(d)
    if not paths:
        raise click.ClickException(f"no BROAD .mat trials in {d}")
    fn = partial(broad.evaluate_trial, n_samples=samples, params=params)
    results = []
    from quadsitl.progress import progress

    with progress(len(paths), "BROAD trials") as bar:
        if workers == 1:
            for p in paths:
                results.append(fn(p))
                bar.update(1)
        else:
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(max_workers=workers) as pool:
                for r in pool.map(fn, paths):
                    results.append(r)
                    bar.update(1)
    s = broad.summarize(results, d)
    s["params_files"] = sources
    s["samples"] = samples
    if samples is not None:  # BROAD's published figures are whole trials: no like-for-like target
        s["target"] = None
    if as_json:
        click.echo(json.dumps(s, indent=2, sort_keys=True))
        return
    if not s["mean"]:
        raise click.ClickException(
            f"no trial has a scored sample (motion phase with an optical reference) in its first {samples} "
            "samples; the trials start at rest: use a larger --samples or whole trials")
    cols = list(broad.FILTERS) + [f"broad_{a}" for a in ("madgwick", "mahony")]
    click.echo("BROAD total RMSE, deg (heading / inclination below)" + (f", first {samples} samples" if samples else ""))
    if params_files:
        click.echo("parameters: " + ", ".join(f"{n} from {f}" for n, f in s["params_files"].items())
                   + "; the other filters at their defaults")
    click.echo(f"{'trial':44s} " + " ".join(f"{c.replace('broad_', 'B.'):>10s}" for c in cols))
    for name, row in s["trials"].items():
        for k in broad.METRICS:
            vals = [row.get(c)[k] if row.get(c) else float("nan") for c in cols]
            label = name if k == "total_rmse_deg" else "  " + k.split("_")[0]
            click.echo(f"{label:44s} " + " ".join(f"{v:10.3f}" for v in vals))
    if s["unscored_trials"]:
        click.echo(f"not in the means (no motion phase in the first {samples} samples): "
                   + ", ".join(s["unscored_trials"]))
    pm = s["broad_published_mean_same_trials"]
    for k in broad.METRICS:
        vals = [s["mean"][c][k] for c in broad.FILTERS] + [pm[a][k] if a in pm else float("nan") for a in ("madgwick", "mahony")]
        click.echo(f"{'MEAN ' + k:44s} " + " ".join(f"{v:10.3f}" for v in vals))
    p39 = s["broad_published_mean_39_trials"]
    if p39:
        click.echo("BROAD published mean over all 39 trials (total): "
                   + ", ".join(f"{a} {v['total_rmse_deg']:.3f}" for a, v in p39.items()))
    t = s["target"]
    if samples is not None:
        click.echo(f"Target: not assessed on the first {samples} samples (BROAD's published figures are whole trials)")
    if t:
        click.echo(f"Target (best filter beats BROAD's Madgwick mean total on these {s['n_trials']} trials): "
                   + ("MET" if t["met"] else "MISSED")
                   + f" - {t['best_filter']} {t['ours_total_deg']:.3f} deg vs Madgwick {t['broad_madgwick_total_deg']:.3f} deg")
