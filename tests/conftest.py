"""Shared fixtures: a real in-process Ray and a real MLflow tracking server on 127.0.0.1."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")


@pytest.fixture(scope="session")
def ray_local():
    """In-process Ray (what `lle-service train` starts without --address)."""
    import ray

    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR)
    yield ray
    ray.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory):
    """`mlflow server` with a SQLite backend and a local artifact store, bound to
    127.0.0.1 on a free port; yields its tracking URI."""
    root = tmp_path_factory.mktemp("mlflow")
    port = _free_port()
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", f"sqlite:///{root / 'mlflow.db'}",
         "--artifacts-destination", str(root / "artifacts"), "--workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, cwd=root,
    )
    uri = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while True:
        try:
            with urllib.request.urlopen(f"{uri}/health", timeout=2) as resp:
                if resp.status == 200:
                    break
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"mlflow server did not start:\n{(root / 'server.log').read_text()}")
        time.sleep(0.5)
    yield uri
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


@pytest.fixture()
def in_tmp_cwd(tmp_path, monkeypatch) -> Path:
    """Run in an empty working directory (checkpoints, default SQLite db land there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


# --------------------------------------------------------------------------------------
# A real `ray start --head` cluster (issue 7: `lle-service submit`, `ray job submit`)
# --------------------------------------------------------------------------------------


def _wait_http(url: str, headers: dict[str, str], proc: subprocess.Popen, log: Path,
               timeout_s: float = 180) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(urllib.request.Request(url, headers=headers),
                                        timeout=3) as resp:
                if resp.status == 200:
                    return
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"ray head did not come up:\n{log.read_text()[-5000:]}")
        time.sleep(1)


@pytest.fixture(scope="session")
def ray_head_cluster(tmp_path_factory):
    """`ray start --head --block` on 127.0.0.1 (free ports) with token authentication.

    The token is made the way a user makes it: `ray get-auth-token --generate` on the head
    writes ``~/.ray/auth_token`` of the head's HOME (a private one here, so the machine's
    own token is neither used nor touched), and the head starts with ``RAY_AUTH_MODE=token``
    (set explicitly: without a token file Ray 2.60's `ray start` would come up without auth).
    Yields ``{"address": "http://127.0.0.1:<dashboard port>", "token": ..., "head_env": ...}``.
    Teardown stops the head by its pid (SIGTERM to `ray start --block`, which stops what it
    started), then kills what is left of its own process group; never `ray stop`, which
    would stop every Ray on the machine.
    """
    import shutil
    import signal
    import tempfile

    root = tmp_path_factory.mktemp("ray-head")
    home = Path(tempfile.mkdtemp(prefix="rh-"))  # short paths: Ray's unix socket names
    temp_dir = tempfile.mkdtemp(prefix="rt-", dir="/tmp")
    bin_dir = Path(sys.executable).parent
    env = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH",
                        "RAY_API_SERVER_ADDRESS")}
    env.update(HOME=str(home), RAY_AUTH_MODE="token", RAY_DISABLE_USAGE_STATS="1",
               PATH=f"{bin_dir}{os.pathsep}{os.environ.get('PATH', '')}")
    ray = str(bin_dir / "ray")
    token = subprocess.run([ray, "get-auth-token", "--generate"], env=env, capture_output=True,
                           text=True, check=True, timeout=120).stdout.strip()
    assert token and token == (home / ".ray" / "auth_token").read_text().strip()

    ports = {name: _free_port() for name in
             ("port", "dashboard-port", "dashboard-agent-listen-port",
              "dashboard-agent-grpc-port", "ray-client-server-port", "metrics-export-port")}
    args = [ray, "start", "--head", "--block", "--node-ip-address", "127.0.0.1",
            "--dashboard-host", "127.0.0.1", "--include-dashboard", "true", "--num-cpus", "2",
            "--temp-dir", temp_dir, "--disable-usage-stats"]
    for name, port in ports.items():
        args += [f"--{name}", str(port)]
    log_path = root / "head.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=home,
                            start_new_session=True)
    address = f"http://127.0.0.1:{ports['dashboard-port']}"
    try:
        _wait_http(f"{address}/api/jobs/", {"Authorization": f"Bearer {token}"}, proc, log_path)
        yield {"address": address, "token": token, "head_env": env, "log": log_path}
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the group this fixture started
        except ProcessLookupError:
            pass
        proc.wait(timeout=30)
        log.close()
        shutil.rmtree(temp_dir, ignore_errors=True)
        shutil.rmtree(home, ignore_errors=True)
