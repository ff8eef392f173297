"""Stopping ``train`` and ``sweep`` cleanly on SIGINT and SIGTERM (docs/security.md).

The first SIGINT or SIGTERM only records the signal: the command stops at its next safe
point (``train``: after the current iteration; ``sweep``: once every running trial has
reported a checkpoint, or after ``STOP_GRACE_S``), saves a checkpoint, marks its MLflow
run(s) KILLED and exits 128 + signal (130, 143) with one line. A second signal stops at
once (``Interrupted`` is raised where the main thread is): no checkpoint, runs still
marked KILLED. A SIGINT that was ignored when the command started (``nohup``, ``cmd &`` in
a non-interactive shell) stays ignored, as the shell asked; SIGTERM still works.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType
from typing import Any

#: How long ``sweep`` waits for its running trials to checkpoint after a stop signal.
STOP_GRACE_S = 120.0


class Interrupted(BaseException):
    """A command stopped by a signal. A BaseException (like KeyboardInterrupt), so that no
    ``except Exception`` on the way up swallows it; ``run_status`` makes ``RunTracker``
    end its run KILLED."""

    run_status = "KILLED"

    def __init__(self, signum: int, message: str = ""):
        super().__init__(signum, message)
        self.signum = signum
        self.message = message

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name


class StopSignals:
    """Context manager: the first SIGINT/SIGTERM sets ``signum``; a second raises
    ``Interrupted``. Restores the previous handlers on exit. Main thread only."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    @property
    def requested(self) -> bool:
        return self.signum is not None

    def _handle(self, signum: int, _frame: FrameType | None) -> None:
        if self.signum is not None:
            raise Interrupted(signum, "stopped at once by a second signal")
        self.signum = signum

    def install(self) -> "StopSignals":
        """(Re-)install the handlers (after Ray's start, which may set its own). Outside the
        main thread (where Python allows no handler) nothing is installed."""
        if threading.current_thread() is not threading.main_thread():
            return self
        for signum in (signal.SIGINT, signal.SIGTERM):
            current = signal.getsignal(signum)
            if signum == signal.SIGINT and current == signal.SIG_IGN:
                continue  # nohup / background job: the shell asked for SIGINT to be ignored
            if signum not in self._previous:
                self._previous[signum] = current
            signal.signal(signum, self._handle)
        return self

    def __enter__(self) -> "StopSignals":
        return self.install()

    def __exit__(self, *exc: object) -> None:
        for signum, previous in self._previous.items():
            signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
        self._previous.clear()

    def raise_if_requested(self, message: str = "") -> None:
        if self.signum is not None:
            raise Interrupted(self.signum, message)
