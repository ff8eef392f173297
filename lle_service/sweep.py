"""``lle-service sweep``: a sweep file as one Ray Tune experiment.

One Tune trial per grid point (``tune.grid_search`` over the expanded, validated
experiments), each trial one MLflow run in the MLflow experiment named after the sweep,
tagged ``sweep_id``, ``trial_id``, ``env``, ``method``, ``seed`` (and ``protocol``).

Fault tolerance
    Each trial runs the training loop of ``lle_service.training`` inside a function
    trainable and reports one Tune result per iteration; every
    ``checkpoint.every_iterations`` iterations and after the last one it also reports a
    checkpoint: RLlib's ``Algorithm.save_to_path`` (module, optimizers, counters, metrics;
    the replay buffer only with ``checkpoint.store_buffer``) plus the loop state and the
    trial's MLflow run id (``trial_state.json``). ``FailureConfig(max_failures)`` restarts
    a failed trial from its last checkpoint; the restored trial re-opens the same MLflow run
    and does not log again the env steps that run already holds (MLflow cannot delete
    metric points), so each metric stays one strictly increasing series. A trial that
    fails for good is marked FAILED in MLflow by the driver (``_MlflowStatus``).

Resume
    The Tune experiment lives in ``STORAGE/<sweep id>`` (sweep id = ``<name>-<date>-<time>``).
    ``lle-service sweep FILE --resume`` restores the newest sweep of that name there with
    ``Tuner.restore`` (a new ``Tuner`` would start over): finished trials stay finished,
    unfinished and errored ones continue from their last checkpoint in their own MLflow
    runs. Runs of trials interrupted by Ctrl-C are marked KILLED and RUNNING again on
    resume; a driver killed outright leaves them RUNNING until the resume finishes them.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import logging
import math
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from lle_service.config import (
    VARIANTS_AXIS,
    ConfigError,
    Experiment,
    Sweep,
    apply_grid_point,
    load_config,
    sweep_axes,
)

logger = logging.getLogger(__name__)

#: Files a trial's Tune checkpoint holds next to RLlib's.
TRIAL_STATE_FILE = "trial_state.json"
#: What the driver records about a sweep in its Tune experiment folder.
SWEEP_FILE = "lle_sweep.json"
DEFAULT_STORAGE = "ray_results"
_RUNNING_STATUSES = ("RUNNING", "SCHEDULED")


# --------------------------------------------------------------------------------------
# Expanding a sweep into trial specs
# --------------------------------------------------------------------------------------


def point_label(experiment: Experiment, point: dict[str, Any]) -> str:
    """The run name ``env-method-s<seed>`` plus ``path=value`` of the hyperparameter axes
    (and of each override of a ``variants`` value)."""
    label = experiment.run_name
    for path, value in point.items():
        if path in ("env", "method", "seed"):
            continue
        items = value.items() if path == VARIANTS_AXIS else [(path, value)]
        label += "".join(f"-{p}={v}" for p, v in items)
    return label


def point_experiment(name: str, base: dict[str, Any], point: dict[str, Any]
                     ) -> tuple[str, Experiment]:
    """The experiment of one grid point (``point``: axis -> value) and its label; it is
    tracked in the MLflow experiment ``name`` (the sweep's), named by the label."""
    experiment = Experiment.model_validate(apply_grid_point(base, point))
    label = point_label(experiment, point)
    tracking = experiment.tracking.model_copy(
        update={"experiment": name, "run_name": experiment.tracking.run_name or label})
    return label, experiment.model_copy(update={"tracking": tracking})


def trial_specs(sweep: Sweep) -> list[dict[str, Any]]:
    """Every grid point as ``{"label", "point", "experiment"}`` (experiment as JSON data);
    the file must have passed ``Sweep.expand`` (which reports every error at once)."""
    axes = sweep_axes(sweep)
    specs = []
    for combo in itertools.product(*(values for _, values in axes)):
        point = {path: value for (path, _), value in zip(axes, combo)}
        label, experiment = point_experiment(sweep.name, sweep.base, point)
        specs.append({"label": label, "point": point,
                      "experiment": experiment.model_dump(mode="json")})
    return specs


def _specs_digest(specs: list[dict[str, Any]]) -> str:
    return hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest()[:16]


def trial_experiment(config: dict[str, Any]) -> tuple[str, Experiment]:
    """A Tune trial's experiment and label, from its config: the grid point (one key per
    axis, so Tune's progress table has a column per axis) on the sweep's base."""
    sweep = config["sweep"]
    point = {path: config[path] for path in sweep["axes"]}
    return point_experiment(sweep["name"], json.loads(sweep["base"]), point)


def trial_resources(cpus: float, gpus: float) -> Callable[[dict[str, Any]], Any]:
    """A trial's placement group: the trial process (cpus, gpus) plus one 1-CPU bundle per
    remote env runner (RLlib's env runners ask for ``num_cpus_per_env_runner=1``; Tune's
    placement group captures them)."""

    def resources(config: dict[str, Any]):
        from ray.tune import PlacementGroupFactory

        head = {"CPU": cpus}
        if gpus:
            head["GPU"] = gpus
        runners = trial_experiment(config)[1].sac.num_env_runners
        return PlacementGroupFactory([head] + [{"CPU": 1.0}] * runners)

    return resources


# --------------------------------------------------------------------------------------
# The trainable (runs in a Tune trial process)
# --------------------------------------------------------------------------------------


def _trial_run(tracking_uri: str, sweep_id: str, trial_id: str, experiment: Experiment,
               run_id: str | None):
    """The trial's MLflow run: the one its checkpoint names, else one already tagged with
    this trial (a retry before the first checkpoint), else a new one."""
    from mlflow.tracking import MlflowClient

    from lle_service.tracking import RunTracker
    from lle_service.training import run_params, run_tags

    if run_id is None:
        client = MlflowClient(tracking_uri=tracking_uri)
        found = client.get_experiment_by_name(experiment.tracking.experiment)
        if found is not None:
            runs = client.search_runs(
                [found.experiment_id],
                filter_string=f"tags.sweep_id = '{sweep_id}' and tags.trial_id = '{trial_id}'",
                max_results=1,
            )
            run_id = runs[0].info.run_id if runs else None
    if run_id is not None:
        return RunTracker.attach(uri=tracking_uri, run_id=run_id)
    return RunTracker(
        uri=tracking_uri,
        experiment=experiment.tracking.experiment,
        run_name=experiment.run_name,
        params=run_params(experiment),
        tags={**run_tags(experiment, tracking_uri), "sweep_id": sweep_id, "trial_id": trial_id},
        resolved_yaml=experiment.resolved_yaml(),
    )


def _tune_result(row: dict[str, float], loop: Any, run_id: str | None) -> dict[str, Any]:
    """What Tune shows and stores per iteration: a summary (MLflow has every metric). The
    keys are the progress table's columns: Tune shows ``episode_reward_mean`` as 'reward'
    and ``timesteps_total`` as 'ts', then the first numeric keys."""
    nan = float("nan")
    result: dict[str, Any] = {
        "episode_reward_mean": row.get("train/episode_return_mean", nan),
        "timesteps_total": int(row["env_steps"]),
        "eval_return": loop.state.eval_metrics.get("eval/episode_return_mean", nan),
        "updates": int(row["updates"]),
        "env_steps_per_s": round(float(row.get("perf/env_steps_per_s", 0.0)), 1),
        "critic_loss": row.get("learner/critic_loss", nan),
        "done_training": loop.done,
    }
    if run_id:
        result["mlflow_run_id"] = run_id
    return result


def describe_error(err: BaseException) -> str:
    """``Type: message`` of an error and the errors it wraps (RLlib re-raises env errors
    as bare RuntimeErrors), innermost last, at most 5,000 characters."""
    parts, seen = [], set()
    while err is not None and id(err) not in seen:
        seen.add(id(err))
        text = str(err).strip()
        parts.append(f"{type(err).__name__}: {text}" if text else type(err).__name__)
        err = err.__cause__ or err.__context__
    return " <- ".join(parts)[:5000]


def sweep_trainable(config: dict[str, Any]) -> None:
    """One trial: train the grid point of ``config``, restoring from the trial's
    Tune checkpoint if there is one, and report results and checkpoints to Tune."""
    import torch
    from ray import tune

    from lle_service.builder import build_algorithm_config, seed_everything
    from lle_service.checkpoints import write_checkpoint_metadata
    from lle_service.tracking import redact_uri
    from lle_service.training import LoopState, TrainingLoop

    meta = config["sweep"]
    _label, experiment = trial_experiment(config)
    trial_id = tune.get_context().get_trial_id()
    torch.set_num_threads(experiment.sac.torch_threads)
    seed_everything(experiment.seed)
    algo_config = build_algorithm_config(experiment)
    algo_config.training(store_buffer_in_checkpoints=bool(meta["store_buffer"]))

    checkpoint = tune.get_checkpoint()
    algo = algo_config.build_algo()
    tracker = None
    try:
        state, run_id, restores = LoopState(), None, 0
        if checkpoint is not None:
            with checkpoint.as_directory() as path:
                saved = json.loads((Path(path) / TRIAL_STATE_FILE).read_text())
                algo.restore_from_path(path)
            state, run_id = LoopState.from_dict(saved["loop"]), saved["run_id"]
            restores = int(saved.get("restores", 0)) + 1
        if experiment.tracking.enabled:
            tracker = _trial_run(meta["tracking_uri"], meta["sweep_id"], trial_id,
                                 experiment, run_id)
            run_id = tracker.run_id
            tracker.set_tags({"tune.trial_name": tune.get_context().get_trial_name()})
            if checkpoint is not None:
                tracker.set_tags({"tune.num_restores": restores,
                                  "tune.restored_from_env_steps": state.steps})
        log_after = tracker.max_logged_step() if tracker else -1
        loop = TrainingLoop(experiment, algo, tracker=tracker, state=state,
                            log_after_step=log_after)
        every = int(meta["checkpoint_every"])

        def report(row: dict[str, float], with_checkpoint: bool) -> None:
            result = _tune_result(row, loop, run_id)
            if not with_checkpoint:
                tune.report(result)
                return
            with tempfile.TemporaryDirectory(prefix="lle-ckpt-") as tmp:
                algo.save_to_path(tmp)
                write_checkpoint_metadata(
                    Path(tmp), experiment, run_id=run_id,
                    tracking_uri=redact_uri(meta["tracking_uri"]) if tracker else None)
                (Path(tmp) / TRIAL_STATE_FILE).write_text(json.dumps(
                    {"loop": loop.state.to_dict(), "run_id": run_id, "restores": restores,
                     "trial_id": trial_id, "sweep_id": meta["sweep_id"]}, indent=2))
                if loop.done and tracker and experiment.tracking.log_checkpoint:
                    tracker.log_artifacts(tmp, "checkpoint")
                tune.report(result, checkpoint=tune.Checkpoint.from_directory(tmp))

        rows = 0
        for row in loop.iterations():
            rows += 1
            report(row, loop.done or loop.state.iterations % every == 0)
        if rows == 0:  # restored from the final checkpoint: nothing left to train
            report({"env_steps": loop.state.steps, "updates": loop.state.updates,
                    "perf/env_steps_per_s": 0.0, **loop.state.eval_metrics}, True)
        if tracker:
            tracker.set_tags({"final_env_steps": loop.state.steps})
            tracker.set_status("FINISHED")
    except BaseException as err:
        # Not FAILED yet: Tune may retry the trial from its checkpoint. The driver marks
        # the run FAILED once the trial has no retries left (_MlflowStatus).
        if tracker:
            try:
                tracker.set_tags({"tune.last_error": describe_error(err)})
            except Exception:  # noqa: BLE001 - the original error matters more
                pass
        raise
    finally:
        algo.stop()


# --------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------


def _trial_name(trial: Any) -> str:
    return trial_experiment(trial.config)[0]


def _trial_dirname(trial: Any) -> str:
    label = re.sub(r"[^A-Za-z0-9_.=-]", "_", _trial_name(trial))
    return f"{label[:100]}_{trial.trial_id}"


def _last_error_line(trial: Any) -> str | None:
    """The last line of Tune's error file of a trial (the exception), if readable."""
    try:
        lines = [ln for ln in Path(trial.error_file).read_text().splitlines() if ln.strip()]
        return lines[-1][:5000] if lines else None
    except (OSError, TypeError):
        return None


def _status_callback(tracking_uri: str, experiment: str, sweep_id: str) -> Any:
    """A ``tune.Callback`` doing ``_MlflowStatus``'s bookkeeping (built here so that
    importing this module does not import Ray Tune)."""
    from ray.tune import Callback

    klass = type("MlflowStatusCallback", (_MlflowStatus, Callback), {})
    return klass(tracking_uri, experiment, sweep_id)


class _MlflowStatus:
    """Driver-side MLflow bookkeeping Tune knows and a trial cannot: a trial failing with
    no retries left (FAILED), retries (tag), and an interrupted sweep (KILLED)."""

    def __init__(self, tracking_uri: str, experiment: str, sweep_id: str):
        self.tracking_uri = tracking_uri
        self.experiment = experiment
        self.sweep_id = sweep_id
        self.statuses: dict[str, str] = {}

    def _runs(self, trial: Any) -> list[Any]:
        from mlflow.tracking import MlflowClient

        client = MlflowClient(tracking_uri=self.tracking_uri)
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
            from mlflow.tracking import MlflowClient

            client = MlflowClient(tracking_uri=self.tracking_uri)
            for run in self._runs(trial):
                client.set_tag(run.info.run_id, "tune.num_failures", str(trial.num_failures))
        self._safely("recover", tag)

    def on_trial_error(self, iteration, trials, trial, **info):
        def fail():
            from mlflow.tracking import MlflowClient

            client = MlflowClient(tracking_uri=self.tracking_uri)
            error = _last_error_line(trial)
            for run in self._runs(trial):
                client.set_tag(run.info.run_id, "tune.num_failures", str(trial.num_failures))
                if error:
                    client.set_tag(run.info.run_id, "error", error)
                client.set_terminated(run.info.run_id, status="FAILED")
        self.statuses[trial.trial_id] = "ERROR"
        self._safely("error", fail)

    def on_trial_complete(self, iteration, trials, trial, **info):
        def finish():
            from mlflow.tracking import MlflowClient

            client = MlflowClient(tracking_uri=self.tracking_uri)
            for run in self._runs(trial):
                if run.info.status in _RUNNING_STATUSES:
                    client.set_terminated(run.info.run_id, status="FINISHED")
        self.statuses[trial.trial_id] = "TERMINATED"
        self._safely("complete", finish)

    def on_experiment_end(self, trials, **info):
        def kill():
            from mlflow.tracking import MlflowClient

            client = MlflowClient(tracking_uri=self.tracking_uri)
            for trial in trials:
                if trial.status in ("TERMINATED", "ERROR"):
                    continue
                for run in self._runs(trial):
                    if run.info.status in _RUNNING_STATUSES:
                        client.set_terminated(run.info.run_id, status="KILLED")
        for trial in trials:
            self.statuses[trial.trial_id] = trial.status
        self._safely("experiment end", kill)


@dataclass
class SweepResult:
    sweep_id: str
    experiment_path: str
    tracking_uri: str
    trials: list[dict[str, Any]]

    @property
    def ok(self) -> bool:
        return bool(self.trials) and all(t["status"] == "TERMINATED" for t in self.trials)


def _is_uri(path: str) -> bool:
    return "://" in path


def _storage_root(storage: str | None) -> str:
    storage = storage or os.environ.get("LLE_SERVICE_STORAGE") or DEFAULT_STORAGE
    return storage if _is_uri(storage) else str(Path(storage).expanduser().resolve())


def _fs(root: str):
    import pyarrow.fs

    if _is_uri(root):
        return pyarrow.fs.FileSystem.from_uri(root)
    return pyarrow.fs.LocalFileSystem(), root


def _read_sweep_record(root: str, sweep_id: str) -> dict[str, Any] | None:
    import pyarrow.fs

    fs, base = _fs(root)
    path = f"{base.rstrip('/')}/{sweep_id}/{SWEEP_FILE}"
    if fs.get_file_info(path).type == pyarrow.fs.FileType.NotFound:
        return None
    with fs.open_input_stream(path) as f:
        return json.loads(f.read().decode())


def _write_sweep_record(root: str, sweep_id: str, record: dict[str, Any]) -> None:
    fs, base = _fs(root)
    folder = f"{base.rstrip('/')}/{sweep_id}"
    fs.create_dir(folder, recursive=True)
    with fs.open_output_stream(f"{folder}/{SWEEP_FILE}") as f:
        f.write(json.dumps(record, indent=2).encode())


def latest_sweep_id(root: str, name: str) -> str | None:
    """The newest sweep id of sweep ``name`` under the storage root (ids sort by time)."""
    import pyarrow.fs

    fs, base = _fs(root)
    try:
        infos = fs.get_file_info(pyarrow.fs.FileSelector(base, allow_not_found=True))
    except (FileNotFoundError, OSError):
        return None
    ids = sorted(
        info.base_name for info in infos
        if info.type == pyarrow.fs.FileType.Directory and info.base_name.startswith(f"{name}-")
        and _read_sweep_record(root, info.base_name) is not None
    )
    return ids[-1] if ids else None


def new_sweep_id(name: str) -> str:
    return f"{name}-{time.strftime('%Y%m%d-%H%M%S')}-{os.urandom(2).hex()}"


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
    """Run (or, with ``resume``, continue) a sweep with Ray Tune; see the module doc."""
    from lle_service.tracking import ensure_experiment, redact_uri, resolve_tracking_uri
    from lle_service.training import init_ray

    specs = trial_specs(sweep)  # validated (ConfigError) before Ray or MLflow start
    digest = _specs_digest(specs)
    root = _storage_root(storage)
    base_tracking = sweep.base.get("tracking") or {}

    if resume:
        sweep_id = sweep_id or latest_sweep_id(root, sweep.name)
        record = _read_sweep_record(root, sweep_id) if sweep_id else None
        if record is None:
            raise ConfigError([f"--resume: no sweep '{sweep.name}' to resume under {root}"
                               + (f" (sweep id {sweep_id})" if sweep_id else "")])
        if record["digest"] != digest:
            raise ConfigError([
                f"--resume: the sweep file's trials differ from those of sweep {sweep_id} "
                "(the grid or base changed); resume with the file it started from, or "
                "start a new sweep without --resume"])
        uri = _absolute_tracking_uri(tracking_uri or record["tracking_uri"])
    else:
        sweep_id = sweep_id or new_sweep_id(sweep.name)
        uri = _absolute_tracking_uri(resolve_tracking_uri(tracking_uri, base_tracking.get("uri")))

    init_ray(ray_address)
    from mlflow.tracking import MlflowClient
    from ray import tune

    tracked = any(s["experiment"]["tracking"]["enabled"] for s in specs)
    if tracked:  # created here, so a local store's artifacts land in *this* cwd
        ensure_experiment(MlflowClient(tracking_uri=uri), sweep.name)
    if not resume:
        _write_sweep_record(root, sweep_id, {
            "sweep_id": sweep_id, "name": sweep.name, "digest": digest,
            "tracking_uri": uri, "num_trials": len(specs),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
    experiment_path = f"{root.rstrip('/')}/{sweep_id}"
    say(f"sweep {sweep_id}: {len(specs)} trial(s), MLflow experiment '{sweep.name}' at "
        f"{redact_uri(uri)}, Tune experiment {experiment_path}")

    callback = _status_callback(uri, sweep.name, sweep_id)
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
        _restore_callbacks(tuner, [callback])
    else:
        axes = sweep_axes(sweep)
        # A grid_search per axis: Tune's product of them is exactly the expanded grid
        # (specs), and its progress table gets one column per axis.
        param_space = {path: tune.grid_search(values) for path, values in axes}
        param_space["sweep"] = {
            "sweep_id": sweep_id, "name": sweep.name, "tracking_uri": uri,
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
                trial_name_creator=_trial_name,
                trial_dirname_creator=_trial_dirname,
            ),
            run_config=tune.RunConfig(
                name=sweep_id,
                storage_path=root,
                failure_config=tune.FailureConfig(max_failures=sweep.max_failures),
                checkpoint_config=tune.CheckpointConfig(
                    num_to_keep=sweep.checkpoint.num_to_keep),
                callbacks=[callback],
                verbose=1,  # the status table; no per-trial config/result dumps
            ),
        )
    grid = tuner.fit()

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
            "error": str(result.error).splitlines()[0][:300] if result.error else None,
        })
    return SweepResult(sweep_id=sweep_id, experiment_path=experiment_path,
                       tracking_uri=redact_uri(uri), trials=trials)


