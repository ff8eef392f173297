"""`lle-service sweep`: the shipped sweep files, grid -> Tune trials, bad files failing before
anything starts, and a real 2 methods x 2 seeds sweep on Ray Tune logged to a real MLflow
server."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import mlflow
import pytest
import yaml
from mlflow.tracking import MlflowClient

from lle_service.config import Experiment, Sweep, load_config
from lle_service.config.methods import BUILTIN_METHODS
from lle_service.orchestration.sweep.driver import run_sweep
from lle_service.orchestration.sweep.progress import TABLE_WIDTH, trial_table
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
                 "sensitivity_lift.yaml", "tune_sac_lift.yaml", "sensitivity_sampled.yaml"):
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
    assert set(sweep.grid.method) == set(BUILTIN_METHODS), "every built-in method"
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
    assert len(experiments) == len(names) * len(BUILTIN_METHODS) * 10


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
    # Only settings that change the computation (eps_w / eps_z never do at the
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
# The console's trial table
# --------------------------------------------------------------------------------------

TABLE_HEADER = ["trial", "status", "env steps", "train return", "eval return", "env steps/s"]


def cells(line: str) -> list[str]:
    """The non-blank cells of a table line (columns are two or more spaces apart)."""
    return re.split(r"\s{2,}", line.strip())


def trial_tables(console: str, trials: int) -> list[list[str]]:
    """Every trial table printed on ``console``: its header and one line per trial."""
    lines = console.splitlines()
    return [lines[i:i + 1 + trials] for i, line in enumerate(lines)
            if line.startswith("trial ") and line.rstrip().endswith("env steps/s")]


def test_trial_table_leaves_what_is_not_measured_blank_and_fits_the_width():
    long_name = "Lift-sac_lle-s9" + "".join(f"-lle.axis{i}=0.001" for i in range(8)) + "-end"
    lines = trial_table([
        ("Pendulum-v1-sac-s0", "PENDING", {}),
        ("Pendulum-v1-sac_lle-s0", "RUNNING", {  # before its first evaluation
            "timesteps_total": 500, "episode_reward_mean": -1306.844,
            "eval_return": float("nan"), "env_steps_per_s": 483.1, "done_training": False}),
        (long_name, "TERMINATED", {
            "timesteps_total": 1_000_000, "episode_reward_mean": None,
            "eval_return": -130.456, "env_steps_per_s": 12.0}),
    ])
    header, pending, running, done = lines
    assert cells(header) == TABLE_HEADER
    assert all(len(line) <= TABLE_WIDTH for line in lines), lines
    assert cells(pending) == ["Pendulum-v1-sac-s0", "PENDING"]
    assert cells(running) == ["Pendulum-v1-sac_lle-s0", "RUNNING", "500", "-1306.84", "483.1"]
    column = header.index("eval return")
    assert running[column:column + len("eval return")].strip() == ""  # blank, not nan
    # A name too long for the width keeps its start and end; no train return yet: blank.
    name, status, *numbers = cells(done)
    assert len(long_name) > TABLE_WIDTH and "..." in name
    assert name.startswith("Lift-sac_lle-s9-lle.axis0") and name.endswith("axis7=0.001-end")
    assert (status, numbers) == ("TERMINATED", ["1,000,000", "-130.46", "12.0"])
    assert "nan" not in "\n".join(lines).lower()


def test_a_running_sweeps_table_shows_the_running_trials_first_in_grid_order():
    from types import SimpleNamespace

    from lle_service.orchestration.sweep.progress import shown_trials

    statuses = ["TERMINATED"] * 5 + ["RUNNING", "ERROR", "RUNNING"] + ["PENDING"] * 30
    trials = [SimpleNamespace(trial_id=f"abc_{i:05d}", status=status)
              for i, status in enumerate(statuses)]
    shown = shown_trials(trials, max_rows=6)
    # Both running, the failed one, then the first finished ones; no pending one fits.
    assert [t.trial_id for t in shown] == [f"abc_{i:05d}" for i in (0, 1, 2, 5, 6, 7)]
    assert shown_trials(trials[:6], max_rows=6) == trials[:6]


# --------------------------------------------------------------------------------------
# A real sweep
# --------------------------------------------------------------------------------------


@pytest.mark.integration
def test_sweep_runs_four_trials_with_one_tagged_mlflow_run_each(
    ray_local, mlflow_server, in_tmp_cwd, capfd
):
    sweep = tiny_sweep("test-sweep-4")
    lines: list[str] = []
    result = run_sweep(sweep, tracking_uri=mlflow_server, storage=str(in_tmp_cwd / "tune"),
                       say=lines.append)
    console = capfd.readouterr().out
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
    # The link the sweep's summary prints: MLflow's UI on these runs, in the service's view.
    assert result.mlflow_ui == (f"{mlflow_server}/#/experiments/{runs[0].info.experiment_id}"
                                "/runs?workflowType=machine_learning"
                                "&viewStateShareKey=lle-service")
    client = MlflowClient(tracking_uri=mlflow_server)
    for run in runs:
        tags = run.data.tags
        assert run.info.status == "FINISHED"
        assert tags["sweep_id"] == result.sweep_id and tags["env"] == "Pendulum-v1"
        assert tags["trial_id"] in {t["trial_id"] for t in result.trials}
        assert run.data.params["stop.env_steps"] == "400"
        # Sweep trials carry the provenance tags (the trial's commit = this checkout's).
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
        # The bookkeeping the console leaves out stays in the trial's Tune results.
        last = json.loads((folder / "result.json").read_text().splitlines()[-1])
        assert last["overhead/train_s"] > 0 and last["overhead/build_s"] > 0
        assert last["mlflow_run_id"] in {r.info.run_id for r in runs}

    # The console: Tune's trial table, no per-trial boxes of bookkeeping.
    for word in ("overhead/", "mlflow_run_id", "done_training", "started with configuration"):
        assert word not in console, (word, console[-4000:])
    tables = trial_tables(console, trials=4)
    assert tables, console[-4000:]
    labels = {t["trial"] for t in result.trials}
    for table in tables:
        assert cells(table[0]) == TABLE_HEADER, table
        assert all(len(line) <= TABLE_WIDTH for line in table), table
        assert "nan" not in "\n".join(table).lower(), table  # blank before an evaluation
        assert {cells(row)[0] for row in table[1:]} == labels, table
    # The last one (the sweep has ended) shows every trial's final figures, which are the
    # summary's.
    by_label = {t["trial"]: t for t in result.trials}
    for row in tables[-1][1:]:
        name, status, steps, train, evaluation, speed = cells(row)
        trial = by_label[name]
        assert status == "TERMINATED"
        assert int(steps.replace(",", "")) == trial["env_steps"]
        assert float(train) == pytest.approx(trial["train_return"], abs=0.006)
        assert float(evaluation) == pytest.approx(trial["eval_return"], abs=0.006)
        assert float(speed) > 0


@pytest.mark.integration
def test_a_sweep_over_a_gymnasium_id_and_a_robosuite_task_beyond_the_first_twelve(
        ray_local, mlflow_server, in_tmp_cwd):
    """Two trials, one per env of the grid: gymnasium:Reacher-v5 (a Gymnasium id, resolved
    again in its trial's process) and Door (a robosuite task beyond the original twelve),
    200 env steps each, the last 100 with updates (Door steps at ~30 a second: its steps,
    not what is asserted, were most of its trial's time); Door's success flag is logged,
    Reacher has none."""
    sweep = Sweep.model_validate({
        "name": "test-sweep-envs",
        "base": {**TINY_BASE, "method": "sac", "stop": {"env_steps": 200},
                 "protocol": {**TINY_BASE["protocol"], "horizon": 50, "learning_starts": 100}},
        "grid": {"env": ["gymnasium:Reacher-v5", "Door"]},
    })
    result = run_sweep(sweep, tracking_uri=mlflow_server, storage=str(in_tmp_cwd / "tune"),
                       say=lambda line: None)
    assert result.ok, result.trials
    assert {t["status"] for t in result.trials} == {"TERMINATED"}
    mlflow.set_tracking_uri(mlflow_server)
    runs = {r.data.tags["env"]: r for r in mlflow.search_runs(
        experiment_names=["test-sweep-envs"], output_format="list")}
    assert set(runs) == {"gymnasium:Reacher-v5", "Door"}
    client = MlflowClient(tracking_uri=mlflow_server)
    for env, run in runs.items():
        assert run.info.status == "FINISHED" and run.data.params["env.name"] == env
        steps = client.get_metric_history(run.info.run_id, "env_steps")
        assert steps[-1].value >= 200
        assert client.get_metric_history(run.info.run_id, "learner/critic_loss")  # it trained
        assert client.get_metric_history(run.info.run_id, "eval/episode_len_mean")[-1].value == 50
    door = client.get_metric_history(runs["Door"].info.run_id, "eval/success_rate")
    assert door and 0.0 <= door[-1].value <= 1.0
    assert client.get_metric_history(runs["gymnasium:Reacher-v5"].info.run_id,
                                     "eval/success_rate") == []
