"""`EnvSpec`: one registered environment, and the checks shared by every family."""

from __future__ import annotations

import operator
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from pydantic import BaseModel

from lle_service.plugins import BUILTIN_PACKAGE

#: A factory builds the env from validated options, the effective horizon (None: the env's own
#: default) and the constructor seed.
EnvFactory = Callable[[BaseModel, "int | None", "int | None"], gym.Env]


class UnknownEnvironmentError(KeyError, ValueError):
    """No environment of that name is registered.

    Subclasses both `KeyError` (it is a failed registry lookup) and `ValueError` (it is a bad
    config value), so callers may catch either.
    """

    def __init__(self, name: str, known: list[str], *, message: str | None = None,
                 problems: list[str] | None = None):
        self.name = name
        self.known = list(known)
        #: What went wrong instead of "unknown environment" (a Gymnasium id not registered).
        self.message = message
        #: Installed plugins that failed to load (one may have been meant to add ``name``).
        self.problems = list(problems or [])
        super().__init__(self.describe(repr(name)))

    def describe(self, shown_name: str) -> str:
        """The message, with ``shown_name`` standing for the name (a caller may abbreviate)."""
        text = self.message or f"unknown environment {shown_name}"
        # Plugin problems before the long list of names: a cut line keeps them.
        text += "".join(f"; {problem}" for problem in self.problems)
        if self.known:
            text += (f"; known environments: {', '.join(self.known)}, or any Gymnasium id as "
                     "gymnasium:<id>")
        return text

    def __str__(self) -> str:  # KeyError's __str__ would repr() the message
        return str(self.args[0])


@dataclass(frozen=True)
class EnvSpec:
    """A registered environment.

    Attributes:
        name: registry name, e.g. ``"Pendulum-v1"`` or ``"Lift"``.
        family: ``"gymnasium"``, ``"robosuite"`` or ``"dexgym"``.
        options_model: pydantic v2 model of the env's options (``extra="forbid"``, every field
            has a default and a description).
        default_horizon: steps until ``truncated=True`` when no horizon is given (gymnasium
            envs: their registered TimeLimit); ``None`` means "unknown, the env's own" (a
            plugin env may leave it so; config validation then cannot compare
            ``lle.window`` with the episode length).
        description: one line for humans (CLI listings, reports).
        factory: builds the env; use :meth:`make` instead of calling it.
        obs_dim, action_dim: the flat observation and action sizes with the default options,
            when declared (every built-in env): listing every env and validating a config
            (the replay buffer's size) then need no construction.
            ``tests/test_envs.py`` checks each against a constructed env.
        shape_of: ``options -> (obs_dim, action_dim)`` or None, for options other than the
            defaults (robosuite: composed from its measured table; a Gymnasium id: one build
            in a child process, which may raise ``gymnasium_ids.EnvCheckError``).
        package: the distribution the env comes from (``lle-service`` for the built-ins,
            a plugin's distribution, the module providing a Gymnasium id).
    """

    name: str
    family: str
    options_model: type[BaseModel]
    default_horizon: int | None
    description: str
    factory: EnvFactory = field(repr=False, compare=False, kw_only=True)
    obs_dim: int | None = field(default=None, kw_only=True)
    action_dim: int | None = field(default=None, kw_only=True)
    shape_of: Callable[[BaseModel], "tuple[int, int] | None"] | None = field(
        default=None, repr=False, compare=False, kw_only=True)
    package: str = field(default=BUILTIN_PACKAGE, kw_only=True)

    def validate_options(self, options: Mapping[str, Any] | BaseModel | None = None) -> BaseModel:
        """Return ``options`` as an instance of :attr:`options_model`.

        Raises ``pydantic.ValidationError`` for unknown keys or bad values.
        """
        if options is None:
            return self.options_model()
        if isinstance(options, self.options_model):
            return options
        if isinstance(options, BaseModel):
            return self.options_model.model_validate(options.model_dump())
        if isinstance(options, Mapping):
            return self.options_model.model_validate(dict(options))
        raise TypeError(
            f"options for {self.name!r} must be a mapping, a pydantic model or None, "
            f"not {type(options).__name__}"
        )

    def make(
        self,
        options: Mapping[str, Any] | BaseModel | None = None,
        *,
        horizon: int | None = None,
        seed: int | None = None,
    ) -> gym.Env:
        """Build the environment.

        Args:
            options: the env's options (dict or model); unknown keys raise ``ValidationError``.
            horizon: steps until ``truncated=True``; ``None`` uses :attr:`default_horizon`
                (for gymnasium envs: the registered TimeLimit).
            seed: seeds the env (the first ``reset()`` without a seed uses it) and its
                action and observation spaces.
        """
        validated = self.validate_options(options)
        horizon = self.effective_horizon(horizon)
        seed = _check_positive_int("seed", seed, minimum=0)
        return self.factory(validated, horizon, seed)

    def effective_horizon(self, horizon: int | None = None) -> int | None:
        """``horizon`` checked (an int >= 1 or None), or :attr:`default_horizon` if None."""
        horizon = _check_positive_int("horizon", horizon, minimum=1)
        return self.default_horizon if horizon is None else horizon

    def declared_shape(self, options: BaseModel) -> tuple[int, int] | None:
        """(obs_dim, action_dim) for validated ``options`` without building the env.

        Known for the default options of an env that declares its dims, and for whatever
        options its ``shape_of`` answers; else None.
        """
        if self.obs_dim is not None and self.action_dim is not None and (
                options == self.options_model()):
            return self.obs_dim, self.action_dim
        return self.shape_of(options) if self.shape_of is not None else None


def _check_positive_int(what: str, value: Any, *, minimum: int) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool):
        raise TypeError(f"{what} must be an int or None, not bool")
    try:
        value = operator.index(value)
    except TypeError:
        raise TypeError(f"{what} must be an int or None, not {type(value).__name__}") from None
    if value < minimum:
        raise ValueError(f"{what} must be >= {minimum}, got {value}")
    return value
