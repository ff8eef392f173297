"""Throughput of our RLlib path against the plain-torch reference loop, measured in one run.

    python benchmarks/throughput.py --case pendulum|halfcheetah|lift --method sac|sac_lle [--repeats N]

Each measurement runs in a fresh subprocess (so peak RSS is per path), the two paths
alternate (reference, rllib, rllib, reference, ...) on the same env, protocol, networks,
batch and seed, and only the phase after the random warm-up is timed. The last line per case:

    ratio rllib/reference env_steps_per_s: 0.83

sac_lle uses the CPU preset (attention tokens of 8 features; the paper's scalar tokens are a
GPU setting, docs/design.md §4); pass --token-size 1 for the paper preset.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

#: env, protocol overrides and measured env steps per case. learning_starts is shortened
#: where the preset's warm-up would dominate a benchmark run; the measured phase is
#: unchanged protocol.
CASES = {
    "pendulum": {"env": "Pendulum-v1", "protocol": {"preset": "default", "learning_starts": 1000},
                 "steps": 2048},
    "halfcheetah": {"env": "HalfCheetah-v5",
                    "protocol": {"preset": "default", "learning_starts": 1000}, "steps": 1024},
    "lift": {"env": "Lift", "protocol": {"preset": "robosuite"}, "steps": 2500},
}


def experiment_for(case: str, method: str, token_size: int, seed: int = 0):
    from lle_service.config import Experiment

    spec = CASES[case]
    return Experiment.model_validate({
        "env": spec["env"], "method": method, "seed": seed, "protocol": spec["protocol"],
        "lle": {"token_size": token_size},
        "stop": {"env_steps": 10**7}, "eval": {"at_end": False},
        "tracking": {"enabled": False, "log_every_env_steps": 1000},
    })


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_reference(case: str, method: str, token_size: int, steps: int) -> dict:
    import torch

    from benchmarks.reference_sac import ReferenceSAC

    torch.set_num_threads(1)
    ref = ReferenceSAC(experiment_for(case, method, token_size))
    ref.warm_up()
    phase = ref.run(steps)
    return {"env_steps": phase.env_steps, "updates": phase.updates, "seconds": phase.seconds,
            "buffer_bytes": ref.buffer.nbytes}


def run_rllib(case: str, method: str, token_size: int, steps: int) -> dict:
    import logging

    import ray
    import torch

    from lle_service.builder import build_algorithm_config
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME
    from rllib_models.sac_algorithm import NUM_UPDATES_LIFETIME

    torch.set_num_threads(1)
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR)
    algo = build_algorithm_config(experiment_for(case, method, token_size)).build_algo()
    try:
        def counts(result):
            return (result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME],
                    result.get(NUM_UPDATES_LIFETIME, 0),
                    result.get("lle", {}).get("seconds_total", 0.0))

        steps0, updates0, lle0 = counts(algo.train())  # the random warm-up
        t0 = time.perf_counter()
        done_steps = done_updates = 0
        lle_seconds = 0.0
        while done_steps < steps:
            s, u, lle = counts(algo.train())
            done_steps, done_updates, lle_seconds = s - steps0, u - updates0, lle - lle0
        seconds = time.perf_counter() - t0
        return {"env_steps": done_steps, "updates": done_updates, "seconds": seconds,
                "lle_seconds": lle_seconds, "buffer_bytes": algo.replay.nbytes}
    finally:
        algo.stop()
        ray.shutdown()


def worker(args: argparse.Namespace) -> None:
    run = run_reference if args.worker == "reference" else run_rllib
    out = run(args.case, args.method, args.token_size, args.steps)
    out["peak_rss_mib"] = peak_rss_mib()
    print("RESULT " + json.dumps(out, default=float), flush=True)


def measure(path: str, case: str, method: str, token_size: int, steps: int) -> dict:
    """Run one worker (``reference`` or ``rllib``) in a fresh process; its figures."""
    cmd = [sys.executable, __file__, "--worker", path, "--case", case, "--method", method,
           "--token-size", str(token_size), "--steps", str(steps)]
    env = {**os.environ, "RAY_DISABLE_USAGE_STATS": "1", "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    lines = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        sys.exit(f"{path} worker ({method}) failed:\n{proc.stderr[-4000:]}")
    result = json.loads(lines[-1][len("RESULT "):])
    result["env_steps_per_s"] = result["env_steps"] / result["seconds"]
    result["updates_per_s"] = result["updates"] / result["seconds"]
    result["lle_share"] = result.get("lle_seconds", 0.0) / result["seconds"]
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", choices=sorted(CASES), required=True)
    parser.add_argument("--method", default="sac",
                        help="method name (sac, sac_lle, or any other method of the schema)")
    parser.add_argument("--repeats", type=int, default=3, help="measurements per path")
    parser.add_argument("--steps", type=int, default=None, help="measured env steps per run")
    parser.add_argument("--token-size", type=int, default=8,
                        help="sac_lle attention token size (8: CPU preset, 1: paper)")
    parser.add_argument("--worker", choices=["reference", "rllib"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    steps = args.steps or CASES[args.case]["steps"]
    if args.worker:
        args.steps = steps
        worker(args)
        return

    print(f"case={args.case} method={args.method} token_size={args.token_size} "
          f"measured env steps={steps} repeats={args.repeats}", flush=True)
    results: dict[str, list[dict]] = {"reference": [], "rllib": []}
    for rep in range(args.repeats):
        order = ("reference", "rllib") if rep % 2 == 0 else ("rllib", "reference")
        for path in order:
            r = measure(path, args.case, args.method, args.token_size, steps)
            results[path].append(r)
            print(f"  repeat {rep} {path:9s} env_steps/s {r['env_steps_per_s']:7.1f}  "
                  f"updates/s {r['updates_per_s']:7.1f}  peak RSS {r['peak_rss_mib']:7.0f} MiB",
                  flush=True)
    summary = {path: {k: statistics.median(r[k] for r in rs)
                      for k in ("env_steps_per_s", "updates_per_s", "peak_rss_mib")}
               for path, rs in results.items()}
    for path, s in summary.items():
        print(f"median {path:9s} env_steps/s {s['env_steps_per_s']:7.1f}  updates/s "
              f"{s['updates_per_s']:7.1f}  peak RSS {s['peak_rss_mib']:7.0f} MiB")
    ref, rl = summary["reference"], summary["rllib"]
    print(f"ratio rllib/reference updates_per_s: {rl['updates_per_s'] / ref['updates_per_s']:.2f}")
    print(f"ratio rllib/reference env_steps_per_s: "
          f"{rl['env_steps_per_s'] / ref['env_steps_per_s']:.2f}")


if __name__ == "__main__":
    main()
