"""What a researcher sees first, in a real headless browser: MLflow's UI opening the
service's experiments, and a report page at a laptop's width (1,400 px).

    python benchmarks/ui_screenshots.py [--db mlflow.db] [--out /tmp/lle-ui-screenshots]

Needs Chromium (Debian: ``apt-get install chromium``), so it is not part of ``make test``.
Without ``--db`` it makes a small store with the service's own tracking code
(``tracking.RunTracker``, the params and tags ``lle-service train`` gives a run): two envs
(Pendulum-v1, which has fixed references, and InvertedPendulum-v5, which has none), sac and
sac_lle with 5 seeds, concat with 2 (a small n), synthetic metric values (the UI and the
report read them as they would a trained run's). With ``--db`` it works on a copy of that
store (a real sweep's ``mlflow.db``; the original is never written), and the service reuses
each experiment as ``train`` and ``sweep`` do (``tracking.ensure_experiment``, which adds
what MLflow's UI needs to an experiment made before it did).

Then: ``mlflow server`` on 127.0.0.1 over the store, ``lle-service report`` of the first
trial experiment (logged, so its ``-reports`` experiment exists), and Chromium, headless,
1,400 x 900, writes into ``--out``:

    mlflow_default.png   the experiment page as the UI opens it from its experiment list
    mlflow_runs.png      the link ``train`` / ``sweep`` print (``tracking.runs_table_url``)
    mlflow_reports.png   the same link for the ``-reports`` experiment
    report_top.png       the report page's first screen
    report_full.png      the whole report page, 1,400 px wide

and checks, one line each (exit status 1 if one fails): the link opens the runs table
with the method, seed, env-steps and evaluation-return columns; the report page opens
with its summary (above the provenance), and neither at 1,400 nor at 1,024 px is it wider
than the window (``document.scrollWidth`` against the viewport, measured in the page).
"""

from __future__ import annotations

import argparse
import html
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
WINDOW = (1400, 900)
#: Virtual time Chromium gives a page before it is captured: MLflow's UI is a JS app that
#: renders after several API calls.
BUDGET_MS = 20_000
EXPERIMENT = "ui-demo"
SEEDS = {"sac": range(5), "sac_lle": range(5), "concat": range(2)}
ENVS = ("Pendulum-v1", "InvertedPendulum-v5")
#: The columns the runs table must show (their header text).
COLUMNS = ("method", "seed", "env_steps", "eval/episode_return_mean")
#: Added to a copy of the report page: what the page measures of itself once loaded.
MEASURE = """<script>
window.addEventListener("load", () => {
  const root = document.documentElement, top = id => {
    const e = document.getElementById(id); return e ? e.getBoundingClientRect().top : null; };
  const out = document.createElement("pre");
  out.id = "lle-measure";
  out.textContent = JSON.stringify({scrollWidth: root.scrollWidth,
    clientWidth: root.clientWidth, scrollHeight: root.scrollHeight,
    summary: top("summary"), provenance: top("provenance")});
  document.body.appendChild(out);
});
</script>"""


def chromium(binary: str, url: str, *, screenshot: Path | None = None,
             size: tuple[int, int] = WINDOW, budget_ms: int = BUDGET_MS) -> str:
    """Load ``url`` in a fresh headless Chromium; its DOM after ``budget_ms`` of virtual
    time (``--dump-dom``), or '' when taking a screenshot instead."""
    with tempfile.TemporaryDirectory(prefix="lle-chromium-") as profile:
        argv = [binary, "--headless", "--no-sandbox", "--disable-gpu",
                "--hide-scrollbars", f"--user-data-dir={profile}",
                f"--window-size={size[0]},{size[1]}", f"--virtual-time-budget={budget_ms}"]
        argv += [f"--screenshot={screenshot}"] if screenshot else ["--dump-dom"]
        done = subprocess.run([*argv, url], capture_output=True, text=True, timeout=180)
    if done.returncode != 0:
        raise SystemExit(f"chromium failed on {url}:\n{done.stderr[-2000:]}")
    return "" if screenshot else done.stdout


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(db: Path, artifacts: Path, log: Path) -> tuple[subprocess.Popen, str]:
    """``mlflow server`` over ``db`` on a free port of 127.0.0.1, once it answers."""
    port = free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}  # no GenAI workers
    with log.open("w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port",
             str(port), "--backend-store-uri", f"sqlite:///{db}", "--artifacts-destination",
             str(artifacts), "--workers", "1"],
            stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{uri}/health", timeout=2):
                return proc, uri
        except OSError:
            if proc.poll() is not None:
                break
            time.sleep(0.5)
    stop_server(proc)
    raise SystemExit(f"mlflow server did not start:\n{log.read_text()[-3000:]}")


