"""What code the aggregated runs ran: their commits, dirty flags and stack
versions (the tags :mod:`lle_service.provenance` puts on every run), grouped for the report
page, and the check that refuses to aggregate a mix unless told to.

A **mix** is more than one (commit, versions) combination among the included runs, or a
run whose restored attempt ran other code (``provenance.restored_with``). A run logged
before provenance tags existed counts as commit ``unknown`` (so a mix with tagged runs).
Dirty runs (uncommitted changes to the code) and unknown commits are flagged, not refused.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from lle_service.provenance import (
    TAG_COMMIT,
    TAG_DIRTY,
    TAG_RESTORED_WITH,
    UNKNOWN,
    VERSION_PREFIX,
    VERSIONED_PACKAGES,
)
from lle_service.report.data import ReportError, RunRecord

VERSION_TAGS = tuple(VERSION_PREFIX + name for name in VERSIONED_PACKAGES)
#: The override of the mixed-provenance refusal.
ALLOW_FLAG = "--allow-mixed-provenance"


@dataclass(frozen=True)
class CodeGroup:
    """Runs that share a commit and versions."""

    commit: str
    versions: tuple[tuple[str, str], ...]
    runs: tuple[RunRecord, ...]

    @property
    def dirty_runs(self) -> int:
        return sum(r.tags.get(TAG_DIRTY) == "true" for r in self.runs)

    def describe(self) -> str:
        return f"commit {self.commit[:12]} ({len(self.runs)} run(s))"


@dataclass
class ProvenanceSummary:
    groups: list[CodeGroup]
    restored: list[RunRecord] = field(default_factory=list)

    @property
    def mixed(self) -> bool:
        return len(self.groups) > 1 or bool(self.restored)

    def differing_versions(self) -> list[str]:
        """The version tags whose value differs between groups, as 'torch: a | b'."""
        out = []
        for i, tag in enumerate(VERSION_TAGS):
            values = sorted({g.versions[i][1] for g in self.groups})
            if len(values) > 1:
                out.append(f"{tag.removeprefix(VERSION_PREFIX)}: {' | '.join(values)}")
        return out

    def mix_line(self) -> str:
        """One line saying what is mixed."""
        parts = []
        commits = sorted({g.commit for g in self.groups})
        if len(commits) > 1:
            parts.append(f"{len(commits)} commits ("
                         + ", ".join(f"{c[:12]} x {sum(len(g.runs) for g in self.groups if g.commit == c)}"
                                     for c in commits) + ")")
        versions = self.differing_versions()
        if versions:
            parts.append("versions differ (" + "; ".join(versions) + ")")
        if self.restored:
            parts.append(f"{len(self.restored)} run(s) restored with other code or versions ("
                         + ", ".join(r.name for r in self.restored[:3]) + ")")
        return "; ".join(parts)

    def warnings(self) -> list[str]:
        """Flags the page shows prominently (a mix, dirty code, unknown commits)."""
        out = []
        if self.mixed:
            out.append(f"MIXED PROVENANCE: the aggregated runs ran different code: "
                       f"{self.mix_line()}.")
        dirty = sum(g.dirty_runs for g in self.groups)
        if dirty:
            out.append(f"{dirty} run(s) ran code with uncommitted changes (git_dirty=true): "
                       "their commit does not identify the code.")
        unknown = sum(len(g.runs) for g in self.groups if g.commit == UNKNOWN)
        if unknown:
            out.append(f"{unknown} run(s) recorded no commit (logged before provenance tags "
                       "existed, or run from a copy without .git and without a record).")
        return out


def summarize(records: Sequence[RunRecord]) -> ProvenanceSummary:
    """Group the runs by (commit, versions), largest group first."""
    groups: dict[tuple[str, tuple[tuple[str, str], ...]], list[RunRecord]] = {}
    for record in records:
        versions = tuple((tag, record.tags.get(tag, UNKNOWN)) for tag in VERSION_TAGS)
        groups.setdefault((record.tags.get(TAG_COMMIT, UNKNOWN), versions), []).append(record)
    ordered = sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0][0]))
    return ProvenanceSummary(
        groups=[CodeGroup(commit, versions, tuple(runs)) for (commit, versions), runs in ordered],
        restored=[r for r in records if r.tags.get(TAG_RESTORED_WITH)],
    )


def check_provenance(records: Sequence[RunRecord], *, allow_mixed: bool) -> ProvenanceSummary:
    """The summary; ReportError (one line) for a mix unless ``allow_mixed``."""
    summary = summarize(records)
    if summary.mixed and not allow_mixed:
        raise ReportError(f"the runs to aggregate ran different code: {summary.mix_line()}; "
                          f"report them separately (--sweep-id) or pass {ALLOW_FLAG} to "
                          "aggregate them with the mix flagged on the page")
    return summary
