"""What the paper's full grid costs, extrapolated from measured trials.

For each paper grid, reads the runs of an MLflow experiment this machine ran under that
grid's protocol, and per method
measures the training speed of its protocol cycles (median env steps/s over the logged
iterations after the random warm-up, which include their evaluations) and the fixed cost of
a trial (wall time not explained by those iterations: env and module build, warm-up,
checkpoints). It then prices a trial of ``--env-steps`` env steps, and the paper's grids
(``tune_configs/paper_robosuite.yaml``, ``paper_dexgym.yaml``: trials per method counted by
expanding each file) in trial-hours and in wall hours on N nodes running
``--trials-per-node`` trials at a time. It prints a Markdown table (``--out`` writes it too).

Only what was measured is priced: a method without runs in the experiment is listed as not
measured, and so are GPU learners unless a run's ``hardware.gpu`` tag names one. Speeds are
those of the measured protocol, env and backbone; the header says which.

    python benchmarks/grid_cost.py \
        --price tune_configs/paper_robosuite.yaml sqlite:///mlflow.db repro-lift-cpu
"""

from __future__ import annotations

import argparse
import statistics
import sys
from collections import Counter, defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PAPER_GRIDS = ("tune_configs/paper_robosuite.yaml", "tune_configs/paper_dexgym.yaml")


def trials_per_method(path: Path) -> tuple[str, Counter]:
    """(protocol preset, trials per method) of a sweep file, by its own expansion."""
    from lle_service.config import load_config

    sweep = load_config(path)
    experiments = sweep.expand()
    presets = {e.protocol.preset for e in experiments}
    return "/".join(sorted(presets)), Counter(e.method for e in experiments)


def measured_runs(uri: str, experiment: str, preset: str) -> dict[str, list[dict[str, float]]]:
    """Per method: each run's (of protocol ``preset``) wall time, env steps and its cycles'
    env steps/s (runs that stopped early count too: their logged cycles are measurements)."""
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        sys.exit(f"error: no MLflow experiment {experiment!r} at {uri}")
    out: dict[str, list[dict[str, float]]] = defaultdict(list)
    for run in client.search_runs([exp.experiment_id]):
        if (run.data.tags.get("lle_service.report") == "1"
                or run.data.params.get("protocol.preset") != preset):
            continue
        speeds = client.get_metric_history(run.info.run_id, "perf/env_steps_per_s")
        steps = client.get_metric_history(run.info.run_id, "env_steps")
        wall = client.get_metric_history(run.info.run_id, "perf/wall_s")
        if len(speeds) < 3 or not wall:
            continue
        # The first row is the random warm-up (no updates): not a protocol cycle.
        cycles = sorted(speeds, key=lambda m: m.step)[1:]
        total_steps = max(m.value for m in steps)
        warmup_steps = min(m.step for m in speeds)
        cycle_rate = statistics.median(m.value for m in cycles)
        wall_s = max(m.value for m in wall)
        out[run.data.tags.get("method", "?")].append({
            "wall_s": wall_s,
            "env_steps": total_steps,
            "cycle_steps_per_s": cycle_rate,
            "fixed_s": max(wall_s - (total_steps - warmup_steps) / cycle_rate, 0.0),
            "gpu": run.data.tags.get("hardware.gpu", "none") not in ("", "none"),
            "env": run.data.tags.get("env", "?"),
            "status": run.info.status,
        })
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--price", nargs=3, action="append", required=True,
                   metavar=("GRID", "TRACKING_URI", "EXPERIMENT"),
                   help="price the sweep file GRID with the runs of EXPERIMENT at TRACKING_URI "
                        "(runs of the grid's protocol); repeatable")
    p.add_argument("--env-steps", type=int, default=1_000_000, help="steps per priced trial")
    p.add_argument("--trials-per-node", type=int, default=2,
                   help="trials a node runs at once (2 on these 2-core machines)")
    p.add_argument("--nodes", type=int, nargs="+", default=[1, 10, 50])
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)

    lines: list[str] = []
    for grid, uri, experiment in args.price:
        preset, counts = trials_per_method(REPO / grid)
        runs = measured_runs(uri, experiment, preset)
        if not runs:
            sys.exit(f"error: no {preset}-protocol runs with logged cycles in {experiment!r}")
        envs = sorted({r["env"] for rs in runs.values() for r in rs})
        statuses = Counter(r["status"] for rs in runs.values() for r in rs)
        lines += [f"### `{grid}` ({sum(counts.values())} trials, protocol {preset})", "",
                  f"Measured on MLflow experiment `{experiment}`: {', '.join(envs)}, runs "
                  + ", ".join(f"{n} {s}" for s, n in sorted(statuses.items()))
                  + f"; a trial priced at {args.env_steps:,} env steps.", "",
                  "| method | runs | cycle env steps/s (median) | fixed s per trial | hours per "
                  f"{args.env_steps:,}-step trial | trials in the grid |",
                  "| --- | --- | --- | --- | --- | --- |"]
        hours: dict[str, float] = {}
        for method, rs in sorted(runs.items()):
            rate = statistics.median(r["cycle_steps_per_s"] for r in rs)
            fixed = statistics.median(r["fixed_s"] for r in rs)
            hours[method] = (fixed + args.env_steps / rate) / 3600
            lines.append(f"| {method} | {len(rs)} | {rate:.1f} | {fixed:.0f} | "
                         f"{hours[method]:.1f} | {counts.get(method, 0)} |")
        missing = sorted(set(counts) - set(hours))
        slowest = max(hours.values())
        trial_hours = sum(n * hours.get(m, slowest) for m, n in counts.items())
        gpu = any(r["gpu"] for rs in runs.values() for r in rs)
        lines += ["", "| trial-hours (CPU) | " + " | ".join(
            f"wall hours on {n} node(s)" for n in args.nodes) + " | GPU learners |",
                  "| --- | " + " | ".join("---" for _ in args.nodes) + " | --- |",
                  f"| {trial_hours:,.0f} | " + " | ".join(
                      f"{trial_hours / (n * args.trials_per_node):,.0f}" for n in args.nodes)
                  + f" | {'measured runs used a GPU' if gpu else 'not measured (no GPU run)'} |", ""]
        if missing:
            lines += [f"Not measured, priced at the slowest measured method "
                      f"({slowest:.1f} h per trial): {', '.join(missing)}.", ""]
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
