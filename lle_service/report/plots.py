"""Figures of ``lle-service report`` (matplotlib, Agg backend).

Every figure is written twice, a 150 dpi PNG (embedded in the page) and an SVG beside it
with its text kept as text (small files; the labels stay searchable). Axes carry units
(environment steps; return = undiscounted sum of rewards per episode). One colour per
method in every figure of a report: the paper's methods have fixed colours, others take the
remaining palette entries in sorted order. A line or interval over fewer than
:data:`~lle_service.report.stats.MIN_RUNS` runs gets no CI band (curves) or a hatched,
labelled bar (intervals): its CI is not meaningful.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from lle_service.report.stats import (  # noqa: E402
    MIN_RUNS,
    CurveStats,
    IntervalEstimate,
    enough_runs,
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
DPI = 150
STEPS_LABEL = "environment steps"
#: Axis labels with units of the metrics the report draws.
METRIC_LABELS = {
    "eval/episode_return_mean": "evaluation return (sum of rewards per episode)",
    "eval/success_rate": "evaluation success rate (fraction of episodes)",
    "train/episode_return_mean": "training return (sum of rewards per episode)",
    "train/success_rate": "training success rate (fraction of episodes)",
}
_SMALL_N = f"< {MIN_RUNS}: no CI"
# SVG text as text (small files, searchable labels); fixed ids (reproducible SVGs).
matplotlib.rcParams.update({"svg.fonttype": "none", "svg.hashsalt": "lle-service",
                            "font.size": 9})


def metric_label(metric: str) -> str:
    return METRIC_LABELS.get(metric, metric)


def n_label(label: str, n: int) -> str:
    """The legend / tick label of a line or bar over ``n`` runs (per task)."""
    return f"{label} (n={n})" if enough_runs(n) else f"{label} (n={n} {_SMALL_N})"


@dataclass(frozen=True)
class Curve:
    """One line of a learning-curve panel; ``runs``: the runs of the variant."""

    label: str
    method: str
    runs: int
    stats: CurveStats


def method_colours(methods: Sequence[str]) -> dict[str, str]:
    """Colour per method, stable across all figures of one report."""
    spare = iter(_SPARE_COLOURS * (1 + len(methods) // len(_SPARE_COLOURS)))
    return {m: _FIXED_COLOURS.get(m) or next(spare) for m in sorted(set(methods))}


def _figure(**kwargs: Any) -> tuple[Any, Any]:
    return plt.subplots(**kwargs)


def _save(fig: Any, path: Path) -> Path:
    """``path`` (a .png) at 150 dpi and the same figure as .svg; returns the PNG's path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, metadata={"Software": None})
    fig.savefig(path.with_suffix(".svg"), metadata={"Date": None, "Creator": None})
    plt.close(fig)
    return path


def draw_curves(ax: Any, curves: Sequence[Curve], colours: dict[str, str], ylabel: str,
                title: str, *, markers: bool) -> None:
    """Mean lines (markers at each point when ``markers``: evaluation curves are drawn at
    the evaluated steps only) with a shaded +-1 SE band where n >= MIN_RUNS. Variants of one
    method share its colour and differ in line style."""
    style_of: dict[str, int] = {}
    for curve in curves:
        style = _LINE_STYLES[style_of.setdefault(curve.method, 0) % len(_LINE_STYLES)]
        style_of[curve.method] += 1
        s = curve.stats
        colour = colours[curve.method]
        shown = ~np.isnan(s.mean)
        ax.plot(s.grid[shown], s.mean[shown], color=colour, ls=style, lw=1.5,
                marker="o" if markers else None, ms=3.5, label=n_label(curve.label, curve.runs))
        band = shown & (s.n >= MIN_RUNS)
        if band.any():
            ax.fill_between(s.grid, s.mean - s.se, s.mean + s.se, where=band, color=colour,
                            alpha=0.2, lw=0)
    ax.set_xlabel(STEPS_LABEL)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")


