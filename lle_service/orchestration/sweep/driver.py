"""``run_sweep``: start or resume a sweep as one Ray Tune experiment (see the package doc)."""

from __future__ import annotations

import functools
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
from lle_service.config.sweep import trial_axes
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
    #: The MLflow UI page of the sweep's experiment on its runs table (None: untracked).
    mlflow_ui: str | None = None

    @property
    def ok(self) -> bool:
        return bool(self.trials) and all(t["status"] == "TERMINATED" for t in self.trials)


def _absolute_tracking_uri(uri: str) -> str:
    """A relative SQLite path made absolute: trials run in their own working folders."""
    prefix = "sqlite:///"
    if uri.startswith(prefix) and not uri.startswith(prefix + "/"):
        return prefix + str((Path.cwd() / uri[len(prefix):]).resolve())
    return uri


def _check_method_code(sweep: Sweep) -> None:
    """Import the loss (and fusion) code of the sweep's methods that name any, once per
    method, so an installed method whose code is missing or broken is one line here
    (ConfigError) instead of a failing trial on every retry."""
    from lle_service.config import get_method

    first = {e.method: e for e in sweep.expand()}
    with_code = [e for m, e in first.items() if get_method(m).loss]
    if with_code:
        from lle_service.builder import check_method_code

        for experiment in with_code:
            check_method_code(experiment)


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
    _check_method_code(sweep)
    digest = specs_digest(specs, sweep)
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
                "(the grid, base, search or scheduler changed); resume with the file it "
                "started from, or "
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
    # A searcher's or scheduler's metric is in a trial's result only when it was just
    # evaluated (trainable._tune_result); Tune's strict check wants it in every result.
    os.environ["TUNE_DISABLE_STRICT_METRIC_CHECKING"] = "1"
    # Tune's default output engine ignores RunConfig.progress_reporter; the legacy one
    # prints ours (sweep.progress: the trial table, and no per-trial boxes).
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    with StopSignals() as stop:
        init_ray(ray_address)
        stop.install()  # Ray's start may have replaced the handlers
        return _run(sweep, specs, digest, root, sweep_id, uri, resume, stop, say)


