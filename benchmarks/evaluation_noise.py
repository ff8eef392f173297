"""Is one evaluation's noise small against the spread between runs? The check behind a
sweep's ``eval.episodes`` (docs/results/learning_regime/README.md).

    python benchmarks/evaluation_noise.py --tracking-uri URI --experiment NAME

For every env x method of the experiment's FINISHED training runs (report runs left out),
from the metrics each run logged at its last evaluation: the median over runs of the
evaluation's standard error (``eval/episode_return_std`` over sqrt(``eval.episodes``): the
noise of one evaluation's mean return), the standard deviation across runs of the final
``eval/episode_return_mean`` (the spread the comparison's CIs are made of), and their ratio.
The evaluation's share of the variance between runs is about ratio squared.

Then, per env and pair of methods over the seeds both ran: the standard deviation across
seeds of the paired difference of their final returns beside the unpaired one,
sqrt(var_x + var_y). A run's evaluation episodes are reset with seeds derived from the run's
seed alone, so the methods of one seed are evaluated on the same episodes (the same Reacher
targets, the same Fetch goals) and the part of the spread that is the episodes' draw cancels
in the paired difference; a paired SD well below the unpaired one says so.
"""

from __future__ import annotations

import argparse
import math
import statistics
from collections import defaultdict


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--experiment", required=True)
    args = parser.parse_args()

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=args.tracking_uri)
    experiment = client.get_experiment_by_name(args.experiment)
    if experiment is None:
        raise SystemExit(f"--experiment: no MLflow experiment {args.experiment!r}")
    by_seed: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    errors: dict[tuple[str, str], list[float]] = defaultdict(list)
    for run in client.search_runs([experiment.experiment_id], max_results=10_000):
        metrics, tags = run.data.metrics, run.data.tags
        if (run.info.status != "FINISHED" or tags.get("lle_service.report")
                or "eval/episode_return_std" not in metrics):
            continue
        key = (tags["env"], tags["method"])
        by_seed[key][int(tags["seed"])] = metrics["eval/episode_return_mean"]
        episodes = int(run.data.params["eval.episodes"])
        errors[key].append(metrics["eval/episode_return_std"] / math.sqrt(episodes))
    print("env,method,runs,eval_standard_error_median,between_run_std,ratio")
    for key, finals in sorted(by_seed.items()):
        if len(finals) < 2:
            continue
        se, spread = statistics.median(errors[key]), statistics.stdev(finals.values())
        print(f"{key[0]},{key[1]},{len(finals)},{se:.3f},{spread:.3f},{se / spread:.2f}")
    print_paired(by_seed)


def print_paired(by_seed: dict[tuple[str, str], dict[int, float]]) -> None:
    """Per env and method pair: SD over shared seeds of the paired and unpaired differences."""
    print("env,x,y,seeds,mean_difference,paired_difference_std,unpaired_difference_std,ratio")
    for (env, x), xs in sorted(by_seed.items()):
        for (env_y, y), ys in sorted(by_seed.items()):
            seeds = sorted(set(xs) & set(ys))
            if env_y != env or y <= x or len(seeds) < 2:
                continue
            differences = [xs[s] - ys[s] for s in seeds]
            paired = statistics.stdev(differences)
            unpaired = math.hypot(statistics.stdev(xs[s] for s in seeds),
                                  statistics.stdev(ys[s] for s in seeds))
            print(f"{env},{x},{y},{len(seeds)},{statistics.mean(differences):.3f},"
                  f"{paired:.3f},{unpaired:.3f},{paired / unpaired:.2f}")


if __name__ == "__main__":
    main()
