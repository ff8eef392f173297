"""Is the report's local reconstruction error informative on a sweep's checkpoints? Controls
for the measure behind docs/results/lift_cpu/README.md (on Pendulum its median was about
1e-14).

    python benchmarks/reconstruction_controls.py --tracking-uri URI --experiment NAME \
        [--episodes 2] [--out controls.csv]

For every FINISHED run of the experiment with a checkpoint (``sac``, ``sac_lle`` and
``sac_recon``), on the states of the same deterministic rollouts the report uses
(``lle_service.report.checkpoints``: same seeds, same embedding per method, same k and
normalisation), the median per-state error of:

* ``trained``: the checkpoint's embedding (what the report shows);
* ``untrained``: the same architecture at its initialisation (seeded by the run's seed): what
  the measure gives an embedding that learned nothing;
* ``shuffled``: the trained embeddings with their rows permuted, so that a state's
  observation-space neighbours no longer belong to its embedding: what the measure gives
  when the embedding does not follow the observations at all.

A measure that gives ``trained`` and ``untrained`` the same value says nothing about what
training did; one that is small for ``shuffled`` too is degenerate.

The numbers are the report's (its "untrained and shuffled controls" table): each run is
measured by ``lle_service.report.reconstruction_controls.analyse_controls`` and each env x
method summarised with the report's median, so the two never disagree (torch's median of an
even count is the lower middle value, numpy's and the report's the mean of the two).
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tracking-uri", required=True)
    parser.add_argument("--experiment", required=True)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None, help="CSV of the medians per run")
    args = parser.parse_args()

    from mlflow.tracking import MlflowClient

    from lle_service.report.data import download_checkpoint, has_checkpoint
    from lle_service.report.reconstruction_controls import (
        CONTROL_EMBEDDINGS,
        CONTROLS,
        analyse_controls,
    )
    from lle_service.report.stats import group_by, median

    client = MlflowClient(tracking_uri=args.tracking_uri)
    experiment = client.get_experiment_by_name(args.experiment)
    if experiment is None:
        parser.error(f"no experiment named {args.experiment!r} at {args.tracking_uri}")
    runs = client.search_runs([experiment.experiment_id], "attributes.status = 'FINISHED'",
                              order_by=["tags.method", "tags.seed"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in runs:
            method, seed = run.data.tags.get("method"), run.data.tags.get("seed")
            record = SimpleNamespace(run_id=run.info.run_id)
            if method not in CONTROL_EMBEDDINGS or not has_checkpoint(client, record):
                continue
            path = download_checkpoint(client, record, Path(tmp))
            result = analyse_controls(path, method, episodes=args.episodes, seed=int(seed))
            row = {"env": run.data.tags.get("env"), "method": method, "seed": int(seed),
                   "states": result.states, "d": result.d, "k": result.k,
                   **{name: result.medians[name] for name in CONTROLS}}
            rows.append(row)
            print(" ".join(f"{key}={value:.3g}" if isinstance(value, float) else
                           f"{key}={value}" for key, value in row.items()), flush=True)
    for (env, method), mine in group_by(rows, lambda r: (r["env"], r["method"])).items():
        print(f"{env} {method}: median over {len(mine)} runs of the per-run medians: "
              + ", ".join(f"{key} {median([r[key] for r in mine]):.3g}" for key in CONTROLS))
    if args.out and rows:
        with open(args.out, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
