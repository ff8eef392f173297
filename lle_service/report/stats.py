"""The numbers behind ``lle-service report``: learning curves, final scores, normalisation,
rliable aggregates with stratified-bootstrap CIs, performance profiles, IQM sample-efficiency
curves, env steps to a level, probabilities of improvement, power, sensitivity and the
compute table.

Plain numpy (and rliable) on plain data: nothing here talks to MLflow or draws. Definitions
(rliable: Agarwal et al., "Deep RL at the Edge of the Statistical Precipice",
NeurIPS 2021):

* **Headline metric**: ``eval/episode_return_mean``, the mean undiscounted return of the
  deterministic policy tanh(mean) over the evaluation episodes, and ``eval/success_rate``
  where the env defines success. The training return (stochastic policy, exploration
  included) is a secondary curve only.
* **Evaluation curves** are drawn at the evaluated steps only: at each step that some run
  evaluated, the mean over the runs that evaluated there (never interpolated between
  evaluations). **Densely logged curves** (the training return) go on a grid of ``points``
  evenly spaced env steps from the earliest first to the latest last logged step of the
  env's runs; each run is linearly interpolated inside its own logged range and missing
  (NaN) outside it, never extrapolated.
* **Standard error** at a curve point: sample standard deviation (ddof = 1) over the runs
  covering it divided by sqrt(n). A band is drawn only where n >= :data:`MIN_RUNS` (5).
* **Final budget** of an env: the smallest last logged step of the metric among its
  included runs; every run is scored at that step (interpolated between its two nearest
  logged points when it logged none exactly there; the final-scores table says which).
* **Normalisation** (``reference``, the default): per env, ``(score - random) / (upper -
  random)`` with the env's fixed references (:mod:`lle_service.report.references`: the
  uniform-random policy's measured return and the env's upper reference: its maximum return,
  or a published score of a competent SAC where the return has no useful bound), never
  quantities of the compared runs; an env without both references is aggregated only
  within itself, on raw scores. ``none``: raw scores everywhere (across-env aggregates then
  mix return scales).
  Min-max over the compared runs is refused: a normalised score would move when a method is
  added, and the best and worst run of an env are pinned to 1 and 0.
* **Aggregates** (rliable): a variant's scores form a (runs x tasks) matrix (rows: the seeds
  present in every one of its envs, ascending; columns: envs, sorted). IQM (the 25%-trimmed
  mean over all runs and tasks), median and mean of the per-task mean scores, and the
  optimality gap ``1 - mean(min(score, 1))`` (normalised scores only), each with a 95%
  percentile CI from rliable's stratified bootstrap (runs resampled with replacement within
  each task, independently per task). Within one env the same on a (runs x 1) matrix.
* **Performance profile**: the fraction of runs x tasks whose normalised score exceeds tau,
  for tau on a grid, with stratified-bootstrap 95% CI bands (rliable).
* **IQM sample-efficiency curve**: at each step where every run of the set evaluated, the
  IQM over runs x tasks of the (normalised) evaluation return, with stratified-bootstrap
  95% CIs (each step bootstrapped independently).
* **Probability of improvement** P(X > Y): per task the Mann-Whitney probability that a
  run of X beats a run of Y (ties count 1/2), averaged over the common tasks, with a
  stratified independent-samples bootstrap CI (rliable). Rank based, so raw and normalised
  scores give the same value: it is computed on raw final scores over every common env,
  and per env where two variants share more than one.
* **Env steps to a level**: per env with references, the level = fraction (``0.5`` and
  ``0.8`` by default) x the IQM over the runs of :data:`BASELINE_METHOD` (``sac``) of their
  normalised final scores (no level where that IQM is <= 0, or where the env has no
  references: a fraction of a raw return is no level when returns are negative). Per run,
  the first evaluated step <= the env's final budget at which its normalised evaluation
  return is >= the level; a run that never gets there is *censored* and counts as the
  budget, the largest possible value. Per env and variant: IQM over runs of those steps;
  across envs: IQM over runs x envs of steps / budget (1 = censored); stratified-bootstrap
  95% CIs. The IQM drops the top quarter, so it is exactly the IQM of the unknown true
  steps while at most floor(N / 4) of its N values are censored
  (:func:`iqm_unaffected_by_censoring`), and a lower bound beyond; the tables count the
  censored runs and say which case holds.
* **Power** (smallest detectable difference): for sac_lle against each other variant, per
  env and across the referenced envs they share, the smallest true difference that a
  two-sided test at :data:`POWER_ALPHA` (0.05) detects with probability :data:`POWER` (0.8),
  at the observed spread and seeds. Mean: Welch's t-test, its standard error and
  Welch-Satterthwaite degrees of freedom from each method's per-env sample SDs
  (:func:`mean_difference_se`), the difference solved from the noncentral t distribution
  (:func:`minimum_detectable_difference`). IQM: a z-test, each IQM's standard error read off
  its stratified-bootstrap 95% CI as width / (2 x 1.96) (:func:`se_from_ci`; the IQM's
  sampling distribution has no closed form, so this is an approximation).
* **Small n**: a cell (an env x variant, or a variant's runs per task) with fewer than
  :data:`MIN_RUNS` runs is marked in every table and figure and its CI labelled not
  meaningful (a bootstrap over 2-4 runs mostly resamples the same values; with n = 2,
  P(improvement) can only take 0, 1/4, 1/2, 3/4, 1 per task and its CI is typically [0, 1]).
* rliable draws its bootstrap indices from numpy's global RNG (it ignores ``random_state``
  for them), so each estimate reseeds it with ``seed`` and restores the caller's state
  afterwards: an estimate does not depend on which other variants are in the report.
* **Variant**: a method plus the values of the hyperparameters swept for it in an env
  (params that differ between its runs there, other than ``seed`` and ``tracking.*``); a
  method that is not swept is its own variant.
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
#: The headline metric: deterministic-policy evaluation return.
DEFAULT_METRIC = "eval/episode_return_mean"
#: The secondary curve (stochastic training policy).
TRAINING_METRIC = "train/episode_return_mean"
NORMALIZATIONS = ("reference", "none")
#: Normalisations that are refused, and why.
REFUSED_NORMALIZATIONS = {
    "minmax": "min-max over the compared runs is not offered: it pins each env's best and "
              "worst run to 1 and 0 and moves every score when a method is added",
}
#: Fewer runs than this in a cell: marked, CI not meaningful, no band drawn.
MIN_RUNS = 5
#: The rliable aggregates of normalised scores; raw scores get all but the optimality gap.
AGGREGATES = ("iqm", "median", "mean", "optimality_gap")
RAW_AGGREGATES = ("iqm", "median", "mean")
CONFIDENCE = 0.95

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
    """Mean, standard error and run count at each curve point (NaN where undefined)."""

    grid: np.ndarray
    mean: np.ndarray
    se: np.ndarray
    n: np.ndarray


@dataclass(frozen=True)
class IntervalEstimate:
    point: float
    low: float
    high: float


def enough_runs(n: int) -> bool:
    """Whether a CI over ``n`` runs per task means anything (n >= MIN_RUNS)."""
    return n >= MIN_RUNS


def small_n_label(n: int) -> str:
    """'' for n >= MIN_RUNS, else the mark every table and figure carries."""
    return "" if enough_runs(n) else f"n={n} < {MIN_RUNS}: CI not meaningful"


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


def at_logged_steps(series: Series, grid: np.ndarray) -> np.ndarray:
    """The series' values at the grid steps it logged; NaN at every other step."""
    index = {float(s): float(v) for s, v in zip(series.steps, series.values)}
    return np.array([index.get(float(step), np.nan) for step in grid])


