"""The report page's first screen: the answer. Per env and across envs, the headline metric
of every variant with its 95% CI, the probabilities of improvement, the env steps to a
fraction of sac's final level, the power paragraph's numbers, the warnings that change
how far to trust them (small n, mixed or dirty code), the main figures, and links to the
details below (provenance, runs, references, every table). Made from what the detail
sections computed (no second bootstrap), and placed above them (``Page.inserting_at``)."""

from __future__ import annotations

import math
from typing import Sequence

from lle_service.report.context import ReportContext
from lle_service.report.page import format_cell, slug
from lle_service.report.provenance_check import ProvenanceSummary
from lle_service.report.sections import power_sentence, upper_reference_text
from lle_service.report.stats import BASELINE_METHOD, MIN_RUNS, enough_runs

SUMMARY_TITLE = "Summary"


def interval(point: object, low: object, high: object) -> str:
    """``point [low, high]`` (``-`` where the estimate is undefined)."""
    if isinstance(point, float) and math.isnan(point):
        return "-"
    return f"{format_cell(point)} [{format_cell(low)}, {format_cell(high)}]"


def with_ci(row: dict[str, object], name: str) -> str:
    """Estimate ``name`` of a CSV row with its CI (columns name, name_ci_low, name_ci_high)."""
    return interval(row[name], row[f"{name}_ci_low"], row[f"{name}_ci_high"])


def _few(row: dict[str, object], key: str = "n") -> bool:
    return not enough_runs(int(row[key]))  # type: ignore[call-overload]


def summary_section(ctx: ReportContext, provenance: ProvenanceSummary, excluded: int,
                    per_env: list[dict[str, object]], across: list[dict[str, object]],
                    improvements: list[dict[str, object]],
                    steps: Sequence[dict[str, object]] = (),
                    power: Sequence[dict[str, object]] = ()) -> None:
    """The summary (see the module doc): ``per_env``, ``across``, ``improvements``,
    ``steps`` and ``power`` are the rows of final_scores_per_env.csv, aggregates.csv,
    probability_of_improvement.csv, steps_to_level.csv and power.csv (empty where the
    report has none)."""
    page, opts = ctx.page, ctx.options
    page.heading(SUMMARY_TITLE)
    variants = sorted({e.variant for e in ctx.entries})
    page.text(f"{len(ctx.entries)} run(s) averaged in ({excluded} left out, see Runs): "
              f"{len(variants)} variant(s) on {len(ctx.envs)} env(s). Headline metric "
              f"{opts.metric} at each env's final budget; 95% stratified-bootstrap CIs "
              f"({opts.bootstrap_reps} reps); highlighted rows have fewer than {MIN_RUNS} "
              "runs.", note=True)
    for line in provenance.warnings():
        page.warning(line)
    small = sorted({*(f"{r['variant']} on {r['env']}" for r in per_env if _few(r)),
                    *(f"{r['variant']} across envs" for r in across
                      if _few(r, "runs_per_env"))})
    if small:
        page.warning(f"Fewer than {MIN_RUNS} runs: {', '.join(small)}. Their CIs are not "
                     "meaningful and a difference between them is not evidence; run more "
                     "seeds.")

    page.heading(f"Per env: final {opts.metric}", 3)
    page.table(["env", "variant", "n", "budget_step", "IQM [95% CI]", "mean [95% CI]",
                "normalised IQM [95% CI]", "normalised mean [95% CI]"],
               [[r["env"], r["variant"], r["n"], f"{r['budget_step']:,.0f}", with_ci(r, "iqm"),
                 with_ci(r, "mean"), with_ci(r, "normalized_iqm"),
                 with_ci(r, "normalized_mean")] for r in per_env],
               marked=[_few(r) for r in per_env])

    page.heading("Across envs: normalised final score", 3)
    if across:
        page.table(["variant", "envs", "runs_per_env", "IQM [95% CI]", "mean [95% CI]",
                    "optimality gap [95% CI]"],
                   [[r["variant"], r["env_names"], r["runs_per_env"], with_ci(r, "iqm"),
                     with_ci(r, "mean"), with_ci(r, "optimality_gap")] for r in across],
                   marked=[_few(r, "runs_per_env") for r in across])
        page.text(f"Normalised: 0 is the random policy, 1 the upper reference ("
                  f"{upper_reference_text(ctx)}).", note=True)
    else:
        page.text("No env has fixed references (or --normalize none): nothing is aggregated "
                  "across envs.", note=True)

    if improvements:
        page.heading("Probability of improvement", 3)
        page.table(["comparison", "envs", "runs (x vs y)", "P [95% CI]", "warning"],
                   [[f"P({r['x']} > {r['y']})", r["envs"], f"{r['runs_x']} vs {r['runs_y']}",
                     interval(r["probability_of_improvement"], r["ci_low"], r["ci_high"]),
                     r["warning"]] for r in improvements],
                   marked=[bool(r["warning"]) for r in improvements])

    if steps:
        page.heading(f"Env steps to a fraction of {BASELINE_METHOD}'s final level", 3)
        page.table(["level", "variant", "envs", "runs_per_env", "reached",
                    "IQM steps / budget [95% CI]", "censoring"],
                   [[f"{r['fraction']:g} x {BASELINE_METHOD} final IQM", r["variant"],
                     r["env_names"], r["runs_per_env"],
                     f"{r['reached']} of {int(r['reached']) + int(r['censored'])}",
                     interval(r["iqm_budget_fraction"], r["iqm_budget_fraction_ci_low"],
                              r["iqm_budget_fraction_ci_high"]), r["censoring"]]
                    for r in steps],
                   marked=[_few(r, "runs_per_env") for r in steps])

    if power:
        page.heading("Power", 3)
        for row in [r for r in power if r["scope"] == "across envs"] or power:
            page.text(power_sentence(row))

    # The figures the detail sections drew (a missing one: that section had nothing).
    figures = [(ctx.figure(f"curves_{slug(env)}_{slug(opts.metric)}.png"),
                f"{env} {opts.metric}") for env in ctx.envs]
    figures += [(ctx.figure(name), alt) for name, alt in (
        ("probability_of_improvement.png", "probability of improvement"),
        ("aggregates.png", "aggregates"), ("steps_to_level.png", "steps to level"))]
    shown = [(path, alt) for path, alt in figures if path.exists()]
    if shown:
        page.heading("Main figures", 3)
        # The aggregates' four panels are unreadable at half the page's width.
        page.figures(shown, wide=[ctx.figure("aggregates.png"),
                                  ctx.figure("steps_to_level.png")])
    page.contents(skip=[SUMMARY_TITLE])
