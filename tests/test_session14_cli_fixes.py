"""Session 14 user-review findings on the command line: `nmea --replay` of a file that is not an
NMEA capture and its self-contradictory summary, `tune`'s landscape title and axis label and its
`--method` help, `compass-cal`'s printed units, and `broad`'s `nan` table cells.

Each test failed before its fix (stated in its comment) and is fast (seconds)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from protocol.nmea import checksum
from quadsitl.cli import main

DATA = Path("/work/shared/data")
GPSD = DATA / "nmea" / "gpsd"
TSIP = DATA / "nmea" / "gpsd_trimble_tsip"
BROAD_MAT = DATA / "broad" / "01_undisturbed_slow_rotation_A.mat"


def s(body: str) -> bytes:
    return b"$" + body.encode() + b"*%02X\r\n" % checksum(body.encode())


GGA = s("GPGGA,120000.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
GSV = s("GPGSV,3,1,12,10,45,180,40,11,45,180,40,12,45,180,40,13,45,180,40")


def nmea(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "quadsitl.cli", "nmea", "--port", "pty", *args],
                          capture_output=True, text=True, timeout=timeout)


def _refused_in_one_line(r, path, *fragments):
    """Exit 2, nothing on stdout (no pty was opened: its path would be stdout's first line),
    one stderr line naming the file and every fragment."""
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert r.stdout == "", r.stdout
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert str(path) in lines[0] and "Traceback" not in r.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])


# --------------------------------------------------------------- 1. nmea --replay: not NMEA text


def test_nmea_replay_refuses_a_binary_file_that_holds_a_few_sentences(tmp_path):
    # Checks: a binary file (random bytes, as a compressed MATLAB .mat, with a few "\n$GPGGA"
    # byte runs in it) is refused with exit 2, one line naming the file and why, before any pty
    # is opened. Why: before the fix the "\n$" pairs passed the only check (a line beginning
    # with $), and `--speed max` sent the 3.8 MB .mat down the GPS line with exit 0.
    rng = np.random.default_rng(14)
    junk = bytearray(rng.bytes(200_000))
    for k in range(5):
        junk[30_000 * (k + 1):30_000 * (k + 1)] = b"\n" + GGA
    path = tmp_path / "trial.mat"
    path.write_bytes(bytes(junk))
    r = nmea("--speed", "max", "--linger", "0", "--replay", str(path))
    _refused_in_one_line(r, path, "not printable ASCII", "binary")


@pytest.mark.skipif(not BROAD_MAT.is_file(), reason=f"{BROAD_MAT} absent (see {DATA}/ORIGINS.md)")
def test_nmea_replay_refuses_the_broad_mat_file_of_the_review():
    # Checks: the review's own file, a BROAD MATLAB v5 trial, is refused (exit 2, one line)
    # with the review's options. Why: before the fix it was sent whole, exit 0.
    r = nmea("--speed", "max", "--duration", "3", "--linger", "0", "--replay", str(BROAD_MAT))
    _refused_in_one_line(r, BROAD_MAT, "not an NMEA capture", "binary")


def test_nmea_replay_refuses_text_that_is_mostly_not_sentences(tmp_path):
    # Checks: a text file with one NMEA sentence among many lines of something else (a CSV) is
    # refused, exit 2, one line. Why: before the fix the one line beginning with $ let the
    # whole file through.
    path = tmp_path / "log.csv"
    path.write_bytes(b"t,lat,lon\n" + b"".join(b"%d,48.1,11.5\n" % k for k in range(200)) + GGA)
    r = nmea("--speed", "max", "--linger", "0", "--replay", str(path))
    _refused_in_one_line(r, path, "NMEA sentences", "1 of its 202 lines")


@pytest.mark.skipif(not GPSD.is_dir(), reason=f"gpsd captures absent under {GPSD}")
def test_every_real_capture_passes_the_text_rule_and_the_tsip_captures_do_not():
    # Checks: the rule keeps every real NMEA capture of /work/shared/data (gpsd's 16 and the
    # ardusub one: gp-320fw's cold boot holds 12 NUL bytes, et-332 ESC bytes and non-NMEA
    # status lines, so "any NUL" would be a wrong rule) and refuses every binary TSIP capture.
    # Why: the rule is new (before the fix there was no not_nmea_text to call).
    from quadsitl.commands.nmea import not_nmea_text

    real = sorted(GPSD.glob("*.log")) + sorted((DATA / "nmea").glob("*.nmea"))
    assert len(real) >= 17
    assert {p.name: not_nmea_text(p.read_bytes()) for p in real} == {p.name: None for p in real}
    for p in sorted(TSIP.glob("*.log")):
        assert "binary" in not_nmea_text(p.read_bytes()), p
    # and a real capture still goes through the command (exit 0, every cycle sent)
    r = nmea("--speed", "max", "--baud", "115200", "--linger", "0", "--replay", str(GPSD / "gp-320fw-2019-04-07-coldboot.log"))
    assert r.returncode == 0 and "24 of the capture's 24 cycles" in r.stderr, r.stderr


def test_nmea_summary_says_how_many_bytes_the_line_dropped_not_cycles(tmp_path):
    # Checks: when the line drops what it was handed, the summary says how many bytes of the
    # cycles written it dropped and why, in the singular for one cycle, and never "N cycles
    # dropped". Why: before the fix it printed "1 of the capture's 1 cycles, ..., 1 cycles
    # dropped": "cycles dropped" was NmeaLine's writes_dropped, which counts writes (a whole
    # cycle refused by a full send buffer, the rest of one a stuck consumer did not take, or a
    # paced line's 8-byte chunk), and the first count includes the dropped ones.
    # (a) paced (--speed 1): one cycle of 2421 B > 4 s of 4800 baud (1920 B): refused whole, at once
    big = tmp_path / "big.nmea"
    big.write_bytes(GGA + GSV * 36)
    n = len(GGA + GSV * 36)
    r = nmea("--linger", "0", "--replay", str(big))
    assert r.returncode == 0, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "1 of the capture's 1 cycle," in last and f"the line dropped {n} B of them" in last, last
    assert "4 s of line time, 1920 B at 4800 baud" in last and "cycles dropped" not in last
    # (b) --speed max, nobody reading the pty: the review's case; the rest of the cycle is lost
    # after WRITE_TIMEOUT_S (2 s)
    huge = tmp_path / "huge.nmea"
    huge.write_bytes(GGA + GSV * 4000)
    r = nmea("--speed", "max", "--linger", "0", "--replay", str(huge))
    assert r.returncode == 0, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "1 of the capture's 1 cycle," in last and "the line dropped " in last, last
    assert "no consumer read them within 2 s" in last and "cycles dropped" not in last


# ------------------------------------------------------------------- 2, 3. tune: plot and help


def _landscape(tmp_path, monkeypatch, name):
    """plot_landscape on a synthetic results file (trials far above the axis, so that the title
    carries its longest form); returns (figure, PNG path)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from quadsitl import tune

    cfg = tune.TuneConfig(filter=name, trials=5, flights=1, method="staged", out_dir=str(tmp_path))
    dims = cfg.space.dims
    trials = [{"key": f"staged/1/{k:05d}", "method": "staged", "stage": 1,
               "params": {d.field: 10.0 ** (d.lo + (d.hi - d.lo) * (k + 1) / 12) for d in dims},
               "cost": float(1.0 + k ** 3)} for k in range(10)]
    cfg.results_path.write_text(json.dumps({"trials": trials}), encoding="utf-8")
    mid = {d.field: 10.0 ** ((d.lo + d.hi) / 2) for d in dims}
    summary = {"n_flights": 1, "cost_before": 3.1721, "cost_after": 4.6726, "params_before": mid,
               "best_params": trials[1]["params"]}
    figs = []
    real_close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig) or real_close(fig))
    files = tune.plot_landscape(cfg, summary)
    assert files[0] == f"tune_{name}_landscape.png"
    return figs[0], tmp_path / files[0]


