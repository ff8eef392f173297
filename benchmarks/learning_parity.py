"""Equal learning: our ``sac`` (RLlib path, CleanRL's layout) against the independent
CleanRL-style loop on Pendulum-v1, the same seeds, the same env steps; or a method on this
checkout against the same method on another one (``--before TREE``: a change's effect on
what the method learns).

    python benchmarks/learning_parity.py [--seeds 0 1 2] [--env-steps 12000] [--every 2000]
    python benchmarks/learning_parity.py --method sac_lle --before TREE --seeds 0 1 2 3 4 \
        --env-steps 8000 --every 2000 --jobs 2 [--token-size 8]

Both use CleanRL's hyperparameters (docs/design.md §5's default protocol; learning starts
after ``--learning-starts`` uniform-random steps; our alpha starts at CleanRL's 1.0, our
``sac.architecture: vanilla``). Every ``--every`` env steps each agent is evaluated by the same
function here: ``--episodes`` deterministic episodes (tanh of the mean action) on a fresh
env with fixed seeds. Prints the evaluation return per checkpoint, implementation and seed,
the band (min .. max over seeds) per checkpoint, and whether the two bands overlap:

    env steps 12000: ours -171 .. -148, cleanrl -189 .. -140: bands overlap

With ``--before TREE`` (e.g. ``git worktree add /tmp/before HEAD``) both sides are our RLlib
path with the method's default layout (``sac`` too; an LLE method with ``--token-size``
features per attention token, the CPU preset's 8 by default), each run in its own process whose
imports come from its checkout (``--jobs`` of them at a time), and the sides are named
``after`` (this checkout) and ``before``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
# A run_in_checkout process imports the service from the checkout it measures.
sys.path.insert(0, os.environ.get("LEARNING_PARITY_CODE", str(REPO)))

ENV = "Pendulum-v1"


def evaluate(policy, episodes: int) -> float:
    """Mean return of ``policy(obs [1, D] tensor) -> action in env bounds`` over fixed seeds."""
    from lle_service.envs import make_env

    env = make_env(ENV, {})
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        done, total = False, 0.0
        while not done:
            with torch.no_grad():
                action = policy(torch.as_tensor(np.asarray(obs, np.float32)[None]))
            obs, reward, terminated, truncated, _ = env.step(np.asarray(action[0]))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def run_ours(seed: int, args) -> dict[int, float]:
    import ray

    from lle_service.builder import build_algorithm_config
    from lle_service.config import Experiment
    from ray.rllib.utils.metrics import ENV_RUNNER_RESULTS, NUM_ENV_STEPS_SAMPLED_LIFETIME

    from lle_service.config.methods import get_method

    # Against CleanRL: its layout; between two checkouts: the method's default layout, with
    # the CPU preset's attention tokens (the paper's scalar tokens are a GPU setting).
    layout = {"architecture": "vanilla"} if args.before is None and args.method == "sac" else {}
    lle = {"lle": {"token_size": args.token_size}} if get_method(args.method).uses_lle else {}
    exp = Experiment.model_validate({
        "env": ENV, "method": args.method, "seed": seed, **lle,
        "protocol": {"preset": "default", "learning_starts": args.learning_starts},
        "sac": {**layout, "initial_alpha": 1.0},
        "stop": {"env_steps": args.env_steps}, "eval": {"at_end": False},
        "tracking": {"enabled": False, "log_every_env_steps": args.every},
    })
    ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR)
    algo = build_algorithm_config(exp).build_algo()
    try:
        module = algo.get_module()
        space = algo.env_runner.env.single_action_space
        low, high = (torch.as_tensor(b, dtype=torch.float32) for b in (space.low, space.high))

        def policy(obs: torch.Tensor) -> torch.Tensor:
            mean, _ = module.policy(module.features(obs))
            return low + (torch.tanh(mean) + 1.0) * 0.5 * (high - low)

        # An iteration is `every` env steps, and the first also holds the random warm-up
        # (learning_starts + every env steps): train until each checkpoint is reached.
        scores, steps = {}, 0
        for checkpoint in checkpoints(args):
            while steps < checkpoint:
                steps = algo.train()[ENV_RUNNER_RESULTS][NUM_ENV_STEPS_SAMPLED_LIFETIME]
            assert steps == checkpoint, (steps, checkpoint)
            scores[checkpoint] = evaluate(policy, args.episodes)
        return scores
    finally:
        algo.stop()
        ray.shutdown()


def run_cleanrl(seed: int, args) -> dict[int, float]:
    from benchmarks.cleanrl_sac import CleanRLSAC, CleanRLSettings
    from lle_service.envs import make_env

    agent = CleanRLSAC(make_env(ENV, {}, seed=seed),
                       CleanRLSettings(learning_starts=args.learning_starts), seed=seed)

    def policy(obs: torch.Tensor) -> torch.Tensor:
        return agent.actor.get_action(obs)[2]

    agent.run(args.learning_starts)
    scores = {}
    for checkpoint in checkpoints(args):
        agent.run(args.every)
        assert agent.global_step == checkpoint
        scores[checkpoint] = evaluate(policy, args.episodes)
    return scores


def run_in_checkout(tree: Path, seed: int, args) -> dict[int, float]:
    """``run_ours`` in a fresh process whose imports come from ``tree``."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker-seed", str(seed),
           "--method", args.method, "--env-steps", str(args.env_steps), "--every",
           str(args.every), "--learning-starts", str(args.learning_starts), "--episodes",
           str(args.episodes), "--token-size", str(args.token_size), "--before", str(tree)]
    env = {**os.environ, "RAY_DISABLE_USAGE_STATS": "1", "PYTHONPATH": str(tree),
           "LEARNING_PARITY_CODE": str(tree)}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=tree)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        sys.exit(f"run in {tree} (seed {seed}) failed:\n{proc.stderr[-4000:]}")
    return {int(k): v for k, v in json.loads(lines[-1][len("RESULT "):]).items()}


