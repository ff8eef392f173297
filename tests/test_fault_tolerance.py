"""Fault tolerance of sweeps, against real Ray Tune, RLlib and an MLflow server:

* what a restored trial gets back, checked by values (module weights, every optimizer's Adam
  moments and step counts, the LLE optimizer's, the learner's and algorithm's counters; the
  replay buffer only if stored);
* a trial whose env raises mid-run is retried from its checkpoint and finishes in its one
  MLflow run; one that keeps failing ends FAILED in MLflow;
* a sweep whose driver is SIGKILLed resumes with `--resume` (a trial that had finished is not
  run again), and a second `--resume` finds nothing to do.

The sweeps run as `lle-service sweep` subprocesses (their own in-process Ray); the test env
plugin is an installed package (tests/plugins/lle_test_envs) every Ray worker finds by its
entry point. The faults of a multi-node
cluster (a lost node, a SIGKILLed trial process, a kill during a checkpoint write, an MLflow
outage) are in tests/test_cluster.py.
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

import numpy as np
import pytest
import yaml
from mlflow.tracking import MlflowClient

from lle_service.config import Experiment

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]

TINY = {
    "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32},
    "sac": {"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
            "critic_hidden": [32], "buffer_size": 5000},
    "eval": {"interval_env_steps": 0, "episodes": 1},
    "tracking": {"log_every_env_steps": 100},
}


def sweep_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "MLFLOW_TRACKING_URI")}
    env.update(RAY_DISABLE_USAGE_STATS="1", PYTHONUNBUFFERED="1")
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


def leaves(state, prefix: str = "") -> dict[str, object]:
    """A nested state dict as {"a/b/c": leaf}."""
    if isinstance(state, dict):
        out: dict[str, object] = {}
        for key, value in state.items():
            out.update(leaves(value, f"{prefix}{key}/"))
        return out
    return {prefix.rstrip("/"): state}


def differing(a: dict, b: dict) -> list[str]:
    """Paths whose values differ between two flattened states (arrays compared exactly)."""
    import numpy as np

    keys = sorted(set(a) | set(b))
    return [k for k in keys if k not in a or k not in b
            or not np.array_equal(np.asarray(a[k]), np.asarray(b[k]))]


LLE_TINY = {"protocol": {**TINY["protocol"], "lle_batch_size": 64},
            "lle": {"token_size": 8, "n_max_w": 5, "n_max_z": 5}}


@pytest.mark.parametrize("method, store_buffer", [("sac", False), ("sac_lle", True)])
def test_restore_gets_module_optimizers_counters_and_buffer_only_if_stored(
    ray_local, tmp_path, method, store_buffer
):
    """Restore is checked by values: every optimizer's Adam moments (exp_avg, exp_avg_sq)
    and step counts, the LLE optimizer's included, the learner's and the algorithm's
    counters, the module's weights; a freshly built algorithm differs in all of them."""
    import torch

    from lle_service.builder import build_algorithm_config
    from lle_service.orchestration.training import LoopState, TrainingLoop

    exp = Experiment.model_validate({
        **TINY, **(LLE_TINY if method == "sac_lle" else {}),
        "env": "Pendulum-v1", "method": method, "seed": 3,
        "stop": {"env_steps": 700}, "tracking": {"enabled": False, "log_every_env_steps": 100},
        "eval": {"interval_env_steps": 0, "episodes": 1, "at_end": False},
    })
    config = build_algorithm_config(exp).training(store_buffer_in_checkpoints=store_buffer)
    algo = config.build_algo()
    loop = TrainingLoop(exp, algo, state=LoopState())
    rows = loop.iterations()
    for _ in range(3):  # warm-up to 200, then 300, 400
        next(rows)
    before = {"steps": loop.state.steps, "updates": algo._num_updates,
              "buffer": len(algo.replay)}
    weights = {k: v.clone() for k, v in algo.get_module().state_dict().items()}
    learner = leaves(algo.learner_group.get_state()["learner"])
    learner.pop("rl_module", None)
    learner = {k: v for k, v in learner.items() if not k.startswith("rl_module/")}
    # The LLE schedule's position exists (and is checkpointed) only for methods with LLE.
    counter_keys = ("num_sac_updates", "lle_updated_at") if method == "sac_lle" else (
        "num_sac_updates",)
    algo_state = algo.get_state()
    assert ("lle_updated_at" in algo_state) == (method == "sac_lle")
    algo_counters = {k: algo_state[k] for k in counter_keys}
    algo.save_to_path(str(tmp_path / "ckpt"))
    algo.stop()

    optimizers = {k.split("/")[1] for k in learner if k.startswith("optimizer/")}
    assert {"critic", "actor", "alpha"} <= {o.split("_")[-1] for o in optimizers} | optimizers
    if method == "sac_lle":
        assert any("lle" in o for o in optimizers), optimizers
    for name in optimizers:  # Adam state of every parameter, after real steps
        mine = {k: v for k, v in learner.items() if k.startswith(f"optimizer/{name}/state/state/")}
        for kind in ("exp_avg", "exp_avg_sq", "step"):
            values = [v for k, v in mine.items() if k.endswith(f"/{kind}")]
            assert values, (name, kind)
            assert any(float(abs(np.asarray(v)).sum()) > 0 for v in values), (name, kind)
    assert any(k.startswith("backbone_sac_counters/") for k in learner)

    restored = config.build_algo()
    fresh_learner = {k: v for k, v in leaves(restored.learner_group.get_state()["learner"])
                     .items() if not k.startswith("rl_module/")}
    # The comparison below would catch a lost state: a fresh algorithm differs everywhere.
    lost = differing(learner, fresh_learner)
    assert {k for k in lost if "exp_avg" in k} and {k for k in lost if k.endswith("/step")}
    restored.restore_from_path(str(tmp_path / "ckpt"))
    try:
        assert before == {"steps": 400, "updates": 200, "buffer": 400}
        for key, value in restored.get_module().state_dict().items():
            assert torch.equal(value, weights[key]), key
        got = {k: v for k, v in leaves(restored.learner_group.get_state()["learner"]).items()
               if not k.startswith("rl_module/")}
        assert differing(learner, got) == []
        assert {k: restored.get_state()[k] for k in algo_counters} == algo_counters
        assert restored._num_updates == 200
        assert len(restored.replay) == (400 if store_buffer else 0)

        loop2 = TrainingLoop(exp, restored, state=LoopState.from_dict(loop.state.to_dict()))
        first = next(loop2.iterations())
        if store_buffer:  # continues exactly: 100 more env steps, 100 more updates
            assert (first["env_steps"], first["updates"]) == (500, 300)
        else:  # refills learning_starts (200) policy steps without updating, not counted
            assert (first["env_steps"], first["updates"]) == (400, 200)
            assert len(restored.replay) == 200
            second = next(loop2.iterations())  # then goes on, one update per env step
            assert (second["env_steps"], second["updates"]) == (500, 300)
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
    # No replay buffer in the checkpoint: learning_starts (200) policy steps refill it, no
    # updates meanwhile, and they are not the run's env steps: the updates go on from the
    # restore at one per env step and end where an uninterrupted run's do.
    assert ok.data.tags["lle_service.refilled_env_steps"] == "200"
    after = min(s for s in updates if s > restored_at)
    assert updates[after] - updates[restored_at] == after - restored_at
    assert updates[600] == 600 - 200

    bad = by_marker["always.marker"]
    assert bad.info.status == "FAILED"
    assert statuses[bad.data.tags["trial_id"]] == "ERROR"
    assert "injected failure" in bad.data.tags.get("error", "") + bad.data.tags["tune.last_error"]
    assert bad.data.tags["tune.num_failures"] == "2"


