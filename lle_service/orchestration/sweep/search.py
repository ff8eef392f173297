"""A sweep's ``search`` block on Ray Tune: its distributions as Tune domains, and the search
algorithm that draws the trials' configurations.

``random`` (the default) is Tune's ``BasicVariantGenerator`` with ``constant_grid_search``:
for each of ``num_samples`` samples it draws every distribution once, from a numpy
generator seeded with ``search.seed``, and runs that configuration at every grid point
(the grid's axes stay ``tune.grid_search``). A sweep file therefore means one set of
trials, and a configuration's seeds, methods and envs are directly comparable.

``optuna`` is Optuna's TPE through Tune's ``OptunaSearch``, one study per grid point
without its seed (an env x method x grid-value group: returns of different methods or envs
never inform each other's search). Each study's suggestion runs on every seed of the grid
through Tune's ``Repeater``, which tells the study the seeds' mean; ``GroupedSearch`` hands
the groups their trials in turn. Its state (every study, every pending suggestion) is saved
with Tune's experiment state, so ``--resume`` suggests no configuration twice and loses none.
"""

from __future__ import annotations

import math
import pickle
from dataclasses import dataclass
from typing import Any

from ray import tune
from ray.tune.search import BasicVariantGenerator, Repeater, Searcher
from ray.tune.search.repeater import TRIAL_INDEX

from lle_service.config import Distribution, Sweep, SweepSearch
from lle_service.config.seed_batches import SEEDS_AXIS
from lle_service.config.sweep import trial_axes


def tune_domain(dist: Distribution) -> Any:
    """The Tune domain drawing what ``dist`` says (every bound inclusive, as in the file)."""
    if dist.kind == "uniform":
        return tune.uniform(dist.low, dist.high)
    if dist.kind == "loguniform":
        return tune.loguniform(dist.low, dist.high)
    if dist.kind == "quniform":
        return tune.quniform(dist.low, dist.high, dist.q)
    if dist.kind == "randint":  # Tune's upper bound is exclusive
        return tune.randint(int(dist.low), int(dist.high) + 1)
    if dist.kind == "qrandint":  # exclusive for q = 1 only (Tune's rule)
        q = int(dist.q)
        return (tune.randint(int(dist.low), int(dist.high) + 1) if q == 1 else
                tune.qrandint(int(dist.low), int(dist.high), q))
    return tune.choice(list(dist.values))


def tune_space(search: SweepSearch) -> dict[str, Any]:
    """``{dotted path: Tune domain}`` in the file's order."""
    return {path: tune_domain(dist) for path, dist in search.space.items()}


def random_configs(sweep: Sweep) -> list[dict[str, Any]]:
    """The configurations the ``random`` searcher draws for ``sweep``, in sample order:
    what ``BasicVariantGenerator(constant_grid_search=True, random_state=seed)`` resolves
    for each sample before it crosses the grid (the grid draws nothing)."""
    from ray.tune.search.sample import _BackwardsCompatibleNumpyRng
    from ray.tune.search.variant_generator import generate_variants

    rng = _BackwardsCompatibleNumpyRng(sweep.search.seed)
    space = tune_space(sweep.search)
    out = []
    for _ in range(sweep.search.num_samples):
        (_, resolved), *_ = generate_variants(space, constant_grid_search=True,
                                              random_state=rng)
        out.append({path: resolved[path] for path in space})
    return out


class GroupedSearch(Searcher):
    """Searches each group of grid points on its own: ``groups`` are the grid points
    without their seed, ``searchers`` one Tune searcher per group (wrapped here in a
    ``Repeater`` over the grid's seeds). A trial's config is its group's axes, its seed and
    the suggested values; the group with the fewest trials handed out goes next, so every
    group advances at the same pace. The metric a trial reports last (a completed trial:
    its final evaluation; an early-stopped one: its value where it was stopped) is what its
    group's searcher is told. In a batched sweep the repeated values are the trials' seed
    batches (``seed_key`` "seeds"): each trial reports its seeds' mean, and the study is
    told the mean of its batches' means (the seeds' mean when the batches are equal)."""

    #: The trial config's key of the repeated value (class default: state saved before it).
    seed_key = "seed"

    def __init__(self, groups: list[dict[str, Any]], seeds: list[Any] | None,
                 searchers: list[Searcher], num_samples: int, metric: str, mode: str,
                 seed_key: str = "seed"):
        super().__init__(metric=metric, mode=mode)
        self.groups = groups
        self.seeds = seeds
        self.seed_key = seed_key
        repeat = len(seeds) if seeds else 1
        self.searchers = [Repeater(s, repeat=repeat, set_index=True) for s in searchers]
        self.per_group = num_samples * repeat
        self.handed_out = [0] * len(groups)
        self.group_of: dict[str, int] = {}
        self.last_value: dict[str, float] = {}

    def suggest(self, trial_id: str) -> dict[str, Any] | str | None:
        order = sorted(range(len(self.groups)), key=lambda g: (self.handed_out[g], g))
        for g in order:
            if self.handed_out[g] >= self.per_group:
                continue
            config = self.searchers[g].suggest(trial_id)
            if config is None or config == Searcher.FINISHED:
                continue
            index = config.pop(TRIAL_INDEX)
            self.handed_out[g] += 1
            self.group_of[trial_id] = g
            seed = {self.seed_key: self.seeds[index]} if self.seeds else {}
            return {**self.groups[g], **seed, **config}
        if all(n >= self.per_group for n in self.handed_out):
            return Searcher.FINISHED
        return None

    def _value(self, result: dict[str, Any] | None) -> float | None:
        value = (result or {}).get(self.metric)
        try:
            value = float(value)
        except (TypeError, ValueError):
            return None
        return value if math.isfinite(value) else None

    def on_trial_result(self, trial_id: str, result: dict[str, Any]) -> None:
        value = self._value(result)
        if value is not None:
            self.last_value[trial_id] = value

    def on_trial_complete(self, trial_id: str, result: dict[str, Any] | None = None,
                          error: bool = False) -> None:
        g = self.group_of.get(trial_id)
        if g is None:
            return
        value = None if error else self._value(result)
        if value is None and not error:
            value = self.last_value.get(trial_id)
        self.searchers[g].on_trial_complete(
            trial_id, result={self.metric: value} if value is not None else None, error=error)

    def save(self, checkpoint_path: str) -> None:
        with open(checkpoint_path, "wb") as f:
            pickle.dump(self.__dict__, f)

    def restore(self, checkpoint_path: str) -> None:
        # The file lies in the sweep's own Tune storage, which `--resume` already trusts:
        # Tune unpickles its experiment state and every searcher's (OptunaSearch pickles its
        # studies) from the same folder. Storage others can write is outside the threat
        # model (docs/security.md); a user's files are never read here.
        with open(checkpoint_path, "rb") as f:
            self.__dict__.update(pickle.load(f))


