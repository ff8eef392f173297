"""One training run end to end: Ray, the RLlib algorithm, evaluation, MLflow, checkpoint.

``train(experiment)`` is what ``lle-service train`` runs; its iteration loop
(``TrainingLoop``) also runs inside each Tune trial of ``lle-service sweep``
(``lle_service.orchestration.sweep``), which adds checkpoints, restores and Tune reports around it.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np
import torch

from lle_service.checkpoints import write_checkpoint_files
from lle_service.config import Experiment, get_method
from lle_service.rollout import rollout
from lle_service.tracking import (
    RunTracker,
    check_tracking_server,
    client_uri,
    ensure_experiment,
    mark_stale_runs,
    redact_uri,
    resolve_tracking_uri,
    runs_table_url,
    secure_tracking_uri,
)

logger = logging.getLogger(__name__)

#: Result keys (RLlib's) read each iteration, and the metric names we log them under.
_ENV_RUNNER_METRICS = {
    "episode_return_mean": "train/episode_return_mean",
    "episode_len_mean": "train/episode_len_mean",
    "num_episodes_lifetime": "train/num_episodes",
    "success_rate": "train/success_rate",
}
_LEARNER_METRICS = (
    "critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean",
    "target_q_mean", "num_critic_updates", "num_target_updates", "num_skipped_updates",
    "lle_rec_loss",
)


@dataclass
class TrainResult:
    run_id: str | None
    env_steps: int
    num_updates: int
    wall_s: float
    env_steps_per_s: float
    final_eval_return: float | None
    checkpoint: str | None
    history: list[dict[str, float]] = field(default_factory=list)
    #: The MLflow UI page of the run's experiment on its runs table (``runs_table_url``).
    mlflow_ui: str | None = None


def evaluate(
    module: Any, experiment: Experiment, episodes: int, seed: int
) -> dict[str, float]:
    """Roll out the deterministic policy tanh(mean) on a fresh env; mean return, length
    and (where the env reports it) success rate over ``episodes`` episodes."""
    record = rollout(module, experiment, episodes, seed=seed)
    lengths = [len(obs) for obs in record.observations]
    result = {"eval/episode_return_mean": float(np.mean(record.returns)),
              "eval/episode_return_std": float(np.std(record.returns)),
              "eval/episode_len_mean": float(np.mean(lengths))}
    successes = [s for s in record.successes if s is not None]
    if successes:
        result["eval/success_rate"] = float(np.mean(successes))
    return result


def _format_duration(seconds: float) -> str:
    seconds = int(max(0, seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


def _progress_line(
    steps: int, total: int, ret: float | None, eval_ret: float | None, sps: float,
    ups: float, eta_s: float,
) -> str:
    parts = [
        f"[{100 * min(steps, total) / total:5.1f}%] env steps {steps:,}/{total:,}",
        f"return {ret:9.2f}" if ret is not None else "return       n/a",
    ]
    if eval_ret is not None:
        parts.append(f"eval {eval_ret:9.2f}")
    parts += [f"{sps:6.1f} steps/s", f"{ups:6.1f} updates/s", f"ETA {_format_duration(eta_s)}"]
    return " | ".join(parts)


def init_ray(address: str | None = None) -> None:
    """Connect to ``address`` (or RAY_ADDRESS), else start a new Ray instance in this
    process, bound to 127.0.0.1 (docs/security.md).

    ``address="local"``: a bare ``ray.init()`` would *connect* to a cluster that ``ray
    start`` left on this machine (it reads /tmp/ray/ray_current_cluster), which is not what
    "in-process" promises. Loopback: see ``use_loopback_node_ip``;
    ``tests/test_security_network.py`` checks every listening socket of the processes this
    starts.

    No prestarted workers: Ray starts one idle Python worker per CPU when the first driver
    connects (``prestart_worker_first_driver``); ``train`` runs its algorithm in this
    process and a sweep's trials start the workers they need, so the idle ones only cost
    CPU (measured: a 300-step ``train`` on 2 cores used 30.5 and 32.3 s of CPU, all its
    processes summed, with them; 27.3 and 28.0 s without)."""
    import ray

    if ray.is_initialized():
        return
    os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")
    address = address or os.environ.get("RAY_ADDRESS")
    if address:
        ray.init(address=address, logging_level=logging.ERROR)
    else:
        use_loopback_node_ip()
        ray.init(address="local", include_dashboard=False, logging_level=logging.ERROR,
                 _node_ip_address="127.0.0.1",
                 _system_config={"prestart_worker_first_driver": False})


def use_loopback_node_ip() -> None:
    """Make a Ray instance started here use 127.0.0.1 as its node IP.

    Workaround (Ray 2.60): ``ray.init(_node_ip_address="127.0.0.1")`` maps a loopback
    address to the machine's routable IP (``services.resolve_ip_for_localhost``), unless
    ``ray_constants.ENABLE_RAY_CLUSTER`` is off (Ray's own switch for single-machine
    Windows/macOS, read from ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` when ``ray`` is
    imported). With the node IP on loopback, the raylet, the agents and the autoscaler's
    and dashboard's Prometheus endpoints bind to 127.0.0.1 instead of the routable IP or
    0.0.0.0. Only for an instance this process starts: never when connecting to a cluster.
    """
    from ray._private import ray_constants

    os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"  # processes Ray starts from here
    ray_constants.ENABLE_RAY_CLUSTER = False


@dataclass
class LoopState:
    """Where a training run stands between iterations: what a Tune checkpoint stores next
    to RLlib's files so a restored trial continues its schedule (evaluation, time budget,
    MLflow steps) where it left off."""

    steps: int = 0
    updates: int = 0
    iterations: int = 0
    last_eval_at: int = 0
    wall_s: float = 0.0  # training wall time of earlier attempts (restores add up)
    eval_metrics: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"steps": self.steps, "updates": self.updates, "iterations": self.iterations,
                "last_eval_at": self.last_eval_at, "wall_s": self.wall_s,
                "eval_metrics": dict(self.eval_metrics)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "LoopState":
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


class TrainingLoop:
    """The iteration loop of one training run, shared by ``lle-service train`` (``train``)
    and the Tune trials of ``lle-service sweep`` (``lle_service.orchestration.sweep``).

    ``iterations()`` calls ``algo.train()`` until ``stop.env_steps`` (or the time budget),
    evaluates on schedule, logs one metrics row per iteration to ``tracker`` (rows at env
    steps <= ``log_after_step`` are not logged again: a restored run re-trains through
    steps its MLflow run already holds) and yields each row; ``done`` tells whether the
    yielded row was the last one.
    """

    def __init__(
        self,
        experiment: Experiment,
        algo: Any,
        *,
        tracker: RunTracker | None = None,
        say: Callable[[str], None] = lambda _line: None,
        state: LoopState | None = None,
        log_after_step: int = -1,
        started_at: float | None = None,
        should_stop: Callable[[], bool] = lambda: False,
    ):
        self.experiment = experiment
        self.algo = algo
        self.tracker = tracker
        self.say = say
        self.state = state or LoopState()
        self.log_after_step = log_after_step
        # perf_counter() the wall time of this attempt counts from (default: the first
        # iteration; `train` passes the time before the algorithm was built).
        self.started_at = started_at
        self.history: list[dict[str, float]] = []
        self.done = False
        # Checked before every iteration: a stop signal (train) or a stop request (sweep)
        # ends the loop between iterations, where the algorithm's state is consistent.
        self.should_stop = should_stop
        self.stopped = False
        #: perf_counter() the first row's rates count from (default: when the first
        #: iteration starts; a batch of seeds sets it before its first batched iteration,
        #: which runs before any seed's loop asks for its result).
        self.rate_from: float | None = None

    def _evaluate(self) -> dict[str, float]:
        exp = self.experiment
        return evaluate(self.algo.get_module(), exp, exp.eval.episodes, exp.seed + 10**6)

    def iterations(self) -> Iterator[dict[str, float]]:
        from ray.rllib.utils.metrics import (
            ENV_RUNNER_RESULTS,
            LEARNER_RESULTS,
            NUM_ENV_STEPS_SAMPLED_LIFETIME,
        )

        from rllib_models.sac_algorithm import NUM_UPDATES_LIFETIME, REFILLED_ENV_STEPS

        exp, st = self.experiment, self.state
        total = exp.stop.env_steps
        eval_every = exp.eval.interval_env_steps
        budget = exp.stop.time_budget_s
        t_start = self.started_at if self.started_at is not None else time.perf_counter()
        prev_t = self.rate_from if self.rate_from is not None else time.perf_counter()
        prev_steps, prev_updates = st.steps, st.updates

        def wall(now: float) -> float:
            return st.wall_s + now - t_start

        if st.steps >= total:  # restored from the checkpoint after the last iteration
            self.done = True
            return
        while True:
            if self.should_stop():
                self.stopped = True
                return
            result = self.algo.train()
            now = time.perf_counter()
            env_results = result.get(ENV_RUNNER_RESULTS, {})
            # A refill of the replay buffer after a restore is not the run's env steps.
            refilled = int(result.get(REFILLED_ENV_STEPS, 0))
            st.steps = int(env_results.get(NUM_ENV_STEPS_SAMPLED_LIFETIME, st.steps + refilled)
                           ) - refilled
            st.updates = int(result.get(NUM_UPDATES_LIFETIME, st.updates))
            st.iterations += 1
            dt = max(now - prev_t, 1e-9)
            sps = (st.steps - prev_steps) / dt
            ups = (st.updates - prev_updates) / dt
            prev_t, prev_steps, prev_updates = now, st.steps, st.updates
            row: dict[str, float] = {
                "env_steps": st.steps, "updates": st.updates,
                "perf/env_steps_per_s": sps, "perf/updates_per_s": ups,
                "perf/wall_s": wall(now),
            }
            for key, name in _ENV_RUNNER_METRICS.items():
                if key in env_results:
                    row[name] = float(env_results[key])
            learner = result.get(LEARNER_RESULTS, {}).get("default_policy", {})
            for key in _LEARNER_METRICS:
                if key in learner:
                    row[f"learner/{key}"] = float(learner[key])
            for key, value in learner.items():  # auxiliary losses, logged as aux/<name>
                if key.startswith("aux/"):
                    row[key] = float(value)
            for key, value in result.get("lle", {}).items():
                row[f"lle/{key}"] = float(value)
            if eval_every and st.steps - st.last_eval_at >= eval_every and st.steps < total:
                st.last_eval_at = st.steps
                st.eval_metrics = self._evaluate()
                row.update(st.eval_metrics)
            out_of_time = budget is not None and wall(now) >= budget
            self.done = st.steps >= total or out_of_time
            if self.done and exp.eval.at_end:
                st.eval_metrics = self._evaluate()
                row.update(st.eval_metrics)
            st.wall_s, t_start = wall(time.perf_counter()), time.perf_counter()
            self.history.append(row)
            if self.tracker:
                if st.steps > self.log_after_step:
                    self.tracker.log_metrics(row, step=st.steps)
                self.tracker.heartbeat()
            mean_sps = st.steps / max(st.wall_s, 1e-9)
            self.say(_progress_line(st.steps, total, row.get("train/episode_return_mean"),
                                    st.eval_metrics.get("eval/episode_return_mean"),
                                    sps, ups, (total - st.steps) / max(mean_sps, 1e-9)))
            if out_of_time:
                self.say(f"time budget of {budget:.0f}s reached")
            yield row
            if self.done:
                return


def run_tags(experiment: Experiment, uri: str) -> dict[str, str]:
    """The tags every training run gets (the report tool filters on env, method, seed)."""
    return {
        "env": experiment.env.name,
        "method": experiment.method,
        "seed": str(experiment.seed),
        "protocol": experiment.protocol.preset,
        "tracking_uri": redact_uri(uri),
        **experiment.tracking.tags,
    }


def run_params(experiment: Experiment) -> dict[str, Any]:
    """The params of a training run: the resolved config, without what is not a
    hyperparameter of the run (the tracking URI and run name: the run's own attributes) and
    without sections its method does not read (``lle`` for methods without the LLE branch,
    but for a second encoder's self-attention token sizes; ``sac.auxiliary`` for methods
    without an auxiliary loss), so
    MLflow's params and its parallel-coordinates view show what the run actually used (its
    ``method_options`` as ``method_options.<field>``)."""
    method = get_method(experiment.method)
    exclude: dict[str, Any] = {"tracking": {"uri", "run_name"}}
    if not method.uses_lle:  # a second encoder's self-attention reads the token sizes only
        exclude["lle"] = (set(type(experiment.lle).model_fields) - {"token_size", "token_embed_dim"}
                          if method.second_encoder_fusion == "self_attention" else True)
    if not method.loss:
        exclude["sac"] = {"auxiliary"}
    return experiment.model_dump(mode="json", exclude=exclude)


def open_tracking(cli_uri: str | None, config_uri: str | None) -> str:
    """The public tracking URI of a command that trains (``train``, ``sweep``): its
    credentials moved into this process's environment, an http(s) server checked once
    (``TrackingError``: one line), all before Ray starts."""
    uri = secure_tracking_uri(resolve_tracking_uri(cli_uri, config_uri))
    check_tracking_server(client_uri(uri))
    return uri


def report_stale_runs(uri: str, experiment: str, say: Callable[[str], None],
                      filter_string: str = "") -> str:
    """Mark the dead RUNNING runs of MLflow experiment ``experiment`` FAILED (their
    heartbeat: ``tracking.mark_stale_runs``), one line each; returns the experiment id."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=client_uri(uri))
    experiment_id = ensure_experiment(client, experiment)
    for run_id, name, reason in mark_stale_runs(client, [experiment_id],
                                                filter_string=filter_string):
        say(f"marked MLflow run {name} ({run_id}) FAILED: {reason}")
    return experiment_id


def train(
    experiment: Experiment,
    *,
    tracking_uri: str | None = None,
    ray_address: str | None = None,
    progress: Callable[[str], None] | None = print,
) -> TrainResult:
    """Train one experiment to ``stop.env_steps``; logs to MLflow unless disabled.

    SIGINT / SIGTERM (``orchestration.signals``): the run stops after the current
    iteration, saves its checkpoint, ends KILLED in MLflow and ``Interrupted`` is raised
    (the command line turns it into one line and exit code 130 / 143)."""
    from lle_service.builder import build_algorithm_config, seed_everything
    from lle_service.orchestration.signals import StopSignals

    say = progress or (lambda _line: None)
    uri = None
    if experiment.tracking.enabled:  # before Ray: a bad URI or server is one line
        uri = open_tracking(tracking_uri, experiment.tracking.uri)
        report_stale_runs(uri, experiment.tracking.experiment, say)
    torch.set_num_threads(experiment.sac.torch_threads)
    seed_everything(experiment.seed)
    config = build_algorithm_config(experiment)
    with StopSignals() as stop:
        init_ray(ray_address)
        stop.install()  # Ray's start may have replaced the handlers
        return _train(experiment, config, uri, stop, say)


def _train(experiment: Experiment, config: Any, uri: str | None, stop: Any,
           say: Callable[[str], None]) -> TrainResult:
    tracker = None
    if uri is not None:
        tracker = RunTracker(
            uri=uri,
            experiment=experiment.tracking.experiment,
            run_name=experiment.run_name,
            params=run_params(experiment),
            tags=run_tags(experiment, uri),
            resolved_yaml=experiment.resolved_yaml(),
            retry_budget_s=experiment.tracking.retry_budget_s,
            max_queued_rows=experiment.tracking.max_queued_rows,
        )
        say(f"MLflow run {tracker.run_id} in experiment "
            f"'{experiment.tracking.experiment}' at {redact_uri(uri)}")

    t_start = time.perf_counter()
    loop: TrainingLoop | None = None
    checkpoint_path: str | None = None

    def run() -> None:
        nonlocal loop, checkpoint_path
        algo = config.build_algo()
        try:
            loop = TrainingLoop(experiment, algo, tracker=tracker, say=say, started_at=t_start,
                                should_stop=lambda: stop.requested)
            for _row in loop.iterations():
                pass
            checkpoint_path = _save_checkpoint(algo, experiment, tracker)
        finally:
            algo.stop()
        if loop.stopped:
            killed = f"; MLflow run {tracker.run_id} marked KILLED" if tracker else ""
            stop.raise_if_requested(
                f"at {loop.state.steps:,} env steps; checkpoint {checkpoint_path}{killed}")

    if tracker:
        with tracker:
            run()
            tracker.set_tags({"final_env_steps": loop.state.steps})
    else:
        run()
    wall = time.perf_counter() - t_start
    state = loop.state
    return TrainResult(
        run_id=tracker.run_id if tracker else None,
        env_steps=state.steps,
        num_updates=state.updates,
        wall_s=wall,
        env_steps_per_s=state.steps / max(wall, 1e-9),
        final_eval_return=state.eval_metrics.get("eval/episode_return_mean"),
        checkpoint=checkpoint_path,
        history=loop.history,
        mlflow_ui=runs_table_url(uri, tracker.experiment_id) if tracker else None,
    )


def _save_checkpoint(algo: Any, experiment: Experiment, tracker: RunTracker | None) -> str:
    name = experiment.run_name + (f"-{tracker.run_id[:8]}" if tracker else "")
    path = (Path(experiment.tracking.checkpoint_dir) / name).resolve()
    path.mkdir(parents=True, exist_ok=True)
    algo.save_to_path(str(path))
    write_checkpoint_files(
        path, algo, experiment,
        run_id=tracker.run_id if tracker else None,
        tracking_uri=redact_uri(tracker.uri) if tracker else None,
    )
    if tracker and experiment.tracking.log_checkpoint:
        tracker.log_artifacts(path, "checkpoint")
    return str(path)
