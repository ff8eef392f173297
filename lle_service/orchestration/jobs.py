"""``lle-service submit / status / logs``: sweeps as Ray jobs on a cluster.

``submit SWEEP.yaml --address http://HEAD:8265`` validates the sweep here (every error
before anything is sent), stages the project (``lle_service/``, ``rllib_models/``,
``tune_configs/``, ``pyproject.toml``, ``requirements.lock`` and the sweep file) as the
job's ``working_dir`` and submits ``python -m lle_service.cli sweep <file>`` through Ray's
``JobSubmissionClient``. Ray puts the working_dir first on the job's PYTHONPATH, so the
submitted code is what runs, on the cluster's Python environment: the pinned stack of
``deploy/Dockerfile`` (pyproject.toml + requirements.lock), or with ``--pip`` the pinned
requirements installed by Ray into a per-job virtualenv (downloads them on every node).

Authentication (Ray 2.60 token auth; never disabled here): the token is looked up the way
Ray's own clients do (``RAY_AUTH_TOKEN``, else the file ``RAY_AUTH_TOKEN_PATH``, else
``~/.ray/auth_token``) and sent as ``Authorization: Bearer <token>``. It never goes into
the job's runtime_env (job specs are visible in the dashboard). See deploy/README.md.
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
_TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")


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
        return token
    try:
        return (Path.home() / ".ray" / "auth_token").read_text().strip() or None
    except OSError:
        return None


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


def job_client(address: str | None):
    """A ``JobSubmissionClient`` for the cluster, sending the auth token if there is one."""
    from ray.job_submission import JobSubmissionClient

    token = find_auth_token()
    headers = {"Authorization": f"Bearer {token}"} if token else None
    try:
        return JobSubmissionClient(_address(address), headers=headers)
    except client_errors() as err:
        raise ConfigError([explain_client_error(err, token)]) from None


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
    # The working_dir has no .git: its runs read their commit from this record (issue 15).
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
                     resume: bool) -> str:
    import shlex

    args = ["python", "-m", "lle_service.cli", "sweep", rel_sweep]
    if tracking_uri:
        args += ["--tracking-uri", tracking_uri]
    if storage:
        args += ["--storage", storage]
    if resume:
        args.append("--resume")
    return " ".join(shlex.quote(a) for a in args)


def runtime_env(working_dir: str, *, pip: bool, env_vars: dict[str, str] | None = None
                ) -> dict[str, Any]:
    """The job's runtime_env: the staged project as working_dir (Ray uploads it to the
    cluster's internal KV store: nothing is downloaded), and with ``pip`` the pinned
    requirements, which Ray then installs (downloading them) into a per-job virtualenv."""
    env: dict[str, Any] = {
        "working_dir": working_dir,
        "env_vars": {"PYTHONUNBUFFERED": "1", "RAY_DISABLE_USAGE_STATS": "1",
                     **(env_vars or {})},
    }
    if pip:
        env["pip"] = {"packages": pinned_requirements(), "pip_check": False}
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
        if status in _TERMINAL:
            return status
        time.sleep(poll_s)
