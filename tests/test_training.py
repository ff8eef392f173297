"""End to end: a real SAC training through RLlib, logged to a real MLflow tracking server and
read back; and a learning test on Pendulum-v1."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mlflow
import pytest
import yaml
from mlflow.tracking import MlflowClient

from conftest import PENDULUM_BACKBONE
from lle_service.config import Experiment
from lle_service.orchestration.training import train

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]


def search_runs(uri: str, experiment: str):
    mlflow.set_tracking_uri(uri)
    return mlflow.search_runs(experiment_names=[experiment], output_format="list")


def tiny_experiment(**overrides) -> Experiment:
    data = {
        "env": "Pendulum-v1", "method": "sac", "seed": 1,
        "protocol": {"preset": "default", "learning_starts": 400, "batch_size": 64},
        "sac": {"feature_dim": 32, "encoder_hidden": [64], "actor_hidden": [64, 64],
                "critic_hidden": [64, 64]},
        "stop": {"env_steps": 1000},
        "eval": {"interval_env_steps": 500, "episodes": 2},
        "tracking": {"experiment": "test-training", "log_every_env_steps": 200,
                     "tags": {"suite": "pytest"}},
    }
    for key, value in overrides.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return Experiment.model_validate(data)


def test_sac_run_is_logged_to_mlflow_server_and_read_back(ray_local, mlflow_server, in_tmp_cwd):
    exp = tiny_experiment(sac={"num_env_runners": 1})  # sample in a remote env runner
    lines: list[str] = []
    result = train(exp, tracking_uri=mlflow_server, progress=lines.append)
    assert result.env_steps >= 1000 and result.num_updates >= 600
    assert any("env steps" in line and "ETA" in line for line in lines)

    runs = search_runs(mlflow_server, "test-training")
    assert [r.info.run_id for r in runs] == [result.run_id]
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.tags["env"] == "Pendulum-v1" and run.data.tags["method"] == "sac"
    assert run.data.tags["seed"] == "1" and run.data.tags["suite"] == "pytest"
    assert run.data.tags["hardware.cpu"]
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    assert run.data.tags["provenance.git_commit"] == head  # issue 15: provenance on every run
    assert run.data.tags["provenance.git_dirty"] in ("true", "false")
    assert run.data.tags["version.ray"] == "2.60.0"
    params = run.data.params
    assert params["protocol.batch_size"] == "64"
    assert params["sac.encoder_hidden"] == "[64]"
    assert params["stop.env_steps"] == "1000"
    assert "tracking.uri" not in params

    client = MlflowClient(tracking_uri=mlflow_server)
    history = client.get_metric_history(result.run_id, "train/episode_return_mean")
    steps = [m.step for m in history]
    assert steps == sorted(steps) and steps[-1] >= 1000 and len(steps) >= 4
    for name in ("learner/critic_loss", "learner/actor_loss", "learner/alpha",
                 "perf/env_steps_per_s", "perf/updates_per_s", "eval/episode_return_mean"):
        assert client.get_metric_history(result.run_id, name), name
    # One Polyak step per critic update (default protocol): the counters agree.
    critic = client.get_metric_history(result.run_id, "learner/num_critic_updates")[-1].value
    target = client.get_metric_history(result.run_id, "learner/num_target_updates")[-1].value
    assert critic == target == result.num_updates

    artifacts = {a.path for a in client.list_artifacts(result.run_id)}
    assert {"config", "checkpoint"} <= artifacts
    resolved = yaml.safe_load(
        Path(client.download_artifacts(result.run_id, "config/resolved.yaml")).read_text()
    )
    assert Experiment.model_validate(resolved) == exp
    assert client.list_artifacts(result.run_id, "checkpoint")


def test_failed_run_is_marked_failed(ray_local, mlflow_server, in_tmp_cwd, monkeypatch):
    from rllib_models.sac_algorithm import BackboneSAC

    def broken(self):
        raise RuntimeError("env exploded")

    monkeypatch.setattr(BackboneSAC, "training_step", broken)
    exp = tiny_experiment(tracking={"experiment": "test-failed"})
    with pytest.raises(RuntimeError, match="env exploded"):
        train(exp, tracking_uri=mlflow_server, progress=None)
    (run,) = search_runs(mlflow_server, "test-failed")
    assert run.info.status == "FAILED"
    assert "env exploded" in run.data.tags["error"]


def test_cli_train_quickstart_defaults_to_sqlite_in_cwd(in_tmp_cwd):
    """The README's main job, shortened: `lle-service train` with no tracking flags
    writes ./mlflow.db and ./mlartifacts. 1,100 env steps in iterations of 100: the file's
    1,000 warm-up steps, then 100 updates (at its 1,000-step iterations the run would
    go on to 2,000 steps: 1,000 updates, 25 s more)."""
    res = subprocess.run(
        [sys.executable, "-m", "lle_service.cli", "train",
         str(REPO / "tune_configs" / "quickstart.yaml"),
         "--set", "stop.env_steps=1100", "--set", "tracking.log_every_env_steps=100",
         "--set", "eval.interval_env_steps=0", "--set", "eval.episodes=1"],
        capture_output=True, text=True, timeout=600, cwd=in_tmp_cwd,
        env={**__import__("os").environ, "MLFLOW_TRACKING_URI": ""},
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert "env steps 1,100/1,100" in res.stdout
    assert json.loads(res.stdout[res.stdout.index("{"):])["updates"] == 100
    assert (in_tmp_cwd / "mlflow.db").exists()
    runs = search_runs(f"sqlite:///{in_tmp_cwd / 'mlflow.db'}", "quickstart")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert runs[0].info.artifact_uri.startswith((in_tmp_cwd / "mlartifacts").as_uri())


def test_sac_learns_pendulum(ray_local, in_tmp_cwd):
    """SAC on the shared backbone solves Pendulum-v1: deterministic-policy return over 10
    episodes above -400 after 5,000 env steps (1,000 random warm-up), on the small backbone
    SAC-LLE's learning test uses (`PENDULUM_BACKBONE`; the default d = 128 one costs
    3x the time for the same question). Measured curve, this configuration with eval every
    1,000 steps: seed 0 -1159, -1656, -824, -156, -149, -147, -146, -146 at 1,000 ... 8,000
    steps; seed 1 -1210, -1660, -722, -181, -173, -170, -167, -165: solved (about -150; the
    random policy is about -1200) from 4,000 steps on, so -400 at 5,000 leaves a margin of
    over 200 on curves that moved by under 20 from 4,000 to 8,000 steps."""
    exp = Experiment.model_validate({
        "env": "Pendulum-v1", "method": "sac", "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 1000, "batch_size": 128},
        "sac": PENDULUM_BACKBONE,
        "stop": {"env_steps": 5000},
        "eval": {"interval_env_steps": 0, "episodes": 10},
        "tracking": {"enabled": False},
    })
    result = train(exp, progress=None)
    assert result.final_eval_return is not None
    assert result.final_eval_return > -400, result.final_eval_return
