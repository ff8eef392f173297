"""The checkpoint section of the report: local reconstruction error and attention maps."""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from mlflow.tracking import MlflowClient

from lle_service.report.context import Entry, ReportContext
from lle_service.report.data import (
    download_checkpoint,
    has_checkpoint,
)
from lle_service.report.page import slug, write_csv
from lle_service.report.plots import (
    histogram_figure,
)

if TYPE_CHECKING:
    from lle_service.report.checkpoints import CheckpointAnalysis

# ---- checkpoints -----------------------------------------------------------------------


def checkpoint_runs(ctx: ReportContext, client: MlflowClient, env: str, method: str) -> list[Entry]:
    """The lowest-seed runs (up to --checkpoint-seeds) of the method's first variant in the
    env that logged a checkpoint."""
    entries = [e for e in ctx.in_env(env) if e.run.method == method]
    chosen: list[Entry] = []
    for entry in entries:
        if len(chosen) == ctx.options.checkpoint_seeds:
            break
        if entry.variant == entries[0].variant and has_checkpoint(client, entry.run):
            chosen.append(entry)
    return chosen


@dataclass
class _CheckpointResults:
    """What the checkpoint analyses of a report produced."""

    error_rows: list[list[object]]
    summary: list[list[object]]
    images: list[tuple[Path, str]]
    notes: list[str]


def analyse_method(ctx: ReportContext, client: MlflowClient, env: str, method: str, tmp: Path,
                   results: _CheckpointResults) -> list[tuple[Entry, CheckpointAnalysis]]:
    """Analyse the chosen checkpoints of one method in one env; record rows and notes."""
    from lle_service.report.checkpoints import analyse_checkpoint

    analysed = []
    for entry in checkpoint_runs(ctx, client, env, method):
        path = download_checkpoint(client, entry.run, tmp)
        try:
            result = analyse_checkpoint(path, method, episodes=ctx.options.episodes)
        except (OSError, ValueError, KeyError, RuntimeError) as err:
            results.notes.append(f"{env} {method} seed {entry.run.seed}: {err}")
            continue
        analysed.append((entry, result))
        errs = result.errors
        results.error_rows += [[env, method, entry.run.seed, entry.run.run_id, float(v)]
                               for v in errs]
        results.summary.append([env, method, entry.run.seed, len(errs), float(np.mean(errs)),
                                float(np.median(errs)), float(np.quantile(errs, 0.9)),
                                float(np.mean(result.returns))])
    return analysed


def attention_figure(ctx: ReportContext, env: str, entry: Entry,
                     maps: dict[str, np.ndarray]) -> Path:
    """The early/middle/late panel of one run (single-stage PNGs land next to it)."""
    from lle_service.report.attention import plot_attention_maps

    title = f"{env} | {entry.run.method} | seed {entry.run.seed} | {ctx.options.episodes} episode(s)"
    paths = plot_attention_maps(maps, maps["early"].shape[0] // 2,
                                ctx.figure(f"attention_{slug(env)}"), title)
    return paths[-1]


def run_checkpoint_analyses(ctx: ReportContext, client: MlflowClient) -> _CheckpointResults:
    from lle_service.report.checkpoints import ATTENTION_METHOD, EMBEDDINGS

    results = _CheckpointResults([], [], [], [])
    with tempfile.TemporaryDirectory(prefix="lle-report-") as tmp:
        for env in ctx.envs:
            errors: dict[str, np.ndarray] = {}
            runs: dict[str, int] = {}
            for method in EMBEDDINGS:
                analysed = analyse_method(ctx, client, env, method, Path(tmp), results)
                if not analysed:
                    continue
                errors[method] = np.concatenate([r.errors for _, r in analysed])
                runs[method] = len(analysed)
                if method == ATTENTION_METHOD:
                    entry, result = analysed[0]
                    results.images.append((attention_figure(ctx, env, entry, result.attention),
                                           f"attention {env}"))
            if errors:
                path = histogram_figure(errors, ctx.colours, f"{env}: local reconstruction error",
                                        ctx.figure(f"local_reconstruction_error_{slug(env)}.png"),
                                        runs)
                results.images.append((path, f"local reconstruction error {env}"))
    return results


def checkpoint_section(ctx: ReportContext, client: MlflowClient) -> None:
    """Local reconstruction error of sac vs sac_lle and sac_lle's attention maps."""
    from lle_service.report.checkpoints import EMBEDDINGS

    results = run_checkpoint_analyses(ctx, client)
    ctx.page.heading("Checkpoint analyses")
    ctx.page.text("Held-out rollouts of each run's final checkpoint. Local reconstruction "
                  "error: per state, the least-squares reconstruction of its embedding from "
                  "its observation-space neighbours' embeddings, divided by the embedding's "
                  "variance; embeddings: "
                  + "; ".join(f"{m}: {d}" for m, d in EMBEDDINGS.items())
                  + ". The histogram pools the analysed runs' states on a log x-axis (errors "
                  "span decades); its range ends at the 99th percentile and the tail beyond is "
                  "counted in the marked last bin. Attention maps: the lowest-seed sac_lle run, "
                  "early/middle/late thirds of its episodes.", note=True)
    for path, alt in results.images:
        ctx.page.image(path, alt)
    for note in results.notes:
        ctx.page.text(f"skipped: {note}", note=True)
    if not results.summary:
        ctx.page.text("No sac, sac_lle or sac_recon run with a checkpoint artifact.", note=True)
        return
    ctx.page.csv_link(write_csv(ctx.table("local_reconstruction_error.csv"),
                                ["env", "method", "seed", "run_id", "error"], results.error_rows))
    header = ["env", "method", "seed", "states", "mean", "median", "p90", "rollout_return"]
    ctx.page.table(header, results.summary,
                   write_csv(ctx.table("local_reconstruction_error_summary.csv"), header,
                             results.summary))
