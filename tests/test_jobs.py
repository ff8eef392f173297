"""Sweeps as Ray jobs on a real `ray start --head` cluster with token authentication: the
token lookup, the staged working dir and runtime env of `lle-service submit`, a client
without the token, and plain `ray job submit`. A sweep submitted with `lle-service submit`,
then `status` and `logs` of its job: tests/test_cluster.py (its fault sweep)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

from conftest import tiny_sweep_base
from lle_service.orchestration.jobs import (
    find_auth_token,
    pinned_requirements,
    runtime_env,
    stage_working_dir,
    storage_warning,
    sweep_entrypoint,
)

REPO = Path(__file__).resolve().parents[1]

TINY_BASE = tiny_sweep_base(learning_starts=200, eval_every=0, log_every=200)


def client_env(tmp_path: Path, token: str | None) -> dict[str, str]:
    """A user's shell on another machine: its own HOME (no ~/.ray/auth_token there), the
    head's token passed as RAY_AUTH_TOKEN."""
    home = tmp_path / "client-home"
    home.mkdir(exist_ok=True)
    env = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH",
                        "RAY_API_SERVER_ADDRESS", "RAY_AUTH_MODE", "MLFLOW_TRACKING_URI")}
    env.update(HOME=str(home), RAY_DISABLE_USAGE_STATS="1",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    if token:
        env["RAY_AUTH_TOKEN"] = token
    return env


def lle(*args: str, env: dict, cwd: Path, timeout: int = 600):
    return subprocess.run([sys.executable, "-m", "lle_service.cli", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


RAYS_LOADER = (
    "from ray._raylet import AuthenticationTokenLoader as L\n"
    "loader = L.instance()\n"
    "print(loader.get_raw_token(ignore_auth_mode=True) "
    "if loader.has_token(ignore_auth_mode=True) else '')\n"
)


@pytest.mark.parametrize("variables, expected", [
    ({}, None),
    ({"home": True}, "from-home-file"),
    ({"home": True, "RAY_AUTH_TOKEN_PATH": "other"}, "from-token-path"),
    ({"home": True, "RAY_AUTH_TOKEN_PATH": "other", "RAY_AUTH_TOKEN": "from-env"}, "from-env"),
    ({"home": True, "RAY_AUTH_TOKEN_PATH": "other", "RAY_AUTH_TOKEN": ""}, "from-token-path"),
])
def test_token_lookup_is_rays(tmp_path, monkeypatch, variables, expected):
    """`find_auth_token` finds what Ray's own loader finds (asked in a fresh process: its
    cache is process-wide)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH")}
    env["HOME"] = str(tmp_path)
    if variables.get("home"):
        (tmp_path / ".ray").mkdir()
        (tmp_path / ".ray" / "auth_token").write_text("from-home-file\n")
    if "RAY_AUTH_TOKEN_PATH" in variables:
        (tmp_path / "other").write_text("from-token-path")
        env["RAY_AUTH_TOKEN_PATH"] = str(tmp_path / "other")
    if "RAY_AUTH_TOKEN" in variables:
        env["RAY_AUTH_TOKEN"] = variables["RAY_AUTH_TOKEN"]
    rays = subprocess.run([sys.executable, "-c", RAYS_LOADER], env=env, capture_output=True,
                          text=True, timeout=120)
    assert rays.returncode == 0, rays.stderr
    assert (rays.stdout.strip() or None) == expected
    for key in ("HOME", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH"):
        if key in env:
            monkeypatch.setenv(key, env[key])
        else:
            monkeypatch.delenv(key, raising=False)
    assert find_auth_token() == expected


def test_a_token_file_others_can_read_is_warned_about(tmp_path, monkeypatch, capsys):
    """`ray get-auth-token --generate` writes ~/.ray/auth_token with mode 0644."""
    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    monkeypatch.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    token_file = tmp_path / ".ray" / "auth_token"
    token_file.parent.mkdir()
    token_file.write_text("abc\n")
    token_file.chmod(0o644)
    assert find_auth_token() == "abc"
    err = capsys.readouterr().err
    assert "readable by other users (mode 0644)" in err and f"chmod 600 {token_file}" in err
    token_file.chmod(0o600)
    assert find_auth_token() == "abc"
    assert capsys.readouterr().err == ""


def test_unreadable_token_path_is_an_error(tmp_path, monkeypatch):
    from lle_service.config import ConfigError

    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "missing"))
    with pytest.raises(ConfigError, match="RAY_AUTH_TOKEN_PATH"):
        find_auth_token()


def test_staged_working_dir_and_runtime_env(tmp_path):
    outside = tmp_path / "my_sweep.yaml"
    outside.write_text("name: x\n")
    dest = tmp_path / "stage"
    dest.mkdir()
    rel = stage_working_dir(outside, dest)
    assert rel == "submitted/my_sweep.yaml" and (dest / rel).exists()
    for name in ("lle_service/orchestration/sweep/driver.py", "rllib_models/sac_algorithm.py",
                 "pyproject.toml", "lle_service/_provenance.json",
                 "requirements.lock", "tune_configs/quickstart_sweep.yaml"):
        assert (dest / name).exists(), name
    assert not list(dest.rglob("__pycache__")) and not (dest / ".venv").exists()
    inside = stage_working_dir(REPO / "tune_configs" / "quickstart_sweep.yaml", tmp_path / "s2")
    assert inside == "tune_configs/quickstart_sweep.yaml"

    env = runtime_env(str(dest), pip=False)
    assert env["working_dir"] == str(dest) and "pip" not in env
    assert not any("TOKEN" in k for k in env["env_vars"])  # the token never goes in here
    pinned = runtime_env(str(dest), pip=True)["pip"]["packages"]
    assert pinned == pinned_requirements() and "ray==2.60.0" in pinned
    assert sweep_entrypoint(rel, tracking_uri="http://m:5000", storage="/s", resume=True) == (
        "python -m lle_service.cli sweep submitted/my_sweep.yaml --tracking-uri "
        "http://m:5000 --storage /s --resume")
    assert sweep_entrypoint(rel, tracking_uri=None, storage=None, resume=False,
                            sweep_id="x-1") == (
        "python -m lle_service.cli sweep submitted/my_sweep.yaml --sweep-id x-1")


@pytest.mark.integration
def test_status_without_the_token_or_with_a_wrong_one_sends_nothing(ray_head_cluster, tmp_path):
    """What a client without the right token gets (submit, status and logs with it: the
    module docstring)."""
    head = ray_head_cluster
    # Without a token nothing is sent: one line.
    res = lle("status", "nope", "--address", head["address"],
              env=client_env(tmp_path, None), cwd=tmp_path, timeout=120)
    assert res.returncode == 2 and "no Ray auth token found" in res.stderr, (
        res.stdout + res.stderr)
    assert len(res.stderr.strip().splitlines()) == 1
    # Token auth is on: a wrong token is turned away by the job server.
    res = lle("status", "nope", "--address", head["address"],
              env=client_env(tmp_path, "not-the-token"), cwd=tmp_path, timeout=120)
    assert res.returncode == 2 and ("403" in res.stderr or "Authentication" in res.stderr), (
        res.stdout + res.stderr)


@pytest.mark.integration
def test_plain_ray_job_submit_runs_lle_service_sweep(ray_head_cluster, mlflow_server,
                                                     tmp_path):
    """`ray job submit --working-dir DIR -- lle-service sweep FILE` with Ray's own CLI: it
    needs RAY_AUTH_MODE=token and the token (here RAY_AUTH_TOKEN) in the user's shell."""
    head = ray_head_cluster
    project = tmp_path / "project"
    project.mkdir()
    (project / "one.yaml").write_text(yaml.safe_dump({
        "name": "test-plain-job", "base": TINY_BASE, "grid": {"seed": [3]}}))
    env = {**client_env(tmp_path, head["token"]), "RAY_AUTH_MODE": "token"}
    res = subprocess.run(
        [str(Path(sys.executable).parent / "ray"), "job", "submit", "--address",
         head["address"], "--working-dir", str(project), "--", "lle-service", "sweep",
         "one.yaml", "--tracking-uri", mlflow_server, "--storage", str(tmp_path / "tune")],
        env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-5000:] + res.stderr[-3000:]
    assert "succeeded" in (res.stdout + res.stderr).lower()
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = client.search_runs([client.get_experiment_by_name("test-plain-job").experiment_id])
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    assert runs[0].data.tags["seed"] == "3" and runs[0].data.tags["sweep_id"]


def test_submit_warns_when_the_storage_is_the_head_nodes_own_folder():
    from lle_service.orchestration.commands import DEFAULT_JOB_STORAGE as cli_default

    from lle_service.orchestration.jobs import DEFAULT_JOB_STORAGE

    assert cli_default == DEFAULT_JOB_STORAGE  # the flag's default is the one warned about
    warning = storage_warning(cli_default)
    assert warning is not None and "--storage" in warning and "s3://" in warning
    assert storage_warning("s3://bucket/ray_results") is None
    assert storage_warning("/mnt/shared/ray_results") is None
