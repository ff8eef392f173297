"""Figures of ``lle-service report`` (matplotlib, Agg backend). One colour per method in every
figure of a report: the paper's methods have fixed colours, others take the remaining
palette entries in sorted order."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lle_service.report.stats import (  # noqa: E402
    CurveStats,
    IntervalEstimate,
    numeric_values,
)

_FIXED_COLOURS = {
    "sac_lle": "#d62728", "sac": "#1f77b4", "sac_lle_joint": "#ff7f0e", "concat": "#2ca02c",
    "mlp_fusion": "#9467bd", "scalar_gate": "#8c564b", "no_regularizer": "#e377c2",
    "sac_recon": "#7f7f7f", "sac_next": "#bcbd22", "sac_reward": "#17becf",
    "sac_spr": "#393b79", "sac_dbc": "#637939",
}
_SPARE_COLOURS = ("#8c6d31", "#843c39", "#7b4173", "#3182bd", "#e6550d", "#31a354",
                  "#756bb1", "#636363", "#6baed6", "#fd8d3c")
_LINE_STYLES = ("-", "--", ":", "-.")
DPI = 120


@dataclass(frozen=True)
class Curve:
    """One line of a learning-curve panel."""

    label: str
    method: str
    runs: int
    stats: CurveStats


def method_colours(methods: Sequence[str]) -> dict[str, str]:
    """Colour per method, stable across all figures of one report."""
    spare = iter(_SPARE_COLOURS * (1 + len(methods) // len(_SPARE_COLOURS)))
    return {m: _FIXED_COLOURS.get(m) or next(spare) for m in sorted(set(methods))}


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def draw_curves(ax: Any, curves: Sequence[Curve], colours: dict[str, str], ylabel: str,
                title: str) -> None:
    """Mean lines with shaded +-1 SE bands; the legend gives each line's number of seeds.
    Variants of one method share its colour and differ in line style."""
    style_of: dict[str, int] = {}
    for curve in curves:
        style = _LINE_STYLES[style_of.setdefault(curve.method, 0) % len(_LINE_STYLES)]
        style_of[curve.method] += 1
        s = curve.stats
        colour = colours[curve.method]
        ax.plot(s.grid, s.mean, color=colour, ls=style, lw=1.6,
                label=f"{curve.label} (n={curve.runs})")
        ax.fill_between(s.grid, s.mean - s.se, s.mean + s.se, color=colour, alpha=0.2, lw=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def curves_figure(panels: Sequence[tuple[str, Sequence[Curve]]], colours: dict[str, str],
                  ylabel: str, suptitle: str, path: Path) -> Path:
    """One panel per (title, curves), side by side."""
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.2), squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels):
        draw_curves(ax, curves, colours, ylabel, title)
    fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def interval_figure(rows: Sequence[tuple[str, str, IntervalEstimate, IntervalEstimate]],
                    colours: dict[str, str], xlabel: str, path: Path) -> Path:
    """rliable-style panels of IQM and mean with 95% CIs; rows are (label, method, iqm, mean)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 0.5 * len(rows) + 1.6), squeeze=False)
    y = np.arange(len(rows))
    for ax, title, pick in zip(axes[0], ("IQM", "Mean"), (2, 3)):
        for i, row in enumerate(rows):
            est: IntervalEstimate = row[pick]
            ax.barh(i, est.high - est.low, left=est.low, height=0.6,
                    color=colours[row[1]], alpha=0.75)
            ax.plot([est.point, est.point], [i - 0.3, i + 0.3], color="black", lw=1.5)
        ax.set_yticks(y, [row[0] for row in rows], fontsize=8)
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def improvement_figure(rows: Sequence[tuple[str, IntervalEstimate]], colour: str,
                       path: Path) -> Path:
    """P(X > Y) with 95% CIs, one row per comparison label."""
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(rows) + 1.6))
    for i, (_, est) in enumerate(rows):
        ax.barh(i, est.high - est.low, left=est.low, height=0.6, color=colour, alpha=0.75)
        ax.plot([est.point, est.point], [i - 0.3, i + 0.3], color="black", lw=1.5)
    ax.axvline(0.5, color="grey", ls="--", lw=1)
    ax.set_xlim(0, 1)
    ax.set_yticks(np.arange(len(rows)), [label for label, _ in rows], fontsize=8)
    ax.set_xlabel("probability of improvement P(X > Y)")
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


@dataclass(frozen=True)
class SensitivityLine:
    method: str
    values: list[str]
    means: list[float]
    ses: list[float]


def sensitivity_figure(panels: dict[str, list[SensitivityLine]], colours: dict[str, str],
                       ylabel: str, suptitle: str, path: Path) -> Path:
    """One panel per swept param: final score (mean +- SE) against the param's values; a
    numeric axis (log-scaled when positive values span two decades or more), else
    categorical."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.8), squeeze=False)
    for ax, (param, lines) in zip(axes[0], panels.items()):
        for line in lines:
            numbers = numeric_values(line.values)
            x = numbers if numbers is not None else line.values
            ax.errorbar(x, line.means, yerr=np.nan_to_num(line.ses), color=colours[line.method],
                        marker="o", capsize=3, label=line.method)
        all_numbers = numeric_values([v for line in lines for v in line.values])
        if all_numbers and min(all_numbers) > 0 and max(all_numbers) / min(all_numbers) >= 100:
            ax.set_xscale("log")
        ax.set_xlabel(param)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def histogram_figure(errors: dict[str, np.ndarray], colours: dict[str, str], title: str,
                     path: Path) -> Path:
    """Overlaid density histograms of per-state errors, shared bins up to the 99th
    percentile of all states (the tail beyond is clipped into the last bin)."""
    pooled = np.concatenate(list(errors.values()))
    top = float(np.quantile(pooled, 0.99)) or float(pooled.max()) or 1.0
    bins = np.linspace(0.0, top, 41)
    fig, ax = plt.subplots(figsize=(6, 4))
    for method, values in errors.items():
        ax.hist(np.clip(values, 0.0, top), bins=bins, density=True, alpha=0.5,
                color=colours[method], label=f"{method} ({len(values)} states)")
    ax.set_xlabel("normalised local reconstruction MSE (embedding space)")
    ax.set_ylabel("density")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
