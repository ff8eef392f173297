"""Sweeps on a real multi-node Ray cluster: a head with 0 CPUs and two worker nodes,
each its own raylet, token authentication on; Tune's storage and checkpoints on S3 (moto's
server), MLflow's artifacts on S3 through `mlflow server --artifacts-destination s3://...`.

One sampled sweep (one configuration drawn by its search block, run at two grid points),
submitted with `lle-service submit`, runs two trials and takes two faults: one
trial's process is SIGKILLed mid-run by the test, the other kills itself halfway through
writing a checkpoint (``ProbePendulum-v1``, tests/plugins/lle_test_envs). The tests below
each check one property of that sweep: where trials ran, what is on S3, and that each fault
lost and duplicated nothing. A worker node lost mid-trial is its own sweep (last in this file).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from conftest import s3_keys

pytestmark = pytest.mark.integration

TINY = {
    "method": "sac", "seed": 0,
    "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32},
    "sac": {"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
            "critic_hidden": [32], "buffer_size": 5000},
    "eval": {"interval_env_steps": 0, "episodes": 1},
    "tracking": {"log_every_env_steps": 100},
}


#: Env steps of the fault sweeps' trials: faults strike at 300-400 steps, after two
#: checkpoints, and the restored trial trains on from one of them.
TOTAL_STEPS = 600


def client_env(tmp_path: Path, token: str) -> dict[str, str]:
    """A user's shell on another machine: its own HOME, the head's token, no S3 access; the
    test env plugin installed (a package in the venv: `submit` validates the sweep here
    first)."""
    home = tmp_path / "client-home"
    home.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("RAY_", "AWS_", "MLFLOW_"))}
    env.update(HOME=str(home), RAY_AUTH_TOKEN=token, RAY_DISABLE_USAGE_STATS="1",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    return env


def submit(cluster, sweep: Path, tracking_uri: str, storage: str, tmp_path: Path,
           job: str) -> subprocess.Popen:
    """`lle-service submit` (following the job's logs until it ends) in the background."""
    log = open(tmp_path / f"{job}.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "lle_service.cli", "submit", str(sweep), "--address",
         cluster.address, "--tracking-uri", tracking_uri, "--storage", storage,
         "--submission-id", job],
        env=client_env(tmp_path, cluster.token), cwd=tmp_path, stdout=log,
        stderr=subprocess.STDOUT, start_new_session=True)
    log.close()
    return proc


def lle(args: list[str], cluster, tmp_path: Path) -> subprocess.CompletedProcess:
    """A short `lle-service` command from the client's shell (``client_env``)."""
    return subprocess.run([sys.executable, "-m", "lle_service.cli", *args],
                          env=client_env(tmp_path, cluster.token), cwd=tmp_path,
                          capture_output=True, text=True, timeout=120, check=False)


def finish(proc: subprocess.Popen, log: Path, timeout_s: float = 600) -> str:
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError(f"submit did not end:\n{log.read_text()[-5000:]}") from None
    return log.read_text()


def runs(uri: str, experiment: str) -> tuple[MlflowClient, list]:
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    return client, ([] if exp is None else client.search_runs([exp.experiment_id]))


def steps_of(client: MlflowClient, run_id: str) -> list[int]:
    return [m.step for m in sorted(client.get_metric_history(run_id, "env_steps"),
                                   key=lambda m: (m.step, m.timestamp))]


