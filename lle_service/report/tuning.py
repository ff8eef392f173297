"""Sampled sweeps (a sweep with a ``search`` block) in the report: each run's configuration,
the best configuration per method with its completed seeds, the trials a scheduler stopped,
and which sampled hyperparameters the final score depends on.

A sampled trial's run carries its values (tags ``sampled.<path>``, JSON), the id its seeds
share (``search.config_id``) and the distributions (``search.space``). Per env, method and
grid value (the grid's other axes), the configurations are compared by the mean final
score of their completed seeds (a run's last logged value of the metric: every completed
trial of a sweep ends at its stop.env_steps); the best one's runs stand for the method in
the report's other sections, the other configurations are listed, never averaged in, and so
is every early-stopped trial (its score is at fewer env steps). The sensitivity section
draws every completed trial's final score against each numeric sampled hyperparameter and
ranks them by fANOVA importance (``importance``) per env and method.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any

from lle_service.report.context import ReportContext
from lle_service.report.data import RunRecord, early_stopped, exclusion_reason
from lle_service.report.importance import (
    MIN_IMPORTANCE_TRIALS,
    Importance,
    fanova_importance,
)
from lle_service.report.page import slug, write_csv
from lle_service.report.plots import ScatterSeries, metric_label, sampled_sensitivity_figure
from lle_service.report.stats import (
    binned_means,
    group_by,
    mean_and_se,
    swept_params,
    variant_label,
)

SAMPLED_PREFIX = "sampled."
CONFIG_TAG = "search.config_id"
SPACE_TAG = "search.space"


def is_sampled(record: RunRecord) -> bool:
    return CONFIG_TAG in record.tags


def sampled_values(record: RunRecord) -> dict[str, Any]:
    """The run's sampled values {path: value} (from its ``sampled.<path>`` tags)."""
    out = {}
    for key, text in record.tags.items():
        if key.startswith(SAMPLED_PREFIX):
            try:
                out[key[len(SAMPLED_PREFIX):]] = json.loads(text)
            except ValueError:
                out[key[len(SAMPLED_PREFIX):]] = text
    return out


def _show(value: Any) -> str:
    return f"{value:.4g}" if isinstance(value, float) else json.dumps(value)


@dataclass
class Configuration:
    """One sampled configuration of one env, method and grid value, and its runs."""

    config_id: str
    env: str
    method: str
    group: str
    values: dict[str, Any]
    completed: list[RunRecord] = field(default_factory=list)
    stopped: list[RunRecord] = field(default_factory=list)
    other: list[tuple[RunRecord, str]] = field(default_factory=list)

    def scores(self, metric: str) -> list[float]:
        return [r.latest_metrics[metric] for r in self.completed]

    def label(self) -> str:
        return "; ".join(f"{p}={_show(v)}" for p, v in sorted(self.values.items()))


@dataclass
class Tuning:
    """The sampled runs of a report, by (env, method, grid value) and configuration."""

    metric: str
    space: dict[str, dict[str, list[Any]]]
    algorithm: str
    scheduler: str | None
    maximize: bool
    configurations: dict[tuple[str, str, str], list[Configuration]]

    @property
    def paths(self) -> list[str]:
        return list(self.space)

    def best(self, key: tuple[str, str, str]) -> Configuration | None:
        """The configuration with the best mean over its completed seeds (ties: more
        completed seeds, then the id), None if none completed."""
        done = [c for c in self.configurations[key] if c.completed]
        if not done:
            return None
        sign = 1.0 if self.maximize else -1.0
        return max(done, key=lambda c: (sign * mean_and_se(c.scores(self.metric))[0],
                                        len(c.completed), c.config_id))

    def exclusion(self, record: RunRecord) -> str | None:
        """Why a sampled run that completed is still not averaged in: it is not its
        method's best configuration (None for the best's runs and other runs)."""
        if not is_sampled(record):
            return None
        for key, configs in self.configurations.items():
            for config in configs:
                if any(r is record for r in config.completed):
                    best = self.best(key)
                    if best is not None and best.config_id != config.config_id:
                        return (f"configuration {config.config_id} of a tuning sweep, not the "
                                f"best of {key[2]} (best: {best.config_id}; see Tuning)")
                    return None
        return None

    def is_param(self, param: str) -> bool:
        """Whether an MLflow param is (inside) a sampled path: not a variant's axis."""
        return any(param == p or param.startswith(p + ".") for p in self.space)


