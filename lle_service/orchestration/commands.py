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

from lle_service.console import print_config_errors
from lle_service.orchestration.jobs import DEFAULT_JOB_STORAGE
from lle_service.orchestration.sweep.storage import DEFAULT_STORAGE



# ---- train ------------------------------------------------------------------------------


def _interrupted(command: str, stop: BaseException) -> int:
    """One line for a command stopped by a signal, Ray shut down (no process of the
    in-process instance is left behind), the exit code 128 + signal."""
    import ray

    ray.shutdown()
    print(f"{command} interrupted by {stop.signal_name} {stop.message}".rstrip(),
          file=sys.stderr, flush=True)
    return stop.exit_code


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
        seeds = _seeds_argument(args.seeds, config) if args.seeds is not None else None
    except ConfigError as err:
        return print_config_errors(err.errors)
    from lle_service.orchestration.signals import Interrupted
    from lle_service.orchestration.training import train
    from lle_service.tracking import TrackingError
    from rllib_models.aux_losses import AuxiliaryLossError
    from rllib_models.seed_batch.update import SeedBatchError

    progress = None if args.quiet else (lambda line: print(line, flush=True))
    try:
        if seeds is not None:
            from lle_service.orchestration.seed_batch import train_seeds

            results = train_seeds(config, seeds, tracking_uri=args.tracking_uri,
                                  progress=progress)
        else:
            results = [train(config, tracking_uri=args.tracking_uri, ray_address=args.address,
                             progress=progress)]
    except ConfigError as err:  # found once the experiment's code is imported (a plugin's)
        return print_config_errors(err.errors)
    except TrackingError as err:
        return print_config_errors([f"error: {err}"])
    except (AuxiliaryLossError, SeedBatchError) as err:  # FAILED in MLflow, with this line
        print(f"error: {err}", file=sys.stderr)
        return 1
    except Interrupted as stop:
        return _interrupted("train", stop)
    except KeyboardInterrupt:  # before the stop handlers were installed: nothing started
        print("train interrupted by SIGINT before training started", file=sys.stderr)
        return 130
    summaries = [{
        **({"seed": seed} if seeds is not None else {}),
        "run_id": result.run_id,
        "env_steps": result.env_steps,
        "updates": result.num_updates,
        "wall_s": round(result.wall_s, 1),
        "env_steps_per_s": round(result.env_steps_per_s, 1),
        "final_eval_return": result.final_eval_return,
        "checkpoint": result.checkpoint,
        "mlflow_ui": result.mlflow_ui,
    } for seed, result in zip(seeds or [config.seed], results)]
    # One seed: its summary; --seeds: one summary per seed, in their order.
    print(json.dumps(summaries if seeds is not None else summaries[0], indent=2))
    return 0


def _seeds_argument(text: str, experiment) -> list[int]:
    """``--seeds``: the seeds, checked with what a batch of seeds needs (ConfigError)."""
    from lle_service.config import ConfigError
    from lle_service.config.seed_batches import parse_seed_list, seed_batch_problems

    try:
        seeds = parse_seed_list(text)
    except ValueError as err:
        raise ConfigError([f"--seeds: {err}"]) from None
    problems = seed_batch_problems(experiment)
    if problems:
        raise ConfigError([f"{field}: {message} (--seeds)" for field, message in problems])
    return seeds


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
    p.add_argument("--seeds", default=None, metavar="SEEDS",
                   help="train these seeds (0,1,2 or 0-9) as one batched computation in this "
                        "process instead of the file's seed: one MLflow run and checkpoint "
                        "per seed (docs/experiments.md, 'Seeds per trial')")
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
    from lle_service.orchestration.signals import Interrupted
    from lle_service.orchestration.sweep.driver import run_sweep
    from lle_service.tracking import TrackingError

    try:
        result = run_sweep(
            config, resume=args.resume, sweep_id=args.sweep_id,
            tracking_uri=args.tracking_uri, ray_address=args.address, storage=args.storage,
            say=lambda line: print(line, flush=True),
        )
    except ConfigError as err:
        return print_config_errors(err.errors)
    except TrackingError as err:
        return print_config_errors([f"error: {err}"])
    except Interrupted as stop:
        stop.message += f"; continue with: lle-service sweep {args.sweep} --resume"
        return _interrupted("sweep", stop)
    except KeyboardInterrupt:  # before the stop handlers were installed: nothing started
        print("sweep interrupted by SIGINT before the sweep started", file=sys.stderr)
        return 130
    summary = {"sweep_id": result.sweep_id, "experiment_path": result.experiment_path,
               "tracking_uri": result.tracking_uri, "mlflow_ui": result.mlflow_ui,
               "trials": result.trials}
    print(json.dumps(summary, indent=2), flush=True)
    if not result.ok:
        unfinished = [t["trial"] for t in result.trials if t["status"] != "TERMINATED"]
        print(f"{len(unfinished)} trial(s) did not finish: {', '.join(map(str, unfinished))}; "
              f"continue with: lle-service sweep {args.sweep} --resume", file=sys.stderr)
        return 1
    return 0


