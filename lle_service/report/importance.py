"""Which sampled hyperparameters matter: fANOVA importances of the final score over a sampled
sweep's completed trials, with Optuna's ``FanovaImportanceEvaluator`` (a random forest fitted
on the trials, its variance decomposed per hyperparameter) on an in-memory study of
``create_trial`` trials.

The importances of one fit sum to 1; they rank the hyperparameters by how much of the
score's variance over the sampled space each explains alone. A fit on few trials ranks
noise: below :data:`MIN_IMPORTANCE_TRIALS` the report says so next to the ranking.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

#: Fewer completed trials than this: the ranking is shown with a warning.
MIN_IMPORTANCE_TRIALS = 20
#: Trees of the forest (Optuna's default), fixed with the seed: one report, one ranking.
N_TREES = 64


@dataclass(frozen=True)
class Importance:
    """A ranking ``[(path, importance), ...]`` (descending; empty when none could be fitted),
    the trials it rests on, and why it is missing or weak (None: neither)."""

    ranking: list[tuple[str, float]]
    trials: int
    note: str | None


def optuna_distribution(spec: Mapping[str, Sequence[Any]]) -> Any:
    """The Optuna distribution of a distribution's YAML spelling (``{loguniform: [a, b]}``,
    as the run tag ``search.space`` records it)."""
    from optuna.distributions import (
        CategoricalDistribution,
        FloatDistribution,
        IntDistribution,
    )

    ((kind, args),) = spec.items()
    if kind == "choice":
        return CategoricalDistribution([category(v) for v in args])
    if kind in ("randint", "qrandint"):
        return IntDistribution(int(args[0]), int(args[1]),
                               step=int(args[2]) if kind == "qrandint" else 1)
    return FloatDistribution(float(args[0]), float(args[1]), log=kind == "loguniform",
                             step=float(args[2]) if kind == "quniform" else None)


def category(value: Any) -> Any:
    """A choice value as an Optuna category (lists and mappings as their JSON text)."""
    return value if value is None or isinstance(value, (bool, int, float, str)) else (
        json.dumps(value, sort_keys=True))


def _param(dist: Any, value: Any) -> Any:
    from optuna.distributions import CategoricalDistribution, IntDistribution

    if isinstance(dist, CategoricalDistribution):
        return category(value)
    if isinstance(dist, IntDistribution):
        return int(value)
    # Tune's quantized draws carry float noise (0.30000000000000004): back onto the grid.
    step = getattr(dist, "step", None)
    value = float(value)
    return dist.low + round((value - dist.low) / step) * step if step else value


def fanova_importance(trials: Sequence[tuple[Mapping[str, Any], float]],
                      space: Mapping[str, Mapping[str, Sequence[Any]]], *,
                      seed: int = 0) -> Importance:
    """fANOVA importance of each path of ``space`` ({path: YAML spelling}) for the score,
    from ``trials`` [(sampled values {path: value}, final score)]; the forest is seeded."""
    import optuna
    from optuna.importance import FanovaImportanceEvaluator, get_param_importances

    usable = [(values, float(score)) for values, score in trials
              if math.isfinite(float(score)) and all(p in values for p in space)]
    n = len(usable)
    if n < 2:
        return Importance([], n, f"{n} completed trial(s): nothing to fit")
    if len({score for _, score in usable}) == 1:
        return Importance([], n, "every trial has the same score: no variance to explain")
    if len({json.dumps({p: v[p] for p in space}, sort_keys=True) for v, _ in usable}) == 1:
        return Importance([], n, f"the {n} completed trials share one configuration: "
                          "nothing to rank")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    distributions = {path: optuna_distribution(spec) for path, spec in space.items()}
    study = optuna.create_study(direction="maximize")
    study.add_trials([
        optuna.trial.create_trial(
            params={p: _param(d, values[p]) for p, d in distributions.items()},
            distributions=distributions, value=score)
        for values, score in usable])
    try:
        importances = get_param_importances(
            study, evaluator=FanovaImportanceEvaluator(n_trees=N_TREES, seed=seed),
            normalize=True)
    except RuntimeError as err:  # e.g. every tree of the forest without variance
        return Importance([], n, f"fANOVA could not be fitted: {err}")
    ranking = sorted(((p, float(v)) for p, v in importances.items()),
                     key=lambda item: (-item[1], item[0]))
    note = None
    if n < MIN_IMPORTANCE_TRIALS:
        note = (f"only {n} completed trial(s) (fewer than {MIN_IMPORTANCE_TRIALS}): the "
                "forest is fitted on too few points for this ranking to be more than a hint")
    return Importance(ranking, n, note)
