"""MLflow tracking of one training run.

One MLflow run per training run: every resolved config value as a param (flattened,
keys sanitised to MLflow's allowed characters), metrics against env steps, the resolved
YAML and the final checkpoint as artifacts, tags for filtering (env, method, seed,
protocol, hardware) and the run's provenance (git commit, dirty flag, installed versions:
:mod:`lle_service.provenance`).

Metric rows never make training wait for the tracking server: they go into a bounded local
queue (``MetricQueue``) that a background thread sends in order, retrying while the server
is unreachable. Past ``tracking.retry_budget_s`` (or a full queue) the run fails with one
line naming the env steps that were not logged (an MLflow outage mid-trial loses nothing,
and never leaves a silent gap).

Secrets (docs/security.md). A tracking URI may carry credentials
(``https://user:password@host``, ``postgresql://user:password@db/mlflow``, ``?token=``).
``secure_tracking_uri`` moves them out of the URI into this process's environment, where
MLflow's client reads them (``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD`` for
http(s); the whole URI in ``MLFLOW_TRACKING_URI`` for a database store) and where the
processes of an in-process Ray inherit them; everything the service passes around, prints
or writes holds only the *public* URI (``redact_uri``), which ``resolve_tracking_uri``
turns back into the connectable one in any process whose environment holds it.

Liveness. Every run carries a heartbeat tag, updated each training iteration, and the
identity of the process that writes it; ``mark_stale_runs`` ends RUNNING runs whose process
is gone (same machine) or whose heartbeat is stale (elsewhere) as FAILED, with the reason.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import re
import socket
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any, NamedTuple
from urllib.parse import unquote

import mlflow
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from lle_service import __version__
from lle_service.provenance import TAG_RESTORED_WITH, provenance_tags, restored_with
from lle_service.redaction import REDACTED, has_credentials, redact_rest, redact_uri, split_uri

__all__ = ["REDACTED", "has_credentials", "redact_uri"]  # re-exported: the URI rules

# MLflow logs the creation and migration of a SQLite store at INFO ("Creating initial
# MLflow database tables...", alembic's "Context impl SQLiteImpl"): noise on every first run.
for _name in ("mlflow.store.db.utils", "alembic.runtime.migration"):
    logging.getLogger(_name).setLevel(logging.WARNING)

DEFAULT_DB = "mlflow.db"
DEFAULT_ARTIFACT_DIR = "mlartifacts"
_ALLOWED_KEY = re.compile(r"[^A-Za-z0-9_\-. :/]")
_MAX_PARAM_VALUE = 6000  # MLflow 3's limit on a param value's length


def resolve_tracking_uri(cli_uri: str | None = None, config_uri: str | None = None) -> str:
    """--tracking-uri, then the config's tracking.uri, then MLFLOW_TRACKING_URI, then a
    SQLite file in the working directory (MLflow 3 refuses a plain ./mlruns store). A
    public (redacted) URI whose credentialled form this process's environment holds is
    returned in that form (``client_uri``): what an MLflow client connects with."""
    uri = cli_uri or config_uri or os.environ.get("MLFLOW_TRACKING_URI")
    return client_uri(uri or f"sqlite:///{Path.cwd() / DEFAULT_DB}")


# ---- credentials in tracking URIs (docs/security.md) -----------------------------------

class TrackingError(RuntimeError):
    """A tracking URI or server problem the user fixes (one line, no secret in it)."""


def _is_http(uri: str) -> bool:
    return uri.lower().startswith(("http://", "https://"))


def secure_tracking_uri(uri: str) -> str:
    """Move the credentials of ``uri`` into this process's environment and return the
    public URI (safe to print, write and pass to other processes; see the module doc).

    http(s): ``user:password@`` -> ``MLFLOW_TRACKING_USERNAME`` / ``MLFLOW_TRACKING_PASSWORD``
    (percent-decoded); the public URI is the same URI without them, and connects. Any other
    scheme (a database store): the URI itself goes to ``MLFLOW_TRACKING_URI`` and the public
    URI is its redaction, which ``resolve_tracking_uri`` maps back in any process that
    inherited the variable (the workers of an in-process Ray do). Raises ``TrackingError``
    for what MLflow cannot use: a secret in an http(s) query (MLflow sends none; use
    ``MLFLOW_TRACKING_TOKEN``) or an ambiguous ``@`` (percent-encode the userinfo)."""
    if not has_credentials(uri):
        return uri
    public = redact_uri(uri)
    if not _is_http(uri):
        os.environ["MLFLOW_TRACKING_URI"] = uri
        return public
    _prefix, strict, loose, rest, _ = split_uri(uri)
    if strict != loose:
        raise TrackingError(
            f"tracking URI {public}: cannot tell where its user:password ends (a raw '/', "
            "'?' or '#' before an '@'); percent-encode them (%2F, %3F, %23, %40) or pass the "
            "credentials in MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD")
    if redact_rest(rest)[1]:
        raise TrackingError(
            f"tracking URI {public}: MLflow sends no credentials from a URI's query; use "
            "MLFLOW_TRACKING_TOKEN (or MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD)")
    if strict is not None:
        user, _, password = strict.partition(":")
        os.environ["MLFLOW_TRACKING_USERNAME"] = unquote(user)
        os.environ["MLFLOW_TRACKING_PASSWORD"] = unquote(password)
    os.environ["MLFLOW_TRACKING_URI"] = public
    return public


def client_uri(uri: str) -> str:
    """The URI an MLflow client of this process connects with for the public ``uri``:
    the credentialled one in ``MLFLOW_TRACKING_URI`` if that redacts to ``uri``."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env and env != uri and redact_uri(env) == uri:
        return env
    return uri


