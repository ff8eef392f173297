"""The orchestration layer's command line: ``train``, ``sweep``, ``submit``, ``status``, ``logs``.

Each ``register_<name>(parser)`` adds one subcommand's arguments and its handler. This module
imports only the standard library; a handler imports what it runs (so ``--help`` is instant).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from lle_service.cli import print_config_errors
from lle_service.orchestration.sweep.storage import DEFAULT_STORAGE

DEFAULT_JOB_STORAGE = "~/ray_results"  # a job's working_dir is temporary; this is not


# ---- train ------------------------------------------------------------------------------


def run_train(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError, Experiment, apply_overrides, load_config

    try:
        # With overrides, the memory check runs on the overridden experiment only.
        config = load_config(args.config, check_resources=not args.set)
        if not isinstance(config, Experiment):
            raise ConfigError([f"{args.config}: is a sweep file (it has base/grid); "
                               "`lle-service train` takes one experiment"])
        if args.set:
            config = apply_overrides(config, args.set)
        if args.no_tracking:
            config.tracking.enabled = False
    except ConfigError as err:
        return print_config_errors(err.errors)
    from lle_service.orchestration.training import train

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


def register_train(p: argparse.ArgumentParser) -> None:
    p.description = "Train one experiment (YAML) and log it to MLflow."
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
    p.set_defaults(func=run_train)


# ---- sweep ------------------------------------------------------------------------------


def _load_sweep(path: str, command: str):
    """The validated sweep of ``path``, its grid expanded once (raises ConfigError). The
    memory check is against this machine, except for ``submit``: the job checks again on
    the cluster when it runs ``sweep`` there."""
    from lle_service.config import ConfigError, Sweep, load_config

    config = load_config(path, check_resources=command != "submit")
    if not isinstance(config, Sweep):
        raise ConfigError([f"{path}: is an experiment file (no base/grid); "
                           f"`lle-service {command}` takes a sweep, `lle-service train` "
                           "an experiment"])
    return config


def run_sweep_command(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError

    try:
        config = _load_sweep(args.sweep, "sweep")
    except ConfigError as err:
        return print_config_errors(err.errors)
    from lle_service.orchestration.sweep.driver import run_sweep

    try:
        result = run_sweep(
            config, resume=args.resume, sweep_id=args.sweep_id,
            tracking_uri=args.tracking_uri, ray_address=args.address, storage=args.storage,
            say=lambda line: print(line, flush=True),
        )
    except ConfigError as err:
        return print_config_errors(err.errors)
    summary = {"sweep_id": result.sweep_id, "experiment_path": result.experiment_path,
               "tracking_uri": result.tracking_uri, "trials": result.trials}
    print(json.dumps(summary, indent=2), flush=True)
    if not result.ok:
        unfinished = [t["trial"] for t in result.trials if t["status"] != "TERMINATED"]
        print(f"{len(unfinished)} trial(s) did not finish: {', '.join(map(str, unfinished))}; "
              f"continue with: lle-service sweep {args.sweep} --resume", file=sys.stderr)
        return 1
    return 0


def register_sweep(p: argparse.ArgumentParser) -> None:
    p.description = ("Run a sweep (grid of experiments) as one Ray Tune experiment: one trial "
                     "per grid point, failed trials retried from their last checkpoint, each "
                     "trial one MLflow run in the experiment named after the sweep. The file "
                     "is validated completely before anything starts.")
    p.add_argument("sweep", help="sweep YAML file (with base and grid)")
    p.add_argument("--resume", action="store_true",
                   help="continue the newest sweep of this name under --storage "
                        "(Tuner.restore): only unfinished trials run, in their own MLflow runs")
    p.add_argument("--sweep-id", default=None,
                   help="with --resume: the sweep to continue (default: the newest)")
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI (default: base.tracking.uri, then "
                        "$MLFLOW_TRACKING_URI, then sqlite:///./mlflow.db; on --resume: "
                        "the one the sweep started with)")
    p.add_argument("--address", default=None,
                   help="Ray cluster address (default: $RAY_ADDRESS, else in-process Ray)")
    p.add_argument("--storage", default=None,
                   help=f"Tune storage root for experiment state and checkpoints (default: "
                        f"$LLE_SERVICE_STORAGE, else ./{DEFAULT_STORAGE}); on a multi-node "
                        "cluster a shared path or s3://... URI")
    p.set_defaults(func=run_sweep_command)


# ---- submit, status, logs -----------------------------------------------------------------


def run_submit(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError
    from lle_service.orchestration import jobs

    try:
        config = _load_sweep(args.sweep, "submit")
        client = jobs.job_client(args.address)
    except ConfigError as err:
        return print_config_errors(err.errors)
    server = getattr(client, "_server_ray_version", None)
    pinned = jobs.pinned_ray_version()
    if server and server != pinned:
        print(f"warning: the cluster runs Ray {server}, the project pins {pinned}",
              file=sys.stderr)
    env_vars = {}
    if args.tracking_uri is None and os.environ.get("MLFLOW_TRACKING_URI"):
        env_vars["MLFLOW_TRACKING_URI"] = os.environ["MLFLOW_TRACKING_URI"]
    if not (args.tracking_uri or env_vars or (config.base.get("tracking") or {}).get("uri")):
        print("warning: no tracking URI (--tracking-uri, base.tracking.uri or "
              "$MLFLOW_TRACKING_URI): the runs go to a SQLite file in the job's working "
              "directory on the head node", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="lle-job-") as staging:
        rel = jobs.stage_working_dir(Path(args.sweep), Path(staging))
        entrypoint = jobs.sweep_entrypoint(rel, tracking_uri=args.tracking_uri,
                                           storage=args.storage, resume=args.resume)
        job_id = client.submit_job(
            entrypoint=entrypoint,
            runtime_env=jobs.runtime_env(staging, pip=args.pip, env_vars=env_vars),
            submission_id=args.submission_id,
            metadata={"lle_service.sweep": config.name, "lle_service.file": rel},
        )
    print(f"submitted job {job_id}: {entrypoint}", flush=True)
    if args.no_wait:
        print(f"follow it with: lle-service logs {job_id} --follow --address ...; "
              f"status: lle-service status {job_id} --address ...")
        return 0
    try:
        status = jobs.follow_job_logs(client, job_id)
    except KeyboardInterrupt:
        print(f"\nstopped following; the job goes on: lle-service status {job_id}",
              file=sys.stderr)
        return 130
    print(f"job {job_id} {status}", flush=True)
    return 0 if status == "SUCCEEDED" else 1


def run_status(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError
    from lle_service.orchestration import jobs

    try:
        client = jobs.job_client(args.address)
        info = client.get_job_info(args.job)
    except ConfigError as err:
        return print_config_errors(err.errors)
    except jobs.client_errors() as err:
        return print_config_errors([jobs.explain_client_error(err, jobs.find_auth_token())])
    data = {"job": args.job, "status": str(info.status.value), "message": info.message,
            "entrypoint": info.entrypoint, "start_time": info.start_time,
            "end_time": info.end_time, "metadata": info.metadata}
    if args.json:
        print(json.dumps(data, indent=2))
    else:
        print(f"{args.job}: {data['status']}" + (f" ({info.message})" if info.message else ""))
        print(f"  entrypoint: {info.entrypoint}")
    return 0


def run_logs(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError
    from lle_service.orchestration import jobs

    try:
        client = jobs.job_client(args.address)
        if args.follow:
            status = jobs.follow_job_logs(client, args.job)
            print(f"job {args.job} {status}")
            return 0
        sys.stdout.write(client.get_job_logs(args.job))
    except ConfigError as err:
        return print_config_errors(err.errors)
    except jobs.client_errors() as err:
        return print_config_errors([jobs.explain_client_error(err, jobs.find_auth_token())])
    return 0


def _address_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--address", default=None,
                   help="the cluster's job server, http://HEAD:8265 (default: "
                        "$RAY_API_SERVER_ADDRESS, then $RAY_ADDRESS). The auth token comes "
                        "from $RAY_AUTH_TOKEN, $RAY_AUTH_TOKEN_PATH or ~/.ray/auth_token")


def register_submit(p: argparse.ArgumentParser) -> None:
    p.description = ("Validate a sweep here, then submit `lle-service sweep` as a Ray job "
                     "(the project as working_dir) and follow its logs until it ends.")
    p.add_argument("sweep", help="sweep YAML file")
    _address_arg(p)
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI as seen from the cluster (default: the sweep's "
                        "base.tracking.uri, then this shell's $MLFLOW_TRACKING_URI)")
    p.add_argument("--storage", default=DEFAULT_JOB_STORAGE,
                   help="Tune storage as seen from the cluster: a shared path or s3://... "
                        "on multi-node clusters; it must outlive the job for --resume "
                        f"(default: {DEFAULT_JOB_STORAGE} on the head node)")
    p.add_argument("--resume", action="store_true",
                   help="resume the sweep (the storage must survive between jobs)")
    p.add_argument("--pip", action="store_true",
                   help="also put requirements.lock into the runtime_env (Ray installs it "
                        "per job, downloading it): for clusters without the pinned image")
    p.add_argument("--submission-id", default=None, help="job id to use (default: Ray's)")
    p.add_argument("--no-wait", action="store_true",
                   help="return after submitting instead of following the logs")
    p.set_defaults(func=run_submit)


def register_status(p: argparse.ArgumentParser) -> None:
    p.description = "Status of a Ray job submitted by `submit`."
    p.add_argument("job", help="job (submission) id printed by submit")
    _address_arg(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run_status)


def register_logs(p: argparse.ArgumentParser) -> None:
    p.description = "Logs of a Ray job submitted by `submit`."
    p.add_argument("job", help="job (submission) id printed by submit")
    _address_arg(p)
    p.add_argument("--follow", action="store_true", help="follow until the job ends")
    p.set_defaults(func=run_logs)
