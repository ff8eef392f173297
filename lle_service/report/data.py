"""What ``lle-service report`` reads from MLflow: the training runs of an experiment or a
sweep, their metric histories and their checkpoints, and where the report run goes (its own
experiment ``<name>-reports``)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from mlflow.entities import Run, ViewType
from mlflow.tracking import MlflowClient

from lle_service.report.stats import Series, series_from_points
from lle_service.tracking import RunsView, ensure_experiment

#: Tag that marks a report run (never read back as a training run).
REPORT_TAG = "lle_service.report"
#: What a report run was made of (``RunSource.describe``).
SOURCE_TAG = "lle_service.report.source"
#: The runs table of ``<name>-reports`` in MLflow's UI (``tracking.ensure_experiment``):
#: a report run has no method, seed or metric; what tells two apart is what they were
#: made of.
REPORT_VIEW = RunsView("lle-service reports", (("tags", SOURCE_TAG, 320),))
#: Tags a training run must carry to be placed in the report.
REQUIRED_TAGS = ("env", "method", "seed")
THROUGHPUT_METRICS = ("perf/env_steps_per_s", "perf/updates_per_s")
HARDWARE_TAGS = ("hardware.cpu", "hardware.gpu", "hardware.cpu_count")
CHECKPOINT_ARTIFACT = "checkpoint"


class ReportError(RuntimeError):
    """A report cannot be made (no such experiment, no runs, ...)."""


@dataclass
class RunRecord:
    """One training run as the report sees it."""

    run_id: str
    name: str
    status: str
    experiment_id: str
    tags: dict[str, str]
    params: dict[str, str]
    latest_metrics: dict[str, float]
    history: dict[str, Series] = field(default_factory=dict)

    @property
    def env(self) -> str:
        return self.tags["env"]

    @property
    def method(self) -> str:
        return self.tags["method"]

    @property
    def seed(self) -> int:
        return int(self.tags["seed"])

    def hardware(self, tag: str) -> str:
        return self.tags.get(tag, "unknown")


@dataclass(frozen=True)
class RunSource:
    """Which runs a report covers: an experiment by name, or a sweep by its id."""

    experiment: str | None = None
    sweep_id: str | None = None

    def describe(self) -> str:
        return f"experiment '{self.experiment}'" if self.experiment else f"sweep '{self.sweep_id}'"


def _record(run: Run) -> RunRecord:
    return RunRecord(
        run_id=run.info.run_id,
        name=run.info.run_name or run.info.run_id,
        status=run.info.status,
        experiment_id=run.info.experiment_id,
        tags=dict(run.data.tags),
        params=dict(run.data.params),
        latest_metrics=dict(run.data.metrics),
    )


def _search_all(client: MlflowClient, experiment_ids: list[str], filter_string: str) -> list[Run]:
    runs: list[Run] = []
    token = None
    while True:
        page = client.search_runs(experiment_ids, filter_string=filter_string,
                                  run_view_type=ViewType.ACTIVE_ONLY, max_results=1000,
                                  order_by=["attributes.start_time ASC"], page_token=token)
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def _experiment_ids(client: MlflowClient, source: RunSource, uri: str) -> list[str]:
    if source.experiment is None:
        return [e.experiment_id for e in client.search_experiments(view_type=ViewType.ACTIVE_ONLY)]
    experiment = client.get_experiment_by_name(source.experiment)
    if experiment is None:
        raise ReportError(f"no experiment named '{source.experiment}' at {uri}")
    return [experiment.experiment_id]


def _filter_string(source: RunSource) -> str:
    if source.sweep_id is None:
        return ""
    if "'" in source.sweep_id:
        raise ReportError(f"sweep id {source.sweep_id!r} must not contain a quote")
    return f"tags.sweep_id = '{source.sweep_id}'"


def find_runs(client: MlflowClient, source: RunSource, uri: str) -> list[RunRecord]:
    """Every training run (not report runs) of the source, oldest first; ReportError if none.
    ``uri`` (redacted) names the tracking server in error messages."""
    runs = _search_all(client, _experiment_ids(client, source, uri), _filter_string(source))
    records = [_record(run) for run in runs if REPORT_TAG not in run.data.tags]
    if not records:
        raise ReportError(f"{source.describe()} has no runs at {uri}")
    return records


#: A run its sweep's scheduler stopped: KILLED with this tag (``orchestration.sweep.
#: mlflow_status``), never a completed run.
END_REASON_TAG = "lle_service.end_reason"
EARLY_STOPPED = "early_stopped"


def early_stopped(record: RunRecord) -> bool:
    return record.tags.get(END_REASON_TAG) == EARLY_STOPPED


def exclusion_reason(record: RunRecord, metric: str) -> str | None:
    """Why a run is left out of every average (None: it is included)."""
    if early_stopped(record):
        by = record.tags.get("lle_service.early_stopped_by", "its scheduler")
        at = record.tags.get("lle_service.stopped_at_env_steps", "?")
        return f"early stopped by {by} at {at} env steps (not a completed run)"
    if record.status != "FINISHED":
        return f"status {record.status}"
    missing = [tag for tag in REQUIRED_TAGS if tag not in record.tags]
    if missing:
        return f"missing tag(s) {', '.join(missing)}"
    if not record.tags["seed"].isdigit():
        return f"seed tag {record.tags['seed']!r} is not an integer"
    if metric not in record.latest_metrics:
        return f"no {metric} logged"
    return update_count_mismatch(record)


def expected_updates(params: dict[str, str], env_steps: int) -> int | None:
    """The SAC updates a run of these params makes by ``env_steps``: after the
    ``learning_starts`` warm-up, ``gradient_steps`` per ``train_every`` env steps (the
    protocol's cycles, docs/design.md §5); None where that is not exact (several envs per
    sampling call overshoot a cycle) or the params are missing."""
    try:
        starts = int(params["protocol.learning_starts"])
        every = int(params["protocol.train_every"])
        steps = int(params["protocol.gradient_steps"])
        if params.get("sac.num_env_runners", "0") != "0" or params.get(
                "sac.num_envs_per_env_runner", "1") != "1":
            return None
    except (KeyError, ValueError):
        return None
    return max(0, (env_steps - starts) // every) * steps


def update_count_mismatch(record: RunRecord) -> str | None:
    """Why a run's update count is not its protocol's at its last logged env steps (a
    restore that counted its buffer refill as env steps, as the service did before the
    refill stopped counting), or None: such a run trained less than its peers at the same
    env steps and is not averaged with them."""
    updates, env_steps = record.latest_metrics.get("updates"), record.latest_metrics.get(
        "env_steps")
    if updates is None or env_steps is None:
        return None
    expected = expected_updates(record.params, int(env_steps))
    if expected is None or int(updates) == expected:
        return None
    return (f"{int(updates):,} SAC updates at {int(env_steps):,} env steps where its protocol "
            f"makes {expected:,} ({int(updates) - expected:+,}; restored "
            f"{record.tags.get('tune.num_restores', '0')} time(s))")


def load_history(client: MlflowClient, record: RunRecord, metrics: tuple[str, ...]) -> None:
    """Fill ``record.history`` with the metrics (of those) that the run logged."""
    for key in metrics:
        if key in record.latest_metrics:
            points = sorted(client.get_metric_history(record.run_id, key),
                            key=lambda m: (m.timestamp, m.step))
            record.history[key] = series_from_points([(m.step, m.value) for m in points])


def has_checkpoint(client: MlflowClient, record: RunRecord) -> bool:
    return any(a.path == CHECKPOINT_ARTIFACT and a.is_dir
               for a in client.list_artifacts(record.run_id))


def download_checkpoint(client: MlflowClient, record: RunRecord, into: Path) -> Path:
    """The analysis files of the run's ``checkpoint/`` artifact (``lle_service.json`` and
    the weights-only ``module_state.pt``: ``lle_service.checkpoints``), downloaded into a
    folder under ``into``. RLlib's pickles in the artifact are not even downloaded."""
    from lle_service.checkpoints import METADATA_FILE, WEIGHTS_FILE

    folder = into / record.run_id / CHECKPOINT_ARTIFACT
    folder.mkdir(parents=True, exist_ok=True)
    for name in (METADATA_FILE, WEIGHTS_FILE):
        try:
            # Artifact stores differ in where a single file lands (dst/name or
            # dst/checkpoint/name); the returned path says.
            local = Path(client.download_artifacts(
                record.run_id, f"{CHECKPOINT_ARTIFACT}/{name}", str(folder)))
        except Exception as err:  # noqa: BLE001 - MLflow raises several types for a missing file
            if name == METADATA_FILE:
                raise OSError(f"run {record.run_id}: cannot download "
                              f"{CHECKPOINT_ARTIFACT}/{name}: {str(err).splitlines()[0]}") from None
            continue
        if local != folder / name:
            local.replace(folder / name)
    return folder


