"""RunTracker's metric queue against a real `mlflow server` that goes down and comes back:
logging never raises or waits while the server is away within the retry budget,
every row arrives once and in order when it is back, and past the budget the next log call
fails with one line naming the rows that were not logged."""

from __future__ import annotations

import time

import pytest
from mlflow.tracking import MlflowClient

from lle_service.tracking import RunTracker, TrackingUnavailable

pytestmark = pytest.mark.integration


def tracker(uri: str, budget_s: float) -> RunTracker:
    return RunTracker(uri=uri, experiment="test-queue", run_name="queue", params={"a": 1},
                      tags={}, resolved_yaml="a: 1\n", retry_budget_s=budget_s,
                      max_queued_rows=100)


@pytest.fixture()
def server(restartable_mlflow):
    """The module's server, running: a test that needs it no more leaves it down (a start
    is ~10 s of CPU)."""
    if restartable_mlflow.proc is None:
        restartable_mlflow.start()
    return restartable_mlflow


def test_rows_logged_while_the_server_is_down_arrive_once_it_is_back(server):
    run = tracker(server.uri, budget_s=300)
    for step in (100, 200):
        run.log_metrics({"env_steps": step, "loss": step / 10}, step=step)
    run.flush()
    server.stop()
    for step in (300, 400, 500):  # queued: the call returns, nothing is lost
        run.log_metrics({"env_steps": step, "loss": step / 10}, step=step)
    assert len(run.queue) == 3
    time.sleep(2)  # the sender retries meanwhile
    assert run.queue.failed_requests >= 1 and "log-batch" in run.queue.last_error
    server.start()
    run.set_status("FINISHED")  # waits for the queue first
    client = MlflowClient(tracking_uri=server.uri)
    history = client.get_metric_history(run.run_id, "env_steps")
    assert sorted(m.step for m in history) == [100, 200, 300, 400, 500]  # each once
    assert [m.value for m in sorted(client.get_metric_history(run.run_id, "loss"),
                                    key=lambda m: m.step)] == [10, 20, 30, 40, 50]
    assert client.get_run(run.run_id).info.status == "FINISHED"


def test_past_the_retry_budget_the_run_fails_with_one_line(server):
    run = tracker(server.uri, budget_s=3)
    run.log_metrics({"env_steps": 100}, step=100)
    run.flush()
    server.stop()
    run.log_metrics({"env_steps": 200}, step=200)
    run.log_metrics({"env_steps": 300}, step=300)
    time.sleep(4)
    with pytest.raises(TrackingUnavailable) as err:
        run.log_metrics({"env_steps": 400}, step=400)
    message = str(err.value)
    assert "\n" not in message
    assert message.startswith(f"MLflow tracking server {server.uri} unreachable for ")
    assert "(tracking.retry_budget_s=3)" in message
    assert f"2 metric row(s) of run {run.run_id} at env steps 200..300 were not logged" \
        in message
    server.start()  # what reached the server before the outage is there, nothing else
    client = MlflowClient(tracking_uri=server.uri)
    assert [m.step for m in client.get_metric_history(run.run_id, "env_steps")] == [100]


def test_a_full_queue_fails_the_same_way(server):
    run = RunTracker(uri=server.uri, experiment="test-queue", run_name="full", params={},
                     tags={}, resolved_yaml="", retry_budget_s=300, max_queued_rows=2)
    server.stop()  # left down: the `server` fixture starts it for a test that needs it
    run.log_metrics({"x": 1}, step=1)
    run.log_metrics({"x": 2}, step=2)
    with pytest.raises(TrackingUnavailable, match=r"behind by 3 rows "
                       r"\(tracking.max_queued_rows=2\).* at env steps 1..3 were not "
                       r"logged"):
        run.log_metrics({"x": 3}, step=3)
    run.queue.close()  # its sender stops retrying the server that stays down
