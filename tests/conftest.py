"""Shared fixtures, all real and bound to 127.0.0.1: an in-process Ray, MLflow tracking servers
(local or S3 artifact store, one that a test can stop and restart), an S3-compatible server
(moto's), and a multi-node Ray cluster with token authentication (a head and two worker nodes,
each its own `ray start` raylet). Every fixture stops exactly the processes it started."""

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

# `make test` runs the suite on two pytest-xdist workers, one test module at a time each
# (module fixtures are built once), the longest modules first. The multi-node cluster (a
# session fixture: three raylets) must start once, so the modules that use it form one unit
# of work. xdist's own `--dist loadgroup` cannot do this here: it marks a group by editing
# the node id, which pytest 9.2's structured node ids ignore (pytest-xdist#1386).
CLUSTER_FIXTURES = frozenset({"ray_cluster", "ray_head_cluster"})
CLUSTER_MODULES = ("tests/test_cluster.py", "tests/test_jobs.py", "tests/test_security_leak.py")
#: Started first, in this order (the slowest modules of a two-worker run, 650 to 40
#: worker-seconds); the rest follow in collection order and fill the gaps.
SLOWEST_FIRST = (CLUSTER_MODULES[0], "tests/test_security_signals.py", "tests/test_search.py",
                 "tests/test_fault_tolerance.py", "tests/test_training.py",
                 "tests/test_lle_learning.py", "tests/test_envs.py", "tests/test_report.py",
                 "tests/test_cluster_mlflow_queue.py", "tests/test_sweep.py",
                 "tests/test_security_network.py")


def _module(nodeid: str) -> str:
    return nodeid.split("::", 1)[0]


def _uses_cluster(item: pytest.Item) -> bool:
    return bool(CLUSTER_FIXTURES & set(item.fixturenames))


@pytest.hookimpl(tryfirst=True)  # before pytest sets up the test's fixtures
def pytest_runtest_setup(item):
    """A test of the cluster outside CLUSTER_MODULES would start a second cluster on the
    other worker: it fails, saying so, before any fixture starts."""
    module = _module(item.nodeid)
    if _uses_cluster(item) and module not in CLUSTER_MODULES:
        pytest.fail(f"{item.nodeid} uses the multi-node cluster: add {module} to "
                    "CLUSTER_MODULES in tests/conftest.py", pytrace=False)


#: The session's multi-node cluster once started (``ray_cluster``) and the last collected
#: test that uses it, for the teardown hook below.
_clusters: list[RayCluster] = []
_last_cluster_test: list[pytest.Item] = []


def pytest_collection_finish(session):
    _last_cluster_test[:] = [it for it in session.items if _uses_cluster(it)][-1:]


def pytest_runtest_teardown(item, nextitem):
    """Stop the cluster once the last test that uses it is done, not at the session's end:
    idle, its three nodes take ~5 s of CPU a minute from the other worker. A worker runs the
    cluster's unit in collection order (and without xdist the session does), so that test
    is the last one of ``session.items`` that uses it."""
    if _clusters and _last_cluster_test and item is _last_cluster_test[0]:
        _clusters.pop().stop()


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_make_scheduler(config, log):
    from xdist.scheduler import LoadScopeScheduling

    rank = {module: i for i, module in enumerate(SLOWEST_FIRST)}

    class ModuleScheduling(LoadScopeScheduling):
        """A unit of work is a test module (the cluster's modules: one unit); a worker
        with at most two tests left gets the next unit, the slowest first. Overrides two
        internal methods of xdist's LoadScopeScheduling: pytest-xdist is pinned (3.8.0)."""

        def _split_scope(self, nodeid: str) -> str:
            module = _module(nodeid)
            return CLUSTER_MODULES[0] if module in CLUSTER_MODULES else module

        def _assign_work_unit(self, node) -> None:
            first = min(self.workqueue, key=lambda scope: rank.get(scope, len(rank)))
            self.workqueue.move_to_end(first, last=False)
            super()._assign_work_unit(node)

    return ModuleScheduling(config, log)


