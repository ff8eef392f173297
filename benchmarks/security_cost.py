"""What the security defences cost, measured in one run (docs/security.md).

    python benchmarks/security_cost.py [--env Lift] [--method sac_lle] [--repeats 30]

Prints medians over ``--repeats`` for the paper-sized module of ``--env`` / ``--method``:

* the weights-only checkpoint file (the learner state -> tensors, ``torch.save``, SHA-256:
  what ``write_checkpoint_files`` adds to every checkpoint) in ms and bytes, against RLlib's
  own ``RLModule.save_to_path`` of the same module;
* loading it (``load_checkpoint``: JSON, hash, ``torch.load(weights_only=True)``, module
  built from the config) against RLlib's ``RLModule.from_checkpoint`` (which unpickles);
* the tracking server check (one authenticated GET) against a local HTTP server, the
  heartbeat (a clock check per iteration, one tag batch per ``HEARTBEAT_EVERY_S``) against a
  local SQLite MLflow store next to queueing the metrics row it accompanies, the sweep trials' stop-request check (one stat of the
  storage per iteration), and URI redaction.
"""

from __future__ import annotations

import argparse
import http.server
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Callable

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

os.environ.setdefault("RAY_DISABLE_USAGE_STATS", "1")


def median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000 * statistics.median(times)


class _FakeAlgo:
    """What ``module_state`` reads: ``learner_group.get_weights`` of a local learner is the
    module's state dict as numpy arrays (RLlib's ``TorchRLModule.get_state``)."""

    def __init__(self, module):
        self.learner_group = self
        self.module = module

    def get_weights(self, module_ids=None):
        from ray.rllib.core import DEFAULT_MODULE_ID

        return {DEFAULT_MODULE_ID: self.module.get_state()}


class _Ok(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802
        body = b'{"experiments": []}'
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="Lift")
    parser.add_argument("--method", default="sac_lle")
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()

    import torch
    from ray.rllib.core.rl_module.rl_module import RLModule

    from lle_service.checkpoints import WEIGHTS_FILE, build_module, load_checkpoint, \
        write_checkpoint_files
    from lle_service.config import Experiment
    from lle_service.orchestration.sweep.storage import stop_requested
    from lle_service.redaction import redact_uri
    from lle_service.tracking import HEARTBEAT_EVERY_S, RunTracker, check_tracking_server

    torch.set_num_threads(1)
    experiment = Experiment.model_validate({
        "env": args.env, "method": args.method, "protocol": {"preset": "robosuite"},
        "stop": {"env_steps": 500_000},
        "tracking": {"enabled": False}})
    module = build_module(experiment, with_targets=True)
    params = sum(p.numel() for p in module.parameters())
    algo = _FakeAlgo(module)
    tmp = Path(tempfile.mkdtemp(prefix="lle-sec-bench-"))
    ours, theirs = tmp / "ours", tmp / "rllib"
    ours.mkdir()
    save_ours = median_ms(lambda: write_checkpoint_files(ours, algo, experiment, run_id=None,
                                                         tracking_uri=None), args.repeats)
    save_rllib = median_ms(lambda: module.save_to_path(str(theirs)), args.repeats)
    weights_bytes = (ours / WEIGHTS_FILE).stat().st_size
    rllib_bytes = sum(p.stat().st_size for p in theirs.rglob("*") if p.is_file())
    load_ours = median_ms(lambda: load_checkpoint(ours), max(3, args.repeats // 3))
    load_rllib = median_ms(lambda: RLModule.from_checkpoint(str(theirs)),
                           max(3, args.repeats // 3))
    print(f"module: {args.env} {args.method}, {params:,} parameters (with target networks)")
    print(f"weights-only save  {save_ours:8.2f} ms  {weights_bytes / 2**20:6.2f} MiB "
          f"(RLlib's module save_to_path: {save_rllib:.2f} ms, {rllib_bytes / 2**20:.2f} MiB)")
    print(f"weights-only load  {load_ours:8.2f} ms  (RLlib's from_checkpoint: "
          f"{load_rllib:.2f} ms)")
    print(f"ratio weights_only_save/rllib_module_save: {save_ours / save_rllib:.2f}")

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Ok)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    check = median_ms(lambda: check_tracking_server(uri), args.repeats)
    server.shutdown()

    store = f"sqlite:///{tmp / 'mlflow.db'}"
    os.chdir(tmp)
    tracker = RunTracker(uri=store, experiment="bench", run_name="bench", params={},
                         tags={}, resolved_yaml="")
    row = {f"learner/metric_{i}": float(i) for i in range(20)}
    step = iter(range(10**9))
    metrics = median_ms(lambda: tracker.log_metrics(row, step=next(step)), args.repeats)
    beat_call = median_ms(tracker.heartbeat, args.repeats)  # within HEARTBEAT_EVERY_S: no request

    def forced_beat() -> None:
        tracker._last_beat = 0.0  # as if HEARTBEAT_EVERY_S had passed: one tag request
        tracker.heartbeat()

    tracker.flush()
    beat = median_ms(forced_beat, args.repeats)
    tracker.set_status("FINISHED")
    stop = median_ms(lambda: stop_requested(str(tmp), "sweep-x"), args.repeats) * 1000
    uri_with = "https://user:p%40ss@[::1]:5000/api?token=x&a=1"
    redact = median_ms(lambda: redact_uri(uri_with), args.repeats) * 1000
    print(f"tracking check     {check:8.2f} ms  once per train/sweep (local HTTP server)")
    print(f"heartbeat          {beat_call * 1000:8.1f} us  per iteration; its tag request "
          f"{beat:.2f} ms at most once per {HEARTBEAT_EVERY_S:.0f} s (SQLite store; queueing "
          f"a 20-metric row: {metrics:.2f} ms)")
    print(f"stop-request check {stop:8.1f} us  per iteration and trial (local storage)")
    print(f"redact_uri         {redact:8.1f} us")
    print(json.dumps({"save_ms": save_ours, "weights_bytes": weights_bytes,
                      "rllib_save_ms": save_rllib, "rllib_bytes": rllib_bytes,
                      "load_ms": load_ours, "rllib_load_ms": load_rllib,
                      "check_ms": check, "heartbeat_call_us": beat_call * 1000,
                      "heartbeat_request_ms": beat, "metrics_row_ms": metrics,
                      "stop_check_us": stop, "redact_us": redact}))


if __name__ == "__main__":
    main()