def logged_steps(series: Sequence[Series]) -> np.ndarray:
    """Every step at which at least one of the series logged, ascending."""
    return np.unique(np.concatenate([s.steps for s in series]))


def shared_steps(series: Sequence[Series]) -> np.ndarray:
    """The steps at which every one of the series logged, ascending."""
    common = set(series[0].steps.tolist())
    for s in series[1:]:
        common &= set(s.steps.tolist())
    return np.array(sorted(common), dtype=np.float64)


def matrix_stats(matrix: np.ndarray, grid: np.ndarray) -> CurveStats:
    """Mean and standard error over the rows of a (runs x grid) matrix with NaN gaps."""
    covered = ~np.isnan(matrix)
    n = covered.sum(axis=0)
    filled = np.where(covered, matrix, 0.0)
    mean = np.divide(filled.sum(axis=0), n, out=np.full(grid.shape, np.nan), where=n > 0)
    sq_dev = np.where(covered, (matrix - mean) ** 2, 0.0).sum(axis=0)
    var = np.divide(sq_dev, n - 1, out=np.full(grid.shape, np.nan), where=n > 1)
    return CurveStats(grid=grid, mean=mean, se=np.sqrt(var / np.maximum(n, 1)), n=n)


def curve_stats(series: Sequence[Series], grid: np.ndarray) -> CurveStats:
    """Interpolated curve statistics (dense metrics; see the module docstring)."""
    return matrix_stats(np.stack([interpolate(s, grid) for s in series]), grid)


