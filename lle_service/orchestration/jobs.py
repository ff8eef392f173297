"""``lle-service submit / status / logs``: sweeps as Ray jobs on a cluster.

``submit SWEEP.yaml --address http://HEAD:8265`` validates the sweep here (every error
before anything is sent), stages the project (``lle_service/``, ``rllib_models/``,
``tune_configs/``, ``pyproject.toml``, ``requirements.lock`` and the sweep file) as the
job's ``working_dir`` and submits ``python -m lle_service.cli sweep <file>`` through Ray's
``JobSubmissionClient``. Ray puts the working_dir first on the job's PYTHONPATH, so the
submitted code is what runs, on the cluster's Python environment: the pinned stack of
``deploy/Dockerfile`` (pyproject.toml + requirements.lock), or with ``--pip`` the pinned
requirements installed by Ray into a per-job virtualenv (downloads them on every node).
Plugins the sweep's methods or envs come from (``--pip-package``: a requirement, or a local
wheel uploaded with the job) are installed by Ray on every node too, so their entry points
are found there (docs/extending.md).

Authentication (Ray 2.60 token auth; never disabled here): the token is looked up the way
Ray's own clients do (``RAY_AUTH_TOKEN``, else the file ``RAY_AUTH_TOKEN_PATH``, else
``~/.ray/auth_token``) and sent as ``Authorization: Bearer <token>``. It never goes into
the job's runtime_env (job specs are visible in the dashboard). See deploy/README.md.

What is never sent (docs/security.md): a request without a token
(refused here: the cluster must run with token auth); the token over plain ``http://`` to a
host that is not loopback, unless ``--insecure``; a tracking or storage URI with
credentials (they belong in the cluster's environment: a job's entrypoint, runtime_env and
metadata are readable by everyone who can read the dashboard).
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from lle_service.config import ConfigError

#: What the job's working_dir holds (relative to the project root).
PROJECT_FILES = ("lle_service", "rllib_models", "tune_configs", "pyproject.toml",
                 "requirements.lock", "README.md")
DEFAULT_JOB_STORAGE = "~/ray_results"  # a job's working_dir is temporary; this is not
SUBMITTED_DIR = "submitted"  # sweep files from outside the project land here
_IGNORE = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")


def storage_warning(storage: str) -> str | None:
    """What to tell a user whose sweep storage only the head node sees (the default): trials
    on worker nodes could neither write their checkpoints there nor be restored from them."""
    if storage == DEFAULT_JOB_STORAGE:
        return (f"--storage defaults to {DEFAULT_JOB_STORAGE} on the head node, which worker "
                "nodes cannot see; on a multi-node cluster pass a shared path or "
                "s3://BUCKET/PREFIX")
    return None


def project_root() -> Path:
    """The folder holding lle_service/ (this file is lle_service/orchestration/jobs.py)."""
    return Path(__file__).resolve().parents[2]


def pinned_requirements(root: Path | None = None) -> list[str]:
    """requirements.lock's pins (the full resolved set the image installs)."""
    lock = (root or project_root()) / "requirements.lock"
    return [line.strip() for line in lock.read_text().splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def pinned_ray_version(root: Path | None = None) -> str:
    for line in pinned_requirements(root):
        if line.lower().startswith("ray==") or line.lower().startswith("ray["):
            return line.split("==", 1)[1]
    raise RuntimeError("requirements.lock pins no ray version")


def find_auth_token() -> str | None:
    """The Ray auth token, looked up in Ray 2.60's order (its C++ AuthenticationTokenLoader,
    checked against it in tests/test_jobs.py): ``$RAY_AUTH_TOKEN`` if set and not empty,
    else the file ``$RAY_AUTH_TOKEN_PATH`` (an error if it is set but unreadable or empty),
    else ``~/.ray/auth_token``; None if there is none. Ray's loader itself is not used here:
    it is a process-wide cache that a connected driver relies on."""
    token = os.environ.get("RAY_AUTH_TOKEN", "").strip()
    if token:
        return token
    path = os.environ.get("RAY_AUTH_TOKEN_PATH")
    if path:
        try:
            token = Path(path).expanduser().read_text().strip()
        except OSError as err:
            raise ConfigError([f"RAY_AUTH_TOKEN_PATH={path}: cannot read the token: "
                               f"{err.strerror}"]) from None
        if not token:
            raise ConfigError([f"RAY_AUTH_TOKEN_PATH={path}: the file is empty"])
        _warn_if_shared(Path(path).expanduser())
        return token
    home_file = Path.home() / ".ray" / "auth_token"
    try:
        token = home_file.read_text().strip() or None
    except OSError:
        return None
    _warn_if_shared(home_file)
    return token


def _warn_if_shared(path: Path) -> None:
    """A token file other users can read gives them the cluster (they can submit jobs).
    ``ray get-auth-token --generate`` writes ~/.ray/auth_token with mode 0644."""
    try:
        mode = path.stat().st_mode & 0o777
    except OSError:
        return
    if mode & 0o077:
        print(f"warning: {path} is readable by other users (mode {mode:04o}); anyone who can "
              f"read it can run jobs on the cluster: chmod 600 {path}", file=sys.stderr)


def _address(cli_address: str | None) -> str:
    address = (cli_address or os.environ.get("RAY_API_SERVER_ADDRESS")
               or os.environ.get("RAY_ADDRESS"))
    if not address:
        raise ConfigError(["no cluster address: pass --address http://HEAD:8265 (the "
                           "dashboard port) or set RAY_API_SERVER_ADDRESS"])
    # Ray's client lets these variables override an explicit address; --address wins here.
    os.environ.pop("RAY_API_SERVER_ADDRESS", None)
    os.environ.pop("RAY_ADDRESS", None)
    return address


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_address(address: str, *, insecure: bool) -> None:
    """Refuse to send the token in clear text: ``http://`` (or no scheme, which Ray reads
    as http) to a host that is not loopback needs ``insecure``."""
    from urllib.parse import urlsplit

    parts = urlsplit(address if "://" in address else f"http://{address}")
    if parts.scheme.lower() == "https" or insecure:
        return
    host = parts.hostname or ""
    if not _is_loopback(host):
        raise ConfigError([
            f"--address {parts.scheme}://{parts.netloc}: the Ray auth token would cross the "
            "network in clear text (plain http to a host that is not loopback); use https:// "
            "(a TLS proxy in front of the dashboard, deploy/README.md), an SSH tunnel to "
            "127.0.0.1, or pass --insecure on a network you trust"])


def job_client(address: str | None, *, insecure: bool = False):
    """A ``JobSubmissionClient`` for the cluster, sending the auth token (required)."""
    from ray.job_submission import JobSubmissionClient

    address = _address(address)
    check_address(address, insecure=insecure)
    token = find_auth_token()
    if token is None:
        raise ConfigError([
            "no Ray auth token found (RAY_AUTH_TOKEN, RAY_AUTH_TOKEN_PATH or "
            "~/.ray/auth_token); lle-service only talks to clusters with token "
            "authentication: on the head node run `ray get-auth-token` and pass its output "
            "as RAY_AUTH_TOKEN (deploy/README.md)"])
    headers = {"Authorization": f"Bearer {token}"}
    try:
        return JobSubmissionClient(address, headers=headers)
    except client_errors() as err:
        raise ConfigError([explain_client_error(err, token)]) from None


def refuse_credentials(what: str, uri: str | None) -> None:
    """A URI that would carry credentials into the job (entrypoint, runtime_env) is an
    error telling where they belong instead."""
    from lle_service.redaction import has_credentials, redact_uri

    if uri and has_credentials(uri):
        raise ConfigError([
            f"{what} {redact_uri(uri)}: carries credentials, and submit never sends them "
            "(a job's entrypoint and environment are visible in the dashboard); configure "
            "them on the cluster (MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD or "
            "MLFLOW_TRACKING_TOKEN in the nodes' environment, or ~/.mlflow/credentials of "
            "the user Ray runs as) and pass the URI without them"])


def client_errors() -> tuple[type[BaseException], ...]:
    from ray.exceptions import AuthenticationError

    return (ConnectionError, RuntimeError, AuthenticationError)


def explain_client_error(err: BaseException, token: str | None) -> str:
    text = str(err).strip()
    if "Authentication" in text or "401" in text or "403" in text:
        how = ("the token sent was refused (is it the head's?)" if token else
               "no Ray auth token found here")
        text += (f"\n{how}: on the head node run `ray get-auth-token` and pass its output "
                 "as RAY_AUTH_TOKEN (or put it in ~/.ray/auth_token, or point "
                 "RAY_AUTH_TOKEN_PATH at a file holding it); see deploy/README.md")
    return f"Ray job server: {text}"


def stage_working_dir(sweep_file: Path, dest: Path, root: Path | None = None) -> str:
    """Copy the project's code and configs into ``dest`` (the job's working_dir), with a
    provenance record of ``root``'s commit (``lle_service/_provenance.json``); returns the
    sweep file's path relative to it."""
    from lle_service.provenance import write_record

    root = root or project_root()
    for name in PROJECT_FILES:
        src = root / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=_IGNORE)
        elif src.exists():
            shutil.copy2(src, dest / name)
    # The working_dir has no .git: its runs read their commit from this record (run provenance).
    write_record(dest / "lle_service", recorded_by="lle-service submit", root=root)
    sweep_file = sweep_file.resolve()
    try:
        rel = sweep_file.relative_to(root)
        if rel.parts[0] in PROJECT_FILES:
            return rel.as_posix()
    except ValueError:
        pass
    target = dest / SUBMITTED_DIR / sweep_file.name
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(sweep_file, target)
    return target.relative_to(dest).as_posix()