def check_tracking_server(uri: str, timeout_s: float = 5.0) -> None:
    """One cheap authenticated request to an http(s) tracking server (any other URI: no
    check), so an unreachable server or refused credentials are one line before Ray or
    a run starts (``TrackingError``) instead of MLflow's minutes of retries and chained
    tracebacks. Credentials and TLS settings as MLflow's own client reads them."""
    if not _is_http(uri):
        return
    import requests
    from mlflow.utils.credentials import read_mlflow_creds

    public = redact_uri(uri)
    creds = read_mlflow_creds()
    headers = {}
    if os.environ.get("MLFLOW_TRACKING_TOKEN"):
        headers["Authorization"] = f"Bearer {os.environ['MLFLOW_TRACKING_TOKEN']}"
    auth = (creds.username, creds.password) if creds.username and creds.password else None
    insecure = os.environ.get("MLFLOW_TRACKING_INSECURE_TLS", "").lower() in ("1", "true")
    verify: bool | str = os.environ.get("MLFLOW_TRACKING_SERVER_CERT_PATH") or not insecure
    try:
        resp = requests.get(f"{uri.rstrip('/')}/api/2.0/mlflow/experiments/search",
                            params={"max_results": 1}, headers=headers, auth=auth,
                            timeout=timeout_s, verify=verify, allow_redirects=False)
    except requests.exceptions.Timeout:
        raise TrackingError(f"tracking server {public}: no answer within {timeout_s:g} s "
                            "(--tracking-uri / MLFLOW_TRACKING_URI)") from None
    except requests.exceptions.SSLError:
        raise TrackingError(f"tracking server {public}: TLS handshake failed (certificate? "
                            "MLFLOW_TRACKING_SERVER_CERT_PATH)") from None
    except requests.exceptions.RequestException as err:
        found = re.findall(r"\[Errno -?\d+\] ([^'\")\]]+)", str(err))
        reason = found[-1].strip() if found else type(err).__name__
        raise TrackingError(f"tracking server {public} is unreachable ({reason}); check "
                            "--tracking-uri / MLFLOW_TRACKING_URI") from None
    if resp.status_code in (401, 403):
        how = ("the credentials sent were refused" if auth or headers else
               "it wants credentials and none are set")
        raise TrackingError(f"tracking server {public}: HTTP {resp.status_code}, {how}: set "
                            "MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD or "
                            "MLFLOW_TRACKING_TOKEN")
    if resp.status_code >= 300:
        raise TrackingError(f"tracking server {public}: HTTP {resp.status_code} "
                            f"{resp.reason} on the MLflow REST API; is it an MLflow server?")


