"""Throughput of our RLlib path against a plain-torch loop, measured in one run.

    python benchmarks/throughput.py --case pendulum|halfcheetah|lift --method sac|sac_lle [--repeats N]
    python benchmarks/throughput.py --case pendulum|halfcheetah --baseline cleanrl [--repeats N]

Baselines: ``reference`` (default; benchmarks/reference_sac.py: our module, optimizers and
update functions without RLlib, so the ratio is RLlib's overhead) or ``cleanrl``
(benchmarks/cleanrl_sac.py: an independent CleanRL-style SAC; our ``sac`` then runs CleanRL's
layout, ``sac.architecture: vanilla``, unless ``--architecture`` says otherwise). Each
measurement runs in a fresh subprocess (so peak RSS is per path), the two paths alternate
(baseline, rllib, rllib, baseline, ...) on the same env, protocol, batch and seed, and only
the phase after the random warm-up is timed. The last line per case:

    ratio rllib/reference env_steps_per_s: 0.83     (or: ratio rllib/cleanrl ...)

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


def experiment_for(case: str, method: str, token_size: int, seed: int = 0,
                   architecture: str = "shared_encoder"):
    from lle_service.config import Experiment

    spec = CASES[case]
    return Experiment.model_validate({
        "env": spec["env"], "method": method, "seed": seed, "protocol": spec["protocol"],
        "sac": {"architecture": architecture},
        "lle": {"token_size": token_size},
        "stop": {"env_steps": 10**7}, "eval": {"at_end": False},
        "tracking": {"enabled": False, "log_every_env_steps": 1000},
    })


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_reference(case: str, method: str, token_size: int, steps: int, architecture: str) -> dict:
    import torch

    from benchmarks.reference_sac import ReferenceSAC

    torch.set_num_threads(1)
    ref = ReferenceSAC(experiment_for(case, method, token_size, architecture=architecture))
    ref.warm_up()
    c0 = time.process_time()
    phase = ref.run(steps)
    return {"env_steps": phase.env_steps, "updates": phase.updates, "seconds": phase.seconds,
            "cpu_seconds": time.process_time() - c0, "buffer_bytes": ref.buffer.nbytes}


def run_cleanrl(case: str, method: str, token_size: int, steps: int, architecture: str) -> dict:
    """The independent CleanRL-style loop on the same env (built by the project's registry,
    outside the timed phase) with the case's warm-up and batch."""
    import torch

    from benchmarks.cleanrl_sac import CleanRLSAC, CleanRLSettings
    from lle_service.envs import make_env

    torch.set_num_threads(1)
    exp = experiment_for(case, "sac", token_size)
    protocol = exp.protocol
    if (protocol.train_every, protocol.gradient_steps) != (1, 1):
        raise SystemExit(f"--baseline cleanrl needs a UTD-1 case; {case} is not one")
    env = make_env(exp.env.name, exp.env.options, horizon=protocol.horizon, seed=exp.seed)
    agent = CleanRLSAC(env, CleanRLSettings(learning_starts=protocol.learning_starts,
                                            batch_size=protocol.batch_size), seed=exp.seed)
    agent.run(protocol.learning_starts)  # the random warm-up, untimed
    c0 = time.process_time()
    seconds = agent.run(steps)
    return {"env_steps": steps, "updates": steps, "seconds": seconds,
            "cpu_seconds": time.process_time() - c0,
            "buffer_bytes": sum(a.nbytes for a in (agent.rb.obs, agent.rb.next_obs,
                                                   agent.rb.actions, agent.rb.rewards))}


def run_rllib(case: str, method: str, token_size: int, steps: int, architecture: str) -> dict:
    import logging

    import ray
    import torch

    from lle_service.builder import build_algorithm_config
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME
    from rllib_models.sac_algorithm import NUM_UPDATES_LIFETIME

    torch.set_num_threads(1)
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR)
    algo = build_algorithm_config(
        experiment_for(case, method, token_size, architecture=architecture)).build_algo()
    try:
        def counts(result):
            return (result[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME],
                    result.get(NUM_UPDATES_LIFETIME, 0),
                    result.get("lle", {}).get("seconds_total", 0.0))

        steps0, updates0, lle0 = counts(algo.train())  # the random warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        done_steps = done_updates = 0
        lle_seconds = 0.0
        while done_steps < steps:
            s, u, lle = counts(algo.train())
            done_steps, done_updates, lle_seconds = s - steps0, u - updates0, lle - lle0
        seconds = time.perf_counter() - t0
        return {"env_steps": done_steps, "updates": done_updates, "seconds": seconds,
                "cpu_seconds": time.process_time() - c0,
                "lle_seconds": lle_seconds, "buffer_bytes": algo.replay.nbytes}
    finally:
        algo.stop()
        ray.shutdown()


