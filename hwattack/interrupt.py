"""Graceful stops: SIGINT / SIGTERM become a flag that long loops poll between env steps."""

from __future__ import annotations

import signal


class Interrupted(Exception):
    """Raised by the training schedule or the evaluation when a stop was requested."""

    def __init__(self, signal_name: str, where: str):
        super().__init__(f"{signal_name} during {where}")
        self.signal_name = signal_name
        self.where = where


class StopFlag:
    """Context manager: the first SIGINT or SIGTERM sets :attr:`requested` (the signal's name); a
    second one restores the default handlers and interrupts at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested: str | None = None
        self._previous: dict = {}

    def __call__(self) -> bool:
        return self.requested is not None

    def _handle(self, signum, frame) -> None:
        if self.requested is not None:
            self._restore()
            raise KeyboardInterrupt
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
