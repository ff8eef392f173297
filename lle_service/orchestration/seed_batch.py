"""Several seeds of one experiment trained in one process as one batched computation
(``rllib_models.seed_batch``), each seed still its own run: its own MLflow run, progress
rows, evaluations and checkpoint, exactly as an unbatched run of that seed has them.

``SeedBatch`` builds the batched algorithm from the experiments (one per seed, identical
but for the seed), gives each seed a view that looks like an RLlib algorithm to
``training.TrainingLoop`` (``train()`` returns the seed's result of the batch's current
iteration, ``get_module()`` its module), and steps the seeds' loops in lockstep
(``rounds``). ``save`` / ``restore`` write and read a batch's checkpoint folder:

    trial_state.json          the loops' states, run ids (written by the caller)
    seed_batch_state.pt       the batched algorithm's state: tensors and plain data only,
                              read back with torch.load(weights_only=True)
    seed_<seed>/              each seed's own checkpoint, as ``lle-service train`` writes
                              one: module_state.pt + lle_service.json (what ``attention``
                              and ``report`` load) and rl_module/ (``RLModule.from_checkpoint``)

Used by ``lle-service train --seeds`` (``training.train``) and by a sweep's batched trials
(``sweep.batched_trainable``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from lle_service.config import Experiment

STATE_FILE = "seed_batch_state.pt"
#: The tags every run of a batched trial gets on top of an unbatched run's.
SIZE_TAG, TRIAL_TAG = "seed_batch.size", "seed_batch.trial"


def seed_experiments(experiment: Experiment, seeds: Sequence[int]) -> list[Experiment]:
    """``experiment`` once per seed (the run name follows the seed unless the file names
    the run, which then gets ``-s<seed>``)."""
    out = []
    for seed in seeds:
        copy = experiment.model_copy(update={"seed": int(seed)}, deep=True)
        if experiment.tracking.run_name:
            copy.tracking.run_name = f"{experiment.tracking.run_name}-s{seed}"
        out.append(copy)
    return out


def seed_label(experiment: Experiment, seeds: Sequence[int]) -> str:
    """``env-method-s0..9`` (consecutive seeds) or ``env-method-s0,3,7``."""
    seeds = list(seeds)
    consecutive = seeds == list(range(seeds[0], seeds[0] + len(seeds)))
    text = (f"{seeds[0]}..{seeds[-1]}" if consecutive and len(seeds) > 2 else
            ",".join(map(str, seeds)))
    return f"{experiment.env.name}-{experiment.method}-s{text}"


class SeedView:
    """One seed of a ``SeedBatch``, as ``TrainingLoop`` sees an algorithm."""

    def __init__(self, batch: "SeedBatch", index: int):
        self.batch, self.index = batch, index
        self.pending: dict[str, Any] | None = None

    def train(self) -> dict[str, Any]:
        result, self.pending = self.pending, None
        if result is None:
            raise RuntimeError("a batched seed's loop ran ahead of its batch")
        return result

    def get_module(self) -> Any:
        return self.batch.cpu_module(self.index)


class SeedBatch:
    """The batched algorithm of ``experiments`` (one per seed) and a view per seed."""

    def __init__(self, experiments: Sequence[Experiment]):
        from lle_service.builder import build_algorithm_config, env_constructor_seed
        from lle_service.envs import make_env
        from rllib_models.seed_batch.algorithm import SeedBatchSAC

        self.experiments = list(experiments)
        first = self.experiments[0]
        self.seeds = [e.seed for e in self.experiments]
        config = build_algorithm_config(first)
        env = first.env

        def build_env(seed: int) -> Any:  # as rllib_env_creator builds runner 0's one env
            return make_env(env.name, env.options, horizon=first.protocol.horizon,
                            seed=env_constructor_seed(seed, 0, 0))

        self.algo = SeedBatchSAC(config, self.seeds, build_env)
        self.views = [SeedView(self, i) for i in range(len(self.seeds))]

    def cpu_module(self, index: int) -> Any:
        """Seed ``index``'s module on the CPU (evaluation rolls out there)."""
        module = self.algo.module(index)
        if self.algo.device.type == "cpu":
            return module
        from lle_service.checkpoints import build_module

        cpu = build_module(self.experiments[index], with_targets=True)
        cpu.load_state_dict(self.algo.stack.state_of(index))
        return cpu

    def rounds(self, loops: Sequence[Any], should_stop: Callable[[], bool]
               ) -> Iterator[list[dict[str, float] | None]]:
        """Step every seed's ``TrainingLoop`` one iteration per round, all on one batched
        iteration; yields each seed's row (None: that seed's loop is done). A seed whose
        loop is done (its budget) stops training; ``should_stop`` is checked before every
        round and marks every loop stopped."""
        import time

        iterators = [loop.iterations() for loop in loops]
        live = [loop.state.steps < e.stop.env_steps for loop, e in zip(loops, self.experiments)]
        now = time.perf_counter()
        for loop in loops:  # a loop's clocks start before the batch's first iteration
            loop.rate_from = now
            if loop.started_at is None:
                loop.started_at = now
        for loop, alive in zip(loops, live):
            loop.done = loop.done or not alive
        while any(live):
            if should_stop():
                for i, loop in enumerate(loops):
                    loop.stopped = live[i]
                return
            self.algo.active = list(live)
            results = self.algo.train()
            rows: list[dict[str, float] | None] = [None] * len(loops)
            for i, alive in enumerate(live):
                if not alive:
                    continue
                self.views[i].pending = results[i]
                try:
                    rows[i] = next(iterators[i])
                except StopIteration:
                    live[i] = False
                    continue
                if loops[i].done:
                    live[i] = False
            yield rows

    def save(self, path: Path, *, with_buffers: bool) -> None:
        """The batched state into ``path`` (weights-only loadable)."""
        import os

        import torch

        tmp = path / f".{STATE_FILE}.tmp"
        torch.save(self.algo.get_state(with_buffers=with_buffers), tmp)
        os.replace(tmp, path / STATE_FILE)

    def restore(self, path: Path) -> None:
        import torch

        self.algo.set_state(torch.load(path / STATE_FILE, map_location="cpu",
                                       weights_only=True))

    def save_seed_checkpoints(self, path: Path, run_ids: Sequence[str | None],
                              tracking_uri: str | None) -> list[Path]:
        """Each seed's own checkpoint under ``path/seed_<seed>`` (see the module doc)."""
        from lle_service.checkpoints import write_module_checkpoint

        folders = []
        for i, (experiment, run_id) in enumerate(zip(self.experiments, run_ids)):
            folder = path / f"seed_{experiment.seed}"
            folder.mkdir(parents=True, exist_ok=True)
            write_module_checkpoint(folder, self.algo.module(i),
                                    self.algo.stack.state_of(i), experiment, run_id=run_id,
                                    tracking_uri=tracking_uri)
            folders.append(folder)
        return folders

    def stop(self) -> None:
        self.algo.stop()


