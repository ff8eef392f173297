"""One Tune trial that trains several seeds of a grid point as one batched computation
(``seeds_per_trial`` > 1; ``lle_service.orchestration.seed_batch``).

What differs from an unbatched trial (``trainable.sweep_trainable``), and nothing else:

* every seed has its own MLflow run (found again on a retry by trial id and seed), with the
  params and tags an unbatched run of that seed has, plus ``seed_batch.size`` and
  ``seed_batch.trial`` (the trial id);
* Tune gets one result per round: each number the mean over the trial's seeds still
  training (the searcher and the scheduler compare these), ``timesteps_total`` the env
  steps of every seed, ``mlflow_run_ids`` the seeds' runs; a scheduler that stops the trial
  stops all its seeds, and the driver ends all their runs KILLED (early stopped);
* a checkpoint holds the batch's state and each seed's own checkpoint
  (``SeedBatch.save``, ``SeedBatch.save_seed_checkpoints``); the last one is logged to each
  seed's run under ``checkpoint/``.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from pathlib import Path
from typing import Any

from lle_service.orchestration.sweep.specs import search_tags, trial_experiments
from lle_service.orchestration.sweep.trainable import (
    REFILLED_TAG,
    TRIAL_STATE_FILE,
    Overhead,
    _trial_run,
    _tune_result,
    _wait_to_be_stopped,
    describe_error,
    node_tags,
    quiet_trial_logs,
)


def _mean_result(results: list[dict[str, Any]]) -> dict[str, Any]:
    """One Tune result from the seeds' results: numbers averaged over the seeds that have
    them (NaN if none), ``done_training`` when every seed is done."""
    out: dict[str, Any] = {}
    for key in dict.fromkeys(k for r in results for k in r):
        values = [r[key] for r in results if key in r]
        if key == "done_training":
            out[key] = all(values)
        elif all(isinstance(v, bool) for v in values):
            out[key] = values[0]
        elif all(isinstance(v, (int, float)) for v in values):
            finite = [float(v) for v in values if math.isfinite(float(v))]
            mean = sum(finite) / len(finite) if finite else float("nan")
            out[key] = int(round(mean)) if all(isinstance(v, int) for v in values) else mean
    return out


def batched_trainable(config: dict[str, Any], sweep: dict[str, Any]) -> None:
    """The batched trial of ``config`` (its ``seeds``): restore, train, report, checkpoint."""
    import torch
    from ray import tune

    from lle_service.builder import seed_everything
    from lle_service.orchestration.seed_batch import SIZE_TAG, TRIAL_TAG, SeedBatch
    from lle_service.orchestration.sweep.storage import stop_requested
    from lle_service.orchestration.training import LoopState, TrainingLoop
    from lle_service.tracking import TrackingUnavailable, redact_uri

    quiet_trial_logs()
    overhead = Overhead()
    meta = sweep
    _label, experiments = trial_experiments(config, meta)
    trial_id = tune.get_context().get_trial_id()
    first = experiments[0]
    torch.set_num_threads(first.sac.torch_threads)
    seed_everything(first.seed)
    checkpoint = tune.get_checkpoint()
    t0 = time.perf_counter()
    batch = SeedBatch(experiments)
    n = len(experiments)
    trackers: list[Any] = [None] * n
    try:
        states, run_ids, restores = [LoopState() for _ in experiments], [None] * n, 0
        if checkpoint is not None:
            with checkpoint.as_directory() as path:
                saved = json.loads((Path(path) / TRIAL_STATE_FILE).read_text())
                batch.restore(Path(path))
            states = [LoopState.from_dict(d) for d in saved["loops"]]
            run_ids, restores = list(saved["run_ids"]), int(saved.get("restores", 0)) + 1
        overhead.add("build", t0)
        t0 = time.perf_counter()
        if first.tracking.enabled:
            extra = {**search_tags(config, meta), SIZE_TAG: str(n), TRIAL_TAG: trial_id}
            for i, experiment in enumerate(experiments):
                tracker = _trial_run(meta["tracking_uri"], meta["sweep_id"], trial_id,
                                     experiment, run_ids[i], extra, seed=experiment.seed)
                trackers[i], run_ids[i] = tracker, tracker.run_id
                previous = tracker.client.get_run(tracker.run_id).data.tags.get(
                    "ray.node_history")
                tracker.set_tags({"tune.trial_name": tune.get_context().get_trial_name(),
                                  **node_tags(previous)})
                if checkpoint is not None:
                    tracker.set_tags({"tune.num_restores": restores,
                                      "tune.restored_from_env_steps": states[i].steps})
        overhead.add("tracking_setup", t0)
        loops = [TrainingLoop(e, view, tracker=t, state=st,
                              log_after_step=t.max_logged_step() if t else -1)
                 for e, view, t, st in zip(experiments, batch.views, trackers, states)]
        root = meta.get("storage_root")
        should_stop = ((lambda: stop_requested(root, meta["sweep_id"])) if root
                       else (lambda: False))
        every = int(meta["checkpoint_every"])
        metrics = tuple(meta.get("metrics") or ())
        scheduled = bool(meta.get("scheduler"))

        def report(rows: list[dict[str, float] | None], with_checkpoint: bool,
                   fresh: bool = True) -> None:
            t0 = time.perf_counter()
            per_seed = [_tune_result(row, loop, run_id, metrics if fresh else ())
                        for row, loop, run_id in zip(rows, loops, run_ids) if row is not None]
            result = {**_mean_result(per_seed), **overhead.result()}
            result.pop("mlflow_run_id", None)
            if any(run_ids):
                result["mlflow_run_ids"] = ",".join(r for r in run_ids if r)
            if scheduled:
                for tracker in trackers:
                    if tracker:
                        tracker.flush()
            if not with_checkpoint:
                tune.report(result)
                overhead.add("report", t0)
                return
            overhead.checkpoints += 1
            uri = redact_uri(meta["tracking_uri"]) if any(trackers) else None
            with tempfile.TemporaryDirectory(prefix="lle-ckpt-") as tmp:
                batch.save(Path(tmp), with_buffers=bool(meta["store_buffer"]))
                folders = batch.save_seed_checkpoints(Path(tmp), run_ids, uri)
                (Path(tmp) / TRIAL_STATE_FILE).write_text(json.dumps(
                    {"loops": [loop.state.to_dict() for loop in loops], "run_ids": run_ids,
                     "restores": restores, "trial_id": trial_id, "sweep_id": meta["sweep_id"],
                     "seeds": batch.seeds}, indent=2))
                if all(loop.done for loop in loops) and first.tracking.log_checkpoint:
                    for tracker, folder in zip(trackers, folders):
                        if tracker:
                            tracker.log_artifacts(folder, "checkpoint")
                tune.report(result, checkpoint=tune.Checkpoint.from_directory(tmp))
            overhead.add("checkpoint", t0)

        def rows_now() -> list[dict[str, float]]:
            return [{"env_steps": loop.state.steps, "updates": loop.state.updates,
                     "perf/env_steps_per_s": 0.0, **loop.state.eval_metrics} for loop in loops]

        rounds = 0
        t0 = time.perf_counter()
        for rows in batch.rounds(loops, should_stop):
            overhead.add("train", t0)
            rounds += 1
            done = all(loop.done for loop in loops)
            report(rows, done or loops[0].state.iterations % every == 0)
            t0 = time.perf_counter()
        if any(loop.stopped for loop in loops):
            report(rows_now(), True, fresh=False)  # the driver's stop request
            _wait_to_be_stopped()
        if rounds == 0:  # restored from the final checkpoint: nothing left to train
            report(rows_now(), True)
        refilled = ({REFILLED_TAG: batch.algo.refilled_steps} if batch.algo.refilled_steps
                    else {})
        for tracker, loop in zip(trackers, loops):
            if tracker:
                tracker.set_tags({"final_env_steps": loop.state.steps, **refilled})
                if scheduled:
                    tracker.flush()
                else:
                    tracker.set_status("FINISHED")
    except BaseException as err:
        # As an unbatched trial: not FAILED yet (a retry may follow); the driver marks every
        # run of the trial FAILED once it has no retries left.
        if not isinstance(err, (TrackingUnavailable, SystemExit)):
            for tracker in trackers:
                if tracker:
                    try:
                        tracker.set_tags({"tune.last_error": describe_error(err)})
                    except Exception:  # noqa: BLE001 - the original error matters more
                        pass
        raise
    finally:
        batch.stop()