def _finite(value: Any) -> float | None:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return round(value, 2) if math.isfinite(value) else None


def _restore_callbacks(tuner: Any, callbacks: list[Any]) -> None:
    """``Tuner.restore`` keeps the saved RunConfig, whose callbacks are not restored
    (they are dropped on save); put ours back."""
    internal = getattr(tuner, "_local_tuner", None)
    run_config = getattr(internal, "_run_config", None) if internal else None
    if run_config is None:
        raise RuntimeError("cannot re-attach sweep callbacks to the restored Tuner")
    run_config.callbacks = list(callbacks)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def _cmd_sweep(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.sweep)
        if not isinstance(config, Sweep):
            raise ConfigError([f"{args.sweep}: is an experiment file (no base/grid); "
                               "`lle-service sweep` takes a sweep, `lle-service train` "
                               "an experiment"])
        config.expand()
    except ConfigError as err:
        for line in err.errors:
            print(line, file=sys.stderr)
        return 2
    try:
        result = run_sweep(
            config, resume=args.resume, sweep_id=args.sweep_id,
            tracking_uri=args.tracking_uri, ray_address=args.address, storage=args.storage,
            say=lambda line: print(line, flush=True),
        )
    except ConfigError as err:
        for line in err.errors:
            print(line, file=sys.stderr)
        return 2
    summary = {"sweep_id": result.sweep_id, "experiment_path": result.experiment_path,
               "tracking_uri": result.tracking_uri, "trials": result.trials}
    print(json.dumps(summary, indent=2), flush=True)
    if not result.ok:
        unfinished = [t["trial"] for t in result.trials if t["status"] != "TERMINATED"]
        print(f"{len(unfinished)} trial(s) did not finish: {', '.join(map(str, unfinished))}; "
              f"continue with: lle-service sweep {args.sweep} --resume", file=sys.stderr)
        return 1
    return 0