def _batch_line(loops: Sequence[Any], rows: Sequence[dict[str, float] | None], total: int,
                wall_s: float) -> str:
    """One progress line for a batch's round: the seeds' mean (min, max) training return and
    evaluation, and the per-seed rate."""
    import numpy as np

    from lle_service.orchestration.training import _format_duration

    steps = max(loop.state.steps for loop in loops)
    rets = [r["train/episode_return_mean"] for r in rows if r and "train/episode_return_mean" in r]
    evals = [loop.state.eval_metrics["eval/episode_return_mean"] for loop in loops
             if "eval/episode_return_mean" in loop.state.eval_metrics]
    rates = [r["perf/env_steps_per_s"] for r in rows if r]
    parts = [f"[{100 * min(steps, total) / total:5.1f}%] env steps {steps:,}/{total:,}",
             f"{len(loops)} seeds"]
    if rets:
        parts.append(f"return {np.mean(rets):9.2f} (min {min(rets):.2f}, max {max(rets):.2f})")
    if evals:
        parts.append(f"eval {np.mean(evals):9.2f}")
    if rates:
        rate = float(np.mean(rates))
        parts.append(f"{rate:6.1f} steps/s per seed")
        mean_rate = steps / max(wall_s, 1e-9)
        parts.append(f"ETA {_format_duration((total - steps) / max(mean_rate, 1e-9))}")
    return " | ".join(parts)


