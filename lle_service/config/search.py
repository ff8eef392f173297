"""A sweep's ``search`` and ``scheduler`` blocks: distributions over dotted hyperparameter
paths, how many configurations to draw from them and with which searcher, and the
early-stopping scheduler of a tuning sweep.

::

    search:
      num_samples: 16            # configurations; each runs at every grid point
      seed: 0                    # same file -> same configurations
      algorithm: random          # or optuna (TPE)
      space:
        sac.tau: {loguniform: [0.001, 0.05]}
        protocol.batch_size: {qrandint: [64, 512, 64]}
        lle.window: {choice: [3, 5, 7]}
    scheduler: {type: asha, grace_env_steps: 50000, reduction_factor: 3}

Every bound is inclusive. The models here check each block on its own (the shape of each
distribution, its bounds, the scheduler's fields); what depends on the base and the grid
(a bound outside its field's range, an integer field given a float distribution, paths on
both the grid and the search, the evaluation schedule a scheduler needs, the trial count
against ``max_trials``) is checked with the grid, in ``config.sweep``.
"""

from __future__ import annotations

import json
import math
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from lle_service.config.errors import field_error, short_repr
from lle_service.config.schema import MAX_ENV_STEPS, PositiveInt, Seed, StrictModel

#: The most configurations one search may draw (the trial count is checked against the
#: sweep's ``max_trials`` on top).
MAX_SAMPLES = 100_000
#: The most values a ``choice`` may list.
MAX_CHOICES = 1_000
#: The metrics a searcher or a scheduler can compare trials by (what a trial reports to
#: Tune next to its MLflow rows: ``orchestration.sweep.trainable``).
SEARCH_METRICS = ("eval/episode_return_mean", "eval/success_rate", "train/episode_return_mean")
DEFAULT_SEARCH_METRIC = SEARCH_METRICS[0]

#: Distribution kind -> the YAML arguments it takes.
DISTRIBUTIONS = {
    "uniform": "[low, high]",
    "loguniform": "[low, high] with low > 0",
    "quniform": "[low, high, q]: multiples of q",
    "randint": "[low, high]: integers",
    "qrandint": "[low, high, q]: integer multiples of q",
    "choice": "[value, ...]",
}
FLOAT_KINDS = ("uniform", "loguniform", "quniform")
INT_KINDS = ("randint", "qrandint")
_ALLOWED = ", ".join(f"{{{kind}: {args}}}" for kind, args in DISTRIBUTIONS.items())


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _multiple(value: float, q: float) -> bool:
    return math.isclose(value / q, round(value / q), rel_tol=0, abs_tol=1e-9)


