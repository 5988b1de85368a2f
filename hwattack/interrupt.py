"""Stops on SIGINT / SIGTERM.

Two ways, one per kind of command:

- :class:`StopFlag` (train, reproduce): the first signal sets a flag that long loops poll between
  env steps, so the phase in progress is dropped cleanly and the run can be resumed;
- :func:`signals_raise` (every command, at the CLI boundary): a signal raises :class:`Signalled`
  wherever the program is, so that ``finally`` blocks remove temp files and end child processes,
  and the command exits 128 + the signal number.
"""

from __future__ import annotations

import signal
from contextlib import contextmanager

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Interrupted(Exception):
    """Raised by the training schedule or the evaluation when a stop was requested."""

    def __init__(self, signal_name: str, where: str):
        super().__init__(f"{signal_name} during {where}")
        self.signal_name = signal_name
        self.where = where


class Signalled(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived. A KeyboardInterrupt, so that code which ends children or removes
    temp files on Ctrl-C does the same on SIGTERM, and ``except Exception`` never swallows it."""

    def __init__(self, signal_name: str = "SIGINT"):
        super().__init__(signal_name)
        self.signal_name = signal_name

    @property
    def exit_code(self) -> int:
        return 128 + int(signal.Signals[self.signal_name])


def exit_code(e: BaseException) -> int:
    """128 + signal number: 130 for SIGINT (and a plain KeyboardInterrupt), 143 for SIGTERM."""
    return e.exit_code if isinstance(e, Signalled) else 128 + int(signal.SIGINT)


def _raise(signum, frame) -> None:
    raise Signalled(signal.Signals(signum).name)


@contextmanager
def signals_raise():
    """SIGINT and SIGTERM raise :class:`Signalled` inside the block. Installed before any library
    starts: SDL (pygame, for highway-env's pictures) takes over SIGTERM only while it is SIG_DFL,
    and would otherwise turn it into a quit event nobody reads."""
    previous = {sig: signal.signal(sig, _raise) for sig in SIGNALS}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class StopFlag:
    """Context manager: the first SIGINT or SIGTERM sets :attr:`requested` (the signal's name); a
    second one restores the previous handlers and raises :class:`Signalled` at once."""

    SIGNALS = SIGNALS

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict = {}

    def __call__(self) -> bool:
        return self.requested is not None

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:
            self._restore()
            raise Signalled(signal.Signals(signum).name)
        self.requested = signal.Signals(signum).name

    def __enter__(self) -> StopFlag:
        for sig in self.SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def __exit__(self, *exc) -> None:
        self._restore()

    def check(self, where: str) -> None:
        if self.requested is not None:
            raise Interrupted(self.requested, where)


def call_child(argv: list[str], grace: float = 5.0) -> int:
    """``subprocess.call(argv)``, the child in a process group of its own that is ended whole when
    this process is stopped. The group matters: ``rerun`` is a Python wrapper around the server
    binary, and killing only the wrapper would leave the server listening under PID 1."""
    import os
    import subprocess

    proc = subprocess.Popen(argv, start_new_session=True)
    try:
        return proc.wait()
    except BaseException:
        for sig, wait in ((signal.SIGTERM, grace), (signal.SIGKILL, None)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                proc.wait(timeout=wait)
                break
            except subprocess.TimeoutExpired:
                continue
        raise
