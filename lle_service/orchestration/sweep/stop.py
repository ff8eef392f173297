"""An interrupted sweep checkpoints its running trials before Tune stops them.

Tune's own interrupt saves the experiment state and kills the trial actors: a trial loses
everything since its last periodic checkpoint. Here the driver's first SIGINT/SIGTERM
(``orchestration.signals.StopSignals``) makes ``_StopRequest`` (a Tune callback, run in the
driver's loop) write the stop request into the sweep's storage (``storage.STOP_FILE``);
every trial checks it before each iteration, reports a checkpoint of its current state
and waits (``trainable``). Once every running trial has reported one (or after
``STOP_GRACE_S``), the callback ends the Tune run through Tune's own interrupt (the
SIGUSR1 handler ``tune.run`` installs): experiment state saved, trials stopped, all
unfinished for ``--resume``.
"""

from __future__ import annotations

import logging
import signal
import time
from typing import Any

from lle_service.orchestration.signals import STOP_GRACE_S
from lle_service.orchestration.sweep.storage import write_stop_request

logger = logging.getLogger(__name__)


def stop_callback(stop: Any, root: str, sweep_id: str) -> Any:
    """A ``tune.Callback`` doing ``_StopRequest``'s work (built here so that importing this
    module does not import Ray Tune)."""
    from ray.tune import Callback

    klass = type("StopRequestCallback", (_StopRequest, Callback), {})
    return klass(stop, root, sweep_id)


class _StopRequest:
    def __init__(self, stop: Any, root: str, sweep_id: str, grace_s: float = STOP_GRACE_S):
        self.stop = stop
        self.root = root
        self.sweep_id = sweep_id
        self.grace_s = grace_s
        self.requested_at: float | None = None
        self.checkpointed: set[str] = set()
        self.interrupted = False

    def on_checkpoint(self, iteration, trials, trial, checkpoint, **info):
        if self.requested_at is not None:
            self.checkpointed.add(trial.trial_id)

    def on_step_end(self, iteration, trials, **info):
        if not self.stop.requested or self.interrupted:
            return
        if self.requested_at is None:
            write_stop_request(self.root, self.sweep_id, signal.Signals(self.stop.signum).name)
            self.requested_at = time.monotonic()
            return
        running = {t.trial_id for t in trials if t.status == "RUNNING"}
        waited = time.monotonic() - self.requested_at
        if running <= self.checkpointed or waited > self.grace_s:
            self._interrupt_tune()

    def _interrupt_tune(self) -> None:
        """Tune's interrupt, as if SIGUSR1 had arrived (``tune.run`` installs that handler
        in every run); its log lines would repeat what our one line says."""
        self.interrupted = True
        handler = signal.getsignal(signal.SIGUSR1)
        if not callable(handler):
            raise RuntimeError("Ray Tune's SIGUSR1 handler is not installed")
        for name in ("ray.tune", "ray.train"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
        handler(signal.SIGUSR1, None)
