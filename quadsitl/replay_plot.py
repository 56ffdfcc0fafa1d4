"""Figures of a replay (``quadsitl replay --out DIR``): what the scores summarise, over time.

``replay_attitude.png``: roll, pitch and yaw of the reference (the recorded truth, or the
autopilot's own estimate on a real log) in black and of every filter, the scored window
unshaded.  ``replay_error.png``: each filter minus the reference per axis (wrapped to +-180 deg),
each filter's RMS over the scored window in the legend.  Matplotlib is the optional ``plot``
extra; :func:`plot_replay` raises ImportError without it.
"""

from __future__ import annotations

import os

import numpy as np

MAX_POINTS = 20000  # per curve: a 600 s log at 250 Hz is 150k samples, more than a figure's pixels


GAP_S = 1.0  # a longer silence in the log is drawn as a gap, not a straight line across it


FILTER_COLORS = {"dcm": "tab:orange", "madgwick": "tab:green", "suh": "tab:purple", "ferrarese": "tab:blue"}
"""One colour per attitude filter in every figure (replay, report): a reader moving between them
keeps the same key."""


def filter_color(name: str):
    return FILTER_COLORS.get(name)  # None: matplotlib's next colour


def _decimate(n: int) -> np.ndarray:
    step = max(1, int(np.ceil(n / MAX_POINTS)))
    return np.arange(0, n, step)