def register_sweep(p: argparse.ArgumentParser) -> None:
    p.description = ("Run a sweep (grid of experiments) as one Ray Tune experiment: one trial "
                     "per grid point and sampled configuration (a search block: Tune's seeded "
                     "random draws or Optuna's TPE; a scheduler stops trials early), failed "
                     "trials retried from their last checkpoint, each "
                     "trial one MLflow run in the experiment named after the sweep. The file "
                     "is validated completely before anything starts.")
    p.add_argument("sweep", help="sweep YAML file (with base and grid)")
    p.add_argument("--resume", action="store_true",
                   help="continue the newest sweep of this name under --storage "
                        "(Tuner.restore): only unfinished trials run, in their own MLflow runs")
    p.add_argument("--sweep-id", default=None,
                   help="the sweep's id (default: NAME-DATE-TIME-RANDOM; with --resume: the "
                        "newest sweep of this name)")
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
    from lle_service.orchestration.sweep.storage import new_sweep_id

    env_uri = os.environ.get("MLFLOW_TRACKING_URI") if args.tracking_uri is None else None
    try:
        config = _load_sweep(args.sweep, "submit")
        jobs.refuse_credentials("--tracking-uri", args.tracking_uri)
        jobs.refuse_credentials("$MLFLOW_TRACKING_URI", env_uri)
        jobs.refuse_credentials("base.tracking.uri", (config.base.get("tracking") or {}).get("uri"))
        jobs.refuse_credentials("--storage", args.storage)
        packages, wheels = jobs.plugin_packages(args.pip_package)
        client = jobs.job_client(args.address, insecure=args.insecure)
    except ConfigError as err:
        return print_config_errors(err.errors)
    server = getattr(client, "_server_ray_version", None)
    pinned = jobs.pinned_ray_version()
    if server and server != pinned:
        print(f"warning: the cluster runs Ray {server}, the project pins {pinned}",
              file=sys.stderr)
    env_vars = {"MLFLOW_TRACKING_URI": env_uri} if env_uri else {}
    if not (args.tracking_uri or env_vars or (config.base.get("tracking") or {}).get("uri")):
        print("warning: no tracking URI (--tracking-uri, base.tracking.uri or "
              "$MLFLOW_TRACKING_URI): the runs go to a SQLite file in the job's working "
              "directory on the head node", file=sys.stderr)
    storage_warning = jobs.storage_warning(args.storage)
    if storage_warning:
        print(f"warning: {storage_warning}", file=sys.stderr)
    # Chosen here, so `lle-service status` finds the job's MLflow runs by its sweep id.
    sweep_id = None if args.resume else new_sweep_id(config.name)
    metadata = {"lle_service.sweep": config.name}
    if sweep_id:
        metadata["lle_service.sweep_id"] = sweep_id
    with tempfile.TemporaryDirectory(prefix="lle-job-") as staging:
        rel = jobs.stage_working_dir(Path(args.sweep), Path(staging))
        entrypoint = jobs.sweep_entrypoint(rel, tracking_uri=args.tracking_uri,
                                           storage=args.storage, resume=args.resume,
                                           sweep_id=sweep_id)
        job_id = client.submit_job(
            entrypoint=entrypoint,
            runtime_env=jobs.runtime_env(staging, pip=args.pip, env_vars=env_vars,
                                         packages=packages, wheels=wheels),
            submission_id=args.submission_id,
            metadata={**metadata, "lle_service.file": rel},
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
    from lle_service.tracking import TrackingError

    try:
        client = jobs.job_client(args.address, insecure=args.insecure)
        info = client.get_job_info(args.job)
    except ConfigError as err:
        return print_config_errors(err.errors)
    except jobs.client_errors() as err:
        return print_config_errors([jobs.explain_client_error(err, jobs.find_auth_token())])
    data = {"job": args.job, "status": str(info.status.value), "message": info.message,
            "entrypoint": info.entrypoint, "start_time": info.start_time,
            "end_time": info.end_time, "metadata": info.metadata}
    if args.json:  # MLflow's own "View run ... at" lines would break the JSON on stdout
        os.environ["MLFLOW_SUPPRESS_PRINTING_URL_TO_STDOUT"] = "true"
    try:
        marked = jobs.mark_dead_runs(info, args.job, args.tracking_uri)
    except TrackingError as err:
        return print_config_errors([f"error: {err}"])
    if args.json:
        print(json.dumps({**data, "marked_failed": marked}, indent=2))
    else:
        print(f"{args.job}: {data['status']}" + (f" ({info.message})" if info.message else ""))
        print(f"  entrypoint: {info.entrypoint}")
        for line in marked:
            print(f"  {line}")
    return 0


def run_logs(args: argparse.Namespace) -> int:
    from lle_service.config import ConfigError
    from lle_service.orchestration import jobs

    try:
        client = jobs.job_client(args.address, insecure=args.insecure)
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
                   help="the cluster's job server, https://HEAD:8265 or http://127.0.0.1:8265 "
                        "(default: $RAY_API_SERVER_ADDRESS, then $RAY_ADDRESS). The auth "
                        "token (required) comes from $RAY_AUTH_TOKEN, $RAY_AUTH_TOKEN_PATH or "
                        "~/.ray/auth_token")
    p.add_argument("--insecure", action="store_true",
                   help="allow plain http:// to a host that is not loopback (the token then "
                        "crosses the network in clear text)")


