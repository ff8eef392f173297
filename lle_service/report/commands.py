"""The report layer's command line: ``report`` and ``attention``.

Each ``register_<name>(parser)`` adds one subcommand's arguments and its handler. This module
imports only the standard library and the report's constants; a handler imports what it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

from lle_service.report.page import slug
from lle_service.report.stats import DEFAULT_METRIC, NORMALIZATIONS


def _int_at_least(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def run_report(args: argparse.Namespace) -> int:
    from lle_service.report.build import build_report
    from lle_service.report.context import ReportOptions
    from lle_service.report.data import ReportError, RunSource

    source = RunSource(experiment=args.experiment, sweep_id=args.sweep_id)
    out = Path(args.out or Path("reports") / slug(args.experiment or args.sweep_id))
    options = ReportOptions(
        source=source, out=out, tracking_uri=args.tracking_uri, metric=args.metric,
        grid_points=args.grid_points, normalization=args.normalize,
        bootstrap_reps=args.bootstrap_reps, bootstrap_seed=args.bootstrap_seed,
        checkpoints=not args.no_checkpoints, checkpoint_seeds=args.checkpoint_seeds,
        episodes=args.episodes, log=not args.no_log,
    )
    try:
        result = build_report(options)
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {result.page} ({len(result.included)} run(s) averaged in)")
    for record, reason in result.excluded:
        print(f"left out {record.name} ({record.run_id}): {reason}")
    if result.report_run_id:
        print(f"logged to MLflow report run {result.report_run_id} under report/")
    return 0


def register_report(p: argparse.ArgumentParser) -> None:
    p.description = ("Read the runs of an MLflow experiment (or of a sweep) and write a report "
                    "folder: index.html with learning curves, rliable aggregates, ablations, "
                    "sensitivity, checkpoint analyses and a compute table (PNG figures, CSV "
                    "tables). Logs it as the artifacts of a new run tagged "
                    "lle_service.report=1. Only FINISHED runs are averaged; others are listed.")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--experiment", metavar="NAME", help="MLflow experiment name")
    which.add_argument("--sweep-id", metavar="ID",
                       help="the runs tagged sweep_id=ID, in any experiment")
    p.add_argument("--tracking-uri", default=None, metavar="URI",
                   help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, then "
                        "sqlite:///./mlflow.db)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default: reports/NAME); a previous report there is "
                        "replaced, any other non-empty folder refused")
    p.add_argument("--metric", default=DEFAULT_METRIC, metavar="KEY",
                   help=f"metric of the learning curves and final scores (default {DEFAULT_METRIC});"
                        " the matching <prefix>/success_rate is plotted where logged")
    p.add_argument("--grid-points", metavar="N", type=_int_at_least(2), default=100,
                   help="points of the common env-step grid per env (default 100)")
    p.add_argument("--normalize", choices=NORMALIZATIONS, default="minmax",
                   help="per-env score normalisation before aggregating across envs "
                        "(default minmax: (score - min) / (max - min) over the env's runs)")
    p.add_argument("--bootstrap-reps", metavar="N", type=_int_at_least(1), default=2000,
                   help="bootstrap replications of the rliable CIs (default 2000)")
    p.add_argument("--bootstrap-seed", metavar="N", type=int, default=0,
                   help="seed of the bootstrap (default 0)")
    p.add_argument("--no-checkpoints", action="store_true",
                   help="skip the checkpoint analyses (attention maps, local reconstruction "
                        "error): they build envs and roll out policies, the slow part")
    p.add_argument("--checkpoint-seeds", metavar="N", type=_int_at_least(1), default=3,
                   help="runs (lowest seeds) per env and method analysed from checkpoints "
                        "(default 3)")
    p.add_argument("--episodes", metavar="N", type=_int_at_least(1), default=2,
                   help="rollout episodes per analysed checkpoint (default 2)")
    p.add_argument("--no-log", action="store_true",
                   help="write the folder only; do not create the MLflow report run")
    p.set_defaults(func=run_report)


def run_attention(args: argparse.Namespace) -> int:
    from lle_service.report.attention import attention_report
    from lle_service.tracking import log_artifacts_to_run

    out = Path(args.out or Path(args.checkpoint) / "attention")
    try:
        maps, files, meta = attention_report(args.checkpoint, episodes=args.episodes,
                                             out_dir=out, env_name=args.env)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for path in files:
        print(f"wrote {path}")
    if not args.no_tracking and meta.get("run_id"):
        uri = log_artifacts_to_run(meta["run_id"], out, "attention",
                                   cli_uri=args.tracking_uri, stored_uri=meta.get("tracking_uri"))
        print(f"logged to MLflow run {meta['run_id']} at {uri} under attention/")
    return 0


def register_attention(p: argparse.ArgumentParser) -> None:
    p.description = ("Roll out a checkpoint's deterministic policy, record the fusion's "
                     "self-attention and write heatmaps of the early, middle and late thirds "
                     "of the episodes (PNG + .npz); logs them to the checkpoint's MLflow run "
                     "under attention/.")
    p.add_argument("checkpoint", help="checkpoint folder printed by `lle-service train`")
    p.add_argument("--env", default=None,
                   help="environment to roll out in (default: the run's own)")
    p.add_argument("--episodes", type=int, default=3, help="episodes to average (default 3)")
    p.add_argument("--out", default=None, help="output folder (default: CHECKPOINT/attention)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: the one the run used, then "
                        "$MLFLOW_TRACKING_URI, then sqlite:///./mlflow.db)")
    p.add_argument("--no-tracking", action="store_true", help="do not log to MLflow")
    p.set_defaults(func=run_attention)