@pytest.fixture(scope="session")
def ray_local():
    """In-process Ray (what `lle-service train` starts without --address)."""
    import ray

    if not ray.is_initialized():
        # Without idle prestarted workers, as `init_ray` starts it (its docstring says why).
        ray.init(num_cpus=2, include_dashboard=False, logging_level=logging.ERROR,
                 _system_config={"prestart_worker_first_driver": False})
    yield ray
    ray.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class MlflowServer:
    """`mlflow server` on 127.0.0.1 with a SQLite backend store in ``root``; artifacts in
    ``artifacts`` (a local folder or an ``s3://`` URI, proxied by the server). ``stop`` and
    ``start`` again keep the port and the stores: an outage and a recovery."""

    def __init__(self, root: Path, artifacts: str, env: dict[str, str] | None = None):
        self.root = root
        self.artifacts = artifacts
        # No job runner: MLflow 3's GenAI job execution starts ~10 worker processes per
        # server, which the tests never use.
        self.env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", **(env or {})}
        self.port = _free_port()
        self.uri = f"http://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout_s: float = 180) -> None:
        self.starts += 1
        log = open(self.root / f"server-{self.starts}.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port",
             str(self.port), "--backend-store-uri", f"sqlite:///{self.root / 'mlflow.db'}",
             "--artifacts-destination", self.artifacts, "--workers", "1"],
            stdout=log, stderr=subprocess.STDOUT, cwd=self.root, env=self.env,
            start_new_session=True)
        log.close()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"{self.uri}/health", timeout=2) as resp:
                    if resp.status == 200:
                        return
            except OSError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("mlflow server did not start:\n"
                                   + (self.root / f"server-{self.starts}.log").read_text())
            time.sleep(0.5)

    def stop(self) -> None:
        """SIGTERM to the server's own process group, SIGKILL to what is left."""
        if self.proc is None:
            return
        _stop_group(self.proc, timeout_s=20)
        self.proc = None


