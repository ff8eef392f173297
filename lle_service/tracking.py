"""MLflow tracking of one training run.

One MLflow run per training run: every resolved config value as a param (flattened,
keys sanitised to MLflow's allowed characters), metrics against env steps, the resolved
YAML and the final checkpoint as artifacts, tags for filtering (env, method, seed,
protocol, hardware) and the run's provenance (git commit, dirty flag, installed versions:
:mod:`lle_service.provenance`). Tracking URIs are logged with any credentials removed; tokens live
in MLflow's own environment variables (MLFLOW_TRACKING_TOKEN) and are never read here.

Metric rows never make training wait for the tracking server: they go into a bounded local
queue (``MetricQueue``) that a background thread sends in order, retrying while the server
is unreachable. Past ``tracking.retry_budget_s`` (or a full queue) the run fails with one
line naming the env steps that were not logged (issue 14: an MLflow outage mid-trial loses
nothing, and never leaves a silent gap).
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
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import mlflow
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient

from lle_service import __version__
from lle_service.provenance import TAG_RESTORED_WITH, provenance_tags, restored_with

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
    SQLite file in the working directory (MLflow 3 refuses a plain ./mlruns store)."""
    uri = cli_uri or config_uri or os.environ.get("MLFLOW_TRACKING_URI")
    return uri or f"sqlite:///{Path.cwd() / DEFAULT_DB}"


def redact_uri(uri: str) -> str:
    """The URI without user:password (safe to print or log)."""
    parts = urlsplit(uri)
    if parts.password is None and parts.username is None:
        return uri
    host = parts.hostname or ""
    if parts.port:
        host = f"{host}:{parts.port}"
    return urlunsplit((parts.scheme, host, parts.path, parts.query, parts.fragment))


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


class RunTracker:
    """Owns one MLflow run. Use as a context manager: the run ends FINISHED on success,
    FAILED on an exception, KILLED on Ctrl-C."""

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
    ):
        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)
        self.experiment_id = self._experiment_id(experiment)
        run = self.client.create_run(
            self.experiment_id,
            run_name=run_name,
            tags={**hardware_tags(), **provenance_tags(), "lle_service.version": __version__,
                  "mlflow.runName": run_name, **tags},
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
    def attach(cls, *, uri: str, run_id: str, retry_budget_s: float = 600.0,
               max_queued_rows: int = 1000) -> "RunTracker":
        """Re-open an existing run (a restored sweep trial continues its own run): marks
        it RUNNING again and logs into it; nothing is created. If this attempt's code or
        versions differ from the run's provenance tags, the run is tagged
        ``provenance.restored_with`` (the report flags it as a mix)."""
        self = cls.__new__(cls)
        self.uri = uri
        self.client = MlflowClient(tracking_uri=uri)
        run = self.client.get_run(run_id)
        self.run_id = run.info.run_id
        self.experiment_id = run.info.experiment_id
        if run.info.status != "RUNNING":
            self.client.update_run(run_id, status="RUNNING")
        changed = restored_with(dict(run.data.tags), provenance_tags())
        if changed:
            previous = run.data.tags.get(TAG_RESTORED_WITH)
            self.client.set_tag(run_id, TAG_RESTORED_WITH,
                                f"{previous}; {changed}"[:5000] if previous else changed)
        self.queue = MetricQueue(self.client, self.run_id, budget_s=retry_budget_s,
                                 max_rows=max_queued_rows)
        return self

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
            if issubclass(exc_type, KeyboardInterrupt):
                self.set_status("KILLED")
            else:
                self.queue.flush()
                self.client.set_tag(self.run_id, "error", f"{exc_type.__name__}: {exc}"[:5000])
                self.set_status("FAILED")
        except TrackingUnavailable:
            self.queue.close()  # the original error propagates; the server is gone too


#: The experiment tag MLflow's UI shows as the experiment's description.
DESCRIPTION_TAG = "mlflow.note.content"


def ensure_experiment(client: MlflowClient, name: str, description: str | None = None) -> str:
    """The id of MLflow experiment ``name``, created if missing, with ``description`` as its
    description if it has none yet. With a local SQLite store its artifacts go to
    ./mlartifacts of the working directory (not ./mlruns)."""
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
    if description and not existing.tags.get(DESCRIPTION_TAG):
        client.set_experiment_tag(existing.experiment_id, DESCRIPTION_TAG, description)
    return existing.experiment_id


def log_artifacts_to_run(
    run_id: str, local_dir: str | Path, artifact_path: str, *, cli_uri: str | None = None,
    stored_uri: str | None = None,
) -> str:
    """Add files to an existing run (analysis outputs); returns the URI used."""
    uri = resolve_tracking_uri(cli_uri, stored_uri)
    MlflowClient(tracking_uri=uri).log_artifacts(run_id, str(local_dir), artifact_path)
    return redact_uri(uri)
