"""Ctrl-C twice: the second one must not cost what the first kept.

A terminal sends SIGINT to the whole foreground process group, and an impatient user presses
it more than once. Until session 14, a second Ctrl-C in `fly` (0.2 s after the first, while the
estimator was being stopped) ended the command with click's "Aborted!", exit status 1 and no
scores; and three Ctrl-Cs 10 ms apart in `report` ended the process with status -2 (killed by
the signal) instead of 130, because the command had given the SIGINT handler back before the
interpreter's exit, whose finalisation resets a Python handler to the default action (it leaves
an ignored signal ignored)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

from click.testing import CliRunner

from quadsitl.cli import main


def test_a_second_ctrl_c_inside_a_frame_still_scores_the_flight(tmp_path, monkeypatch):
    # two Ctrl-Cs arrive inside one frame's advance: the first asks the node to stop after the
    # frame in hand, the second interrupts that frame at once (KeyboardInterrupt inside the
    # simulator's step); a third comes while the estimator is being stopped, and is ignored.
    # The flight is scored as far as it flew, its tlog kept, status 130.
    from sitl.simulation import Simulation

    real_advance = Simulation.advance
    at_s = 13.6  # past the mission start (12.4 s), so that the scoring window is not empty

    def advance(self, nav=None):
        if self.t_s >= at_s and not getattr(self, "_hit", False):
            self._hit = True
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)  # raises here, before the step
        return real_advance(self, nav)

    import quadsitl.commands.fly as fly

    real_stop = fly.stop_process

    def stop_process(proc):
        os.kill(os.getpid(), signal.SIGINT)  # a third one while the estimator is being stopped
        return real_stop(proc)

    monkeypatch.setattr(Simulation, "advance", advance)
    monkeypatch.setattr(fly, "stop_process", stop_process)
    before = signal.getsignal(signal.SIGINT)
    tlog = tmp_path / "f.tlog"
    r = CliRunner().invoke(main, ["fly", "--json", "--quiet", "--duration", "20", "--tlog", str(tlog),
                                  "--attitude", "dcm"])
    assert r.exit_code == 130, r.output
    doc = json.loads(r.output[r.output.index("{"):])
    assert doc["interrupted"] and "interrupted at" in doc["note"]
    # the frame cut short is the one at at_s: the simulator did not step past it
    assert at_s - 0.01 < doc["sim_time_s"] < at_s + 0.01, doc["sim_time_s"]
    assert all(v == v for v in doc["attitude_rmse_deg"]["dcm"].values())  # scored, not NaN
    assert tlog.stat().st_size > 0
    # inside a process that goes on (this test runner) the handler comes back with the command
    assert signal.getsignal(signal.SIGINT) is before


def test_a_second_ctrl_c_while_the_answers_are_decoded_still_scores_every_filter(tmp_path, monkeypatch):
    # the first Ctrl-C stops the flight; the run's exit then decodes every answer the lock-step
    # loop kept raw (the other filters' estimates: ~3 s for a 250 s flight). A second Ctrl-C
    # there used to cut that decoding short and the flight was scored with some filters missing
    # (`attitude_rmse_deg: {}`, status 130: the session-14 review). The decoding is now finished
    # whole, and a third Ctrl-C cannot interrupt it.
    from quadsitl.nodes.sim_node import AnswerLog
    from sitl.simulation import Simulation

    real_advance, real_finalize = Simulation.advance, AnswerLog.finalize
    calls = []

    def advance(self, nav=None):
        if self.t_s >= 13.6 and not getattr(self, "_hit", False):
            self._hit = True
            os.kill(os.getpid(), signal.SIGINT)  # the first: stop after this frame
        return real_advance(self, nav)

    def finalize(self, decoder=None):
        calls.append(len(self.pending))
        if len(calls) == 1:
            os.kill(os.getpid(), signal.SIGINT)  # the second, as the decoding starts
            os.kill(os.getpid(), signal.SIGINT)  # and a third
        return real_finalize(self, decoder)

    monkeypatch.setattr(Simulation, "advance", advance)
    monkeypatch.setattr(AnswerLog, "finalize", finalize)
    r = CliRunner().invoke(main, ["fly", "--json", "--quiet", "--duration", "20", "--tlog", str(tmp_path / "f.tlog"),
                                  "--attitude", "dcm,madgwick,suh"])
    assert r.exit_code == 130, r.output
    doc = json.loads(r.output[r.output.index("{"):])
    assert calls[0] > 0 and len(calls) == 2  # interrupted once with answers pending, then done again
    assert sorted(doc["attitude_rmse_deg"]) == ["dcm", "madgwick", "suh"]
    assert all(v == v for f in doc["attitude_rmse_deg"].values() for v in f.values())


def test_the_console_program_keeps_ctrl_c_ignored_to_its_exit(tmp_path):
    # the console program (`quadsitl`, quadsitl.cli.entry): after an interrupted report, SIGINT
    # must still be ignored when the interpreter exits. The check runs in an atexit hook, the
    # last Python code before the finalisation that would turn a restored Python handler into
    # SIG_DFL (a Ctrl-C there killed the process: status -2). The first Ctrl-C is simulated as
    # the report's first flight raising KeyboardInterrupt.
    script = textwrap.dedent(f"""
        import atexit, os, signal, sys
        import quadsitl.commands.report as rep
        from quadsitl import cli

        def interrupted(task):
            raise KeyboardInterrupt

        def at_exit():
            if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
                os._exit(3)  # (a Ctrl-C now would raise in this hook, and be swallowed by atexit)
            os.kill(os.getpid(), signal.SIGINT)  # a late Ctrl-C, as from a process group: ignored

        rep.fly_one = interrupted
        atexit.register(at_exit)
        # as an interactive start has it (a runner in the background inherits SIGINT ignored)
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.argv = ["quadsitl", "report", "--seeds", "1", "--workers", "1", "--no-plots",
                    "--out", {str(tmp_path)!r}]
        cli.entry()
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 130, (proc.returncode, proc.stderr[-2000:])
    assert "interrupted after 0 of 1 seeds" in proc.stderr


def test_the_console_entry_is_the_installed_program():
    # the `quadsitl` script must go through entry(), not the bare group, or the fix above is lost
    from importlib.metadata import entry_points

    (ep,) = [e for e in entry_points(group="console_scripts") if e.name == "quadsitl"]
    assert ep.value == "quadsitl.cli:entry"