def worker(args: argparse.Namespace) -> None:
    run = {"reference": run_reference, "cleanrl": run_cleanrl, "rllib": run_rllib}[args.worker]
    out = run(args.case, args.method, args.token_size, args.steps, args.architecture)
    out["peak_rss_mib"] = peak_rss_mib()
    print("RESULT " + json.dumps(out, default=float), flush=True)


def measure(path: str, case: str, method: str, token_size: int, steps: int,
            architecture: str = "shared_encoder", repo: Path = REPO) -> dict:
    """Run one worker (``reference``, ``cleanrl`` or ``rllib``) in a fresh process; its
    figures. ``repo``: the checkout whose code the worker runs (another one, e.g. a
    ``git worktree`` of an earlier commit, for a before/after comparison)."""
    cmd = [sys.executable, str(repo / "benchmarks" / "throughput.py"), "--worker", path,
           "--case", case, "--method", method, "--token-size", str(token_size),
           "--steps", str(steps), "--architecture", architecture]
    env = {**os.environ, "RAY_DISABLE_USAGE_STATS": "1", "PYTHONPATH": str(repo)}
    for _attempt in range(3):
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=repo)
        # On a heavily loaded machine ray.init can miss Ray's fixed 30 s raylet start-up
        # window (ray/_private/node.py); nothing was measured yet, so start the worker again.
        if "timed out during startup" not in proc.stderr:
            break
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        sys.exit(f"{path} worker ({method}) failed:\n{proc.stderr[-4000:]}")
    result = json.loads(lines[-1][len("RESULT "):])
    result["env_steps_per_s"] = result["env_steps"] / result["seconds"]
    result["env_steps_per_cpu_s"] = result["env_steps"] / result["cpu_seconds"]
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
    parser.add_argument("--baseline", choices=["reference", "cleanrl"], default="reference",
                        help="the plain-torch loop to compare with (cleanrl: method sac only)")
    parser.add_argument("--architecture", choices=["shared_encoder", "vanilla"], default=None,
                        help="sac.architecture of our path (default: vanilla against "
                             "cleanrl, shared_encoder against reference)")
    parser.add_argument("--worker", choices=["reference", "cleanrl", "rllib"],
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    steps = args.steps or CASES[args.case]["steps"]
    if args.architecture is None:
        args.architecture = "vanilla" if args.baseline == "cleanrl" else "shared_encoder"
    if args.worker:
        args.steps = steps
        worker(args)
        return
    if args.baseline == "cleanrl" and args.method != "sac":
        parser.error("--baseline cleanrl compares method sac only")

    base = args.baseline
    print(f"case={args.case} method={args.method} architecture={args.architecture} "
          f"baseline={base} token_size={args.token_size} measured env steps={steps} "
          f"repeats={args.repeats}", flush=True)
    results: dict[str, list[dict]] = {base: [], "rllib": []}
    for rep in range(args.repeats):
        order = (base, "rllib") if rep % 2 == 0 else ("rllib", base)
        for path in order:
            r = measure(path, args.case, args.method, args.token_size, steps, args.architecture)
            results[path].append(r)
            print(f"  repeat {rep} {path:9s} env_steps/s {r['env_steps_per_s']:7.1f}  "
                  f"per CPU-s {r['env_steps_per_cpu_s']:7.1f}  updates/s "
                  f"{r['updates_per_s']:7.1f}  peak RSS {r['peak_rss_mib']:7.0f} MiB",
                  flush=True)
    summary = {path: {k: statistics.median(r[k] for r in rs)
                      for k in ("env_steps_per_s", "env_steps_per_cpu_s", "updates_per_s",
                                "peak_rss_mib")}
               for path, rs in results.items()}
    for path, s in summary.items():
        print(f"median {path:9s} env_steps/s {s['env_steps_per_s']:7.1f}  per CPU-s "
              f"{s['env_steps_per_cpu_s']:7.1f}  updates/s {s['updates_per_s']:7.1f}  "
              f"peak RSS {s['peak_rss_mib']:7.0f} MiB")
    ref, rl = summary[base], summary["rllib"]
    print(f"ratio rllib/{base} updates_per_s: {rl['updates_per_s'] / ref['updates_per_s']:.2f}")
    # The process's CPU time is the steadier measure on a loaded machine (docs/throughput.md).
    print(f"ratio rllib/{base} env_steps_per_cpu_s: "
          f"{rl['env_steps_per_cpu_s'] / ref['env_steps_per_cpu_s']:.2f}")
    print(f"ratio rllib/{base} env_steps_per_s: "
          f"{rl['env_steps_per_s'] / ref['env_steps_per_s']:.2f}")


if __name__ == "__main__":
    main()