def sanitize_key(key: str) -> str:
    return _ALLOWED_KEY.sub("_", key)[:250]


def flatten_params(data: Any, prefix: str = "") -> dict[str, str]:
    """Nested mapping -> {'a.b.c': 'value'}; lists become JSON strings."""
    out: dict[str, str] = {}
    if isinstance(data, dict):
        for key, value in data.items():
            out.update(flatten_params(value, f"{prefix}{key}."))
    else:
        text = json.dumps(data) if isinstance(data, (list, tuple, type(None), bool)) else str(data)
        out[sanitize_key(prefix[:-1])] = text[:_MAX_PARAM_VALUE]
    return out


def hardware_tags() -> dict[str, str]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    except Exception:  # noqa: BLE001 - a broken CUDA setup must not stop tracking
        gpu = "none"
    return {
        "hardware.cpu": cpu,
        "hardware.cpu_count": str(os.cpu_count()),
        "hardware.gpu": gpu,
        "hardware.host": socket.gethostname(),
    }


class TrackingUnavailable(RuntimeError):
    """The tracking server stayed unreachable past the retry budget (or the local queue
    filled up); the message is one line naming the server, the rows not logged and the
    setting that bounds the wait."""


class MetricQueue:
    """Metric rows of one run on their way to the tracking server, oldest first.

    ``put`` only appends (training never waits); a daemon thread sends the oldest rows (up
    to 1,000 metrics per request) and drops them once the server has accepted them. A
    failed request is retried with backoff (0.5 s doubling to 5 s) without MLflow's own
    retries, so rows arrive soon after the server is back. Rows keep the timestamps they
    were logged with: a request that reached the server but whose answer was lost is
    stored once when sent again (MLflow's SQL store drops identical metric rows).

    ``check`` raises ``TrackingUnavailable`` once the oldest unsent row is older than
    ``budget_s`` or more than ``max_rows`` rows wait; ``flush`` waits for the queue to
    drain within the same budget.
    """

    _BATCH = 1000  # MLflow's limit on metrics per log-batch request

    def __init__(self, client: MlflowClient, run_id: str, *, budget_s: float,
                 max_rows: int, request_timeout_s: float = 10.0):
        self.client = client
        self.run_id = run_id
        self.budget_s = float(budget_s)
        self.max_rows = int(max_rows)
        self.request_timeout_s = request_timeout_s
        # (enqueue time, step, metrics) per row: appended by the training thread, popped by
        # the sender once sent, both under _cond (which also wakes the sender).
        self._rows: deque[tuple[float, int, list[Metric]]] = deque()
        self._cond = threading.Condition()
        self._closed = False
        self.last_error: str | None = None
        self.failed_requests = 0
        self.seconds_sending = 0.0  # sender-thread time spent in requests (benchmarks)
        self._send = self._rest_sender() or self._client_sender
        self._thread = threading.Thread(target=self._run, name=f"mlflow-queue-{run_id[:8]}",
                                        daemon=True)
        self._thread.start()

    # ---- the training thread's side ------------------------------------------------------

    def put(self, step: int, metrics: list[Metric]) -> None:
        self.check()
        with self._cond:
            self._rows.append((time.monotonic(), step, metrics))
            self._cond.notify()
        self.check()

    def pending(self) -> int:
        """How many rows wait to be sent."""
        with self._cond:
            return len(self._rows)

    def check(self) -> None:
        """Raise ``TrackingUnavailable`` if the queue is past its bounds."""
        with self._cond:
            rows = list(self._rows)
        if not rows:
            return
        waited = time.monotonic() - rows[0][0]
        if waited > self.budget_s:
            reason = (f"unreachable for {waited:.0f} s (tracking.retry_budget_s="
                      f"{self.budget_s:g})")
        elif len(rows) > self.max_rows:
            reason = (f"behind by {len(rows)} rows (tracking.max_queued_rows="
                      f"{self.max_rows})")
        else:
            return
        self.close()
        raise TrackingUnavailable(
            f"MLflow tracking server {redact_uri(self.client.tracking_uri)} {reason}: "
            f"{len(rows)} metric row(s) of run {self.run_id} at env steps {rows[0][1]}.."
            f"{rows[-1][1]} were not logged (last error: {self.last_error or 'none'})")

    def flush(self) -> None:
        """Wait until every queued row is sent (raises ``TrackingUnavailable`` past the
        budget)."""
        while True:
            with self._cond:
                if not self._rows:
                    return
                self._cond.wait(timeout=0.2)
            self.check()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        return len(self._rows)

    # ---- the sender thread -------------------------------------------------------------

    def _run(self) -> None:
        backoff = 0.5
        while True:
            with self._cond:
                while not self._rows and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                rows, size = [], 0
                for row in self._rows:
                    if rows and size + len(row[2]) > self._BATCH:
                        break
                    rows.append(row)
                    size += len(row[2])
            t0 = time.perf_counter()
            try:
                metrics = [m for _, _, batch in rows for m in batch]
                for i in range(0, len(metrics), self._BATCH):
                    self._send(metrics[i : i + self._BATCH])
            except Exception as err:  # noqa: BLE001 - retried until the budget says stop
                self.failed_requests += 1
                text = str(err).strip().splitlines()
                self.last_error = type(err).__name__ + (f": {text[0][:200]}" if text else "")
                with self._cond:
                    self._cond.wait(timeout=backoff)
                backoff = min(backoff * 2, 5.0)
                continue
            finally:
                self.seconds_sending += time.perf_counter() - t0
            backoff = 0.5
            with self._cond:
                for _ in rows:
                    self._rows.popleft()
                self._cond.notify_all()

    def _client_sender(self, metrics: list[Metric]) -> None:
        self.client.log_batch(self.run_id, metrics=metrics)

    def _rest_sender(self):
        """For an http(s) server: one log-batch request without MLflow's built-in retries
        (up to ~2 minutes of backoff per call), so this queue's own retry loop decides."""
        if not self.client.tracking_uri.startswith(("http://", "https://")):
            return None
        from mlflow.protos.service_pb2 import LogBatch
        from mlflow.utils.credentials import get_default_host_creds
        from mlflow.utils.proto_json_utils import message_to_json
        from mlflow.utils.rest_utils import http_request, verify_rest_response

        endpoint = "/api/2.0/mlflow/runs/log-batch"

        def send(metrics: list[Metric]) -> None:
            body = json.loads(message_to_json(LogBatch(
                run_id=self.run_id, metrics=[m.to_proto() for m in metrics])))
            response = http_request(
                get_default_host_creds(self.client.tracking_uri), endpoint, "POST",
                json=body, max_retries=0, backoff_factor=0, timeout=self.request_timeout_s,
                raise_on_status=False)
            verify_rest_response(response, endpoint)

        return send


