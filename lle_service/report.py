"""``lle-service report``: the paper's figures and tables regenerated from MLflow.

    lle-service report --experiment NAME | --sweep-id ID [--tracking-uri URI] [--out DIR]
                       [--metric KEY] [--grid-points N] [--no-checkpoints] [--no-log] ...

Reads the training runs of an experiment (or of a sweep, by its ``sweep_id`` tag), writes a
self-contained folder (``index.html`` embedding PNG figures by relative path, CSV tables
under ``tables/``) and logs it as the artifacts (``report/``) of a new run tagged
``lle_service.report=1`` in the same experiment. Sections: learning curves (and success
rates) per environment, rliable aggregates and probabilities of improvement, the fusion and
regularizer ablations, hyperparameter sensitivity, local reconstruction error and attention
maps from checkpoints, and a compute table. Only FINISHED runs that logged the metric are
averaged; every other run is listed with the reason it was left out. The statistical
definitions are in :mod:`lle_service.report_stats`, the checkpoint analyses in
:mod:`lle_service.report_checkpoints`.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
from mlflow.tracking import MlflowClient

from lle_service.report_data import (
    HARDWARE_TAGS,
    THROUGHPUT_METRICS,
    ReportError,
    RunRecord,
    RunSource,
    download_checkpoint,
    exclusion_reason,
    find_runs,
    has_checkpoint,
    load_history,
    log_report_run,
    report_experiment_id,
)
from lle_service.report_page import Page, write_csv
from lle_service.report_plots import (
    Curve,
    SensitivityLine,
    curves_figure,
    histogram_figure,
    improvement_figure,
    interval_figure,
    method_colours,
    sensitivity_figure,
)
from lle_service.report_stats import (
    NORMALIZATIONS,
    PROPOSED_METHOD,
    IntervalEstimate,
    aggregate_estimates,
    common_grid,
    curve_stats,
    final_budget,
    group_by,
    mean_and_se,
    median,
    normalize_scores,
    probability_of_improvement,
    score_matrix,
    sort_param_values,
    swept_params,
    training_phase_throughput,
    value_at,
    variant_label,
)
from lle_service.tracking import redact_uri, resolve_tracking_uri

if TYPE_CHECKING:
    from lle_service.report_checkpoints import CheckpointAnalysis

DEFAULT_METRIC = "train/episode_return_mean"
PAGE_FILE = "index.html"
#: The paper's ablation panels: (title, methods compared with sac_lle).
ABLATIONS = (
    ("(a) fusion ablation", ("concat", "mlp_fusion", "scalar_gate")),
    ("(b) regularizer ablation", ("no_regularizer",)),
)


@dataclass(frozen=True)
class ReportOptions:
    source: RunSource
    out: Path
    tracking_uri: str | None = None
    metric: str = DEFAULT_METRIC
    grid_points: int = 100
    normalization: str = "minmax"
    bootstrap_reps: int = 2000
    bootstrap_seed: int = 0
    checkpoints: bool = True
    checkpoint_seeds: int = 3
    episodes: int = 2
    log: bool = True


@dataclass(frozen=True)
class Entry:
    """An included run and its variant label (method + swept values)."""

    run: RunRecord
    variant: str


@dataclass(frozen=True)
class FinalScore:
    entry: Entry
    budget: float
    raw: float
    normalized: float


@dataclass
class ReportResult:
    out_dir: Path
    page: Path
    included: list[Entry]
    excluded: list[tuple[RunRecord, str]]
    report_run_id: str | None


@dataclass
class _Context:
    options: ReportOptions
    out: Path
    page: Page
    entries: list[Entry]
    swept: dict[tuple[str, str], list[str]]
    colours: dict[str, str]

    @property
    def envs(self) -> list[str]:
        return sorted({e.run.env for e in self.entries})

    def in_env(self, env: str) -> list[Entry]:
        return sorted((e for e in self.entries if e.run.env == env),
                      key=lambda e: (e.variant, e.run.seed))

    def figure(self, name: str) -> Path:
        return self.out / "figures" / name

    def table(self, name: str) -> Path:
        return self.out / "tables" / name


def slug(text: str) -> str:
    """A file-name-safe form of an env or metric name."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "x"


