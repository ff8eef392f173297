"""``lle-service``: the command line.

    lle-service train CONFIG [--tracking-uri URI] [--address ADDR] [--set PATH=VALUE]...
    lle-service validate CONFIG...
    lle-service attention CHECKPOINT [--env NAME] [--episodes N] [--out DIR]
    lle-service envs [--json]
    lle-service report --experiment NAME | --sweep-id ID [--out DIR] [--no-checkpoints] ...
    lle-service sweep SWEEP [--resume] [--tracking-uri URI] [--address ADDR] [--storage PATH]
    lle-service submit SWEEP --address http://HEAD:8265 ...   |   status JOB   |   logs JOB

Configs are validated completely (every error, with file, line and field) before Ray or
MLflow start.
"""

from __future__ import annotations

import argparse
import json
import sys

from lle_service.config import ConfigError, Experiment, apply_overrides, load_config


def _cmd_validate(args: argparse.Namespace) -> int:
    failed = False
    for path in args.configs:
        try:
            config = load_config(path)
        except ConfigError as err:
            failed = True
            print(f"INVALID {path}: {len(err.errors)} error(s)", file=sys.stderr)
            for line in err.errors:
                print(f"  {line}", file=sys.stderr)
            continue
        if isinstance(config, Experiment):
            print(f"OK {path}: experiment {config.run_name} "
                  f"({config.stop.env_steps:,} env steps, protocol {config.protocol.preset})")
        else:
            n = len(config.expand())
            print(f"OK {path}: sweep '{config.name}' with {n} trial(s)")
    return 1 if failed else 0


def _cmd_train(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.config)
        if not isinstance(config, Experiment):
            raise ConfigError([f"{args.config}: is a sweep file (it has base/grid); "
                               "`lle-service train` takes one experiment"])
        if args.set:
            config = apply_overrides(config, args.set)
        if args.no_tracking:
            config.tracking.enabled = False
    except ConfigError as err:
        for line in err.errors:
            print(line, file=sys.stderr)
        return 2
    from lle_service.training import train

    result = train(
        config,
        tracking_uri=args.tracking_uri,
        ray_address=args.address,
        progress=None if args.quiet else (lambda line: print(line, flush=True)),
    )
    summary = {
        "run_id": result.run_id,
        "env_steps": result.env_steps,
        "updates": result.num_updates,
        "wall_s": round(result.wall_s, 1),
        "env_steps_per_s": round(result.env_steps_per_s, 1),
        "final_eval_return": result.final_eval_return,
        "checkpoint": result.checkpoint,
    }
    print(json.dumps(summary, indent=2))
    return 0


def _cmd_envs(args: argparse.Namespace) -> int:
    from lle_service.envs import describe_env, known_env_names

    rows = [describe_env(name) for name in known_env_names()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    header = f"{'name':<32} {'family':<10} {'obs':>5} {'act':>4} {'horizon':>8}  description"
    print(header)
    print("-" * len(header))
    for r in rows:
        horizon = r.get("horizon")
        print(f"{r['name']:<32} {r['family']:<10} {r['obs_dim']:>5} {r['action_dim']:>4} "
              f"{horizon if horizon is not None else '-':>8}  {r.get('description', '')}")
    return 0


def _cmd_attention(args: argparse.Namespace) -> int:
    from pathlib import Path

    from lle_service.analysis import attention_report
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lle-service",
        description="SAC-LLE experiments on RLlib: train, validate configs, list envs.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("train", help="train one experiment and log it to MLflow",
                       description="Train one experiment (YAML) and log it to MLflow.")
    p.add_argument("config", help="experiment YAML file")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: tracking.uri, then "
                        "$MLFLOW_TRACKING_URI, then sqlite:///./mlflow.db)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (default: $RAY_ADDRESS, else in-process Ray)")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                   help="override a config value, e.g. --set stop.env_steps=2000 "
                        "(repeatable; values are parsed as YAML)")
    p.add_argument("--no-tracking", action="store_true", help="do not log to MLflow")
    p.add_argument("--quiet", action="store_true", help="no per-iteration progress lines")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("validate", help="check experiment/sweep files, print every error",
                       description="Validate config files; exits 1 if any is invalid.")
    p.add_argument("configs", nargs="+", metavar="CONFIG", help="YAML file(s)")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("attention", help="attention maps of a SAC-LLE checkpoint",
                       description="Roll out a checkpoint's deterministic policy, record the "
                                   "fusion's self-attention and write heatmaps of the early, "
                                   "middle and late thirds of the episodes (PNG + .npz); logs "
                                   "them to the checkpoint's MLflow run under attention/.")
    p.add_argument("checkpoint", help="checkpoint folder printed by `lle-service train`")
    p.add_argument("--env", default=None,
                   help="environment to roll out in (default: the run's own)")
    p.add_argument("--episodes", type=int, default=3, help="episodes to average (default 3)")
    p.add_argument("--out", default=None, help="output folder (default: CHECKPOINT/attention)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: the one the run used, then "
                        "$MLFLOW_TRACKING_URI, then sqlite:///./mlflow.db)")
    p.add_argument("--no-tracking", action="store_true", help="do not log to MLflow")
    p.set_defaults(func=_cmd_attention)

    p = sub.add_parser("envs", help="list the registered environments",
                       description="List environments with observation/action dims "
                                   "(constructs each once).")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_cmd_envs)
    return parser


#: Modules that add their own subcommands: each has ``add_commands(subparsers)``, which
#: registers parsers whose ``func(args) -> int`` runs the command (imports stay lazy).
COMMAND_MODULES: list[str] = ["lle_service.report", "lle_service.sweep", "lle_service.jobs"]


def main(argv: list[str] | None = None) -> int:
    import importlib

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_commands(sub)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