# ---- liveness: heartbeat and process identity (docs/security.md) -----------------------

#: Unix time (s) of the run's last heartbeat: set at start and after every iteration.
HEARTBEAT_TAG = "lle_service.heartbeat"
#: The longest gap between two heartbeats so far (s): how long an iteration takes (at
#: least HEARTBEAT_EVERY_S).
HEARTBEAT_PERIOD_TAG = "lle_service.heartbeat_period_s"
#: At most one heartbeat request per this many seconds (docs/security.md: its cost).
HEARTBEAT_EVERY_S = 30.0
#: JSON identity of the process writing the run: host, boot id, pid namespace, pid and
#: start time, role ("train" or "trial").
PROCESS_TAG = "lle_service.process"
#: Elsewhere (another machine), a run is stale after max(STALE_AFTER_S, STALE_PERIODS x its
#: longest iteration) without a heartbeat.
STALE_AFTER_S = 900.0
STALE_PERIODS = 10.0
#: A sweep trial whose process is gone may be restarted by Tune in a new process (which
#: re-attaches the run): wait this long before calling it dead.
TRIAL_RESTART_GRACE_S = 300.0


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _start_ticks(pid: int) -> int | None:
    """The process's start time in clock ticks since boot (/proc/PID/stat field 22)."""
    stat = _read(f"/proc/{pid}/stat")
    if stat is None:
        return None
    return int(stat.rsplit(")", 1)[1].split()[19])


