"""``quadsitl broad``: every attitude filter on the BROAD real-data trials, BROAD's metric,
beside BROAD's published Madgwick and Mahony results (docs/report.md)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

import numpy as np

from quadsitl.cli import check_output_dir, json_text


@click.command("broad", short_help="The four filters on the BROAD trials, BROAD's metric.")
@click.argument("directory", required=False, type=click.Path(file_okay=False))
@click.option("--samples", type=click.IntRange(min=100), default=None,
              help="Use only the first N samples of each trial (a quick look; default whole trials, as the published "
                   "figures). The trials are sampled at 285.714 Hz and BROAD scores only their motion phases: the "
                   "earliest scored sample is 8143, 9000 samples score 1 of the 12 trials, 12000 score 8.")
@click.option("--workers", type=click.IntRange(1, 64), default=2, show_default=True, help="Worker processes.")
@click.option("--params", "params_files", multiple=True, type=click.Path(exists=True, dir_okay=False),
              help="A filter's parameters from a `quadsitl tune` or scripts/tune_broad.py result file "
                   "(params/broad/best_<filter>.json: BROAD's protocol, one set tuned for all trials); "
                   "repeat for several filters. A file's fields replace the filter's class defaults "
                   "(so a Madgwick file without zeta runs the default zeta, not BROAD's base 0). "
                   "Default: each filter's defaults, Madgwick with zeta 0.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default="broad", show_default=True,
              help="Directory for the figure broad_rmse.png (total RMSE per trial, ours beside BROAD's).")
@click.option("--no-plots", is_flag=True, help="Skip the figure.")
@click.option("--json", "as_json", is_flag=True, help="Print the results as JSON.")
def command(directory, samples, workers, params_files, out_dir, no_plots, as_json):
    """Run dcm, madgwick, suh and ferrarese on every BROAD trial in DIRECTORY (default
    ../shared/data/broad next to the repository, or /work/shared/data/broad) and print total /
    heading / inclination RMSE (deg) per trial and the mean, beside BROAD's published figures."""
    from functools import partial

    from quadsitl import broad
    from quadsitl.commands.estimate import load_params

    sources = {}  # the file each filter's parameters came from (the last one given)
    params = load_params(params_files, sources=sources)  # says when a later file replaces an earlier one
    d = broad.default_dir() if directory is None else directory
    if not Path(d).is_dir():
        click.echo(f"quadsitl broad: {d}: no such directory"
                   + (" (the default BROAD location; give DIRECTORY)" if directory is None else ""), err=True)
        sys.exit(2)
    paths = broad.trial_paths(d)
    if not paths:
        click.echo(f"quadsitl broad: no BROAD .mat trials in {d}", err=True)
        sys.exit(2)
    first_scored = []
    try:  # every trial readable before any filter runs: a damaged file costs no finished work
        for p in paths:
            tr = broad.load_trial(p)
            scored = np.flatnonzero(np.asarray(tr.movement, dtype=bool) & np.isfinite(tr.q_ref[:, 0]))
            first_scored.append(int(scored[0]) if scored.size else None)
    except broad.NotABroadTrial as exc:
        click.echo(f"quadsitl broad: {exc}", err=True)
        sys.exit(2)
    known = [k for k in first_scored if k is not None]
    if not known:
        click.echo(f"quadsitl broad: no trial in {d} has a scored sample (a motion phase with an optical "
                   "reference): nothing to score", err=True)
        sys.exit(2)
    if samples is not None and all(k >= samples for k in known):
        # refused before the filters run: the trials begin at rest, and their first scored
        # sample (motion phase with an optical reference) lies beyond the window
        click.echo(f"quadsitl broad: --samples {samples}: no trial has a scored sample (motion phase with an "
                   f"optical reference) in its first {samples} samples; the earliest is sample {min(known) + 1}: "
                   "use a larger --samples, or whole trials", err=True)
        sys.exit(2)
    if not no_plots:
        check_output_dir(out_dir, "--out", "broad")
    fn = partial(broad.evaluate_trial, n_samples=samples, params=params)
    results = []
    from quadsitl.progress import ignore_further_interrupts, progress, worker_pool

    interrupted = False
    with progress(len(paths), "BROAD trials") as bar:
        try:
            if workers == 1:
                for p in paths:
                    results.append(fn(p))
                    bar.update(1)
            else:
                with worker_pool(workers) as pool:  # Ctrl-C stops the trials under way
                    for r in pool.map(fn, paths):
                        results.append(r)
                        bar.update(1)
        except KeyboardInterrupt:
            ignore_further_interrupts()  # at once: a second Ctrl-C must not cost what is finished
            interrupted = True
    if interrupted:
        # Ctrl-C: the table of the trials that finished, said so, exit 130 (as report and fly)
        click.echo(f"\nquadsitl broad: interrupted after {len(results)} of {len(paths)} trials; the table below "
                   "is over those" + ("" if results else " (none)"), err=True)
        if not results:
            sys.exit(130)
        no_plots = True
    s = broad.summarize(results, d)
    s["params_files"] = sources
    s["samples"] = samples
    if samples is not None:  # BROAD's published figures are whole trials: no like-for-like target
        s["target"] = None
    if interrupted:
        s["interrupted"] = {"trials_done": len(results), "trials_asked": len(paths)}
        s["target"] = None  # not over the trials BROAD published
    if not s["mean"]:
        click.echo("quadsitl broad: no trial has a scored sample (motion phase with an optical reference)"
                   + (f" in its first {samples} samples; the trials start at rest: use a larger --samples or whole "
                      "trials" if samples is not None else ""), err=True)
        sys.exit(130 if interrupted else 1)
    if not no_plots:
        try:
            path = plot_rmse(s, out_dir)
            click.echo(f"figure: {path}", err=True)
        except ImportError:
            click.echo("quadsitl broad: matplotlib is missing, no figure (pip install 'quadsitl[plot]')", err=True)
    if as_json:  # NaN (an unscored trial's figures) as null: strict JSON
        click.echo(json_text(s, indent=2, sort_keys=True))
        if interrupted:
            sys.exit(130)
        return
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
            click.echo(f"{label:44s} " + " ".join(_cell(v) for v in vals))
    if s["unscored_trials"]:
        click.echo("not in the means (no scored sample" + (f" in the first {samples} samples" if samples else "")
                   + "): " + ", ".join(s["unscored_trials"]))
    pm = s["broad_published_mean_same_trials"]
    for k in broad.METRICS:
        vals = [s["mean"][c][k] for c in broad.FILTERS] + [pm[a][k] if a in pm else float("nan") for a in ("madgwick", "mahony")]
        click.echo(f"{'MEAN ' + k:44s} " + " ".join(_cell(v) for v in vals))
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
    elif interrupted:
        click.echo(f"Target: not assessed (interrupted: {len(results)} of {len(paths)} trials)")
    if interrupted:
        sys.exit(130)


