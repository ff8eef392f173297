"""``run_sweep``: start or resume a sweep as one Ray Tune experiment (see the package doc)."""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from lle_service.config import (
    ConfigError,
    Sweep,
    sweep_axes,
)
from lle_service.orchestration.sweep.mlflow_status import status_callback
from lle_service.orchestration.sweep.specs import (
    specs_digest,
    trial_dirname,
    trial_experiment,
    trial_name,
    trial_resources,
    trial_specs,
)
from lle_service.orchestration.sweep.storage import (
    clear_stop_request,
    latest_sweep_id,
    new_sweep_id,
    read_sweep_record,
    storage_root,
    write_sweep_record,
)
from lle_service.orchestration.sweep.trainable import sweep_trainable

logger = logging.getLogger(__name__)


@dataclass
class SweepResult:
    sweep_id: str
    experiment_path: str
    tracking_uri: str
    trials: list[dict[str, Any]]

    @property
    def ok(self) -> bool:
        return bool(self.trials) and all(t["status"] == "TERMINATED" for t in self.trials)


def _absolute_tracking_uri(uri: str) -> str:
    """A relative SQLite path made absolute: trials run in their own working folders."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        return prefix + str((Path.cwd() / uri[len(prefix):]).resolve())
    return uri


def run_sweep(
    sweep: Sweep,
    *,
    resume: bool = False,
    sweep_id: str | None = None,
    tracking_uri: str | None = None,
    ray_address: str | None = None,
    storage: str | None = None,
    say: Callable[[str], None] = print,
) -> SweepResult:
    """Run (or, with ``resume``, continue) a sweep with Ray Tune; see the module doc.

    SIGINT / SIGTERM (``orchestration.signals``): every running trial reports a checkpoint
    of its current state (``sweep.stop``), Tune saves the experiment, the sweep's RUNNING
    runs end KILLED and ``Interrupted`` is raised; ``--resume`` continues from there."""
    import re

    from lle_service.orchestration.signals import StopSignals
    from lle_service.orchestration.training import init_ray, open_tracking

    if sweep_id is not None and (not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.=-]{0,254}", sweep_id)
                                 or ".." in sweep_id):
        # It names a folder under the storage root: no separators, no climbing out.
        raise ConfigError([f"--sweep-id {sweep_id[:100]!r}: letters, digits and _ . = - only"])
    specs = trial_specs(sweep)  # validated (ConfigError) before Ray or MLflow start
    digest = specs_digest(specs)
    root = storage_root(storage)
    base_tracking = sweep.base.get("tracking") or {}

    if resume:
        sweep_id = sweep_id or latest_sweep_id(root, sweep.name)
        record = read_sweep_record(root, sweep_id) if sweep_id else None
        if record is None:
            raise ConfigError([f"--resume: no sweep '{sweep.name}' to resume under {root}"
                               + (f" (sweep id {sweep_id})" if sweep_id else "")])
        if record["digest"] != digest:
            raise ConfigError([
                f"--resume: the sweep file's trials differ from those of sweep {sweep_id} "
                "(the grid or base changed); resume with the file it started from, or "
                "start a new sweep without --resume"])
        uri = open_tracking(tracking_uri or record["tracking_uri"], None)
    else:
        sweep_id = sweep_id or new_sweep_id(sweep.name)
        uri = open_tracking(tracking_uri, base_tracking.get("uri"))
    # From here on ``uri`` is public: it goes into the sweep record, Tune's param_space
    # (every trial's params.json and the experiment state) and MLflow tags; the trials get
    # its credentials from the environment they inherit (lle_service.tracking).
    uri = _absolute_tracking_uri(uri)

    # Tune installs its own SIGINT handler in tune.run (overriding an ignored SIGINT);
    # ours (StopSignals) decides, and tells Tune through its SIGUSR1 handler.
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = "1"  # see tune_callbacks
    with StopSignals() as stop:
        init_ray(ray_address)
        stop.install()  # Ray's start may have replaced the handlers
        return _run(sweep, specs, digest, root, sweep_id, uri, resume, stop, say)


def _run(sweep: Sweep, specs: list[dict[str, Any]], digest: str, root: str, sweep_id: str,
         uri: str, resume: bool, stop: Any, say: Callable[[str], None]) -> SweepResult:
    """``run_sweep`` once Ray runs and the stop signals are caught."""
    from mlflow.tracking import MlflowClient
    from ray import tune

    from lle_service.orchestration.sweep.stop import stop_callback
    from lle_service.orchestration.training import report_stale_runs
    from lle_service.tracking import client_uri, ensure_experiment, redact_uri

    tracked = any(s["experiment"]["tracking"]["enabled"] for s in specs)
    if tracked:  # created here, so a local store's artifacts land in *this* cwd
        ensure_experiment(MlflowClient(tracking_uri=client_uri(uri)), sweep.name,
                          description=sweep_description(sweep, len(specs)))
        report_stale_runs(uri, sweep.name, say)
    if not resume:
        write_sweep_record(root, sweep_id, {
            "sweep_id": sweep_id, "name": sweep.name, "digest": digest,
            "tracking_uri": uri, "num_trials": len(specs),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    else:
        clear_stop_request(root, sweep_id)  # the one that interrupted the previous driver
    experiment_path = f"{root.rstrip('/')}/{sweep_id}"
    say(f"sweep {sweep_id}: {len(specs)} trial(s), MLflow experiment '{sweep.name}' at "
        f"{redact_uri(uri)}, Tune experiment {experiment_path}")

    callback = status_callback(uri, sweep.name, sweep_id)
    stopper = stop_callback(stop, root, sweep_id)
    trainable = tune.with_resources(
        sweep_trainable,
        trial_resources(sweep.resources_per_trial.cpus, sweep.resources_per_trial.gpus))
    if resume:
        say(f"resuming sweep {sweep_id} (Tuner.restore): finished trials are kept, the "
            "others continue from their last checkpoints")
        # Callbacks are not part of the saved state; the rest (param space, resources,
        # failure and checkpoint configs) is restored with the experiment.
        tuner = tune.Tuner.restore(
            experiment_path, trainable=trainable, resume_unfinished=True,
            resume_errored=True, restart_errored=False,
        )
        _restore_callbacks(tuner, tune_callbacks(callback, stopper))
    else:
        axes = sweep_axes(sweep)
        # A grid_search per axis: Tune's product of them is exactly the expanded grid
        # (specs), and its progress table gets one column per axis.
        param_space = {path: tune.grid_search(values) for path, values in axes}
        param_space["sweep"] = {
            "sweep_id": sweep_id, "name": sweep.name, "tracking_uri": uri,
            "storage_root": root,  # where a trial looks for the driver's stop request
            # JSON text: one line in Tune's per-trial config printout.
            "base": json.dumps(sweep.base), "axes": [path for path, _ in axes],
            "checkpoint_every": sweep.checkpoint.every_iterations,
            "store_buffer": sweep.checkpoint.store_buffer,
        }
        tuner = tune.Tuner(
            trainable,
            param_space=param_space,
            tune_config=tune.TuneConfig(
                max_concurrent_trials=sweep.max_concurrent_trials,
                trial_name_creator=trial_name,
                trial_dirname_creator=trial_dirname,
            ),
            run_config=tune.RunConfig(
                name=sweep_id,
                storage_path=root,
                failure_config=tune.FailureConfig(max_failures=sweep.max_failures),
                checkpoint_config=tune.CheckpointConfig(
                    num_to_keep=sweep.checkpoint.num_to_keep),
                callbacks=tune_callbacks(callback, stopper),
                verbose=1,  # the status table; no per-trial config/result dumps
            ),
        )
    grid = tuner.fit()
    if stop.requested:
        killed = _mark_killed(client_uri(uri), sweep.name, sweep_id, stop.signum)
        stop.raise_if_requested(
            f"after {len(stopper.checkpointed)} running trial(s) saved a checkpoint; "
            f"{killed} MLflow run(s) marked KILLED")

    trials = []
    for result in grid:
        metrics = result.metrics or {}
        label = trial_experiment(result.config)[0] if result.config else None
        trial_id = metrics.get("trial_id")
        status = callback.statuses.get(trial_id) or ("ERROR" if result.error else "TERMINATED")
        trials.append({
            "trial": label, "trial_id": trial_id, "status": status,
            "mlflow_run_id": metrics.get("mlflow_run_id"),
            "env_steps": metrics.get("timesteps_total"),
            "train_return": _finite(metrics.get("episode_reward_mean")),
            "eval_return": _finite(metrics.get("eval_return")),
            "error": _error_line(result.error) if result.error else None,
        })
    return SweepResult(sweep_id=sweep_id, experiment_path=experiment_path,
                       tracking_uri=redact_uri(uri), trials=trials)


def _error_line(error: BaseException) -> str:
    """The line that says what went wrong: Ray wraps a trial's exception in a RayTaskError
    whose first line is the actor's address and whose last is the original ``Type: msg``."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return (lines[-1] if lines else type(error).__name__)[:500]


