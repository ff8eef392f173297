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
    assert run.data.tags["provenance.git_commit"] == head  # provenance on every run
    assert run.data.tags["provenance.git_dirty"] in ("true", "false")
    assert run.data.tags["version.ray"] == "2.60.0"
    params = run.data.params
    assert params["protocol.batch_size"] == "64"
    assert params["sac.encoder_hidden"] == "[64]"
    assert params["stop.env_steps"] == "1000"
    assert "tracking.uri" not in params
    # The link `train` prints opens MLflow's UI on the experiment's runs table, in the saved
    # view whose columns (test_the_experiment_... below) are what this run logged.
    experiment = MlflowClient(tracking_uri=mlflow_server).get_experiment(
        run.info.experiment_id)
    assert result.mlflow_ui == (f"{mlflow_server}/#/experiments/{experiment.experiment_id}/runs"
                                "?workflowType=machine_learning&viewStateShareKey=lle-service")
    view = json.loads(experiment.tags["mlflow.sharedViewState.lle-service"])
    logged = {"tags": run.data.tags, "metrics": run.data.metrics}
    for column in json.loads(view["state"])["selectedColumns"]:
        kind, key = column.split(".", 1)
        assert key.strip("`") in logged[kind], column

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
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    assert summary["updates"] == 100
    assert (in_tmp_cwd / "mlflow.db").exists()
    runs = search_runs(f"sqlite:///{in_tmp_cwd / 'mlflow.db'}", "quickstart")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert runs[0].info.artifact_uri.startswith((in_tmp_cwd / "mlartifacts").as_uri())
    # No server: the link is where `mlflow ui` (the README's command) serves the file.
    assert summary["mlflow_ui"] == (
        f"http://127.0.0.1:5000/#/experiments/{runs[0].info.experiment_id}/runs"
        "?workflowType=machine_learning&viewStateShareKey=lle-service")


def test_the_experiment_opens_on_its_runs_table_in_mlflow_ui(mlflow_server):
    """MLflow 3.18's UI opens every experiment in its GenAI view (traces, judges; the runs
    a click away, without a metric column): its workflow switch decides, per browser, and
    the URL parameter workflowType=machine_learning sets it. What the service stores in the
    experiment it creates (or reuses): the saved view of the runs table that the link
    opens (``viewStateShareKey``), in the form the UI's "Save view" writes and its loader
    parses (a string name, a number createdAt, the table's state as a JSON string),
    showing method, seed, env steps and the evaluation return first; and the runs kind
    for UIs without that switch. benchmarks/ui_screenshots.py checks in Chromium that
    the UI shows these columns."""
    from lle_service.report.data import REPORT_VIEW
    from lle_service.tracking import ensure_experiment, runs_table_url

    client = MlflowClient(tracking_uri=mlflow_server)
    experiment_id = ensure_experiment(client, "test-ui-view", description="trials")
    tags = client.get_experiment(experiment_id).tags
    assert tags["mlflow.experimentKind"] == "custom_model_development"
    assert tags["mlflow.note.content"] == "trials"
    view = json.loads(tags["mlflow.sharedViewState.lle-service"])
    assert isinstance(view["name"], str) and isinstance(view["createdAt"], int)
    state = json.loads(view["state"])
    assert state["selectedColumns"][:4] == ["tags.`method`", "tags.`seed`",
                                            "metrics.`env_steps`",
                                            "metrics.`eval/episode_return_mean`"]
    assert state["columnOrder"] == state["selectedColumns"]
    assert set(state["columnWidths"]) == set(state["selectedColumns"])
    assert runs_table_url(mlflow_server, experiment_id) == (
        f"{mlflow_server}/#/experiments/{experiment_id}/runs"
        "?workflowType=machine_learning&viewStateShareKey=lle-service")
    # The link never carries a tracking URI's credentials.
    assert runs_table_url("https://alice:s3cret@mlflow.example.org/", "7") == (
        "https://mlflow.example.org/#/experiments/7/runs"
        "?workflowType=machine_learning&viewStateShareKey=lle-service")

    # Reused: a view the user saved over ours (the UI's "Update view") and a kind the user
    # chose stay; a -reports experiment gets its own columns.
    mine = json.dumps({"name": "mine", "createdAt": 1, "state": "{}"})
    client.set_experiment_tag(experiment_id, "mlflow.sharedViewState.lle-service", mine)
    client.set_experiment_tag(experiment_id, "mlflow.experimentKind", "genai_development")
    assert ensure_experiment(client, "test-ui-view") == experiment_id
    tags = client.get_experiment(experiment_id).tags
    assert tags["mlflow.sharedViewState.lle-service"] == mine
    assert tags["mlflow.experimentKind"] == "genai_development"
    reports = client.get_experiment(ensure_experiment(client, "test-ui-view-reports",
                                                      view=REPORT_VIEW))
    state = json.loads(json.loads(reports.tags["mlflow.sharedViewState.lle-service"])["state"])
    assert state["selectedColumns"] == ["tags.`lle_service.report.source`"]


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


def test_a_gymnasium_robotics_task_by_its_id_trains_and_logs_its_success(
        ray_local, mlflow_server, in_tmp_cwd):
    """gymnasium:FetchReachDense-v4 (a Gymnasium id; gymnasium-robotics is imported on demand,
    and validation builds it once in a child process) trains 300 env steps through RLlib: its
    Dict observation flattened to 16 values, its float is_success logged as train/ and
    eval/success_rate, like the built-in tasks' flag."""
    exp = tiny_experiment(
        env="gymnasium:FetchReachDense-v4",
        protocol={"learning_starts": 200, "batch_size": 32},
        sac={"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
             "critic_hidden": [32], "num_env_runners": 0},
        stop={"env_steps": 300}, eval={"interval_env_steps": 0, "episodes": 2},
        tracking={"experiment": "test-gymnasium-id", "log_every_env_steps": 100})
    result = train(exp, tracking_uri=mlflow_server, progress=None)
    assert result.env_steps >= 300 and result.num_updates >= 100
    (run,) = search_runs(mlflow_server, "test-gymnasium-id")
    assert run.info.status == "FINISHED"
    assert run.data.tags["env"] == "gymnasium:FetchReachDense-v4"
    client = MlflowClient(tracking_uri=mlflow_server)
    for name in ("train/success_rate", "eval/success_rate"):
        values = [m.value for m in client.get_metric_history(result.run_id, name)]
        assert values and all(0.0 <= v <= 1.0 for v in values), name
    assert client.get_metric_history(result.run_id, "eval/episode_len_mean")[-1].value == 50
