"""The sweep schema: a ``base`` experiment and a ``grid`` over environments x methods x seeds
(and any dotted hyperparameter path or override sets), and its expansion into experiments.

A sweep is expanded once, when it is loaded: the product of the axis lengths is checked
against ``max_trials`` first, then every grid point is validated, and the validated
experiments are kept on the (frozen) ``Sweep``: ``validate``, ``sweep`` and ``submit`` and
the trial specs all read them, so no grid point is validated twice in one process.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import typing
from typing import Any, Union

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
)
from pydantic_core import InitErrorDetails, PydanticCustomError

from lle_service.config.errors import (
    CROSS_FIELD_ERROR,
    ConfigError,
    field_error,
    field_part,
    format_validation_error,
    line_of,
    short_repr,
    where,
)
from lle_service.config.methods import get_method, strict_options_model
from lle_service.config.schema import (
    MAX_PROCESSES,
    Experiment,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    Seed,
    StrictModel,
)
from lle_service.config.search import SweepScheduler, SweepSearch
from lle_service.config.seed_batches import (
    MAX_SEEDS_PER_TRIAL,
    SEEDS_AXIS,
    pack_seeds,
    seed_batch_problems,
)

#: Default of ``Sweep.max_trials`` (the paper's largest grid has 720 trials).
DEFAULT_MAX_TRIALS = 5_000
#: The largest ``max_trials`` may be set to (loading validates every trial: ~0.4 ms each).
MAX_TRIALS_LIMIT = 100_000


def _canonical(value: Any) -> str:
    """One text per value, equal for equal values (dict key order does not matter); the
    value must be plain data (see ``_not_plain``)."""
    return json.dumps(value, sort_keys=True)


def _not_plain(value: Any, path: tuple[str, ...] = ()) -> tuple[tuple[str, ...], str] | None:
    """The path of the first part of ``value`` that is not plain JSON-like data (str, int,
    float, bool, None, lists, mappings with text keys) and what it is, else None. A sweep's
    base and grid values travel as JSON to the trials, and YAML also makes dates, bytes and
    non-text keys."""
    if value is None or isinstance(value, (str, int, float, bool)):
        return None
    if isinstance(value, list):
        items = ((str(i), v) for i, v in enumerate(value))
    elif isinstance(value, dict):
        for key in value:
            if not isinstance(key, str):
                return path, f"the {type(key).__name__} key {short_repr(key, 60)}"
        items = value.items()
    else:
        return path, f"{type(value).__name__} {short_repr(value, 60)}"
    for key, item in items:
        found = _not_plain(item, path + (key,))
        if found is not None:
            return found
    return None


def _plain(value: Any, what: str) -> Any:
    found = _not_plain(value)
    if found is not None:
        path, bad = found
        message = (f"{what}: {bad} is not plain YAML data (text, numbers, booleans, null, "
                   "lists, mappings with text keys)")
        if path:
            raise field_error(".".join(path), message)
        raise ValueError(message)
    return value


def _first_duplicate(values: list[Any], key=_canonical) -> tuple[int, int] | None:
    """(first index, repeated index) of the first value given twice, else None."""
    seen: dict[str, int] = {}
    for i, value in enumerate(values):
        k = key(value)
        if k in seen:
            return seen[k], i
        seen[k] = i
    return None


def _no_duplicates(values: list[Any] | None, what: str, key=_canonical) -> None:
    found = _first_duplicate(values or [], key)
    if found is not None:
        first, again = found
        raise ValueError(f"{what} {short_repr(values[again])} is listed twice (entries "
                         f"{first} and {again}): every grid value must be distinct")


def _env_key(env: Any) -> str:
    # `Pendulum-v1` and `{name: Pendulum-v1}` are the same environment.
    return _canonical({"name": env, "options": {}} if isinstance(env, str) else
                      {"options": {}, **env} if isinstance(env, dict) else env)


def _check_path(path: Any, what: str) -> None:
    if not isinstance(path, str) or not path or any(not p for p in path.split(".")):
        raise ValueError(f"{what} {short_repr(path)} is not a dotted path like 'lle.window'")
    top = path.split(".")[0]
    if top in ("env", "method", "seed"):
        raise ValueError(f"use grid.{top} instead of {what} {short_repr(path)}")


class SweepGrid(StrictModel):
    """The grid of a sweep. Axes left out take the base experiment's value."""

    env: list[Union[str, dict[str, Any]]] | None = Field(
        None, min_length=1,
        description="Environments (names or {name, options}); each at most once.",
    )
    method: list[str] | None = Field(
        None, min_length=1, description="Method names; each at most once."
    )
    seed: list[Seed] | None = Field(
        None, min_length=1,
        description="Seeds (integers in [0, 2^32 - 1]); each at most once.",
    )
    params: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="Dotted hyperparameter path -> values, e.g. 'lle.window': [3, 5, 7] "
        "(distinct values; the path must lead through mappings).",
    )
    variants: list[dict[str, Any]] | None = Field(
        None, min_length=1,
        description="One more axis whose values are override sets {dotted.path: value} "
        "({} = the base as is): e.g. one-at-a-time sensitivity grids, where a product of "
        "params would multiply the values of every parameter. Each set at most once.",
    )

    @field_validator("env", "method", "params", "variants", mode="before")
    @classmethod
    def _plain_values(cls, values: Any) -> Any:
        return _plain(values, "a grid value")

    @field_validator("env")
    @classmethod
    def _distinct_envs(cls, envs: list[Any] | None) -> list[Any] | None:
        _no_duplicates(envs, "environment", key=_env_key)
        return envs

    @field_validator("method", "seed")
    @classmethod
    def _distinct(cls, values: list[Any] | None) -> list[Any] | None:
        _no_duplicates(values, "value")
        return values

    @field_validator("params")
    @classmethod
    def _non_empty_axes(cls, params: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for path, values in params.items():
            _check_path(path, "params path")
            if not values:
                raise ValueError(f"grid axis {short_repr(path)} has no values")
            _no_duplicates(values, f"{short_repr(path)} value")
        return params

    @field_validator("variants")
    @classmethod
    def _plain_variants(cls, variants: list[dict[str, Any]] | None):
        for variant in variants or []:
            for path in variant:
                _check_path(path, "variant path")
        _no_duplicates(variants, "variant")
        return variants


class TrialResources(StrictModel):
    """What one trial reserves on the cluster (a Tune placement group). The trial process
    runs the algorithm, its local learner and (with ``sac.num_env_runners: 0``) the
    sampling; each remote env runner of ``sac.num_env_runners`` gets a bundle of its own
    with 1 CPU on top of these."""

    cpus: PositiveFloat = Field(
        1.0, le=MAX_PROCESSES,
        description="CPUs reserved for the trial process (learner + local sampling); at "
        "most 1,024.",
    )
    gpus: NonNegativeFloat = Field(
        0.0, le=64,
        description="GPUs reserved for the trial process; > 0 puts the learner on "
        "the GPU (needs a CUDA build of torch on the workers). At most 64."
    )


class SweepCheckpointing(StrictModel):
    """Tune checkpoints of each trial: what a retried or resumed trial restarts from.

    A checkpoint is RLlib's ``Algorithm.save_to_path`` (RL module weights, the critic,
    actor, alpha and LLE optimizers' states, the update / target / LLE-schedule counters,
    the env runners' connector states and the metrics logger with the env-step counters)
    plus the trial's loop state (env steps, evaluation schedule, wall time) and its MLflow
    run id. The replay buffer is included only with ``store_buffer: true``; without it a
    restored trial starts with an empty buffer, refills it with ``protocol.learning_starts``
    env steps of its restored policy (not counted as the run's env steps, tag
    ``lle_service.refilled_env_steps``; no updates meanwhile), then continues updating: it
    ends with the updates an uninterrupted trial has at the same env steps. The last checkpoint of a trial (always written) is also logged to its
    MLflow run under ``checkpoint/``."""

    every_iterations: PositiveInt = Field(
        5, le=1_000_000,
        description="Checkpoint every this many training iterations (one iteration = "
        "tracking.log_every_env_steps env steps), and always after the last one. At most "
        "10^6."
    )
    num_to_keep: PositiveInt = Field(
        2, le=1_000, description="Checkpoints kept per trial (the newest ones; at most 1,000)."
    )
    store_buffer: bool = Field(
        False, description="Include the replay buffer in checkpoints (exact resume; costs "
        "the buffer's raw size per checkpoint: (2 * obs_dim + action_dim + 5) * 4-8 bytes "
        "per stored transition)."
    )


class Sweep(StrictModel):
    """A grid of experiments sharing a base, run as one Ray Tune experiment: one trial per
    grid point, each trial one MLflow run in the MLflow experiment ``name``. Frozen: the
    grid is expanded and validated once, and the experiments are kept with it."""

    model_config = ConfigDict(frozen=True)

    name: str = Field(
        min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$",
        description="Sweep name: the MLflow experiment of its runs and the prefix of its "
        "sweep id / Tune experiment folder (letters, digits, '_', '.', '-'). Overrides "
        "base.tracking.experiment.",
    )
    base: dict[str, Any] = Field(description="The base experiment (same keys as one).")
    grid: SweepGrid = Field(default_factory=SweepGrid)
    method_options: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="Method name -> the method_options of that method's grid points (on "
        "top of base.method_options, which every grid point gets): a grid over methods whose "
        "options differ, e.g. {sac_spr: {target_tau: 0.05}}.",
    )
    resources_per_trial: TrialResources = Field(default_factory=TrialResources)
    max_concurrent_trials: PositiveInt | None = Field(
        None, le=MAX_TRIALS_LIMIT,
        description="Upper bound on trials running at once (null = what fits). When set, "
        "validation checks that this many of the largest trial fit the memory available.",
    )
    max_trials: PositiveInt = Field(
        DEFAULT_MAX_TRIALS, le=MAX_TRIALS_LIMIT,
        description="Most trials the grid may have (the product of its axis lengths, "
        "checked before anything is expanded): a guard against a typo that multiplies "
        "the grid. Default 5,000, at most 100,000.",
    )
    checkpoint: SweepCheckpointing = Field(default_factory=SweepCheckpointing)
    max_failures: NonNegativeInt = Field(
        2, le=100,
        description="Retries of a failed trial, each from its last checkpoint; a trial "
        "failing once more is marked FAILED (in Tune and in MLflow). At most 100."
    )
    search: SweepSearch | None = Field(
        None, description="Sampled hyperparameters crossed with the grid (config.search): "
        "num_samples configurations from distributions over dotted paths, drawn by Tune "
        "(seeded) or searched by Optuna's TPE. Null: the grid alone.",
    )
    scheduler: SweepScheduler | None = Field(
        None, description="Early stopping on the evaluation return against env steps "
        "(config.search): asha or median. Null: every trial runs its stop.env_steps.",
    )
    seeds_per_trial: PositiveInt = Field(
        1, le=MAX_SEEDS_PER_TRIAL,
        description="Seeds of the grid's seed axis trained by one trial as one batched "
        "computation (stacked parameters, one vmapped update; each seed still its own "
        "MLflow run and checkpoint), packed in the axis's order, the last trial taking the "
        "remainder. 1 (default): a trial per seed. Needs a seed axis, sac.num_env_runners "
        "0, sac.num_envs_per_env_runner 1 and sac.compile false. A scheduler's decision "
        "stops all of a trial's seeds; a searcher is told their mean. At most 256.",
    )

    _points: list[tuple[dict[str, Any], Experiment]] | None = PrivateAttr(None)
    _bounds: list[tuple[str, Experiment]] | None = PrivateAttr(None)
    _trials: list[tuple[dict[str, Any], list[Experiment]]] | None = PrivateAttr(None)

    @field_validator("base", mode="before")
    @classmethod
    def _plain_base(cls, base: Any) -> Any:
        return _plain(base, "a base value")

    @field_validator("method_options", mode="before")
    @classmethod
    def _plain_method_options(cls, options: Any) -> Any:
        return _plain(options, "a method option")

    @field_validator("search", mode="before")
    @classmethod
    def _plain_search(cls, search: Any) -> Any:
        return _plain(search, "a search value")

    @field_validator("search")
    @classmethod
    def _search_paths(cls, search: SweepSearch | None) -> SweepSearch | None:
        for path in (search.space if search else ()):
            _check_path(path, "search path")
        return search

    @field_validator("method_options")
    @classmethod
    def _valid_method_options(cls, options: dict[str, dict[str, Any]]
                              ) -> dict[str, dict[str, Any]]:
        problems: list[InitErrorDetails] = []
        for name, values in options.items():
            try:
                model = strict_options_model(get_method(name).options)
            except ValueError as err:  # UnknownMethodError, PluginError: one line each
                problems.append(InitErrorDetails(
                    type=PydanticCustomError("unknown_method", "{message}",
                                             {"message": str(err)}),
                    loc=(name,), input=name))
                continue
            try:
                model.model_validate(values)
            except ValidationError as err:
                problems += [InitErrorDetails(
                    type=PydanticCustomError(e["type"], "{message}", {"message": e["msg"]}),
                    loc=(name, *e["loc"]), input=e["input"]) for e in err.errors()]
        if problems:  # reported per field, as method_options.<method>.<field>
            raise ValidationError.from_exception_data("method_options", problems)
        return options

    def grid_points(
        self, *, source: str = "<sweep>", lines: dict[tuple, int] | None = None
    ) -> list[tuple[dict[str, Any], Experiment]]:
        """Every grid point ``{axis: value}`` with its validated experiment, in expansion
        order; computed on the first call and kept (raises ConfigError listing all)."""
        if self._points is None:
            points, errors = expand_sweep(self, source=source, lines=lines)
            bounds: list[tuple[str, Experiment]] = []
            if not errors:
                bounds, errors = check_search(self, points, source=source, lines=lines)
            if not errors and self.seeds_per_trial > 1:
                errors = check_seed_batches(self, points, source=source, lines=lines)
            if errors:
                raise ConfigError(errors)
            self._points, self._bounds = points, bounds
        return list(self._points)

    def bound_points(self) -> list[tuple[str, Experiment]]:
        """The experiments validation built at each sampled path's bounds or choices
        (label, experiment); empty without a search."""
        self.grid_points()
        return list(self._bounds or [])

    @property
    def num_samples(self) -> int:
        """Configurations per grid point (1 without a search)."""
        return self.search.num_samples if self.search else 1

    @property
    def batched(self) -> bool:
        """Whether a trial trains several seeds (``seeds_per_trial`` > 1)."""
        return self.seeds_per_trial > 1

    def trial_points(self) -> list[tuple[dict[str, Any], list[Experiment]]]:
        """Every trial of the grid (before sampling): its point and its experiments (one;
        or, batched, one per seed of its ``seeds``)."""
        if self._trials is None:
            points = self.grid_points()
            self._trials = (pack_seeds(points, self.seeds_per_trial) if self.batched else
                            [(point, [experiment]) for point, experiment in points])
        return list(self._trials)

    @property
    def num_trials(self) -> int:
        """Trials of the grid (grid points, or batches of their seeds) x sampled
        configurations."""
        return len(self.trial_points()) * self.num_samples

    def expand(self) -> list[Experiment]:
        """Every experiment of the grid, validated (raises ConfigError listing all)."""
        return [experiment for _, experiment in self.grid_points()]


