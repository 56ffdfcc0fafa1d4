"""Bad input, second audit: each gets one line naming the file or option and what was expected,
exit status 2, and loses no finished work.

Scenario names that are directories, presets shadowed by local files, an IMU rate the simulator
would ignore, ``bench`` on a bad scenario, damaged BROAD ``.mat`` files, a corrupt ``tune``
results file or flight cache, a search whose best is worse than the defaults, and non-finite
durations / negative seeds.  Every file is made here (tmp_path); the tune tests replace the
flight simulation and the filter run by stand-ins (monkeypatch), so each test takes well under
a second."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from click.testing import CliRunner

from quadsitl import broad, tune
from quadsitl.cli import main
from quadsitl.commands.tune import command as tune_command
from sitl.scenario import ScenarioError, load_scenario, preset_names

PRESETS = ("thesis", "thesis-bias10", "iris", "hover", "steps")


def _one_line_exit_2(r, *fragments):
    """Exit status 2, no traceback, and one stderr line holding every fragment."""
    assert r.exit_code == 2, (r.exit_code, r.output, r.exception)
    assert "Traceback" not in r.output
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


# ------------------------------------------------------------ 1. scenario names and paths


def test_a_scenario_path_that_is_a_directory_is_a_clear_error(tmp_path, monkeypatch):
    # GIVEN a folder, the current directory and the empty name
    d = tmp_path / "some_dir"
    d.mkdir()
    monkeypatch.chdir(tmp_path)
    for name, fragment in ((str(d), "is a directory"), ("some_dir", "is a directory"), (".", "is a directory"),
                           ("", "expected a preset name")):
        # WHEN each is loaded THEN a ScenarioError names it and says what was expected
        with pytest.raises(ScenarioError) as info:
            load_scenario(name)
        assert fragment in str(info.value) and "scenario file" in str(info.value), str(info.value)
    # and on the command line: one line, exit 2, before any work
    for name in (str(d), ".", ""):
        r = CliRunner().invoke(main, ["sim", "--scenario", name, "--estimator", "none"])
        _one_line_exit_2(r, "bad scenario")


def test_a_preset_name_is_the_preset_even_beside_a_file_or_folder_of_that_name(tmp_path, monkeypatch):
    # GIVEN a folder 'thesis' and a (non-TOML) file 'hover' in the current directory
    monkeypatch.chdir(tmp_path)
    (tmp_path / "thesis").mkdir()
    (tmp_path / "hover").write_text("not toml [[[")
    assert set(PRESETS) <= set(preset_names())
    # WHEN the bare names are loaded THEN they are the shipped presets
    assert load_scenario("thesis").source == "preset thesis"
    assert load_scenario("hover").source == "preset hover"
    # a name with a separator or a .toml suffix is always a path
    with pytest.raises(ScenarioError, match=r"^\./hover: not valid TOML"):
        load_scenario("./hover")
    with pytest.raises(ScenarioError, match=r"^thesis/: is a directory"):
        load_scenario("thesis/")
    with pytest.raises(ScenarioError, match=r"^thesis\.toml: no such scenario file"):
        load_scenario("thesis.toml")
    # a bare name that is no preset and no file lists the presets
    with pytest.raises(ScenarioError, match=r"neither a scenario file nor a preset; presets are .*thesis"):
        load_scenario("nosuch")


# ------------------------------------------------------------------ 2. the IMU's sample rate


@pytest.mark.parametrize("name", PRESETS)
def test_every_preset_samples_its_imu_at_the_frame_rate(name):
    sc = load_scenario(name)
    assert sc.sensors.imu.rate_hz == sc.frame_rate_hz


def test_an_imu_rate_other_than_the_frame_rate_is_an_error(tmp_path):
    p = tmp_path / "imu.toml"
    p.write_text("[scenario]\nbase = 'thesis'\n[sensors.imu]\nrate_hz = 200\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(str(p))
    msg = str(info.value)
    assert msg.startswith(str(p))
    assert "[sensors.imu] rate_hz = 200" in msg and "[scenario] frame_rate_hz = 250" in msg, msg
    # equal rates are fine; an IMU rate left to the sensor preset follows the frame rate
    p.write_text("[scenario]\nbase = 'thesis'\nframe_rate_hz = 200\n[sensors.imu]\nrate_hz = 200\n")
    assert load_scenario(str(p)).sensors.imu.rate_hz == 200.0
    p.write_text("[scenario]\nbase = 'thesis'\nframe_rate_hz = 500\n")
    sc = load_scenario(str(p))
    assert sc.frame_rate_hz == 500.0 and sc.sensors.imu.rate_hz == 500.0
    # the command line: one line, exit 2
    p.write_text("[scenario]\nbase = 'thesis'\n[sensors.imu]\nrate_hz = 200\n")
    r = CliRunner().invoke(main, ["sim", "--scenario", str(p), "--estimator", "none"])
    _one_line_exit_2(r, "rate_hz = 200", "frame_rate_hz = 250")


# ------------------------------------------------------------------ 3. bench on a bad scenario


def test_bench_reports_a_bad_scenario_in_one_line(tmp_path, monkeypatch):
    from quadsitl import bench

    def never(*a, **k):
        raise AssertionError("bench made data for a bad scenario")

    monkeypatch.setattr(bench, "make_data", never)
    bad = tmp_path / "syntax.toml"
    bad.write_text("[airframe\n")
    r = CliRunner().invoke(main, ["bench", "--scenario", str(bad), "--samples", "2", "--repeats", "1"])
    _one_line_exit_2(r, "bad scenario", str(bad), "not valid TOML")
    r = CliRunner().invoke(main, ["bench", "--scenario", "nosuch", "--quiet"])
    _one_line_exit_2(r, "bad scenario", "'nosuch'", "presets are")


# ------------------------------------------------------------------- 4. damaged BROAD trials


def _broad_like(path, n=400):
    """A small synthetic trial with BROAD's variables (shapes as in the real files)."""
    import scipy.io as sio

    rng = np.random.default_rng(0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))
    sio.savemat(path, {
        "imu_gyr": rng.normal(0, 0.01, (n, 3)), "imu_acc": np.tile([0.0, 0.0, 9.81], (n, 1)),
        "imu_mag": np.tile([20.0, 0.0, -40.0], (n, 1)), "opt_quat": q, "opt_pos": np.zeros((n, 3)),
        "sampling_rate": np.array([[285.7142857142857]]), "movement": np.zeros((n, 1), dtype=bool),
        "info": "synthetic",
    })
    return path


