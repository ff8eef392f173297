"""The report layer's command line: ``report``, ``attention`` and ``references``.

Each ``register_<name>(parser)`` adds one subcommand's arguments and its handler. This module
imports only the standard library and the report's constants; a handler imports what it runs.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable

from lle_service.report.page import slug
from lle_service.report.stats import (
    BASELINE_METHOD,
    DEFAULT_LEVEL_FRACTIONS,
    DEFAULT_METRIC,
    NORMALIZATIONS,
    TRAINING_METRIC,
)


def _int_at_least(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _fractions(text: str) -> tuple[float, ...]:
    """``0.5,0.8`` -> (0.5, 0.8): distinct fractions in (0, 1], ascending."""
    try:
        values = sorted({float(part) for part in text.split(",") if part.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a comma-separated list of numbers: {text!r}") from None
    if not values or not all(0 < v <= 1 for v in values):
        raise argparse.ArgumentTypeError(f"fractions must be in (0, 1], got {text!r}")
    return tuple(values)


def _error(err: BaseException) -> int:
    print(f"error: {err}", file=sys.stderr)
    return 2


def _out_dir(arg: str | None, default: Path) -> Path:
    """--out, checked before any work (``report.output``: raises OutputError)."""
    from lle_service.report.output import check_out_dir

    out = Path(arg) if arg else default
    check_out_dir(out)
    return out


def _tracking_uri(cli_uri: str | None, stored_uri: str | None = None) -> str:
    """The public tracking URI (credentials moved into this process's environment, so
    MLflow's own messages cannot show them: ``lle_service.tracking``)."""
    from lle_service.tracking import resolve_tracking_uri, secure_tracking_uri

    return secure_tracking_uri(resolve_tracking_uri(cli_uri, stored_uri))


def run_report(args: argparse.Namespace) -> int:
    from lle_service.report.output import OutputError, staged_output

    try:
        out = _out_dir(args.out, Path("reports") / slug(args.experiment or args.sweep_id))
    except OutputError as err:
        return _error(err)
    from lle_service.report.build import build_report
    from lle_service.report.context import ReportOptions
    from lle_service.report.data import ReportError, RunSource
    from lle_service.tracking import TrackingError

    source = RunSource(experiment=args.experiment, sweep_id=args.sweep_id)
    try:
        tracking_uri = _tracking_uri(args.tracking_uri)
        with staged_output(out, "report") as staging:
            options = ReportOptions(
                source=source, out=staging, tracking_uri=tracking_uri, metric=args.metric,
                grid_points=args.grid_points, normalization=args.normalize,
                references=Path(args.references) if args.references else None,
                allow_mixed_provenance=args.allow_mixed_provenance,
                bootstrap_reps=args.bootstrap_reps, bootstrap_seed=args.bootstrap_seed,
                checkpoints=not args.no_checkpoints, checkpoint_seeds=args.checkpoint_seeds,
                episodes=args.episodes, log=not args.no_log,
                level_fractions=args.level_fractions,
            )
            result = build_report(options)
    except (ReportError, OutputError, TrackingError) as err:
        return _error(err)
    print(f"wrote {out / result.page.relative_to(staging)} "
          f"({len(result.included)} run(s) averaged in)")
    for record, reason in result.excluded:
        print(f"left out {record.name} ({record.run_id}): {reason}")
    if result.report_run_id:
        print(f"logged to MLflow report run {result.report_run_id} under report/; its "
              f"experiment's runs: {result.mlflow_ui}")
    return 0


def register_report(p: argparse.ArgumentParser) -> None:
    p.description = ("Read the runs of an MLflow experiment (or of a sweep) and write a report "
                    "folder: index.html with provenance, evaluation curves, rliable aggregates "
                    "(IQM, median, mean, optimality gap with stratified-bootstrap CIs), "
                    "performance profiles, IQM sample-efficiency curves, env steps to a "
                    "fraction of sac's final level, probabilities of improvement, the "
                    "smallest detectable difference (power), ablations, sensitivity, "
                    "checkpoint analyses with their controls and a compute table (PNG + SVG "
                    "figures, CSV tables). Logs it as the artifacts of a new run tagged "
                    "lle_service.report=1. Only FINISHED runs are averaged; others are "
                    "listed.")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--experiment", metavar="NAME", help="MLflow experiment name")
    which.add_argument("--sweep-id", metavar="ID",
                       help="the runs tagged sweep_id=ID, in any experiment")
    p.add_argument("--tracking-uri", default=None, metavar="URI",
                   help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, then "
                        "sqlite:///./mlflow.db)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default: reports/NAME): a new or empty folder, or one "
                        "an earlier report/attention wrote (only the files its manifest "
                        "lists are replaced); any other non-empty folder is refused")
    p.add_argument("--metric", default=DEFAULT_METRIC, metavar="KEY",
                   help=f"headline metric of the curves, final scores and aggregates (default "
                        f"{DEFAULT_METRIC}, the deterministic policy's evaluation return); the "
                        f"matching <prefix>/success_rate is reported where logged and "
                        f"{TRAINING_METRIC} is drawn as a secondary curve")
    p.add_argument("--grid-points", metavar="N", type=_int_at_least(2), default=100,
                   help="points of the common env-step grid per env (default 100)")
    # Not argparse choices: a refused value (minmax) gets its reason in one line.
    p.add_argument("--normalize", default=NORMALIZATIONS[0], metavar="|".join(NORMALIZATIONS),
                   help="per-env normalisation before aggregating across envs (default "
                        "reference: (score - random) / (upper - random) with the fixed "
                        "references of `lle-service references`; envs without them stay raw "
                        "and are aggregated only within themselves; none: raw scores). "
                        "Min-max over the compared runs is refused.")
    p.add_argument("--references", default=None, metavar="PATH",
                   help="reference table (default: the one shipped with the code, "
                        "lle_service/report/reference_scores.json)")
    p.add_argument("--allow-mixed-provenance", action="store_true",
                   help="aggregate runs that ran different commits or package versions "
                        "(refused by default); the page flags the mix")
    p.add_argument("--bootstrap-reps", metavar="N", type=_int_at_least(1), default=2000,
                   help="bootstrap replications of the rliable CIs (default 2000)")
    p.add_argument("--bootstrap-seed", metavar="N", type=int, default=0,
                   help="seed of the bootstrap (default 0)")
    default_fractions = ",".join(f"{f:g}" for f in DEFAULT_LEVEL_FRACTIONS)
    p.add_argument("--level-fractions", metavar="F[,F...]", type=_fractions,
                   default=DEFAULT_LEVEL_FRACTIONS,
                   help=f"fractions of {BASELINE_METHOD}'s final IQM normalised score whose "
                        "env steps to reach the report gives per variant, per env and across "
                        f"envs (default {default_fractions})")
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
    from lle_service.report.output import OutputError, staged_output

    try:
        out = _out_dir(args.out, Path(args.checkpoint) / "attention")
    except OutputError as err:
        return _error(err)
    from lle_service.report.attention import attention_report
    from lle_service.tracking import TrackingError, log_artifacts_to_run

    logged = None
    try:
        with staged_output(out, "attention") as staging:
            maps, files, meta = attention_report(args.checkpoint, episodes=args.episodes,
                                                 out_dir=staging, env_name=args.env)
            if not args.no_tracking and meta.get("run_id"):
                uri = _tracking_uri(args.tracking_uri, meta.get("tracking_uri"))
                logged = log_artifacts_to_run(meta["run_id"], staging, "attention", cli_uri=uri)
    except (FileNotFoundError, ValueError, TrackingError) as err:  # OutputError: a ValueError
        return _error(err)
    for path in files:
        print(f"wrote {out / path.relative_to(staging)}")
    if logged:
        print(f"logged to MLflow run {meta['run_id']} at {logged} under attention/")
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
    p.add_argument("--out", default=None,
                   help="output folder (default: CHECKPOINT/attention): a new or empty folder, "
                        "or one an earlier report/attention wrote (only the files its manifest "
                        "lists are replaced)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: the one the run used, then "
                        "$MLFLOW_TRACKING_URI, then sqlite:///./mlflow.db)")
    p.add_argument("--no-tracking", action="store_true", help="do not log to MLflow")
    p.set_defaults(func=run_attention)


def run_references(args: argparse.Namespace) -> int:
    from lle_service.config.schema import PROTOCOL_PRESETS
    from lle_service.envs import get_env_spec
    from lle_service.report import references as refs

    for name in args.envs:  # every name checked before any env is built or rolled out
        try:
            get_env_spec(name)  # built in, installed by a plugin, or a gymnasium:<id>
        except (KeyError, ValueError) as err:
            print(f"error: env: {name!r}: {str(err).splitlines()[0]}; see `lle-service envs`",
                  file=sys.stderr)
            return 2
    horizon = args.horizon if args.horizon is not None else PROTOCOL_PRESETS[args.protocol][
        "horizon"]
    table = Path(args.table)
    try:
        entries = refs.load_table(table)
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"error: --table {table}: not a reference table ({err})", file=sys.stderr)
        return 2
    for name in args.envs:
        entry = refs.measure_entry(name, horizon=horizon, episodes=args.episodes, seed=args.seed)
        entries = refs.upsert(entries, entry)
        if not args.dry_run:  # after each env: a long robosuite measurement is never lost
            refs.save_table(entries, table)
        upper = ("none" if entry.upper.value is None
                 else f"{entry.upper.value:g} ({entry.upper.kind})")
        success = ("" if entry.random.success_rate is None
                   else f", success rate {entry.random.success_rate:.2f}")
        print(f"{name} (horizon {entry.horizon}): random-policy return "
              f"{entry.random.return_mean:.4g} +- {entry.random.return_std:.3g} (std over "
              f"{entry.random.episodes} episodes, seeds {args.seed}..{args.seed + args.episodes - 1}"
              f"{success}); upper reference {upper}; {entry.measured['wall_s']} s")
    if not args.dry_run:
        print(f"wrote {table} ({len(entries)} entr{'y' if len(entries) == 1 else 'ies'})")
    return 0


