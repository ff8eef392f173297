"""Cost of each method against plain SAC on our RLlib path, measured in one run.

    python benchmarks/method_cost.py --case pendulum --methods sac sac_lle [--token-size 8]

Each measurement runs in a fresh subprocess (benchmarks/throughput.py's RLlib worker); the
methods alternate in round-robin order over the repeats. Prints env steps/s and updates/s
per method, the LLE update's share of the wall time, and one line per method:

    ratio sac_lle/sac env_steps_per_s: 0.87

(The paper's A100 table: SAC 34, SAC+reconstruction 32, SPR 27, LLE 25 training steps/s.)

``--before TREE`` also measures every method on the code of another checkout (e.g.
``git worktree add /tmp/before HEAD``), alternating with this one, and prints what a change
costs each method:

    ratio sac after/before env_steps_per_cpu_s: 1.00
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.throughput import CASES, REPO, measure  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--case", default="pendulum", choices=["pendulum", "halfcheetah", "lift"])
    parser.add_argument("--methods", nargs="+", default=["sac", "sac_lle"])
    parser.add_argument("--token-size", type=int, default=8,
                        help="attention token size for sac_lle (8: CPU preset, 1: paper)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--steps", type=int, default=None, help="measured env steps per run")
    parser.add_argument("--before", type=Path, default=None, metavar="TREE",
                        help="another checkout to measure every method on as well (before/after)")
    args = parser.parse_args()
    if "sac" not in args.methods:
        args.methods.insert(0, "sac")
    print(f"case={args.case} methods={args.methods} token_size={args.token_size} "
          f"repeats={args.repeats}", flush=True)
    # (label, method, checkout): "sac" is this checkout's, "sac@before" the other's.
    runs = [(m, m, REPO) for m in args.methods]
    if args.before is not None:
        runs += [(f"{m}@before", m, args.before.resolve()) for m in args.methods]
    results: dict[str, list[dict]] = {label: [] for label, _, _ in runs}
    for rep in range(args.repeats):
        order = runs[rep % len(runs):] + runs[: rep % len(runs)]
        for label, method, repo in order:
            r = measure("rllib", args.case, method, args.token_size,
                        args.steps or CASES[args.case]["steps"], repo=repo)
            results[label].append(r)
            print(f"  repeat {rep} {label:21s} env_steps/s {r['env_steps_per_s']:7.1f}  "
                  f"per CPU-s {r['env_steps_per_cpu_s']:7.1f}  updates/s "
                  f"{r['updates_per_s']:7.1f}  LLE share {100 * r['lle_share']:4.1f}%",
                  flush=True)
    med = {m: {k: statistics.median(r[k] for r in rs)
               for k in ("env_steps_per_s", "env_steps_per_cpu_s", "updates_per_s",
                         "lle_share")}
           for m, rs in results.items()}
    for m, s in med.items():
        print(f"median {m:21s} env_steps/s {s['env_steps_per_s']:7.1f}  per CPU-s "
              f"{s['env_steps_per_cpu_s']:7.1f}  updates/s {s['updates_per_s']:7.1f}  "
              f"LLE share {100 * s['lle_share']:4.1f}%")
    for m in args.methods:
        if m != "sac":
            ratio = med[m]["env_steps_per_s"] / med["sac"]["env_steps_per_s"]
            cpu = med[m]["env_steps_per_cpu_s"] / med["sac"]["env_steps_per_cpu_s"]
            print(f"ratio {m}/sac env_steps_per_cpu_s: {cpu:.2f}")
            print(f"ratio {m}/sac env_steps_per_s: {ratio:.2f}")
    if args.before is not None:
        for m in args.methods:
            after, before = med[m], med[f"{m}@before"]
            for key in ("env_steps_per_cpu_s", "env_steps_per_s"):
                print(f"ratio {m} after/before {key}: {after[key] / before[key]:.2f}")


if __name__ == "__main__":
    main()
