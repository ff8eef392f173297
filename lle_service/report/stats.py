"""The numbers behind ``lle-service report``: learning curves on a common step grid, final
scores, rliable aggregates, hyperparameter sensitivity and the compute table.

Plain numpy (and rliable) on plain data: nothing here talks to MLflow or draws. Definitions:

* **Grid.** Per environment, one grid shared by every method: ``points`` evenly spaced env
  steps from the earliest first logged step to the latest last logged step of the metric
  over the environment's included runs. Each run is linearly interpolated onto the grid
  points inside its own logged range [first step, last step] and is missing (NaN) outside
  it: a run is never extrapolated, so ``n`` (the runs averaged) can vary along the grid.
* **Standard error** at a grid point: the sample standard deviation (ddof = 1) of the runs
  covering it divided by sqrt(n); undefined (NaN) when n < 2.
* **Final budget** of an environment: the smallest last logged step among its included runs,
  so every run (every method) is scored at the same budget, by interpolation at that step.
* **Aggregates** (rliable): the final scores of a variant form a (seeds x environments)
  matrix, rows in ascending seed order (the seeds present in every one of the variant's
  environments), columns in sorted environment order; IQM and mean with stratified-bootstrap
  95% percentile CIs, and the probability of improvement of each ``sac_lle`` variant over
  each other variant on their common environments. rliable draws its bootstrap indices from
  numpy's global RNG (it ignores ``random_state`` for them), so each estimate reseeds it with
  ``seed`` (and restores the caller's state afterwards): an estimate does not depend on which
  other variants are in the report.
* **Normalisation** (``minmax``): per environment, (score - min) / (max - min) over the final
  scores of every included run, so environments with different return scales can be
  aggregated; ``none`` aggregates raw scores.
* **Variant**: a method plus the values of the hyperparameters swept for it in an
  environment (params that differ between its runs there, other than ``seed`` and
  ``tracking.*``); a method that is not swept is its own variant.
"""

from __future__ import annotations

import contextlib
import math
import statistics
from dataclasses import dataclass
from typing import Callable, Hashable, Iterator, Mapping, Sequence, TypeVar

import numpy as np

#: Params that differ between runs without being hyperparameters.
NOT_SWEPT_PARAMS = frozenset({"seed"})
NOT_SWEPT_PREFIXES = ("tracking.",)
PROPOSED_METHOD = "sac_lle"
#: The metric of the learning curves and final scores unless --metric says otherwise.
DEFAULT_METRIC = "train/episode_return_mean"
NORMALIZATIONS = ("minmax", "none")

T = TypeVar("T")
K = TypeVar("K", bound=Hashable)


@dataclass(frozen=True)
class Series:
    """One metric of one run: strictly increasing steps and their values."""

    steps: np.ndarray
    values: np.ndarray

    @property
    def first_step(self) -> float:
        return float(self.steps[0])

    @property
    def last_step(self) -> float:
        return float(self.steps[-1])


@dataclass(frozen=True)
class CurveStats:
    """Mean, standard error and run count at each grid point (NaN where undefined)."""

    grid: np.ndarray
    mean: np.ndarray
    se: np.ndarray
    n: np.ndarray


@dataclass(frozen=True)
class IntervalEstimate:
    point: float
    low: float
    high: float


def series_from_points(points: Sequence[tuple[int, float]]) -> Series:
    """(step, value) pairs in logging order -> a Series; a step logged twice keeps its last
    value."""
    by_step: dict[int, float] = {}
    for step, value in points:
        by_step[int(step)] = float(value)
    steps = np.array(sorted(by_step), dtype=np.float64)
    return Series(steps=steps, values=np.array([by_step[int(s)] for s in steps]))


def common_grid(series: Sequence[Series], points: int) -> np.ndarray:
    """``points`` evenly spaced steps from the earliest first step to the latest last step."""
    lo = min(s.first_step for s in series)
    hi = max(s.last_step for s in series)
    return np.linspace(lo, hi, points)


def interpolate(series: Series, grid: np.ndarray) -> np.ndarray:
    """Linear interpolation onto ``grid``; NaN outside the series' logged range."""
    values = np.interp(grid, series.steps, series.values)
    outside = (grid < series.first_step) | (grid > series.last_step)
    return np.where(outside, np.nan, values)


def curve_stats(series: Sequence[Series], grid: np.ndarray) -> CurveStats:
    """Mean and standard error across runs at each grid point (see the module docstring)."""
    matrix = np.stack([interpolate(s, grid) for s in series])
    covered = ~np.isnan(matrix)
    n = covered.sum(axis=0)
    filled = np.where(covered, matrix, 0.0)
    mean = np.divide(filled.sum(axis=0), n, out=np.full(grid.shape, np.nan), where=n > 0)
    sq_dev = np.where(covered, (matrix - mean) ** 2, 0.0).sum(axis=0)
    var = np.divide(sq_dev, n - 1, out=np.full(grid.shape, np.nan), where=n > 1)
    return CurveStats(grid=grid, mean=mean, se=np.sqrt(var / np.maximum(n, 1)), n=n)


def final_budget(series: Sequence[Series]) -> float:
    """The smallest last logged step: a budget every run reached."""
    return min(s.last_step for s in series)


def value_at(series: Series, step: float) -> float:
    """The series linearly interpolated at ``step`` (inside its logged range)."""
    return float(np.interp(step, series.steps, series.values))