def _broken(t: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y`` (float, rows = samples; angles in degrees, wrapped to +-180) with the first sample
    after each gap longer than GAP_S, and after each wrap (a step of more than 180 deg: the
    angle crossed +-180), set to NaN, so that matplotlib does not join the two sides with a
    vertical line across the plot."""
    out = wrap_breaks(y)
    if t.size > 1:
        out[1:][np.diff(t) > GAP_S] = np.nan
    return out


def wrap_breaks(y_deg) -> np.ndarray:
    """A copy of ``y_deg`` (angles in degrees wrapped to +-180; rows = samples) with NaN on the
    sample after each step of more than 180 deg (the angle crossed +-180), so that a plotted
    line breaks there instead of crossing the whole axis."""
    out = np.array(y_deg, dtype=float, copy=True)
    if out.shape[0] > 1:
        with np.errstate(invalid="ignore"):
            out[1:][np.abs(np.diff(np.asarray(y_deg, dtype=float), axis=0)) > 180.0] = np.nan
    return out


def _shade_unscored(ax, t, scored) -> None:
    """Grey bands over the samples left out of the scores (alignment skip, after --until, gaps)."""
    if t.size == 0:
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[1], scored.astype(int), [1]])))
    for a, b in zip(edges[::2], edges[1::2]):  # runs of unscored samples [a, b)
        ax.axvspan(t[a], t[min(b, t.size - 1)], color="0.9", zorder=0, lw=0)


def fit_to_scored(ax, scored_values, all_values: dict, symmetric: bool = True, floor: float = 2.0,
                  what: str = "error") -> None:
    """Scale ``ax``'s y axis to what is scored (the 99.5th percentile of |value| in
    ``scored_values``, arrays in deg, x 1.2, at least ``floor``; ``symmetric`` False: the
    scored range with a margin) and name on the panel whatever of ``all_values`` (name -> array)
    runs off that scale elsewhere (a flip after the scored window, a take-off transient), rather
    than letting it set the scale or hiding it."""
    vals = np.concatenate([np.ravel(np.asarray(v, float)) for v in scored_values]) if scored_values else np.empty(0)
    vals = vals[np.isfinite(vals)]
    if vals.size == 0:
        return
    if symmetric:
        lim = max(floor, float(np.percentile(np.abs(vals), 99.5)) * 1.2)
        lo, hi = -lim, lim
    else:
        a, b = float(np.percentile(vals, 0.25)), float(np.percentile(vals, 99.75))
        pad = max(floor / 2, 0.1 * (b - a))
        lo, hi = a - pad, b + pad
    ax.set_ylim(lo, hi)
    cut = []
    for name, v in all_values.items():
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        if not v.size or lo <= v.min() <= v.max() <= hi:
            continue
        if symmetric:
            shown = np.abs(v).max()
        else:  # the value farthest beyond the scale, with its sign
            shown = v.max() if v.max() - hi >= lo - v.min() else v.min()
        cut.append(f"{name} {shown:.0f}")
    if cut:
        ax.text(0.01, 0.97, f"off scale ({f'peak |{what}|' if symmetric else what}, deg): {', '.join(cut)}",
                transform=ax.transAxes, va="top", fontsize=7, color="0.3")


def _finish(plt, fig, axs, title: str, path: str) -> str:
    axs[0].set_title(title, fontsize=10)
    axs[-1].set_xlabel("s from the first IMU sample")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_replay(res, out_dir) -> list:
    """Write the figures of ``res`` (a :class:`quadsitl.replay.ReplayResult` with ``series``)
    into ``out_dir`` (created): replay_attitude.png, replay_error.png and, on an ArduPilot log
    holding its DCM's attitude, replay_autopilot_dcm.png; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = res.series
    if s is None:
        raise ValueError("plot_replay: the result carries no time series")
    os.makedirs(out_dir, exist_ok=True)
    t = np.asarray(s["t_s"], float)
    ref = np.asarray(s["reference_deg"], float).reshape(-1, 3)
    scored = np.asarray(s["scored"], bool)
    idx = _decimate(t.size)
    ti = t[idx]
    ref_i = _broken(ti, ref[idx])
    ref_name = "truth" if res.reference == "truth" else f"autopilot ({res.reference})"
    vehicle = res.vehicle if len(res.vehicle) <= 40 else res.vehicle[:37] + "..."
    title = f"{os.path.basename(res.path)}: {res.kind}" + (f", {vehicle}" if vehicle else "")
    axes_names = ("roll", "pitch", "yaw")
    paths = []

    fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for j, ax in enumerate(axs):
        _shade_unscored(ax, t, scored)
        ax.plot(ti, ref_i[:, j], color="k", lw=1.6, label=ref_name)
        for name, e in s["estimate_deg"].items():
            ax.plot(ti, _broken(ti, np.asarray(e)[idx, j]), lw=0.8, label=name, color=filter_color(name))
        if j < 2:  # roll, pitch: the scored attitude sets the scale (yaw keeps its +-180)
            series = {ref_name: ref[:, j], **{n: np.asarray(e)[:, j] for n, e in s["estimate_deg"].items()}}
            fit_to_scored(ax, [v[scored] for v in series.values()], series, symmetric=False, what="extreme")
        ax.set_ylabel(f"{axes_names[j]}, deg")
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper right", fontsize=8, ncol=3)
    paths.append(_finish(plt, fig, axs, title + " (grey: not scored)", os.path.join(out_dir, "replay_attitude.png")))

    fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    for j, ax in enumerate(axs):
        _shade_unscored(ax, t, scored)
        errs = {}
        for name, e in s["estimate_deg"].items():
            d = (np.asarray(e)[:, j] - ref[:, j] + 180.0) % 360.0 - 180.0
            rms = res.attitude_rmse_deg[name][axes_names[j]]
            ax.plot(ti, _broken(ti, d[idx]), lw=0.8, label=f"{name} (RMS {rms:.2f})", color=filter_color(name))
            errs[name] = d
        fit_to_scored(ax, [e[scored] for e in errs.values()], errs)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel(f"{axes_names[j]} error, deg")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncol=2)
    paths.append(_finish(plt, fig, axs, f"{title}: estimate minus {ref_name} (grey: not scored)",
                         os.path.join(out_dir, "replay_error.png")))

    ap = s.get("autopilot_dcm")
    if ap is not None and res.autopilot_dcm is not None:
        # our DCM set up as the log's ArduPilot DCM, against that DCM's own logged attitude
        ap_ref = res.autopilot_dcm["reference"]
        fig, axs = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
        for j, ax in enumerate(axs):
            _shade_unscored(ax, t, np.asarray(ap["scored"]))
            ax.plot(ti, _broken(ti, np.asarray(ap["reference_deg"])[idx, j]), color="k", lw=1.6,
                    label=f"ArduPilot's DCM ({ap_ref})")
            rms = res.autopilot_dcm["attitude_rmse_deg"][axes_names[j]]
            ax.plot(ti, _broken(ti, np.asarray(ap["estimate_deg"])[idx, j]), lw=0.8, color=filter_color("dcm"),
                    label=f"our DCM as the autopilot's (RMS {rms:.2f})")
            if j < 2:
                m = np.asarray(ap["scored"], bool)
                series = {"ArduPilot's": np.asarray(ap["reference_deg"])[:, j], "ours": np.asarray(ap["estimate_deg"])[:, j]}
                fit_to_scored(ax, [v[m] for v in series.values()], series, symmetric=False, what="extreme")
            ax.set_ylabel(f"{axes_names[j]}, deg")
            ax.grid(alpha=0.3)
        axs[0].legend(loc="upper right", fontsize=8)
        paths.append(_finish(plt, fig, axs, f"{title}: our DCM against ArduPilot's own (grey: not scored)",
                             os.path.join(out_dir, "replay_autopilot_dcm.png")))
    return paths
