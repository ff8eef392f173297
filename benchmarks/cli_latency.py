"""Latency of the light commands: ``lle-service validate`` on a small file, ``lle-service
--help`` and ``lle-service sweep --help``, each in fresh processes (the hardened config
loading must not make them slow).

    python benchmarks/cli_latency.py [--runs 7] [--file tune_configs/quickstart.yaml]

Each command runs ``--runs`` times as ``python -m lle_service.cli ...`` from this checkout,
in a new interpreter, the commands in round-robin order after one warm-up round; the CPU time
(user + system) of the child comes from ``os.wait4``. Bytecode caching is on in the children
(``PYTHONDONTWRITEBYTECODE`` removed), as for an installed package: without it every run
compiles the project's modules again (~0.2 s of CPU here). Prints the median CPU and wall time per command and the
target (< 1 s of CPU each: these commands import no torch, Ray, MLflow or matplotlib,
``tests/test_layout.py``), then one line per command:

    ratio validate_cpu/target: 0.62
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
TARGET_CPU_S = 1.0


def run_once(argv: list[str]) -> tuple[float, float]:
    """(CPU seconds, wall seconds) of one fresh ``python -m lle_service.cli argv``."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    start = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "lle_service.cli", *argv], cwd=REPO,
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    proc.returncode = os.waitstatus_to_exitcode(status)
    stderr = proc.stderr.read().decode() if proc.stderr else ""
    proc.stderr.close()
    if proc.returncode != 0:
        raise SystemExit(f"lle-service {' '.join(argv)} failed ({proc.returncode}):\n{stderr}")
    return usage.ru_utime + usage.ru_stime, wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=7, help="runs per command")
    parser.add_argument("--file", default="tune_configs/quickstart.yaml",
                        help="the small file `validate` checks")
    args = parser.parse_args()
    commands = {
        "validate": ["validate", args.file],
        "help": ["--help"],
        "sweep_help": ["sweep", "--help"],
    }
    samples: dict[str, list[tuple[float, float]]] = {name: [] for name in commands}
    for argv in commands.values():  # warm-up: writes the bytecode caches
        run_once(argv)
    for _ in range(args.runs):
        for name, argv in commands.items():
            samples[name].append(run_once(argv))
    print(f"{args.runs} fresh processes per command, python {sys.version.split()[0]}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}")
    print(f"{'command':<44} {'median CPU s':>12} {'median wall s':>13}  target")
    for name, argv in commands.items():
        cpu = statistics.median(c for c, _ in samples[name])
        wall = statistics.median(w for _, w in samples[name])
        print(f"{'lle-service ' + ' '.join(argv):<44} {cpu:>12.2f} {wall:>13.2f}  "
              f"< {TARGET_CPU_S:.0f} s CPU")
    for name in commands:
        cpu = statistics.median(c for c, _ in samples[name])
        print(f"ratio {name}_cpu/target: {cpu / TARGET_CPU_S:.2f}")


if __name__ == "__main__":
    main()
