"""SIGINT / SIGTERM / SIGKILL of `train` and `sweep`, on the real command
line in its own process: a clean stop with a checkpoint, the MLflow run KILLED, exit 130 /
143 with one line, no traceback, no native stack dump, no Ray process left; a SIGINT that
was ignored at start (nohup, `cmd &`) stays ignored; after SIGKILL the next `train` marks the
dead run FAILED through its heartbeat and process identity.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from mlflow.tracking import MlflowClient

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
#: How long a raylet waits for its agents (Python processes) to come up; Ray's defaults
#: (15-30 s) are too short on a loaded 2-core machine (as in tests/conftest.py).
RAY_PATIENCE = {"RAY_agent_register_timeout_ms": "180000", "RAY_raylet_start_wait_time_s": "180"}
NATIVE_DUMP_MARKS = ("Traceback", "*** SIG", "Fatal Python error", "Stack trace",
                     "StackTrace", "core dumped")

EXPERIMENT = {
    "env": "Pendulum-v1", "method": "sac", "seed": 0,
    "protocol": {"preset": "default", "learning_starts": 100, "batch_size": 16},
    "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
            "critic_hidden": [16]},
    "stop": {"env_steps": 1_000_000},  # never reached: the signal ends the run
    "eval": {"interval_env_steps": 0, "episodes": 1},
    "tracking": {"experiment": "signals", "log_every_env_steps": 100},
}


class Command:
    """A `python -m lle_service.cli ...` process in its own session, its output collected
    by a thread (so reading never blocks the test)."""

    def __init__(self, argv: list[str], cwd: Path, *, ignore_sigint: bool = False):
        def preexec() -> None:
            # SIG_IGN is what a non-interactive shell's `cmd &` gives a command; otherwise
            # the default, whatever pytest itself inherited (a suite started with `&` has
            # SIGINT ignored, and the command would rightly keep ignoring it).
            signal.signal(signal.SIGINT, signal.SIG_IGN if ignore_sigint else signal.SIG_DFL)

        env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS",
                                                                "MLFLOW_TRACKING_URI")}
        env.update(PYTHONPATH=str(REPO), PYTHONUNBUFFERED="1", **RAY_PATIENCE)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "lle_service.cli", *argv], cwd=cwd, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=preexec,
            start_new_session=True)
        self.out: list[str] = []
        self.err: list[str] = []
        self._threads = [threading.Thread(target=self._read, args=(s, lines), daemon=True)
                         for s, lines in ((self.proc.stdout, self.out),
                                          (self.proc.stderr, self.err))]
        for thread in self._threads:
            thread.start()

    @staticmethod
    def _read(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line.rstrip("\n"))

    def wait_for(self, text: str, timeout_s: float = 400, after: int = 0) -> int:
        """Index of the first stdout line (from ``after``) containing ``text``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for i, line in enumerate(self.out[after:], start=after):
                if text in line:
                    return i
            assert self.proc.poll() is None, self.output()
            time.sleep(0.2)
        raise AssertionError(f"no {text!r} within {timeout_s} s:\n{self.output()}")

    def descendants(self) -> list:
        import ray  # noqa: F401 - puts Ray's vendored psutil on sys.path
        import psutil

        return psutil.Process(self.proc.pid).children(recursive=True)

    def finish(self, timeout_s: float = 300) -> int:
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)  # its session: no Ray left behind
            self.proc.wait(timeout=60)
            raise AssertionError(f"still running {timeout_s} s after the signal:\n"
                                 f"{self.output()}") from None
        for thread in self._threads:
            thread.join(timeout=10)
        return code

    def output(self) -> str:
        return "\n".join(self.out + ["--- stderr ---"] + self.err)[-6000:]


def write_experiment(tmp: Path, **changes) -> Path:
    data = json.loads(json.dumps(EXPERIMENT))
    for key, value in changes.items():
        data[key] = {**data[key], **value} if isinstance(value, dict) else value
    path = tmp / "experiment.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def assert_all_gone(processes: list, timeout_s: float = 60) -> None:
    import psutil

    deadline = time.monotonic() + timeout_s
    while True:
        alive = [p for p in processes
                 if p.is_running() and p.status() != psutil.STATUS_ZOMBIE]
        if not alive or time.monotonic() > deadline:
            break
        time.sleep(1)
    assert alive == [], f"left running: {[(p.pid, p.name()) for p in alive]}"


