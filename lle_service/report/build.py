"""``build_report``: read the runs, write the report folder, log it as a report run."""

from __future__ import annotations

from typing import TYPE_CHECKING

from mlflow.tracking import MlflowClient

from lle_service.report.checkpoint_section import checkpoint_section
from lle_service.report.context import (
    PAGE_FILE,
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
    report_experiment_id,
)
from lle_service.report.page import Page
from lle_service.report.plots import (
    method_colours,
)
from lle_service.report.sections import (
    ablation_section,
    aggregate_section,
    compute_section,
    curves_section,
    final_scores,
    final_scores_section,
    notes_section,
    runs_section,
    sensitivity_section,
)
from lle_service.report.selection import place_runs, prepare_out_dir
from lle_service.tracking import redact_uri, resolve_tracking_uri

if TYPE_CHECKING:
    pass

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
    ctx = ReportContext(options, out, Page(out, f"lle-service report: {options.source.describe()}"),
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
