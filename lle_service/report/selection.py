"""Which runs a report averages: finished runs with the metric, newest of each env,
variant and seed (of a sampled sweep: the best configuration's, ``tuning``); everything else
is listed with its reason."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from lle_service.report.data import (
    ReportError,
    RunRecord,
    exclusion_reason,
)
from lle_service.report.stats import (
    group_by,
    swept_params,
    variant_label,
)

if TYPE_CHECKING:
    from lle_service.report.tuning import Tuning

# ---- selecting runs -------------------------------------------------------------------
from lle_service.report.context import Entry


def swept_by_group(records: list[RunRecord], tuning: "Tuning | None" = None
                   ) -> dict[tuple[str, str], list[str]]:
    """{(env, method): the params swept among its runs} (a sampled sweep's sampled params
    are not: its configurations are compared in the tuning section)."""
    groups = group_by(records, lambda r: (r.env, r.method))
    return {key: [p for p in swept_params([r.params for r in runs])
                  if tuning is None or not tuning.is_param(p)]
            for key, runs in groups.items()}


def place_runs(
    records: list[RunRecord], metric: str, tuning: "Tuning | None" = None
) -> tuple[list[Entry], list[tuple[RunRecord, str]], dict[tuple[str, str], list[str]]]:
    """(included entries, excluded runs with reasons, swept params per (env, method)).
    Of several finished runs with the same env, variant and seed, the newest is kept; of a
    sampled sweep (``tuning``), only the best configuration's runs of each method."""
    excluded: list[tuple[RunRecord, str]] = []
    candidates: list[RunRecord] = []
    for record in records:
        reason = exclusion_reason(record, metric)
        if reason is None and tuning is not None:
            reason = tuning.exclusion(record)
        if reason is None:
            candidates.append(record)
        else:
            excluded.append((record, reason))
    swept = swept_by_group(candidates, tuning)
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
    """The folder a report is built in: it must be empty (the command line builds in a
    fresh staging folder and publishes it to --out: ``report.output``). Nothing is ever
    deleted here (docs/security.md)."""
    out.mkdir(parents=True, exist_ok=True)
    if any(out.iterdir()):
        raise ReportError(f"{out} is not empty; a report is built in an empty folder")
    return out