def assert_one_clean_line(cmd: Command, command: str, signame: str, since: int) -> str:
    """No traceback or native dump anywhere; after the signal (stderr lines from ``since``),
    exactly one line: ours."""
    text = "\n".join(cmd.out + cmd.err)
    for mark in NATIVE_DUMP_MARKS:
        assert mark not in text, cmd.output()
    after = cmd.err[since:]
    assert len(after) == 1, cmd.output()
    assert after[0].startswith(f"{command} interrupted by {signame}"), cmd.output()
    return after[0]


def stop_train(cmd: Command, uri: str, first: int, then: int | None, code: int):
    """Stop the training `train` ``cmd`` once it logged 300 env steps: ``first``, and (when
    ``then`` is given: ``first`` was ignored) ``then`` after two more iterations. Checks the
    clean stop: exit ``code``, one line, no process of it left, the run it names KILLED, and
    the stop checkpoint (loadable, RLlib's files in it) at the run's last logged step.
    Returns the run."""
    from lle_service.checkpoints import load_checkpoint

    seen = cmd.wait_for("env steps 300/")
    processes = cmd.descendants()
    assert any(p.name() == "raylet" for p in processes)
    since = len(cmd.err)
    cmd.proc.send_signal(first)
    if then is not None:
        # Ignored: training goes on (two more iterations), then ``then`` stops it.
        cmd.wait_for("env steps", after=seen + 2)
        cmd.proc.send_signal(then)
    assert cmd.finish() == code, cmd.output()
    line = assert_one_clean_line(cmd, "train", signal.Signals(then or first).name, since)
    assert_all_gone(processes)

    client = MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("signals").experiment_id])
    (run,) = [r for r in runs if r.info.status == "KILLED"]
    assert f"MLflow run {run.info.run_id} marked KILLED" in line
    checkpoint = line.split("checkpoint ", 1)[1].split(";", 1)[0]
    module, _, meta = load_checkpoint(checkpoint)
    assert meta["run_id"] == run.info.run_id
    assert (Path(checkpoint) / "rllib_checkpoint.json").is_file()  # RLlib's, for restores
    steps = int(line.split(" at ", 1)[1].split(" env steps", 1)[0].replace(",", ""))
    logged = client.get_metric_history(run.info.run_id, "env_steps")
    assert steps >= 300 and max(m.step for m in logged) == steps
    return run


