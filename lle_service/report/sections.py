"""The report's sections from MLflow data: runs, learning curves, ablations, final scores,
rliable aggregates, sensitivity and compute."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from lle_service.report.data import (
    HARDWARE_TAGS,
    THROUGHPUT_METRICS,
    RunRecord,
)
from lle_service.report.page import write_csv
from lle_service.report.plots import (
    Curve,
    SensitivityLine,
    curves_figure,
    improvement_figure,
    interval_figure,
    sensitivity_figure,
)
from lle_service.report.stats import (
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
    training_phase_throughput,
    value_at,
)

if TYPE_CHECKING:
    pass

# ---- sections -------------------------------------------------------------------------
from lle_service.report.context import (
    ABLATIONS,
    FinalScore,
    ReportContext,
    success_metric_for,
)
from lle_service.report.page import slug


def _run_row(record: RunRecord) -> list[str]:
    return [record.name, record.run_id, record.tags.get("env", "?"),
            record.tags.get("method", "?"), record.tags.get("seed", "?"), record.status]


def runs_section(ctx: ReportContext, excluded: list[tuple[RunRecord, str]]) -> None:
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


def env_curves(ctx: ReportContext, env: str, metric: str) -> list[Curve]:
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


def curves_section(ctx: ReportContext) -> dict[str, list[Curve]]:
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
            figures.append(curves_figure(panels, ctx.colours, ctx.options.metric,
                                         f"Ablations on {env}",
                                         ctx.figure(f"ablations_{slug(env)}.png")))
    if figures:
        ctx.page.heading("Ablations")
        for path in figures:
            ctx.page.image(path, path.stem)


def final_scores(ctx: ReportContext) -> list[FinalScore]:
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


def final_scores_section(ctx: ReportContext, scores: list[FinalScore]) -> None:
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


def aggregate_section(ctx: ReportContext, scores: list[FinalScore]) -> None:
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


def improvement_section(ctx: ReportContext, by_variant: dict[str, list[FinalScore]],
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


def sensitivity_section(ctx: ReportContext, scores: list[FinalScore]) -> None:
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