def success_metric_for(metric: str) -> str | None:
    """``train/episode_return_mean`` -> ``train/success_rate`` (None for a success metric)."""
    prefix, sep, name = metric.rpartition("/")
    if not sep or name == "success_rate":
        return None
    return f"{prefix}/success_rate"


# ---- selecting runs -------------------------------------------------------------------


def swept_by_group(records: list[RunRecord]) -> dict[tuple[str, str], list[str]]:
    """{(env, method): the params swept among its runs}."""
    groups = group_by(records, lambda r: (r.env, r.method))
    return {key: swept_params([r.params for r in runs]) for key, runs in groups.items()}


def place_runs(
    records: list[RunRecord], metric: str
) -> tuple[list[Entry], list[tuple[RunRecord, str]], dict[tuple[str, str], list[str]]]:
    """(included entries, excluded runs with reasons, swept params per (env, method)).
    Of several finished runs with the same env, variant and seed, the newest is kept."""
    excluded: list[tuple[RunRecord, str]] = []
    candidates: list[RunRecord] = []
    for record in records:
        reason = exclusion_reason(record, metric)
        if reason is None:
            candidates.append(record)
        else:
            excluded.append((record, reason))
    swept = swept_by_group(candidates)
    newest: dict[tuple[str, str, int], Entry] = {}
    for record in candidates:  # oldest first
        values = {p: record.params.get(p, "-") for p in swept[(record.env, record.method)]}
        entry = Entry(record, variant_label(record.method, values))
        key = (record.env, entry.variant, record.seed)
        if key in newest:
            excluded.append((newest[key].run, f"superseded by newer run {record.run_id}"))
        newest[key] = entry
    return list(newest.values()), excluded, swept