def _machine() -> dict[str, Any]:
    """What makes two pids comparable: same host, same boot, same pid namespace."""
    try:
        pid_ns = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        pid_ns = None
    return {"host": socket.gethostname(), "boot_id": _read("/proc/sys/kernel/random/boot_id"),
            "pid_ns": pid_ns}


def process_identity(role: str) -> dict[str, Any]:
    pid = os.getpid()
    return {**_machine(), "pid": pid, "start": _start_ticks(pid), "role": role}


def process_alive(identity: dict[str, Any]) -> bool | None:
    """Whether the process of ``identity`` still runs (None: not on this machine, or not
    decidable here). The start time guards against a recycled pid."""
    here = _machine()
    if not here["boot_id"] or any(identity.get(k) != here[k] for k in here):
        return None
    start = _start_ticks(int(identity["pid"]))
    return start is not None and start == identity.get("start")


def stale_reason(tags: dict[str, str], now: float | None = None) -> str | None:
    """Why a RUNNING run with these tags is dead, or None if it may be alive (runs
    without our heartbeat tag, e.g. of other tools, are never judged)."""
    try:
        beat = float(tags[HEARTBEAT_TAG])
    except (KeyError, ValueError):
        return None
    now = time.time() if now is None else now
    age = now - beat
    try:
        identity = json.loads(tags.get(PROCESS_TAG) or "{}")
    except json.JSONDecodeError:
        identity = {}
    alive = process_alive(identity) if identity.get("pid") else None
    if alive:
        return None  # its process runs on this machine: a long iteration, not a death
    if alive is False and (identity.get("role") != "trial" or age > TRIAL_RESTART_GRACE_S):
        return (f"its process (pid {identity['pid']} on {identity.get('host')}) is gone; "
                f"last heartbeat {age:.0f} s ago")
    try:
        period = float(tags.get(HEARTBEAT_PERIOD_TAG) or 0.0)
    except ValueError:
        period = 0.0
    limit = max(STALE_AFTER_S, STALE_PERIODS * period)
    if age > limit:
        return (f"no heartbeat for {age:.0f} s (limit {limit:.0f} s): its process was "
                "killed or lost")
    return None


def mark_stale_runs(client: MlflowClient, experiment_ids: list[str], *,
                    filter_string: str = "", now: float | None = None
                    ) -> list[tuple[str, str, str]]:
    """End the RUNNING runs of these experiments whose process is dead (``stale_reason``)
    as FAILED, with the reason in their ``error`` tag; returns (run id, name, reason)."""
    query = "attributes.status = 'RUNNING'" + (f" and {filter_string}" if filter_string else "")
    marked = []
    for run in client.search_runs(experiment_ids, filter_string=query, max_results=1000):
        reason = stale_reason(run.data.tags, now)
        if reason is None:
            continue
        client.set_tag(run.info.run_id, "error", f"marked FAILED by lle-service: {reason}")
        client.set_terminated(run.info.run_id, status="FAILED")
        marked.append((run.info.run_id, run.info.run_name or "", reason))
    return marked


