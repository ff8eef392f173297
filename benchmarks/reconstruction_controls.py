"""Is the report's local reconstruction error informative on a sweep's checkpoints? Controls
for the measure behind docs/results/ (on Pendulum its median was about 1e-14).

    python benchmarks/reconstruction_controls.py --tracking-uri URI --experiment NAME \
        [--episodes 2] [--out controls.csv]

For every FINISHED run of the experiment with a checkpoint (``sac`` and ``sac_lle``), on the
states of the same deterministic rollouts the report uses (``lle_service.report.checkpoints``:
same seeds, same embedding per method, same k and normalisation), the median per-state error
of:

* ``trained``: the checkpoint's embedding (what the report shows);
* ``untrained``: the same architecture at its initialisation (seeded by the run's seed): what
  the measure gives an embedding that learned nothing;
* ``shuffled``: the trained embeddings with their rows permuted, so that a state's
  observation-space neighbours no longer belong to its embedding: what the measure gives
  when the embedding does not follow the observations at all.

A measure that gives ``trained`` and ``untrained`` the same value says nothing about what
training did; one that is small for ``shuffled`` too is degenerate.
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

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

    from lle_service.checkpoints import build_module, load_checkpoint
    from lle_service.report.checkpoints import MAX_NEIGHBOURS, ROLLOUT_SEED, embedding
    from lle_service.report.data import download_checkpoint, has_checkpoint
    from lle_service.rollout import rollout
    from rllib_models.lle import local_reconstruction_error

    client = MlflowClient(tracking_uri=args.tracking_uri)
    experiment = client.get_experiment_by_name(args.experiment)
    runs = client.search_runs([experiment.experiment_id], "attributes.status = 'FINISHED'",
                              order_by=["tags.method", "tags.seed"])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in runs:
            method, seed = run.data.tags.get("method"), run.data.tags.get("seed")
            record = SimpleNamespace(run_id=run.info.run_id)
            if method not in ("sac", "sac_lle") or not has_checkpoint(client, record):
                continue
            module, exp, _ = load_checkpoint(download_checkpoint(client, record, Path(tmp)))
            states = rollout(module, exp, args.episodes, seed=ROLLOUT_SEED).observations
            obs = torch.as_tensor(np.concatenate(states), dtype=torch.float32)
            torch.manual_seed(int(seed))
            fresh = build_module(exp).eval()
            z_trained = embedding(module, method, obs)
            z_untrained = embedding(fresh, method, obs)
            z_shuffled = z_trained[torch.randperm(len(obs), generator=torch.Generator()
                                                  .manual_seed(int(seed)))]
            k = min(MAX_NEIGHBOURS, z_trained.shape[1])  # the report's k

            def median(z: torch.Tensor) -> float:
                return float(local_reconstruction_error(obs, z, k=k, normalize=True)
                             .double().median())

            row = {"env": exp.env.name, "method": method, "seed": int(seed),
                   "states": len(obs), "d": z_trained.shape[1], "k": k,
                   "trained": median(z_trained), "untrained": median(z_untrained),
                   "shuffled": median(z_shuffled)}
            rows.append(row)
            print(" ".join(f"{key}={value:.3g}" if isinstance(value, float) else
                           f"{key}={value}" for key, value in row.items()), flush=True)
    for method in sorted({r["method"] for r in rows}):
        mine = [r for r in rows if r["method"] == method]
        print(f"{method}: median over {len(mine)} runs of the per-run medians: " + ", ".join(
            f"{key} {np.median([r[key] for r in mine]):.3g}"
            for key in ("trained", "untrained", "shuffled")))
    if args.out and rows:
        with open(args.out, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