def evaluation_curve_stats(series: Sequence[Series], grid: np.ndarray) -> CurveStats:
    """Curve statistics at evaluated steps only: each run counts where it evaluated."""
    return matrix_stats(np.stack([at_logged_steps(s, grid) for s in series]), grid)


def final_budget(series: Sequence[Series]) -> float:
    """The smallest last logged step: a budget every run reached."""
    return min(s.last_step for s in series)


def value_at(series: Series, step: float) -> float:
    """The series linearly interpolated at ``step`` (inside its logged range)."""
    return float(np.interp(step, series.steps, series.values))


def logged_at(series: Series, step: float) -> bool:
    """Whether the series has a point exactly at ``step`` (its score is not interpolated)."""
    return bool(np.any(series.steps == step))


def mean_and_se(values: Sequence[float]) -> tuple[float, float]:
    """Sample mean and standard error (ddof = 1; NaN for fewer than two values)."""
    mean = float(np.mean(values))
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return mean, se


def check_normalization(method: str) -> None:
    """ValueError naming what is allowed, for a refused or unknown normalisation."""
    if method in REFUSED_NORMALIZATIONS:
        raise ValueError(f"--normalize {method}: {REFUSED_NORMALIZATIONS[method]}; allowed: "
                         f"{', '.join(NORMALIZATIONS)}")
    if method not in NORMALIZATIONS:
        raise ValueError(f"--normalize {method!r}: unknown; allowed: {', '.join(NORMALIZATIONS)}")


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


def aggregate_functions() -> dict[str, Callable[[np.ndarray], float]]:
    """rliable's aggregate of each name in :data:`AGGREGATES` on a (runs x tasks) matrix."""
    from rliable import metrics

    return {"iqm": metrics.aggregate_iqm, "median": metrics.aggregate_median,
            "mean": metrics.aggregate_mean, "optimality_gap": metrics.aggregate_optimality_gap}


def aggregate_estimates(
    scores: np.ndarray, names: Sequence[str], *, reps: int, seed: int
) -> dict[str, IntervalEstimate]:
    """The named aggregates of a (runs x tasks) matrix with stratified-bootstrap 95% CIs."""
    from rliable import library

    functions = aggregate_functions()
    chosen = [functions[name] for name in names]

    def all_of(x: np.ndarray) -> np.ndarray:
        return np.array([f(x) for f in chosen])

    with seeded_global_numpy(seed):
        points, intervals = library.get_interval_estimates(
            {"x": scores}, all_of, reps=reps, confidence_interval_size=CONFIDENCE)
    point, (low, high) = points["x"], intervals["x"]
    return {name: IntervalEstimate(float(point[i]), float(low[i]), float(high[i]))
            for i, name in enumerate(names)}