class RunTracker:
    """Owns one MLflow run. Use as a context manager: the run ends FINISHED on success,
    FAILED on an exception, KILLED on Ctrl-C. ``uri`` is the public (redacted) URI."""

    def __init__(
        self,
        *,
        uri: str,
        experiment: str,
        run_name: str,
        params: dict[str, Any],
        tags: dict[str, str],
        resolved_yaml: str,
        retry_budget_s: float = 600.0,
        max_queued_rows: int = 1000,
        role: str = "train",
    ):
        self.uri = uri
        self.client = MlflowClient(tracking_uri=client_uri(uri))
        self.experiment_id = self._experiment_id(experiment)
        self._last_beat = self._last_iteration = time.time()
        self._period = 0.0
        run = self.client.create_run(
            self.experiment_id,
            run_name=run_name,
            tags={**hardware_tags(), **provenance_tags(), "lle_service.version": __version__,
                  "mlflow.runName": run_name, HEARTBEAT_TAG: f"{self._last_beat:.0f}",
                  PROCESS_TAG: json.dumps(process_identity(role)), **tags},
        )
        self.run_id = run.info.run_id
        flat = [Param(k, v) for k, v in flatten_params(params).items()]
        for i in range(0, len(flat), 100):  # MLflow takes at most 100 params per batch
            self.client.log_batch(self.run_id, params=flat[i : i + 100])
        self.client.log_text(self.run_id, resolved_yaml, "config/resolved.yaml")
        self.queue = MetricQueue(self.client, self.run_id, budget_s=retry_budget_s,
                                 max_rows=max_queued_rows)

    def _experiment_id(self, name: str) -> str:
        return ensure_experiment(self.client, name, description=(
            "Training runs of lle-service (one run per `lle-service train` or sweep trial); "
            "compare them with Group by -> method, or with `lle-service report`."))

    @classmethod
    def attach(cls, *, uri: str, run_id: str, role: str = "trial",
               retry_budget_s: float = 600.0, max_queued_rows: int = 1000) -> "RunTracker":
        """Re-open an existing run (a restored sweep trial continues its own run): marks
        it RUNNING again and logs into it; nothing is created. If this attempt's code or
        versions differ from the run's provenance tags, the run is tagged
        ``provenance.restored_with`` (the report flags it as a mix)."""
        self = cls.__new__(cls)
        self.uri = uri
        self.client = MlflowClient(tracking_uri=client_uri(uri))
        run = self.client.get_run(run_id)
        self.run_id = run.info.run_id
        self.experiment_id = run.info.experiment_id
        self._last_beat = self._last_iteration = time.time()
        self._period = 0.0
        # Before any tag: set_tags flushes the queue first (metrics stay ordered before tags).
        self.queue = MetricQueue(self.client, self.run_id, budget_s=retry_budget_s,
                                 max_rows=max_queued_rows)
        self.set_tags({HEARTBEAT_TAG: f"{self._last_beat:.0f}",
                       PROCESS_TAG: json.dumps(process_identity(role))})
        if run.info.status != "RUNNING":
            self.client.update_run(run_id, status="RUNNING")
        changed = restored_with(dict(run.data.tags), provenance_tags())
        if changed:
            previous = run.data.tags.get(TAG_RESTORED_WITH)
            self.client.set_tag(run_id, TAG_RESTORED_WITH,
                                f"{previous}; {changed}"[:5000] if previous else changed)
        return self

    def heartbeat(self) -> None:
        """Record that the run is alive; called after every training iteration. Sends at
        most one request per ``HEARTBEAT_EVERY_S`` and none while metric rows wait in the
        queue (the server is slow or down: training never waits for it); best
        effort, as a missed beat only makes the run look older."""
        now = time.time()
        self._period = max(self._period, now - self._last_iteration)
        self._last_iteration = now
        if now - self._last_beat < HEARTBEAT_EVERY_S or self.queue.pending():
            return
        try:
            self.client.log_batch(self.run_id, tags=[
                RunTag(HEARTBEAT_TAG, f"{now:.0f}"),
                RunTag(HEARTBEAT_PERIOD_TAG, f"{max(self._period, HEARTBEAT_EVERY_S):.1f}")])
        except Exception:  # noqa: BLE001 - the metric queue reports a server that is gone
            return
        self._last_beat = now

    def max_logged_step(self, key: str = "env_steps") -> int:
        """The highest step of metric ``key`` in this run (-1 if none is logged)."""
        history = self.client.get_metric_history(self.run_id, key)
        return max((m.step for m in history), default=-1)

    def set_status(self, status: str) -> None:
        """End the run with ``status`` (FINISHED, FAILED, KILLED), after its queued metrics."""
        self.queue.flush()
        self.queue.close()
        self.client.set_terminated(self.run_id, status=status)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        """Queue one row of metrics at ``step`` (sent in the background; raises
        ``TrackingUnavailable`` once the queue is past ``tracking.retry_budget_s`` or
        ``tracking.max_queued_rows``)."""
        now = int(mlflow.utils.time.get_current_time_millis())
        rows = [Metric(sanitize_key(k), float(v), now, step) for k, v in metrics.items()
                if v is not None and math.isfinite(float(v))]
        if rows:
            self.queue.put(step, rows)

    def flush(self) -> None:
        """Wait until every queued metric row has reached the server."""
        self.queue.flush()

    def set_tags(self, tags: dict[str, str]) -> None:
        self.queue.flush()  # tags and artifacts after the metrics logged before them
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_artifacts(self, local_dir: str | Path, artifact_path: str) -> None:
        self.queue.flush()
        self.client.log_artifacts(self.run_id, str(local_dir), artifact_path)

    def log_text(self, text: str, artifact_file: str) -> None:
        self.queue.flush()
        self.client.log_text(self.run_id, text, artifact_file)

    def __enter__(self) -> "RunTracker":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.set_status("FINISHED")
            return
        if issubclass(exc_type, TrackingUnavailable):
            self.queue.close()
            return  # the server is what failed: nothing more can be recorded there
        try:
            if (issubclass(exc_type, KeyboardInterrupt)
                    or getattr(exc_type, "run_status", "") == "KILLED"):
                # Ctrl-C, or a stop signal (orchestration.signals.Interrupted)
                self.set_status("KILLED")
            else:
                self.queue.flush()
                self.client.set_tag(self.run_id, "error", f"{exc_type.__name__}: {exc}"[:5000])
                self.set_status("FAILED")
        except TrackingUnavailable:
            self.queue.close()  # the original error propagates; the server is gone too