def sweep_entrypoint(rel_sweep: str, *, tracking_uri: str | None, storage: str | None,
                     resume: bool, sweep_id: str | None = None) -> str:
    import shlex

    args = ["python", "-m", "lle_service.cli", "sweep", rel_sweep]
    if sweep_id:
        args += ["--sweep-id", sweep_id]
    if tracking_uri:
        args += ["--tracking-uri", tracking_uri]
    if storage:
        args += ["--storage", storage]
    if resume:
        args.append("--resume")
    return " ".join(shlex.quote(a) for a in args)


def plugin_packages(specs: list[str]) -> tuple[list[str], list[str]]:
    """``--pip-package`` values -> (pip requirements, local wheel files). A requirement
    (``name==1.0``, ``git+https://...``) is installed by Ray from its index on the cluster; a
    local ``.whl`` is uploaded with the job (``py_modules``: Ray pip-installs it on each
    node, entry points included). A local folder is refused: the cluster cannot see it."""
    from lle_service.redaction import has_credentials, redact_uri

    requirements, wheels = [], []
    for spec in specs:
        path = Path(spec).expanduser()
        if spec.endswith(".whl") and path.is_file():
            wheels.append(str(path.resolve()))
        elif spec.endswith(".whl") or path.exists():
            raise ConfigError([
                f"--pip-package {spec}: " + ("no such wheel file" if spec.endswith(".whl") else
                "a local folder or file is not on the cluster; build a wheel (pip wheel "
                f"--no-deps {spec} -w dist) and pass the .whl, or a requirement from an "
                "index the cluster reaches (name==version, git+https://...)")])
        elif has_credentials(spec):
            raise ConfigError([f"--pip-package {redact_uri(spec)}: carries credentials, "
                               "and a job's runtime_env is visible in the dashboard; "
                               "configure the index's credentials on the cluster"])
        else:
            requirements.append(spec)
    return requirements, wheels