@pytest.mark.parametrize("name", ["madgwick", "kalman", "suh"])
def test_tune_landscape_title_fits_the_canvas_and_the_label_names_a_parameter_once(tmp_path, monkeypatch, name):
    # Checks: the landscape's suptitle (its longest form: "no trial beat them" and the trials
    # above the axis) lies inside the figure, all of its text kept, nothing is drawn on the PNG's
    # outermost columns, and an x label names the parameter once with its unit ("beta
    # [rad/s]"), or short name = field where they differ ("q1 = att_process_var [1/s]"). Why:
    # before the fix the one-line title was cut off at both edges of the canvas (madgwick's 2
    # panels, kalman's 1) and the label read "beta = beta [rad/s]". suh (3 panels, labels that
    # differ from the fields) passed before too: it guards the label's other form.
    import matplotlib.image as mpimg

    from quadsitl import tune

    fig, png = _landscape(tmp_path, monkeypatch, name)
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    title = fig._suptitle
    box = title.get_window_extent(FigureCanvasAgg(fig).get_renderer())  # plt.close took its canvas
    assert 0 <= box.x0 and box.x1 <= fig.bbox.width and box.y1 <= fig.bbox.height, (box, fig.bbox)
    flat = " ".join(title.get_text().split())  # wrapped where needed, none of it dropped
    assert flat.startswith(f"{name}: cost over 1 flight(s)") and flat.endswith("and the defaults' cost)"), flat
    img = mpimg.imread(png)[..., :3]
    assert img[:, :2].min() > 0.95 and img[:, -2:].min() > 0.95  # the edges are blank: nothing cut
    for ax, d in zip(fig.axes, tune.space_for(name).dims):
        label = ax.get_xlabel()
        assert label.count(d.field) == 1 and label.endswith(f"[{d.unit}]"), label
        assert label == (f"{d.label} [{d.unit}]" if d.label == d.field else f"{d.label} = {d.field} [{d.unit}]")


