"""In-process Ray listens on loopback only and never joins a cluster it finds;
`submit`, `status` and `logs` never send the token unauthenticated or in clear
text to another host.

The Ray checks run `init_ray` in a fresh interpreter (the test process may already hold a
Ray), list every listening TCP socket of that interpreter and of every process below it
(gcs_server, raylet, agents, workers) with psutil, and require a loopback address for each.
A `ray start --head` whose address file lies where a bare `ray.init()` looks for it
(a private RAY_TMPDIR) shows the trap: a bare `ray.init()` joins it, `init_ray` does not.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from lle_service.cli import main

REPO = Path(__file__).resolve().parents[1]
#: How long a raylet waits for its agents (Python processes) to come up; Ray's defaults
#: (15-30 s) are too short on a loaded 2-core machine (as in tests/conftest.py).
RAY_PATIENCE = {"RAY_agent_register_timeout_ms": "180000", "RAY_raylet_start_wait_time_s": "180"}

PROBE = r"""
import ipaddress, json, os, sys, time
import ray
import psutil  # Ray's vendored copy, on sys.path once ray is imported

mode = sys.argv[1]
if mode == "bare":
    ray.init(logging_level="ERROR", include_dashboard=False)
else:
    from lle_service.orchestration.training import init_ray
    init_ray()

@ray.remote
def pid():
    return os.getpid()

@ray.remote
class Actor:
    def pid(self):
        return os.getpid()

actor = Actor.remote()
workers = [ray.get(pid.remote()), ray.get(actor.pid.remote())]
time.sleep(2)  # let every agent open its ports
me = psutil.Process()
listening = []
for proc in [me, *me.children(recursive=True)]:
    try:
        for conn in proc.net_connections(kind="inet"):
            if conn.status == psutil.CONN_LISTEN:
                listening.append([proc.pid, proc.name(), conn.laddr.ip, conn.laddr.port])
    except psutil.Error:
        pass
print("RESULT", json.dumps({"gcs": ray.get_runtime_context().gcs_address,
                            "workers": workers, "listening": listening}))
