"""The environment registry: name -> `EnvSpec`, and the functions the rest of the service uses."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from pydantic import BaseModel

from .gymnasium_envs import GymnasiumOptions, make_gymnasium_env
from .robosuite_envs import ROBOSUITE_DEFAULT_HORIZON, RobosuiteOptions, make_robosuite_env
from .spec import EnvSpec, UnknownEnvironmentError

# Gymnasium smoke environments (DESIGN.md §6): (registered gymnasium id, description).
_GYMNASIUM_ENVS: tuple[tuple[str, str], ...] = (
    ("Pendulum-v1", "Classic-control pendulum swing-up; 3-d obs, 1-d torque, 200 steps."),
    ("InvertedPendulum-v5", "MuJoCo cart-pole balance; 4-d obs, 1-d force, 1000 steps."),
    ("HalfCheetah-v5", "MuJoCo planar cheetah running; 17-d obs, 6-d torques, 1000 steps."),
)

# Robosuite tasks (DESIGN.md §6): (registry name, robosuite env name, description, extra
# suite.make kwargs). Adding a task is one line, e.g.
#   ("Stack", "Stack", "Panda stacks the red cube on the green one.", {}),
#   ("NutAssemblySquare", "NutAssemblySquare", "Panda fits the square nut on its peg.", {}),
#   ("PickPlaceCan", "PickPlaceCan", "Panda moves the can into its bin.", {}),
# (check its obs dim with describe_env and add it to the tests).
_ROBOSUITE_TASKS: tuple[tuple[str, str, str, dict[str, Any]], ...] = (
    ("Lift", "Lift", "Robosuite Lift: Panda lifts a cube > 4 cm off the table; 60-d obs, 7-d action.", {}),
)

ENV_REGISTRY: dict[str, EnvSpec] = {}


def register_env_spec(spec: EnvSpec) -> EnvSpec:
    """Add ``spec`` to :data:`ENV_REGISTRY` (a name may be registered once)."""
    if spec.name in ENV_REGISTRY:
        raise ValueError(f"environment {spec.name!r} is already registered")
    ENV_REGISTRY[spec.name] = spec
    return spec


for _env_id, _description in _GYMNASIUM_ENVS:
    register_env_spec(
        EnvSpec(
            name=_env_id,
            family="gymnasium",
            options_model=GymnasiumOptions,
            default_horizon=None,
            description=_description,
            factory=functools.partial(make_gymnasium_env, _env_id),
        )
    )

for _name, _task, _description, _task_kwargs in _ROBOSUITE_TASKS:
    register_env_spec(
        EnvSpec(
            name=_name,
            family="robosuite",
            options_model=RobosuiteOptions,
            default_horizon=ROBOSUITE_DEFAULT_HORIZON,
            description=_description,
            factory=functools.partial(make_robosuite_env, _task, dict(_task_kwargs) or None),
        )
    )


def known_env_names() -> list[str]:
    """All registered environment names, in registration order."""
    return list(ENV_REGISTRY)


def get_env_spec(name: str) -> EnvSpec:
    """The spec registered as ``name``; raises `UnknownEnvironmentError` (lists known names)."""
    try:
        return ENV_REGISTRY[name]
    except (KeyError, TypeError):
        raise UnknownEnvironmentError(str(name), known_env_names()) from None


def make_env(
    name: str,
    options: Mapping[str, Any] | BaseModel | None = None,
    *,
    horizon: int | None = None,
    seed: int | None = None,
) -> gym.Env:
    """Build the registered env ``name`` (see `EnvSpec.make`)."""
    return get_env_spec(name).make(options, horizon=horizon, seed=seed)


def describe_env(
    name: str,
    options: Mapping[str, Any] | BaseModel | None = None,
    *,
    horizon: int | None = None,
) -> dict[str, Any]:
    """Construct the env once (then close it) and report its shape.

    Returns ``{"name", "family", "obs_dim", "action_dim", "horizon", "description"}``; ``horizon``
    is the effective one (the given one, else the env's default / registered TimeLimit).
    """
    spec = get_env_spec(name)
    env = spec.make(options, horizon=horizon)
    try:
        return {
            "name": spec.name,
            "family": spec.family,
            "obs_dim": int(np.prod(env.observation_space.shape)),
            "action_dim": int(np.prod(env.action_space.shape)),
            "horizon": getattr(env, "horizon", None),
            "description": spec.description,
        }
    finally:
        env.close()
