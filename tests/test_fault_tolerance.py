"""Fault tolerance of sweeps, against real Ray Tune, RLlib and an MLflow server:

* what a restored trial gets back (RLlib checkpoint with and without the replay buffer);
* a trial whose env raises mid-run is retried from its checkpoint and finishes in its one
  MLflow run; one that keeps failing ends FAILED in MLflow;
* a sweep whose driver is SIGKILLed resumes with `--resume`, every trial finishing once.

The sweeps run as `lle-service sweep` subprocesses (their own in-process Ray), so the test
env plugin reaches every Ray worker through the environment.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from lle_service.config import Experiment

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
PLUGINS = Path(__file__).resolve().parent / "plugins"

TINY = {
    "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32},
    "sac": {"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
            "critic_hidden": [32], "buffer_size": 5000},
    "eval": {"interval_env_steps": 0, "episodes": 1},
    "tracking": {"log_every_env_steps": 100},
}


def sweep_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "MLFLOW_TRACKING_URI")}
    env.update(PYTHONPATH=os.pathsep.join(filter(None, [str(PLUGINS), env.get("PYTHONPATH")])),
               LLE_SERVICE_ENV_PLUGINS="lle_test_envs", RAY_DISABLE_USAGE_STATS="1",
               PYTHONUNBUFFERED="1")
    return env


def write_sweep(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def summary_of(stdout: str) -> dict:
    start = stdout.index('{\n  "sweep_id"')
    return json.JSONDecoder().raw_decode(stdout[start:])[0]


def runs_of(uri: str, experiment: str):
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    assert exp is not None, experiment
    return client, client.search_runs([exp.experiment_id])


def history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    return [(m.step, m.value) for m in sorted(client.get_metric_history(run_id, key),
                                               key=lambda m: (m.step, m.timestamp))]


def assert_one_series(client: MlflowClient, run_id: str, total: int) -> list[tuple[int, float]]:
    """The run's env-step rows form one strictly increasing series up to the budget, and
    the update counter never goes back (a restore continues it)."""
    steps = [s for s, _ in history(client, run_id, "env_steps")]
    assert steps == sorted(set(steps)), f"duplicate or unordered steps: {steps}"
    assert steps[-1] >= total
    updates = history(client, run_id, "updates")
    assert [u for _, u in updates] == sorted(u for _, u in updates), updates
    return updates


# --------------------------------------------------------------------------------------
# What a restore gets back
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("store_buffer", [False, True])
def test_restore_gets_module_optimizers_counters_and_buffer_only_if_stored(
    ray_local, tmp_path, store_buffer
):
    import torch

    from lle_service.builder import build_algorithm_config
    from lle_service.orchestration.training import LoopState, TrainingLoop

    exp = Experiment.model_validate({
        **TINY, "env": "Pendulum-v1", "method": "sac", "seed": 3,
        "stop": {"env_steps": 700}, "tracking": {"enabled": False, "log_every_env_steps": 100},
        "eval": {"interval_env_steps": 0, "episodes": 1, "at_end": False},
    })
    config = build_algorithm_config(exp).training(store_buffer_in_checkpoints=store_buffer)
    algo = config.build_algo()
    loop = TrainingLoop(exp, algo)
    rows = loop.iterations()
    for _ in range(3):  # warm-up to 200, then 300, 400
        next(rows)
    before = {"steps": loop.state.steps, "updates": algo._num_updates,
              "buffer": len(algo.replay)}
    weights = {k: v.clone() for k, v in algo.get_module().state_dict().items()}
    opt_state = algo.learner_group.get_state()["learner"]["optimizer"]
    algo.save_to_path(str(tmp_path / "ckpt"))
    algo.stop()

    restored = config.build_algo()
    restored.restore_from_path(str(tmp_path / "ckpt"))
    try:
        assert before == {"steps": 400, "updates": 200, "buffer": 400}
        for key, value in restored.get_module().state_dict().items():
            assert torch.equal(value, weights[key]), key
        restored_opt = restored.learner_group.get_state()["learner"]["optimizer"]
        assert restored_opt.keys() == opt_state.keys()
        assert restored._num_updates == 200
        assert len(restored.replay) == (400 if store_buffer else 0)

        loop2 = TrainingLoop(exp, restored, state=LoopState.from_dict(loop.state.to_dict()))
        first = next(loop2.iterations())
        if store_buffer:  # continues exactly: 100 more env steps, 100 more updates
            assert (first["env_steps"], first["updates"]) == (500, 300)
        else:  # refills learning_starts (200) policy steps without updating, then goes on
            assert (first["env_steps"], first["updates"]) == (600, 200)
            assert len(restored.replay) == 200
    finally:
        restored.stop()


# --------------------------------------------------------------------------------------
# A failing trial is retried from its checkpoint
# --------------------------------------------------------------------------------------


def test_failing_trial_is_retried_from_its_checkpoint_in_the_same_mlflow_run(
    mlflow_server, tmp_path
):
    once, always = tmp_path / "once.marker", tmp_path / "always.marker"
    flaky = lambda marker, at, times: {  # noqa: E731
        "name": "FlakyPendulum-v1",
        "options": {"marker": str(marker), "fail_at_step": at, "fail_times": times}}
    path = write_sweep(tmp_path / "flaky.yaml", {
        "name": "test-flaky",
        "base": {**TINY, "method": "sac", "seed": 0, "stop": {"env_steps": 600}},
        "grid": {"env": [flaky(once, 350, 1), flaky(always, 250, 99)]},
        "checkpoint": {"every_iterations": 1},
        "max_failures": 1,
    })
    t0 = time.monotonic()
    res = subprocess.run(
        [sys.executable, "-m", "lle_service.cli", "sweep", str(path), "--tracking-uri",
         mlflow_server, "--storage", str(tmp_path / "tune")],
        cwd=tmp_path, env=sweep_env(), capture_output=True, text=True, timeout=600)
    wall = time.monotonic() - t0
    assert res.returncode == 1, res.stdout[-4000:] + res.stderr[-4000:]  # one trial failed
    summary = summary_of(res.stdout)
    print(f"fault-tolerance sweep (2 trials, 3 injected failures): {wall:.0f}s")

    assert len(once.read_text().splitlines()) == 1  # failed once, then ran through
    assert len(always.read_text().splitlines()) == 2  # first attempt + its one retry
    client, runs = runs_of(mlflow_server, "test-flaky")
    assert len(runs) == 2, [r.info.run_name for r in runs]  # one run per trial, no duplicates
    by_marker = {Path(r.data.params["env.options.marker"]).name: r for r in runs}
    statuses = {t["trial_id"]: t["status"] for t in summary["trials"]}

    ok = by_marker["once.marker"]
    assert ok.info.status == "FINISHED"
    assert statuses[ok.data.tags["trial_id"]] == "TERMINATED"
    assert ok.data.tags["tune.num_failures"] == "1"
    assert ok.data.tags["tune.num_restores"] == "1"
    restored_at = int(ok.data.tags["tune.restored_from_env_steps"])
    assert 200 <= restored_at < 350  # the last checkpoint before the failure
    assert "injected failure" in ok.data.tags["tune.last_error"]
    updates = dict(assert_one_series(client, ok.info.run_id, 600))
    # No replay buffer in the checkpoint: learning_starts policy steps refill it, no updates.
    after = min(s for s in updates if s > restored_at)
    assert after == restored_at + 200 and updates[after] == updates[restored_at]
    assert updates[max(updates)] > updates[after]

    bad = by_marker["always.marker"]
    assert bad.info.status == "FAILED"
    assert statuses[bad.data.tags["trial_id"]] == "ERROR"
    assert "injected failure" in bad.data.tags.get("error", "") + bad.data.tags["tune.last_error"]
    assert bad.data.tags["tune.num_failures"] == "2"


# --------------------------------------------------------------------------------------
# The driver dies; --resume finishes the sweep
# --------------------------------------------------------------------------------------


def trials_with_a_known_checkpoint(storage: Path) -> int:
    """How many trials the experiment state saved in ``storage`` (what `Tuner.restore`
    reads) knows a checkpoint of. Reads Tune's own state file (trial metadata with the
    cloudpickled checkpoint manager)."""
    states = sorted(storage.glob("*/experiment_state-*.json"), key=lambda p: p.stat().st_mtime)
    if not states:
        return 0
    try:
        data = json.loads(states[-1].read_text())
    except ValueError:  # being written
        return 0
    known = 0
    for _trial, metadata in data["trial_data"]:
        manager = json.loads(metadata)["checkpoint_manager"]["value"]
        known += bool(re.search(rb"checkpoint_\d{6}", bytes.fromhex(manager)))
    return known


def test_sweep_driver_killed_mid_run_resumes_and_finishes_every_trial_once(
    mlflow_server, tmp_path
):
    total = 2000
    path = write_sweep(tmp_path / "resume.yaml", {
        "name": "test-resume",
        "base": {**TINY, "env": "Pendulum-v1", "method": "sac", "stop": {"env_steps": total}},
        "grid": {"seed": [0, 1]},
        "checkpoint": {"every_iterations": 2, "store_buffer": True},
    })
    storage = tmp_path / "tune"
    cmd = [sys.executable, "-m", "lle_service.cli", "sweep", str(path), "--tracking-uri",
           mlflow_server, "--storage", str(storage)]
    env = sweep_env()
    log = open(tmp_path / "first.log", "w")
    t0 = time.monotonic()
    driver = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT,
                              start_new_session=True)
    try:
        # Kill once the saved experiment state knows a checkpoint of both trials (Tune
        # syncs it whenever a trial has written num_to_keep checkpoints since the last sync).
        deadline = time.monotonic() + 300
        while True:
            if trials_with_a_known_checkpoint(storage) == 2:
                break
            assert driver.poll() is None, (tmp_path / "first.log").read_text()[-4000:]
            assert time.monotonic() < deadline, "no checkpoints in time"
            time.sleep(0.3)
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=30)
        killed_after = time.monotonic() - t0
    finally:
        time.sleep(3)
        try:  # what is left of the killed driver's in-process Ray (its own group)
            os.killpg(driver.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        log.close()

    client, runs = runs_of(mlflow_server, "test-resume")
    assert len(runs) == 2 and {r.info.status for r in runs} == {"RUNNING"}
    logged_before = {r.info.run_id: max(s for s, _ in history(client, r.info.run_id, "env_steps"))
                     for r in runs}
    assert all(s < total for s in logged_before.values()), logged_before

    t1 = time.monotonic()
    res = subprocess.run(cmd + ["--resume"], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=600)
    resumed = time.monotonic() - t1
    print(f"killed after {killed_after:.0f}s at env steps {sorted(logged_before.values())}; "
          f"--resume took {resumed:.0f}s")
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    summary = summary_of(res.stdout)
    assert [t["status"] for t in summary["trials"]] == ["TERMINATED", "TERMINATED"]
    assert len({t["trial_id"] for t in summary["trials"]}) == 2
    assert len(list(storage.glob("test-resume-*"))) == 1  # the same Tune experiment

    client, runs = runs_of(mlflow_server, "test-resume")
    assert len(runs) == 2  # continued, not duplicated
    assert {r.data.tags["trial_id"] for r in runs} == {t["trial_id"] for t in summary["trials"]}
    for run in runs:
        assert run.info.status == "FINISHED"
        assert run.data.tags["tune.num_restores"] == "1"  # restored from its checkpoint
        restored_at = int(run.data.tags["tune.restored_from_env_steps"])
        assert 0 < restored_at <= logged_before[run.info.run_id]
        updates = dict(assert_one_series(client, run.info.run_id, total))
        # With the buffer in the checkpoint the restored trial goes on updating at once.
        after = min(s for s in updates if s > logged_before[run.info.run_id])
        assert updates[after] > updates[logged_before[run.info.run_id]]