# --------------------------------------------------------------------------------------
# The driver dies; --resume finishes the sweep
# --------------------------------------------------------------------------------------


def saved_trials(storage: Path) -> list[tuple[str, bool]]:
    """(status, knows a checkpoint) of every trial in the experiment state saved in
    ``storage`` (what `Tuner.restore` reads): Tune's own state file, the trial's JSON state
    and its metadata with the cloudpickled checkpoint manager."""
    states = sorted(storage.glob("*/experiment_state-*.json"), key=lambda p: p.stat().st_mtime)
    if not states:
        return []
    try:
        data = json.loads(states[-1].read_text())
    except ValueError:  # being written
        return []
    trials = []
    for trial, metadata in data["trial_data"]:
        manager = json.loads(metadata)["checkpoint_manager"]["value"]
        status = re.search(r'"status": "(\w+)"', trial)
        trials.append((status.group(1) if status else "?",
                       bool(re.search(rb"checkpoint_\d{6}", bytes.fromhex(manager)))))
    return trials


def test_sweep_driver_killed_mid_run_resumes_and_finishes_every_trial_once(
    mlflow_server, tmp_path
):
    """A short trial finishes, the driver is SIGKILLed while a long one runs; `--resume`
    finishes the long one from its checkpoint without rerunning the short one, and a
    second `--resume` right after finds nothing to do: no trial trains, no run or metric
    row is added."""
    total, short = 1200, 300  # the long trial runs on for ~900 steps after the short one ends
    path = write_sweep(tmp_path / "resume.yaml", {
        "name": "test-resume",
        "base": {**TINY, "env": "Pendulum-v1", "method": "sac", "stop": {"env_steps": total}},
        "grid": {"variants": [{"stop.env_steps": short}, {}]},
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
        # Kill once the saved experiment state has the short trial TERMINATED and knows a
        # checkpoint of the long one (Tune syncs it whenever a trial has written
        # num_to_keep checkpoints since the last sync, and when a trial ends).
        deadline = time.monotonic() + 300
        while True:
            trials = saved_trials(storage)
            if sorted(trials) == [("RUNNING", True), ("TERMINATED", True)]:
                break
            assert driver.poll() is None, (tmp_path / "first.log").read_text()[-4000:]
            assert time.monotonic() < deadline, f"no checkpoints in time: {trials}"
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
    assert len(runs) == 2
    done = next(r for r in runs if r.data.params["stop.env_steps"] == str(short))
    long_run = next(r for r in runs if r.data.params["stop.env_steps"] == str(total))
    assert done.info.status == "FINISHED" and long_run.info.status == "RUNNING"
    done_history = history(client, done.info.run_id, "env_steps")
    logged_before = max(s for s, _ in history(client, long_run.info.run_id, "env_steps"))
    assert done_history[-1][0] >= short and logged_before < total

    def resume() -> dict:
        t1 = time.monotonic()
        res = subprocess.run(cmd + ["--resume"], cwd=tmp_path, env=env, capture_output=True,
                             text=True, timeout=600)
        print(f"--resume took {time.monotonic() - t1:.0f}s")
        assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
        summary = summary_of(res.stdout)
        assert [t["status"] for t in summary["trials"]] == ["TERMINATED", "TERMINATED"]
        assert len(list(storage.glob("test-resume-*"))) == 1  # the same Tune experiment
        return summary

    summary = resume()
    print(f"killed after {killed_after:.0f}s at env step {logged_before}")
    client, runs = runs_of(mlflow_server, "test-resume")
    assert len(runs) == 2  # continued, not duplicated
    assert {r.data.tags["trial_id"] for r in runs} == {t["trial_id"] for t in summary["trials"]}
    by_id = {r.info.run_id: r for r in runs}
    # The finished trial was not run again: its run and rows are untouched.
    done_after = by_id[done.info.run_id]
    assert done_after.info.status == "FINISHED" and "tune.num_restores" not in done_after.data.tags
    assert history(client, done.info.run_id, "env_steps") == done_history
    run = by_id[long_run.info.run_id]
    assert run.info.status == "FINISHED"
    assert run.data.tags["tune.num_restores"] == "1"  # restored from its checkpoint
    restored_at = int(run.data.tags["tune.restored_from_env_steps"])
    assert 0 < restored_at <= logged_before
    updates = dict(assert_one_series(client, run.info.run_id, total))
    # With the buffer in the checkpoint the restored trial goes on updating at once.
    after = min(s for s in updates if s > logged_before)
    assert updates[after] > updates[logged_before]

    # Resumed again at once: nothing left to do, nothing added or changed.
    rows = {r.info.run_id: history(client, r.info.run_id, "env_steps") for r in runs}
    again = resume()
    assert {t["trial_id"] for t in again["trials"]} == {t["trial_id"] for t in summary["trials"]}
    client, runs = runs_of(mlflow_server, "test-resume")
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FINISHED"}
    assert {r.info.run_id: history(client, r.info.run_id, "env_steps") for r in runs} == rows
    assert {r.data.tags.get("tune.num_restores") for r in runs} == {None, "1"}
