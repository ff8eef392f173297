"""Secrets are never written or printed (docs/security.md).

A distinctive password is planted in the tracking URI (as a flag, in MLFLOW_TRACKING_URI, and
in a config file, which is refused)
and the Ray auth token of a real token-protected `ray start --head` cluster is used, while
`train`, `sweep`, `submit`, `status`, `report` and `attention` run against an MLflow server
that checks the credentials: MLflow's own basic-auth app (`mlflow server --app-name
basic-auth`, the `mlflow[auth]` extra), so a run only gets logged if the credentials really
reach the MLflow client of every process (the trials' included). Then the password (raw,
percent-encoded, and as the basic-auth header value) and the token are searched for in every
file under the test's working folder, the sweeps' Tune storage, the checkpoints, the in-process
Rays' session folders, the MLflow server's backend store and artifact store, in every
command's console output (MLflow's own "View run ... at" lines included), and in the job's
info (entrypoint, runtime_env, metadata) and logs.
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import shutil
import tempfile
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path
from urllib.parse import quote

import pytest
import yaml

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
#: How long a raylet waits for its agents (Python processes) to come up; Ray's defaults
#: (15-30 s) are too short on a loaded 2-core machine (as in tests/conftest.py).
RAY_PATIENCE = {"RAY_agent_register_timeout_ms": "180000", "RAY_raylet_start_wait_time_s": "180"}
USER = "lle-admin"
#: Distinctive, and full of what URIs make hard: '/', '#', '?', '@', ':' and '%'.
PASSWORD = "Pw/7f3#a?9c@leak:42%x-never-printed"

TINY = {
    "env": "Pendulum-v1", "protocol": {"preset": "default", "learning_starts": 100,
                                       "batch_size": 16, "lle_batch_size": 32},
    "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
            "critic_hidden": [16], "buffer_size": 2000},
    "lle": {"token_size": 2, "n_max_w": 5, "n_max_z": 3, "update_interval": 50},
    "stop": {"env_steps": 200},
    "eval": {"interval_env_steps": 0, "episodes": 1},
    "tracking": {"log_every_env_steps": 100},
}


def secret_forms(token: str) -> dict[str, bytes]:
    basic = base64.b64encode(f"{USER}:{PASSWORD}".encode()).decode()
    return {"password": PASSWORD.encode(), "password, percent-encoded":
            quote(PASSWORD, safe="").encode(), "basic-auth header": basic.encode(),
            "ray token": token.encode()}


def find_secrets(text_or_bytes: str | bytes, forms: dict[str, bytes]) -> list[str]:
    data = text_or_bytes.encode() if isinstance(text_or_bytes, str) else text_or_bytes
    return [name for name, needle in forms.items() if needle in data]


def scan_tree(root: Path, forms: dict[str, bytes]) -> dict[str, list[str]]:
    hits = {}
    for path in root.rglob("*"):
        if path.is_file() and not path.is_symlink():
            try:
                found = find_secrets(path.read_bytes(), forms)
            except OSError:
                continue
            if found:
                hits[str(path)] = found
    return hits


@pytest.fixture(scope="module")
def auth_mlflow(tmp_path_factory):
    """`mlflow server --app-name basic-auth` on 127.0.0.1: every request needs
    USER:PASSWORD (the admin user, created from MLFLOW_AUTH_ADMIN_PASSWORD)."""
    root = tmp_path_factory.mktemp("mlflow-auth")
    with __import__("socket").socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = root / "basic_auth.ini"
    config.write_text(
        "[mlflow]\ndefault_permission = READ\n"
        f"database_uri = sqlite:///{root / 'auth.db'}\nadmin_username = {USER}\n"
        "authorization_function = mlflow.server.auth:authenticate_request_basic_auth\n")
    env = {**os.environ, "MLFLOW_AUTH_CONFIG_PATH": str(config),
           "MLFLOW_AUTH_ADMIN_PASSWORD": PASSWORD,
           "MLFLOW_FLASK_SERVER_SECRET_KEY": uuid.uuid4().hex}
    log = open(root / "server.log", "w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--app-name", "basic-auth", "--host",
         "127.0.0.1", "--port", str(port), "--backend-store-uri",
         f"sqlite:///{root / 'mlflow.db'}", "--artifacts-destination", str(root / "artifacts"),
         "--workers", "1"],
        stdout=log, stderr=subprocess.STDOUT, cwd=root, env=env)
    uri = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 300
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
    yield {"uri": uri, "root": root, "port": port}
    proc.terminate()
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


def lle(args: list[str], *, env: dict[str, str], cwd: Path, timeout: int = 900):
    res = subprocess.run([sys.executable, "-m", "lle_service.cli", *args], env=env, cwd=cwd,
                         capture_output=True, text=True, timeout=timeout)
    return res


def test_no_secret_is_written_or_printed(auth_mlflow, ray_head_cluster, tmp_path,
                                         monkeypatch):
    head, token = ray_head_cluster, ray_head_cluster["token"]
    public = auth_mlflow["uri"]
    secret_uri = f"http://{USER}:{quote(PASSWORD, safe='')}@127.0.0.1:{auth_mlflow['port']}"
    work = tmp_path / "work"
    work.mkdir()
    home = tmp_path / "home"  # the user's HOME: no ~/.mlflow/credentials, no ~/.ray token
    home.mkdir()
    # The in-process Rays' session folders (logs), scanned too; a short path for Ray's
    # unix sockets.
    raytmp = Path(tempfile.mkdtemp(prefix="rl-", dir="/tmp"))
    base_env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "RAY_"))}
    base_env.update(RAY_PATIENCE)
    base_env.update(HOME=str(home), PYTHONPATH=str(REPO), RAY_DISABLE_USAGE_STATS="1",
                    RAY_TMPDIR=str(raytmp))
    try:
        _leak_test(auth_mlflow, head, token, public, secret_uri, work, tmp_path, raytmp,
                   base_env, monkeypatch)
    finally:
        shutil.rmtree(raytmp, ignore_errors=True)


def _leak_test(auth_mlflow, head, token, public, secret_uri, work, tmp_path, raytmp,
               base_env, monkeypatch):
    from mlflow.tracking import MlflowClient
    from ray.job_submission import JobSubmissionClient

    forms = secret_forms(token)
    consoles: dict[str, str] = {}

    def run(name: str, args: list[str], env_extra: dict[str, str] | None = None,
            expect: int = 0, timeout: int = 900):
        res = lle(args, env={**base_env, **(env_extra or {})}, cwd=work, timeout=timeout)
        consoles[name] = res.stdout + res.stderr
        assert res.returncode == expect, f"{name}: {consoles[name][-5000:]}"
        return res

    # The server refuses what comes without the credentials, so every run below proves
    # that they reached the client (and the trial processes).
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(f"{public}/api/2.0/mlflow/experiments/search?max_results=1")
    assert refused.value.code == 401

    # train: the password in --tracking-uri; a SAC-LLE run (attention needs its fusion).
    experiment = work / "experiment.yaml"
    experiment.write_text(yaml.safe_dump({**TINY, "method": "sac_lle", "seed": 0,
                                          "tracking": {**TINY["tracking"],
                                                       "experiment": "leak-train"}}))
    res = run("train", ["train", str(experiment), "--tracking-uri", secret_uri])
    summary = json.loads(res.stdout[res.stdout.index("{"):])
    checkpoint = Path(summary["checkpoint"])
    assert f"at {public}" in res.stdout  # the public URI is what is shown

    # A config file with the password in tracking.uri: a config error pointing to
    # the environment variables, before anything starts; the password is not echoed.
    in_file = work / "with_password.yaml"
    in_file.write_text(yaml.safe_dump({**TINY, "method": "sac", "seed": 0,
                                       "tracking": {**TINY["tracking"], "uri": secret_uri}}))
    res = run("train-file", ["train", str(in_file)], expect=2)
    assert "tracking.uri" in res.stderr and "MLFLOW_TRACKING_USERNAME" in res.stderr
    in_file.unlink()  # the test's own input: the scan below covers what the commands wrote

    # sweep: the password in MLFLOW_TRACKING_URI; the trial gets it from the environment.
    sweep = work / "sweep.yaml"
    sweep.write_text(yaml.safe_dump({"name": "leak-sweep", "base": {**TINY, "method": "sac"},
                                     "grid": {"seed": [0]}}))
    run("sweep", ["sweep", str(sweep), "--storage", str(work / "tune")],
        {"MLFLOW_TRACKING_URI": secret_uri})

    # submit: a URI with credentials is refused (flag and environment), nothing is sent.
    jobs = JobSubmissionClient(head["address"], headers={"Authorization": f"Bearer {token}"})
    before = {j.submission_id for j in jobs.list_jobs()}
    submit = ["submit", str(sweep), "--address", head["address"], "--storage",
              str(work / "job-tune"), "--no-wait"]
    for name, extra in (("submit-flag", (["--tracking-uri", secret_uri], {})),
                        ("submit-env", ([], {"MLFLOW_TRACKING_URI": secret_uri}))):
        res = run(name, submit + extra[0], {"RAY_AUTH_TOKEN": token, **extra[1]}, expect=2)
        assert "configure them on the cluster" in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
    assert {j.submission_id for j in jobs.list_jobs()} == before

    # Credentials configured on the cluster, as a user would: ~/.mlflow/credentials of the
    # Ray user on every node (MLflow's client reads it): the head runs the job's driver, the
    # worker nodes run its trials.
    creds = [Path(home) / ".mlflow" / "credentials" for home in head["homes"]]
    for file in creds:
        file.parent.mkdir(exist_ok=True)
        # MLflow reads this INI file with configparser's interpolation: '%' is written '%%'.
        file.write_text(f"[mlflow]\nmlflow_tracking_username = {USER}\n"
                        f"mlflow_tracking_password = {PASSWORD.replace('%', '%%')}\n")
        file.chmod(0o600)
    job = f"lle-leak-{uuid.uuid4().hex[:8]}"
    try:
        res = run("submit", submit + ["--tracking-uri", public, "--submission-id", job],
                  {"RAY_AUTH_TOKEN": token})
        deadline = time.monotonic() + 900
        while str(jobs.get_job_status(job).value) not in ("SUCCEEDED", "FAILED", "STOPPED"):
            assert time.monotonic() < deadline, jobs.get_job_logs(job)[-5000:]
            time.sleep(2)
        info = jobs.get_job_info(job)
        assert str(info.status.value) == "SUCCEEDED", jobs.get_job_logs(job)[-5000:]
        consoles["job logs"] = jobs.get_job_logs(job)
    finally:
        for file in creds:
            file.unlink(missing_ok=True)
        try:  # a failed assertion above must not leave the job running on the shared cluster
            jobs.stop_job(job)
        except Exception:  # noqa: BLE001 - the job was never submitted, or has ended
            pass

    # status: the job's MLflow runs looked at with the password in --tracking-uri. A run
    # of the job's sweep left RUNNING (a trial whose process died) is marked FAILED.
    monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", USER)
    monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", PASSWORD)
    client = MlflowClient(tracking_uri=public)
    sweep_id = info.metadata["lle_service.sweep_id"]
    job_experiment = client.get_experiment_by_name("leak-sweep").experiment_id
    orphan = client.create_run(job_experiment, run_name="orphan",
                               tags={"sweep_id": sweep_id}).info.run_id
    res = run("status", ["status", job, "--address", head["address"], "--tracking-uri",
                         secret_uri], {"RAY_AUTH_TOKEN": token})
    assert f"marked MLflow run orphan ({orphan}) FAILED: its job {job} ended SUCCEEDED" in (
        res.stdout)
    assert client.get_run(orphan).info.status == "FAILED"

    # report (with the checkpoint analyses) and attention, the password in the flag.
    run("report", ["report", "--experiment", "leak-train", "--tracking-uri", secret_uri,
                   "--episodes", "1", "--bootstrap-reps", "10", "--out", str(work / "report")])
    run("attention", ["attention", str(checkpoint), "--episodes", "1", "--tracking-uri",
                      secret_uri])

    # Everything really went to the server: the runs, their artifacts, the report run.
    runs = {e: client.search_runs([client.get_experiment_by_name(e).experiment_id])
            for e in ("leak-train", "leak-train-reports", "leak-sweep")}
    assert [r.info.status for r in runs["leak-train"]] == ["FINISHED"]  # the training run
    assert [r.info.status for r in runs["leak-train-reports"]] == ["FINISHED"]  # the report
    sweep_runs = [r for r in runs["leak-sweep"] if r.info.run_id != orphan]
    assert len(sweep_runs) == 2 and {r.info.status for r in sweep_runs} == {"FINISHED"}
    assert len({r.data.tags["sweep_id"] for r in sweep_runs}) == 2  # local sweep + the job's
    artifacts = {a.path for a in client.list_artifacts(summary["run_id"])}
    assert {"checkpoint", "attention", "config"} <= artifacts
    assert (work / "report" / "figures" / "attention_Pendulum-v1").is_dir()
    trial_checkpoints = list((work / "tune").rglob("module_state.pt"))
    assert trial_checkpoints  # sweep trials write the weights-only file too

    # Nowhere: files, consoles, the job's info.
    assert list((raytmp / "ray").glob("session_*/logs/*"))  # Ray's logs are there to scan
    # The test's folders (working dir, checkpoints, Tune storages of the local sweep and of
    # the job, the report), Ray's session folders, and the MLflow server's backend store,
    # artifact store and log.
    for root in (tmp_path, raytmp, auth_mlflow["root"]):
        hits = scan_tree(root, forms)
        assert hits == {}, hits
    for name, text in consoles.items():
        assert find_secrets(text, forms) == [], (name, find_secrets(text, forms))
    assert any("View run" in text for text in consoles.values())  # MLflow's lines were there
    job_info = json.dumps({"entrypoint": info.entrypoint, "runtime_env": info.runtime_env,
                           "metadata": info.metadata}, default=str)
    assert find_secrets(job_info, forms) == [], job_info
    assert public in info.entrypoint and "MLFLOW_TRACKING_PASSWORD" not in job_info
