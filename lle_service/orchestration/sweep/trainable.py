"""One Tune trial: train a grid point, restoring from its checkpoint, reporting to Tune."""

from __future__ import annotations

import json
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

from lle_service.config import (
    Experiment,
)
from lle_service.orchestration.sweep.specs import search_tags, trial_experiment

logger = logging.getLogger(__name__)

#: Files a trial's Tune checkpoint holds next to RLlib's.
TRIAL_STATE_FILE = "trial_state.json"
#: Env steps a restored trial sampled to refill its replay buffer (not counted as the run's
#: env steps: a restore changes no run's updates at given env steps).
REFILLED_TAG = "lle_service.refilled_env_steps"


def _trial_run(tracking_uri: str, sweep_id: str, trial_id: str, experiment: Experiment,
               run_id: str | None, extra_tags: dict[str, str] | None = None,
               seed: int | None = None):
    """The trial's MLflow run: the one its checkpoint names, else one already tagged with
    this trial (a retry before the first checkpoint; ``seed``: the run of that seed of a
    batched trial), else a new one (tagged also with ``extra_tags``: a sampled trial's
    values, a batch's size)."""
    from mlflow.tracking import MlflowClient

    from lle_service.orchestration.training import run_params, run_tags
    from lle_service.tracking import RunTracker, client_uri

    if run_id is None:
        client = MlflowClient(tracking_uri=client_uri(tracking_uri))
        found = client.get_experiment_by_name(experiment.tracking.experiment)
        if found is not None:
            same_seed = f" and tags.seed = '{int(seed)}'" if seed is not None else ""
            runs = client.search_runs(
                [found.experiment_id],
                filter_string=(f"tags.sweep_id = '{sweep_id}' and tags.trial_id = "
                               f"'{trial_id}'{same_seed}"),
                max_results=1,
            )
            run_id = runs[0].info.run_id if runs else None
    queue = {"retry_budget_s": experiment.tracking.retry_budget_s,
             "max_queued_rows": experiment.tracking.max_queued_rows}
    if run_id is not None:
        return RunTracker.attach(uri=tracking_uri, run_id=run_id, role="trial", **queue)
    return RunTracker(
        uri=tracking_uri,
        experiment=experiment.tracking.experiment,
        run_name=experiment.run_name,
        params=run_params(experiment),
        tags={**run_tags(experiment, tracking_uri), "sweep_id": sweep_id, "trial_id": trial_id,
              **(extra_tags or {})},
        resolved_yaml=experiment.resolved_yaml(),
        role="trial",
        **queue,
    )


#: MLflow's limit on a tag value's length.
_MAX_TAG_VALUE = 8000


def node_tags(previous_nodes: str | None) -> dict[str, str]:
    """Where this attempt of a trial runs: the Ray node id and IP, the host
    name, and ``ray.node_history``, the node ids of every attempt so far in order (a trial
    restored on another node appends that node)."""
    import socket

    import ray

    node_id = ray.get_runtime_context().get_node_id()
    history = ",".join([n for n in (previous_nodes or "").split(",") if n] + [node_id])
    return {"ray.node_id": node_id, "ray.node_ip": ray.util.get_node_ip_address(),
            "ray.hostname": socket.gethostname(),
            "ray.node_history": history[-_MAX_TAG_VALUE:].lstrip(",")}


class Overhead:
    """Seconds a trial spends outside training (benchmarks/orchestration.py):
    building the algorithm (env runners, module, learner, restore), setting up its MLflow
    run, reporting to Tune, writing checkpoints; next to the seconds inside the training
    loop. Reported with every Tune result under ``overhead/``."""

    def __init__(self) -> None:
        self.started_at = time.time()  # when the trial's process entered the trainable
        self.seconds: dict[str, float] = {"build": 0.0, "tracking_setup": 0.0, "report": 0.0,
                                          "checkpoint": 0.0, "train": 0.0}
        self.checkpoints = 0

    def add(self, what: str, since: float) -> None:
        self.seconds[what] += time.perf_counter() - since

    def result(self) -> dict[str, float]:
        return {"overhead/started_at": self.started_at, "overhead/checkpoints": self.checkpoints,
                **{f"overhead/{k}_s": round(v, 4) for k, v in self.seconds.items()}}


