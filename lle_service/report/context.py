"""What every report section shares: the options, the included runs and the page."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from lle_service.report.data import (
    RunRecord,
    RunSource,
)
from lle_service.report.page import Page
from lle_service.report.stats import DEFAULT_LEVEL_FRACTIONS, DEFAULT_METRIC

if TYPE_CHECKING:
    from lle_service.report.references import ReferenceEntry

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
    normalization: str = "reference"
    #: The reference table (None: the one shipped with the code).
    references: Path | None = None
    allow_mixed_provenance: bool = False
    bootstrap_reps: int = 2000
    bootstrap_seed: int = 0
    checkpoints: bool = True
    checkpoint_seeds: int = 3
    episodes: int = 2
    log: bool = True
    #: Fractions of sac's final level whose env steps to reach the report gives.
    level_fractions: tuple[float, ...] = DEFAULT_LEVEL_FRACTIONS


@dataclass(frozen=True)
class Entry:
    """An included run and its variant label (method + swept values)."""

    run: RunRecord
    variant: str


@dataclass(frozen=True)
class FinalScore:
    """An entry's score at its env's final budget; ``normalized`` is None where the env has
    no usable reference (or normalisation is off)."""

    entry: Entry
    budget: float
    raw: float
    normalized: float | None
    interpolated: bool


@dataclass
class ReportResult:
    out_dir: Path
    page: Path
    included: list[Entry]
    excluded: list[tuple[RunRecord, str]]
    report_run_id: str | None
    #: The MLflow UI page of the report run's experiment on its runs table.
    mlflow_ui: str | None = None


@dataclass
class ReportContext:
    options: ReportOptions
    out: Path
    page: Page
    entries: list[Entry]
    swept: dict[tuple[str, str], list[str]]
    colours: dict[str, str]
    #: The reference entry each env's runs matched (None: none; see ``reference_notes``).
    references: dict[str, "ReferenceEntry | None"] = field(default_factory=dict)
    reference_notes: dict[str, str] = field(default_factory=dict)

    @property
    def referenced_envs(self) -> list[str]:
        """Envs whose scores are normalised (a usable reference, normalisation on)."""
        return [env for env in self.envs if self.references.get(env) is not None]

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


def success_metric_for(metric: str) -> str | None:
    """``train/episode_return_mean`` -> ``train/success_rate`` (None for a success metric)."""
    prefix, sep, name = metric.rpartition("/")
    if not sep or name == "success_rate":
        return None
    return f"{prefix}/success_rate"
