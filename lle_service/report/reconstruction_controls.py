"""The controls of the report's local reconstruction error: is the measure informative on
these checkpoints?

A small error means something only next to what the same measure gives an embedding that
learned nothing and one that does not follow the observations at all. For each analysed run
(the same runs, rollout seeds, embedding, k and normalisation as the checkpoint section's
histogram, :mod:`lle_service.report.checkpoints`), the median per-state error of:

* ``trained``: the checkpoint's embedding (what the histogram shows);
* ``untrained``: the same architecture at its initialisation, seeded by the run's seed;
* ``shuffled``: the trained embeddings with their rows permuted (seeded by the run's seed),
  so that a state's observation-space neighbours no longer belong to its embedding.

A measure that gives ``trained`` and ``untrained`` the same value says nothing about what
training did; one that is small for ``shuffled`` too is degenerate. ``sac_recon`` is measured
on its reward encoder's features f(s) = e_r(s), the z its decoder reconstructs the
observation from (``module.features``, as for ``sac``), the embedding the checkpoint
section's histogram shows for it. ``benchmarks/reconstruction_controls.py`` measures each run
with :func:`analyse_controls` and summarises with the same median, so its numbers are these.

The rollouts are repeated here (the checkpoint section does not hand its states out): the
cost is one more rollout of ``--episodes`` episodes per analysed checkpoint.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mlflow.tracking import MlflowClient

from lle_service.report.context import ReportContext
from lle_service.report.page import write_csv
from lle_service.report.stats import group_by, median

#: Methods whose embedding the controls measure, and the module method giving it.
CONTROL_EMBEDDINGS = {"sac": "features", "sac_lle": "lle_embedding", "sac_recon": "features"}
CONTROLS = ("trained", "untrained", "shuffled")


@dataclass(frozen=True)
class ControlMedians:
    """One run's median per-state error of each control, over ``states`` states of
    ``d``-dimensional embeddings with ``k`` neighbours."""

    states: int
    d: int
    k: int
    medians: dict[str, float]


def control_embedding(module: Any, method: str, obs: Any) -> Any:
    """The embedding measured for ``method``: the checkpoint section's where it defines one,
    else :data:`CONTROL_EMBEDDINGS`'s module method."""
    import torch

    from lle_service.report.checkpoints import EMBEDDINGS, embedding

    if method in EMBEDDINGS:
        return embedding(module, method, obs)
    if method not in CONTROL_EMBEDDINGS:
        raise ValueError(f"no embedding defined for method {method!r}; known: "
                         f"{', '.join(CONTROL_EMBEDDINGS)}")
    with torch.no_grad():
        return getattr(module, CONTROL_EMBEDDINGS[method])(obs)


def control_medians(trained: Any, untrained: Any, method: str, obs: Any,
                    seed: int) -> ControlMedians:
    """The three controls' median errors on the states ``obs`` [N, D] (see the module doc):
    ``trained`` and ``untrained`` are the two modules, ``seed`` seeds the row permutation."""
    import torch

    from lle_service.report.checkpoints import MAX_NEIGHBOURS
    from rllib_models.lle import local_reconstruction_error

    z_trained = control_embedding(trained, method, obs)
    permutation = torch.randperm(len(obs), generator=torch.Generator().manual_seed(seed))
    embeddings = {"trained": z_trained, "untrained": control_embedding(untrained, method, obs),
                  "shuffled": z_trained[permutation]}
    k = min(MAX_NEIGHBOURS, z_trained.shape[1])  # the checkpoint section's k
    # numpy's median, as the checkpoint section's table: torch's takes the lower of the two
    # middle values of an even count, which is not the same number.
    return ControlMedians(len(obs), int(z_trained.shape[1]), k, {
        name: float(np.median(local_reconstruction_error(obs, z, k=k, normalize=True)
                              .double().numpy()))
        for name, z in embeddings.items()})


def analyse_controls(path: Path, method: str, *, episodes: int, seed: int) -> ControlMedians:
    """Roll out a checkpoint as the checkpoint section does and measure the controls; the
    untrained module is built under ``seed`` without moving the caller's torch RNG."""
    import torch

    from lle_service.checkpoints import build_module, load_checkpoint
    from lle_service.report.checkpoints import ROLLOUT_SEED
    from lle_service.rollout import rollout

    module, experiment, _ = load_checkpoint(path)
    states = rollout(module, experiment, episodes, seed=ROLLOUT_SEED).observations
    obs = torch.as_tensor(np.concatenate(states), dtype=torch.float32)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        fresh = build_module(experiment).eval()
    return control_medians(module, fresh, method, obs, seed)


def controls_section(ctx: ReportContext, client: MlflowClient) -> None:
    """A table under the checkpoint section: per analysed run and per env x method, the
    median error of the trained embedding next to its untrained and row-shuffled controls."""
    from lle_service.report.checkpoint_section import checkpoint_runs
    from lle_service.report.data import download_checkpoint

    rows: list[list[object]] = []
    notes: list[str] = []
    with tempfile.TemporaryDirectory(prefix="lle-report-controls-") as tmp:
        for env in ctx.envs:
            for method in CONTROL_EMBEDDINGS:
                for entry in checkpoint_runs(ctx, client, env, method):
                    path = download_checkpoint(client, entry.run, Path(tmp))
                    try:
                        result = analyse_controls(path, method, episodes=ctx.options.episodes,
                                                  seed=entry.run.seed)
                    except (OSError, ValueError, KeyError, RuntimeError) as err:
                        notes.append(f"{env} {method} seed {entry.run.seed}: {err}")
                        continue
                    rows.append([env, method, entry.run.seed, entry.run.run_id, result.states,
                                 result.d, result.k,
                                 *(result.medians[name] for name in CONTROLS)])
    if not rows and not notes:
        return
    ctx.page.heading("Local reconstruction error: untrained and shuffled controls", 3)
    ctx.page.text("Per analysed run (the runs and rollout states of the histogram above; "
                  "sac_recon measured on its reward encoder's features like sac): the median "
                  "per-state error of the trained embedding, of the same architecture at its "
                  "initialisation (untrained, seeded by the run's seed) and of the trained "
                  "embeddings with their rows permuted (shuffled). Training made the embedding "
                  "follow the observations' neighbourhoods only where trained is well below "
                  "both; trained close to untrained says nothing about training, and a small "
                  "shuffled value means the measure is degenerate on these states. Per env and "
                  "method: the median over its runs of each.", note=True)
    for note in notes:
        ctx.page.text(f"skipped: {note}", note=True)
    if not rows:
        return
    per_run = write_csv(ctx.table("reconstruction_controls_runs.csv"),
                        ["env", "method", "seed", "run_id", "states", "d", "k", *CONTROLS],
                        rows)
    first = 7  # the per-run rows' first control column
    summary = [[env, method, len(group),
                *(median([float(r[first + i]) for r in group])  # type: ignore[arg-type]
                  for i in range(len(CONTROLS)))]
               for (env, method), group in group_by(rows, lambda r: (r[0], r[1])).items()]
    header = ["env", "method", "runs", *(f"{name}_median" for name in CONTROLS)]
    ctx.page.table(header, summary,
                   write_csv(ctx.table("reconstruction_controls.csv"), header, summary))
    ctx.page.csv_link(per_run)