#: The experiment tag MLflow's UI shows as the experiment's description.
DESCRIPTION_TAG = "mlflow.note.content"

# ---- how MLflow's UI opens the service's experiments -----------------------------------
# MLflow 3.18's UI opens every experiment in its GenAI view (traces, judges, prompts), where
# the runs are a click away under "Model training" and the runs table shows no metric. Its
# sidebar switch "GenAI / Model training" decides, per browser (local storage), and the URL
# parameter ``workflowType=machine_learning`` sets it for the page it opens; 3.18 derives the
# experiment's kind from that switch, not from the experiment. So what makes the service's
# experiments open on their runs is the link ``runs_table_url`` (printed by train and sweep)
# together with a saved view of the runs table stored in the experiment (``RUNS_VIEW_TAG``).

#: Where MLflow records an experiment's kind (the UI's kind selector writes it); the builds
#: of the UI without the workflow switch read it to choose the runs view over the GenAI
#: one. 3.18's own UI ignores it (see above); it costs one tag.
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
TRAINING_KIND = "custom_model_development"
#: The id of the service's saved view of the runs table: the UI keeps a saved view ("Views ->
#: Save view") in the experiment tag ``mlflow.sharedViewState.<id>`` as
#: ``{"name", "createdAt", "state"}``, ``state`` the JSON of the table's settings, and opens
#: it for ``?viewStateShareKey=<id>``; it is also listed under Views.
RUNS_VIEW_ID = "lle-service"
RUNS_VIEW_TAG = f"mlflow.sharedViewState.{RUNS_VIEW_ID}"


class RunsView(NamedTuple):
    """A saved view of the runs table: its name under Views and its columns in this order,
    each (kind, key, width in pixels), kind one of MLflow's column groups (tags, metrics,
    params)."""

    name: str
    columns: tuple[tuple[str, str, int], ...]