def tuning_of(records: list[RunRecord], metric: str) -> Tuning | None:
    """The sampled runs of ``records`` by configuration (None if there are none)."""
    sampled = [r for r in records if is_sampled(r) and all(t in r.tags for t in
                                                           ("env", "method", "seed"))]
    if not sampled:
        return None
    first = sampled[0].tags
    space: dict[str, dict[str, list[Any]]] = {}
    for record in sampled:
        try:
            space.update(json.loads(record.tags.get(SPACE_TAG, "{}")))
        except ValueError:
            continue
    maximize = not (first.get("search.metric") == metric and first.get("search.mode") == "min")
    tuning = Tuning(metric, space, first.get("search.algorithm", "?"),
                    first.get("search.scheduler"), maximize, {})
    for (env, method), runs in group_by(sampled, lambda r: (r.env, r.method)).items():
        grid_params = [p for p in swept_params([r.params for r in runs]) if not tuning.is_param(p)]
        for record in runs:
            group = variant_label(method, {p: record.params.get(p, "-") for p in grid_params})
            key = (env, method, group)
            configs = tuning.configurations.setdefault(key, [])
            config_id = record.tags[CONFIG_TAG]
            config = next((c for c in configs if c.config_id == config_id), None)
            if config is None:
                config = Configuration(config_id, env, method, group, sampled_values(record))
                configs.append(config)
            reason = exclusion_reason(record, metric)
            if early_stopped(record):
                config.stopped.append(record)
            elif reason is None:
                config.completed.append(record)
            else:
                config.other.append((record, reason))
    return tuning


# ---- sections ---------------------------------------------------------------------------


def _seeds(runs: list[RunRecord]) -> str:
    return " ".join(str(s) for s in sorted(r.seed for r in runs))


def tuning_section(ctx: ReportContext, tuning: Tuning) -> None:
    """The best configuration per env, method and grid value with its completed seeds; every
    configuration (CSV); the early-stopped trials."""
    metric = tuning.metric
    paths = tuning.paths
    best_rows, all_rows, marks = [], [], []
    for key, configs in tuning.configurations.items():
        env, method, group = key
        best = tuning.best(key)
        tried = len(configs)
        done = sum(1 for c in configs if c.completed)
        for config in configs:
            mean, se = (mean_and_se(config.scores(metric)) if config.completed
                        else (math.nan, math.nan))
            all_rows.append([env, method, group, config.config_id,
                             *(_show(config.values.get(p)) for p in paths),
                             _seeds(config.completed), len(config.completed), mean, se,
                             len(config.stopped), len(config.other),
                             "yes" if best is config else "no"])
        if best is None:
            best_rows.append([env, method, group, "-", "no configuration completed a seed", "",
                              0, math.nan, math.nan, tried, done])
            marks.append(True)
            continue
        mean, se = mean_and_se(best.scores(metric))
        best_rows.append([env, method, group, best.config_id, best.label(),
                          _seeds(best.completed), len(best.completed), mean, se, tried, done])
        marks.append(len(best.completed) < 2)
    ctx.page.heading("Tuning: best configuration per method")
    scheduler = f", early stopping by {tuning.scheduler}" if tuning.scheduler else ""
    ctx.page.text(
        f"A sampled sweep ({tuning.algorithm} search over {', '.join(paths)}{scheduler}). Per "
        f"env, method and grid value, each configuration's score is the mean over its "
        f"completed seeds of the run's last {metric} (every completed trial ends at its "
        f"stop.env_steps); the best configuration ({'highest' if tuning.maximize else 'lowest'}"
        " mean) stands for its method in the sections above, the others are listed as left "
        "out. Early-stopped trials never count: their scores are at fewer env steps.",
        note=True)
    ctx.page.warning("The best configuration's score is optimistic: it was chosen on these "
                     "same seeds. Compare methods on a rerun of each best configuration with "
                     "fresh seeds.")
    header = ["env", "method", "grid_value", "config_id", "values", "completed_seeds", "n",
              "mean", "se", "configs_tried", "configs_completed"]
    ctx.page.table(header, best_rows, write_csv(ctx.table("tuning_best.csv"), header, best_rows),
                   marks)
    all_header = ["env", "method", "grid_value", "config_id", *paths, "completed_seeds",
                  "n_completed", "mean", "se", "early_stopped", "other", "best"]
    ctx.page.csv_link(write_csv(ctx.table("tuning_configurations.csv"), all_header, all_rows))
    stopped = [(c, r) for configs in tuning.configurations.values() for c in configs
               for r in c.stopped]
    if stopped:
        rows = [[r.name, r.run_id, r.env, r.method, r.seed, c.config_id,
                 r.tags.get("lle_service.early_stopped_by", "?"),
                 r.tags.get("lle_service.stopped_at_env_steps", "?"),
                 r.latest_metrics.get(metric, math.nan)] for c, r in stopped]
        head = ["run", "run_id", "env", "method", "seed", "config_id", "stopped_by",
                "stopped_at_env_steps", f"last_{metric}"]
        ctx.page.heading("Early-stopped trials (never averaged in)", 3)
        ctx.page.text(f"{len(stopped)} trial(s) stopped by the scheduler before their "
                      "budget; their last value is at the env steps shown.", note=True)
        ctx.page.table(head, rows, write_csv(ctx.table("early_stopped.csv"), head, rows))