class PathError(ValueError):
    """A dotted path leads through a value that is not a mapping."""


def set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    """``data[a][b][c] = value`` for ``dotted`` = ``a.b.c``, creating missing mappings;
    PathError if a part of the path is a number, a list, ... (not a mapping)."""
    parts = dotted.split(".")
    if not dotted or any(not p for p in parts):
        raise PathError(f"{short_repr(dotted)} is not a dotted path like 'sac.tau'")
    *parents, leaf = parts
    node = data
    for depth, key in enumerate(parents):
        child = node.get(key)
        if child is None:
            child = node[key] = {}
        if not isinstance(child, dict):
            through = ".".join(parts[: depth + 1])
            raise PathError(f"{through} is {_kind(child)} ({short_repr(child)}), not a "
                            f"mapping: there is no {short_repr(dotted)}")
        node = child
    node[leaf] = value


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, str):
        return "a string"
    return f"a {type(value).__name__}"


VARIANTS_AXIS = "variants"


def check_seed_batches(sweep: Sweep, points: list[tuple[dict[str, Any], Experiment]], *,
                       source: str = "<sweep>", lines: dict[tuple, int] | None = None
                       ) -> list[str]:
    """What ``seeds_per_trial`` > 1 needs: a seed axis to pack, and experiments a batch of
    seeds can run (``seed_batch_problems``); one line per problem."""
    if sweep.grid.seed is None:
        field = ("seeds_per_trial",)
        return [f"{where(source, line_of(lines, field))}: seeds_per_trial: "
                f"{sweep.seeds_per_trial} packs the grid's seed axis, but the grid has none "
                "(add grid.seed, or set seeds_per_trial: 1)"]
    errors, seen = [], set()
    for _, experiment in points:
        for path, message in seed_batch_problems(experiment):
            if path in seen:
                continue
            seen.add(path)
            field = ("base", *path.split("."))
            errors.append(f"{where(source, line_of(lines, field))}: {'.'.join(field)}: "
                          f"{message} (seeds_per_trial: {sweep.seeds_per_trial})")
    return errors