def prepare_out_dir(out: Path) -> Path:
    """An empty folder at ``out``: a previous report there is replaced; any other non-empty
    folder is refused."""
    if out.exists() and any(out.iterdir()):
        if not (out / PAGE_FILE).exists():
            raise ReportError(f"{out} exists and is not a report folder; choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    return out


# ---- sections -------------------------------------------------------------------------


def _run_row(record: RunRecord) -> list[str]:
    return [record.name, record.run_id, record.tags.get("env", "?"),
            record.tags.get("method", "?"), record.tags.get("seed", "?"), record.status]


def runs_section(ctx: _Context, excluded: list[tuple[RunRecord, str]]) -> None:
    """Every run with its status and whether it was averaged in."""
    header = ["run", "run_id", "env", "method", "seed", "status", "variant", "included",
              "reason"]
    rows = [[*_run_row(e.run), e.variant, "yes", ""] for e in ctx.entries]
    rows += [[*_run_row(record), "", "no", reason] for record, reason in excluded]
    ctx.page.heading("Runs")
    ctx.page.text(f"{len(ctx.entries)} run(s) averaged in, {len(excluded)} left out.")
    if excluded:
        ctx.page.heading("Left out (not averaged in)", 3)
        ctx.page.table(["run", "run_id", "env", "method", "seed", "status", "reason"],
                       [[*_run_row(record), reason] for record, reason in excluded])
    ctx.page.heading("Averaged in", 3)
    ctx.page.table(["run", "run_id", "env", "method", "seed", "status", "variant"],
                   [row[:7] for row in rows[: len(ctx.entries)]],
                   write_csv(ctx.table("runs.csv"), header, rows))


def env_curves(ctx: _Context, env: str, metric: str) -> list[Curve]:
    """The env's curves of ``metric``, one per variant, on one grid."""
    entries = [e for e in ctx.in_env(env) if metric in e.run.history]
    if not entries:
        return []
    grid = common_grid([e.run.history[metric] for e in entries], ctx.options.grid_points)
    return [
        Curve(label, group[0].run.method, len(group),
              curve_stats([e.run.history[metric] for e in group], grid))
        for label, group in group_by(entries, lambda e: e.variant).items()
    ]


def curve_rows(env: str, metric: str, curves: list[Curve]) -> list[list[object]]:
    return [
        [env, metric, c.label, c.method, float(step), int(n), float(mean), float(se)]
        for c in curves
        for step, n, mean, se in zip(c.stats.grid, c.stats.n, c.stats.mean, c.stats.se)
    ]


def curves_section(ctx: _Context) -> dict[str, list[Curve]]:
    """Learning curves (and success rates) per env; returns the metric's curves per env."""
    metrics = [ctx.options.metric]
    success = success_metric_for(ctx.options.metric)
    if success:
        metrics.append(success)
    ctx.page.heading("Learning curves")
    ctx.page.text(f"Mean across seeds of {' and '.join(metrics)} against env steps; shaded: "
                  "+-1 standard error; n = seeds per line.", note=True)
    rows: list[list[object]] = []
    by_env: dict[str, list[Curve]] = {}
    for env in ctx.envs:
        ctx.page.heading(env, 3)
        for metric in metrics:
            curves = env_curves(ctx, env, metric)
            if not curves:
                continue
            if metric == ctx.options.metric:
                by_env[env] = curves
            rows += curve_rows(env, metric, curves)
            path = curves_figure([(env, curves)], ctx.colours, metric, f"{env}: {metric}",
                                 ctx.figure(f"curves_{slug(env)}_{slug(metric)}.png"))
            ctx.page.image(path, f"{env} {metric}")
    header = ["env", "metric", "variant", "method", "step", "n", "mean", "se"]
    ctx.page.csv_link(write_csv(ctx.table("curves.csv"), header, rows))
    return by_env


def ablation_section(ctx: _Context, curves_by_env: dict[str, list[Curve]]) -> None:
    """The paper's ablation panels where sac_lle and an ablated variant share an env."""
    figures = []
    for env, curves in curves_by_env.items():
        panels = []
        for title, others in ABLATIONS:
            chosen = [c for c in curves if c.method in (PROPOSED_METHOD, *others)]
            methods = {c.method for c in chosen}
            if PROPOSED_METHOD in methods and len(methods) > 1:
                panels.append((title, chosen))
        if panels:
            figures.append(curves_figure(panels, ctx.colours, ctx.options.metric,
                                         f"Ablations on {env}",
                                         ctx.figure(f"ablations_{slug(env)}.png")))
    if figures:
        ctx.page.heading("Ablations")
        for path in figures:
            ctx.page.image(path, path.stem)


def final_scores(ctx: _Context) -> list[FinalScore]:
    """Every entry's score at its env's final budget, raw and normalised."""
    metric = ctx.options.metric
    out: list[FinalScore] = []
    for env in ctx.envs:
        entries = ctx.in_env(env)
        budget = final_budget([e.run.history[metric] for e in entries])
        raw = {e.run.run_id: value_at(e.run.history[metric], budget) for e in entries}
        normalized = normalize_scores(raw, ctx.options.normalization)
        out += [FinalScore(e, budget, raw[e.run.run_id], normalized[e.run.run_id])
                for e in entries]
    return out


def final_scores_section(ctx: _Context, scores: list[FinalScore]) -> None:
    header = ["env", "variant", "method", "seed", "run_id", "budget_step", "score",
              "normalized_score"]
    path = write_csv(ctx.table("final_scores.csv"), header, [
        [s.entry.run.env, s.entry.variant, s.entry.run.method, s.entry.run.seed,
         s.entry.run.run_id, s.budget, s.raw, s.normalized] for s in scores])
    rows = []
    for (env, variant), group in group_by(scores, lambda s: (s.entry.run.env,
                                                              s.entry.variant)).items():
        mean, se = mean_and_se([s.raw for s in group])
        rows.append([env, variant, len(group), group[0].budget, mean, se])
    ctx.page.heading("Final scores")
    ctx.page.text(f"{ctx.options.metric} at each env's final budget (the smallest last logged "
                  "step of its runs), mean and standard error over seeds.", note=True)
    ctx.page.table(["env", "variant", "seeds", "budget step", "mean", "se"], rows, path)


def variant_matrix(scores: list[FinalScore], envs: list[str]) -> tuple[np.ndarray, list[int]]:
    return score_matrix({(s.entry.run.env, s.entry.run.seed): s.normalized for s in scores
                         if s.entry.run.env in envs}, envs)


def aggregate_section(ctx: _Context, scores: list[FinalScore]) -> None:
    """rliable IQM and mean per variant, and P(sac_lle variant > other variant)."""
    opts = ctx.options
    by_variant = group_by(sorted(scores, key=lambda s: s.entry.variant), lambda s: s.entry.variant)
    envs_of = {v: sorted({s.entry.run.env for s in group}) for v, group in by_variant.items()}
    rows, figure_rows = [], []
    for variant, group in by_variant.items():
        matrix, seeds = variant_matrix(group, envs_of[variant])
        if not seeds:
            continue
        iqm, mean = aggregate_estimates(matrix, reps=opts.bootstrap_reps, seed=opts.bootstrap_seed)
        rows.append([variant, group[0].entry.run.method, len(envs_of[variant]), len(seeds),
                     iqm.point, iqm.low, iqm.high, mean.point, mean.low, mean.high])
        figure_rows.append((variant, group[0].entry.run.method, iqm, mean))
    header = ["variant", "method", "envs", "seeds", "iqm", "iqm_ci_low", "iqm_ci_high",
              "mean", "mean_ci_low", "mean_ci_high"]
    ctx.page.heading("Aggregate performance (rliable)")
    ctx.page.text(f"Final scores ({opts.normalization} normalisation per env) as a seeds x envs "
                  f"matrix per variant; IQM and mean with stratified-bootstrap 95% CIs "
                  f"({opts.bootstrap_reps} reps, seed {opts.bootstrap_seed}).", note=True)
    ctx.page.table(header, rows, write_csv(ctx.table("aggregates.csv"), header, rows))
    if figure_rows:
        xlabel = "final score" if opts.normalization == "none" else "min-max normalised final score"
        ctx.page.image(interval_figure(figure_rows, ctx.colours, xlabel,
                                       ctx.figure("aggregates.png")), "aggregates")
    improvement_section(ctx, by_variant, envs_of)


def improvement_section(ctx: _Context, by_variant: dict[str, list[FinalScore]],
                        envs_of: dict[str, list[str]]) -> None:
    opts = ctx.options
    rows, figure_rows = [], []
    for x, x_scores in by_variant.items():
        if x_scores[0].entry.run.method != PROPOSED_METHOD:
            continue
        for y, y_scores in by_variant.items():
            envs = sorted(set(envs_of[x]) & set(envs_of[y]))
            if y_scores[0].entry.run.method == PROPOSED_METHOD or not envs:
                continue
            (mx, sx), (my, sy) = variant_matrix(x_scores, envs), variant_matrix(y_scores, envs)
            if not sx or not sy:
                continue
            est: IntervalEstimate = probability_of_improvement(
                mx, my, reps=opts.bootstrap_reps, seed=opts.bootstrap_seed)
            rows.append([x, y, len(envs), len(sx), len(sy), est.point, est.low, est.high])
            figure_rows.append((f"P({x} > {y})", est))
    if not rows:
        return
    header = ["x", "y", "envs", "seeds_x", "seeds_y", "probability_of_improvement",
              "ci_low", "ci_high"]
    ctx.page.heading("Probability of improvement", 3)
    ctx.page.table(header, rows,
                   write_csv(ctx.table("probability_of_improvement.csv"), header, rows))
    ctx.page.image(improvement_figure(figure_rows, ctx.colours[PROPOSED_METHOD],
                                      ctx.figure("probability_of_improvement.png")),
                   "probability of improvement")


def sensitivity_lines(
    scores: list[FinalScore], params: list[str]
) -> dict[str, tuple[list[str], list[tuple[float, float]], list[int]]]:
    """{param: (sorted values, (mean, se) per value, runs per value)} of one method in one
    env, each value pooled over the other swept values."""
    out = {}
    for param in params:
        by_value = group_by(scores, lambda s: s.entry.run.params.get(param, "-"))
        values = sort_param_values(list(by_value))
        out[param] = (values, [mean_and_se([s.raw for s in by_value[v]]) for v in values],
                      [len(by_value[v]) for v in values])
    return out


def sensitivity_section(ctx: _Context, scores: list[FinalScore]) -> None:
    """Final score (mean, SE over runs) against each swept value."""
    rows: list[list[object]] = []
    figures = []
    for env in ctx.envs:
        panels: dict[str, list[SensitivityLine]] = {}
        for (group_env, method), params in sorted(ctx.swept.items()):
            if group_env != env or not params:
                continue
            group = [s for s in scores if s.entry.run.env == env and s.entry.run.method == method]
            for param, (values, stats, counts) in sensitivity_lines(group, params).items():
                rows += [[env, method, param, v, n, m, se]
                         for v, (m, se), n in zip(values, stats, counts)]
                panels.setdefault(param, []).append(SensitivityLine(
                    method, values, [m for m, _ in stats], [se for _, se in stats]))
        if panels:
            figures.append(sensitivity_figure(panels, ctx.colours, f"final {ctx.options.metric}",
                                              f"Sensitivity on {env}",
                                              ctx.figure(f"sensitivity_{slug(env)}.png")))
    if not rows:
        return
    header = ["env", "method", "param", "value", "runs", "mean", "se"]
    ctx.page.heading("Hyperparameter sensitivity")
    ctx.page.text("Final score against each swept value (mean and standard error over the "
                  "runs with that value, pooled over the other swept values).", note=True)
    for path in figures:
        ctx.page.image(path, path.stem)
    ctx.page.table(header, rows, write_csv(ctx.table("sensitivity.csv"), header, rows))


def compute_section(ctx: _Context) -> None:
    """Per (env, method, hardware): median across runs of each run's training-phase env
    steps/s and updates/s."""
    per_run = []
    for e in ctx.entries:
        if all(m in e.run.history for m in THROUGHPUT_METRICS):
            sps, ups = training_phase_throughput(*(e.run.history[m] for m in THROUGHPUT_METRICS))
            per_run.append((e, sps, ups))
    if not per_run:
        return
    hardware = [tag.removeprefix("hardware.") for tag in HARDWARE_TAGS]
    run_header = ["run_id", "env", "method", "seed", "env_steps_per_s", "updates_per_s",
                  *hardware]
    runs_csv = write_csv(ctx.table("compute_runs.csv"), run_header, [
        [e.run.run_id, e.run.env, e.run.method, e.run.seed, sps, ups,
         *(e.run.hardware(t) for t in HARDWARE_TAGS)] for e, sps, ups in per_run])
    groups = group_by(sorted(per_run, key=lambda r: (r[0].run.env, r[0].run.method)),
                      lambda r: (r[0].run.env, r[0].run.method,
                                 *(r[0].run.hardware(t) for t in HARDWARE_TAGS)))
    rows = [[*key[:2], len(group), median([r[1] for r in group]),
             median([r[2] for r in group]), *key[2:]] for key, group in groups.items()]
    header = ["env", "method", "runs", "env_steps_per_s_median", "updates_per_s_median",
              *hardware]
    ctx.page.heading("Compute")
    ctx.page.text("Per run: the median over its training iterations (after the random "
                  "warm-up) of perf/env_steps_per_s and perf/updates_per_s; per row: the "
                  "median across the runs on that hardware.", note=True)
    ctx.page.table(header, rows, write_csv(ctx.table("compute.csv"), header, rows))
    ctx.page.csv_link(runs_csv)


# ---- checkpoints -----------------------------------------------------------------------


def checkpoint_runs(ctx: _Context, client: MlflowClient, env: str, method: str) -> list[Entry]:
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


def analyse_method(ctx: _Context, client: MlflowClient, env: str, method: str, tmp: Path,
                   results: _CheckpointResults) -> list[tuple[Entry, CheckpointAnalysis]]:
    """Analyse the chosen checkpoints of one method in one env; record rows and notes."""
    from lle_service.report_checkpoints import analyse_checkpoint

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


def attention_figure(ctx: _Context, env: str, entry: Entry,
                     maps: dict[str, np.ndarray]) -> Path:
    """The early/middle/late panel of one run (single-stage PNGs land next to it)."""
    from lle_service.analysis import plot_attention_maps

    title = f"{env} | {entry.run.method} | seed {entry.run.seed} | {ctx.options.episodes} episode(s)"
    paths = plot_attention_maps(maps, maps["early"].shape[0] // 2,
                                ctx.figure(f"attention_{slug(env)}"), title)
    return paths[-1]


def run_checkpoint_analyses(ctx: _Context, client: MlflowClient) -> _CheckpointResults:
    from lle_service.report_checkpoints import ATTENTION_METHOD, EMBEDDINGS

    results = _CheckpointResults([], [], [], [])
    with tempfile.TemporaryDirectory(prefix="lle-report-") as tmp:
        for env in ctx.envs:
            errors: dict[str, np.ndarray] = {}
            for method in EMBEDDINGS:
                analysed = analyse_method(ctx, client, env, method, Path(tmp), results)
                if not analysed:
                    continue
                errors[method] = np.concatenate([r.errors for _, r in analysed])
                if method == ATTENTION_METHOD:
                    entry, result = analysed[0]
                    results.images.append((attention_figure(ctx, env, entry, result.attention),
                                           f"attention {env}"))
            if errors:
                path = histogram_figure(errors, ctx.colours, f"{env}: local reconstruction error",
                                        ctx.figure(f"local_reconstruction_error_{slug(env)}.png"))
                results.images.append((path, f"local reconstruction error {env}"))
    return results


def checkpoint_section(ctx: _Context, client: MlflowClient) -> None:
    """Local reconstruction error of sac vs sac_lle and sac_lle's attention maps."""
    from lle_service.report_checkpoints import EMBEDDINGS

    results = run_checkpoint_analyses(ctx, client)
    ctx.page.heading("Checkpoint analyses")
    ctx.page.text("Held-out rollouts of each run's final checkpoint. Local reconstruction "
                  "error: per state, the least-squares reconstruction of its embedding from "
                  "its observation-space neighbours' embeddings, divided by the embedding's "
                  "variance; embeddings: "
                  + "; ".join(f"{m}: {d}" for m, d in EMBEDDINGS.items())
                  + ". Attention maps: the lowest-seed sac_lle run, early/middle/late thirds "
                  "of its episodes.", note=True)
    for path, alt in results.images:
        ctx.page.image(path, alt)
    for note in results.notes:
        ctx.page.text(f"skipped: {note}", note=True)
    if not results.summary:
        ctx.page.text("No sac or sac_lle run with a checkpoint artifact.", note=True)
        return
    ctx.page.csv_link(write_csv(ctx.table("local_reconstruction_error.csv"),
                                ["env", "method", "seed", "run_id", "error"], results.error_rows))
    header = ["env", "method", "seed", "states", "mean", "median", "p90", "rollout_return"]
    ctx.page.table(header, results.summary,
                   write_csv(ctx.table("local_reconstruction_error_summary.csv"), header,
                             results.summary))


def notes_section(ctx: _Context) -> None:
    opts = ctx.options
    ctx.page.heading("Definitions")
    for line in (
        f"Grid: per env, {opts.grid_points} evenly spaced env steps from the earliest first to "
        "the latest last logged step of its runs; each run is linearly interpolated only "
        "inside its own logged range (never extrapolated), so n can vary along the grid.",
        "Standard error: sample standard deviation (ddof = 1) over the runs covering a grid "
        "point divided by sqrt(n); none for n < 2.",
        "Variant: a method plus the values of the params swept for it within an env.",
        "Only FINISHED runs that logged the metric are averaged; of reruns of the same env, "
        "variant and seed the newest counts.",
    ):
        ctx.page.text(line, note=True)


# ---- the report -----------------------------------------------------------------------


def build_report(options: ReportOptions) -> ReportResult:
    """Read the runs, write the report folder, log it as a report run (unless disabled)."""
    uri = resolve_tracking_uri(options.tracking_uri)
    shown_uri = redact_uri(uri)
    client = MlflowClient(tracking_uri=uri)
    records = find_runs(client, options.source, shown_uri)
    entries, excluded, swept = place_runs(records, options.metric)
    if not entries:
        reasons = "; ".join(f"{r.name}: {why}" for r, why in excluded)
        raise ReportError(f"{options.source.describe()} at {shown_uri} has {len(records)} "
                          f"run(s) but none to average ({reasons})")
    metrics = tuple(m for m in (options.metric, success_metric_for(options.metric),
                                *THROUGHPUT_METRICS) if m)
    for entry in entries:
        load_history(client, entry.run, metrics)
    out = prepare_out_dir(options.out)
    ctx = _Context(options, out, Page(out, f"lle-service report: {options.source.describe()}"),
                   entries, swept, method_colours([e.run.method for e in entries]))
    ctx.page.text(f"Tracking URI {shown_uri}; metric {options.metric}.", note=True)
    runs_section(ctx, excluded)
    curves = curves_section(ctx)
    ablation_section(ctx, curves)
    scores = final_scores(ctx)
    final_scores_section(ctx, scores)
    aggregate_section(ctx, scores)
    sensitivity_section(ctx, scores)
    if options.checkpoints:
        checkpoint_section(ctx, client)
    compute_section(ctx)
    notes_section(ctx)
    page = ctx.page.write(out / PAGE_FILE)
    run_id = None
    if options.log:
        run_id = log_report_run(client, report_experiment_id(records), out, options.source)
    return ReportResult(out, page, entries, excluded, run_id)


# ---- command line ---------------------------------------------------------------------


def _int_at_least(minimum: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        value = int(text)
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    return parse


def _cmd_report(args: argparse.Namespace) -> int:
    source = RunSource(experiment=args.experiment, sweep_id=args.sweep_id)
    out = Path(args.out or Path("reports") / slug(args.experiment or args.sweep_id))
    options = ReportOptions(
        source=source, out=out, tracking_uri=args.tracking_uri, metric=args.metric,
        grid_points=args.grid_points, normalization=args.normalize,
        bootstrap_reps=args.bootstrap_reps, bootstrap_seed=args.bootstrap_seed,
        checkpoints=not args.no_checkpoints, checkpoint_seeds=args.checkpoint_seeds,
        episodes=args.episodes, log=not args.no_log,
    )
    try:
        result = build_report(options)
    except ReportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {result.page} ({len(result.included)} run(s) averaged in)")
    for record, reason in result.excluded:
        print(f"left out {record.name} ({record.run_id}): {reason}")
    if result.report_run_id:
        print(f"logged to MLflow report run {result.report_run_id} under report/")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "report", help="figures and tables of an experiment or sweep, from MLflow",
        description="Read the runs of an MLflow experiment (or of a sweep) and write a report "
                    "folder: index.html with learning curves, rliable aggregates, ablations, "
                    "sensitivity, checkpoint analyses and a compute table (PNG figures, CSV "
                    "tables). Logs it as the artifacts of a new run tagged "
                    "lle_service.report=1. Only FINISHED runs are averaged; others are listed.")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--experiment", metavar="NAME", help="MLflow experiment name")
    which.add_argument("--sweep-id", metavar="ID",
                       help="the runs tagged sweep_id=ID, in any experiment")
    p.add_argument("--tracking-uri", default=None, metavar="URI",
                   help="MLflow tracking URI (default: $MLFLOW_TRACKING_URI, then "
                        "sqlite:///./mlflow.db)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="report folder (default: reports/NAME); a previous report there is "
                        "replaced, any other non-empty folder refused")
    p.add_argument("--metric", default=DEFAULT_METRIC, metavar="KEY",
                   help=f"metric of the learning curves and final scores (default {DEFAULT_METRIC});"
                        " the matching <prefix>/success_rate is plotted where logged")
    p.add_argument("--grid-points", metavar="N", type=_int_at_least(2), default=100,
                   help="points of the common env-step grid per env (default 100)")
    p.add_argument("--normalize", choices=NORMALIZATIONS, default="minmax",
                   help="per-env score normalisation before aggregating across envs "
                        "(default minmax: (score - min) / (max - min) over the env's runs)")
    p.add_argument("--bootstrap-reps", metavar="N", type=_int_at_least(1), default=2000,
                   help="bootstrap replications of the rliable CIs (default 2000)")
    p.add_argument("--bootstrap-seed", metavar="N", type=int, default=0,
                   help="seed of the bootstrap (default 0)")
    p.add_argument("--no-checkpoints", action="store_true",
                   help="skip the checkpoint analyses (attention maps, local reconstruction "
                        "error): they build envs and roll out policies, the slow part")
    p.add_argument("--checkpoint-seeds", metavar="N", type=_int_at_least(1), default=3,
                   help="runs (lowest seeds) per env and method analysed from checkpoints "
                        "(default 3)")
    p.add_argument("--episodes", metavar="N", type=_int_at_least(1), default=2,
                   help="rollout episodes per analysed checkpoint (default 2)")
    p.add_argument("--no-log", action="store_true",
                   help="write the folder only; do not create the MLflow report run")
    p.set_defaults(func=_cmd_report)