def _run(sweep: Sweep, specs: list[dict[str, Any]], digest: str, root: str, sweep_id: str,
         uri: str, resume: bool, stop: Any, say: Callable[[str], None]) -> SweepResult:
    """``run_sweep`` once Ray runs and the stop signals are caught."""
    from mlflow.tracking import MlflowClient
    from ray import tune

    from lle_service.orchestration.sweep.progress import trial_table_reporter
    from lle_service.orchestration.sweep.search import (
        reported_metrics,
        search_meta,
        tune_search,
    )
    from lle_service.orchestration.sweep.stop import stop_callback
    from lle_service.orchestration.training import report_stale_runs
    from lle_service.tracking import client_uri, ensure_experiment, redact_uri, runs_table_url

    tracked = any(s["experiment"]["tracking"]["enabled"] for s in specs)
    mlflow_ui = None
    if tracked:  # created here, so a local store's artifacts land in *this* cwd
        experiment_id = ensure_experiment(MlflowClient(tracking_uri=client_uri(uri)),
                                          sweep.name,
                                          description=sweep_description(sweep,
                                                                        sweep.num_trials))
        report_stale_runs(uri, sweep.name, say)
        mlflow_ui = runs_table_url(uri, experiment_id)
    if not resume:
        write_sweep_record(root, sweep_id, {
            "sweep_id": sweep_id, "name": sweep.name, "digest": digest,
            "tracking_uri": uri, "num_trials": sweep.num_trials,
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    else:
        clear_stop_request(root, sweep_id)  # the one that interrupted the previous driver
    experiment_path = f"{root.rstrip('/')}/{sweep_id}"
    say(f"sweep {sweep_id}: {sweep.num_trials} trial(s), MLflow experiment '{sweep.name}' at "
        f"{redact_uri(uri)}, Tune experiment {experiment_path}")

    callback = status_callback(uri, sweep.name, sweep_id,
                               scheduler=sweep.scheduler.type if sweep.scheduler else None)
    stopper = stop_callback(stop, root, sweep_id)
    reporter = trial_table_reporter()
    axes = trial_axes(sweep)
    # The sweep's metadata reaches the trials through tune.with_parameters (the object
    # store), not the param space: each trial's params.json then holds the grid point
    # alone (readable), and a resumed sweep rebuilds the same
    # metadata from its record and file.
    meta = {
        "sweep_id": sweep_id, "name": sweep.name, "tracking_uri": uri,
        "storage_root": root,  # where a trial looks for the driver's stop request
        "base": json.dumps(sweep.base), "axes": [path for path, _ in axes],
        "method_options": sweep.method_options,
        "checkpoint_every": sweep.checkpoint.every_iterations,
        "store_buffer": sweep.checkpoint.store_buffer,
        # Sampled paths and how they were drawn (run tags), and the metrics the
        # searcher and the scheduler read from the trials' results.
        "search": search_meta(sweep),
        "scheduler": {"type": sweep.scheduler.type} if sweep.scheduler else None,
        "metrics": reported_metrics(sweep),
    }
    trainable = tune.with_resources(
        tune.with_parameters(sweep_trainable, sweep=meta),
        trial_resources(sweep.resources_per_trial.cpus, sweep.resources_per_trial.gpus, meta))
    if resume:
        say(f"resuming sweep {sweep_id} (Tuner.restore): finished trials are kept, the "
            "others continue from their last checkpoints")
        # Callbacks are not part of the saved state; the rest (param space, resources,
        # failure and checkpoint configs) is restored with the experiment.
        tuner = tune.Tuner.restore(
            experiment_path, trainable=trainable, resume_unfinished=True,
            resume_errored=True, restart_errored=False,
        )
        _restore_callbacks(tuner, tune_callbacks(callback, stopper), reporter)
    else:
        # A grid_search per axis: Tune's product of them is exactly the expanded grid
        # (specs); a search adds its domains (random) or makes every config (optuna).
        setup = tune_search(sweep, axes)
        tuner = tune.Tuner(
            trainable,
            param_space=setup.param_space,
            tune_config=tune.TuneConfig(
                max_concurrent_trials=setup.max_concurrent_trials,
                search_alg=setup.search_alg,
                scheduler=setup.scheduler,
                num_samples=setup.num_samples,
                trial_name_creator=functools.partial(trial_name, sweep=meta),
                trial_dirname_creator=functools.partial(trial_dirname, sweep=meta),
            ),
            run_config=tune.RunConfig(
                name=sweep_id,
                storage_path=root,
                failure_config=tune.FailureConfig(max_failures=sweep.max_failures),
                checkpoint_config=tune.CheckpointConfig(
                    num_to_keep=sweep.checkpoint.num_to_keep),
                callbacks=tune_callbacks(callback, stopper),
                progress_reporter=reporter,
                verbose=1,  # the legacy engine's status reports only: our table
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
        label = trial_experiment(result.config, meta)[0] if result.config else None
        trial_id = metrics.get("trial_id")
        status = callback.statuses.get(trial_id) or ("ERROR" if result.error else "TERMINATED")
        trials.append({
            "trial": label, "trial_id": trial_id, "status": status,
            # A batched trial (seeds_per_trial > 1) has a run per seed.
            **({"mlflow_run_ids": metrics["mlflow_run_ids"].split(",")}
               if metrics.get("mlflow_run_ids") else
               {"mlflow_run_id": metrics.get("mlflow_run_id")}),
            "env_steps": metrics.get("timesteps_total"),
            "train_return": _finite(metrics.get("episode_reward_mean")),
            "eval_return": _finite(metrics.get("eval_return")),
            "error": _error_line(result.error) if result.error else None,
            "early_stopped": trial_id in callback.early_stopped,
        })
    return SweepResult(sweep_id=sweep_id, experiment_path=experiment_path,
                       tracking_uri=redact_uri(uri), trials=trials, mlflow_ui=mlflow_ui)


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
    if sweep.search:
        axes += (f"; {sweep.search.num_samples} {sweep.search.algorithm} sample(s) of "
                 f"{', '.join(sweep.search.space)} (tags sampled.<path>, search.config_id)")
    if sweep.scheduler:
        axes += f"; early stopping: {sweep.scheduler.type}"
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


def _restore_callbacks(tuner: Any, callbacks: list[Any], reporter: Any) -> None:
    """``Tuner.restore`` keeps the saved RunConfig, whose callbacks are not restored
    (they are dropped on save); put ours back, and our progress reporter (the restored
    RunConfig holds the saving driver's, or none: a sweep started before there was one)."""
    internal = getattr(tuner, "_local_tuner", None)
    run_config = getattr(internal, "_run_config", None) if internal else None
    if run_config is None:
        raise RuntimeError("cannot re-attach sweep callbacks to the restored Tuner")
    run_config.callbacks = list(callbacks)
    run_config.progress_reporter = reporter