def stop_server(proc: subprocess.Popen) -> None:
    """SIGTERM to the server's own process group (it was started in a new session)."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=30)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def eval_return(env: str, method: str, seed: int, step: int) -> float:
    """Made-up learning curves: sac_lle a little ahead, seeds spread, concat unsteady."""
    gain = {"sac": 1.0, "sac_lle": 1.15, "concat": 0.9}[method]
    progress = gain * step / 14_000 + 0.05 * ((seed * 7) % 5 - 2)
    if env == "Pendulum-v1":
        return -1400 + 1200 * min(progress, 1.0)
    return 1000 * min(max(progress, 0.0), 1.0) * (0.8 if method == "concat" else 1.0)


def make_store(uri: str) -> None:
    """The demo experiment's runs, logged by the service's own tracking code."""
    from lle_service.config import Experiment
    from lle_service.orchestration.training import run_params, run_tags
    from lle_service.tracking import RunTracker

    for env in ENVS:
        for method, seeds in SEEDS.items():
            for seed in seeds:
                experiment = Experiment.model_validate({
                    "env": env, "method": method, "seed": seed, "stop": {"env_steps": 10_000},
                    "tracking": {"experiment": EXPERIMENT}})
                with RunTracker(uri=uri, experiment=EXPERIMENT, run_name=experiment.run_name,
                                params=run_params(experiment), tags=run_tags(experiment, uri),
                                resolved_yaml=experiment.resolved_yaml()) as tracker:
                    for step in range(1000, 10_001, 1000):
                        row = {"env_steps": step, "perf/env_steps_per_s": 150.0 + seed,
                               "perf/updates_per_s": 140.0 + seed,
                               "train/episode_return_mean":
                                   eval_return(env, method, seed, step) * 0.9}
                        if step % 2000 == 0:
                            row["eval/episode_return_mean"] = eval_return(env, method, seed,
                                                                          step)
                        tracker.log_metrics(row, step=step)
                    tracker.set_tags({"final_env_steps": "10000"})


def trial_experiments(client) -> list:
    """The store's experiments of training runs (not Default, not ``-reports``)."""
    from lle_service.report.data import REPORTS_SUFFIX

    return [e for e in client.search_experiments()
            if e.name != "Default" and not e.name.endswith(REPORTS_SUFFIX)
            and client.search_runs([e.experiment_id], max_results=1)]


def measure(binary: str, page: Path, width: int) -> dict:
    """What the report page measures of itself at ``width`` (a copy beside it, so its
    figures load by the same relative paths)."""
    probe = page.with_name("_measure.html")
    probe.write_text(page.read_text().replace("</body>", MEASURE + "</body>"))
    try:
        dom = chromium(binary, probe.as_uri(), size=(width, WINDOW[1]), budget_ms=5000)
    finally:
        probe.unlink()
    found = re.search(r'<pre id="lle-measure">(.*?)</pre>', dom, re.S)
    if not found:
        raise SystemExit(f"the report page did not measure itself at {width} px")
    return json.loads(html.unescape(found.group(1)))


