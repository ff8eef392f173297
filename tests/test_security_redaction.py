"""Credentials in tracking URIs: redaction of nasty URIs, moving
credentials into MLflow's environment variables, and the tracking server check.

The expected redactions are written out by hand: the table is the specification.
"""

from __future__ import annotations

import http.server
import json
import os
import socket
import threading

import pytest

from lle_service.redaction import has_credentials, redact_uri
from lle_service.tracking import (
    TrackingError,
    check_tracking_server,
    client_uri,
    resolve_tracking_uri,
    secure_tracking_uri,
)

SECRET = "Zq9-secret"  # every credential in the table contains it

#: (uri, its redaction). Passwords with raw and escaped delimiters, tokens in queries and
#: fragments, IPv6 hosts, database stores, and URIs that carry nothing secret.
REDACTIONS = [
    (f"http://alice:{SECRET}@mlflow.example:5000", "http://mlflow.example:5000"),
    (f"https://alice:{SECRET}@mlflow.example/api", "https://mlflow.example/api"),
    (f"http://alice:{SECRET}/x@host:5000/p", "http://host:5000/p"),  # raw '/'
    (f"http://alice:{SECRET}#x@host:5000", "http://host:5000"),  # raw '#'
    (f"http://alice:{SECRET}?x@host:5000/", "http://host:5000/"),  # raw '?'
    (f"http://alice:{SECRET}@x@host:5000", "http://host:5000"),  # raw '@'
    (f"http://alice:{SECRET}/a?b#c@d@host", "http://host"),  # all of them
    (f"http://alice:{SECRET}%2F%40%3A@host:5000", "http://host:5000"),  # percent-escapes
    (f"http://{SECRET}@host", "http://host"),  # a token as the user name
    (f"http://:{SECRET}@host", "http://host"),
    (f"http://alice:{SECRET}@[::1]:5000/", "http://[::1]:5000/"),  # IPv6
    (f"http://alice:{SECRET}@[fe80::1%25eth0]:5000", "http://[fe80::1%25eth0]:5000"),
    (f"http://[::1]:5000/?token={SECRET}", "http://[::1]:5000/?token=REDACTED"),
    (f"https://host/p?a=1&token={SECRET}&b=2", "https://host/p?a=1&token=REDACTED&b=2"),
    (f"https://host/p?access_token={SECRET}", "https://host/p?access_token=REDACTED"),
    (f"https://host/p?password={SECRET};x=1", "https://host/p?password=REDACTED;x=1"),
    (f"https://host/p?Api_Key={SECRET}", "https://host/p?Api_Key=REDACTED"),
    (f"https://host/p?to%6Ben={SECRET}", "https://host/p?to%6Ben=REDACTED"),  # 'token' escaped
    (f"https://b.s3.amazonaws.com/k?X-Amz-Credential={SECRET}&X-Amz-Signature={SECRET}",
     "https://b.s3.amazonaws.com/k?X-Amz-Credential=REDACTED&X-Amz-Signature=REDACTED"),
    (f"https://host/#access_token={SECRET}", "https://host/#access_token=REDACTED"),
    (f"https://u:{SECRET}@host/p?secret={SECRET}#sig={SECRET}",
     "https://host/p?secret=REDACTED#sig=REDACTED"),
    (f"postgresql://mlflow:{SECRET}@db.internal:5432/mlflow",
     "postgresql://db.internal:5432/mlflow"),
    (f"mysql+pymysql://root:{SECRET}@localhost/mlflow?charset=utf8",
     "mysql+pymysql://localhost/mlflow?charset=utf8"),
    (f"postgresql://db/mlflow?sslmode=require&password={SECRET}",
     "postgresql://db/mlflow?sslmode=require&password=REDACTED"),
    (f"user:{SECRET}@host:5000", "user:host:5000"),  # no '//': drop up to the '@'
    # Nothing secret: unchanged.
    ("http://127.0.0.1:5000", "http://127.0.0.1:5000"),
    ("https://mlflow.example/api?experiment=3", "https://mlflow.example/api?experiment=3"),
    ("sqlite:////home/a@b/mlflow.db", "sqlite:////home/a@b/mlflow.db"),
    ("file:///tmp/mlruns", "file:///tmp/mlruns"),
    ("databricks://profile", "databricks://profile"),
    ("/home/a@b/mlruns", "/home/a@b/mlruns"),
]


@pytest.mark.parametrize("uri, expected", REDACTIONS)
def test_redact_uri(uri, expected):
    assert redact_uri(uri) == expected
    assert SECRET not in redact_uri(uri)
    assert has_credentials(uri) == (SECRET in uri)
    assert redact_uri(expected) == expected  # redaction is idempotent


