"""``lle-service``: the command line, the top layer of the service.

Every subcommand is one line in :data:`COMMANDS`; its arguments and its handler live with the
layer that does the work (``orchestration.commands``, ``report.commands``) or, for the
small config/env/method commands, here. Only the named command's module is imported, and command
modules import nothing heavy until their handler runs: ``lle-service --help``,
``lle-service X --help`` and ``lle-service validate`` never import torch, Ray, MLflow or
matplotlib (``benchmarks/cli_latency.py`` measures it).

Configs are validated completely (every error, with file, line and field) before Ray or
MLflow start.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys

#: name -> (one-line help, module defining ``register_<name>(parser)``; None: this module).
COMMANDS: dict[str, tuple[str, str | None]] = {
    "train": ("train one experiment and log it to MLflow", "lle_service.orchestration.commands"),
    "validate": ("check experiment/sweep files, print every error", None),
    "envs": ("list the environments, built in and installed", None),
    "methods": ("list the built-in and installed methods and their options", None),
    "sweep": ("run a sweep file with Ray Tune (one MLflow run per trial)",
              "lle_service.orchestration.commands"),
    "submit": ("run a sweep on a Ray cluster as a Ray job", "lle_service.orchestration.commands"),
    "status": ("status of a submitted job", "lle_service.orchestration.commands"),
    "logs": ("logs of a submitted job", "lle_service.orchestration.commands"),
    "report": ("figures and tables of an experiment or sweep, from MLflow",
               "lle_service.report.commands"),
    "attention": ("attention maps of a SAC-LLE checkpoint", "lle_service.report.commands"),
    "references": ("measure the random-policy scores reports normalise by",
                   "lle_service.report.commands"),
}


# ---- validate, envs, methods ------------------------------------------------------------


def _run_validate(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError, Experiment, load_config

    failed = False
    for path in args.configs:
        try:
            config = load_config(path)  # a sweep is expanded (and kept) here, once
            trials = None if isinstance(config, Experiment) else config.num_trials
        except ConfigError as err:
            failed = True
            print(f"INVALID {path}: {len(err.errors)} error(s)", file=sys.stderr)
            for line in err.errors:
                print(f"  {line}", file=sys.stderr)
            continue
        if trials is None:
            print(f"OK {path}: experiment {config.run_name} "
                  f"({config.stop.env_steps:,} env steps, protocol {config.protocol.preset})")
        else:
            grid = (f"{len(config.trial_points())} batched grid trial(s)" if config.batched
                    else f"{len(config.grid_points())} grid point(s)")
            sampled = (f" ({grid} x {config.num_samples} {config.search.algorithm} "
                       "sample(s))" if config.search else "")
            print(f"OK {path}: sweep '{config.name}' with {trials} trial(s){sampled}"
                  f"{_batch_summary(config)}")
    return 1 if failed else 0


def _batch_summary(sweep) -> str:
    """For a batched sweep: the runs, the seeds per trial and the largest trial's memory
    against what this machine has available."""
    if not sweep.batched:
        return ""
    from lle_service.config.resources import _gib, available_memory_bytes, largest_trial

    runs = len(sweep.grid_points()) * sweep.num_samples
    text = f", {runs} runs: up to {sweep.seeds_per_trial} seeds per trial"
    largest = largest_trial(sweep)
    if largest is not None:
        available = available_memory_bytes()
        text += (f"; the largest trial needs {_gib(largest[0].total)} "
                 f"({largest[0].explanation})")
        if available is not None:
            text += f", {_gib(available)} available here"
    return text


def register_validate(p: argparse.ArgumentParser) -> None:
    p.description = ("Validate config files completely (schema, grid, and whether this "
                     "machine's memory holds the replay buffers); exits 1 if any is invalid.")
    p.add_argument("configs", nargs="+", metavar="CONFIG", help="YAML file(s)")
    p.set_defaults(func=_run_validate)


#: The line after the table: what `env.name` takes besides the listed names.
GYMNASIUM_IDS_LINE = ("Any Gymnasium id works too: env: gymnasium:<id> (e.g. gymnasium:Reacher-v5, "
                      "gymnasium:FetchReachDense-v4; gymnasium:<module>:<id> imports <module> "
                      "first); validate builds it once to learn its dims.")


def _run_envs(args: argparse.Namespace) -> int:
    from lle_service.envs import describe_env, known_env_names, plugin_problems

    names = known_env_names()  # loads the installed plugins; a broken one is an error line
    # build=False: a plugin env without declared dims shows no dims rather than being built.
    rows = [describe_env(name, build=False) for name in names]
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        header = (f"{'name':<32} {'family':<10} {'package':<16} {'obs':>5} {'act':>4} "
                  f"{'horizon':>8}  description")
        print(header)
        print("-" * len(header))
        for r in rows:
            dims = [("-" if r[k] is None else r[k]) for k in ("obs_dim", "action_dim", "horizon")]
            print(f"{r['name']:<32} {r['family']:<10} {r['package']:<16} {dims[0]:>5} "
                  f"{dims[1]:>4} {dims[2]:>8}  {r.get('description', '')}")
        print(GYMNASIUM_IDS_LINE)
    problems = plugin_problems()
    for line in problems:
        print(f"error: {line}", file=sys.stderr)
    return 1 if problems else 0


def register_envs(p: argparse.ArgumentParser) -> None:
    p.description = ("List the environments `env.name` can name: built in, and those installed "
                     "packages add (entry points of the lle_service.envs group), with the "
                     "package each comes from and its observation/action dims; any Gymnasium "
                     "id works too, as gymnasium:<id>. A plugin that fails to load is one error "
                     "line (exit code 1); the others are listed.")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_run_envs)


def _run_methods(args: argparse.Namespace) -> int:
    from lle_service.config.methods import get_method, installed_methods, method_package

    names, errors = installed_methods()  # a broken plugin is one error line, never a crash
    rows = []
    for name in names:
        spec = get_method(name)
        rows.append({"name": name, "package": method_package(name),
                     "description": spec.description, "loss": spec.loss,
                     "second_encoder_fusion": spec.second_encoder_fusion,
                     "options": spec.option_fields()})
    if args.json:
        print(json.dumps(rows, indent=2, default=str))
    else:
        header = f"{'name':<18} {'package':<24} description"
        print(header)
        print("-" * len(header))
        for r in rows:
            print(f"{r['name']:<18} {r['package']:<24} {r['description']}")
            for field, info in r["options"].items():
                print(f"{'':<19}method_options.{field}: {info['type']} = {info['default']!r}"
                      + (f"  {info['description']}" if info["description"] else ""))
    for line in errors:
        print(f"error: {line}", file=sys.stderr)
    return 1 if errors else 0


def register_methods(p: argparse.ArgumentParser) -> None:
    p.description = ("List the methods `method:` can name: built in, and those installed "
                     "packages add (entry points of the lle_service.methods group), with the "
                     "package each comes from and its method_options. A plugin that fails "
                     "to load is one error line (exit code 1); the others are listed.")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_run_methods)


# ---- dispatch ---------------------------------------------------------------------------


class _CommandListFormatter(argparse.HelpFormatter):
    """argparse sizes the help column without the subcommands' extra indent (CPython 3.11
    ``HelpFormatter.add_argument``), so a command name longer than ``-h, --help`` pushes its
    help onto a second line; count the indent, so every command is one line."""

    def add_argument(self, action: argparse.Action) -> None:
        super().add_argument(action)
        if action.help is not argparse.SUPPRESS:
            for sub in getattr(action, "_get_subactions", list)():
                self._action_max_length = max(
                    self._action_max_length, len(self._format_action_invocation(sub))
                    + self._current_indent + self._indent_increment)


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser with every subcommand listed; only ``command``'s arguments are added
    (importing its module), so listing the commands imports none of them."""
    parser = argparse.ArgumentParser(
        prog="lle-service",
        formatter_class=_CommandListFormatter,
        description="SAC-LLE experiments on RLlib: train, sweep with Ray Tune, submit to a "
                    "Ray cluster, report from MLflow.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (help_line, module_name) in COMMANDS.items():
        p = sub.add_parser(name, help=help_line, description=help_line)
        if name == command:
            module = importlib.import_module(module_name) if module_name else sys.modules[__name__]
            getattr(module, f"register_{name}")(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    # MLflow draws a tqdm bar for every artifact it downloads (a report reads one resolved
    # config per run): noise on the console, not progress. A user's explicit setting wins.
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(command if command in COMMANDS else None).parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
