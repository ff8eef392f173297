"""The sweep schema: a ``base`` experiment and a ``grid`` over environments x methods x seeds
(and any dotted hyperparameter path or override sets), and its expansion into experiments."""

from __future__ import annotations

import copy
import itertools
from typing import Any, Union

from pydantic import Field, ValidationError, field_validator

from lle_service.config.errors import ConfigError, format_validation_error
from lle_service.config.schema import (
    Experiment,
    NonNegativeFloat,
    NonNegativeInt,
    PositiveFloat,
    PositiveInt,
    StrictModel,
)


class SweepGrid(StrictModel):
    """The grid of a sweep. Axes left out take the base experiment's value."""

    env: list[Union[str, dict[str, Any]]] | None = Field(
        None, min_length=1, description="Environments (names or {name, options})."
    )
    method: list[str] | None = Field(None, min_length=1, description="Method names.")
    seed: list[NonNegativeInt] | None = Field(None, min_length=1, description="Seeds.")
    params: dict[str, list[Any]] = Field(
        default_factory=dict,
        description="Dotted hyperparameter path -> values, e.g. 'lle.window': [3, 5, 7].",
    )
    variants: list[dict[str, Any]] | None = Field(
        None, min_length=1,
        description="One more axis whose values are override sets {dotted.path: value} "
        "({} = the base as is): e.g. one-at-a-time sensitivity grids, where a product of "
        "params would multiply the values of every parameter.",
    )

    @field_validator("params")
    @classmethod
    def _non_empty_axes(cls, params: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for path, values in params.items():
            if not values:
                raise ValueError(f"grid axis {path!r} has no values")
            if path.split(".")[0] in ("env", "method", "seed"):
                raise ValueError(f"use grid.{path.split('.')[0]} instead of params {path!r}")
        return params

    @field_validator("variants")
    @classmethod
    def _plain_variants(cls, variants: list[dict[str, Any]] | None):
        for variant in variants or []:
            for path in variant:
                if path.split(".")[0] in ("env", "method", "seed"):
                    raise ValueError(f"use grid.{path.split('.')[0]} instead of variant "
                                     f"path {path!r}")
        return variants


class TrialResources(StrictModel):
    """What one trial reserves on the cluster (a Tune placement group). The trial process
    runs the algorithm, its local learner and (with ``sac.num_env_runners: 0``) the
    sampling; each remote env runner of ``sac.num_env_runners`` gets a bundle of its own
    with 1 CPU on top of these."""

    cpus: PositiveFloat = Field(
        1.0, description="CPUs reserved for the trial process (learner + local sampling)."
    )
    gpus: NonNegativeFloat = Field(
        0.0, description="GPUs reserved for the trial process; > 0 puts the learner on "
        "the GPU (needs a CUDA build of torch on the workers)."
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
        5, description="Checkpoint every this many training iterations (one iteration = "
        "tracking.log_every_env_steps env steps), and always after the last one."
    )
    num_to_keep: PositiveInt = Field(
        2, description="Checkpoints kept per trial (the newest ones)."
    )
    store_buffer: bool = Field(
        False, description="Include the replay buffer in checkpoints (exact resume; costs "
        "the buffer's raw size per checkpoint: (2 * obs_dim + action_dim + 5) * 4-8 bytes "
        "per stored transition)."
    )


class Sweep(StrictModel):
    """A grid of experiments sharing a base, run as one Ray Tune experiment: one trial per
    grid point, each trial one MLflow run in the MLflow experiment ``name``."""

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
        None, description="Upper bound on trials running at once (null = what fits)."
    )
    checkpoint: SweepCheckpointing = Field(default_factory=SweepCheckpointing)
    max_failures: NonNegativeInt = Field(
        2, description="Retries of a failed trial, each from its last checkpoint; a trial "
        "failing once more is marked FAILED (in Tune and in MLflow)."
    )

    def expand(self) -> list[Experiment]:
        """Every experiment of the grid, validated (raises ConfigError listing all)."""
        experiments, errors = expand_sweep(self)
        if errors:
            raise ConfigError(errors)
        return experiments


def set_path(data: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, leaf = dotted.split(".")
    node = data
    for key in parents:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise ValueError(f"{dotted!r}: {key!r} is not a mapping")
    node[leaf] = value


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


def apply_grid_point(base: dict[str, Any], point: dict[str, Any]) -> dict[str, Any]:
    """The experiment data of one grid point ``{axis: value}`` on ``base`` (a copy)."""
    data = copy.deepcopy(base)
    for path, value in point.items():
        if path == VARIANTS_AXIS:
            for sub_path, sub_value in value.items():
                set_path(data, sub_path, sub_value)
        else:
            set_path(data, path, value)
    return data


def expand_sweep(sweep: Sweep, source: str = "<sweep>") -> tuple[list[Experiment], list[str]]:
    axes = sweep_axes(sweep)
    experiments: list[Experiment] = []
    errors: list[str] = []
    seen: set[str] = set()
    for combo in itertools.product(*(values for _, values in axes)):
        data = apply_grid_point(sweep.base, {path: v for (path, _), v in zip(axes, combo)})
        label = ", ".join(f"{path}={value!r}" for (path, _), value in zip(axes, combo))
        try:
            experiments.append(Experiment.model_validate(data))
        except ValidationError as err:
            for line in format_validation_error(err, source=source, prefix="base"):
                # The same bad value shows up in many combinations: report it once.
                msg = f"{line} [grid point: {label or 'base'}]"
                key = line
                if key not in seen:
                    seen.add(key)
                    errors.append(msg)
    return experiments, errors
