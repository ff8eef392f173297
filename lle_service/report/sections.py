"""The report's sections from MLflow data: provenance, runs, references, learning curves,
ablations, final scores, rliable aggregates, performance profiles, IQM sample-efficiency
curves, env steps to a fraction of sac's final level, probabilities of improvement, power,
sensitivity and compute. Every table row and figure element over fewer than ``MIN_RUNS``
runs is marked."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from lle_service.report.context import (
    ABLATIONS,
    Entry,
    FinalScore,
    ReportContext,
    success_metric_for,
)
from lle_service.report.data import (
    HARDWARE_TAGS,
    THROUGHPUT_METRICS,
    RunRecord,
)
from lle_service.report.page import slug, write_csv
from lle_service.report.plots import (
    Curve,
    EfficiencyLine,
    IntervalRow,
    ProfileLine,
    SensitivityLine,
    curves_figure,
    improvement_figure,
    interval_figure,
    metric_label,
    profile_figure,
    sample_efficiency_figure,
    sensitivity_figure,
)
from lle_service.report.provenance_check import VERSION_TAGS, ProvenanceSummary
from lle_service.report.stats import (
    AGGREGATES,
    BASELINE_METHOD,
    MIN_RUNS,
    POWER,
    POWER_ALPHA,
    PROPOSED_METHOD,
    RAW_AGGREGATES,
    TRAINING_METRIC,
    Crossing,
    IntervalEstimate,
    Series,
    aggregate_estimates,
    aggregate_functions,
    common_grid,
    curve_stats,
    enough_runs,
    evaluation_curve_stats,
    final_budget,
    first_crossing,
    group_by,
    iqm_curve,
    iqm_unaffected_by_censoring,
    logged_at,
    logged_steps,
    mean_and_se,
    mean_difference_se,
    median,
    minimum_detectable_difference,
    performance_profile,
    probability_of_improvement,
    score_matrix,
    se_from_ci,
    shared_steps,
    small_n_label,
    sort_param_values,
    training_phase_throughput,
    value_at,
)

if TYPE_CHECKING:
    from lle_service.report.references import ReferenceEntry

# ---- provenance and runs ---------------------------------------------------------------


def provenance_section(ctx: ReportContext, summary: ProvenanceSummary) -> None:
    """The commits and versions of the aggregated runs (a mix, dirty code and unknown
    commits are boxed warnings in the page's summary: ``report.summary``)."""
    names = [tag.removeprefix("version.") for tag in VERSION_TAGS]
    header = ["commit", "runs", "dirty_runs", *names, "example_runs"]
    rows = [[g.commit, len(g.runs), g.dirty_runs, *(v for _, v in g.versions),
             ", ".join(r.name for r in g.runs[:3]) + (" ..." if len(g.runs) > 3 else "")]
            for g in summary.groups]
    ctx.page.heading("Provenance")
    ctx.page.text("The git commits and installed versions the aggregated runs recorded "
                  "(run tags provenance.* and version.*); one row per combination.", note=True)
    ctx.page.table(header, rows, write_csv(ctx.table("provenance.csv"), header, rows))
    for record in summary.restored:
        ctx.page.text(f"{record.name} ({record.run_id}) was restored with other code: "
                      f"{record.tags.get('provenance.restored_with')}", note=True)


def _run_row(record: RunRecord) -> list[str]:
    return [record.name, record.run_id, record.tags.get("env", "?"),
            record.tags.get("method", "?"), record.tags.get("seed", "?"), record.status]


def runs_section(ctx: ReportContext, excluded: list[tuple[RunRecord, str]]) -> None:
    """Every run with its status and whether it was averaged in."""
    header = ["run", "run_id", "env", "method", "seed", "status", "variant", "included",
              "reason", "git_commit"]
    rows = [[*_run_row(e.run), e.variant, "yes", "",
             e.run.tags.get("provenance.git_commit", "unknown")] for e in ctx.entries]
    rows += [[*_run_row(record), "", "no", reason,
              record.tags.get("provenance.git_commit", "unknown")] for record, reason in excluded]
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


#: What 1 on the normalised scale is, per kind of upper reference (``UPPER_KINDS``).
UPPER_KIND_NAMES = {"maximum": "the env's maximum return",
                    "published": "a published score of a competent SAC"}


def _published_source(source: str) -> str:
    """A published upper reference's source without the kind it opens with."""
    return source.removeprefix("published:").strip()


def upper_reference_text(ctx: ReportContext) -> str:
    """What 1 on the normalised scale is in this report, per referenced env: its maximum
    return, or a published score with its source ('' without referenced envs)."""
    parts = []
    for kind, name in UPPER_KIND_NAMES.items():
        envs = [env for env in ctx.referenced_envs if ctx.references[env].upper.kind == kind]
        if not envs:
            continue
        if kind == "published":
            parts += [f"{env}: {name}, {ctx.references[env].upper.value:g} "
                      f"({_published_source(ctx.references[env].upper.source)})"
                      for env in envs]
        else:
            parts.append(f"{', '.join(envs)}: {name}")
    return "; ".join(parts)


def upper_reference_label(ctx: ReportContext) -> str:
    """Short name of what 1 on the normalised scale is across the referenced envs (an axis
    label): the kinds present."""
    kinds = {ctx.references[env].upper.kind for env in ctx.referenced_envs}
    return " or ".join({"maximum": "env maximum", "published": "published score"}[kind]
                       for kind in UPPER_KIND_NAMES if kind in kinds) or "upper reference"


def references_section(ctx: ReportContext) -> None:
    """Which fixed references each env is normalised by, or why it is not."""
    header = ["env", "horizon", "random_return", "random_episodes", "random_seed",
              "upper_reference", "upper_kind", "upper_source", "measured_at", "measured_commit",
              "note"]
    rows = []
    for env in ctx.envs:
        ref = ctx.references.get(env)
        if ref is None:
            rows.append([env, "", "", "", "", "", "", "", "", "", ctx.reference_notes[env]])
            continue
        note = ("normalised: (score - random) / (published score - random); above 1 beats the "
                "published score" if ref.upper.kind == "published" else
                "normalised: (score - random) / (maximum return - random)")
        rows.append([env, ref.horizon, ref.random.return_mean, ref.random.episodes,
                     ref.random.seed, ref.upper.value, ref.upper.kind, ref.upper.source,
                     ref.measured.get("at", ""), ref.measured.get("provenance.git_commit", ""),
                     note])
    ctx.page.heading("References (normalisation)")
    uppers = upper_reference_text(ctx)
    ctx.page.text("Scores are normalised per env against fixed references that do not depend "
                  "on the compared runs: the uniform-random policy's mean return (measured by "
                  "`lle-service references`, fixed seeds) and an upper reference, of the kind "
                  "in column upper_kind: maximum, the env's maximum return where its reward "
                  "bounds it, or published, where the return has no useful bound, a published "
                  "score of a competent SAC at the budget its source states (upper_source; a "
                  "normalised score above 1 beats it)."
                  + (f" Here 1 is {uppers}." if uppers else "")
                  + " Min-max over the compared runs is never used. Envs without references "
                  "are aggregated only within the env, on raw scores.", note=True)
    raw_only = [env for env in ctx.envs if ctx.references.get(env) is None]
    if raw_only:
        ctx.page.warning(f"Not normalised, aggregated only within the env (raw scores): "
                         f"{', '.join(raw_only)}.")
    ctx.page.table(header, rows, write_csv(ctx.table("references.csv"), header, rows))


# ---- curves ----------------------------------------------------------------------------


def is_evaluation(metric: str) -> bool:
    """Evaluation metrics are drawn at their evaluated steps only (no interpolation)."""
    return metric.startswith("eval/")


def env_curves(ctx: ReportContext, env: str, metric: str) -> list[Curve]:
    """The env's curves of ``metric``, one per variant, on one set of steps."""
    entries = [e for e in ctx.in_env(env) if metric in e.run.history]
    if not entries:
        return []
    series = [e.run.history[metric] for e in entries]
    if is_evaluation(metric):
        grid, stats_of = logged_steps(series), evaluation_curve_stats
    else:
        grid, stats_of = common_grid(series, ctx.options.grid_points), curve_stats
    return [
        Curve(label, group[0].run.method, len(group),
              stats_of([e.run.history[metric] for e in group], grid))
        for label, group in group_by(entries, lambda e: e.variant).items()
    ]


def curve_rows(env: str, metric: str, curves: list[Curve]) -> list[list[object]]:
    return [
        [env, metric, c.label, c.method, float(step), int(n), float(mean), float(se),
         small_n_label(int(n))]
        for c in curves
        for step, n, mean, se in zip(c.stats.grid, c.stats.n, c.stats.mean, c.stats.se)
        if n > 0
    ]


def curves_section(ctx: ReportContext) -> dict[str, list[Curve]]:
    """Per env: the headline evaluation curve, the success rate where logged, and the
    training return as a secondary curve; returns the headline metric's curves per env."""
    metric = ctx.options.metric
    metrics = [metric]
    success = success_metric_for(metric)
    if success:
        metrics.append(success)
    if metric != TRAINING_METRIC:
        metrics.append(TRAINING_METRIC)
    ctx.page.heading("Learning curves")
    ctx.page.text(f"Headline: {metric}" + (" (deterministic policy, drawn at the evaluated "
                  "steps only)" if is_evaluation(metric) else "")
                  + f"; {TRAINING_METRIC} (stochastic policy, exploration) is secondary. "
                  f"Lines: mean over runs; shaded: +-1 standard error, drawn only where n >= "
                  f"{MIN_RUNS}; n = runs per line.", note=True)
    rows: list[list[object]] = []
    by_env: dict[str, list[Curve]] = {}
    for env in ctx.envs:
        ctx.page.heading(env, 3)
        for m in metrics:
            curves = env_curves(ctx, env, m)
            if not curves:
                continue
            if m == metric:
                by_env[env] = curves
            small = [c.label for c in curves if not enough_runs(c.runs)]
            if small and m == metric:
                ctx.page.warning(f"{env}: fewer than {MIN_RUNS} runs for {', '.join(small)}: "
                                 "no error band, the mean of so few runs is not an estimate.")
            rows += curve_rows(env, m, curves)
            secondary = " (secondary)" if m == TRAINING_METRIC and m != metric else ""
            path = curves_figure([(env, curves)], ctx.colours, metric_label(m),
                                 f"{env}: {m}{secondary}",
                                 ctx.figure(f"curves_{slug(env)}_{slug(m)}.png"),
                                 markers=is_evaluation(m))
            ctx.page.image(path, f"{env} {m}")
    header = ["env", "metric", "variant", "method", "step", "n", "mean", "se", "small_n"]
    ctx.page.csv_link(write_csv(ctx.table("curves.csv"), header, rows))
    return by_env


def ablation_section(ctx: ReportContext, curves_by_env: dict[str, list[Curve]]) -> None:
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
            figures.append(curves_figure(panels, ctx.colours, metric_label(ctx.options.metric),
                                         f"Ablations on {env}",
                                         ctx.figure(f"ablations_{slug(env)}.png"),
                                         markers=is_evaluation(ctx.options.metric)))
    if figures:
        ctx.page.heading("Ablations")
        for path in figures:
            ctx.page.image(path, path.stem)


# ---- final scores ----------------------------------------------------------------------


def final_scores(ctx: ReportContext, metric: str | None = None) -> list[FinalScore]:
    """Every entry's score at its env's final budget, raw and (referenced envs) normalised."""
    metric = metric or ctx.options.metric
    out: list[FinalScore] = []
    for env in ctx.envs:
        entries = [e for e in ctx.in_env(env) if metric in e.run.history]
        if not entries:
            continue
        budget = final_budget([e.run.history[metric] for e in entries])
        ref = ctx.references.get(env) if metric == ctx.options.metric else None
        for e in entries:
            raw = value_at(e.run.history[metric], budget)
            out.append(FinalScore(e, budget, raw, ref.normalize(raw) if ref else None,
                                  not logged_at(e.run.history[metric], budget)))
    return out


def _estimate_cells(estimates: dict[str, IntervalEstimate], names: tuple[str, ...]) -> list[float]:
    return [v for name in names for v in (estimates[name].point, estimates[name].low,
                                          estimates[name].high)]


def _estimate_header(names: tuple[str, ...]) -> list[str]:
    return [f"{name}{suffix}" for name in names for suffix in ("", "_ci_low", "_ci_high")]


def final_scores_section(ctx: ReportContext, scores: list[FinalScore],
                         success: list[FinalScore]) -> list[dict[str, object]]:
    """Per run (CSV) and per env x variant: IQM, median, mean of the raw final scores with
    stratified-bootstrap CIs within the env, and where referenced the normalised IQM and
    mean with their CIs.
    Returns the headline metric's per-env rows (the page's summary shows them)."""
    opts = ctx.options
    header = ["env", "variant", "method", "seed", "run_id", "metric", "budget_step", "score",
              "normalized_score", "interpolated"]
    rows = [[s.entry.run.env, s.entry.variant, s.entry.run.method, s.entry.run.seed,
             s.entry.run.run_id, metric, s.budget, s.raw,
             np.nan if s.normalized is None else s.normalized, "yes" if s.interpolated else "no"]
            for metric, group in ((opts.metric, scores), (success_metric_for(opts.metric), success))
            for s in group]
    path = write_csv(ctx.table("final_scores.csv"), header, rows)
    ctx.page.heading("Final scores per env")
    ctx.page.text(f"{opts.metric} at each env's final budget (the smallest last logged step of "
                  "its runs; a run without a point exactly there is interpolated between its "
                  "two nearest, see final_scores.csv). Per env and variant: IQM, median and mean "
                  f"over runs with stratified-bootstrap 95% CIs ({opts.bootstrap_reps} reps, "
                  f"seed {opts.bootstrap_seed}), and for envs with references the IQM and mean "
                  "of the normalised scores (the raw estimates and CIs normalised: the map is "
                  f"affine); highlighted rows have n < {MIN_RUNS} runs and their CIs are not "
                  "meaningful.", note=True)
    headline: list[dict[str, object]] = []
    for title, metric, group in (("", opts.metric, scores),
                                 ("success rate: ", success_metric_for(opts.metric), success)):
        if not group:
            continue
        table_rows, marks = per_env_rows(ctx, group)
        table_header = ["env", "variant", "n", "budget_step", *_estimate_header(RAW_AGGREGATES),
                        *_estimate_header(NORMALIZED_PER_ENV), "small_n"]
        if not title:
            headline = [dict(zip(table_header, row)) for row in table_rows]
        name = "final_scores_per_env.csv" if not title else "final_success_per_env.csv"
        if title:
            ctx.page.heading(f"Final {metric} per env", 3)
        ctx.page.table(table_header, table_rows,
                       write_csv(ctx.table(name), table_header, table_rows), marks)
    ctx.page.csv_link(path)
    return headline


def per_env_rows(ctx: ReportContext, scores: list[FinalScore]) -> tuple[list[list[object]],
                                                                       list[bool]]:
    opts = ctx.options
    rows, marks = [], []
    for (env, variant), group in group_by(scores, lambda s: (s.entry.run.env,
                                                             s.entry.variant)).items():
        values = np.array([[s.raw] for s in group])
        est = aggregate_estimates(values, RAW_AGGREGATES, reps=opts.bootstrap_reps,
                                  seed=opts.bootstrap_seed)
        ref = ctx.references.get(env) if group[0].normalized is not None else None
        rows.append([env, variant, len(group), group[0].budget,
                     *_estimate_cells(est, RAW_AGGREGATES),
                     *_normalized_cells(est, ref), small_n_label(len(group))])
        marks.append(not enough_runs(len(group)))
    return rows, marks


#: The per-env table's normalised estimates (columns name, name_ci_low, name_ci_high).
NORMALIZED_PER_ENV = ("normalized_iqm", "normalized_mean")


def normalized_estimate(est: IntervalEstimate, ref: ReferenceEntry) -> IntervalEstimate:
    """A raw estimate and CI in normalised units. Normalisation is affine, and the IQM, the
    mean and a percentile CI commute with an affine map (its ends swap if the slope is
    negative): the same numbers as a bootstrap of the normalised scores with the same seed."""
    ends = sorted((float(ref.normalize(est.low)), float(ref.normalize(est.high))))
    return IntervalEstimate(float(ref.normalize(est.point)), ends[0], ends[1])


def _normalized_cells(est: dict[str, IntervalEstimate],
                      ref: ReferenceEntry | None) -> list[float]:
    if ref is None:
        return [np.nan] * 3 * len(NORMALIZED_PER_ENV)
    return _estimate_cells({f"normalized_{name}": normalized_estimate(est[name], ref)
                            for name in ("iqm", "mean")}, NORMALIZED_PER_ENV)


def variant_matrix(scores: list[FinalScore], envs: list[str], *,
                   normalized: bool) -> tuple[np.ndarray, list[int]]:
    """(seeds x envs) final scores of one variant (seeds present in every env)."""
    return score_matrix({(s.entry.run.env, s.entry.run.seed):
                         (s.normalized if normalized else s.raw)
                         for s in scores if s.entry.run.env in envs}, envs)


# ---- aggregates across envs ------------------------------------------------------------


def _by_variant(scores: list[FinalScore]) -> dict[str, list[FinalScore]]:
    return group_by(sorted(scores, key=lambda s: s.entry.variant), lambda s: s.entry.variant)


def aggregate_section(ctx: ReportContext, scores: list[FinalScore]) -> list[dict[str, object]]:
    """rliable IQM, median, mean and optimality gap of the normalised final scores across
    the referenced envs, per variant; and the performance profiles. Returns the rows of
    aggregates.csv (the page's summary shows them)."""
    opts = ctx.options
    referenced = ctx.referenced_envs
    ctx.page.heading("Aggregate performance across envs (rliable)")
    if not referenced:
        ctx.page.warning("No env has fixed references (or --normalize none): nothing is "
                         "aggregated across envs; see the per-env final scores above.")
        return []
    normalised = [s for s in scores if s.normalized is not None]
    by_variant = _by_variant(normalised)
    rows, marks, figure_rows, matrices = [], [], [], {}
    for variant, group in by_variant.items():
        envs = sorted({s.entry.run.env for s in group})
        matrix, seeds = variant_matrix(group, envs, normalized=True)
        if not seeds:
            continue
        est = aggregate_estimates(matrix, AGGREGATES, reps=opts.bootstrap_reps,
                                  seed=opts.bootstrap_seed)
        method = group[0].entry.run.method
        rows.append([variant, method, len(envs), " ".join(envs), len(seeds),
                     *_estimate_cells(est, AGGREGATES), small_n_label(len(seeds))])
        marks.append(not enough_runs(len(seeds)))
        figure_rows.append(IntervalRow(variant, method, len(seeds), est))
        matrices[variant] = (method, matrix)
    header = ["variant", "method", "envs", "env_names", "runs_per_env",
              *_estimate_header(AGGREGATES), "small_n"]
    ctx.page.text(f"Normalised final scores ((score - random) / (upper - random) per env) of "
                  f"the envs with references ({', '.join(referenced)}) as a runs x envs matrix "
                  "per variant (runs: the seeds present in all of its envs); IQM, median, mean "
                  "and optimality gap (1 - mean(min(score, 1))) with stratified-bootstrap 95% "
                  f"CIs ({opts.bootstrap_reps} reps, seed {opts.bootstrap_seed}). A variant is "
                  "aggregated over the envs it ran in (column env_names).", note=True)
    if any(marks):
        ctx.page.warning(f"Highlighted variants have fewer than {MIN_RUNS} runs per env: their "
                         "CIs are not meaningful (drawn hatched).")
    ctx.page.table(header, rows, write_csv(ctx.table("aggregates.csv"), header, rows), marks)
    if figure_rows:
        ctx.page.image(interval_figure(figure_rows, AGGREGATES, ctx.colours,
                                       "normalised final score",
                                       f"Across {', '.join(referenced)}",
                                       ctx.figure("aggregates.png")), "aggregates")
        profile_section(ctx, matrices)
    return [dict(zip(header, row)) for row in rows]


def profile_section(ctx: ReportContext, matrices: dict[str, tuple[str, np.ndarray]]) -> None:
    """Score-distribution performance profiles of the normalised final scores."""
    opts = ctx.options
    pooled = np.concatenate([m.ravel() for _, m in matrices.values()])
    taus = np.linspace(min(0.0, float(pooled.min())), max(1.0, float(pooled.max())), 81)
    lines, rows = [], []
    for variant, (method, matrix) in matrices.items():
        profile, low, high = performance_profile(matrix, taus, reps=opts.bootstrap_reps,
                                                 seed=opts.bootstrap_seed)
        lines.append(ProfileLine(variant, method, matrix.shape[0], profile, low, high))
        rows += [[variant, float(t), float(p), float(lo), float(hi), matrix.shape[0],
                  small_n_label(matrix.shape[0])]
                 for t, p, lo, hi in zip(taus, profile, low, high)]
    header = ["variant", "tau", "fraction_above", "ci_low", "ci_high", "runs_per_env", "small_n"]
    ctx.page.heading("Performance profiles", 3)
    ctx.page.text("Fraction of runs x envs whose normalised final score exceeds tau (rliable "
                  f"score distributions), 95% CI bands only where n >= {MIN_RUNS}.", note=True)
    ctx.page.image(profile_figure(taus, lines, ctx.colours, "Performance profiles",
                                  ctx.figure("performance_profiles.png")), "performance profiles")
    ctx.page.csv_link(write_csv(ctx.table("performance_profiles.csv"), header, rows))


# ---- IQM sample-efficiency curves -------------------------------------------------------


def _efficiency_line(ctx: ReportContext, label: str, method: str, group: list[Entry],
                     envs: list[str], transform: dict[str, object] | None
                     ) -> EfficiencyLine | None:
    """IQM over runs x envs at the steps every run of ``group`` evaluated (None if none)."""
    metric = ctx.options.metric
    runs = [e for e in group if metric in e.run.history and e.run.env in envs]
    if not runs:
        return None
    steps = shared_steps([e.run.history[metric] for e in runs])
    seeds = sorted(set.intersection(*({e.run.seed for e in runs if e.run.env == env}
                                      for env in envs)))
    if steps.size == 0 or not seeds:
        return None
    of = {(e.run.env, e.run.seed): e.run.history[metric] for e in runs}
    scores = np.empty((len(seeds), len(envs), steps.size))
    for i, seed in enumerate(seeds):
        for j, env in enumerate(envs):
            values = np.array([value_at(of[(env, seed)], s) for s in steps])
            ref = transform.get(env) if transform else None
            scores[i, j] = ref.normalize(values) if ref is not None else values
    point, low, high = iqm_curve(scores, reps=ctx.options.bootstrap_reps,
                                 seed=ctx.options.bootstrap_seed)
    return EfficiencyLine(label, method, len(seeds), steps, point, low, high)


def sample_efficiency_section(ctx: ReportContext) -> None:
    """IQM sample-efficiency curves: per env on raw evaluation returns, and across the
    referenced envs on normalised ones."""
    metric = ctx.options.metric
    if not is_evaluation(metric):
        return
    panels: list[tuple[str, list[EfficiencyLine]]] = []
    for env in ctx.envs:
        lines = [line for label, group in group_by(ctx.in_env(env), lambda e: e.variant).items()
                 if (line := _efficiency_line(ctx, label, group[0].run.method, group, [env],
                                              None)) is not None]
        if lines:
            panels.append((f"{env} (raw)", lines))
    referenced = ctx.referenced_envs
    normalised: list[EfficiencyLine] = []
    if referenced:
        entries = [e for e in ctx.entries if e.run.env in referenced]
        for label, group in group_by(sorted(entries, key=lambda e: e.variant),
                                     lambda e: e.variant).items():
            envs = sorted({e.run.env for e in group})
            line = _efficiency_line(ctx, label, group[0].run.method, group, envs,
                                    ctx.references)
            if line is not None:
                normalised.append(line)
    if not panels:
        return
    rows = [[title, line.label, float(step), line.n, float(p), float(lo), float(hi),
             small_n_label(line.n)]
            for title, lines in [*panels, ("normalised", normalised)] for line in lines
            for step, p, lo, hi in zip(line.steps, line.point, line.low, line.high)]
    ctx.page.heading("IQM sample-efficiency curves")
    ctx.page.text(f"IQM over runs (x envs) of {metric} at the steps every run of a variant "
                  "evaluated, with stratified-bootstrap 95% CIs (bands only where n >= "
                  f"{MIN_RUNS}). Per env on raw returns; across the referenced envs on "
                  "normalised returns.", note=True)
    ctx.page.image(sample_efficiency_figure(panels, ctx.colours, metric_label(metric),
                                            ctx.figure("sample_efficiency_per_env.png")),
                   "IQM sample efficiency per env")
    if normalised:
        ctx.page.image(sample_efficiency_figure(
            [(f"across {', '.join(referenced)} (normalised)", normalised)], ctx.colours,
            f"normalised evaluation return (0: random, 1: {upper_reference_label(ctx)})",
            ctx.figure("sample_efficiency_normalised.png")), "IQM sample efficiency normalised")
    header = ["panel", "variant", "step", "runs_per_env", "iqm", "ci_low", "ci_high", "small_n"]
    ctx.page.csv_link(write_csv(ctx.table("sample_efficiency.csv"), header, rows))


# ---- env steps to a fraction of sac's final level ----------------------------------------


@dataclass(frozen=True)
class LevelTarget:
    """An env's steps-to-level baseline: the sac variant, its runs, the IQM of their
    normalised final scores and the env's final budget."""

    env: str
    baseline: str
    runs: int
    final_iqm: float
    budget: float


def level_targets(ctx: ReportContext, scores: list[FinalScore]
                  ) -> tuple[dict[str, LevelTarget], list[str]]:
    """Per env with references: the baseline (:data:`BASELINE_METHOD`) variant's final IQM
    of normalised scores; and a note for every env that has no target, saying why."""
    iqm = aggregate_functions()["iqm"]
    targets: dict[str, LevelTarget] = {}
    notes: list[str] = []
    for env in ctx.envs:
        in_env = [s for s in scores if s.entry.run.env == env and s.normalized is not None]
        if not in_env:
            # A fraction of a raw return is no level: returns can be negative (Pendulum).
            notes.append(f"{env}: no fixed references, so no normalised level to reach")
            continue
        baselines = sorted({s.entry.variant for s in in_env
                            if s.entry.run.method == BASELINE_METHOD})
        if len(baselines) != 1:
            notes.append(f"{env}: " + (f"no {BASELINE_METHOD} run" if not baselines else
                                       f"several {BASELINE_METHOD} variants "
                                       f"({', '.join(baselines)}): no single baseline"))
            continue
        values = [s.normalized for s in in_env if s.entry.variant == baselines[0]]
        final = float(iqm(np.array(values, dtype=float)[:, None]))
        if not final > 0:
            notes.append(f"{env}: {baselines[0]}'s final IQM normalised score is {final:.3g}, "
                         "no better than the random policy: no level to reach")
            continue
        targets[env] = LevelTarget(env, baselines[0], len(values), final, in_env[0].budget)
    return targets, notes


def run_crossings(ctx: ReportContext, target: LevelTarget, level: float
                  ) -> list[tuple[Entry, Crossing]]:
    """Every run of the env with its first evaluated step at or above ``level`` (normalised),
    censored at the env's final budget."""
    ref = ctx.references[target.env]
    metric = ctx.options.metric
    assert ref is not None
    return [(e, first_crossing(Series(e.run.history[metric].steps,
                                      ref.normalize(e.run.history[metric].values)),
                               level, target.budget))
            for e in ctx.in_env(target.env) if metric in e.run.history]


def _censoring_note(censored: int, total: int) -> str:
    if not censored:
        return ""
    if iqm_unaffected_by_censoring(censored, total):
        return f"{censored} of {total} censored (in the trimmed quarter: IQM exact)"
    return (f"{censored} of {total} censored (more than a quarter: the IQM is a lower "
            "bound)")


def steps_to_level_section(ctx: ReportContext, scores: list[FinalScore]
                           ) -> list[dict[str, object]]:
    """Env steps each variant needs to reach each fraction of sac's final level, per env
    (env steps) and across envs (fraction of each env's budget), IQM over runs with
    stratified-bootstrap CIs; censored runs count at the budget. Returns the across-envs
    rows (the page's summary shows them)."""
    opts = ctx.options
    if not is_evaluation(opts.metric) or not opts.level_fractions:
        return []
    targets, notes = level_targets(ctx, scores)
    ctx.page.heading(f"Env steps to a fraction of {BASELINE_METHOD}'s final level")
    fractions = ", ".join(f"{f:g}" for f in opts.level_fractions)
    ctx.page.text(
        f"Per env with references: the level = fraction ({fractions}) x the IQM of "
        f"{BASELINE_METHOD}'s normalised final scores; per run, the first evaluated env step "
        f"(at most the env's final budget) at which its normalised {opts.metric} is at or "
        "above the level. A run that never gets there is censored: it counts as the budget, "
        "the largest possible value, so the IQM (which drops the top quarter) is unchanged by "
        "censoring while at most a quarter of the runs are censored, and a lower bound beyond "
        "(marked). Per env: IQM over runs of the env steps; across envs: IQM over runs x envs "
        "of the steps as a fraction of each env's budget (1 = censored); stratified-bootstrap "
        f"95% CIs ({opts.bootstrap_reps} reps).", note=True)
    for line in notes:
        ctx.page.text(f"no level: {line}", note=True)
    if not targets:
        return []
    run_rows: list[list[object]] = []
    env_rows: list[list[object]] = []
    env_marks: list[bool] = []
    # (fraction, variant) -> {(env, seed): (fraction of budget, censored)}
    pooled: dict[tuple[float, str], dict[tuple[str, int], tuple[float, bool]]] = {}
    methods: dict[str, str] = {}
    for env, target in targets.items():
        ref = ctx.references[env]
        assert ref is not None and ref.upper.value is not None
        for fraction in opts.level_fractions:
            level = fraction * target.final_iqm
            raw_level = ref.random.return_mean + level * (ref.upper.value
                                                          - ref.random.return_mean)
            crossings = run_crossings(ctx, target, level)
            for variant, group in group_by(crossings, lambda c: c[0].variant).items():
                methods[variant] = group[0][0].run.method
                steps = np.array([[c.step] for _, c in group])
                censored = sum(c.censored for _, c in group)
                est = aggregate_estimates(steps, ("iqm",), reps=opts.bootstrap_reps,
                                          seed=opts.bootstrap_seed)["iqm"]
                env_rows.append([env, fraction, level, raw_level, variant, len(group),
                                 len(group) - censored, censored, target.budget, est.point,
                                 est.low, est.high, _censoring_note(censored, len(group)),
                                 small_n_label(len(group))])
                env_marks.append(not enough_runs(len(group)))
                for e, c in group:
                    run_rows.append([env, fraction, level, raw_level, variant, e.run.method,
                                     e.run.seed, e.run.run_id, target.budget, c.step,
                                     "yes" if c.censored else "no"])
                    pooled.setdefault((fraction, variant), {})[(env, e.run.seed)] = (
                        c.step / target.budget, c.censored)
    across_rows: list[list[object]] = []
    figure: dict[str, dict[str, IntervalEstimate]] = {}
    sizes: dict[str, int] = {}
    for (fraction, variant), values in sorted(pooled.items(), key=lambda kv: (kv[0][1],
                                                                              kv[0][0])):
        envs = sorted({env for env, _ in values})
        matrix, seeds = score_matrix({k: v[0] for k, v in values.items()}, envs)
        if not seeds:
            continue
        censored = sum(values[(env, seed)][1] for env in envs for seed in seeds)
        total = len(envs) * len(seeds)
        est = aggregate_estimates(matrix, ("iqm",), reps=opts.bootstrap_reps,
                                  seed=opts.bootstrap_seed)["iqm"]
        across_rows.append([fraction, variant, methods[variant], len(envs), " ".join(envs),
                            len(seeds), total - censored, censored, est.point, est.low,
                            est.high, _censoring_note(censored, total),
                            small_n_label(len(seeds))])
        figure.setdefault(variant, {})[_level_name(fraction)] = est
        sizes[variant] = min(sizes.get(variant, len(seeds)), len(seeds))
    run_header = ["env", "fraction", "level_normalized", "level_raw", "variant", "method",
                  "seed", "run_id", "budget_step", "step", "censored"]
    env_header = ["env", "fraction", "level_normalized", "level_raw", "variant", "runs",
                  "reached", "censored", "budget_step", "iqm_steps", "iqm_steps_ci_low",
                  "iqm_steps_ci_high", "censoring", "small_n"]
    across_header = ["fraction", "variant", "method", "envs", "env_names", "runs_per_env",
                     "reached", "censored", "iqm_budget_fraction",
                     "iqm_budget_fraction_ci_low", "iqm_budget_fraction_ci_high", "censoring",
                     "small_n"]
    ctx.page.heading("Per env (env steps)", 3)
    ctx.page.table(env_header, env_rows,
                   write_csv(ctx.table("steps_to_level_per_env.csv"), env_header, env_rows),
                   env_marks)
    ctx.page.heading("Across envs (fraction of each env's budget)", 3)
    ctx.page.table(across_header, across_rows,
                   write_csv(ctx.table("steps_to_level.csv"), across_header, across_rows),
                   [not enough_runs(int(r[5])) for r in across_rows])
    if figure:
        rows = [IntervalRow(v, methods[v], sizes[v], est) for v, est in figure.items()]
        names = [_level_name(f) for f in opts.level_fractions
                 if all(_level_name(f) in r.estimates for r in rows)]
        if names:
            ctx.page.image(interval_figure(
                rows, names, ctx.colours,
                "env steps to the level / env budget (lower is better; 1: censored)",
                f"Env steps to a fraction of {BASELINE_METHOD}'s final IQM, across "
                f"{', '.join(targets)}", ctx.figure("steps_to_level.png")), "steps to level")
    ctx.page.csv_link(write_csv(ctx.table("steps_to_level_runs.csv"), run_header, run_rows))
    return [dict(zip(across_header, row)) for row in across_rows]


def _level_name(fraction: float) -> str:
    return f"{fraction:g} x {BASELINE_METHOD} final IQM"


# ---- power: the smallest difference the design could detect -----------------------------


def _power_row(ctx: ReportContext, by_variant: dict[str, list[FinalScore]], x: str, y: str,
               scope: str, envs: list[str], normalized: bool,
               iqm_of: dict[tuple[str, tuple[str, ...], bool], IntervalEstimate]
               ) -> list[object] | None:
    """One comparison's minimum detectable differences over ``envs`` (None below 2 runs)."""
    opts = ctx.options
    (mx, sx), (my, sy) = (variant_matrix(by_variant[x], envs, normalized=normalized),
                          variant_matrix(by_variant[y], envs, normalized=normalized))
    if len(sx) < 2 or len(sy) < 2:
        return None
    iqm = []
    for variant, matrix in ((x, mx), (y, my)):
        key = (variant, tuple(envs), normalized)
        if key not in iqm_of:
            iqm_of[key] = aggregate_estimates(matrix, ("iqm",), reps=opts.bootstrap_reps,
                                              seed=opts.bootstrap_seed)["iqm"]
        iqm.append(iqm_of[key])
    se_mean, df = mean_difference_se(mx, my)
    se_iqm = float(np.hypot(*(se_from_ci(e.low, e.high) for e in iqm)))
    spread = [float(np.sqrt(np.var(m, axis=0, ddof=1).mean())) for m in (mx, my)]
    return [scope, " ".join(envs), "normalised" if normalized else "raw", x, y, len(sx),
            len(sy), *spread, float(mx.mean() - my.mean()),
            minimum_detectable_difference(se_mean, df), df, iqm[0].point - iqm[1].point,
            minimum_detectable_difference(se_iqm), small_n_label(min(len(sx), len(sy)))]


POWER_HEADER = ["scope", "env_names", "scale", "x", "y", "runs_x", "runs_y", "sd_x", "sd_y",
                "observed_mean_difference", "mdd_mean", "df_mean", "observed_iqm_difference",
                "mdd_iqm", "small_n"]


def power_sentence(row: dict[str, object]) -> str:
    """The power paragraph's sentence of one row of power.csv."""
    return (f"{row['x']} vs {row['y']} ({row['scope']}, {row['runs_x']} vs {row['runs_y']} "
            f"seeds per env, {row['scale']} final scores): at the observed spread (SD "
            f"{float(row['sd_x']):.3g} vs {float(row['sd_y']):.3g}) this design detects a "
            f"true difference in mean of {float(row['mdd_mean']):.3g} or more, and in IQM of "
            f"about {float(row['mdd_iqm']):.3g} or more, with {POWER:.0%} power (two-sided, "
            f"alpha = {POWER_ALPHA:g}); observed differences: mean "
            f"{float(row['observed_mean_difference']):.3g}, IQM "
            f"{float(row['observed_iqm_difference']):.3g}.")


def power_section(ctx: ReportContext, scores: list[FinalScore]) -> list[dict[str, object]]:
    """Per comparison of sac_lle with another variant, per env and across the referenced
    envs they share: the smallest true difference in mean and in IQM of the final scores the
    design detects with :data:`POWER` at two-sided :data:`POWER_ALPHA`, from the observed
    per-method standard deviations and seeds. Returns the rows of power.csv."""
    by_variant = _by_variant(scores)
    referenced = set(ctx.referenced_envs)
    rows: list[list[object]] = []
    iqm_of: dict[tuple[str, tuple[str, ...], bool], IntervalEstimate] = {}
    for x, y, envs in comparisons(by_variant):
        scopes = [(env, [env], env in referenced) for env in envs]
        shared = [env for env in envs if env in referenced]
        if len(shared) > 1:
            scopes.append(("across envs", shared, True))
        for scope, scope_envs, normalized in scopes:
            row = _power_row(ctx, by_variant, x, y, scope, scope_envs, normalized, iqm_of)
            if row is not None:
                rows.append(row)
    if not rows:
        return []
    ctx.page.heading("Power: the smallest detectable difference")
    ctx.page.text(
        f"How large a true difference in final score this design (its seeds per method) "
        f"detects with {POWER:.0%} power in a two-sided test at alpha = {POWER_ALPHA:g}, at "
        "the observed spread; normalised scores where the env has references, raw ones "
        "elsewhere. Mean: Welch's t-test of the difference of the (across-env) means, its "
        "standard error from each method's per-env sample SD (ddof = 1) and seeds, "
        "Welch-Satterthwaite degrees of freedom, the detectable difference solved from the "
        "noncentral t distribution (columns sd_*: root mean square over envs of the per-env "
        "SDs). IQM: a z-test with each IQM's standard error read off its stratified-bootstrap "
        "95% CI (width / 3.92), an approximation. A difference below mdd_* that the data "
        "show no evidence for is not evidence of no difference.", note=True)
    across = [r for r in rows if r[0] == "across envs"] or rows
    for row in across:
        ctx.page.text(power_sentence(dict(zip(POWER_HEADER, row))))
    ctx.page.table(POWER_HEADER, rows, write_csv(ctx.table("power.csv"), POWER_HEADER, rows),
                   [bool(r[-1]) for r in rows])
    return [dict(zip(POWER_HEADER, row)) for row in rows]


# ---- probability of improvement --------------------------------------------------------


def comparisons(by_variant: dict[str, list[FinalScore]]) -> list[tuple[str, str, list[str]]]:
    """(sac_lle variant, other variant, their common envs) for every pair the report
    compares (probability of improvement, power), in variant order."""
    envs_of = {v: sorted({s.entry.run.env for s in group}) for v, group in by_variant.items()}
    return [(x, y, envs) for x, x_scores in by_variant.items()
            if x_scores[0].entry.run.method == PROPOSED_METHOD
            for y, y_scores in by_variant.items()
            if y_scores[0].entry.run.method != PROPOSED_METHOD
            and (envs := sorted(set(envs_of[x]) & set(envs_of[y])))]


def _improvement(ctx: ReportContext, x_scores: list[FinalScore], y_scores: list[FinalScore],
                 envs: list[str]) -> tuple[IntervalEstimate, int, int, str, bool] | None:
    """P(X > Y) over ``envs`` with its runs per env and its warning ('' if none); None if
    either variant has no seed in all of ``envs``."""
    (mx, sx), (my, sy) = (variant_matrix(x_scores, envs, normalized=False),
                          variant_matrix(y_scores, envs, normalized=False))
    if not sx or not sy:
        return None
    est = probability_of_improvement(mx, my, reps=ctx.options.bootstrap_reps,
                                     seed=ctx.options.bootstrap_seed)
    n = min(len(sx), len(sy))
    uninformative = est.low <= 1e-9 and est.high >= 1 - 1e-9
    note = small_n_label(n)
    if uninformative:
        note = (note + "; " if note else "") + "CI covers [0, 1]: no information"
    return est, len(sx), len(sy), note, enough_runs(n) and not uninformative


def improvement_section(ctx: ReportContext, scores: list[FinalScore]) -> list[dict[str, object]]:
    """P(sac_lle variant > other variant) on raw final scores over their common envs, and
    per env where they share more than one. Returns the rows of
    probability_of_improvement.csv (the page's summary shows them)."""
    by_variant = _by_variant(scores)
    rows, marks, figure_rows, warnings, env_rows = [], [], [], [], []
    for x, y, envs in comparisons(by_variant):
        result = _improvement(ctx, by_variant[x], by_variant[y], envs)
        if result is None:
            continue
        est, nx, ny, note, meaningful = result
        if note:
            warnings.append(f"P({x} > {y}) = {est.point:.2f} with CI [{est.low:.2f}, "
                            f"{est.high:.2f}] from {nx} vs {ny} run(s) per env: {note}.")
        rows.append([x, y, len(envs), nx, ny, est.point, est.low, est.high, note])
        marks.append(bool(note))
        figure_rows.append((f"P({x} > {y})", est, meaningful))
        for env in envs if len(envs) > 1 else []:
            one = _improvement(ctx, by_variant[x], by_variant[y], [env])
            if one is not None:
                env_rows.append([env, x, y, one[1], one[2], one[0].point, one[0].low,
                                 one[0].high, one[3]])
    if not rows:
        return []
    header = ["x", "y", "envs", "runs_x", "runs_y", "probability_of_improvement", "ci_low",
              "ci_high", "warning"]
    ctx.page.heading("Probability of improvement")
    ctx.page.text("P(X > Y): per env, the probability that a run of X has a higher final score "
                  "than a run of Y (Mann-Whitney, ties 1/2), averaged over the common envs; "
                  "rank based, so computed on raw scores over every common env. 95% stratified "
                  "independent-samples bootstrap CIs.", note=True)
    for line in warnings:
        ctx.page.warning(line)
    ctx.page.table(header, rows,
                   write_csv(ctx.table("probability_of_improvement.csv"), header, rows), marks)
    if env_rows:
        env_header = ["env", "x", "y", "runs_x", "runs_y", "probability_of_improvement",
                      "ci_low", "ci_high", "warning"]
        ctx.page.heading("Per env", 3)
        ctx.page.table(env_header, env_rows,
                       write_csv(ctx.table("probability_of_improvement_per_env.csv"),
                                 env_header, env_rows), [bool(r[-1]) for r in env_rows])
    ctx.page.image(improvement_figure(figure_rows, ctx.colours[PROPOSED_METHOD],
                                      ctx.figure("probability_of_improvement.png")),
                   "probability of improvement")
    return [dict(zip(header, row)) for row in rows]


# ---- sensitivity, compute, notes -------------------------------------------------------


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


def sensitivity_section(ctx: ReportContext, scores: list[FinalScore]) -> None:
    """Final score (mean, SE over runs) against each swept value."""
    rows: list[list[object]] = []
    marks: list[bool] = []
    figures = []
    for env in ctx.envs:
        panels: dict[str, list[SensitivityLine]] = {}
        for (group_env, method), params in sorted(ctx.swept.items()):
            if group_env != env or not params:
                continue
            group = [s for s in scores if s.entry.run.env == env and s.entry.run.method == method]
            for param, (values, stats, counts) in sensitivity_lines(group, params).items():
                rows += [[env, method, param, v, n, m, se, small_n_label(n)]
                         for v, (m, se), n in zip(values, stats, counts)]
                marks += [not enough_runs(n) for n in counts]
                panels.setdefault(param, []).append(SensitivityLine(
                    method, values, [m for m, _ in stats], [se for _, se in stats], counts))
        if panels:
            figures.append(sensitivity_figure(panels, ctx.colours,
                                              f"final {metric_label(ctx.options.metric)}",
                                              f"Sensitivity on {env}",
                                              ctx.figure(f"sensitivity_{slug(env)}.png")))
    if not rows:
        return
    header = ["env", "method", "param", "value", "runs", "mean", "se", "small_n"]
    ctx.page.heading("Hyperparameter sensitivity")
    ctx.page.text("Final score against each swept value (mean and standard error over the "
                  "runs with that value, pooled over the other swept values; error bars only "
                  f"where n >= {MIN_RUNS}).", note=True)
    for path in figures:
        ctx.page.image(path, path.stem)
    ctx.page.table(header, rows, write_csv(ctx.table("sensitivity.csv"), header, rows), marks)


def compute_section(ctx: ReportContext) -> None:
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


def notes_section(ctx: ReportContext) -> None:
    opts = ctx.options
    ctx.page.heading("Definitions")
    for line in (
        "Evaluation curves: at each evaluated step, the mean over the runs that evaluated "
        "there (never interpolated). Dense curves (training return): per env, "
        f"{opts.grid_points} evenly spaced env steps from the earliest first to the latest "
        "last logged step; each run is linearly interpolated only inside its own logged "
        "range (never extrapolated), so n can vary along the grid.",
        "Standard error: sample standard deviation (ddof = 1) over the runs covering a point "
        f"divided by sqrt(n); bands are drawn only where n >= {MIN_RUNS}.",
        f"Small n: a cell with fewer than {MIN_RUNS} runs (per env) is highlighted in every "
        "table, hatched or unbanded in every figure, and its CI is not meaningful.",
        "Normalisation: (score - random) / (upper - random) with fixed per-env references "
        "(random-policy return measured by `lle-service references`; the upper reference: "
        "the env's maximum return where its reward bounds it, else a published score of a "
        "competent SAC, so a normalised score above 1 beats that score; each env's kind and "
        "source in References); min-max over the compared runs is refused.",
        f"Env steps to a level: per env with references, level = fraction x the IQM of "
        f"{BASELINE_METHOD}'s normalised final scores; per run the first evaluated step (up to "
        "the final budget) at or above it; a run that never gets there counts as the budget "
        "(censored), which leaves the IQM exact while at most a quarter of its values are "
        "censored and makes it a lower bound beyond.",
        f"Power: the smallest true difference a two-sided test at alpha = {POWER_ALPHA:g} "
        f"detects with {POWER:.0%} power at the observed per-method SDs and seeds (mean: "
        "Welch's t-test, noncentral t; IQM: z-test with standard errors from the bootstrap "
        "CIs).",
        "Variant: a method plus the values of the params swept for it within an env.",
        "Only FINISHED runs that logged the metric are averaged; of reruns of the same env, "
        "variant and seed the newest counts.",
    ):
        ctx.page.text(line, note=True)