def _mark_killed(uri: str, experiment: str, sweep_id: str, signum: int) -> int:
    """End the sweep's RUNNING MLflow runs KILLED (an interrupted sweep); returns how many.
    Tune's own end-of-experiment callback sees the stopped trials as TERMINATED."""
    import signal

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)  # uri: client_uri(public URI)
    found = client.get_experiment_by_name(experiment)
    if found is None:
        return 0
    runs = client.search_runs(
        [found.experiment_id],
        filter_string=f"attributes.status = 'RUNNING' and tags.sweep_id = '{sweep_id}'")
    for run in runs:
        client.set_tag(run.info.run_id, "lle_service.stopped_by", signal.Signals(signum).name)
        client.set_terminated(run.info.run_id, status="KILLED")
    return len(runs)


def _finite(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return round(value, 2) if math.isfinite(value) else None


def sweep_description(sweep: Sweep, num_trials: int) -> str:
    """The MLflow experiment description of a sweep: what it varies, over which base."""
    axes = ", ".join(f"{path} ({len(values)})" for path, values in sweep_axes(sweep)) or "none"
    env = sweep.base.get("env")
    env = env.get("name") if isinstance(env, dict) else env
    return (f"lle-service sweep '{sweep.name}': {num_trials} trial(s), one run each, tagged "
            f"sweep_id, trial_id, env, method, seed. Grid axes: {axes}. Base env: "
            f"{env or 'set by the grid'}; base method: {sweep.base.get('method', 'set by the grid')}. "
            "Compare with Group by -> method (chart view), or `lle-service report "
            f"--experiment {sweep.name}`.")


def tune_callbacks(*ours: Any) -> list[Any]:
    """Our callbacks (MLflow status, stop request) plus Tune's JSON and CSV result loggers, without its
    TensorBoard logger: the driver then prints no "visualize with TensorBoard" hint for a
    TensorBoard that is not installed (MLflow is where runs are compared). Tune adds its
    loggers itself unless TUNE_DISABLE_AUTO_CALLBACK_LOGGERS is set (run_sweep sets it)."""
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback

    return [*ours, JsonLoggerCallback(), CSVLoggerCallback()]


def _restore_callbacks(tuner: Any, callbacks: list[Any]) -> None:
    """``Tuner.restore`` keeps the saved RunConfig, whose callbacks are not restored
    (they are dropped on save); put ours back."""
    internal = getattr(tuner, "_local_tuner", None)
    run_config = getattr(internal, "_run_config", None) if internal else None
    if run_config is None:
        raise RuntimeError("cannot re-attach sweep callbacks to the restored Tuner")
    run_config.callbacks = list(callbacks)