def trial_axes(sweep: Sweep) -> list[tuple[str, list[Any]]]:
    """The axes of the sweep's Tune trials: ``sweep_axes``, with a batched sweep's seed axis
    replaced by ``seeds``, whose values are the seed batches (lists)."""
    axes = sweep_axes(sweep)
    if not sweep.batched:
        return axes
    batches: list[list[int]] = []
    for point, _ in sweep.trial_points():
        if point[SEEDS_AXIS] not in batches:
            batches.append(point[SEEDS_AXIS])
    return [(SEEDS_AXIS, batches) if path == "seed" else (path, values)
            for path, values in axes]


def sweep_axes(sweep: Sweep) -> list[tuple[str, list[Any]]]:
    """The grid's axes, in expansion order: env, method, seed, the params paths, then
    ``variants`` (whose values are override sets)."""
    grid = sweep.grid
    axes: list[tuple[str, list[Any]]] = []
    if grid.env is not None:
        axes.append(("env", grid.env))
    if grid.method is not None:
        axes.append(("method", grid.method))
    if grid.seed is not None:
        axes.append(("seed", grid.seed))
    axes.extend(grid.params.items())
    if grid.variants is not None:
        axes.append((VARIANTS_AXIS, grid.variants))
    return axes


def schema_path_problem(dotted: str, model: type[BaseModel] = Experiment) -> str | None:
    """Why ``dotted`` cannot be a path of ``model`` (it leads through a number, a list, a
    string... field), or None. Keys the schema does not know are left to the schema's own
    "extra inputs" error, mappings of free keys (``env.options``, ``tracking.tags``) to the
    env's options model and the data."""
    parts = dotted.split(".")
    for depth, part in enumerate(parts[:-1]):
        field = model.model_fields.get(part)
        if field is None:
            return None
        annotation = field.annotation
        if isinstance(annotation, type) and issubclass(annotation, BaseModel):
            model = annotation
            continue
        if typing.get_origin(annotation) is dict:
            return None
        through = ".".join(parts[: depth + 1])
        return (f"{through} is {_annotation_kind(annotation)} field, not a mapping: there is "
                f"no {short_repr(dotted)}")
    return None