def add_commands(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "sweep", help="run a sweep file with Ray Tune (one MLflow run per trial)",
        description="Run a sweep (grid of experiments) as one Ray Tune experiment: one trial "
                    "per grid point, failed trials retried from their last checkpoint, each "
                    "trial one MLflow run in the experiment named after the sweep. The file "
                    "is validated completely before anything starts.")
    p.add_argument("sweep", help="sweep YAML file (with base and grid)")
    p.add_argument("--resume", action="store_true",
                   help="continue the newest sweep of this name under --storage "
                        "(Tuner.restore): only unfinished trials run, in their own MLflow runs")
    p.add_argument("--sweep-id", default=None,
                   help="with --resume: the sweep to continue (default: the newest)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: base.tracking.uri, then "
                        "$MLFLOW_TRACKING_URI, then sqlite:///./mlflow.db; on --resume: "
                        "the one the sweep started with)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (default: $RAY_ADDRESS, else in-process Ray)")
    p.add_argument("--storage", default=None,
                   help=f"Tune storage root for experiment state and checkpoints (default: "
                        f"$LLE_SERVICE_STORAGE, else ./{DEFAULT_STORAGE}); on a multi-node "
                        "cluster a shared path or s3://... URI")
    p.set_defaults(func=_cmd_sweep)
