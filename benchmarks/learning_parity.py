"""Equal learning: our ``sac`` (RLlib path, CleanRL's layout) against the independent
CleanRL-style loop on Pendulum-v1, the same seeds, the same env steps.

    python benchmarks/learning_parity.py [--seeds 0 1 2] [--env-steps 12000] [--every 2000]

Both use CleanRL's hyperparameters (docs/design.md §5's default protocol; learning starts
after ``--learning-starts`` uniform-random steps; our alpha starts at CleanRL's 1.0, our
``sac.architecture: vanilla``). Every ``--every`` env steps each agent is evaluated by the same
function here: ``--episodes`` deterministic episodes (tanh of the mean action) on a fresh
env with fixed seeds. Prints the evaluation return per checkpoint, implementation and seed,
the band (min .. max over seeds) per checkpoint, and whether the two bands overlap:

    env steps 12000: ours -171 .. -148, cleanrl -189 .. -140: bands overlap
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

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

    exp = Experiment.model_validate({
        "env": ENV, "method": "sac", "seed": seed,
        "protocol": {"preset": "default", "learning_starts": args.learning_starts},
        "sac": {"architecture": "vanilla", "initial_alpha": 1.0},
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
    args = parser.parse_args()
    torch.set_num_threads(1)
    results: dict[str, dict[int, dict[int, float]]] = {"ours": {}, "cleanrl": {}}
    for seed in args.seeds:  # alternating, so machine load hits both alike
        for name, run in (("ours", run_ours), ("cleanrl", run_cleanrl)):
            results[name][seed] = run(seed, args)
            print(f"seed {seed} {name:8s} " + "  ".join(
                f"{s}: {v:7.1f}" for s, v in results[name][seed].items()), flush=True)
    for steps in checkpoints(args):
        bands = {name: [r[steps] for r in per_seed.values()] for name, per_seed in results.items()}
        (lo_a, hi_a), (lo_b, hi_b) = ((min(v), max(v)) for v in bands.values())
        verdict = "bands overlap" if lo_a <= hi_b and lo_b <= hi_a else "bands DISJOINT"
        print(f"env steps {steps}: ours {lo_a:.0f} .. {hi_a:.0f} (mean {np.mean(bands['ours']):.0f}), "
              f"cleanrl {lo_b:.0f} .. {hi_b:.0f} (mean {np.mean(bands['cleanrl']):.0f}): "
              + verdict)


if __name__ == "__main__":
    main()