def test_tune_help_explains_every_method_and_the_doubled_progress():
    # Checks: `tune --help` has a help text for --method that explains staged, de and both,
    # gives the default, and says 'both' runs each method on --trials (progress trials x 2, as
    # commands/tune.py's total = trials * 2 and run_tune runs staged_search then de_search,
    # each on cfg.trials). Why: before the fix --method had no help text at all.
    r = CliRunner().invoke(main, ["tune", "--help"], terminal_width=200)
    assert r.exit_code == 0, r.output
    lines = r.output.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.strip().startswith("--method"))
    block = [lines[start]]
    for ln in lines[start + 1:]:
        if ln.strip().startswith("-"):
            break
        block.append(ln)
    text = " ".join(" ".join(block).split())
    for word in ("'staged'", "'de'", "'both'", "three-stage", "differential evolution", "--trials x 2",
                 "[default: both]"):
        assert word in text, (word, text)


# ------------------------------------------------------------------------ 4. compass-cal units


def test_compass_cal_prints_the_offsets_unit_and_keeps_the_out_file_format(tmp_path):
    # Checks: each printed COMPASS_OFS_X/Y/Z line carries its unit, mG (milligauss:
    # CompassCalibration.compass_ofs_mgauss = -b / 1e-7 T), and --out's file keeps its
    # `COMPASS_OFS_X = -10.123` lines (a bare number, the TOML a params reader takes). Why:
    # before the fix the printed lines were `COMPASS_OFS_X -10.1`, no unit.
    out = tmp_path / "cal.toml"
    r = CliRunner().invoke(main, ["compass-cal", "--duration", "10", "--out", str(out)])
    assert r.exit_code == 0, r.output
    printed = {ln.split()[0]: ln for ln in r.output.splitlines() if ln.startswith("COMPASS_OFS_")}
    doc = tomllib.loads(out.read_text())
    assert sorted(printed) == ["COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z"]
    for k, ln in printed.items():
        parts = ln.split()
        assert parts[2] == "mG", ln
        assert float(parts[1]) == pytest.approx(doc[k], abs=0.051)  # the same value, to 0.1 mG
        assert isinstance(doc[k], float)
    assert "mG" not in "".join(ln for ln in out.read_text().splitlines() if ln.startswith("COMPASS_OFS_"))
    assert all(not ln.startswith("COMPASS_DIA") or "mG" not in ln for ln in r.output.splitlines())


# ------------------------------------------------------------------------ 5. broad: no bare nan


def _trial(path, moving: bool, n=400):
    """A small synthetic trial with BROAD's variables; ``moving``: a motion phase from sample 100
    (scored), else none (no scored sample: its RMSEs are NaN)."""
    import scipy.io as sio

    rng = np.random.default_rng(0)
    sio.savemat(path, {
        "imu_gyr": rng.normal(0, 0.01, (n, 3)), "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)),
        "imu_mag": np.tile([20.0, 0.0, -40.0], (n, 1)), "opt_quat": np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)),
        "opt_pos": np.zeros((n, 3)), "sampling_rate": np.array([[285.7142857142857]]),
        "movement": ((np.arange(n) >= 100) if moving else np.zeros(n, bool)).reshape(n, 1),
    })


def test_broad_table_prints_a_dash_for_an_unscored_trial_and_json_keeps_null(tmp_path):
    # Checks: the table's cells of a trial with no scored sample are "-", no cell reads "nan",
    # the scored trial keeps its numbers, and --json still holds null for the unscored trial's
    # RMSEs (strict JSON: json.loads takes it). Why: before the fix the table printed bare `nan`
    # (what `broad --samples 12000` showed for the four trials that start with a long rest).
    _trial(tmp_path / "a_moving.mat", True)
    _trial(tmp_path / "b_at_rest.mat", False)
    r = CliRunner().invoke(main, ["broad", str(tmp_path), "--workers", "1", "--no-plots"])
    assert r.exit_code == 0, r.output
    assert "nan" not in r.stdout.lower(), r.stdout
    lines = r.stdout.splitlines()
    rest = lines.index(next(ln for ln in lines if ln.startswith("b_at_rest")))
    for ln in lines[rest:rest + 3]:  # total, heading, inclination
        assert ln.split()[-6:] == ["-"] * 6, ln  # 4 filters + BROAD's 2 (no published file here)
    moving = next(ln for ln in lines if ln.startswith("a_moving"))
    assert all(math.isfinite(float(v)) for v in moving.split()[1:5]), moving
    mean = next(ln for ln in lines if ln.startswith("MEAN total_rmse_deg"))
    assert mean.split()[-2:] == ["-", "-"] and all(math.isfinite(float(v)) for v in mean.split()[2:6]), mean
    r = CliRunner().invoke(main, ["broad", str(tmp_path), "--workers", "1", "--no-plots", "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["unscored_trials"] == ["b_at_rest"]
    assert doc["trials"]["b_at_rest"]["dcm"] == {"total_rmse_deg": None, "heading_rmse_deg": None,
                                                "inclination_rmse_deg": None}
    assert isinstance(doc["trials"]["a_moving"]["dcm"]["total_rmse_deg"], float)