def wait_for(what: str, predicate, proc: subprocess.Popen, log: Path, timeout_s: float = 300):
    """Poll ``predicate`` every 2 s: a poll is 3-4 MLflow requests (measured: 15 s of the
    server's CPU for 900 of them, taken from the other test worker), and a paced trial
    needs at least 3 s per 100 env steps, so a fault still strikes within a logged row of
    the step it waits for."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        assert proc.poll() is None, f"ended before {what}:\n{log.read_text()[-5000:]}"
        assert time.monotonic() < deadline, f"no {what} in time:\n{log.read_text()[-3000:]}"
        time.sleep(2)


def pids(path: Path) -> list[int]:
    return [int(line.split()[0]) for line in path.read_text().splitlines()] \
        if path.exists() else []


# --------------------------------------------------------------------------------------
# The sweep: two trials, two faults
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def faulty_sweep(ray_cluster, mlflow_s3_server, s3_server, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cluster-sweep")
    write_kill, sigkill = tmp / "write-kill.pids", tmp / "sigkill.pids"
    name = f"test-cluster-{uuid.uuid4().hex[:6]}"
    sweep = tmp / "cluster.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": name,
        "base": {**TINY, "stop": {"env_steps": TOTAL_STEPS}},
        "grid": {"env": [
            # dies halfway through writing its 2nd checkpoint (300 env steps; the first
            # iteration covers the 200 warm-up steps)
            {"name": "ProbePendulum-v1",
             "options": {"pid_file": str(write_kill), "kill_in_checkpoint": 2}},
            # SIGKILLed by this fixture once MLflow shows 400 env steps (paced: >= 18 s)
            {"name": "ProbePendulum-v1",
             "options": {"pid_file": str(sigkill), "step_sleep_s": 0.03}},
        ]},
        # Sampled, not only a grid: one configuration (tau drawn by Tune, seeded) that both
        # trials run, through their faults and restores.
        "search": {"num_samples": 1, "seed": 0,
                   "space": {"sac.tau": {"loguniform": [0.002, 0.02]}}},
        "checkpoint": {"every_iterations": 1},
        "max_failures": 1,
    }))
    storage = f"s3://{s3_server['bucket']}/tune"
    job = f"lle-cluster-{uuid.uuid4().hex[:6]}"
    t0 = time.monotonic()
    proc = submit(ray_cluster, sweep, mlflow_s3_server.uri, storage, tmp, job)
    log = tmp / f"{job}.log"

    def sigkill_run_at_400():
        # A row at 400 means the trial's report of 300 returned: Tune has the results
        # (and checkpoints) of 200 and 300 (a report blocks until the driver fetched it).
        client, found = runs(mlflow_s3_server.uri, name)
        for run in found:
            if run.data.params.get("env.options.pid_file") == str(sigkill):
                steps = steps_of(client, run.info.run_id)
                return run.info.run_id if steps and steps[-1] >= 400 else None
        return None

    wait_for("400 env steps of the paced trial", sigkill_run_at_400, proc, log)
    victim = pids(sigkill)[0]
    os.kill(victim, signal.SIGKILL)
    killed_at = time.monotonic() - t0
    output = finish(proc, log)
    wall = time.monotonic() - t0
    print(f"cluster sweep: {wall:.0f}s (SIGKILL after {killed_at:.0f}s)")
    assert f"job {job} SUCCEEDED" in output, output[-6000:]
    sweep_id = re.search(r"sweep (test-cluster-\w+-\d{8}-\d{6}-\w{4}):", output).group(1)
    client, found = runs(mlflow_s3_server.uri, name)
    by_file = {Path(r.data.params["env.options.pid_file"]).name: r for r in found}
    return {"name": name, "job": job, "sweep_id": sweep_id, "output": output, "client": client,
            "file": sweep,
            "runs": found, "write_kill": by_file.get("write-kill.pids"),
            "sigkill": by_file.get("sigkill.pids"), "victim": victim,
            "write_kill_pids": write_kill, "sigkill_pids": sigkill, "tmp": tmp}


def test_one_finished_mlflow_run_per_trial(faulty_sweep):
    runs_ = faulty_sweep["runs"]
    assert len(runs_) == 2, [r.info.run_name for r in runs_]
    assert {r.info.status for r in runs_} == {"FINISHED"}
    assert "Trial status: 2 TERMINATED" in faulty_sweep["output"]
    assert len({r.data.tags["trial_id"] for r in runs_}) == 2


def test_the_sampled_configuration_ran_on_the_cluster(faulty_sweep):
    """The job's trials ran with the value the file's seed draws (what this machine draws
    from the same file), tagged and logged as a param, kept through their restores."""
    from lle_service.config import load_config
    from lle_service.orchestration.sweep.search import random_configs

    (draw,) = random_configs(load_config(faulty_sweep["file"], check_resources=False))
    for run in faulty_sweep["runs"]:
        assert json.loads(run.data.tags["sampled.sac.tau"]) == draw["sac.tau"]
        assert float(run.data.params["sac.tau"]) == draw["sac.tau"]
        assert run.data.tags["search.algorithm"] == "random"
    assert len({r.data.tags["search.config_id"] for r in faulty_sweep["runs"]}) == 1


def test_status_and_logs_of_the_sweeps_job(faulty_sweep, ray_cluster, tmp_path):
    job = faulty_sweep["job"]
    res = lle(["status", job, "--address", ray_cluster.address], ray_cluster, tmp_path)
    assert res.returncode == 0 and f"{job}: SUCCEEDED" in res.stdout, res.stdout + res.stderr
    # The sweep file was staged into the job's working dir.
    assert "python -m lle_service.cli sweep submitted/cluster.yaml" in res.stdout
    res = lle(["logs", job, "--address", ray_cluster.address], ray_cluster, tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert f'"sweep_id": "{faulty_sweep["sweep_id"]}"' in res.stdout  # the driver's summary


def test_trials_ran_on_worker_nodes_and_say_which(faulty_sweep, ray_cluster):
    head = ray_cluster.head_node_id
    workers = {w.node_id for w in ray_cluster.workers}
    node_ips = {n["node_id"]: n["node_ip"] for n in ray_cluster.nodes()}
    for run in faulty_sweep["runs"]:
        tags = run.data.tags
        history = tags["ray.node_history"].split(",")
        assert len(history) == 2, history  # first attempt and the restored one
        assert tags["ray.node_id"] == history[-1]
        assert set(history) <= workers and head not in history, (history, workers, head)
        assert tags["ray.node_ip"] == node_ips[history[-1]] and tags["ray.hostname"]
    # Both workers have 1 CPU and the trials ran at the same time: one on each.
    first = {r.data.tags["ray.node_history"].split(",")[0] for r in faulty_sweep["runs"]}
    assert first == workers


def test_tune_state_and_checkpoints_are_on_s3_and_nowhere_local(faulty_sweep, s3_server,
                                                                 ray_cluster):
    prefix = f"tune/{faulty_sweep['sweep_id']}/"
    keys = s3_keys(s3_server, prefix)
    assert f"{prefix}lle_sweep.json" in keys
    assert any(re.fullmatch(rf"{prefix}experiment_state-.*\.json", k) for k in keys)
    for run in faulty_sweep["runs"]:
        trial_id = run.data.tags["trial_id"]
        states = [k for k in keys if trial_id in k and k.endswith("/trial_state.json")]
        assert states, f"no checkpoint of trial {trial_id} on S3"
    # No node kept the sweep on its own disk (HOMEs and TMPDIRs are per node).
    homes = [ray_cluster.head_home] + [Path(d) for w in ray_cluster.workers for d in w.dirs]
    for home in homes:
        assert not list(home.rglob("experiment_state-*.json")), home
        assert not list(home.rglob("checkpoint_000000")), home


def test_mlflow_artifacts_are_on_s3_through_the_server(faulty_sweep, s3_server):
    keys = s3_keys(s3_server, "mlflow/")
    client = faulty_sweep["client"]
    for run in faulty_sweep["runs"]:
        mine = [k for k in keys if f"/{run.info.run_id}/artifacts/" in k]
        assert any(k.endswith("config/resolved.yaml") for k in mine), mine
        assert any(k.endswith("checkpoint/trial_state.json") for k in mine), mine
        resolved = yaml.safe_load(Path(client.download_artifacts(
            run.info.run_id, "config/resolved.yaml")).read_text())
        assert resolved["env"]["name"] == "ProbePendulum-v1"


def assert_restored_once_without_gaps_or_duplicates(client, run, total: int) -> int:
    tags = run.data.tags
    assert tags["tune.num_failures"] == "1" and tags["tune.num_restores"] == "1", tags
    steps = steps_of(client, run.info.run_id)
    assert steps == sorted(set(steps)), f"duplicate or unordered env steps: {steps}"
    assert steps[0] == 200 and steps[-1] >= total  # the first iteration: 200 warm-up steps
    assert all(b - a <= 300 for a, b in zip(steps, steps[1:])), steps  # 200: buffer refill
    return int(tags["tune.restored_from_env_steps"])


def test_sigkilled_trial_process_restarts_from_its_checkpoint_in_the_same_run(faulty_sweep):
    run = faulty_sweep["sigkill"]
    restored_at = assert_restored_once_without_gaps_or_duplicates(
        faulty_sweep["client"], run, TOTAL_STEPS)
    assert restored_at >= 200  # a checkpoint, not from scratch
    attempts = list(dict.fromkeys(pids(faulty_sweep["sigkill_pids"])))  # env builds -> pids
    assert len(attempts) == 2, attempts
    first, second = attempts
    assert first == faulty_sweep["victim"] and second != first
    with pytest.raises(ProcessLookupError):
        os.kill(first, 0)


def test_kill_during_a_checkpoint_write_restores_the_previous_checkpoint(faulty_sweep,
                                                                        s3_server):
    run = faulty_sweep["write_kill"]
    marker = Path(str(faulty_sweep["write_kill_pids"]) + ".checkpoint-kill")
    line = marker.read_text().strip()
    assert line.startswith("killed") and "checkpoint_000001" in line, line
    written, total = map(int, re.search(r"after (\d+) of (\d+) files", line).groups())
    assert 0 < written < total  # the process died with the checkpoint half written
    # The restore used checkpoint_000000 (200 env steps), the last complete one.
    restored_at = assert_restored_once_without_gaps_or_duplicates(
        faulty_sweep["client"], run, TOTAL_STEPS)
    assert restored_at == 200
    assert len(set(pids(faulty_sweep["write_kill_pids"]))) == 2  # the killed one, the retry


# --------------------------------------------------------------------------------------
# The MLflow server down for 30 s mid-trial
# --------------------------------------------------------------------------------------


def test_mlflow_outage_loses_no_metric_or_fails_the_trial_with_one_line(
        ray_cluster, restartable_mlflow, s3_server, tmp_path):
    """Two trials, the tracking server down for 30 s while both train: the one with the
    default-sized retry budget trains on and every row logged meanwhile arrives once the
    server is back; the one with an 8 s budget fails with one line naming the env steps it
    could not log, and its run is marked FAILED with that line (never a silent gap)."""
    server = restartable_mlflow
    name = f"test-outage-{uuid.uuid4().hex[:6]}"
    sweep = tmp_path / "outage.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": name,
        "base": {**TINY, "env": {"name": "ProbePendulum-v1",
                                 "options": {"step_sleep_s": 0.03}},
                 "stop": {"env_steps": 1400}},
        "grid": {"variants": [{"tracking.retry_budget_s": 300},
                              {"tracking.retry_budget_s": 8}]},
        "checkpoint": {"every_iterations": 4},
        "max_failures": 0,
    }))
    job = f"lle-outage-{uuid.uuid4().hex[:6]}"
    proc = submit(ray_cluster, sweep, server.uri, f"s3://{s3_server['bucket']}/tune",
                  tmp_path, job)
    log = tmp_path / f"{job}.log"

    def both_at_300():
        client, found = runs(server.uri, name)
        return len(found) == 2 and all(
            (steps := steps_of(client, r.info.run_id)) and steps[-1] >= 300 for r in found)

    wait_for("300 env steps of both trials", both_at_300, proc, log)
    down_ms = int(time.time() * 1000)
    server.stop()
    time.sleep(30)
    up_ms = int(time.time() * 1000)
    server.start()
    output = finish(proc, log)
    assert f"job {job} FAILED" in output, output[-6000:]  # one trial failed on purpose

    client, found = runs(server.uri, name)
    assert len(found) == 2
    by_budget = {r.data.params["tracking.retry_budget_s"]: r for r in found}
    kept, gave_up = by_budget["300.0"], by_budget["8.0"]

    assert kept.info.status == "FINISHED"
    steps = steps_of(client, kept.info.run_id)
    assert steps == list(range(200, 1401, 100)), steps  # every row, once
    rows = client.get_metric_history(kept.info.run_id, "env_steps")
    during = [m.step for m in rows if down_ms <= m.timestamp <= up_ms]
    assert len(during) >= 3, (during, down_ms, up_ms)  # logged while down, arrived later

    assert gave_up.info.status == "FAILED"
    error = gave_up.data.tags["error"]
    m = re.search(r"TrackingUnavailable: MLflow tracking server http://127\.0\.0\.1:\d+ "
                  r"unreachable for \d+ s \(tracking\.retry_budget_s=8\): \d+ metric row\(s\) "
                  rf"of run {gave_up.info.run_id} at env steps (\d+)\.\.(\d+) were not logged",
                  error)
    assert m, error
    first_lost, last_lost = int(m.group(1)), int(m.group(2))
    logged = steps_of(client, gave_up.info.run_id)
    assert logged == list(range(200, logged[-1] + 1, 100))  # no hole before the outage
    assert first_lost == logged[-1] + 100 and last_lost >= first_lost  # the rest is named
    assert "\n" not in error.strip()
    assert "were not logged" in output  # the same line reaches the user's terminal


# --------------------------------------------------------------------------------------
# A worker node lost mid-trial
# --------------------------------------------------------------------------------------


def test_worker_node_killed_mid_trial_resumes_on_another_node(ray_cluster, mlflow_s3_server,
                                                              s3_server, tmp_path):
    """The trial is a batch of two seeds (seeds_per_trial: 2): both seeds' runs move to the
    other node together and continue in place. (An unbatched trial's restore on the cluster
    is the SIGKILLed trial above: Tune's restore of a trial is the same either way.)"""
    name = f"test-node-loss-{uuid.uuid4().hex[:6]}"
    sweep = tmp_path / "node_loss.yaml"
    sweep.write_text(yaml.safe_dump({
        "name": name,
        "base": {**TINY, "env": {"name": "ProbePendulum-v1",
                                 "options": {"step_sleep_s": 0.015}},
                 "stop": {"env_steps": TOTAL_STEPS}},
        "grid": {"seed": [0, 1]},
        "seeds_per_trial": 2,
        "checkpoint": {"every_iterations": 1},
        "max_failures": 1,
    }))
    job = f"lle-node-loss-{uuid.uuid4().hex[:6]}"
    t0 = time.monotonic()
    proc = submit(ray_cluster, sweep, mlflow_s3_server.uri,
                  f"s3://{s3_server['bucket']}/tune", tmp_path, job)
    log = tmp_path / f"{job}.log"

    def node_at_400():  # Tune has two checkpoints by then (see the SIGKILL fixture)
        client, found = runs(mlflow_s3_server.uri, name)
        if found and (steps := steps_of(client, found[0].info.run_id)) and steps[-1] >= 400:
            return found[0].data.tags["ray.node_id"]
        return None

    node_id = wait_for("400 env steps", node_at_400, proc, log)
    lost = ray_cluster.worker(node_id)
    ray_cluster.kill_worker(lost)  # raylet, agents, the trial's process: all at once
    survivors = {w.node_id for w in ray_cluster.workers}
    killed_at = time.monotonic() - t0
    try:
        output = finish(proc, log)
    finally:
        ray_cluster.add_worker()  # the next tests get two workers again
    print(f"node-loss sweep: {time.monotonic() - t0:.0f}s (node killed after "
          f"{killed_at:.0f}s)")
    assert f"job {job} SUCCEEDED" in output, output[-6000:]
    client, found = runs(mlflow_s3_server.uri, name)
    assert sorted(r.data.tags["seed"] for r in found) == ["0", "1"]  # continued in place
    assert len({r.data.tags["trial_id"] for r in found}) == 1
    for run in found:
        assert run.info.status == "FINISHED"
        history = run.data.tags["ray.node_history"].split(",")
        assert history[0] == node_id and len(history) == 2 and history[1] != node_id
        assert history[1] in survivors
        restored_at = assert_restored_once_without_gaps_or_duplicates(client, run, TOTAL_STEPS)
        assert restored_at >= 200