def train_seeds(
    experiment: Experiment,
    seeds: Sequence[int],
    *,
    tracking_uri: str | None = None,
    progress: Callable[[str], None] | None = print,
) -> list[Any]:
    """``lle-service train --seeds``: ``experiment`` for every seed of ``seeds`` as one
    batched computation in this process (no Ray: a batch has no env runners), one MLflow run
    and one checkpoint per seed; returns one ``TrainResult`` per seed. Signals as ``train``'s:
    the batch stops after the current round, every seed saves its checkpoint, its run ends
    KILLED and ``Interrupted`` is raised."""
    import contextlib
    import time
    import uuid

    import torch

    from lle_service.builder import seed_everything
    from lle_service.orchestration.signals import StopSignals
    from lle_service.orchestration.training import (
        LoopState,
        TrainingLoop,
        TrainResult,
        open_tracking,
        report_stale_runs,
        run_params,
        run_tags,
    )
    from lle_service.tracking import RunTracker, redact_uri, runs_table_url

    say = progress or (lambda _line: None)
    experiments = seed_experiments(experiment, seeds)
    uri = None
    if experiment.tracking.enabled:  # before anything is built: a bad server is one line
        uri = open_tracking(tracking_uri, experiment.tracking.uri)
        report_stale_runs(uri, experiment.tracking.experiment, say)
    torch.set_num_threads(experiment.sac.torch_threads)
    seed_everything(experiments[0].seed)
    batch_id = uuid.uuid4().hex[:12]
    t_start = time.perf_counter()
    with StopSignals() as stop, contextlib.ExitStack() as stack:
        stop.install()
        trackers: list[RunTracker | None] = [None] * len(experiments)
        if uri is not None:
            for i, e in enumerate(experiments):
                trackers[i] = stack.enter_context(RunTracker(
                    uri=uri, experiment=e.tracking.experiment, run_name=e.run_name,
                    params=run_params(e),
                    tags={**run_tags(e, uri), SIZE_TAG: str(len(experiments)),
                          TRIAL_TAG: batch_id},
                    resolved_yaml=e.resolved_yaml(),
                    retry_budget_s=e.tracking.retry_budget_s,
                    max_queued_rows=e.tracking.max_queued_rows))
            say(f"{len(experiments)} MLflow runs (seeds {', '.join(map(str, seeds))}) in "
                f"experiment '{experiment.tracking.experiment}' at {redact_uri(uri)}")
        batch = SeedBatch(experiments)
        try:
            loops = [TrainingLoop(e, view, tracker=t, state=LoopState(), started_at=t_start)
                     for e, view, t in zip(experiments, batch.views, trackers)]
            for rows in batch.rounds(loops, should_stop=lambda: stop.requested):
                say(_batch_line(loops, rows, experiment.stop.env_steps,
                                time.perf_counter() - t_start))
            paths = _save_final(batch, experiments, trackers)
        finally:
            batch.stop()
        if any(loop.stopped for loop in loops):
            stop.raise_if_requested(
                f"at {loops[0].state.steps:,} env steps; checkpoints under "
                f"{paths[0].parent}; {sum(t is not None for t in trackers)} MLflow run(s) "
                "marked KILLED")
        for tracker, loop in zip(trackers, loops):
            if tracker:
                tracker.set_tags({"final_env_steps": loop.state.steps})
    wall = time.perf_counter() - t_start
    return [TrainResult(
        run_id=t.run_id if t else None, env_steps=loop.state.steps,
        num_updates=loop.state.updates, wall_s=wall,
        env_steps_per_s=loop.state.steps / max(wall, 1e-9),
        final_eval_return=loop.state.eval_metrics.get("eval/episode_return_mean"),
        checkpoint=str(path), history=loop.history,
        mlflow_ui=runs_table_url(uri, t.experiment_id) if t else None)
        for t, loop, path in zip(trackers, loops, paths)]


def _save_final(batch: SeedBatch, experiments: Sequence[Experiment],
                trackers: Sequence[Any]) -> list[Path]:
    """Each seed's final checkpoint where ``lle-service train`` puts one
    (``tracking.checkpoint_dir/<run name>-<run id>``), logged to its run if asked."""
    from lle_service.checkpoints import write_module_checkpoint
    from lle_service.tracking import redact_uri

    paths = []
    for i, (e, tracker) in enumerate(zip(experiments, trackers)):
        name = e.run_name + (f"-{tracker.run_id[:8]}" if tracker else "")
        path = (Path(e.tracking.checkpoint_dir) / name).resolve()
        path.mkdir(parents=True, exist_ok=True)
        write_module_checkpoint(path, batch.algo.module(i), batch.algo.stack.state_of(i), e,
                                run_id=tracker.run_id if tracker else None,
                                tracking_uri=redact_uri(tracker.uri) if tracker else None)
        if tracker and e.tracking.log_checkpoint:
            tracker.log_artifacts(path, "checkpoint")
        paths.append(path)
    return paths