# Three cases in two `train` processes (~40 s each): SIGTERM stops the run that first proves
# an ignored SIGINT stays ignored (SIGINT and SIGTERM share one handler:
# lle_service/orchestration/signals.py), and a SIGINT that is not ignored stops the second
# `train` of the SIGKILL test below.
def test_train_ignoring_sigint_stops_cleanly_on_sigterm(tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cmd = Command(["train", str(write_experiment(tmp_path)), "--tracking-uri", uri],
                  tmp_path, ignore_sigint=True)
    stop_train(cmd, uri, signal.SIGINT, signal.SIGTERM, 143)
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.get_experiment_by_name("signals").experiment_id
    assert len(client.search_runs([experiment_id])) == 1


def test_sigkill_leaves_a_run_the_next_train_marks_failed(tmp_path):
    """The next `train` marks the SIGKILLed run FAILED when it starts, then trains on: it is
    also the case of a SIGINT (not ignored), which stops it cleanly with exit 130."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    experiment = write_experiment(tmp_path)
    cmd = Command(["train", str(experiment), "--tracking-uri", uri], tmp_path)
    cmd.wait_for("env steps 200/")
    pid = cmd.proc.pid
    cmd.proc.send_signal(signal.SIGKILL)
    assert cmd.finish() == -signal.SIGKILL
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.get_experiment_by_name("signals").experiment_id
    (killed,) = client.search_runs([experiment_id])
    assert killed.info.status == "RUNNING"  # what SIGKILL leaves: nothing could run
    process = json.loads(killed.data.tags["lle_service.process"])
    assert process["pid"] == pid and process["role"] == "train"

    again = Command(["train", str(experiment), "--tracking-uri", uri], tmp_path)
    stopped = stop_train(again, uri, signal.SIGINT, None, 130)
    marked = [ln for ln in again.out if ln.startswith("marked MLflow run")]
    assert len(marked) == 1 and killed.info.run_id in marked[0], again.output()
    assert f"its process (pid {pid} " in marked[0] and "is gone" in marked[0]
    runs = {r.info.run_id: r for r in client.search_runs([experiment_id])}
    assert runs[killed.info.run_id].info.status == "FAILED"
    assert "is gone" in runs[killed.info.run_id].data.tags["error"]
    assert sorted(runs) == sorted([killed.info.run_id, stopped.info.run_id])


@pytest.mark.parametrize("seeds_per_trial", [1, 2])
def test_sweep_stops_cleanly_with_a_checkpoint_and_resumes_from_it(tmp_path, seeds_per_trial):
    """SIGINT ignored, then SIGTERM to `sweep`: the running trial checkpoints its current
    state (periodic checkpoints are off: every 1,000 iterations), its run ends KILLED, exit
    143 with one line; `--resume` continues that trial from the stop checkpoint to the end
    in the same MLflow run. Batched (two seeds in the trial): both seeds' runs alike."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    base = {k: v for k, v in EXPERIMENT.items() if k not in ("seed", "tracking")}
    # Long enough that the trial is still training when SIGTERM comes (~4.5 s after the
    # third row): at 1,000 steps a run at 195 steps/s had finished first (0 runs KILLED).
    steps_total = 2_500
    base["stop"] = {"env_steps": steps_total}
    base["tracking"] = {"log_every_env_steps": 100}
    seeds = list(range(seeds_per_trial))
    sweep = {"name": "signal-sweep", "base": base, "grid": {"seed": seeds},
             "seeds_per_trial": seeds_per_trial,
             "checkpoint": {"every_iterations": 1000}, "max_concurrent_trials": 1}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    storage = tmp_path / "storage"
    argv = ["sweep", str(path), "--tracking-uri", uri, "--storage", str(storage)]

    cmd = Command(argv, tmp_path, ignore_sigint=True)
    cmd.wait_for("sweep signal-sweep-")
    client = MlflowClient(tracking_uri=uri)
    deadline = time.monotonic() + 400
    while True:  # the trial trains: its run has logged a few iterations
        experiment = client.get_experiment_by_name("signal-sweep")
        runs = client.search_runs([experiment.experiment_id]) if experiment else []
        if runs and len(client.get_metric_history(runs[0].info.run_id, "env_steps")) >= 3:
            break
        assert time.monotonic() < deadline and cmd.proc.poll() is None, cmd.output()
        time.sleep(1)
    processes = cmd.descendants()
    cmd.proc.send_signal(signal.SIGINT)  # ignored
    time.sleep(3)
    assert cmd.proc.poll() is None
    since = len(cmd.err)
    cmd.proc.send_signal(signal.SIGTERM)
    assert cmd.finish() == 143, cmd.output()
    line = assert_one_clean_line(cmd, "sweep", "SIGTERM", since)
    assert line.startswith("sweep interrupted by SIGTERM after 1 running trial(s) saved a "
                           f"checkpoint; {len(seeds)} MLflow run(s) marked KILLED"), cmd.output()
    assert f"lle-service sweep {path} --resume" in line
    assert_all_gone(processes)
    runs = client.search_runs([experiment.experiment_id])
    assert sorted(r.data.tags["seed"] for r in runs) == [str(s) for s in seeds]
    stopped = set()
    for run in runs:
        assert run.info.status == "KILLED" and run.data.tags["lle_service.stopped_by"] == "SIGTERM"
        stopped.add(max(m.step for m in client.get_metric_history(run.info.run_id, "env_steps")))
    (stopped_at,) = stopped  # a batch's seeds stop together
    states = [json.loads(p.read_text()) for p in storage.rglob("trial_state.json")]
    if seeds_per_trial == 1:
        assert [s["loop"]["steps"] for s in states] == [stopped_at]  # the stop checkpoint only
    else:
        assert [[loop["steps"] for loop in s["loops"]] for s in states] == [[stopped_at] * 2]
    assert len(list(storage.rglob("module_state.pt"))) == len(seeds)

    resumed = Command([*argv, "--resume"], tmp_path)
    assert resumed.finish(timeout_s=900) == 0, resumed.output()
    runs = client.search_runs([experiment.experiment_id])
    assert len(runs) == len(seeds)  # continued in the same runs
    for run in runs:
        assert run.info.status == "FINISHED"
        history = client.get_metric_history(run.info.run_id, "env_steps")
        steps = [m.step for m in history]
        assert steps == sorted(set(steps)) and steps[-1] >= steps_total  # one series
        assert run.data.tags["tune.restored_from_env_steps"] == str(stopped_at)