def iqm_curve(
    scores: np.ndarray, *, reps: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM at each step of a (runs x tasks x steps) array with stratified-bootstrap 95% CIs:
    (point, low, high), each [steps]."""
    import scipy.stats
    from rliable import library

    def per_step(x: np.ndarray) -> np.ndarray:
        # rliable's aggregate_iqm (trim_mean over runs x tasks) of every step in one call.
        return scipy.stats.trim_mean(x.reshape(-1, x.shape[-1]), proportiontocut=0.25, axis=0)

    with seeded_global_numpy(seed):
        points, intervals = library.get_interval_estimates(
            {"x": scores}, per_step, reps=reps, confidence_interval_size=CONFIDENCE)
    return points["x"], intervals["x"][0], intervals["x"][1]


def performance_profile(
    scores: np.ndarray, taus: np.ndarray, *, reps: int, seed: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fraction of runs x tasks with score > tau for each tau, with stratified-bootstrap 95%
    CI bands (rliable's score distribution): (profile, low, high), each [taus]."""
    from rliable import library

    with seeded_global_numpy(seed):
        profiles, cis = library.create_performance_profile(
            {"x": scores}, taus, reps=reps, confidence_interval_size=CONFIDENCE)
    return profiles["x"], cis["x"][0], cis["x"][1]


def improvement_probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """rliable's P(X > Y) (``metrics.probability_of_improvement``: per task the Mann-Whitney
    U of X over Y divided by n_x n_y, averaged over tasks) as a 1-element array, computed
    by counting pairs in numpy: U = #(x > y) + #(x = y) / 2. The same number, without
    scipy's per-call overhead inside the bootstrap loop (it dominated the report's time)."""
    a, b = x[:, None, :], y[None, :, :]
    per_task = ((a > b).sum(axis=(0, 1)) + 0.5 * (a == b).sum(axis=(0, 1))) / (
        x.shape[0] * y.shape[0])
    return np.array([per_task.mean()])


def probability_of_improvement(
    x: np.ndarray, y: np.ndarray, *, reps: int, seed: int
) -> IntervalEstimate:
    """P(X > Y) of two (runs x tasks) matrices over the same tasks, with a stratified
    (independent-samples) bootstrap 95% CI."""
    from rliable import library

    with seeded_global_numpy(seed):
        points, intervals = library.get_interval_estimates(
            {"x": [x, y]}, improvement_probability, reps=reps,
            confidence_interval_size=CONFIDENCE)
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


@dataclass(frozen=True)
class Bin:
    """Scores of the runs whose hyperparameter value lies in [low, high]: their mean and a
    95% t-interval of it (NaN with fewer than 2 runs)."""

    low: float
    high: float
    center: float
    n: int
    mean: float
    ci_low: float
    ci_high: float


def binned_means(x: Sequence[float], y: Sequence[float], *, log: bool,
                 bins: int | None = None) -> list[Bin]:
    """``y`` against ``x`` in equal-width bins of x (of log10 x with ``log``), empty bins
    left out. Default: one bin per 4 runs, 2 to 8 bins. The interval is mean +- t(0.975,
    n - 1) * SE (a t-interval: a handful of runs per bin)."""
    from scipy import stats as scipy_stats

    xs = np.asarray(x, dtype=float)
    ys = np.asarray(y, dtype=float)
    if xs.size == 0:
        return []
    scale = np.log10(xs) if log else xs
    count = bins or int(min(8, max(2, xs.size // 4)))
    lo, hi = float(scale.min()), float(scale.max())
    if hi == lo:
        hi = lo + 1e-12
    edges = np.linspace(lo, hi, count + 1)
    index = np.clip(np.searchsorted(edges, scale, side="right") - 1, 0, count - 1)
    out = []
    for b in range(count):
        values = ys[index == b]
        if values.size == 0:
            continue
        mean, se = mean_and_se(values.tolist())
        if values.size >= 2:
            half = float(scipy_stats.t.ppf(0.975, values.size - 1)) * se
        else:
            half = math.nan
        low, high = edges[b], edges[b + 1]
        center = (low + high) / 2
        if log:
            low, high, center = 10 ** low, 10 ** high, 10 ** center
        out.append(Bin(float(low), float(high), float(center), int(values.size), mean,
                       mean - half, mean + half))
    return out


# ---- steps to a fraction of the baseline's final level ---------------------------------

#: The method whose final level defines the steps-to-level targets.
BASELINE_METHOD = "sac"
#: Default fractions of the baseline's final level (``--level-fractions``): 0.5, where the
#: curves are still steep and the methods' speeds differ most, and 0.8, close to the final
#: level but below it, so most baseline runs reach it within the budget.
DEFAULT_LEVEL_FRACTIONS = (0.5, 0.8)


@dataclass(frozen=True)
class Crossing:
    """A run's first evaluated step at or above a level, or the budget (``censored``) if it
    never got there by the budget."""

    step: float
    censored: bool


def first_crossing(series: Series, level: float, budget: float) -> Crossing:
    """The first logged step <= ``budget`` whose value is >= ``level``; censored at
    ``budget`` where none is. Logged steps only: a level reached between two evaluations
    counts at the later one, as the evaluation curves show it."""
    hits = np.flatnonzero((series.steps <= budget) & (series.values >= level))
    if hits.size:
        return Crossing(float(series.steps[hits[0]]), False)
    return Crossing(float(budget), True)


def iqm_unaffected_by_censoring(censored: int, total: int) -> bool:
    """Whether the IQM of ``total`` values, ``censored`` of which are lower bounds set to
    the largest possible value (the budget), equals the IQM of the true values: it does as
    long as every censored value lies in the trimmed top quarter, i.e. ``censored <=
    floor(total / 4)`` (the IQM, like ``scipy.stats.trim_mean(x, 0.25)``, drops
    ``floor(0.25 total)`` values at each end). Beyond that the IQM is a lower bound."""
    return censored <= int(0.25 * total)


# ---- power: the smallest difference the design could detect -----------------------------

#: The power analysis' significance level (two-sided) and power.
POWER_ALPHA = 0.05
POWER = 0.8


def minimum_detectable_difference(se: float, df: float = math.inf, *,
                                  alpha: float = POWER_ALPHA, power: float = POWER) -> float:
    """The smallest true difference a two-sided level-``alpha`` t-test of a difference with
    standard error ``se`` and ``df`` degrees of freedom (a z-test for ``df = inf``) rejects
    with probability ``power``: the ``delta`` solving P(|T| > t_{1-alpha/2, df}) = power
    for T ~ noncentral t(df, delta / se). NaN where ``se`` or ``df`` is undefined."""
    from scipy import optimize
    from scipy import stats as scipy_stats

    if not (math.isfinite(se) and se >= 0) or math.isnan(df) or df <= 0:
        return math.nan
    if se == 0:
        return 0.0
    if math.isinf(df):
        z = float(scipy_stats.norm.ppf(1 - alpha / 2))

        def rejects(nc: float) -> float:
            return float(scipy_stats.norm.sf(z - nc) + scipy_stats.norm.cdf(-z - nc))
    else:
        t = float(scipy_stats.t.ppf(1 - alpha / 2, df))

        def rejects(nc: float) -> float:
            # P(T < -t) as P(T' > t) with T' ~ nct(df, -nc): scipy's nct.cdf returns NaN far
            # in the lower tail, where its sf of the mirrored variable returns the ~0.
            return float(scipy_stats.nct.sf(t, df, nc) + scipy_stats.nct.sf(t, df, -nc))

    high = 1.0
    while rejects(high) < power:  # the power grows with the noncentrality
        high *= 2
    return se * float(optimize.brentq(lambda nc: rejects(nc) - power, 0.0, high, xtol=1e-10))


def mean_difference_se(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(standard error, Welch-Satterthwaite degrees of freedom) of the difference of the
    across-task means (1/m) sum_j (mean x_j - mean y_j) of two (runs x tasks) matrices
    over the same m tasks: each (method, task) contributes c = s^2 / (n m^2) (s: its
    sample standard deviation, ddof = 1, over its n runs), se = sqrt(sum c), df = (sum c)^2
    / sum(c^2 / (n - 1)). For one task: Welch's two-sample t-test. NaN below 2 runs."""
    if x.shape[0] < 2 or y.shape[0] < 2 or x.shape[1] != y.shape[1]:
        return math.nan, math.nan
    tasks = x.shape[1]
    parts = [(np.var(m, axis=0, ddof=1) / (m.shape[0] * tasks ** 2), m.shape[0] - 1)
             for m in (x, y)]
    total = float(sum(c.sum() for c, _ in parts))
    if total == 0:
        return 0.0, math.inf
    denominator = float(sum((c ** 2).sum() / dof for c, dof in parts))
    return math.sqrt(total), (total ** 2 / denominator if denominator > 0 else math.inf)


def se_from_ci(low: float, high: float, confidence: float = CONFIDENCE) -> float:
    """A standard error read off a ``confidence`` CI as its width / (2 z): exact for a
    normal estimate, an approximation for a percentile bootstrap CI (used for the IQM,
    whose sampling distribution has no closed form)."""
    from scipy import stats as scipy_stats

    return (high - low) / (2 * float(scipy_stats.norm.ppf(0.5 + confidence / 2)))