def register_submit(p: argparse.ArgumentParser) -> None:
    p.description = ("Validate a sweep here, then submit `lle-service sweep` as a Ray job "
                     "(the project as working_dir) and follow its logs until it ends.")
    p.add_argument("sweep", help="sweep YAML file")
    _address_arg(p)
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI as seen from the cluster, without credentials "
                        "(they are configured on the cluster; default: the sweep's "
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
    p.add_argument("--pip-package", action="append", default=[], metavar="REQ_OR_WHEEL",
                   help="a plugin the sweep's methods or envs come from, installed by Ray on "
                        "every node before the job runs: a pip requirement the cluster can "
                        "download (name==1.0, git+https://...) or a local .whl file, uploaded "
                        "with the job (repeatable; install it here too: validation runs here)")
    p.add_argument("--submission-id", default=None, help="job id to use (default: Ray's)")
    p.add_argument("--no-wait", action="store_true",
                   help="return after submitting instead of following the logs")
    p.set_defaults(func=run_submit)


def register_status(p: argparse.ArgumentParser) -> None:
    p.description = ("Status of a Ray job submitted by `submit`. With a tracking URI, the "
                     "job's MLflow runs that are dead (the job ended, or no heartbeat) are "
                     "marked FAILED with the reason.")
    p.add_argument("job", help="job (submission) id printed by submit")
    _address_arg(p)
    p.add_argument("--tracking-uri", default=None,
                   help="MLflow tracking URI of the job's runs (default: $MLFLOW_TRACKING_URI; "
                        "without either, MLflow is not looked at)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run_status)


def register_logs(p: argparse.ArgumentParser) -> None:
    p.description = "Logs of a Ray job submitted by `submit`."
    p.add_argument("job", help="job (submission) id printed by submit")
    _address_arg(p)
    p.add_argument("--follow", action="store_true", help="follow until the job ends")
    p.set_defaults(func=run_logs)