def optuna_search(sweep: Sweep, axes: list[str]) -> GroupedSearch:
    """One seeded TPE study per grid point without its seed (``GroupedSearch``)."""
    import optuna
    from ray.tune.search.optuna import OptunaSearch

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # a line per study otherwise
    search = sweep.search
    seed_key = SEEDS_AXIS if SEEDS_AXIS in axes else "seed"
    groups: list[dict[str, Any]] = []
    seen: set[str] = set()
    for point, _ in sweep.trial_points():
        group = {k: v for k, v in point.items() if k != seed_key}
        key = repr(sorted(group.items(), key=lambda kv: kv[0]))
        if key not in seen:
            seen.add(key)
            groups.append(group)
    seeds = dict(trial_axes(sweep)).get(seed_key) if seed_key in axes else None
    space = OptunaSearch.convert_search_space(tune_space(search))
    # The same seed in every group: the studies' first (random) suggestions coincide, so
    # the methods of a group start from the same configurations.
    searchers = [OptunaSearch(space=space, metric=search.metric, mode=search.mode,
                              seed=search.seed) for _ in groups]
    return GroupedSearch(groups, seeds, searchers, search.num_samples, search.metric,
                         search.mode, seed_key=seed_key)


@dataclass
class TuneSearch:
    """What the driver hands ``tune.Tuner``: its param space and TuneConfig's search
    arguments."""

    param_space: dict[str, Any]
    search_alg: Any
    num_samples: int
    max_concurrent_trials: int | None
    scheduler: Any


def tune_search(sweep: Sweep, axes: list[tuple[str, list[Any]]]) -> TuneSearch:
    """The Tune setup of ``sweep``: a grid (``grid_search`` per axis) with, for a search,
    its domains and searcher, and the scheduler."""
    from lle_service.orchestration.sweep.schedulers import tune_scheduler

    grid = {path: tune.grid_search(values) for path, values in axes}
    scheduler = tune_scheduler(sweep, [e for _, e in sweep.grid_points() + sweep.bound_points()])
    search = sweep.search
    if search is None:
        return TuneSearch(grid, None, 1, sweep.max_concurrent_trials, scheduler)
    if search.algorithm == "random":
        # Tune ignores TuneConfig.max_concurrent_trials for a generator passed in: it is
        # the generator's own.
        generator = BasicVariantGenerator(
            constant_grid_search=True, random_state=search.seed,
            max_concurrent=sweep.max_concurrent_trials or 0)
        return TuneSearch({**grid, **tune_space(search)}, generator, search.num_samples,
                          None, scheduler)
    # optuna: the searcher makes every config (Optuna takes no grid_search), and Tune wraps
    # it in a ConcurrencyLimiter for max_concurrent_trials.
    return TuneSearch({}, optuna_search(sweep, [path for path, _ in axes]), sweep.num_trials,
                      sweep.max_concurrent_trials, scheduler)


def search_meta(sweep: Sweep) -> dict[str, Any] | None:
    """What a trial needs to know of the search (its tags): algorithm, metric, mode and
    the distributions in their YAML spelling."""
    if sweep.search is None:
        return None
    return {"algorithm": sweep.search.algorithm, "metric": sweep.search.metric,
            "mode": sweep.search.mode,
            "space": {path: dist.spec() for path, dist in sweep.search.space.items()}}


def reported_metrics(sweep: Sweep) -> list[str]:
    """The metrics a trial adds to its Tune results for the searcher and the scheduler."""
    names = [sweep.search.metric] if sweep.search else []
    if sweep.scheduler:
        names.append(sweep.scheduler.metric)
    return list(dict.fromkeys(names))
