"""Env steps per second per seed of N seeds batched into one learner, against today's
unbatched trial (one seed, the RLlib algorithm), measured in one run.

    python benchmarks/seed_batch.py --case reacher|pendulum --methods sac sac_lle \
        --seeds 1 2 5 10 20 [--steps 1000] [--out results.json]

Each measurement is a fresh process: ``unbatched`` is one seed through
``lle_service.builder`` -> ``BackboneSAC`` (what a trial of ``seeds_per_trial: 1`` runs),
``N`` is ``rllib_models.seed_batch.SeedBatchSAC`` with seeds 0..N-1 (what a trial of
``seeds_per_trial: N`` runs). After the untimed random warm-up, ``--steps`` env steps per
seed are timed (wall and this process's CPU), at the protocol's one update per env step.
Printed per row: each seed's env steps/s (wall), all seeds' env steps/s together (seed-steps
/s), its ratio to the unbatched trial's (how many unbatched trials' worth of training one
process does: the per-seed speed-up), CPU milliseconds per seed-step, peak RSS per seed. The cases are the learning-regime backbone on Reacher-v5
(d = 32, hidden 64, batch 128: tune_configs/learning_regime.yaml) and the CPU preset on
Pendulum-v1 (d = 128, hidden 256, batch 256: tune_configs/quickstart.yaml's sizes).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

CASES = {
    "reacher": {"env": "gymnasium:Reacher-v5",
                "protocol": {"preset": "default", "learning_starts": 1000, "batch_size": 128,
                             "lle_batch_size": 256},
                "sac": {"feature_dim": 32, "encoder_hidden": [64], "actor_hidden": [64, 64],
                        "critic_hidden": [64, 64]},
                "lle": {"token_size": 8, "n_max_w": 20, "n_max_z": 20}},
    "pendulum": {"env": "Pendulum-v1",
                 "protocol": {"preset": "default", "learning_starts": 1000},
                 "sac": {}, "lle": {"token_size": 8}},
}


def experiment_for(case: str, method: str, seed: int = 0):
    from lle_service.config import Experiment

    spec = CASES[case]
    return Experiment.model_validate({
        "env": spec["env"], "method": method, "seed": seed, "protocol": spec["protocol"],
        "sac": spec["sac"], "lle": spec["lle"], "stop": {"env_steps": 10**7},
        "eval": {"at_end": False}, "tracking": {"enabled": False, "log_every_env_steps": 100}})


def _timed(algo_train, counts, steps: int) -> dict:
    """Iterations until the warm-up is over (untimed), then until ``steps`` more."""
    while True:
        env_steps, _ = counts(algo_train())
        if env_steps >= 1000:
            break
    start_steps, start_updates = env_steps, counts(None)[1]
    t0, c0 = time.perf_counter(), time.process_time()
    while env_steps - start_steps < steps:
        env_steps, updates = counts(algo_train())
    return {"env_steps": env_steps - start_steps, "updates": updates - start_updates,
            "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0}


def run_unbatched(case: str, method: str, steps: int) -> dict:
    import logging

    import ray
    import torch

    from lle_service.builder import build_algorithm_config
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME
    from rllib_models.sac_algorithm import NUM_UPDATES_LIFETIME

    torch.set_num_threads(1)
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR)
    algo = build_algorithm_config(experiment_for(case, method)).build_algo()
    last = {}

    def counts(result):
        if result is not None:
            last["steps"] = result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME]
            last["updates"] = result.get(NUM_UPDATES_LIFETIME, 0)
        return last["steps"], last["updates"]

    try:
        return _timed(algo.train, counts, steps)
    finally:
        algo.stop()
        ray.shutdown()


def run_batched(case: str, method: str, steps: int, n: int) -> dict:
    import torch

    from lle_service.orchestration.seed_batch import SeedBatch, seed_experiments

    torch.set_num_threads(1)
    batch = SeedBatch(seed_experiments(experiment_for(case, method), range(n)))
    last = {}

    def counts(results):
        if results is not None:
            last["steps"] = results[0]["env_runners"]["num_env_steps_sampled_lifetime"]
            last["updates"] = results[0]["num_sac_updates_lifetime"]
        return last["steps"], last["updates"]

    try:
        return _timed(batch.algo.train, counts, steps)
    finally:
        batch.stop()


def worker(args: argparse.Namespace) -> None:
    if args.n == 0:
        result = run_unbatched(args.case, args.method, args.steps)
    else:
        result = run_batched(args.case, args.method, args.steps, args.n)
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print("RESULT " + json.dumps(result), flush=True)


def measure(case: str, method: str, steps: int, n: int) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--case", case, "--method", method,
           "--steps", str(steps), "--n", str(n)]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO)
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    if out.returncode or not lines:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{out.stderr[-3000:]}")
    return json.loads(lines[-1][len("RESULT "):])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=sorted(CASES), default="reacher")
    parser.add_argument("--methods", nargs="+", default=["sac", "sac_lle"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 5, 10, 20])
    parser.add_argument("--steps", type=int, default=1000, help="timed env steps per seed")
    parser.add_argument("--out", type=Path, help="also write the rows as JSON here")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--method", help=argparse.SUPPRESS)
    parser.add_argument("--n", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    rows = []
    print(f"case {args.case}, {args.steps} timed env steps per seed, one update each")
    print(f"{'method':8} {'seeds':>9} {'steps/s/seed':>12} {'seed-steps/s':>12} "
          f"{'x unbatched':>11} {'CPU ms/seed-step':>16} {'RSS MiB/seed':>12}")
    for method in args.methods:
        base = None
        for n in [0, *args.seeds]:
            result = measure(args.case, method, args.steps, n)
            seeds = max(n, 1)
            rate = result["env_steps"] / result["seconds"]
            base = base or rate
            row = {"case": args.case, "method": method, "seeds": n or "unbatched",
                   "env_steps_per_s_per_seed": rate,
                   "ratio_to_unbatched": rate * seeds / base,
                   "total_env_steps_per_s": rate * seeds,
                   "cpu_ms_per_seed_step": 1e3 * result["cpu_seconds"]
                   / (result["env_steps"] * seeds),
                   "peak_rss_mib_per_seed": result["peak_rss_mib"] / seeds, **result}
            rows.append(row)
            print(f"{method:8} {str(row['seeds']):>9} {rate:12.1f} {rate * seeds:12.1f} "
                  f"{rate * seeds / base:11.2f} {row['cpu_ms_per_seed_step']:16.2f} "
                  f"{row['peak_rss_mib_per_seed']:12.0f}", flush=True)
    if args.out:
        args.out.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