ray.shutdown()
"""


def is_loopback(ip: str) -> bool:
    import ipaddress

    address = ipaddress.ip_address(ip)
    mapped = getattr(address, "ipv4_mapped", None)
    return address.is_loopback or bool(mapped and mapped.is_loopback)


def probe(mode: str, env: dict[str, str]) -> dict:
    res = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         timeout=300, cwd=REPO, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line.removeprefix("RESULT "))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def private_head():
    """`ray start --head` on 127.0.0.1 whose address file is in a private RAY_TMPDIR (so
    no other Ray user of this machine can stumble on it); stopped by its process group."""
    tmp = Path(tempfile.mkdtemp(prefix="rs-", dir="/tmp"))  # short: Ray's socket paths
    env = {k: v for k, v in os.environ.items()
           if k not in ("RAY_ADDRESS", "RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH")}
    home = tmp / "home"  # no ~/.ray/auth_token of the machine's user: a plain local head
    home.mkdir()
    env.update(RAY_PATIENCE)
    env.update(RAY_TMPDIR=str(tmp), RAY_DISABLE_USAGE_STATS="1", PYTHONPATH=str(REPO),
               HOME=str(home))
    ray = str(Path(sys.executable).parent / "ray")
    port = _free_port()
    args = [ray, "start", "--head", "--block", "--node-ip-address", "127.0.0.1", "--port",
            str(port), "--num-cpus", "1", "--include-dashboard", "false",
            "--disable-usage-stats"]
    for flag in ("--ray-client-server-port", "--dashboard-agent-listen-port",
                 "--dashboard-agent-grpc-port", "--metrics-export-port"):
        args += [flag, str(_free_port())]
    log = open(tmp / "head.log", "w")
    proc = subprocess.Popen(args, env=env, stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    address_file = tmp / "ray" / "ray_current_cluster"
    try:
        deadline = time.monotonic() + 420  # a loaded 2-core machine
        while not address_file.exists():
            assert proc.poll() is None and time.monotonic() < deadline, (
                (tmp / "head.log").read_text()[-3000:])
            time.sleep(1)
        yield {"env": env, "gcs_port": port, "address_file": address_file}
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=30)
        log.close()
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


@pytest.mark.integration
def test_in_process_ray_listens_on_loopback_only_and_never_joins_a_found_cluster(private_head):
    env = private_head["env"]
    # The trap is real: a bare ray.init() joins the cluster its address file names (Ray
    # reports the head's GCS on the routable IP even with --node-ip-address 127.0.0.1).
    def gcs_port(result: dict) -> int:
        return int(result["gcs"].rsplit(":", 1)[1])

    bare = probe("bare", env)
    assert gcs_port(bare) == private_head["gcs_port"]

    ours = probe("init_ray", env)
    assert gcs_port(ours) != private_head["gcs_port"]  # a new instance of its own
    assert ours["gcs"].startswith("127.0.0.1:")
    names = {name for _pid, name, _ip, _port in ours["listening"]}
    assert {"gcs_server", "raylet"} <= names, ours["listening"]
    assert len({pid for pid, *_ in ours["listening"]} & set(ours["workers"])) >= 1
    exposed = [entry for entry in ours["listening"] if not is_loopback(entry[2])]
    assert exposed == [], f"listening beyond loopback: {exposed}"


@pytest.mark.parametrize("address, allowed", [
    ("http://127.0.0.1:8265", True),
    ("http://localhost:8265", True),
    ("http://[::1]:8265", True),
    ("127.0.0.1:8265", True),
    ("https://head.example:8265", True),
    ("http://head.example:8265", False),
    ("http://10.0.0.5:8265", False),
    ("head.example:8265", False),  # no scheme: Ray speaks plain http
])
def test_the_token_never_goes_in_clear_text_to_another_host(address, allowed):
    from lle_service.config import ConfigError
    from lle_service.orchestration.jobs import check_address

    if allowed:
        check_address(address, insecure=False)
    else:
        with pytest.raises(ConfigError, match="clear text"):
            check_address(address, insecure=False)
        check_address(address, insecure=True)


@pytest.mark.parametrize("command", ["submit", "status", "logs"])
def test_no_token_no_request(command, tmp_path, monkeypatch, capsys):
    """Without a token nothing is sent (a listening socket that records connections
    proves it), one line, exit 2."""
    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    monkeypatch.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.ray/auth_token
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        server.settimeout(0.5)
        address = f"http://127.0.0.1:{server.getsockname()[1]}"
        argv = {"submit": ["submit", str(REPO / "tune_configs" / "quickstart_sweep.yaml")],
                "status": ["status", "raysubmit_x"], "logs": ["logs", "raysubmit_x"]}[command]
        assert main([*argv, "--address", address]) == 2
        with pytest.raises(socket.timeout):
            server.accept()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no Ray auth token" in err[0], err


def test_a_token_file_others_can_read_is_named(tmp_path, monkeypatch, capsys):
    """`ray get-auth-token --generate` writes ~/.ray/auth_token with mode 0644: whoever can
    read it can run jobs on the cluster, so reading it warns (once, naming the fix)."""
    from lle_service.orchestration.jobs import find_auth_token

    monkeypatch.delenv("RAY_AUTH_TOKEN", raising=False)
    monkeypatch.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    token = tmp_path / ".ray" / "auth_token"
    token.parent.mkdir()
    token.write_text("ab" * 32 + "\n")
    token.chmod(0o644)
    assert find_auth_token() == "ab" * 32
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mode 0644" in err[0] and f"chmod 600 {token}" in err[0], err
    assert "ab" * 32 not in err[0]
    token.chmod(0o600)
    assert find_auth_token() == "ab" * 32
    assert capsys.readouterr().err == ""