def checkpoints(args) -> list[int]:
    """Env steps at which both are evaluated: every `every` steps after the warm-up."""
    return list(range(args.learning_starts + args.every, args.env_steps + 1, args.every))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--env-steps", type=int, default=13_000)
    parser.add_argument("--every", type=int, default=2_000)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--method", default="sac",
                        help="the method to train (against CleanRL: sac only)")
    parser.add_argument("--before", type=Path, default=None, metavar="TREE",
                        help="compare with the method on another checkout instead of CleanRL")
    parser.add_argument("--token-size", type=int, default=8,
                        help="attention token size of an LLE method (8: CPU preset, 1: paper)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="with --before: runs at a time, each in its own process")
    parser.add_argument("--worker-seed", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.worker_seed is not None:  # one run_in_checkout process
        print("RESULT " + json.dumps(run_ours(args.worker_seed, args)), flush=True)
        return
    if args.before is None and args.method != "sac":
        parser.error("--method other than sac needs --before (CleanRL's loop is SAC)")
    if args.before is None:
        names = ("ours", "cleanrl")
        results: dict[str, dict[int, dict[int, float]]] = {name: {} for name in names}
        for seed in args.seeds:  # alternating, so machine load hits both alike
            for name, run in (("ours", run_ours), ("cleanrl", run_cleanrl)):
                results[name][seed] = run(seed, args)
                print(f"seed {seed} {name:8s} " + "  ".join(
                    f"{s}: {v:7.1f}" for s, v in results[name][seed].items()), flush=True)
    else:
        names = ("after", "before")
        trees = {"after": REPO, "before": args.before.resolve()}
        results = {name: {} for name in names}
        # Interleaved (after, before, after, ...), so machine load hits both alike.
        jobs = [(name, seed) for seed in args.seeds for name in names]
        with ThreadPoolExecutor(max_workers=args.jobs) as pool:
            futures = {job: pool.submit(run_in_checkout, trees[job[0]], job[1], args)
                       for job in jobs}
            for (name, seed), future in futures.items():
                results[name][seed] = future.result()
                print(f"seed {seed} {name:8s} " + "  ".join(
                    f"{s}: {v:7.1f}" for s, v in results[name][seed].items()), flush=True)
    a, b = names
    for steps in checkpoints(args):
        bands = {name: [results[name][seed][steps] for seed in args.seeds] for name in names}
        (lo_a, hi_a), (lo_b, hi_b) = ((min(bands[n]), max(bands[n])) for n in names)
        verdict = "bands overlap" if lo_a <= hi_b and lo_b <= hi_a else "bands DISJOINT"
        print(f"env steps {steps}: {a} {lo_a:.0f} .. {hi_a:.0f} (mean {np.mean(bands[a]):.0f}), "
              f"{b} {lo_b:.0f} .. {hi_b:.0f} (mean {np.mean(bands[b]):.0f}): " + verdict)


if __name__ == "__main__":
    main()