def _damaged(tmp_path):
    """(file name, writer) for each kind of damage the audit found."""
    import scipy.io as sio

    good = _broad_like(tmp_path / "good_source.mat")
    raw = good.read_bytes()

    def truncated(p):
        p.write_bytes(raw[: len(raw) // 2])

    def text(p):
        p.write_text("this is a text file, not a MATLAB file\n")

    def stray_bytes(p):
        p.write_bytes(raw[:100])

    def other_variables(p):
        sio.savemat(p, {"a": np.zeros((10, 3))})

    def no_rate(p):
        d = sio.loadmat(good)
        sio.savemat(p, {k: v for k, v in d.items() if not k.startswith("__") and k != "sampling_rate"})

    return {"truncated": (truncated, "not a readable MATLAB file"), "text": (text, "not a readable MATLAB file"),
            "stray_bytes": (stray_bytes, "not a readable MATLAB file"),
            "other_variables": (other_variables, "without any of BROAD's variables"),
            "no_rate": (no_rate, "without BROAD's variable(s) sampling_rate")}


def test_load_trial_names_a_damaged_file(tmp_path):
    # GIVEN a sound synthetic trial THEN it loads
    tr = broad.load_trial(_broad_like(tmp_path / "ok.mat"))
    assert tr.gyro_s.shape == (400, 3) and tr.movement.shape == (400,) and tr.rate_hz == pytest.approx(285.714, rel=1e-5)
    # GIVEN each kind of damage THEN a NotABroadTrial (a ValueError) names the file and the cause
    for kind, (write, fragment) in _damaged(tmp_path).items():
        p = tmp_path / f"{kind}.mat"
        write(p)
        with pytest.raises(broad.NotABroadTrial) as info:
            broad.load_trial(p)
        assert isinstance(info.value, ValueError)
        assert str(info.value).startswith(f"{p}: not a BROAD trial (") and fragment in str(info.value), str(info.value)


def test_broad_cli_refuses_a_damaged_trial_before_running_any_filter(tmp_path, monkeypatch):
    def never(*a, **k):
        raise AssertionError("a filter ran although a trial is damaged")

    monkeypatch.setattr(broad, "evaluate_trial", never)
    for kind, (write, fragment) in _damaged(tmp_path).items():
        d = tmp_path / kind
        d.mkdir()
        _broad_like(d / "a_good.mat")
        write(d / "x.mat")
        r = CliRunner().invoke(main, ["broad", str(d), "--workers", "1", "--no-plots"])
        _one_line_exit_2(r, f"{d / 'x.mat'}: not a BROAD trial (", fragment)


def test_broad_cli_says_no_such_directory(tmp_path):
    r = CliRunner().invoke(main, ["broad", str(tmp_path / "nonexistent_dir"), "--no-plots"])
    line = _one_line_exit_2(r, "nonexistent_dir", "no such directory")
    assert "no BROAD .mat trials" not in line
    # an existing directory without trials keeps its own message
    r = CliRunner().invoke(main, ["broad", str(tmp_path), "--no-plots"])
    assert r.exit_code != 0 and "no BROAD .mat trials in" in r.output


# ----------------------------------------------------------- tune: stand-ins for speed


@pytest.fixture
def fake_tune(monkeypatch):
    """Flights of a few zeros instead of simulations, and a cost that is lowest at the defaults
    (``state['beat']`` makes every non-default point cheaper instead); every evaluation still
    reads its flight through ``tune.load_flight``, so the cache code is the real one."""
    state = {"recorded": 0, "beat": False}

    def record(flight):
        state["recorded"] += 1
        return {k: np.zeros(3) for k in tune.CACHE_ARRAYS}

    def evaluate(filter_name, params, flight, cost="filter"):
        fl = tune.load_flight(flight)
        assert set(tune.CACHE_ARRAYS) <= set(fl)
        d = tune.default_values(filter_name, cost)
        dist = sum((math.log10(v) - math.log10(d[k])) ** 2 for k, v in params.items())
        c = (0.5 + 0.01 * dist if dist else 1.0) if state["beat"] else 1.0 + dist
        return {"cost": float(c), "metrics": {"att_rmse_deg": [0.0, 0.0, 0.0]}}

    monkeypatch.setattr(tune, "record_cached_flight", record)
    monkeypatch.setattr(tune, "evaluate_task", evaluate)
    monkeypatch.setattr(tune, "_LOADED", {})
    return state


def _tune_args(out, *extra):
    return ["--filter", "dcm", "--trials", "5", "--method", "staged", "--duration", "20", "--flights", "1",
            "--seed", "3", "--out", str(out), "--no-plots", *extra]


# ------------------------------------------------------- 5. corrupt results file or cache


@pytest.mark.parametrize("content", ['{"config": ', "[1, 2, 3]", '{"config": {}, "trials": [{"key": 1}]}', b"\xff\xfe\x00"])
def test_resume_names_a_corrupt_results_file_and_keeps_it(tmp_path, fake_tune, content):
    out = tmp_path / "o"
    out.mkdir()
    state = out / "tune_dcm.json"
    if isinstance(content, bytes):  # not even text
        state.write_bytes(content + b"garbage")
    else:
        state.write_text(content)
    before = state.read_bytes()
    r = CliRunner().invoke(tune_command, _tune_args(out, "--resume"))
    _one_line_exit_2(r, str(state), "not a valid tune results file", "delete it", "without --resume")
    assert state.read_bytes() == before  # the user's file is left as it was
    assert fake_tune["recorded"] == 0  # refused before any flight was simulated
    # the library says the same
    with pytest.raises(tune.TuneError, match="not a valid tune results file"):
        tune.read_results(state)


def test_a_damaged_flight_cache_is_rebuilt_with_a_warning(tmp_path, fake_tune):
    out = tmp_path / "o"
    r = CliRunner().invoke(tune_command, _tune_args(out))
    assert r.exit_code == 0, r.output
    assert fake_tune["recorded"] == 1
    (cache,) = (out / "cache").glob("*.npz")
    first = r.stdout
    for damage in ("truncate", "flip", "missing"):
        raw = cache.read_bytes()
        if damage == "truncate":
            cache.write_bytes(raw[: len(raw) // 2])
        elif damage == "flip":  # a byte inside the first member's data: its CRC no longer matches
            b = bytearray(raw)
            b[raw.index(b"NUMPY") + 80] ^= 0xFF
            cache.write_bytes(bytes(b))
        else:  # a sound zip that lacks arrays
            np.savez(cache, t_s=np.zeros(3))
        tune._LOADED.clear()
        n = fake_tune["recorded"]
        r = CliRunner().invoke(tune_command, _tune_args(out))
        assert r.exit_code == 0, (damage, r.output)
        warn = [ln for ln in r.stderr.splitlines() if "warning" in ln]
        assert len(warn) == 1 and str(cache) in warn[0] and "damaged" in warn[0] and "rebuilding" in warn[0], warn
        assert fake_tune["recorded"] == n + 1  # simulated again
        assert tune._cache_problem(cache) is None  # and sound now
        assert r.stdout == first  # the same result as with a sound cache


# --------------------------------------------------------- 6. best worse than the defaults


def test_a_search_that_beats_nothing_says_so_plainly(tmp_path, fake_tune):
    out = tmp_path / "o"
    r = CliRunner().invoke(tune_command, _tune_args(out))
    assert r.exit_code == 0, r.output
    assert "% lower" not in r.stdout
    best = json.loads((out / "best_dcm.json").read_text())
    assert best["cost"] > best["cost_before"] == 1.0 and best["beat_defaults"] is False
    pct = 100.0 * (best["cost"] / best["cost_before"] - 1.0)
    assert (f"no trial beat the defaults: best {best['cost']:.5g} against {best['cost_before']:.5g} "
            f"({pct:.1f} % higher)") in r.stdout
    assert "not an improvement" in r.stdout and "not an improvement" in best["note"]
    name, _ = tune.load_params_file(out / "best_dcm.json")  # still a usable params file
    assert name == "dcm"
    # --json: the summary says it, and so does one line on stderr
    r = CliRunner().invoke(tune_command, _tune_args(tmp_path / "j", "--json"))
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["beat_defaults"] is False
    assert "no trial beat the defaults" in r.stderr


def test_a_search_that_beats_the_defaults_says_lower(tmp_path, fake_tune):
    fake_tune["beat"] = True
    out = tmp_path / "o"
    r = CliRunner().invoke(tune_command, _tune_args(out))
    assert r.exit_code == 0, r.output
    best = json.loads((out / "best_dcm.json").read_text())
    assert best["beat_defaults"] is True and "note" not in best
    assert "% lower" in r.stdout and "no trial beat" not in r.output and "best params:" in r.stdout


# ------------------------------------------------------------- 7. duration and seed options


@pytest.mark.parametrize("args, fragments", [
    (["--duration", "inf"], ("'--duration'", "inf")),
    (["--duration", "-inf"], ("'--duration'",)),
    (["--duration", "nan"], ("'--duration'", "not a finite number")),
    (["--duration", "0"], ("'--duration'",)),
    (["--duration", "-5"], ("'--duration'",)),
    (["--seed", "-1"], ("'--seed'", "-1")),
])
def test_tune_rejects_non_finite_durations_and_negative_seeds(tmp_path, fake_tune, args, fragments):
    r = CliRunner().invoke(tune_command, ["--filter", "dcm", "--out", str(tmp_path / "o"), "--no-plots", *args])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and isinstance(r.exception, SystemExit)
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("Error:")]
    assert len(err) == 1 and all(f in err[0] for f in fragments), r.stderr
    assert fake_tune["recorded"] == 0 and not (tmp_path / "o").exists()


def test_tune_config_refuses_them_too():
    for kw, fragment in (({"duration_s": math.inf}, "duration"), ({"duration_s": math.nan}, "duration"),
                         ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed")):
        with pytest.raises(tune.TuneError, match=fragment):
            tune.TuneConfig(filter="dcm", trials=5, **kw)


# ----------------------------------------------------------- session 12: a fresh user's second round


def _broad_moving(path, n=400, moving_from=100):
    """_broad_like with a motion phase from ``moving_from`` on, so that it scores."""
    import scipy.io as sio

    _broad_like(path, n)
    d = sio.loadmat(path)
    d["movement"] = (np.arange(n) >= moving_from).reshape(n, 1)
    sio.savemat(path, {k: v for k, v in d.items() if not k.startswith("__")})
    return path


def test_broad_ctrl_c_keeps_the_finished_trials(tmp_path, monkeypatch):
    # Ctrl-C after two of three trials: their table, a line saying so, exit 130 (as report and
    # fly); until session 12 click's "Aborted!" (exit 1) threw the finished trials away
    for name in ("a", "b", "c"):
        _broad_moving(tmp_path / f"{name}.mat")
    real, calls = broad.evaluate_trial, []

    def evaluate(path, *a, **k):
        calls.append(path)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(path, *a, **k)

    monkeypatch.setattr(broad, "evaluate_trial", evaluate)
    r = CliRunner().invoke(main, ["broad", str(tmp_path), "--workers", "1", "--no-plots"])
    assert r.exit_code == 130, r.output
    assert "interrupted after 2 of 3 trials" in r.output and "MEAN total_rmse_deg" in r.output
    assert "Target: not assessed (interrupted: 2 of 3 trials)" in r.output


def test_outputs_and_sizes_are_refused_before_any_work(tmp_path, monkeypatch):
    def never(*a, **k):
        raise AssertionError("work started although its output cannot be written")

    # broad: an --out that cannot be made, refused before any filter runs (the table was lost
    # after all the trials until session 12)
    _broad_moving(tmp_path / "a.mat")
    monkeypatch.setattr(broad, "evaluate_trial", never)
    r = CliRunner().invoke(main, ["broad", str(tmp_path), "--workers", "1", "--out", "/proc/x"])
    _one_line_exit_2(r, "quadsitl broad: --out /proc/x")
    # tune: the same, before any flight is simulated
    monkeypatch.setattr(tune, "run_tune", never)
    r = CliRunner().invoke(main, ["tune", "--filter", "dcm", "--out", "/proc/x", "--trials", "5"])
    _one_line_exit_2(r, "quadsitl tune: --out /proc/x")
    # bench: a batch-runs call of 2.5e8 samples (tens of GB: it took the machine's 24 GB) or a
    # flight of 1e8 samples are refused at once
    for args in (["--runs", "100000", "--samples", "2500"], ["--samples", "100000000"], ["--runs", "1000000"]):
        r = CliRunner().invoke(main, ["bench", *args, "--quiet"])
        assert r.exit_code == 2, (args, r.output)


def test_compass_cal_says_refine_does_not_apply_to_the_ellipsoid():
    r = CliRunner().invoke(main, ["compass-cal", "--soft-iron", "--refine", "--duration", "10"])
    assert r.exit_code == 0 and "ignored: --refine" in r.output


def test_params_files_say_when_one_replaces_another_or_did_not_beat_the_defaults(tmp_path):
    # report took the last of two files for one filter silently, and nothing said that a file
    # holds a search that found nothing better than the defaults (beat_defaults false)
    from quadsitl.commands.estimate import load_params

    good = tmp_path / "a.json"
    good.write_text(json.dumps({"filter": "dcm", "params": {"kp": 0.3}, "beat_defaults": True}))
    worse = tmp_path / "b.json"
    worse.write_text(json.dumps({"filter": "dcm", "params": {"kp": 0.1}, "beat_defaults": False}))
    import click

    @click.command()
    def probe():
        sources = {}
        out = load_params([good, worse], sources=sources)
        click.echo(f"kp={out['dcm'].kp} from={sources['dcm']}")

    r = CliRunner().invoke(probe, [])
    assert r.exit_code == 0, r.output
    assert f"--params {worse} replaces {good} for dcm" in r.stderr
    assert f"note: --params {worse}: its search found nothing better than dcm's defaults" in r.stderr
    assert f"kp=0.1 from={worse}" in r.stdout


def test_a_command_interrupted_once_gives_back_the_interrupt_handler(tmp_path, monkeypatch):
    # broad ignores a second Ctrl-C while it prints what it finished; the handler in force
    # before must come back when the command ends, or this process (and every child it starts
    # afterwards, which inherits an ignored SIGINT) would no longer stop on Ctrl-C
    import signal

    _broad_moving(tmp_path / "a.mat")

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(broad, "evaluate_trial", interrupt)
    before = signal.getsignal(signal.SIGINT)
    r = CliRunner().invoke(main, ["broad", str(tmp_path), "--workers", "1", "--no-plots"])
    assert r.exit_code == 130 and "interrupted after 0 of 1 trials" in r.output
    assert signal.getsignal(signal.SIGINT) is before


def test_worker_pool_ignores_a_second_ctrl_c_while_it_stops_its_workers():
    # the first Ctrl-C reaches the pool's exit, which stops the workers before the command's own
    # except clause runs: a second Ctrl-C in that moment used to interrupt the exit and cost the
    # finished work (session 12's left-alone item). From the first one on, SIGINT is ignored, and
    # the handler in force before comes back when the command ends.
    import signal

    import click

    from quadsitl.progress import ignore_further_interrupts, worker_pool

    seen = []

    @click.command()
    def probe():
        try:
            with worker_pool(1) as pool:
                pool.submit(abs, -1).result()
                raise KeyboardInterrupt
        except KeyboardInterrupt:
            seen.append(signal.getsignal(signal.SIGINT))  # as the pool's exit left it
            ignore_further_interrupts()  # the commands call it again: harmless
            seen.append(signal.getsignal(signal.SIGINT))

    # a runner started in the background by a shell inherits SIGINT ignored: give the test the
    # handler an interactive Python has, and put back whatever was there
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        before = signal.getsignal(signal.SIGINT)
        r = CliRunner().invoke(probe, [])
        assert r.exit_code == 0, r.output
        assert seen == [signal.SIG_IGN, signal.SIG_IGN]
        assert signal.getsignal(signal.SIGINT) is before
    finally:
        signal.signal(signal.SIGINT, inherited)


def test_broad_refuses_trials_without_any_motion_phase_before_work(tmp_path, monkeypatch):
    # no trial has a motion phase with an optical reference at all: nothing can be scored, so
    # nothing runs (until the session-12 review, every filter ran and the command exited 1)
    def never(*a, **k):
        raise AssertionError("a filter ran although nothing can be scored")

    _broad_like(tmp_path / "a.mat")
    monkeypatch.setattr(broad, "evaluate_trial", never)
    for extra in ([], ["--samples", "100"]):
        r = CliRunner().invoke(main, ["broad", str(tmp_path), "--workers", "1", "--no-plots", *extra])
        _one_line_exit_2(r, "has a scored sample", "nothing to score")
    # bench's cap is on the batch-runs call's own samples, min(--samples, 1000) per run:
    # 20000 runs x min(2500, 1000) = 2e7, over the 1e7 cap (it counted 2500 per run before)
    from quadsitl.commands.bench import command as bench_command

    r = CliRunner().invoke(bench_command, ["--runs", "20000", "--samples", "2500"])
    assert r.exit_code == 2 and "2e+07 samples per batch-runs call" in r.output


# ------------------------------------------------------------ session 14: links refused up front


def test_fly_refuses_a_bad_ground_station_link_before_the_estimator_starts(monkeypatch):
    # `fly --gcs foo:bar` used to start the estimator process and report its failure with exit
    # status 1 ("the estimator did not start:  quadsitl estimate: ..."); the value is now checked
    # as the estimator would (parsed, the host resolved), before any process starts
    import quadsitl.commands.fly as fly

    def no_start(*a, **k):
        raise AssertionError("the estimator was started for a bad --gcs")

    monkeypatch.setattr(fly, "start_estimator", no_start)
    for value, fragment in (("foo:bar", "expected KIND:HOST:PORT"),
                            ("udpout:999.1.1.1:14550", "cannot reach 999.1.1.1:14550"),
                            ("udpout:127.0.0.1:0", "expected a port in [1, 65535]")):
        r = CliRunner().invoke(main, ["fly", "--gcs", value, "--duration", "20"])
        _one_line_exit_2(r, "quadsitl fly: --gcs:", fragment)


def test_an_endpoint_port_out_of_range_is_said_in_the_users_words():
    # `sim --estimator udp:127.0.0.1:99999` said "Endpoint.port: ... for udpout": a class name and
    # a kind the user did not type. The message now quotes what was given.
    r = CliRunner().invoke(main, ["sim", "--estimator", "udp:127.0.0.1:99999", "--duration", "1"])
    _one_line_exit_2(r, "--estimator: endpoint 'udp:127.0.0.1:99999': expected a port in [1, 65535]", "got 99999")
    assert "Endpoint." not in r.stderr and "udpout" not in r.stderr
    r = CliRunner().invoke(main, ["estimate", "--listen", "udp::14560"])
    _one_line_exit_2(r, "expected a host name or address")


def test_a_baud_rate_that_no_line_offers_is_refused_even_when_its_option_is_unused():
    # `sim --baud -1` without --nmea used to warn "ignored" and run, status 0: a value out of
    # range is refused wherever it is given (README), whether or not its option is used
    for argv in (["sim", "--baud", "-1", "--duration", "1", "--estimator", "none"],
                 ["estimate", "--baud", "1234"], ["nmea", "--port", "pty", "--baud", "abc"]):
        r = CliRunner().invoke(main, argv)
        assert r.exit_code == 2 and "Invalid value for '--baud'" in r.output, (argv, r.output)
        assert "4800" in r.output  # the values it could be are said


def test_fly_json_says_which_run_it_scores():
    # a saved `fly --json` had only the figures: nothing said which scenario, seed, filters or GPS
    # path they came from. `run` carries them (the review of session 14).
    r = CliRunner().invoke(main, ["fly", "--json", "--quiet", "--duration", "2", "--seed", "4", "--attitude", "suh",
                                  "--position", "ardupilot", "--tlog", ""])
    assert r.exit_code == 0, r.output
    run = json.loads(r.output[r.output.index("{"):])["run"]
    assert run == {"scenario": "thesis", "seed": 4, "duration_s": 2.0, "control_source": "estimate",
                   "attitude": ["suh"], "position": "ardupilot", "gps": "hil", "gps_accel": False,
                   "tuning": "flight", "params_files": [], "declination": "auto", "gyro_cal_s": 2.0,
                   "compass_offsets": None, "gps_delay_s": 0.0, "speed": None, "placement": "none",
                   "tlog": None, "scored_against": "truth"}
