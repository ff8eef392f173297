"""Driver-side MLflow bookkeeping of a sweep (FAILED, retries, KILLED, early stopped), as a
Tune callback.

How a sweep's run ends: FINISHED (trained to its stop.env_steps or time budget); FAILED (no
retries left; tag ``error``); KILLED with ``lle_service.stopped_by = SIGINT|SIGTERM`` (the
sweep was interrupted: ``--resume`` continues it); KILLED with ``lle_service.end_reason =
early_stopped`` (its scheduler stopped it: ``lle_service.early_stopped_by`` names the
scheduler, ``lle_service.stopped_at_env_steps`` where; a resume never continues it)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Callable

logger = logging.getLogger(__name__)

_RUNNING_STATUSES = ("RUNNING", "SCHEDULED")
#: The tag and value of a run its scheduler stopped.
END_REASON_TAG = "lle_service.end_reason"
EARLY_STOPPED = "early_stopped"


def _last_error_line(trial: Any) -> str | None:
    """The last line of Tune's error file of a trial (the exception), if readable."""
    try:
        lines = [ln for ln in Path(trial.error_file).read_text().splitlines() if ln.strip()]
        return lines[-1][:5000] if lines else None
    except (OSError, TypeError):
        return None


def _client(uri: str) -> Any:
    """An MLflow client for the sweep's public URI (credentials from the environment:
    ``lle_service.tracking``)."""
    from mlflow.tracking import MlflowClient

    from lle_service.tracking import client_uri

    return MlflowClient(tracking_uri=client_uri(uri))


def status_callback(tracking_uri: str, experiment: str, sweep_id: str,
                    scheduler: str | None = None) -> Any:
    """A ``tune.Callback`` doing ``_MlflowStatus``'s bookkeeping (built here so that
    importing this module does not import Ray Tune); ``scheduler``: the sweep's early
    stopping (asha, median) or None."""
    from ray.tune import Callback

    klass = type("MlflowStatusCallback", (_MlflowStatus, Callback), {})
    return klass(tracking_uri, experiment, sweep_id, scheduler)


class _MlflowStatus:
    """Driver-side MLflow bookkeeping Tune knows and a trial cannot: a trial failing with
    no retries left (FAILED), retries (tag), and an interrupted sweep (KILLED)."""

    def __init__(self, tracking_uri: str, experiment: str, sweep_id: str,
                 scheduler: str | None = None):
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.sweep_id = sweep_id
        self.scheduler = scheduler
        self.statuses: dict[str, str] = {}
        self.early_stopped: set[str] = set()

    def _runs(self, trial: Any) -> list[Any]:
        client = _client(self.tracking_uri)
        found = client.get_experiment_by_name(self.experiment)
        if found is None:
            return []
        return client.search_runs(
            [found.experiment_id],
            filter_string=f"tags.sweep_id = '{self.sweep_id}' and "
                          f"tags.trial_id = '{trial.trial_id}'")

    def _safely(self, what: str, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception as err:  # noqa: BLE001 - bookkeeping must not stop the sweep
            logger.warning("MLflow bookkeeping (%s) failed: %s", what, err)

    def on_trial_recover(self, iteration, trials, trial, **info):
        def tag():
            client = _client(self.tracking_uri)
            for run in self._runs(trial):
                client.set_tag(run.info.run_id, "tune.num_failures", str(trial.num_failures))
        self._safely("recover", tag)

    def on_trial_error(self, iteration, trials, trial, **info):
        def fail():
            client = _client(self.tracking_uri)
            error = _last_error_line(trial)
            for run in self._runs(trial):
                client.set_tag(run.info.run_id, "tune.num_failures", str(trial.num_failures))
                if error:
                    client.set_tag(run.info.run_id, "error", error)
                client.set_terminated(run.info.run_id, status="FAILED")
        self.statuses[trial.trial_id] = "ERROR"
        self._safely("error", fail)

    def on_trial_complete(self, iteration, trials, trial, **info):
        last = trial.last_result or {}
        # A trial only ends before its budget when Tune stopped it: its scheduler. (A
        # sweep's interrupt ends the Tune run instead; its trials never complete.)
        early = self.scheduler is not None and last.get("done_training") is False
        steps = last.get("timesteps_total")

        def finish():
            client = _client(self.tracking_uri)
            for run in self._runs(trial):
                if early:
                    client.set_tag(run.info.run_id, END_REASON_TAG, EARLY_STOPPED)
                    client.set_tag(run.info.run_id, "lle_service.early_stopped_by",
                                   self.scheduler)
                    client.set_tag(run.info.run_id, "lle_service.stopped_at_env_steps",
                                   str(steps))
                    client.set_terminated(run.info.run_id, status="KILLED")
                elif run.info.status in _RUNNING_STATUSES:
                    if steps is not None and "final_env_steps" not in run.data.tags:
                        client.set_tag(run.info.run_id, "final_env_steps", str(steps))
                    client.set_terminated(run.info.run_id, status="FINISHED")
        self.statuses[trial.trial_id] = "TERMINATED"
        if early:
            self.early_stopped.add(trial.trial_id)
        self._safely("complete", finish)

    def on_experiment_end(self, trials, **info):
        def kill():
            client = _client(self.tracking_uri)
            for trial in trials:
                if trial.status in ("TERMINATED", "ERROR"):
                    continue
                for run in self._runs(trial):
                    if run.info.status in _RUNNING_STATUSES:
                        client.set_terminated(run.info.run_id, status="KILLED")
        for trial in trials:
            self.statuses[trial.trial_id] = trial.status
        self._safely("experiment end", kill)
