"""The return of the policy that holds still (action 0 at every step) beside the fixed
references the report normalises by: a lower line that a random policy's score does not
give on tasks whose reward charges for control.

    python benchmarks/zero_action_returns.py gymnasium:Reacher-v5 gymnasium:Pusher-v5 \
        [--episodes 10] [--seed 0] [--final-scores REPORT/tables/final_scores.csv]

On MuJoCo arms whose reward subtracts a control cost (Reacher, Pusher) a uniformly random
policy pays that cost at every step, so "halfway from random to a good score" can be
reached by not moving: docs/results/learning_regime/README.md reads its results against
this line. Episodes are seeded seed, seed + 1, ... through the service's own env
construction (``lle_service.envs.make_env``, default options and registered horizon, the
same path `lle-service references` measures the random policy on). Prints one line per env:
the mean and std of the returns and the mean in the report's normalised units
((score - random) / (upper - random), with the reference entry of the env's default horizon
and options in lle_service/report/reference_scores.json, as a run of it would use).
With ``--final-scores`` (a report's per-run table) it also prints, per env and variant, how
many runs' final evaluation returns are above the hold-still mean, and their mean.
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def zero_action_returns(env_name: str, episodes: int, seed: int) -> list[float]:
    """Undiscounted returns of ``episodes`` episodes of action 0, reset with seeds
    seed, seed + 1, ..."""
    from lle_service.envs import make_env

    env = make_env(env_name, seed=seed)
    try:
        returns = []
        for episode in range(episodes):
            env.reset(seed=seed + episode)
            total, done = 0.0, False
            while not done:
                _, reward, terminated, truncated, _ = env.step(
                    np.zeros(env.action_space.shape, dtype=env.action_space.dtype))
                total += float(reward)
                done = terminated or truncated
            returns.append(total)
        return returns
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("envs", nargs="+", help="service env names, e.g. gymnasium:Reacher-v5")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--final-scores", type=Path,
                        help="a report's tables/final_scores.csv, read against the line")
    args = parser.parse_args()
    from lle_service.report.references import (default_horizon, load_table,
                                                resolved_options)

    entries = load_table()
    print("env,zero_action_mean,zero_action_std,random_mean,upper,zero_action_normalised")
    still: dict[str, float] = {}
    for name in args.envs:
        returns = zero_action_returns(name, args.episodes, args.seed)
        mean, std = float(np.mean(returns)), float(np.std(returns))
        still[name] = mean
        horizon, options = default_horizon(name), resolved_options(name, None)
        entry = next((e for e in entries if (e.env, e.horizon, e.options)
                      == (name, horizon, options)), None)
        if entry is None or not entry.usable:
            print(f"{name},{mean:.2f},{std:.2f},,,")
            continue
        print(f"{name},{mean:.2f},{std:.2f},{entry.random.return_mean:.2f},"
              f"{entry.upper.value:.2f},{entry.normalize(mean):.3f}")
    if args.final_scores:
        print_against_still(args.final_scores, still)


def print_against_still(path: Path, still: dict[str, float]) -> None:
    """Per env and variant of a report's final scores: runs above the hold-still mean."""
    scores: dict[tuple[str, str], list[float]] = defaultdict(list)
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row["env"] in still and row["metric"] == "eval/episode_return_mean":
                scores[(row["env"], row["variant"])].append(float(row["score"]))
    print("env,variant,runs,runs_above_zero_action,final_mean")
    for (env, variant), values in sorted(scores.items()):
        above = sum(v > still[env] for v in values)
        print(f"{env},{variant},{len(values)},{above},{np.mean(values):.2f}")


if __name__ == "__main__":
    main()
