"""The sweep schema: a ``base`` experiment and a ``grid`` over environments x methods x seeds
(and any dotted hyperparameter path or override sets), and its expansion into experiments.

A sweep is expanded once, when it is loaded: the product of the axis lengths is checked
against ``max_trials`` first, then every grid point is validated, and the validated
experiments are kept on the (frozen) ``Sweep``: ``validate``, ``sweep`` and ``submit`` and
the trial specs all read them (issue 12).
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

from lle_service.config.errors import (
    ConfigError,
    field_error,
    field_part,
    format_validation_error,
    line_of,
    short_repr,
    where,
)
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
    env steps of its restored policy (counted in the env steps, no updates meanwhile), then
    continues updating. The last checkpoint of a trial (always written) is also logged to its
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

    _points: list[tuple[dict[str, Any], Experiment]] | None = PrivateAttr(None)

    @field_validator("base", mode="before")
    @classmethod
    def _plain_base(cls, base: Any) -> Any:
        return _plain(base, "a base value")

    def grid_points(
        self, *, source: str = "<sweep>", lines: dict[tuple, int] | None = None
    ) -> list[tuple[dict[str, Any], Experiment]]:
        """Every grid point ``{axis: value}`` with its validated experiment, in expansion
        order; computed on the first call and kept (raises ConfigError listing all)."""
        if self._points is None:
            points, errors = expand_sweep(self, source=source, lines=lines)
            if errors:
                raise ConfigError(errors)
            self._points = points
        return list(self._points)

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


def apply_grid_point(base: dict[str, Any], point: dict[str, Any]) -> dict[str, Any]:
    """The experiment data of one grid point ``{axis: value}`` on ``base`` (a copy);
    GridPathError naming the grid entry whose path does not fit."""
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
    return data


def expand_sweep(
    sweep: Sweep, source: str = "<sweep>", lines: dict[tuple, int] | None = None
) -> tuple[list[tuple[dict[str, Any], Experiment]], list[str]]:
    """Every grid point with its validated experiment, and the error lines (each distinct
    problem once). The grid's size is checked against ``max_trials`` before anything is
    expanded; two grid points giving the same experiment are an error."""
    axes = sweep_axes(sweep)
    sizes = [len(values) for _, values in axes]
    total = math.prod(sizes)
    if total > sweep.max_trials:
        product = " x ".join(f"{path} {n}" for (path, _), n in zip(axes, sizes))
        return [], [f"{where(source, line_of(lines, ('grid',)))}: grid: {total:,} trials "
                    f"({product}) exceed max_trials ({sweep.max_trials:,}); shrink the grid "
                    "or raise max_trials"]
    points: list[tuple[dict[str, Any], Experiment]] = []
    errors: list[str] = []
    seen: set[str] = set()
    first_of: dict[str, str] = {}  # experiment -> label of its first grid point
    duplicates: list[tuple[str, str]] = []
    for combo in itertools.product(*(values for _, values in axes)):
        point = {path: v for (path, _), v in zip(axes, combo)}
        label = ", ".join(f"{path}={short_repr(value, 60)}" for path, value in point.items())
        try:
            data = apply_grid_point(sweep.base, point)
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