def runtime_env(working_dir: str, *, pip: bool, env_vars: dict[str, str] | None = None,
                packages: list[str] = (), wheels: list[str] = ()) -> dict[str, Any]:
    """The job's runtime_env: the staged project as working_dir (Ray uploads it to the
    cluster's internal KV store: nothing is downloaded), and with ``pip`` the pinned
    requirements, which Ray then installs (downloading them) into a per-job virtualenv.
    ``packages`` (pip requirements) and ``wheels`` (local .whl files, uploaded) are the
    plugins the sweep's methods and envs come from (``plugin_packages``): Ray installs them
    on every node before the job runs, so their entry points are found there."""
    env: dict[str, Any] = {
        "working_dir": working_dir,
        "env_vars": {"PYTHONUNBUFFERED": "1", "RAY_DISABLE_USAGE_STATS": "1",
                     **(env_vars or {})},
    }
    requirements = [*(pinned_requirements() if pip else []), *packages]
    if requirements:
        env["pip"] = {"packages": requirements, "pip_check": False}
    if wheels:
        env["py_modules"] = list(wheels)
    return env


def follow_job_logs(client: Any, job_id: str, poll_s: float = 2.0) -> str:
    """Print the job's logs as they grow until it ends; returns its final status."""
    shown = 0
    while True:
        status = str(client.get_job_status(job_id).value)
        logs = client.get_job_logs(job_id)
        if len(logs) > shown:
            sys.stdout.write(logs[shown:])
            sys.stdout.flush()
            shown = len(logs)
        if status in TERMINAL:
            return status
        time.sleep(poll_s)


def mark_dead_runs(info: Any, job: str, tracking_uri: str | None) -> list[str]:
    """Mark the dead RUNNING MLflow runs of a job's sweep FAILED; one line each. A job
    that has ended leaves none alive; a running one is judged by the runs' heartbeats
    (``tracking.mark_stale_runs``). Needs a tracking URI (flag or environment)."""
    from mlflow.tracking import MlflowClient

    from lle_service.tracking import (
        client_uri,
        mark_stale_runs,
        resolve_tracking_uri,
        secure_tracking_uri,
    )

    metadata = info.metadata or {}
    name, sweep_id = metadata.get("lle_service.sweep"), metadata.get("lle_service.sweep_id")
    if not name or not (tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")):
        return []
    uri = secure_tracking_uri(resolve_tracking_uri(tracking_uri))
    client = MlflowClient(tracking_uri=client_uri(uri))
    found = client.get_experiment_by_name(name)
    if found is None:
        return []
    status = str(info.status.value)
    scope = f"tags.sweep_id = '{sweep_id}'" if sweep_id else ""
    lines = []
    if status in TERMINAL and sweep_id:
        runs = client.search_runs([found.experiment_id],
                                  filter_string=f"attributes.status = 'RUNNING' and {scope}")
        for run in runs:
            reason = f"its job {job} ended {status}"
            client.set_tag(run.info.run_id, "error", f"marked FAILED by lle-service: {reason}")
            client.set_terminated(run.info.run_id, status="FAILED")
            lines.append(f"marked MLflow run {run.info.run_name} ({run.info.run_id}) FAILED: "
                         f"{reason}")
    for run_id, run_name, reason in mark_stale_runs(client, [found.experiment_id],
                                                    filter_string=scope):
        lines.append(f"marked MLflow run {run_name} ({run_id}) FAILED: {reason}")
    return lines
