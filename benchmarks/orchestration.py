"""Orchestration overhead of a sweep on a local multi-node Ray cluster.

Starts a head with 0 CPUs and two 1-CPU worker nodes (``ray.cluster_utils.Cluster``: separate
raylets, token authentication on) and a local ``mlflow server``, runs a sweep of short trials
with the paper's network sizes (``sac`` and ``sac_lle`` on Pendulum-v1, default protocol, a
checkpoint every iteration) through ``run_sweep``, and reads what each trial reported under
``overhead/`` (lle_service/orchestration/sweep/trainable.py: ``Overhead``) and what landed in
MLflow. Prints, per trial:

* fixed overhead in seconds: scheduling (the trial's process entering the trainable, counted
  from ``Tuner.fit``), env + module build, MLflow run setup, one checkpoint (the final one
  also uploads it to MLflow);
* per-iteration overhead (Tune report, checkpoints at the paper's schedule) as a share of
  the training time of one of the paper's iterations (5,000 env steps at the measured
  env steps/s; checkpoint every 10 iterations: tune_configs/paper_dexgym.yaml);
* the fixed overhead as a share of a 1M-env-step trial at the measured speed;
* MLflow metric rows written per 1M env steps (measured, and at the paper's logging
  interval).

Targets: per-iteration overhead < 2 %, fixed overhead < 1 % of a 1M-step trial.

    python benchmarks/orchestration.py [--env-steps 4000] [--log-every 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

PAPER_ITERATION_STEPS = 5000  # tune_configs/paper_dexgym.yaml: tracking.log_every_env_steps
PAPER_CHECKPOINT_EVERY = 10  # ... checkpoint.every_iterations
TRIAL_STEPS = 1_000_000


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_mlflow(root: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{root / 'mlflow.db'}", "--artifacts-destination",
         str(root / "artifacts"), "--workers", "1"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    for _ in range(360):
        try:
            with urllib.request.urlopen(f"{uri}/health", timeout=2):
                return proc, uri
        except OSError:
            time.sleep(0.5)
    proc.kill()
    raise SystemExit("mlflow server did not start")


def last_results(storage: Path, sweep_id: str) -> list[dict]:
    rows = []
    for path in sorted((storage / sweep_id).glob("*/result.json")):
        lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
        rows.append(lines[-1])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env-steps", type=int, default=4000)
    parser.add_argument("--log-every", type=int, default=1000)
    parser.add_argument("--learning-starts", type=int, default=1000)
    args = parser.parse_args()

    # Token auth on for every node this process starts (a fresh token, never printed).
    os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=secrets.token_hex(32),
                      RAY_DISABLE_USAGE_STATS="1")
    import ray
    from mlflow.tracking import MlflowClient
    from ray.cluster_utils import Cluster

    from lle_service.config import Sweep
    from lle_service.orchestration.sweep.driver import run_sweep

    root = Path(tempfile.mkdtemp(prefix="lle-orch-"))
    mlflow_proc, uri = start_mlflow(root)
    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 0})
    try:
        for _ in range(2):
            cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        sweep = Sweep.model_validate({
            "name": "bench-orchestration",
            "base": {"env": "Pendulum-v1", "seed": 0,
                     "protocol": {"preset": "default",
                                  "learning_starts": args.learning_starts},
                     "sac": {"feature_dim": 128},  # the paper's sizes (default nets)
                     "lle": {"token_size": 8},
                     "stop": {"env_steps": args.env_steps},
                     "eval": {"interval_env_steps": 0, "at_end": False},
                     "tracking": {"log_every_env_steps": args.log_every}},
            "grid": {"method": ["sac", "sac_lle"]},
            "checkpoint": {"every_iterations": 1},
            "max_failures": 0,
        })
        storage = root / "tune"
        fit_at = time.time()
        result = run_sweep(sweep, tracking_uri=uri, ray_address=cluster.address,
                           storage=str(storage), say=lambda _line: None)
        assert result.ok, result.trials
        client = MlflowClient(tracking_uri=uri)
        runs = {r.info.run_id: r for r in client.search_runs(
            [client.get_experiment_by_name(sweep.name).experiment_id])}
        print(f"cluster: head 0 CPUs + 2 worker nodes x 1 CPU; {args.env_steps} env steps "
              f"per trial, an iteration = {args.log_every} env steps, checkpoint every "
              "iteration")
        for row in last_results(storage, result.sweep_id):
            run = runs[row["mlflow_run_id"]]
            method = run.data.tags["method"]
            iterations = row["training_iteration"]
            train_s = row["overhead/train_s"]
            sps = row["timesteps_total"] / train_s
            ckpt_s = row["overhead/checkpoint_s"] / max(row["overhead/checkpoints"], 1)
            plain = iterations - row["overhead/checkpoints"]  # reports without a checkpoint
            # With a checkpoint every iteration a plain report is not measured on its own:
            # bound it by a checkpointed one (which includes its report).
            report_s = row["overhead/report_s"] / plain if plain else ckpt_s
            sched_s = row["overhead/started_at"] - fit_at
            fixed = {"scheduling": sched_s, "build": row["overhead/build_s"],
                     "mlflow_setup": row["overhead/tracking_setup_s"], "checkpoint": ckpt_s}
            fixed_s = sum(fixed.values())
            paper_iter_s = PAPER_ITERATION_STEPS / sps
            per_iter = report_s + ckpt_s / PAPER_CHECKPOINT_EVERY
            metric_rows = sum(len(client.get_metric_history(run.info.run_id, key))
                              for key in run.data.metrics)
            rows_per_m = metric_rows / row["timesteps_total"] * TRIAL_STEPS
            print(f"\n{method}: {sps:.1f} env steps/s in training, {iterations} iterations")
            print("  fixed overhead per trial (s): " + ", ".join(
                f"{k} {v:.2f}" for k, v in fixed.items()) + f"; total {fixed_s:.2f}")
            print(f"  per iteration: report {report_s * 1000:.1f} ms, checkpoint "
                  f"{ckpt_s * 1000:.0f} ms (every {PAPER_CHECKPOINT_EVERY} iterations)")
            print(f"  ratio per_iteration_overhead/training_time at the paper's iteration "
                  f"({PAPER_ITERATION_STEPS} env steps, {paper_iter_s:.0f} s): "
                  f"{per_iter / paper_iter_s:.5f} (target < 0.02)")
            print(f"  ratio fixed_overhead/1M-step trial ({TRIAL_STEPS / sps / 3600:.1f} h): "
                  f"{fixed_s / (TRIAL_STEPS / sps):.6f} (target < 0.01)")
            print(f"  MLflow metric rows per 1M env steps: {rows_per_m:,.0f} measured "
                  f"(every {args.log_every} env steps), "
                  f"{rows_per_m * args.log_every / PAPER_ITERATION_STEPS:,.0f} at the paper's "
                  f"{PAPER_ITERATION_STEPS}")
    finally:
        ray.shutdown()
        cluster.shutdown()
        os.killpg(mlflow_proc.pid, signal.SIGTERM)  # the server and its uvicorn worker
        mlflow_proc.wait(timeout=30)


if __name__ == "__main__":
    main()