def header_texts(dom: str) -> set[str]:
    """The text of every element that holds nothing but text (column headers among them)."""
    return {html.unescape(t).strip() for t in re.findall(r">([^<>]+)<", dom)}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--db", type=Path, help="an mlflow.db (default: make a demo store)")
    parser.add_argument("--out", type=Path, default=Path("/tmp/lle-ui-screenshots"),
                        help="folder for the PNGs and the report (default: %(default)s)")
    parser.add_argument("--chromium", default=shutil.which("chromium") or "chromium",
                        help="the Chromium binary")
    args = parser.parse_args()
    from mlflow.tracking import MlflowClient

    from lle_service.report.data import REPORTS_SUFFIX
    from lle_service.tracking import ensure_experiment, runs_table_url

    args.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="lle-ui-"))
    db = work / "mlflow.db"
    if args.db:
        shutil.copyfile(args.db, db)
    proc, uri = start_server(db, work / "artifacts", work / "server.log")
    failures = 0

    def check(ok: bool, line: str) -> None:
        nonlocal failures
        failures += not ok
        print(("ok    " if ok else "FAIL  ") + line, flush=True)

    try:
        client = MlflowClient(tracking_uri=uri)
        if not args.db:
            make_store(uri)
        experiments = trial_experiments(client)
        if not experiments:
            raise SystemExit(f"{args.db}: no experiment with runs")
        for experiment in experiments:  # as `train` and `sweep` reuse an experiment
            ensure_experiment(client, experiment.name)
        trial = experiments[0]
        report = args.out / "report"
        shutil.rmtree(report, ignore_errors=True)
        done = subprocess.run(
            [sys.executable, "-m", "lle_service.cli", "report", "--experiment", trial.name,
             "--tracking-uri", uri, "--out", str(report), "--no-checkpoints",
             "--bootstrap-reps", "500", "--allow-mixed-provenance"],
            capture_output=True, text=True, cwd=work)
        if done.returncode != 0:
            raise SystemExit(f"lle-service report failed:\n{done.stderr[-3000:]}")
        reports = client.get_experiment_by_name(trial.name + REPORTS_SUFFIX)

        runs_url = runs_table_url(uri, trial.experiment_id)
        chromium(args.chromium, f"{uri}/#/experiments/{trial.experiment_id}",
                 screenshot=args.out / "mlflow_default.png")
        chromium(args.chromium, runs_url, screenshot=args.out / "mlflow_runs.png")
        chromium(args.chromium, runs_table_url(uri, reports.experiment_id),
                 screenshot=args.out / "mlflow_reports.png")
        default = header_texts(chromium(args.chromium,
                                        f"{uri}/#/experiments/{trial.experiment_id}"))
        print(f"info  without the link, MLflow opens experiment '{trial.name}' on "
              + ("its GenAI overview (\"Send your first trace\")"
                 if any(t.startswith("Send your first trace") for t in default)
                 else "a page without the GenAI overview"))
        shown = header_texts(chromium(args.chromium, runs_url))
        missing = [c for c in COLUMNS if c not in shown]
        check(not missing and "Run Name" in shown,
              f"{runs_url} opens the runs table with the columns {', '.join(COLUMNS)}"
              + (f" (missing: {', '.join(missing)})" if missing else ""))

        page = report / "index.html"
        chromium(args.chromium, page.as_uri(), screenshot=args.out / "report_top.png",
                 budget_ms=5000)
        for width in (WINDOW[0], 1024):
            got = measure(args.chromium, page, width)
            check(got["scrollWidth"] <= got["clientWidth"],
                  f"report page at {width} px: {got['scrollWidth']} px wide in a "
                  f"{got['clientWidth']}-px viewport (no horizontal scroll)")
            if width == WINDOW[0]:
                check(got["summary"] is not None and got["provenance"] is not None
                      and got["summary"] < got["provenance"] and got["summary"] < WINDOW[1],
                      f"report page opens with its summary (at {got['summary']} px; "
                      f"provenance at {got['provenance']} px)")
                height = min(int(got["scrollHeight"]), 16_000)
        chromium(args.chromium, page.as_uri(), screenshot=args.out / "report_full.png",
                 size=(WINDOW[0], height), budget_ms=5000)
    finally:
        stop_server(proc)
        shutil.rmtree(work, ignore_errors=True)
    print(f"screenshots in {args.out}: "
          + ", ".join(sorted(p.name for p in args.out.glob("*.png"))))
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
