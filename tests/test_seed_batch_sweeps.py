"""Batched trials (``seeds_per_trial`` > 1) in real Ray Tune sweeps, against a real MLflow
server: a seed's run has exactly the params, tags (plus the batch's two) and metrics of the
unbatched run of that seed, and its own checkpoint that ``load_checkpoint`` and
``RLModule.from_checkpoint`` read; a batched trial that fails is retried from its checkpoint
and ends with the updates an uninterrupted trial has; ASHA and the median rule stop a whole
batch; Optuna's suggestions run on every seed of a batch. (SIGINT and resume of a batched
sweep: tests/test_security_signals.py.)"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from conftest import tiny_sweep_base
from lle_service.config import Sweep

pytestmark = pytest.mark.integration

TINY_BASE = tiny_sweep_base(learning_starts=100, eval_every=200, log_every=100)


def run(sweep: dict, uri: str, storage: Path):
    from lle_service.orchestration.sweep.driver import run_sweep

    t0 = time.monotonic()
    result = run_sweep(Sweep.model_validate(sweep), tracking_uri=uri, storage=str(storage),
                       say=lambda line: None)
    print(f"{sweep['name']}: {time.monotonic() - t0:.0f} s")
    return result


def runs_by_seed(uri: str, name: str) -> dict[str, object]:
    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name(name)
    return {r.data.tags["seed"]: r for r in client.search_runs([experiment.experiment_id])}


def steps(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return [(m.step, m.value) for m in sorted(client.get_metric_history(run_id, key),
                                               key=lambda m: m.step)]


def test_a_batched_seed_logs_what_its_unbatched_run_logs(ray_local, mlflow_server, tmp_path):
    """Three seeds of SAC-LLE unbatched (three trials) and batched two at a time (two
    trials: [0, 1] and [2])."""
    base = {**TINY_BASE, "method": "sac_lle", "stop": {"env_steps": 400},
            "protocol": {**TINY_BASE["protocol"], "lle_batch_size": 64},
            "lle": {"token_size": 8, "n_max_w": 5, "n_max_z": 5, "update_interval": 100}}
    plain = run({"name": "plain-seeds", "base": base, "grid": {"seed": [0, 1, 2]}},
                mlflow_server, tmp_path / "tune")
    batched = run({"name": "batched-seeds", "base": base, "grid": {"seed": [0, 1, 2]},
                   "seeds_per_trial": 2}, mlflow_server, tmp_path / "tune")
    assert plain.ok and batched.ok
    assert len(plain.trials) == 3 and len(batched.trials) == 2
    assert sorted(len(t["mlflow_run_ids"]) for t in batched.trials) == [1, 2]
    assert sorted(t["trial"] for t in batched.trials) == [
        "Pendulum-v1-sac_lle-s0,1", "Pendulum-v1-sac_lle-s2"]
    client = MlflowClient(tracking_uri=mlflow_server)
    ones, batch = runs_by_seed(mlflow_server, "plain-seeds"), runs_by_seed(mlflow_server,
                                                                          "batched-seeds")
    assert sorted(batch) == sorted(ones) == ["0", "1", "2"]
    for seed, one in ones.items():
        run_ = batch[seed]
        assert run_.info.status == one.info.status == "FINISHED"
        assert run_.info.run_name == one.info.run_name == f"Pendulum-v1-sac_lle-s{seed}"
        assert run_.data.params == {**one.data.params,
                                    "tracking.experiment": "batched-seeds"}
        assert set(run_.data.tags) - set(one.data.tags) == {"seed_batch.size",
                                                             "seed_batch.trial"}
        assert set(one.data.tags) <= set(run_.data.tags)
        assert run_.data.tags["seed_batch.size"] == ("1" if seed == "2" else "2")
        assert run_.data.tags["seed_batch.trial"] == run_.data.tags["trial_id"]
        assert set(run_.data.metrics) == set(one.data.metrics)
        assert any(k.startswith("lle/") for k in run_.data.metrics)
        for key in ("env_steps", "updates", "eval/episode_return_mean"):
            assert ([s for s, _ in steps(client, run_.info.run_id, key)]
                    == [s for s, _ in steps(client, one.info.run_id, key)]), key
        assert steps(client, run_.info.run_id, "updates")[-1][1] == 300  # 400 - 100 warm-up
        # Every row's rate is one round's: its first row's clock starts before the batch's
        # first iteration (not after it: a rate of ~1e8 env steps/s).
        rates = [v for _, v in steps(client, run_.info.run_id, "perf/env_steps_per_s")]
        assert 0 < min(rates) and max(rates) < 20_000, rates
    # Each seed's own checkpoint, logged to its own run: the weights-only files and RLlib's.
    from ray.rllib.core.rl_module.rl_module import RLModule

    from lle_service.checkpoints import load_checkpoint

    weights = {}
    for seed, run_ in batch.items():
        path = Path(client.download_artifacts(run_.info.run_id, "checkpoint", str(tmp_path)))
        module, experiment, meta = load_checkpoint(path)
        assert experiment.seed == int(seed) and meta["run_id"] == run_.info.run_id
        rllib = RLModule.from_checkpoint(str(path / "rl_module"))
        assert type(rllib) is type(module)
        state = rllib.state_dict()
        assert all((state[k] == v).all() for k, v in module.state_dict().items() if k in state)
        weights[seed] = module.state_dict()["encoder.0.weight"]
    assert not (weights["0"] == weights["1"]).all()


def test_a_failed_batched_trial_resumes_with_the_updates_of_an_uninterrupted_one(
        mlflow_server, tmp_path):
    """Two seeds in one trial whose env raises once at step 350: Tune retries the trial
    from its checkpoint at 300 env steps, both runs continue in place, the empty buffers
    are refilled with 100 policy steps that do not count, and both end at 600 env steps
    with the 500 updates an uninterrupted trial makes (600 - 100 warm-up)."""
    marker = tmp_path / "once.marker"
    env = {"name": "FlakyPendulum-v1",
           "options": {"marker": str(marker), "fail_at_step": 350, "fail_times": 1}}
    sweep = {"name": "batched-flaky",
             "base": {**TINY_BASE, "env": env, "method": "sac", "stop": {"env_steps": 600},
                      "eval": {"interval_env_steps": 0, "episodes": 1}},
             "grid": {"seed": [0, 1]}, "seeds_per_trial": 2,
             "checkpoint": {"every_iterations": 1}, "max_failures": 1}
    path = tmp_path / "sweep.yaml"
    path.write_text(json.dumps(sweep))
    environ = {k: v for k, v in __import__("os").environ.items()
               if k not in ("RAY_ADDRESS", "MLFLOW_TRACKING_URI")}
    res = subprocess.run([sys.executable, "-m", "lle_service.cli", "sweep", str(path),
                          "--tracking-uri", mlflow_server, "--storage", str(tmp_path / "tune")],
                         cwd=tmp_path, env=environ, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert len(marker.read_text().splitlines()) == 1
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = runs_by_seed(mlflow_server, "batched-flaky")
    assert sorted(runs) == ["0", "1"]
    for run_ in runs.values():
        assert run_.info.status == "FINISHED"
        assert run_.data.tags["tune.num_restores"] == "1"
        assert run_.data.tags["tune.restored_from_env_steps"] == "300"
        assert run_.data.tags["lle_service.refilled_env_steps"] == "100"
        series = steps(client, run_.info.run_id, "updates")
        env_steps = [s for s, _ in series]
        assert env_steps == sorted(set(env_steps)) and env_steps[-1] == 600
        assert series[-1][1] == 500
        assert dict(series)[400] == 300  # the first row after the restore: no refill count


SCHEDULED = {
    "name": "batched-scheduled",
    "base": TINY_BASE,
    "grid": {"seed": [0, 1]},
    "seeds_per_trial": 2,
    # The short horizon (returns near -300 after 200 env steps) and the long one (near
    # -1,000) of tests/test_search.py's ASHA sweep: a scheduler stops the long one's batch.
    "search": {"num_samples": 2, "seed": 1, "space": {
        "protocol.horizon": {"choice": [50, 200]},
        "sac.tau": {"loguniform": [0.002, 0.02]}}},
    "max_concurrent_trials": 1,
    "checkpoint": {"every_iterations": 2},
}


@pytest.mark.parametrize("scheduler", [
    {"type": "asha", "grace_env_steps": 200, "reduction_factor": 2},
    {"type": "median", "grace_env_steps": 200, "min_samples_required": 1},
])
def test_a_scheduler_stops_a_whole_batch(ray_local, mlflow_server, tmp_path, scheduler):
    name = f"batched-{scheduler['type']}"
    result = run({**SCHEDULED, "name": name, "scheduler": scheduler}, mlflow_server,
                 tmp_path / "tune")
    assert result.ok and len(result.trials) == 2, result.trials
    client = MlflowClient(tracking_uri=mlflow_server)
    experiment = client.get_experiment_by_name(name)
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == 4
    by_horizon: dict[int, list] = {}
    for r in runs:
        by_horizon.setdefault(json.loads(r.data.tags["sampled.protocol.horizon"]), []).append(r)
    long, short = by_horizon[200], by_horizon[50]
    assert sorted(r.data.tags["seed"] for r in long) == ["0", "1"]
    assert len({r.data.tags["trial_id"] for r in long}) == 1  # one trial, both seeds
    for r in long:
        assert r.info.status == "KILLED"
        assert r.data.tags["lle_service.end_reason"] == "early_stopped"
        assert r.data.tags["lle_service.early_stopped_by"] == scheduler["type"]
        assert r.data.tags["lle_service.stopped_at_env_steps"] == "200"
    for r in short:
        assert r.info.status == "FINISHED" and r.data.tags["final_env_steps"] == "400"
    stopped = [t for t in result.trials if t["early_stopped"]]
    assert len(stopped) == 1 and set(stopped[0]["mlflow_run_ids"]) == {
        r.info.run_id for r in long}


def test_optuna_runs_each_suggestion_on_every_seed_of_a_batch(ray_local, mlflow_server,
                                                                tmp_path):
    """Two Optuna suggestions, each one trial of two seeds: four runs, each configuration on
    both seeds, one trial each (the study is told the batch's mean)."""
    sweep = {"name": "batched-optuna", "base": {**TINY_BASE, "stop": {"env_steps": 300}},
             "grid": {"seed": [0, 1]}, "seeds_per_trial": 2,
             "search": {"algorithm": "optuna", "num_samples": 2, "seed": 0,
                        "space": {"sac.tau": {"loguniform": [0.001, 0.05]}}},
             "max_concurrent_trials": 1}
    result = run(sweep, mlflow_server, tmp_path / "tune")
    assert result.ok and len(result.trials) == 2
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = client.search_runs([client.get_experiment_by_name("batched-optuna").experiment_id])
    assert len(runs) == 4 and {r.info.status for r in runs} == {"FINISHED"}
    configs: dict[str, list] = {}
    for r in runs:
        configs.setdefault(r.data.tags["search.config_id"], []).append(r)
    assert len(configs) == 2
    for group in configs.values():
        assert sorted(r.data.tags["seed"] for r in group) == ["0", "1"]
        assert len({r.data.tags["trial_id"] for r in group}) == 1
        assert len({r.data.params["sac.tau"] for r in group}) == 1
