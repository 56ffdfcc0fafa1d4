"""Tune each attitude filter once for all BROAD trials (BROAD's own "tagp" protocol) and write
``params/broad/best_<filter>.json`` (the format of ``quadsitl tune``: ``quadsitl broad --params``
reads it).

BROAD scores its Madgwick and Mahony with one parameter set tuned for all 39 trials; the
published figures ``quadsitl broad`` prints beside ours are those.  Scoring our filters with
their thesis-sensor defaults against BROAD's tuned ones compares a tuning with a default; this
script gives our filters the same protocol on the 12 trials we have.  The cost is BROAD's score:
the mean over the trials of the total RMSE (deg, motion phase).  Like BROAD's, the result is
in-sample (tuned and scored on the same trials); ``--folds 2`` also tunes on every other trial
and scores on the rest, to say how much of the gain is fitting.

Search: Nelder-Mead in log10 of each parameter (deterministic), started at the defaults with a
simplex one decade wide, inside the bounds below, ``--budget`` evaluations per filter (an
evaluation = one filter over all trials; Suh ~55 s with 2 workers on a 2-core machine,
Ferrarese ~12 s, DCM ~7 s, Madgwick ~4 s).

Usage: python scripts/tune_broad.py [--filters madgwick,dcm,ferrarese,suh] [--budget 30]
       [--workers 2] [--folds 1|2] [--cv-only] [--out params/broad] [DIRECTORY]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

# filter -> (field, log10 low, log10 high) searched; fixed fields written with the result
SPACES = {
    "madgwick": [("beta", -3.0, 0.0)],
    "dcm": [("kp", -2.0, 1.0), ("ki", -4.0, 0.0), ("kp_yaw", -2.0, 1.0), ("ki_yaw", -4.0, 0.0)],
    # only ratios of (Q, R, P0) matter (docs/kalman_attitude.md 2.7): q_att stays the thesis's
    "ferrarese": [("meas_var", -2.0, 7.0), ("q_gyro_bias", -10.0, -2.0)],
    "suh": [("att_process_var", -12.0, -4.0), ("accel_noise_var", -4.0, 2.0),
            ("mag_noise_var", -5.0, 0.0), ("ext_acc_threshold", -3.0, 1.0)],
}
FIXED = {"madgwick": {"zeta": 0.0}}  # BROAD's base for Madgwick (quadsitl.broad.broad_params)

_TRIALS = {}


def _init(paths):
    from quadsitl import broad

    for p in paths:
        _TRIALS[p] = broad.load_trial(p)


def _trial_cost(task):
    from quadsitl import broad

    path, name, values = task
    tr = _TRIALS[path]
    p = _params(name, values)
    try:
        r = broad.rmse_deg(broad.run_filter(tr, name, p), tr.q_ref, tr.movement)
    except (ValueError, FloatingPointError, np.linalg.LinAlgError):
        return 1e6
    v = r["total_rmse_deg"]
    return v if math.isfinite(v) else 1e6  # a diverged run: a large, JSON-safe cost


def _params(name, values):
    import dataclasses

    from quadsitl import broad

    base = broad.broad_params(name)
    return dataclasses.replace(base, **{**FIXED.get(name, {}), **values})


def _defaults(name):
    p = _params(name, {})
    out = {}
    for field, _, _ in SPACES[name]:
        v = getattr(p, field)
        if v is None:  # derived defaults: Suh's q1 = 0.25 R_g T_s, Madgwick's beta from eq. 3.12
            v = getattr(p, {"att_process_var": "q_att", "beta": "beta_eff"}[field])
        out[field] = float(v)
    return out


class Evaluator:
    def __init__(self, pool, name, paths):
        self.pool, self.name, self.paths = pool, name, paths
        self.history = []
        self.t0 = time.perf_counter()

    def __call__(self, values: dict) -> float:
        key = tuple(sorted((k, round(math.log10(v), 6)) for k, v in values.items()))
        for h in self.history:  # Nelder-Mead's start simplex repeats the start point
            if h["key"] == key:
                return h["cost"]
        costs = list(self.pool.map(_trial_cost, [(p, self.name, values) for p in self.paths]))
        c = float(np.mean(costs))
        self.history.append({"params": values, "cost": c, "key": key})
        best = min(h["cost"] for h in self.history)
        print(f"  {self.name} #{len(self.history)} {c:8.3f} (best {best:.3f}) "
              + " ".join(f"{k}={v:.3g}" for k, v in values.items())
              + f"  {time.perf_counter() - self.t0:.0f} s", flush=True)
        return c


def search(ev: Evaluator, name: str, budget: int) -> dict:
    from scipy.optimize import minimize

    dims = SPACES[name]
    lo = np.array([d[1] for d in dims])
    hi = np.array([d[2] for d in dims])
    x0 = np.clip(np.log10([_defaults(name)[d[0]] for d in dims]), lo, hi)

    def values_of(x):
        return {d[0]: float(10.0 ** np.clip(xi, lo[i], hi[i])) for i, (d, xi) in enumerate(zip(dims, x))}

    def f(x):
        return ev(values_of(x))

    cost0 = f(x0)
    simplex = [x0] + [np.clip(x0 + np.eye(len(dims))[i] * (1.0 if x0[i] + 1.0 <= hi[i] else -1.0), lo, hi)
                      for i in range(len(dims))]
    try:
        # maxfev counts the simplex's repeat of x0 (a memo hit): budget distinct points in all
        minimize(f, x0, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                 options={"maxfev": budget, "initial_simplex": np.array(simplex),
                          "xatol": 0.02, "fatol": 0.005})
    except KeyboardInterrupt:
        print("  interrupted: keeping the best so far", flush=True)
    best = min(ev.history, key=lambda h: h["cost"])
    return {"cost_before": cost0, "best": best}


def _two_fold(pool, name, paths, budget) -> list:
    """Tune on every other trial (sorted by name), score on the rest, both ways round."""
    folds = []
    for k in (0, 1):
        train, test = paths[k::2], paths[1 - k::2]
        rk = search(Evaluator(pool, name, train), name, budget)
        test_ev = Evaluator(pool, name, test)
        folds.append({"train": [os.path.basename(p) for p in train], "test": [os.path.basename(p) for p in test],
                      "train_cost_defaults": rk["cost_before"], "train_cost_tuned": rk["best"]["cost"],
                      "test_cost_defaults": test_ev(_defaults(name)),
                      "test_cost_tuned": test_ev(rk["best"]["params"]), "params": rk["best"]["params"]})
    return folds


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("directory", nargs="?", default=None)
    ap.add_argument("--filters", default="madgwick,dcm,ferrarese,suh")
    ap.add_argument("--budget", type=int, default=30, help="evaluations per filter (default 30)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--folds", type=int, choices=(1, 2), default=1,
                    help="2: also tune on every other trial and score on the rest (3x the time)")
    ap.add_argument("--cv-only", action="store_true",
                    help="only the two-fold check, written to cv_<filter>.json (best_<filter>.json untouched)")
    ap.add_argument("--out", default="params/broad")
    a = ap.parse_args(argv)
    if a.budget < 1:
        ap.error("--budget: expected at least 1 evaluation")
    from quadsitl import broad
    from quadsitl.tune import params_class

    d = broad.default_dir() if a.directory is None else a.directory
    paths = broad.trial_paths(d)
    if not paths:
        sys.exit(f"no BROAD .mat trials in {d}")
    paths = [str(p) for p in paths]
    names = [n for n in a.filters.split(",") if n]
    for n in names:
        if n not in SPACES:
            sys.exit(f"--filters: unknown filter {n!r}; expected some of {', '.join(SPACES)}")
    os.makedirs(a.out, exist_ok=True)
    machine = f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"
    with ProcessPoolExecutor(max_workers=a.workers, initializer=_init, initargs=(paths,)) as pool:
        for name in names:
            t0 = time.perf_counter()
            if a.cv_only:
                folds = _two_fold(pool, name, paths, a.budget)
                path = os.path.join(a.out, f"cv_{name}.json")
                with open(path, "w", encoding="utf-8") as fh:
                    json.dump({"filter": name, "two_fold": folds, "budget": a.budget, "machine": machine,
                               "elapsed_s": round(time.perf_counter() - t0, 1)}, fh, indent=1)
                    fh.write("\n")
                print(f"{name}: two-fold " + "; ".join(
                    f"test {f['test_cost_defaults']:.3f} -> {f['test_cost_tuned']:.3f}" for f in folds) + f", {path}",
                      flush=True)
                continue
            ev = Evaluator(pool, name, paths)
            res = search(ev, name, a.budget)
            out = {
                "filter": name,
                "params_class": f"{params_class(name).__module__}.{params_class(name).__name__}",
                "params": {**FIXED.get(name, {}), **res["best"]["params"]},
                "cost": res["best"]["cost"],
                "cost_before": res["cost_before"],
                "cost_kind": "broad",
                "cost_function": "mean over the BROAD trials of the total RMSE (deg, motion phase); in-sample",
                "trials": [os.path.basename(p) for p in paths],
                "evaluations": len(ev.history),
                "search": "Nelder-Mead in log10, from the defaults, simplex one decade wide",
                "elapsed_s": round(time.perf_counter() - t0, 1),
                "machine": machine,
                "usage": "quadsitl broad --params <this file>; quadsitl.tune.load_params_file(path)",
            }
            if a.folds == 2:
                out["two_fold"] = _two_fold(pool, name, paths, a.budget)
            path = os.path.join(a.out, f"best_{name}.json")
            with open(path, "w", encoding="utf-8") as fh:
                json.dump(out, fh, indent=1)
                fh.write("\n")
            print(f"{name}: {res['cost_before']:.3f} -> {res['best']['cost']:.3f} deg, {path}", flush=True)


if __name__ == "__main__":
    main()