@pytest.fixture
def clean_env(monkeypatch):
    for name in ("MLFLOW_TRACKING_URI", "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD",
                 "MLFLOW_TRACKING_TOKEN"):
        monkeypatch.delenv(name, raising=False)
    return monkeypatch


@pytest.mark.parametrize("uri, public, user, password", [
    (f"http://alice:{SECRET}@127.0.0.1:5000", "http://127.0.0.1:5000", "alice", SECRET),
    ("https://al%40ice:p%2Fa%3As%23s@[::1]:5000/mlflow", "https://[::1]:5000/mlflow",
     "al@ice", "p/a:s#s"),
    ("http://alice:@host", "http://host", "alice", ""),
])
def test_http_credentials_move_to_mlflow_variables(clean_env, uri, public, user, password):
    assert secure_tracking_uri(uri) == public
    assert os.environ["MLFLOW_TRACKING_USERNAME"] == user
    assert os.environ["MLFLOW_TRACKING_PASSWORD"] == password
    assert os.environ["MLFLOW_TRACKING_URI"] == public  # children inherit no password in it
    assert resolve_tracking_uri(public) == public


def test_database_credentials_stay_in_the_environment_only(clean_env):
    uri = f"postgresql://mlflow:{SECRET}@db:5432/mlflow"
    public = secure_tracking_uri(uri)
    assert public == "postgresql://db:5432/mlflow"
    assert os.environ["MLFLOW_TRACKING_URI"] == uri
    # Any process that inherited the environment connects with the full URI ...
    assert resolve_tracking_uri(public) == uri == client_uri(public)
    # ... and a different public URI is never mapped to it.
    assert client_uri("postgresql://other:5432/mlflow") == "postgresql://other:5432/mlflow"


@pytest.mark.parametrize("uri, message", [
    (f"http://alice:{SECRET}/x@host", "percent-encode"),
    (f"http://host:5000/?token={SECRET}", "MLFLOW_TRACKING_TOKEN"),
])
def test_http_credentials_mlflow_cannot_use_are_one_line(clean_env, uri, message):
    with pytest.raises(TrackingError) as info:
        secure_tracking_uri(uri)
    text = str(info.value)
    assert message in text and SECRET not in text and "\n" not in text


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Server(http.server.BaseHTTPRequestHandler):
    """An MLflow REST lookalike: 401 without the right basic auth, else an empty list."""

    expected = "Basic " + __import__("base64").b64encode(f"alice:{SECRET}".encode()).decode()

    def do_GET(self):  # noqa: N802 - http.server's naming
        if self.headers.get("Authorization") != self.expected:
            self.send_response(401)
            self.end_headers()
            return
        body = json.dumps({"experiments": []}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture
def auth_server():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Server)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()
    server.server_close()


def test_tracking_server_check(clean_env, auth_server):
    check_tracking_server(secure_tracking_uri(f"http://alice:{SECRET}@{auth_server[7:]}"))

    clean_env.setenv("MLFLOW_TRACKING_PASSWORD", "wrong")
    with pytest.raises(TrackingError) as info:
        check_tracking_server(auth_server)
    assert "HTTP 401" in str(info.value) and "refused" in str(info.value)
    clean_env.delenv("MLFLOW_TRACKING_PASSWORD")
    clean_env.delenv("MLFLOW_TRACKING_USERNAME")
    with pytest.raises(TrackingError, match="wants credentials and none are set"):
        check_tracking_server(auth_server)

    down = f"http://127.0.0.1:{_free_port()}"
    with pytest.raises(TrackingError) as info:
        check_tracking_server(down)
    text = str(info.value)
    assert "unreachable" in text and "Connection refused" in text and "\n" not in text


def test_an_unreachable_tracking_server_is_one_line_before_ray_starts(clean_env, tmp_path):
    """`lle-service train` with a tracking server that is down: exit 2, one line, no
    traceback, and Ray never started (no session folder under a private RAY_TMPDIR)."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    env = {**os.environ, "RAY_TMPDIR": str(tmp_path / "ray"), "PYTHONPATH": str(repo)}
    res = subprocess.run(
        [sys.executable, "-m", "lle_service.cli", "train",
         str(repo / "tune_configs" / "quickstart.yaml"), "--tracking-uri",
         f"http://alice:{SECRET}@127.0.0.1:{_free_port()}"],
        capture_output=True, text=True, timeout=300, cwd=tmp_path, env=env)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "unreachable" in lines[0], res.stderr[-2000:]
    assert "Traceback" not in res.stderr and SECRET not in res.stdout + res.stderr
    assert not (tmp_path / "ray").exists()