def register_references(p: argparse.ArgumentParser) -> None:
    from lle_service.report.references import DEFAULT_EPISODES, DEFAULT_SEED, TABLE_FILE

    p.description = ("Measure the uniform-random policy's evaluation return on each env (fixed "
                     "seeds, the protocol's horizon, default env options) and store it, with "
                     "the env's upper reference, in the versioned table that `lle-service "
                     "report` normalises by. An entry with the same env, horizon and options "
                     "is replaced.")
    p.add_argument("envs", nargs="+", metavar="ENV", help="registered env name(s)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--protocol", choices=("default", "robosuite"), default="default",
                       help="take the horizon of this protocol preset (default: default, "
                            "i.e. the env's own limit; robosuite: 500)")
    which.add_argument("--horizon", type=_int_at_least(1), default=None, metavar="N",
                       help="episode length limit instead of a protocol's")
    p.add_argument("--episodes", type=_int_at_least(1), default=DEFAULT_EPISODES, metavar="N",
                   help=f"episodes per env (default {DEFAULT_EPISODES})")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, metavar="N",
                   help=f"seed of the first episode (default {DEFAULT_SEED})")
    p.add_argument("--table", default=str(TABLE_FILE), metavar="PATH",
                   help="the table to update (default: the one the report reads)")
    p.add_argument("--dry-run", action="store_true", help="measure and print; write nothing")
    p.set_defaults(func=run_references)