def _completed_trials(configs: list[Configuration], metric: str
                      ) -> list[tuple[dict[str, Any], float]]:
    return [(c.values, r.latest_metrics[metric]) for c in configs for r in c.completed]


def sampled_sensitivity_section(ctx: ReportContext, tuning: Tuning) -> None:
    """Per env: the final score of every completed trial against each numeric sampled
    hyperparameter (scatter, binned mean with 95% CI, log axis for log-sampled ones), and
    per method the hyperparameters ranked by fANOVA importance."""
    metric = tuning.metric
    numeric = [p for p, spec in tuning.space.items() if next(iter(spec)) != "choice"]
    log = {p: next(iter(tuning.space[p])) == "loguniform" for p in numeric}
    bin_rows, importance_rows, figures, warnings = [], [], [], []
    by_env_method = group_by([(k, c) for k, cs in tuning.configurations.items() for c in cs],
                             lambda kc: (kc[0][0], kc[0][1]))
    for env in sorted({env for env, _ in by_env_method}):
        panels: dict[str, list[ScatterSeries]] = {}
        for (e, method), items in sorted(by_env_method.items()):
            if e != env:
                continue
            trials = _completed_trials([c for _, c in items], metric)
            for param in numeric:
                points = [(float(v[param]), s) for v, s in trials if _number(v.get(param))]
                if not points or (log[param] and min(x for x, _ in points) <= 0):
                    continue
                xs, ys = zip(*points)
                bins = binned_means(xs, ys, log=log[param])
                bin_rows += [[env, method, param, b.low, b.high, b.center, b.n, b.mean,
                              b.ci_low, b.ci_high] for b in bins]
                panels.setdefault(param, []).append(ScatterSeries(method, list(xs), list(ys),
                                                                  bins))
            result: Importance = fanova_importance(trials, tuning.space,
                                                   seed=ctx.options.bootstrap_seed)
            if result.note:
                warnings.append(f"{env}, {method}: {result.note}.")
            if not result.ranking:
                importance_rows.append([env, method, "-", math.nan, "", result.trials,
                                        result.note or ""])
            importance_rows += [[env, method, param, value, rank, result.trials,
                                 result.note or ""]
                                for rank, (param, value) in enumerate(result.ranking, start=1)]
        if panels:
            figures.append(sampled_sensitivity_figure(
                panels, log, ctx.colours, f"final {metric_label(metric)}",
                f"Sampled sensitivity on {env}",
                ctx.figure(f"sampled_sensitivity_{slug(env)}.png")))
    ctx.page.heading("Sampled hyperparameters: sensitivity and importance")
    ctx.page.text(
        f"Every completed trial's final {metric} against each numeric sampled hyperparameter "
        "(points), with the mean per bin of equal width (in log10 for log-sampled ones) and "
        "its 95% t-interval (bins with one trial: no interval). Importance: fANOVA (Optuna's "
        "FanovaImportanceEvaluator, a seeded random forest on the completed trials of one env "
        "and method, every sampled hyperparameter, choices included); the importances of a "
        "fit sum to 1. Early-stopped trials are left out of both. Fewer than "
        f"{MIN_IMPORTANCE_TRIALS} trials: the ranking is marked.", note=True)
    for line in warnings:
        ctx.page.warning(line)
    for path in figures:
        ctx.page.image(path, path.stem)
    header = ["env", "method", "param", "importance", "rank", "trials", "note"]
    ctx.page.table(header, importance_rows,
                   write_csv(ctx.table("importance.csv"), header, importance_rows),
                   [bool(row[6]) for row in importance_rows])
    if bin_rows:
        bin_header = ["env", "method", "param", "bin_low", "bin_high", "bin_center", "n",
                      "mean", "ci_low", "ci_high"]
        ctx.page.csv_link(write_csv(ctx.table("sampled_sensitivity.csv"), bin_header, bin_rows))


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(
        float(value))