#: Report runs go to the experiment ``<name>-reports`` of the experiment they describe, so that
#: the trials' own experiment lists only trials (a search of it never mixes report runs
#: with trials).
REPORTS_SUFFIX = "-reports"


def reports_experiment_id(client: MlflowClient, records: list[RunRecord]) -> str:
    """The id of ``<name>-reports`` (created if missing), ``<name>`` the experiment holding
    most of the runs (a sweep's own experiment)."""
    counts: dict[str, int] = {}
    for record in records:
        counts[record.experiment_id] = counts.get(record.experiment_id, 0) + 1
    source = client.get_experiment(max(counts, key=lambda key: counts[key]))
    return ensure_experiment(
        client, source.name + REPORTS_SUFFIX,
        f"lle-service report runs of the experiment '{source.name}' (one run per report).",
        view=REPORT_VIEW)


def log_report_run(
    client: MlflowClient, experiment_id: str, out_dir: Path, source: RunSource
) -> str:
    """A new FINISHED run in ``experiment_id`` (:func:`reports_experiment_id`), tagged
    ``lle_service.report=1``, with the report folder as its artifacts under ``report/``;
    returns its id."""
    name = f"report-{time.strftime('%Y%m%d-%H%M%S')}"
    tags = {REPORT_TAG: "1", "mlflow.runName": name,
            SOURCE_TAG: source.describe()}
    run = client.create_run(experiment_id, run_name=name, tags=tags)
    try:
        client.log_artifacts(run.info.run_id, str(out_dir), "report")
    except BaseException:
        client.set_terminated(run.info.run_id, status="FAILED")
        raise
    client.set_terminated(run.info.run_id, status="FINISHED")
    return run.info.run_id