def _cell(v) -> str:
    """A table cell: the RMSE to 3 decimals, or a dash where there is none (a trial with no
    scored sample: its RMSE is NaN, null in --json; a published figure missing for a trial)."""
    if v is None or not np.isfinite(v):
        return f"{'-':>10s}"
    return f"{v:10.3f}"


def plot_rmse(s: dict, out_dir) -> str:
    """Total RMSE per trial (markers on a log scale: the trials span 1-50 deg) of our filters
    (filled) and BROAD's published Madgwick / Mahony (hollow), the means last.  Returns the path
    written."""
    import os
    import textwrap

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from quadsitl import broad

    trials = [t for t in s["trials"] if t not in s.get("unscored_trials", [])]
    cols = [c for c in broad.FILTERS if c in s["mean"]] + [f"broad_{a}" for a in ("madgwick", "mahony")
                                                         if a in s["broad_published_mean_same_trials"]]

    def value(t, c):
        row = s["trials"][t].get(c)
        return row["total_rmse_deg"] if row else np.nan

    rows = [[value(t, c) for c in cols] for t in trials]
    rows.append([s["mean"][c]["total_rmse_deg"] if c in s["mean"]
                 else s["broad_published_mean_same_trials"][c[6:]]["total_rmse_deg"] for c in cols])
    labels = [textwrap.fill(t.replace("_", " "), 22) for t in trials] + ["MEAN"]
    v = np.array(rows)
    x = np.arange(len(labels))
    w = 0.7 / len(cols)
    fig, ax = plt.subplots(figsize=(12, 5.5))
    # markers, not bars: on a log axis a bar's length means nothing (it starts at an arbitrary floor)
    shapes = "osD^vP"
    for j, c in enumerate(cols):
        ours = not c.startswith("broad_")
        lab = c if ours else "BROAD's " + c[6:] + " (published)"
        ax.plot(x + (j - (len(cols) - 1) / 2) * w, v[:, j], shapes[j % len(shapes)], ms=6, label=lab,
                mfc=None if ours else "none", mew=1.4, ls="none")
    for k in range(len(labels) - 1):  # separate the trials
        ax.axvline(k + 0.5, color="0.85", lw=0.6)
    ax.set_yscale("log")
    ticks = [t for t in (0.5, 1, 2, 3, 5, 10, 20, 30, 50, 100) if np.nanmin(v) / 1.5 <= t <= np.nanmax(v) * 1.5]
    ax.set_yticks(ticks, [f"{t:g}" for t in ticks])
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_ylabel("total RMSE, deg (BROAD's metric, motion phase)")
    ax.set_xticks(x, labels, rotation=40, ha="right", fontsize=7)
    src = s.get("params_files") or {}
    ax.set_title("BROAD: our filters beside BROAD's published one-set-for-all-trials results"
                 + (f"\nparameters: {', '.join(f'{n} from {os.path.basename(f)}' for n, f in src.items())}" if src
                    else "\nparameters: each filter's defaults (Madgwick zeta 0)")
                 + (f"\nours over the first {s['samples']} samples; BROAD's figures are whole trials: not a like-for-like "
                    "comparison (the target is not assessed)" if s.get("samples") else ""), fontsize=10)
    ax.grid(axis="y", which="both", alpha=0.3)
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "broad_rmse.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