def _tune_result(row: dict[str, float], loop: Any, run_id: str | None,
                 metrics: tuple[str, ...] = ()) -> dict[str, Any]:
    """What Tune stores per iteration (each trial's result.json and progress.csv): a summary
    (MLflow has every metric) plus the bookkeeping the driver and benchmarks read (the run
    id, ``overhead/``). The console's trial table shows four of the keys
    (``sweep.progress.COLUMNS``); NaN there (no evaluation yet) is a blank. Each of
    ``metrics`` (what the sweep's searcher and scheduler compare) is added under its MLflow
    name where ``row`` holds it: an evaluation metric only on the row of an evaluation, so a
    scheduler compares the evaluation at its rung, never one carried over."""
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
    for key in metrics:
        if key in row:
            result[key] = row[key]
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


#: Loggers of Ray Train / Tune whose INFO lines a trial prints on every iteration or at every
#: start ("Checkpoint successfully created at ...", "Trainable.setup took N seconds ..."):
#: the trial reports its progress to the driver's status table and MLflow already.
_CHATTY_LOGGERS = ("ray.train._internal.storage", "ray.tune.trainable.trainable")


def quiet_trial_logs() -> None:
    """Raise Ray's chatty per-iteration loggers to WARNING in this trial process."""
    for name in _CHATTY_LOGGERS:
        logging.getLogger(name).setLevel(logging.WARNING)


#: A trial that checkpointed on the driver's stop request waits at most this long for
#: Tune to stop it (the driver gives up waiting for trials after STOP_GRACE_S).
_STOP_WAIT_S = 3600.0


def _wait_to_be_stopped() -> None:
    import time

    deadline = time.monotonic() + _STOP_WAIT_S
    while time.monotonic() < deadline:
        time.sleep(1.0)
    raise RuntimeError("the sweep's driver asked this trial to stop but never stopped it")