def _annotation_kind(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin is list:
        return "a list"
    args = typing.get_args(annotation) if origin is not None else (annotation,)
    if any(a in (int, float) or typing.get_origin(a) is typing.Annotated and
           typing.get_args(a)[0] in (int, float) for a in args):
        return "a number"
    if bool in args:
        return "a boolean"
    return "a text or choice"


class GridPathError(PathError):
    """A grid axis's path (``field``: where it is written) does not fit the base."""

    def __init__(self, field: tuple[str, ...], message: str):
        super().__init__(message)
        self.field = field


def apply_grid_point(base: dict[str, Any], point: dict[str, Any],
                     method_options: dict[str, dict[str, Any]] | None = None) -> dict[str, Any]:
    """The experiment data of one grid point ``{axis: value}`` on ``base`` (a copy), with the
    sweep's ``method_options`` of its method merged into its own; GridPathError naming the
    grid entry whose path does not fit."""
    data = copy.deepcopy(base)
    for path, value in point.items():
        items = value.items() if path == VARIANTS_AXIS else [(path, value)]
        for sub_path, sub_value in items:
            field = (("grid", VARIANTS_AXIS, sub_path) if path == VARIANTS_AXIS else
                     ("grid", path) if path in ("env", "method", "seed") else
                     ("grid", "params", path))
            problem = schema_path_problem(sub_path)
            if problem is not None:
                raise GridPathError(field, problem)
            try:
                set_path(data, sub_path, sub_value)
            except PathError as err:
                raise GridPathError(field, str(err)) from None
    own = (method_options or {}).get(data.get("method"))
    if own is not None:
        data["method_options"] = {**(data.get("method_options") or {}), **own}
    return data


def expand_sweep(
    sweep: Sweep, source: str = "<sweep>", lines: dict[tuple, int] | None = None
) -> tuple[list[tuple[dict[str, Any], Experiment]], list[str]]:
    """Every grid point with its validated experiment, and the error lines (each distinct
    problem once). The grid's size is checked against ``max_trials`` before anything is
    expanded; two grid points giving the same experiment are an error."""
    axes = sweep_axes(sweep)
    sizes = [len(values) for _, values in axes]
    total = math.prod(sizes) * sweep.num_samples
    if total > sweep.max_trials:
        factors = [(path, n) for (path, _), n in zip(axes, sizes)]
        if sweep.search:
            factors.append(("search.num_samples", sweep.num_samples))
        product = " x ".join(f"{path} {n}" for path, n in factors)
        field = ("search", "num_samples") if sweep.search else ("grid",)
        return [], [f"{where(source, line_of(lines, field))}: {field[0]}: {total:,} trials "
                    f"({product}) exceed max_trials ({sweep.max_trials:,}); shrink the "
                    f"{'grid or num_samples' if sweep.search else 'grid'} or raise max_trials"]
    points: list[tuple[dict[str, Any], Experiment]] = []
    errors: list[str] = []
    seen: set[str] = set()
    first_of: dict[str, str] = {}  # experiment -> label of its first grid point
    duplicates: list[tuple[str, str]] = []
    for combo in itertools.product(*(values for _, values in axes)):
        point = {path: v for (path, _), v in zip(axes, combo)}
        label = ", ".join(f"{path}={short_repr(value, 60)}" for path, value in point.items())
        try:
            data = apply_grid_point(sweep.base, point, sweep.method_options)
        except GridPathError as err:
            line = (f"{where(source, line_of(lines, err.field))}: "
                    f"{'.'.join(field_part(p) for p in err.field)}: {err}")
            if line not in seen:
                seen.add(line)
                errors.append(line)
            continue
        try:
            experiment = Experiment.model_validate(data)
        except ValidationError as err:
            for line in format_validation_error(err, source=source, prefix="base",
                                                lines=lines):
                # The same bad value shows up in many combinations: report it once.
                if line not in seen:
                    seen.add(line)
                    errors.append(f"{line} [grid point: {label or 'base'}]")
            continue
        key = _canonical(experiment.model_dump(mode="json"))
        if key in first_of:
            duplicates.append((first_of[key], label))
            continue
        first_of[key] = label
        points.append((point, experiment))
    if duplicates:
        (first, again), more = duplicates[0], len(duplicates) - 1
        errors.append(f"{where(source, line_of(lines, ('grid',)))}: grid: the grid points "
                      f"[{first}] and [{again}] give the same experiment"
                      + (f" ({more} more such pairs)" if more else "")
                      + "; every trial must differ")
    return points, errors


def _integer_field(dotted: str, model: type[BaseModel] = Experiment) -> bool:
    """Whether the schema's field at ``dotted`` takes integers only (a float distribution
    there would draw invalid values between its valid bounds); False where unknown."""
    *parents, leaf = dotted.split(".")
    for part in parents:
        field = model.model_fields.get(part)
        annotation = field.annotation if field else None
        if not (isinstance(annotation, type) and issubclass(annotation, BaseModel)):
            return False
        model = annotation
    field = model.model_fields.get(leaf)
    if field is None:
        return False
    args = typing.get_args(field.annotation) or (field.annotation,)
    kinds = {typing.get_args(a)[0] if typing.get_origin(a) is typing.Annotated else a
             for a in args} - {type(None)}
    return bool(kinds) and kinds <= {int}


def _grid_data_without_seeds(sweep: Sweep, points: list[tuple[dict[str, Any], Experiment]]
                             ) -> list[tuple[str, dict[str, Any]]]:
    """(label, experiment data) of each distinct grid point apart from its seed: a bound
    that one seed accepts every seed accepts."""
    out, seen = [], set()
    for point, _ in points:
        point = {k: v for k, v in point.items() if k != "seed"}
        key = _canonical(point)
        if key not in seen:
            seen.add(key)
            label = ", ".join(f"{k}={short_repr(v, 60)}" for k, v in point.items())
            out.append((label, apply_grid_point(sweep.base, point, sweep.method_options)))
    return out


def check_search(
    sweep: Sweep, points: list[tuple[dict[str, Any], Experiment]], *, source: str = "<sweep>",
    lines: dict[tuple, int] | None = None,
) -> tuple[list[tuple[str, Experiment]], list[str]]:
    """The search's and the scheduler's checks against the expanded grid: each sampled
    path is its own (not a grid axis's or a variant's), leads through mappings, is drawn
    with integers if its field takes integers, and every grid point's experiment is valid at
    each of its bounds (or choices); a scheduler has evaluations to compare and steps to
    reach. Returns the experiments built at the bounds and the error lines (one per path)."""
    errors: list[str] = []
    bounds: list[tuple[str, Experiment]] = []
    search = sweep.search
    grid_paths = set(sweep.grid.params)
    variant_paths = {p for variant in sweep.grid.variants or [] for p in variant}
    for path, dist in (search.space.items() if search else ()):
        field = ("search", "space", path)
        at = f"{where(source, line_of(lines, field))}: {'.'.join(map(field_part, field))}"
        if path in grid_paths or path in variant_paths:
            where_else = "grid.params" if path in grid_paths else "grid.variants"
            errors.append(f"{at}: {path} is also set by {where_else}: a path is either "
                          "sampled or on the grid")
            continue
        problem = schema_path_problem(path)
        if problem is not None:
            errors.append(f"{at}: {problem}")
            continue
        if dist.is_float and _integer_field(path):
            errors.append(f"{at}: {path} takes integers; {dist.kind} draws fractions: use "
                          "randint, qrandint or choice (got "
                          f"{short_repr(dist.spec()[dist.kind])})")
            continue
        problem = None
        grid = _grid_data_without_seeds(sweep, points)
        for value in dist.extremes():
            failures = []
            for label, data in grid:
                trial = copy.deepcopy(data)
                try:
                    set_path(trial, path, value)
                    experiment = Experiment.model_validate(trial)
                except PathError as err:
                    failures.append((label, str(err)))
                except ValidationError as err:
                    first = err.errors()[0]
                    loc = [str(p) for p in first["loc"]]
                    if first["type"] == CROSS_FIELD_ERROR:
                        loc += (first.get("ctx") or {}).get("field", "").split(".")
                    named = ".".join(p for p in loc if p) or "the experiment"
                    failures.append((label, f"is outside {named}'s range: "
                                            f"{first['msg'].removeprefix('Value error, ')}"))
                else:
                    bounds.append((f"{path}={short_repr(value, 60)}"
                                   + (f", {label}" if label else ""), experiment))
            if failures:
                label, why = failures[0]
                what = "choice" if dist.kind == "choice" else f"{dist.kind} bound"
                # Name the grid point only where the value fails at some of them only.
                at_point = f" at grid point [{label}]" if len(failures) < len(grid) else ""
                if why.startswith("is outside "):
                    named, _, msg = why.partition(": ")
                    problem = f"{what} {short_repr(value)} {named}{at_point}: {msg}"
                else:
                    problem = f"{what} {short_repr(value)}{at_point}: {why}"
                break
        if problem is not None:
            errors.append(f"{at}: {problem}")
    if sweep.scheduler is not None and not errors:
        errors += _check_scheduler(sweep, [e for _, e in points] + [e for _, e in bounds],
                                   source, lines)
    if search is not None and search.algorithm == "optuna" and not errors:
        metric = search.metric
        never = [e for _, e in points
                 if metric.startswith("eval/") and not e.eval.at_end
                 and not e.eval.interval_env_steps]
        if never:
            field = ("search", "metric")
            errors.append(f"{where(source, line_of(lines, field))}: search.metric: the trials "
                          f"never log {metric} (eval.interval_env_steps 0 and eval.at_end "
                          "false): Optuna would have nothing to optimise")
    return bounds, errors


def _check_scheduler(sweep: Sweep, experiments: list[Experiment], source: str,
                     lines: dict[tuple, int] | None) -> list[str]:
    scheduler = sweep.scheduler

    def line(name: str, message: str) -> str:
        field = ("scheduler", name) if name else ("scheduler",)
        return (f"{where(source, line_of(lines, field))}: {'.'.join(field)}: {message}")

    longest = max(e.stop.env_steps for e in experiments)
    shortest = min(e.stop.env_steps for e in experiments)
    if scheduler.grace_env_steps >= shortest:
        return [line("grace_env_steps", f"{scheduler.grace_env_steps:,} is not below the "
                     f"trials' stop.env_steps ({shortest:,}): no trial could be stopped")]
    if scheduler.max_env_steps is not None and scheduler.max_env_steps < longest:
        return [line("max_env_steps", f"{scheduler.max_env_steps:,} is below the trials' "
                     f"stop.env_steps ({longest:,}): ASHA would stop every trial there; "
                     "lower stop.env_steps instead")]
    if scheduler.metric.startswith("eval/"):
        intervals = {e.eval.interval_env_steps for e in experiments}
        if 0 in intervals:
            return [line("metric", f"{scheduler.metric} is logged only at the end "
                         "(eval.interval_env_steps 0): set the base's eval.interval_env_steps "
                         "so trials are evaluated while they train")]
        if scheduler.grace_env_steps < max(intervals):
            return [line("grace_env_steps", f"{scheduler.grace_env_steps:,} is below "
                         f"eval.interval_env_steps ({max(intervals):,}): a trial has no "
                         "evaluation to compare by then")]
    return []