def curves_figure(panels: Sequence[tuple[str, Sequence[Curve]]], colours: dict[str, str],
                  ylabel: str, suptitle: str, path: Path, *, markers: bool = False) -> Path:
    """One panel per (title, curves), side by side."""
    fig, axes = _figure(nrows=1, ncols=len(panels), figsize=(6 * len(panels), 4.2),
                        squeeze=False)
    for ax, (title, curves) in zip(axes[0], panels):
        draw_curves(ax, curves, colours, ylabel, title, markers=markers)
    fig.suptitle(f"{suptitle}\nshaded: +-1 standard error, only where n >= {MIN_RUNS}",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


@dataclass(frozen=True)
class IntervalRow:
    """One bar row of an interval figure: a variant's estimates over ``n`` runs per task."""

    label: str
    method: str
    n: int
    estimates: dict[str, IntervalEstimate]


AGGREGATE_TITLES = {"iqm": "IQM", "median": "Median", "mean": "Mean",
                    "optimality_gap": "Optimality gap (lower is better)"}


def _interval_row(ax: Any, i: int, est: IntervalEstimate, colour: str, meaningful: bool) -> None:
    if meaningful:
        ax.barh(i, est.high - est.low, left=est.low, height=0.6, color=colour, alpha=0.75)
    else:  # hatched outline: a CI over fewer than MIN_RUNS runs is not meaningful
        ax.barh(i, est.high - est.low, left=est.low, height=0.6, facecolor="none",
                edgecolor=colour, hatch="///", lw=1)
    ax.plot([est.point, est.point], [i - 0.3, i + 0.3], color="black", lw=1.5)


def interval_figure(rows: Sequence[IntervalRow], names: Sequence[str], colours: dict[str, str],
                    xlabel: str, title: str, path: Path) -> Path:
    """rliable-style panels (one per aggregate name) of point estimates and 95% CIs."""
    fig, axes = _figure(nrows=1, ncols=len(names), figsize=(3.6 * len(names) + 1.5,
                                                            0.5 * len(rows) + 1.9),
                        squeeze=False)
    y = np.arange(len(rows))
    for col, (ax, name) in enumerate(zip(axes[0], names)):
        for i, row in enumerate(rows):
            _interval_row(ax, i, row.estimates[name], colours[row.method], enough_runs(row.n))
        ax.set_yticks(y, [n_label(row.label, row.n) for row in rows] if col == 0 else [],
                      fontsize=8)
        ax.set_title(AGGREGATE_TITLES.get(name, name))
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
    fig.suptitle(f"{title}\nbars: 95% stratified-bootstrap CIs; hatched: n < {MIN_RUNS} runs "
                 "per task, CI not meaningful", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def improvement_figure(rows: Sequence[tuple[str, IntervalEstimate, bool]], colour: str,
                       path: Path) -> Path:
    """P(X > Y) with 95% CIs, one row per (label, estimate, meaningful)."""
    fig, ax = _figure(figsize=(8, 0.5 * len(rows) + 1.9))
    for i, (_, est, meaningful) in enumerate(rows):
        _interval_row(ax, i, est, colour, meaningful)
    ax.axvline(0.5, color="grey", ls="--", lw=1)
    ax.set_xlim(0, 1)
    ax.set_yticks(np.arange(len(rows)),
                  [label if meaningful else f"{label} [n {_SMALL_N}]"
                   for label, _, meaningful in rows], fontsize=8)
    ax.set_xlabel("probability of improvement P(X > Y) (final scores, averaged over envs)")
    ax.set_title(f"95% stratified-bootstrap CIs; hatched: fewer than {MIN_RUNS} runs of X or "
                 "Y per env, CI not meaningful", fontsize=8)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


@dataclass(frozen=True)
class ProfileLine:
    label: str
    method: str
    n: int
    profile: np.ndarray
    low: np.ndarray
    high: np.ndarray


def profile_figure(taus: np.ndarray, lines: Sequence[ProfileLine], colours: dict[str, str],
                   title: str, path: Path) -> Path:
    """Performance profiles (rliable's plot) with CI bands for lines over >= MIN_RUNS runs."""
    from rliable import plot_utils

    fig, ax = _figure(figsize=(7, 4.5))
    labels = {line.label: n_label(line.label, line.n) for line in lines}
    plot_utils.plot_performance_profiles(
        {labels[l.label]: l.profile for l in lines}, taus,
        performance_profile_cis={labels[l.label]: (l.low, l.high) for l in lines
                                 if enough_runs(l.n)},
        colors={labels[l.label]: colours[l.method] for l in lines}, ax=ax,
        xlabel="normalised final score tau (0: random policy, 1: env maximum)",
        ylabel="fraction of runs with score > tau", labelsize="medium",
        ticklabelsize="small", legend=True, legendsize="small")
    ax.set_title(f"{title}\nshaded: 95% stratified-bootstrap CI, only where n >= {MIN_RUNS}",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


@dataclass(frozen=True)
class EfficiencyLine:
    """IQM at evaluated steps with its CI, over ``n`` runs per task."""

    label: str
    method: str
    n: int
    steps: np.ndarray
    point: np.ndarray
    low: np.ndarray
    high: np.ndarray


def sample_efficiency_figure(panels: Sequence[tuple[str, Sequence[EfficiencyLine]]],
                             colours: dict[str, str], ylabel: str, path: Path) -> Path:
    """IQM sample-efficiency curves, one panel per (title, lines): markers at the evaluated
    steps, 95% CI bands for lines over >= MIN_RUNS runs per task."""
    fig, axes = _figure(nrows=1, ncols=len(panels), figsize=(6 * len(panels), 4.2),
                        squeeze=False)
    for ax, (title, lines) in zip(axes[0], panels):
        for line in lines:
            colour = colours[line.method]
            ax.plot(line.steps, line.point, color=colour, marker="o", ms=3.5, lw=1.5,
                    label=n_label(line.label, line.n))
            if enough_runs(line.n):
                ax.fill_between(line.steps, line.low, line.high, color=colour, alpha=0.2, lw=0)
        ax.set_xlabel(STEPS_LABEL)
        ax.set_ylabel(ylabel)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.suptitle("IQM over runs x envs at the evaluated steps; shaded: 95% stratified-bootstrap "
                 f"CI, only where n >= {MIN_RUNS}", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


@dataclass(frozen=True)
class SensitivityLine:
    method: str
    values: list[str]
    means: list[float]
    ses: list[float]
    runs: list[int]


def sensitivity_figure(panels: dict[str, list[SensitivityLine]], colours: dict[str, str],
                       ylabel: str, suptitle: str, path: Path) -> Path:
    """One panel per swept param: final score (mean; +- SE where a value has >= MIN_RUNS
    runs) against the param's values; a numeric axis (log-scaled when positive values span
    two decades or more), else categorical."""
    fig, axes = _figure(nrows=1, ncols=len(panels), figsize=(4.5 * len(panels), 3.8),
                        squeeze=False)
    for ax, (param, lines) in zip(axes[0], panels.items()):
        for line in lines:
            numbers = numeric_values(line.values)
            x = numbers if numbers is not None else line.values
            yerr = [se if n >= MIN_RUNS else 0.0 for se, n in zip(np.nan_to_num(line.ses),
                                                                   line.runs)]
            ax.errorbar(x, line.means, yerr=yerr, color=colours[line.method], marker="o",
                        capsize=3, label=n_label(line.method, min(line.runs)))
        all_numbers = numeric_values([v for line in lines for v in line.values])
        if all_numbers and min(all_numbers) > 0 and max(all_numbers) / min(all_numbers) >= 100:
            ax.set_xscale("log")
        ax.set_xlabel(param)
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{suptitle}\nerror bars: +-1 standard error, only where n >= {MIN_RUNS}",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


#: Upper quantile of the pooled errors where the histogram's range ends.
HIST_TOP_QUANTILE = 0.99
HIST_BINS = 40


def histogram_bins(pooled: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Log-spaced bin edges from the smallest positive error to the 99th percentile of the
    pooled errors, and (low, top): errors below low (zeros) and above top are clipped into
    the first and last bin."""
    positive = pooled[pooled > 0]
    low = float(positive.min()) if positive.size else 1e-12
    top = max(float(np.quantile(pooled, HIST_TOP_QUANTILE)), low * 10)
    return np.geomspace(low, top, HIST_BINS + 1), low, top


def _runs_text(runs: dict[str, int] | None, method: str) -> str:
    return "" if runs is None or method not in runs else f"{runs[method]} run(s), "


def histogram_figure(errors: dict[str, np.ndarray], colours: dict[str, str], title: str,
                     path: Path, runs: dict[str, int] | None = None) -> Path:
    """Overlaid density histograms (over log10 of the error) of per-state errors on a log
    x-axis, shared bins up to the 99th percentile of all states. Errors beyond it are
    clipped into the last bin and those below the smallest positive error (exact zeros) into
    the first; both are counted in the legend and the clip point is marked."""
    pooled = np.concatenate(list(errors.values()))
    bins, low, top = histogram_bins(pooled)
    fig, ax = _figure(figsize=(7, 4.6))
    for method, values in errors.items():
        above = int(np.sum(values > top))
        below = int(np.sum(values < low))
        ax.hist(np.clip(values, low, top), bins=bins, alpha=0.5, color=colours[method],
                weights=np.full(len(values), 1.0 / len(values)),
                label=(f"{method}: {_runs_text(runs, method)}{len(values)} states, median "
                       f"{np.median(values):.2g}; "
                       f"{above} clipped > {top:.2g}" + (f", {below} zero" if below else "")))
    ax.set_xscale("log")
    ax.axvline(top, color="black", ls="--", lw=1)
    ax.axvspan(bins[-2], top, color="grey", alpha=0.15, lw=0)
    ax.set_title(f"{title}\nclipped tail: errors above the dashed line ({top:.2g}, the "
                 f"{100 * HIST_TOP_QUANTILE:g}th percentile)\nare counted in the shaded last "
                 "bin; exact zeros in the first", fontsize=9)
    ax.set_xlabel("normalised local reconstruction MSE (embedding space; log scale)")
    ax.set_ylabel("fraction of states per bin")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return _save(fig, path)


@dataclass(frozen=True)
class ScatterSeries:
    """One method's completed trials in a sampled-sensitivity panel: hyperparameter values,
    final scores, and their binned means (``stats.binned_means``)."""

    method: str
    x: list[float]
    y: list[float]
    bins: list[Any]


def sampled_sensitivity_figure(panels: dict[str, list[ScatterSeries]], log: dict[str, bool],
                               colours: dict[str, str], ylabel: str, suptitle: str,
                               path: Path) -> Path:
    """One panel per sampled hyperparameter: every completed trial's final score (points)
    and the binned mean with its 95% t-interval (line with error bars; none for a bin of
    one trial); a log axis for a log-sampled hyperparameter."""
    fig, axes = _figure(nrows=1, ncols=len(panels), figsize=(4.5 * len(panels), 3.8),
                        squeeze=False)
    for ax, (param, series) in zip(axes[0], panels.items()):
        for s in series:
            colour = colours[s.method]
            ax.scatter(s.x, s.y, color=colour, alpha=0.45, s=14,
                       label=f"{s.method} (n={len(s.x)})")
            centers = [b.center for b in s.bins]
            means = [b.mean for b in s.bins]
            err = np.array([[b.mean - b.ci_low, b.ci_high - b.mean] for b in s.bins]).T
            ax.errorbar(centers, means, yerr=np.nan_to_num(err), color=colour, marker="s",
                        capsize=3, linewidth=1.2)
        if log.get(param):
            ax.set_xscale("log")
        ax.set_xlabel(param + (" (log scale)" if log.get(param) else ""))
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{suptitle}\npoints: completed trials; squares: binned mean +- 95% "
                 "t-interval", fontsize=9)
    fig.tight_layout()
    return _save(fig, path)
