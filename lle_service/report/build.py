"""``build_report``: read the runs, check what they ran, write the report folder, log it as
a report run."""

from __future__ import annotations

from mlflow.tracking import MlflowClient

from lle_service.report.checkpoint_section import checkpoint_section
from lle_service.report.context import (
    PAGE_FILE,
    Entry,
    ReportContext,
    ReportOptions,
    ReportResult,
    success_metric_for,
)
from lle_service.report.data import (
    THROUGHPUT_METRICS,
    ReportError,
    find_runs,
    load_history,
    log_report_run,
    reports_experiment_id,
)
from lle_service.report.page import Page
from lle_service.report.plots import method_colours
from lle_service.report.provenance_check import check_provenance
from lle_service.report.reconstruction_controls import controls_section
from lle_service.report.references import (
    TABLE_FILE,
    ReferenceEntry,
    find_reference,
    load_table,
    run_configuration,
)
from lle_service.report.sections import (
    ablation_section,
    aggregate_section,
    compute_section,
    curves_section,
    final_scores,
    final_scores_section,
    improvement_section,
    notes_section,
    power_section,
    provenance_section,
    references_section,
    runs_section,
    sample_efficiency_section,
    sensitivity_section,
    steps_to_level_section,
)
from lle_service.report.selection import place_runs, prepare_out_dir
from lle_service.report.summary import summary_section
from lle_service.report.tuning import sampled_sensitivity_section, tuning_of, tuning_section
from lle_service.report.stats import TRAINING_METRIC, check_normalization
from lle_service.tracking import redact_uri, resolve_tracking_uri, runs_table_url


def resolve_references(
    entries: list[Entry], table: list[ReferenceEntry], normalization: str
) -> tuple[dict[str, ReferenceEntry | None], dict[str, str]]:
    """Per env: the table entry its runs match (None with a note saying why not)."""
    refs: dict[str, ReferenceEntry | None] = {}
    notes: dict[str, str] = {}
    for env in sorted({e.run.env for e in entries}):
        configurations = {(h, tuple(sorted(o.items())))
                          for h, o in (run_configuration(e.run.params, env)
                                       for e in entries if e.run.env == env)}
        refs[env] = None
        if normalization == "none":
            notes[env] = "--normalize none: raw scores"
        elif len(configurations) > 1:
            notes[env] = ("its runs differ in horizon or env options: no single reference; "
                          "raw scores only")
        else:
            horizon, options = next(iter(configurations))
            ref = find_reference(table, env, horizon, dict(options))
            if ref is None:
                notes[env] = (f"no reference entry for horizon {horizon} and these env options "
                              f"(measure one: lle-service references {env} ...); raw scores "
                              "only")
            elif not ref.usable:
                notes[env] = f"no upper reference ({ref.upper.source}); raw scores only"
            else:
                refs[env] = ref
    return refs, notes


def build_report(options: ReportOptions) -> ReportResult:
    """Read the runs, write the report folder, log it as a report run (unless disabled).
    Every refusal (a refused normalisation, a mix of code, no runs) comes before any
    metric history is read or any file is written."""
    try:
        check_normalization(options.normalization)
        table = load_table(options.references or TABLE_FILE)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ReportError(str(err)) from None
    uri = resolve_tracking_uri(options.tracking_uri)
    shown_uri = redact_uri(uri)
    client = MlflowClient(tracking_uri=uri)
    records = find_runs(client, options.source, shown_uri)
    tuning = tuning_of(records, options.metric)  # a sampled sweep's configurations
    entries, excluded, swept = place_runs(records, options.metric, tuning)
    if not entries:
        reasons = "; ".join(f"{r.name}: {why}" for r, why in excluded)
        raise ReportError(f"{options.source.describe()} at {shown_uri} has {len(records)} "
                          f"run(s) but none to average ({reasons})")
    provenance = check_provenance([e.run for e in entries],
                                  allow_mixed=options.allow_mixed_provenance)
    references, notes = resolve_references(entries, table, options.normalization)
    success = success_metric_for(options.metric)
    metrics = tuple(dict.fromkeys(m for m in (options.metric, success, TRAINING_METRIC,
                                              *THROUGHPUT_METRICS) if m))
    for entry in entries:
        load_history(client, entry.run, metrics)
    out = prepare_out_dir(options.out)
    ctx = ReportContext(options, out, Page(out, f"lle-service report: {options.source.describe()}"),
                        entries, swept, method_colours([e.run.method for e in entries]),
                        references, notes)
    ctx.page.text(f"Tracking URI {shown_uri}; headline metric {options.metric}; normalisation "
                  f"{options.normalization}.", note=True)
    # The answer first: the summary, made from what the sections below compute, goes here;
    # then the results in detail, then what they were computed from.
    summary_at = len(ctx.page.parts)
    curves = curves_section(ctx)
    ablation_section(ctx, curves)
    scores = final_scores(ctx)
    per_env = final_scores_section(ctx, scores, final_scores(ctx, success) if success else [])
    across = aggregate_section(ctx, scores)
    sample_efficiency_section(ctx)
    steps = steps_to_level_section(ctx, scores)
    improvements = improvement_section(ctx, scores)
    power = power_section(ctx, scores)
    sensitivity_section(ctx, scores)
    if tuning is not None:
        tuning_section(ctx, tuning)
        sampled_sensitivity_section(ctx, tuning)
    if options.checkpoints:
        checkpoint_section(ctx, client)
        controls_section(ctx, client)
    compute_section(ctx)
    provenance_section(ctx, provenance)
    runs_section(ctx, excluded)
    references_section(ctx)
    notes_section(ctx)
    with ctx.page.inserting_at(summary_at):
        summary_section(ctx, provenance, len(excluded), per_env, across, improvements, steps,
                        power)
    page = ctx.page.write(out / PAGE_FILE)
    run_id = mlflow_ui = None
    if options.log:
        reports_id = reports_experiment_id(client, records)
        run_id = log_report_run(client, reports_id, out, options.source)
        mlflow_ui = runs_table_url(shown_uri, reports_id)
    return ReportResult(out, page, entries, excluded, run_id, mlflow_ui)