#: The runs table of a trial experiment. The widths are what a 1,400-px-wide window shows
#: beside the run name, the start time and MLflow's assistant panel.
TRIAL_VIEW = RunsView("lle-service runs", (
    ("tags", "method", 90), ("tags", "seed", 60), ("metrics", "env_steps", 90),
    ("metrics", "eval/episode_return_mean", 170), ("tags", "env", 110),
    ("metrics", "train/episode_return_mean", 170),
))
#: ``mlflow ui``'s own address (its default host and port): where the runs table of a
#: store without a server (a SQLite file) opens once ``mlflow ui`` serves it.
LOCAL_UI = "http://127.0.0.1:5000"


def column_id(kind: str, key: str) -> str:
    """The runs table's id of a column: MLflow's canonical ``kind.`key``` (as in its
    search syntax)."""
    return f"{kind}.`{key}`"


def runs_view_tag(view: RunsView) -> str:
    """The value of ``RUNS_VIEW_TAG`` for ``view``: the table shows its columns in its order
    (MLflow's default columns, source, models and dataset, are not among them)."""
    ids = [column_id(kind, key) for kind, key, _ in view.columns]
    state = {"selectedColumns": ids, "columnOrder": ids,
             "columnWidths": {column_id(kind, key): width for kind, key, width in view.columns}}
    return json.dumps({"name": view.name, "createdAt": int(time.time() * 1000),
                       "state": json.dumps(state)})


def runs_table_url(uri: str, experiment_id: str) -> str:
    """The MLflow UI page that opens the experiment on its runs table, in the service's
    saved view, with the UI switched to "Model training". An http(s) tracking server serves
    its UI at its own address; any other store (SQLite, a database) at ``mlflow ui``'s
    (``LOCAL_UI``). Never carries credentials (``redact_uri``)."""
    base = LOCAL_UI
    if _is_http(uri):
        base = redact_uri(uri).split("?", 1)[0].split("#", 1)[0].rstrip("/")
    return (f"{base}/#/experiments/{experiment_id}/runs?workflowType=machine_learning"
            f"&viewStateShareKey={RUNS_VIEW_ID}")


def ensure_experiment(client: MlflowClient, name: str, description: str | None = None,
                      view: RunsView = TRIAL_VIEW) -> str:
    """The id of MLflow experiment ``name``, created if missing, with ``description`` as its
    description, the runs kind and ``view`` as the saved view ``runs_table_url`` opens
    (see above), each where it has none yet (a view the user saved over ours stays). With
    a local SQLite store its artifacts go to ./mlartifacts of the working directory (not
    ./mlruns)."""
    existing = client.get_experiment_by_name(name)
    if existing is None:
        artifact_location = None
        if client.tracking_uri.startswith("sqlite:"):
            artifact_location = (Path.cwd() / DEFAULT_ARTIFACT_DIR).resolve().as_uri()
        try:
            experiment_id = client.create_experiment(name, artifact_location=artifact_location)
        except mlflow.exceptions.MlflowException:
            # Created concurrently by another run of the same sweep.
            experiment_id = client.get_experiment_by_name(name).experiment_id
        existing = client.get_experiment(experiment_id)
    wanted = {EXPERIMENT_KIND_TAG: TRAINING_KIND, RUNS_VIEW_TAG: runs_view_tag(view)}
    if description:
        wanted[DESCRIPTION_TAG] = description
    for key, value in wanted.items():
        if existing.tags.get(key):
            continue
        try:
            client.set_experiment_tag(existing.experiment_id, key, value)
        except mlflow.exceptions.MlflowException:
            # Another run set it between our read and write (SQLite raises on the duplicate
            # key); either value will do.
            if not client.get_experiment(existing.experiment_id).tags.get(key):
                raise
    return existing.experiment_id


def log_artifacts_to_run(
    run_id: str, local_dir: str | Path, artifact_path: str, *, cli_uri: str | None = None,
    stored_uri: str | None = None,
) -> str:
    """Add files to an existing run (analysis outputs); returns the URI used."""
    uri = resolve_tracking_uri(cli_uri, stored_uri)
    MlflowClient(tracking_uri=uri).log_artifacts(run_id, str(local_dir), artifact_path)
    return redact_uri(uri)