def _stop_group(proc: subprocess.Popen, timeout_s: float) -> None:
    """Stop a process started with ``start_new_session=True`` and its whole group."""
    import signal

    for sig, wait in ((signal.SIGTERM, timeout_s), (signal.SIGKILL, 30)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
    try:  # members of the group that outlive its leader
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


@pytest.fixture(scope="session")
def mlflow_server(tmp_path_factory):
    """`mlflow server` with a SQLite backend and a local artifact store; yields its URI."""
    root = tmp_path_factory.mktemp("mlflow")
    server = MlflowServer(root, str(root / "artifacts"))
    server.start()
    yield server.uri
    server.stop()


@pytest.fixture(scope="module")
def restartable_mlflow(tmp_path_factory):
    """An `mlflow server` of the module's own (local artifacts) that its tests stop and
    start again on the same port; yields the ``MlflowServer``."""
    root = tmp_path_factory.mktemp("mlflow-outage")
    server = MlflowServer(root, str(root / "artifacts"))
    server.start()
    yield server
    server.stop()


# --------------------------------------------------------------------------------------
# An S3-compatible server (moto's; deploy/README.md says why moto) and MLflow on it
# --------------------------------------------------------------------------------------

S3_BUCKET = "lle-test"


@pytest.fixture(scope="session")
def s3_server(tmp_path_factory):
    """moto's S3 server (`python -m moto.server`) on 127.0.0.1 with bucket ``lle-test``.

    Yields ``{"endpoint", "bucket", "env", "client"}``: ``env`` is what a process needs to
    use it (dummy credentials; ``AWS_ENDPOINT_URL``, which boto3 and pyarrow's S3
    filesystem, so Ray Tune's storage, read; ``MLFLOW_S3_ENDPOINT_URL`` for MLflow), and
    ``client()`` a boto3 S3 client for assertions.
    """
    import boto3

    root = tmp_path_factory.mktemp("s3")
    port = _free_port()
    endpoint = f"http://127.0.0.1:{port}"
    env = {"AWS_ACCESS_KEY_ID": "lle-test", "AWS_SECRET_ACCESS_KEY": "lle-test-secret",
           "AWS_DEFAULT_REGION": "us-east-1", "AWS_ENDPOINT_URL": endpoint,
           "MLFLOW_S3_ENDPOINT_URL": endpoint}
    log = open(root / "moto.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p",
                             str(port)], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    log.close()

    def client():
        return boto3.client("s3", endpoint_url=endpoint,
                            aws_access_key_id=env["AWS_ACCESS_KEY_ID"],
                            aws_secret_access_key=env["AWS_SECRET_ACCESS_KEY"],
                            region_name=env["AWS_DEFAULT_REGION"])

    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                client().create_bucket(Bucket=S3_BUCKET)
                break
            except Exception:  # noqa: BLE001 - not listening yet
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("moto server did not start:\n"
                                       + (root / "moto.log").read_text())
                time.sleep(0.3)
        yield {"endpoint": endpoint, "bucket": S3_BUCKET, "env": env, "client": client}
    finally:
        _stop_group(proc, timeout_s=10)


def s3_keys(s3: dict, prefix: str) -> list[str]:
    """Every object key under ``prefix`` in the test bucket."""
    paginator = s3["client"]().get_paginator("list_objects_v2")
    return [obj["Key"] for page in paginator.paginate(Bucket=s3["bucket"], Prefix=prefix)
            for obj in page.get("Contents", [])]


@pytest.fixture(scope="session")
def mlflow_s3_server(tmp_path_factory, s3_server):
    """`mlflow server --artifacts-destination s3://lle-test/mlflow`: clients log
    artifacts through the server (no S3 credentials on the clients), the server writes
    them to the S3 server with MLflow's boto3. Yields the ``MlflowServer``."""
    root = tmp_path_factory.mktemp("mlflow-s3")
    server = MlflowServer(root, f"s3://{S3_BUCKET}/mlflow", env=s3_server["env"])
    server.start()
    yield server
    server.stop()


#: The small backbone of the Pendulum learning tests (SAC's and SAC-LLE's), the quick-start
#: sweep's CPU-sized one (tune_configs/quickstart_sweep.yaml): solves Pendulum-v1 in 4,000
#: env steps at a third of the default d = 128 backbone's time.
PENDULUM_BACKBONE = {"feature_dim": 32, "encoder_hidden": [64], "actor_hidden": [64, 64],
                     "critic_hidden": [64, 64]}


def tiny_sweep_base(*, learning_starts: int, eval_every: int, log_every: int) -> dict:
    """The base of a sweep whose trials only need to run, not to learn: SAC on Pendulum-v1
    for 400 env steps with tiny nets (16 features, one 32-unit layer each). The warm-up, the
    evaluation interval (0: only at the end) and the logging interval are each caller's:
    what its assertions read. A new dict each call: callers extend it."""
    return {
        "env": "Pendulum-v1", "method": "sac",
        "protocol": {"preset": "default", "learning_starts": learning_starts, "batch_size": 32},
        "sac": {"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
                "critic_hidden": [32], "buffer_size": 5000},
        "stop": {"env_steps": 400},
        "eval": {"interval_env_steps": eval_every, "episodes": 1},
        "tracking": {"log_every_env_steps": log_every},
    }


@pytest.fixture()
def in_tmp_cwd(tmp_path, monkeypatch) -> Path:
    """Run in an empty working directory (checkpoints, default SQLite db land there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path




# --------------------------------------------------------------------------------------
# A multi-node Ray cluster with token authentication
# --------------------------------------------------------------------------------------

REPO = Path(__file__).resolve().parents[1]
NODE_MARK = "LLE_TEST_RAY_NODE"  # in the environment of every process of a fixture node


def _pids_marked(mark: str) -> list[int]:
    """Pids of the processes whose environment holds ``NODE_MARK=mark`` (a node's raylet,
    agents and every worker process it forked inherit it)."""
    needle = f"{NODE_MARK}={mark}".encode()
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            if needle in (entry / "environ").read_bytes().split(b"\0"):
                pids.append(int(entry.name))
        except OSError:
            pass
    return pids


class RayNode:
    """One `ray start --block` node (its own process group, HOME, TMPDIR, temp dir)."""

    def __init__(self, name: str, proc: subprocess.Popen, mark: str, log: Path, dirs: list[str],
                 home: Path):
        self.name, self.proc, self.mark, self.log, self.dirs = name, proc, mark, log, dirs
        self.home = home
        self.node_id: str | None = None

    def kill(self) -> None:
        """SIGKILL every process of the node at once (a machine lost), then wait."""
        import signal

        for pid in [self.proc.pid, *_pids_marked(self.mark)]:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        self.proc.wait(timeout=30)
        deadline = time.monotonic() + 30
        while _pids_marked(self.mark) and time.monotonic() < deadline:
            time.sleep(0.2)

    def stop(self, grace_s: float = 60) -> None:
        """SIGTERM to `ray start --block` (it stops what it started), then, after
        ``grace_s``, SIGKILL what is left of the node's group and of its marked processes."""
        import shutil
        import signal

        _stop_group(self.proc, timeout_s=grace_s)
        for pid in _pids_marked(self.mark):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        for folder in self.dirs:
            shutil.rmtree(folder, ignore_errors=True)


class RayCluster:
    """A head with 0 CPUs (it runs job drivers and Tune, no trials) and worker nodes with 1
    CPU each, every node a separate raylet on 127.0.0.1 with token authentication.

    Nodes get their own HOME and TMPDIR, as separate machines would (nothing under one
    node's ``~`` or temp folder exists for another); the token reaches the workers as
    ``RAY_AUTH_TOKEN``, the way KubeRay passes it. ``env`` (S3 endpoint and credentials) goes
    to every node; the test env plugin is an installed package (tests/plugins/lle_test_envs),
    found by every trial process through its entry point.
    """

    def __init__(self, root: Path, env: dict[str, str]):
        import tempfile

        self.root = root
        self.stopped = False
        self.bin = Path(sys.executable).parent
        self.base_env = {k: v for k, v in os.environ.items()
                         if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH",
                                      "RAY_API_SERVER_ADDRESS", "MLFLOW_TRACKING_URI")}
        self.base_env.update(env)
        self.base_env.update(
            RAY_AUTH_MODE="token", RAY_DISABLE_USAGE_STATS="1", PYTHONUNBUFFERED="1",
            PATH=f"{self.bin}{os.pathsep}{os.environ.get('PATH', '')}",
            PYTHONPATH=os.pathsep.join(filter(None, [str(REPO),
                                                     os.environ.get("PYTHONPATH")])),
            # A lost node is declared dead after ~3 s instead of ~15-25 s (Ray's defaults:
            # 3 s period, 5 failures), which keeps the node-loss test short.
            RAY_health_check_period_ms="1000", RAY_health_check_timeout_ms="1000",
            RAY_health_check_failure_threshold="3",
            # How long a raylet waits for its agents (Python processes) to come up; Ray's
            # defaults (15-30 s) are too short on a loaded 2-core machine.
            RAY_agent_register_timeout_ms="180000", RAY_raylet_start_wait_time_s="180")
        self.head_home = Path(tempfile.mkdtemp(prefix="rh-"))  # short: unix socket paths
        env = {**self.base_env, "HOME": str(self.head_home)}
        self.token = subprocess.run(
            [str(self.bin / "ray"), "get-auth-token", "--generate"], env=env,
            capture_output=True, text=True, check=True, timeout=120).stdout.strip()
        assert self.token == (self.head_home / ".ray" / "auth_token").read_text().strip()
        self.gcs_port = _free_port()
        self.dashboard_port = _free_port()
        self.address = f"http://127.0.0.1:{self.dashboard_port}"
        self.gcs_address = f"127.0.0.1:{self.gcs_port}"
        head_args = ["--head", "--port", str(self.gcs_port), "--dashboard-host", "127.0.0.1",
                     "--include-dashboard", "true", "--dashboard-port", str(self.dashboard_port),
                     "--ray-client-server-port", str(_free_port()), "--num-cpus", "0"]
        self.workers: list[RayNode] = []
        self._worker_count = 0
        for _attempt in range(3):
            # Ray 2.60 gives a raylet 30 s to register (a constant in ray/_private/node.py);
            # on a loaded machine that can pass: `ray start` then exits, and we try again.
            self.head = self._start("head", head_args, home=self.head_home)
            if self._wait_alive(self.head, is_head=True):
                break
            self.head.stop()
        else:
            raise RuntimeError(f"ray head did not start:\n{self.head.log.read_text()[-5000:]}")

    @property
    def auth_header(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def _start(self, name: str, args: list[str], home: Path) -> RayNode:
        import tempfile
        import uuid

        temp_dir = tempfile.mkdtemp(prefix=f"rt{name[:2]}-", dir="/tmp")
        tmp = tempfile.mkdtemp(prefix=f"tmp{name[:2]}-", dir="/tmp")
        mark = f"{name}-{uuid.uuid4().hex[:8]}"
        env = {**self.base_env, "HOME": str(home), "TMPDIR": tmp, NODE_MARK: mark}
        if name != "head":
            env["RAY_AUTH_TOKEN"] = self.token
        log = self.root / f"{mark}.log"
        cmd = [str(self.bin / "ray"), "start", "--block", "--node-ip-address", "127.0.0.1",
               "--temp-dir", temp_dir, "--disable-usage-stats",
               "--object-store-memory", str(150 * 2**20),
               "--dashboard-agent-listen-port", str(_free_port()),
               "--dashboard-agent-grpc-port", str(_free_port()),
               "--metrics-export-port", str(_free_port()),
               "--runtime-env-agent-port", str(_free_port()), *args]
        with open(log, "w") as out:
            proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                    cwd=home, start_new_session=True)
        dirs = [temp_dir, tmp] + ([] if name == "head" else [str(home)])
        return RayNode(name, proc, mark, log, dirs, home)

    def _wait_alive(self, node: RayNode, is_head: bool, timeout_s: float = 180,
                    before: frozenset[str] | set[str] = frozenset()) -> bool:
        """Wait until the cluster lists ``node`` ALIVE (sets its node id); False if its
        `ray start` exited first or it is not listed in time (a raylet that died waiting
        for its agents leaves `ray start` waiting for minutes)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if node.proc.poll() is not None:
                return False
            try:
                listed = self.nodes(retry_s=0)
            except RuntimeError:  # the head's dashboard is not up yet
                listed = []
            new = [n for n in listed if n["node_id"] not in before
                   and n["state"] == "ALIVE" and n["is_head_node"] == is_head]
            if new:
                node.node_id = new[0]["node_id"]
                return True
            time.sleep(1)
        return False

    def add_worker(self) -> RayNode:
        """Start one more worker node (1 CPU) and wait until the cluster lists it alive."""
        import tempfile

        self._worker_count += 1
        name = f"worker{self._worker_count}"
        before = {n["node_id"] for n in self.nodes()}
        for _attempt in range(3):  # see the head's start
            node = self._start(name, ["--address", self.gcs_address, "--num-cpus", "1"],
                               home=Path(tempfile.mkdtemp(prefix=f"rw{self._worker_count}-")))
            if self._wait_alive(node, is_head=False, before=before):
                self.workers.append(node)
                return node
            node.stop()
        raise RuntimeError(f"{name} did not start:\n{node.log.read_text()[-5000:]}")

    def nodes(self, retry_s: float = 60) -> list[dict]:
        """The cluster's nodes as Ray's state API lists them (node_id, state, ...)."""
        import json

        url = f"{self.address}/api/v0/nodes?limit=100&detail=true"
        deadline = time.monotonic() + retry_s
        while True:  # the state API answers 500 while a node (un)registers under load
            try:
                with urllib.request.urlopen(
                        urllib.request.Request(url, headers=self.auth_header),
                        timeout=30) as resp:
                    return json.loads(resp.read())["data"]["result"]["result"]
            except OSError as err:
                if time.monotonic() > deadline:
                    body = err.read().decode()[:2000] if hasattr(err, "read") else ""
                    raise RuntimeError(f"state API: {err} {body}") from err
                time.sleep(1)

    @property
    def head_node_id(self) -> str:
        return next(n["node_id"] for n in self.nodes() if n["is_head_node"])

    def worker(self, node_id: str) -> RayNode:
        return next(w for w in self.workers if w.node_id == node_id)

    def kill_worker(self, node: RayNode) -> None:
        node.kill()
        self.workers.remove(node)
        node.stop()  # its folders

    def stop(self) -> None:
        """Every node at once, 5 s of grace each: the head's `ray start --block` waits ~30 s
        for its GCS and autoscaler monitor to give up on the stopped raylets (measured:
        34 s of the suite's teardown); nothing is left to save by then."""
        import shutil
        from concurrent.futures import ThreadPoolExecutor

        if self.stopped:
            return
        self.stopped = True
        with ThreadPoolExecutor(len(self.workers) + 1) as pool:
            list(pool.map(lambda node: node.stop(grace_s=5), [*self.workers, self.head]))
        shutil.rmtree(self.head_home, ignore_errors=True)


@pytest.fixture(scope="session")
def ray_cluster(tmp_path_factory, s3_server):
    """The shared multi-node cluster: head (0 CPUs) + 2 worker nodes (1 CPU each), token
    auth on, S3 (moto) reachable from every node. Tests that lose a node add a new one."""
    cluster = RayCluster(tmp_path_factory.mktemp("ray-cluster"), s3_server["env"])
    try:
        cluster.add_worker()
        cluster.add_worker()
        _clusters.append(cluster)
        yield cluster
    finally:
        cluster.stop()  # at once if stopped after its last test (pytest_runtest_teardown)


@pytest.fixture(scope="session")
def ray_head_cluster(ray_cluster):
    """What the job tests need of the cluster: the job server's address, the token, the
    head's environment and log, and every node's HOME (the head runs job drivers, the
    workers run trials: what a user configures "on the cluster" goes to all of them)."""
    return {"address": ray_cluster.address, "token": ray_cluster.token,
            "head_env": {**ray_cluster.base_env, "HOME": str(ray_cluster.head_home)},
            "log": ray_cluster.head.log,
            "homes": [ray_cluster.head_home, *(w.home for w in ray_cluster.workers)]}