def mean_and_se(values: Sequence[float]) -> tuple[float, float]:
    """Sample mean and standard error (ddof = 1; NaN for fewer than two values)."""
    mean = float(np.mean(values))
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return mean, se


def normalize_scores(scores: Mapping[str, float], method: str) -> dict[str, float]:
    """Scores of one environment (keyed by run) normalised as ``method`` says."""
    if method == "none":
        return dict(scores)
    if method != "minmax":
        raise ValueError(f"unknown normalization {method!r}; allowed: {', '.join(NORMALIZATIONS)}")
    lo, hi = min(scores.values()), max(scores.values())
    span = hi - lo if hi > lo else 1.0
    return {key: (value - lo) / span for key, value in scores.items()}


def is_swept_candidate(param: str) -> bool:
    return param not in NOT_SWEPT_PARAMS and not param.startswith(NOT_SWEPT_PREFIXES)


def swept_params(params_of_runs: Sequence[Mapping[str, str]]) -> list[str]:
    """Sorted params whose value differs between the given runs (missing counts as a value)."""
    keys = sorted({key for params in params_of_runs for key in params if is_swept_candidate(key)})
    return [key for key in keys if len({params.get(key) for params in params_of_runs}) > 1]


def variant_label(method: str, values: Mapping[str, str]) -> str:
    """``method`` or ``method [a=1, b=2]``."""
    if not values:
        return method
    return f"{method} [{', '.join(f'{k}={v}' for k, v in sorted(values.items()))}]"


@contextlib.contextmanager
def seeded_global_numpy(seed: int) -> Iterator[None]:
    """Seed numpy's global RNG (what rliable's bootstrap draws from), restore it after."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def iqm_and_mean(scores: np.ndarray) -> np.ndarray:
    """rliable's IQM and mean of a (runs x tasks) matrix, as [iqm, mean]."""
    from rliable import metrics

    return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_mean(scores)])


def aggregate_estimates(
    scores: np.ndarray, *, reps: int, seed: int
) -> tuple[IntervalEstimate, IntervalEstimate]:
    """(IQM, mean) of a (runs x tasks) matrix with stratified-bootstrap 95% CIs."""
    from rliable import library

    with seeded_global_numpy(seed):
        points, intervals = library.get_interval_estimates(
            {"x": scores}, iqm_and_mean, reps=reps, confidence_interval_size=0.95
        )
    point, (low, high) = points["x"], intervals["x"]
    return (IntervalEstimate(float(point[0]), float(low[0]), float(high[0])),
            IntervalEstimate(float(point[1]), float(low[1]), float(high[1])))


def improvement_probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """rliable's P(X > Y) averaged over tasks, as a 1-element array."""
    from rliable import metrics

    return np.array([metrics.probability_of_improvement(x, y)])


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, *, reps: int, seed: int
) -> IntervalEstimate:
    """P(X > Y) of two (runs x tasks) matrices over the same tasks, with a stratified
    (independent-samples) bootstrap 95% CI."""
    from rliable import library

    with seeded_global_numpy(seed):
        points, intervals = library.get_interval_estimates(
            {"x": [x, y]}, improvement_probability, reps=reps, confidence_interval_size=0.95
        )
    return IntervalEstimate(float(points["x"][0]), float(intervals["x"][0][0]),
                            float(intervals["x"][1][0]))


def score_matrix(
    scores: Mapping[tuple[str, int], float], envs: Sequence[str]
) -> tuple[np.ndarray, list[int]]:
    """(seeds x envs) matrix from {(env, seed): score}, using the seeds present in every env
    (ascending); returns the matrix and those seeds."""
    seeds = sorted(set.intersection(*({s for e, s in scores if e == env} for env in envs)))
    matrix = np.array([[scores[(env, seed)] for env in envs] for seed in seeds], dtype=float)
    return matrix.reshape(len(seeds), len(envs)), seeds


def median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else math.nan


def training_phase_throughput(env_steps_per_s: Series, updates_per_s: Series) -> tuple[float, float]:
    """One run's (env steps/s, updates/s): medians over its training iterations (those with
    updates, i.e. after the uniform-random warm-up); over every iteration if none had any."""
    ups = dict(zip(updates_per_s.steps.tolist(), updates_per_s.values.tolist()))
    training = [step for step, value in ups.items() if value > 0]
    sps = dict(zip(env_steps_per_s.steps.tolist(), env_steps_per_s.values.tolist()))
    if not training:
        return median(list(sps.values())), 0.0
    return (median([sps[s] for s in training if s in sps]),
            median([ups[s] for s in training]))


def numeric_values(values: Sequence[str]) -> list[float] | None:
    """The values as floats if every one parses as a finite number, else None."""
    out = []
    for value in values:
        try:
            number = float(value)
        except ValueError:
            return None
        if not math.isfinite(number):
            return None
        out.append(number)
    return out


def sort_param_values(values: Sequence[str]) -> list[str]:
    """Numeric values in numeric order, others in string order."""
    numbers = numeric_values(values)
    if numbers is None:
        return sorted(values)
    return [v for _, v in sorted(zip(numbers, values))]


def group_by(items: Sequence[T], key: Callable[[T], K]) -> dict[K, list[T]]:
    """{key(item): [items...]} in first-seen order."""
    out: dict[K, list[T]] = {}
    for item in items:
        out.setdefault(key(item), []).append(item)
    return out
