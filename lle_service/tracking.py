"""MLflow tracking of one training run.

One MLflow run per training run: every resolved config value as a param (flattened,
keys sanitised to MLflow's allowed characters), metrics against env steps, the resolved
YAML and the final checkpoint as artifacts, tags for filtering (env, method, seed,
protocol, hardware) and the run's provenance (git commit, dirty flag, installed versions:
:mod:`lle_service.provenance`). Tracking URIs are logged with any credentials removed; tokens live
in MLflow's own environment variables (MLFLOW_TRACKING_TOKEN) and are never read here.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import re
import socket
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

    def _experiment_id(self, name: str) -> str:
        return ensure_experiment(self.client, name, description=(
            "Training runs of lle-service (one run per `lle-service train` or sweep trial); "
            "compare them with Group by -> method, or with `lle-service report`."))

    @classmethod
    def attach(cls, *, uri: str, run_id: str) -> "RunTracker":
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
        return self

    def max_logged_step(self, key: str = "env_steps") -> int:
        """The highest step of metric ``key`` in this run (-1 if none is logged)."""
        history = self.client.get_metric_history(self.run_id, key)
        return max((m.step for m in history), default=-1)

    def set_status(self, status: str) -> None:
        """End the run with ``status`` (FINISHED, FAILED, KILLED)."""
        self.client.set_terminated(self.run_id, status=status)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        rows = [
            Metric(sanitize_key(k), float(v), int(mlflow.utils.time.get_current_time_millis()), step)
            for k, v in metrics.items()
            if v is not None and math.isfinite(float(v))
        ]
        for i in range(0, len(rows), 1000):
            self.client.log_batch(self.run_id, metrics=rows[i : i + 1000])

    def set_tags(self, tags: dict[str, str]) -> None:
        self.client.log_batch(self.run_id, tags=[RunTag(k, str(v)) for k, v in tags.items()])

    def log_artifacts(self, local_dir: str | Path, artifact_path: str) -> None:
        self.client.log_artifacts(self.run_id, str(local_dir), artifact_path)

    def log_text(self, text: str, artifact_file: str) -> None:
        self.client.log_text(self.run_id, text, artifact_file)

    def __enter__(self) -> "RunTracker":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            status = "FINISHED"
        elif issubclass(exc_type, KeyboardInterrupt):
            status = "KILLED"
        else:
            status = "FAILED"
            self.client.set_tag(self.run_id, "error", f"{exc_type.__name__}: {exc}"[:5000])
        self.client.set_terminated(self.run_id, status=status)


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
