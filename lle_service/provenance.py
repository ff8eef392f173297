"""Provenance of a training run: the git commit of the code that ran, whether that
code had uncommitted changes, and the installed versions of the stack. ``RunTracker`` stores
them as MLflow run tags on every run (``lle-service train`` and each sweep trial), and
``lle-service report`` prints the commits and versions it aggregates and flags a mix.

The commit is found, in this order (the first that answers wins):

1. **git**, when the package lies in a git work tree whose top level is the project root
   (a checkout, an editable install). ``dirty`` is whether ``git status`` lists a change to
   the code a run executes (:data:`CODE_PATHS`, untracked files included).
2. **a record**, ``lle_service/_provenance.json``, written when the project was copied
   somewhere without ``.git``: ``lle-service submit`` writes it into the job's staged
   working_dir (:func:`write_record`, from git at staging time), ``deploy/Dockerfile`` from
   its ``GIT_COMMIT`` build argument. It is JSON (never unpickled) and its commit is used
   only if it is 40 hex digits.
3. ``"unknown"``.

Nothing here raises: a run never fails for its provenance. The versions come from
``importlib.metadata`` (no package is imported: importing robosuite alone takes seconds and
prints warnings). Only the standard library is imported.
"""

from __future__ import annotations

import json
import re
import subprocess
import time
from importlib import metadata
from pathlib import Path

#: The project root: the folder holding ``lle_service/`` (a checkout, or a staged copy).
PROJECT_ROOT = Path(__file__).resolve().parents[1]
#: The record a copy without ``.git`` carries (git-ignored in a checkout).
RECORD_FILE = Path(__file__).with_name("_provenance.json")
#: What a run executes: a change here makes a checkout dirty (docs, tests do not).
CODE_PATHS = ("lle_service", "rllib_models", "tune_configs", "pyproject.toml",
              "requirements.lock")
#: Distributions whose installed version every run records (``version.<name>`` tags).
VERSIONED_PACKAGES = ("torch", "ray", "mlflow", "robosuite", "mujoco", "gymnasium", "numpy")

TAG_COMMIT = "provenance.git_commit"
TAG_DIRTY = "provenance.git_dirty"
TAG_SOURCE = "provenance.commit_source"
#: Set on a restored sweep trial whose code or versions differ from its first attempt's.
TAG_RESTORED_WITH = "provenance.restored_with"
VERSION_PREFIX = "version."
#: MLflow's own tag for a run's commit (its UI shows it on the run page).
MLFLOW_COMMIT_TAG = "mlflow.source.git.commit"
UNKNOWN = "unknown"
NOT_INSTALLED = "not installed"

_SHA = re.compile(r"^[0-9a-f]{40}$")
_GIT_TIMEOUT_S = 10


def _git(root: Path, *args: str) -> str | None:
    """stdout of ``git -C root ARGS`` (stripped), or None if git is missing or fails."""
    try:
        done = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True,
                              timeout=_GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def git_state(root: Path = PROJECT_ROOT) -> tuple[str, bool] | None:
    """(HEAD commit, dirty) of the git work tree whose top level is ``root``; None when
    ``root`` is not the top of a work tree (a copy without ``.git``, even one that happens
    to lie inside some other repository) or git is unavailable."""
    top = _git(root, "rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != root.resolve():
        return None
    commit = _git(root, "rev-parse", "--verify", "HEAD")
    if commit is None or not _SHA.match(commit):
        return None
    status = _git(root, "status", "--porcelain", "--untracked-files=all", "--", *CODE_PATHS)
    return commit, status is None or bool(status)


def read_record(path: Path = RECORD_FILE) -> dict[str, str] | None:
    """The staged/installed record as {"git_commit", "git_dirty", "recorded_by"}; None if
    absent, unreadable or without a well-formed commit."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not _SHA.match(str(data.get("git_commit", ""))):
        return None
    dirty = str(data.get("git_dirty", UNKNOWN)).lower()
    return {"git_commit": str(data["git_commit"]),
            "git_dirty": dirty if dirty in ("true", "false") else UNKNOWN,
            "recorded_by": str(data.get("recorded_by", "a record"))[:200]}


def write_record(package_dir: Path, *, recorded_by: str, root: Path = PROJECT_ROOT) -> Path | None:
    """Write ``_provenance.json`` into the copied ``lle_service/`` folder ``package_dir``
    with the commit of ``root`` (git now, else ``root``'s own record); returns its path,
    None when no commit is known (the copy's runs then record "unknown")."""
    state = git_state(root)
    if state is not None:
        commit, dirty = state[0], "true" if state[1] else "false"
    else:
        record = read_record(root / "lle_service" / RECORD_FILE.name)
        if record is None:
            return None
        commit, dirty = record["git_commit"], record["git_dirty"]
    path = package_dir / RECORD_FILE.name
    path.write_text(json.dumps({
        "git_commit": commit, "git_dirty": dirty,
        "recorded_by": f"{recorded_by} at {time.strftime('%Y-%m-%dT%H:%M:%S%z')}",
    }, indent=1) + "\n")
    return path


def code_tags(root: Path = PROJECT_ROOT) -> dict[str, str]:
    """The commit, dirty flag and where they came from (see the module docstring)."""
    state = git_state(root)
    if state is not None:
        commit, dirty = state
        return {TAG_COMMIT: commit, TAG_DIRTY: "true" if dirty else "false", TAG_SOURCE: "git"}
    record = read_record(root / "lle_service" / RECORD_FILE.name)
    if record is not None:
        return {TAG_COMMIT: record["git_commit"], TAG_DIRTY: record["git_dirty"],
                TAG_SOURCE: f"record ({record['recorded_by']})"}
    return {TAG_COMMIT: UNKNOWN, TAG_DIRTY: UNKNOWN, TAG_SOURCE: "none"}


def version_tags() -> dict[str, str]:
    """``version.<distribution>``: the installed version, or "not installed"."""
    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[VERSION_PREFIX + name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[VERSION_PREFIX + name] = NOT_INSTALLED
    return out


def provenance_tags(root: Path = PROJECT_ROOT) -> dict[str, str]:
    """Every provenance tag of a run (the hardware tags live in ``tracking``)."""
    tags = {**code_tags(root), **version_tags()}
    if tags[TAG_COMMIT] != UNKNOWN:
        tags[MLFLOW_COMMIT_TAG] = tags[TAG_COMMIT]
    return tags


def restored_with(stored: dict[str, str], current: dict[str, str]) -> str | None:
    """What differs between a run's stored provenance tags and this attempt's (a restored
    trial), as 'key: old -> new; ...'; None when nothing does. Keys the run never had
    (an older run) are not differences."""
    changes = [f"{key}: {stored[key]} -> {value}" for key, value in sorted(current.items())
               if key in stored and stored[key] != value
               and key not in (TAG_SOURCE, MLFLOW_COMMIT_TAG)]
    return "; ".join(changes)[:5000] or None