class Distribution(BaseModel):
    """One leaf of a search space, written ``{kind: arguments}`` (``{loguniform: [1e-4,
    1e-2]}``); every bound inclusive."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["uniform", "loguniform", "quniform", "randint", "qrandint", "choice"]
    low: int | float | None = None
    high: int | float | None = None
    q: int | float | None = None
    values: tuple[Any, ...] | None = None

    @model_validator(mode="before")
    @classmethod
    def _from_yaml(cls, data: Any) -> Any:
        if isinstance(data, Distribution):
            return data
        if not isinstance(data, dict) or len(data) != 1 or next(iter(data)) not in DISTRIBUTIONS:
            raise ValueError(f"a distribution is one of {_ALLOWED} (got {short_repr(data)})")
        ((kind, args),) = data.items()
        if kind == "choice":
            if not isinstance(args, list) or not args or len(args) > MAX_CHOICES:
                raise ValueError(f"choice takes a list of 1 to {MAX_CHOICES:,} values "
                                 f"(got {short_repr(args)})")
            seen = set()
            for value in args:
                key = json.dumps(value, sort_keys=True)
                if key in seen:
                    raise ValueError(f"choice lists {short_repr(value)} twice: every value "
                                     "must be distinct")
                seen.add(key)
            return {"kind": kind, "values": tuple(args)}
        arity = 3 if kind.startswith("q") else 2
        if not isinstance(args, list) or len(args) != arity or not all(map(_number, args)):
            raise ValueError(f"{kind} takes {DISTRIBUTIONS[kind]}: {arity} numbers "
                             f"(got {short_repr(args)})")
        if not all(math.isfinite(v) for v in args):
            raise ValueError(f"{kind} bounds must be finite numbers (got {short_repr(args)})")
        if kind in INT_KINDS and not all(isinstance(v, int) for v in args):
            raise ValueError(f"{kind} takes integers: {DISTRIBUTIONS[kind]} (got "
                             f"{short_repr(args)}); use quniform for floats")
        low, high, *q = args
        if not low < high:
            raise ValueError(f"{kind} needs low < high (got {short_repr(args)})")
        if kind == "loguniform" and low <= 0:
            raise ValueError(f"loguniform needs low > 0: it samples log(value) uniformly "
                             f"(got {short_repr(args)})")
        if q:
            (q,) = q
            if q <= 0:
                raise ValueError(f"{kind} needs q > 0 (got {short_repr(args)})")
            if not (_multiple(low, q) and _multiple(high, q)):
                raise ValueError(f"{kind} bounds must be multiples of q, so every sampler "
                                 f"draws the same values (got {short_repr(args)})")
            return {"kind": kind, "low": low, "high": high, "q": q}
        return {"kind": kind, "low": low, "high": high}

    @property
    def is_float(self) -> bool:
        """Whether it draws non-integer numbers (wrong for an integer field)."""
        return self.kind in FLOAT_KINDS

    @property
    def is_log(self) -> bool:
        return self.kind == "loguniform"

    @property
    def is_numeric(self) -> bool:
        return self.kind != "choice"

    def extremes(self) -> list[Any]:
        """The values a field must accept for every draw to be valid: the bounds (ranges
        are intervals), or every choice."""
        if self.kind == "choice":
            return list(self.values)
        if self.kind in INT_KINDS:
            return [int(self.low), int(self.high)]
        return [self.low, self.high]

    def spec(self) -> dict[str, list[Any]]:
        """The YAML spelling, ``{kind: arguments}`` (what run tags record)."""
        if self.kind == "choice":
            return {self.kind: list(self.values)}
        args = [self.low, self.high] + ([self.q] if self.q is not None else [])
        if self.kind in INT_KINDS:
            args = [int(a) for a in args]
        return {self.kind: args}


class SweepSearch(StrictModel):
    """Sampled configurations crossed with the grid: ``num_samples`` draws from ``space``,
    each run at every grid point (envs x methods x seeds x ... x samples). With the default
    ``random`` searcher the draws are made up front, seeded (a sweep file means one set of
    trials); ``optuna`` runs Optuna's TPE per grid point without its seed (each env x method
    x grid value has its own study; a suggested configuration runs on every seed of the grid
    and the study is told the mean of their ``metric``)."""

    space: dict[str, Distribution] = Field(
        min_length=1,
        description="Dotted hyperparameter path -> distribution: {uniform: [low, high]}, "
        "{loguniform: [low, high]}, {quniform: [low, high, q]}, {randint: [low, high]}, "
        "{qrandint: [low, high, q]} or {choice: [values]}; every bound inclusive. A path is "
        "not also a grid axis or a variant's.",
    )
    num_samples: PositiveInt = Field(
        le=MAX_SAMPLES,
        description="Configurations to draw; the sweep has (grid points x num_samples) "
        "trials, counted against max_trials. At most 100,000.",
    )
    seed: Seed = Field(0, description="Seed of the draws (random) or of TPE (optuna).")
    algorithm: Literal["random", "optuna"] = Field(
        "random", description="random: Ray Tune's seeded random draws, made once per sample "
        "and kept across the grid; optuna: Optuna's TPE, one study per grid point without "
        "its seed, told the seeds' mean metric.",
    )
    metric: Literal[SEARCH_METRICS] = Field(
        DEFAULT_SEARCH_METRIC,
        description="What optuna optimises (each trial's last logged value): one of "
        + ", ".join(SEARCH_METRICS) + ".",
    )
    mode: Literal["max", "min"] = Field("max", description="Maximise or minimise metric.")

    @model_validator(mode="after")
    def _optuna_choices(self) -> "SweepSearch":
        if self.algorithm == "optuna":
            for path, dist in self.space.items():
                bad = [v for v in dist.values or () if not (
                    v is None or isinstance(v, (bool, int, float, str)))]
                if bad:
                    raise field_error(
                        f"space.{path}", "with algorithm optuna a choice lists numbers, "
                        "strings, booleans or null (Optuna's categorical values); use "
                        "algorithm random for lists or mappings", bad[0])
        return self


class SweepScheduler(StrictModel):
    """Early stopping of a sweep's trials on ``metric`` against env steps, with Ray Tune's
    schedulers: ``asha`` (asynchronous successive halving: at each rung, grace_env_steps x
    reduction_factor^k env steps, a trial below the top 1/reduction_factor of those that
    reached the rung is stopped) or ``median`` (a trial whose best value is below the median
    of the other trials' running means at the same env steps is stopped, once
    min_samples_required trials are there). A stopped trial's run ends KILLED with the tag
    ``lle_service.end_reason = early_stopped``; the report lists it and never averages it in."""

    type: Literal["asha", "median"] = Field(description="asha or median.")
    metric: Literal[SEARCH_METRICS] = Field(
        DEFAULT_SEARCH_METRIC,
        description="Compared at each evaluation: one of " + ", ".join(SEARCH_METRICS) + ".",
    )
    mode: Literal["max", "min"] = Field("max", description="Higher (max) or lower is better.")
    grace_env_steps: PositiveInt = Field(
        le=MAX_ENV_STEPS,
        description="No trial is stopped before this many env steps (asha: the first rung); "
        "at least the trials' eval.interval_env_steps for an eval metric.",
    )
    reduction_factor: float | None = Field(
        None, gt=1, le=100,
        description="asha only: a rung keeps the top 1/reduction_factor of its trials, and "
        "rungs lie reduction_factor times apart (default 4, Tune's).",
    )
    max_env_steps: PositiveInt | None = Field(
        None, le=MAX_ENV_STEPS,
        description="asha only: the budget its rungs are laid out for (default and "
        "minimum: the largest stop.env_steps of the trials).",
    )
    min_samples_required: PositiveInt | None = Field(
        None, le=MAX_SAMPLES,
        description="median only: trials that must have reached a step before a trial "
        "is compared there (default 3, Tune's).",
    )

    @model_validator(mode="after")
    def _fields_of_its_type(self) -> "SweepScheduler":
        own = {"asha": ("reduction_factor", "max_env_steps"),
               "median": ("min_samples_required",)}
        for kind, names in own.items():
            for name in names:
                if kind != self.type and getattr(self, name) is not None:
                    raise field_error(name, f"applies to type {kind} only (this scheduler "
                                      f"is {self.type})", getattr(self, name))
        if (self.max_env_steps is not None and self.max_env_steps < self.grace_env_steps):
            raise field_error("max_env_steps", f"is below grace_env_steps "
                              f"({self.grace_env_steps:,}): there would be no rung",
                              self.max_env_steps)
        return self