def sweep_trainable(config: dict[str, Any], sweep: dict[str, Any]) -> None:
    """One trial: train the grid point ``config`` of the sweep ``sweep`` (its metadata, built by
    ``driver._run``), restoring from the trial's Tune checkpoint if there is one, and
    report results and checkpoints to Tune."""
    import torch
    from ray import tune

    from lle_service.config.seed_batches import SEEDS_AXIS

    if SEEDS_AXIS in config:  # several seeds in one trial
        from lle_service.orchestration.sweep.batched_trainable import batched_trainable

        return batched_trainable(config, sweep)

    from lle_service.builder import build_algorithm_config, seed_everything
    from lle_service.checkpoints import write_checkpoint_files
    from lle_service.orchestration.sweep.storage import stop_requested
    from lle_service.orchestration.training import LoopState, TrainingLoop
    from lle_service.tracking import TrackingUnavailable, redact_uri

    quiet_trial_logs()
    overhead = Overhead()
    meta = sweep
    _label, experiment = trial_experiment(config, meta)
    trial_id = tune.get_context().get_trial_id()
    torch.set_num_threads(experiment.sac.torch_threads)
    seed_everything(experiment.seed)
    algo_config = build_algorithm_config(experiment)
    algo_config.training(store_buffer_in_checkpoints=bool(meta["store_buffer"]))

    checkpoint = tune.get_checkpoint()
    t0 = time.perf_counter()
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
        overhead.add("build", t0)
        t0 = time.perf_counter()
        if experiment.tracking.enabled:
            tracker = _trial_run(meta["tracking_uri"], meta["sweep_id"], trial_id,
                                 experiment, run_id, search_tags(config, meta))
            run_id = tracker.run_id
            previous = tracker.client.get_run(run_id).data.tags.get("ray.node_history")
            tracker.set_tags({"tune.trial_name": tune.get_context().get_trial_name(),
                              **node_tags(previous)})
            if checkpoint is not None:
                tracker.set_tags({"tune.num_restores": restores,
                                  "tune.restored_from_env_steps": state.steps})
        log_after = tracker.max_logged_step() if tracker else -1
        overhead.add("tracking_setup", t0)
        root = meta.get("storage_root")  # absent in sweeps started before stop requests
        loop = TrainingLoop(
            experiment, algo, tracker=tracker, state=state, log_after_step=log_after,
            should_stop=(lambda: stop_requested(root, meta["sweep_id"])) if root else (
                lambda: False))
        every = int(meta["checkpoint_every"])
        metrics = tuple(meta.get("metrics") or ())
        # With a scheduler, Tune may stop this trial at any result it reports: the rows
        # up to it are sent first, and the driver, not the trial, ends the run.
        scheduled = bool(meta.get("scheduler"))

        def report(row: dict[str, float], with_checkpoint: bool, fresh: bool = True) -> None:
            t0 = time.perf_counter()
            result = {**_tune_result(row, loop, run_id, metrics if fresh else ()),
                      **overhead.result()}
            if scheduled and tracker:
                tracker.flush()
            if not with_checkpoint:
                tune.report(result)
                overhead.add("report", t0)
                return
            overhead.checkpoints += 1
            with tempfile.TemporaryDirectory(prefix="lle-ckpt-") as tmp:
                algo.save_to_path(tmp)
                write_checkpoint_files(
                    Path(tmp), algo, experiment, run_id=run_id,
                    tracking_uri=redact_uri(meta["tracking_uri"]) if tracker else None)
                (Path(tmp) / TRIAL_STATE_FILE).write_text(json.dumps(
                    {"loop": loop.state.to_dict(), "run_id": run_id, "restores": restores,
                     "trial_id": trial_id, "sweep_id": meta["sweep_id"]}, indent=2))
                if loop.done and tracker and experiment.tracking.log_checkpoint:
                    tracker.log_artifacts(tmp, "checkpoint")
                tune.report(result, checkpoint=tune.Checkpoint.from_directory(tmp))
            overhead.add("checkpoint", t0)

        rows = 0
        t0 = time.perf_counter()
        for row in loop.iterations():
            overhead.add("train", t0)
            rows += 1
            report(row, loop.done or loop.state.iterations % every == 0)
            t0 = time.perf_counter()
        if loop.stopped:
            # The driver was interrupted (sweep.stop): checkpoint where we are, then wait
            # to be stopped; returning would make Tune count the trial as finished.
            report({"env_steps": loop.state.steps, "updates": loop.state.updates,
                    "perf/env_steps_per_s": 0.0, **loop.state.eval_metrics}, True,
                   fresh=False)
            _wait_to_be_stopped()
        if rows == 0:  # restored from the final checkpoint: nothing left to train
            report({"env_steps": loop.state.steps, "updates": loop.state.updates,
                    "perf/env_steps_per_s": 0.0, **loop.state.eval_metrics}, True)
        if tracker:
            refilled = getattr(algo, "_refilled_steps", 0)
            tracker.set_tags({"final_env_steps": loop.state.steps,
                              **({REFILLED_TAG: refilled} if refilled else {})})
            if scheduled:  # the driver marks it FINISHED (or early stopped: KILLED)
                tracker.flush()
            else:
                tracker.set_status("FINISHED")
    except BaseException as err:
        # Not FAILED yet: Tune may retry the trial from its checkpoint. The driver marks
        # the run FAILED once the trial has no retries left (_MlflowStatus). SystemExit is
        # Tune stopping the trial (its scheduler): no error.
        if tracker and not isinstance(err, (TrackingUnavailable, SystemExit)):
            try:
                tracker.set_tags({"tune.last_error": describe_error(err)})
            except Exception:  # noqa: BLE001 - the original error matters more
                pass
        raise
    finally:
        algo.stop()
