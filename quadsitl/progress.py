"""Progress of the long in-process commands (report, tune, broad, bench) on stderr.

On a terminal: click's progress bar. Otherwise (stderr to a log file or a pipe, where click's
bar prints only its label until the end) one line per step of at least 10 % or every 30 s,
with the count, the share and the elapsed time, so a log shows how far a long run is."""

from __future__ import annotations

import sys
import time

import click

LOG_STEP = 0.1  # fraction of the work between two log lines
LOG_EVERY_S = 30.0  # at most this long between two log lines


class _LogLines:
    def __init__(self, length: int, label: str, stream, item_show_func=None):
        self.length = max(int(length), 1)
        self.label = label
        self.stream = stream
        self.item_show_func = item_show_func
        self.done = 0
        self.t0 = time.monotonic()
        self._step = max(1, round(self.length * LOG_STEP))
        self._next = self._step
        self._last_t = self.t0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if exc[0] is None and self.done < self.length:
            self._line(None)
        return False

    def update(self, n: int, current_item=None) -> None:
        self.done += int(n)
        now = time.monotonic()
        if self.done >= self._next or now - self._last_t >= LOG_EVERY_S or self.done >= self.length:
            while self._next <= self.done:
                self._next += self._step
            self._last_t = now
            self._line(current_item)

    def _line(self, item) -> None:
        extra = ""
        if item is not None and self.item_show_func is not None:
            shown = self.item_show_func(item)
            extra = f"  {shown}" if shown else ""
        self.stream.write(f"{self.label}: {self.done}/{self.length} ({100.0 * self.done / self.length:.0f} %), "
                          f"{time.monotonic() - self.t0:.0f} s{extra}\n")
        self.stream.flush()


def progress(length: int, label: str, stream=None, **bar_options):
    """A context manager with ``update(n[, item])``: click's bar on a terminal, log lines
    otherwise. ``bar_options`` go to ``click.progressbar`` (``item_show_func`` to both)."""
    stream = sys.stderr if stream is None else stream
    isatty = getattr(stream, "isatty", None)
    if isatty is not None and isatty():
        return click.progressbar(length=length, label=label, file=stream, **bar_options)
    return _LogLines(length, label, stream, bar_options.get("item_show_func"))


__all__ = ["progress"]


class worker_pool:
    """``with worker_pool(n) as pool:`` a ProcessPoolExecutor whose workers are stopped on
    Ctrl-C (the tasks already handed to them would run on, and the exit would wait for them),
    then the KeyboardInterrupt goes on. From that first Ctrl-C on, further ones are ignored
    (:func:`ignore_further_interrupts`): a second one while the workers are being stopped would
    otherwise interrupt this exit and cost the caller the work it finished. The stopped pool is
    joined here, while Ctrl-C is ignored, not at the interpreter's exit (after the command has
    given the handler back), where a late Ctrl-C printed a traceback.
    Without a Ctrl-C the pool is shut down without waiting."""

    def __init__(self, workers: int):
        from concurrent.futures import ProcessPoolExecutor

        self.pool = ProcessPoolExecutor(max_workers=workers)

    def __enter__(self):
        return self.pool

    def __exit__(self, kind, exc, tb):
        if kind is not None and issubclass(kind, KeyboardInterrupt):
            ignore_further_interrupts()
            for proc in list(getattr(self.pool, "_processes", {}).values()):
                proc.terminate()
            self.pool.shutdown(wait=True, cancel_futures=True)  # the workers are gone: quick
            return False
        self.pool.shutdown(wait=False, cancel_futures=True)
        return False


#: False in the console program (``quadsitl.cli.entry``), which ends with the command: there the
#: ignored SIGINT is kept to the process's exit. The interpreter's finalisation puts a Python
#: handler back to the default action (SIG_DFL) but leaves SIG_IGN alone, so a Ctrl-C arriving
#: after the handler had come back killed the process by the signal (status -2 instead of 130:
#: session 13's "three SIGINTs 10 ms apart").
RESTORE_SIGINT_ON_CLOSE = True


def ignore_further_interrupts(previous=None) -> None:
    """After a first Ctrl-C, while the finished work is printed: a second one (an impatient
    user, or a wrapper passing the signal on) must not cost it. In a process that goes on after
    the command (a test runner, a program calling ``main``) the handler in force before (or
    ``previous``, when the caller had replaced it) comes back when the running click command
    ends (its context closes, on any exit): it must not keep SIGINT ignored, nor hand that to
    its children. The console program keeps it ignored to its exit (RESTORE_SIGINT_ON_CLOSE)."""
    import signal

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        if previous is None:
            return  # already ignored (by an earlier call, or by the parent): the restore is in place
        before = signal.SIG_IGN  # a caller's handler set it (stop_on_sigint's second Ctrl-C)
    else:
        before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    previous = before if previous is None else previous
    ctx = click.get_current_context(silent=True)
    if RESTORE_SIGINT_ON_CLOSE and ctx is not None and previous is not None:  # None: a C handler
        ctx.call_on_close(lambda: signal.signal(signal.SIGINT, previous))
