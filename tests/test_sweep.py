"""`lle-service sweep`: the shipped sweep files, grid -> Tune trials, bad files failing before
anything starts, and a real 2 methods x 2 seeds sweep on Ray Tune logged to a real MLflow
server."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import mlflow
import pytest
import yaml
from mlflow.tracking import MlflowClient

from lle_service.config import Experiment, Sweep, load_config
from lle_service.config.methods import METHODS
from lle_service.orchestration.sweep.driver import run_sweep
from lle_service.orchestration.sweep.specs import (
    point_experiment,
    trial_experiment,
    trial_resources,
    trial_specs,
)

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "tune_configs"
PAPER_SEEDS = list(range(10))

TINY_BASE = {
    "env": "Pendulum-v1",
    "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32,
                 "lle_batch_size": 64},
    "sac": {"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
            "critic_hidden": [32], "buffer_size": 5000},
    "lle": {"token_size": 8, "n_max_w": 5, "n_max_z": 5},
    "stop": {"env_steps": 400},
    "eval": {"interval_env_steps": 0, "episodes": 1},
    "tracking": {"log_every_env_steps": 100},
}


def tiny_sweep(name: str, **grid) -> Sweep:
    return Sweep.model_validate({"name": name, "base": TINY_BASE,
                                 "grid": grid or {"method": ["sac", "sac_lle"], "seed": [0, 1]},
                                 "checkpoint": {"every_iterations": 1}})


def run_cli(*args: str, cwd: Path, timeout: int = 600, env: dict | None = None):
    return subprocess.run([sys.executable, "-m", "lle_service.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, env=env)


# --------------------------------------------------------------------------------------
# Sweep files
# --------------------------------------------------------------------------------------


def sweep_file(name: str) -> Sweep:
    config = load_config(CONFIGS / name)
    assert isinstance(config, Sweep), name
    return config


def test_every_sweep_file_validates_with_the_cli():
    files = sorted(str(p) for p in CONFIGS.glob("*.yaml"))
    res = run_cli("validate", *files, cwd=REPO, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("OK ") == len(files)
    for name in ("quickstart.yaml", "quickstart_sweep.yaml", "paper_robosuite.yaml",
                 "paper_dexgym.yaml", "fusion_ablation.yaml", "regularizer_ablation.yaml",
                 "sensitivity_lift.yaml"):
        assert (CONFIGS / name).exists(), name
    assert isinstance(load_config(CONFIGS / "quickstart.yaml"), Experiment)  # `train` file


def test_quickstart_sweep_is_two_methods_by_two_seeds_on_pendulum():
    sweep = sweep_file("quickstart_sweep.yaml")
    experiments = sweep.expand()
    assert {(e.method, e.seed) for e in experiments} == {
        ("sac", 0), ("sac", 1), ("sac_lle", 0), ("sac_lle", 1)}
    assert {e.env.name for e in experiments} == {"Pendulum-v1"}
    assert all(e.lle.token_size > 1 for e in experiments)  # the CPU preset groups tokens


@pytest.mark.parametrize("name, envs, protocol", [
    ("paper_robosuite.yaml", {"Lift", "NutAssembly", "PickPlace", "Stack"}, "robosuite"),
    ("paper_dexgym.yaml", None, "default"),
])
def test_paper_sweeps_cover_every_method_and_ten_seeds(name, envs, protocol):
    sweep = sweep_file(name)
    experiments = sweep.expand()
    assert set(sweep.grid.method) == set(METHODS), "every method of lle_service/methods.py"
    assert sweep.grid.seed == PAPER_SEEDS
    assert {e.protocol.preset for e in experiments} == {protocol}
    names = {e.env.name for e in experiments}
    if envs is not None:
        assert names == envs
    else:  # the Dexterous Gym catch tasks, as `lle-service envs` names them
        assert names and all("Catch" in n and n.endswith("-v0") for n in names)
        assert {n.split("Catch")[0] for n in names} == {"Block", "Egg", "Pen"}
        assert {"CatchOverarm", "CatchUnderarm"} == {
            "Catch" + n.split("Catch")[1].removesuffix("-v0") for n in names}
    assert len(experiments) == len(names) * len(METHODS) * 10


def test_ablation_and_sensitivity_sweeps():
    fusion = sweep_file("fusion_ablation.yaml")
    assert set(fusion.grid.method) == {"sac_lle", "concat", "mlp_fusion", "scalar_gate"}
    regularizer = sweep_file("regularizer_ablation.yaml")
    assert set(regularizer.grid.method) == {"sac_lle", "no_regularizer"}
    sensitivity = sweep_file("sensitivity_lift.yaml")
    experiments = sensitivity.expand()
    assert {e.env.name for e in experiments} == {"Lift"}
    assert {e.method for e in experiments} == {"sac_lle"}
    varied = {path for variant in sensitivity.grid.variants for path in variant}
    # Only settings that change the computation (issue 13: eps_w / eps_z never do at the
    # paper's values, benchmarks/lle_solver.py); lr_w does under the base's GD solver.
    assert varied == {"lle.window", "lle.lr_z", "lle.lr_w"}
    assert all(e.lle.w_solver == "gradient_descent" for e in experiments)
    # One at a time: every grid point differs from the paper's values in at most one of them.
    default = Experiment.model_validate(sensitivity.base).lle
    for e in experiments:
        diffs = [k for k in ("eps_z", "eps_w", "window", "lr_z", "lr_w")
                 if getattr(e.lle, k) != getattr(default, k)]
        assert len(diffs) <= 1, diffs


# --------------------------------------------------------------------------------------
# Grid -> trials
# --------------------------------------------------------------------------------------


def test_trial_specs_label_points_and_use_the_sweeps_mlflow_experiment():
    sweep = Sweep.model_validate({
        "name": "labels", "base": {**TINY_BASE, "method": "sac_lle"},
        "grid": {"seed": [0, 1], "params": {"lle.window": [3, 5]},
                 "variants": [{}, {"lle.lr_z": 0.01}]},
    })
    specs = trial_specs(sweep)
    assert len(specs) == len(sweep.expand()) == 8
    labels = [s["label"] for s in specs]
    assert len(set(labels)) == 8
    assert "Pendulum-v1-sac_lle-s1-lle.window=3-lle.lr_z=0.01" in labels
    for spec in specs:
        assert spec["experiment"]["tracking"]["experiment"] == "labels"
        assert spec["experiment"]["tracking"]["run_name"] == spec["label"]
    # A Tune trial rebuilds exactly its grid point from its config.
    label, exp = trial_experiment(
        {"seed": 1, "lle.window": 3, "variants": {"lle.lr_z": 0.01}},
        {"name": "labels", "base": json.dumps(sweep.base),
         "axes": ["seed", "lle.window", "variants"]})
    assert exp.seed == 1 and exp.lle.window == 3 and exp.lle.lr_z == 0.01
    assert label == "Pendulum-v1-sac_lle-s1-lle.window=3-lle.lr_z=0.01"


def test_trial_placement_reserves_the_env_runners():
    base = {**TINY_BASE, "method": "sac", "sac": {**TINY_BASE["sac"], "num_env_runners": 2}}
    meta = {"name": "pg", "base": json.dumps(base), "axes": ["seed"]}
    pgf = trial_resources(1.5, 0.5, meta)({"seed": 0})
    assert pgf.bundles == [{"CPU": 1.5, "GPU": 0.5}, {"CPU": 1.0}, {"CPU": 1.0}]
    _, exp = point_experiment("pg", base, {"seed": 0})
    assert exp.sac.num_env_runners == 2


def test_bad_sweep_fails_before_any_trial_starts(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(textwrap.dedent("""\
        name: bad-sweep
        base:
          env: Pendulum-v1
          sac: {tau: 7}
          stop: {env_steps: 10000}
        grid:
          method: [sac, not_a_method]
          seed: [0]
        checkpoint: {every_iterations: 0}
    """))
    res = run_cli("sweep", str(bad), cwd=tmp_path, timeout=120)
    assert res.returncode == 2, res.stdout + res.stderr
    lines = res.stderr.strip().splitlines()
    assert any(line.startswith(f"{bad}:9: checkpoint.every_iterations:") for line in lines), lines
    assert not (tmp_path / "ray_results").exists() and not (tmp_path / "mlflow.db").exists()
    assert "Trial" not in res.stdout

    bad.write_text(bad.read_text().replace("every_iterations: 0", "every_iterations: 1"))
    res = run_cli("sweep", str(bad), cwd=tmp_path, timeout=120)
    assert res.returncode == 2
    errors = res.stderr
    assert "base.sac.tau" in errors and "not_a_method" in errors, errors
    assert not (tmp_path / "ray_results").exists() and not (tmp_path / "mlflow.db").exists()

    # `submit` validates here too, before contacting any cluster (nothing listens on :9).
    res = run_cli("submit", str(bad), "--address", "http://127.0.0.1:9", cwd=tmp_path,
                  timeout=120)
    assert res.returncode == 2 and "base.sac.tau" in res.stderr, res.stderr
    # An experiment file is not a sweep.
    res = run_cli("sweep", str(CONFIGS / "quickstart.yaml"), cwd=tmp_path, timeout=120)
    assert res.returncode == 2 and "lle-service train" in res.stderr


# --------------------------------------------------------------------------------------
# A real sweep
# --------------------------------------------------------------------------------------


@pytest.mark.integration
def test_sweep_runs_four_trials_with_one_tagged_mlflow_run_each(
    ray_local, mlflow_server, in_tmp_cwd
):
    sweep = tiny_sweep("test-sweep-4")
    lines: list[str] = []
    result = run_sweep(sweep, tracking_uri=mlflow_server, storage=str(in_tmp_cwd / "tune"),
                       say=lines.append)
    assert result.ok, result.trials
    assert len(result.trials) == 4
    assert {t["status"] for t in result.trials} == {"TERMINATED"}
    assert all(t["env_steps"] >= 400 for t in result.trials)

    mlflow.set_tracking_uri(mlflow_server)
    runs = mlflow.search_runs(experiment_names=["test-sweep-4"], output_format="list")
    assert len(runs) == 4
    assert {r.info.run_id for r in runs} == {t["mlflow_run_id"] for t in result.trials}
    assert {(r.data.tags["method"], r.data.tags["seed"]) for r in runs} == {
        ("sac", "0"), ("sac", "1"), ("sac_lle", "0"), ("sac_lle", "1")}
    client = MlflowClient(tracking_uri=mlflow_server)
    for run in runs:
        tags = run.data.tags
        assert run.info.status == "FINISHED"
        assert tags["sweep_id"] == result.sweep_id and tags["env"] == "Pendulum-v1"
        assert tags["trial_id"] in {t["trial_id"] for t in result.trials}
        assert run.data.params["stop.env_steps"] == "400"
        # Issue 15: sweep trials carry the provenance tags (the trial's commit = this checkout's).
        assert tags["provenance.git_commit"] == subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
            check=True).stdout.strip()
        assert tags["version.torch"] and tags["hardware.cpu"]
        steps = [m.step for m in client.get_metric_history(run.info.run_id, "env_steps")]
        assert steps == sorted(set(steps)) and steps[-1] >= 400
        assert client.get_metric_history(run.info.run_id, "learner/critic_loss")
        artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
        assert {"config", "checkpoint"} <= artifacts
        resolved = yaml.safe_load(Path(client.download_artifacts(
            run.info.run_id, "config/resolved.yaml")).read_text())
        assert resolved["tracking"]["experiment"] == "test-sweep-4"
    # The Tune experiment holds the sweep's record and, in each trial's own folder, the
    # checkpoint of its last iteration (one folder per trial id, none without one).
    exp_dir = in_tmp_cwd / "tune" / result.sweep_id
    assert (exp_dir / "lle_sweep.json").exists()
    folders = [d for d in exp_dir.iterdir() if d.is_dir()]
    trial_dirs = {t["trial_id"]: [d for d in folders if d.name.endswith("_" + t["trial_id"])]
                  for t in result.trials}
    assert all(len(found) == 1 for found in trial_dirs.values()), trial_dirs
    trial_dirs = {trial_id: found[0] for trial_id, found in trial_dirs.items()}
    for trial_id, folder in trial_dirs.items():
        checkpoints = sorted(folder.glob("checkpoint_*"))
        assert checkpoints, f"trial {trial_id} has no checkpoint"
        state = json.loads((checkpoints[-1] / "trial_state.json").read_text())
        assert state["trial_id"] == trial_id
        assert state["loop"]["steps"] >= 400  # the final checkpoint, after the last step
