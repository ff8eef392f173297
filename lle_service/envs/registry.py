"""The environment registry: name -> `EnvSpec`, and the functions the rest of the service uses."""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from pydantic import BaseModel

from .catch.tasks import MAX_EPISODE_STEPS
from .catch.tasks import TASKS as DEXGYM_TASKS
from .dexgym_envs import (
    DexGymOptions,
    declared_dims,
    describe_task,
    make_dexgym_env,
    register_gymnasium_ids,
)
from .gymnasium_envs import GymnasiumOptions, make_gymnasium_env
from .robosuite_envs import ROBOSUITE_DEFAULT_HORIZON, RobosuiteOptions, make_robosuite_env
from .spec import EnvSpec, UnknownEnvironmentError

# Gymnasium smoke environments (docs/design.md §6): (registered gymnasium id, description,
# (obs dim, action dim), registered TimeLimit). Declared so that config validation (replay
# buffer size, temporal window vs episode length; issue 12) and `lle-service envs` build no
# env; tests/test_envs.py checks each against `gymnasium.spec` and a constructed env.
_GYMNASIUM_ENVS: tuple[tuple[str, str, tuple[int, int], int], ...] = (
    ("Pendulum-v1", "Classic-control pendulum swing-up; 3-d obs, 1-d torque, 200 steps.",
     (3, 1), 200),
    ("InvertedPendulum-v5", "MuJoCo cart-pole balance; 4-d obs, 1-d force, 1000 steps.",
     (4, 1), 1000),
    ("HalfCheetah-v5", "MuJoCo planar cheetah running; 17-d obs, 6-d torques, 1000 steps.",
     (17, 6), 1000),
)

# Robosuite tasks (docs/design.md §6), Panda, BASIC controller: (registry name = robosuite env name,
# description, (obs dim, action dim) with the default obs_keys object-state + robot0_proprio-state).
# The dims are measured (tests/test_envs.py rebuilds each task and compares) and documented in
# docs/environments.md; object-state is the task's part, robot0_proprio-state is always 50.
_ROBOSUITE_TASKS: tuple[tuple[str, str, tuple[int, int]], ...] = (
    ("Lift", "Panda lifts a cube > 4 cm off the table.", (60, 7)),
    ("Stack", "Panda stacks the red cube on the green one.", (73, 7)),
    ("NutAssembly", "Panda fits the square and the round nut on their pegs.", (78, 7)),
    ("NutAssemblySingle", "Panda fits one nut, square or round at random, on its peg.", (65, 7)),
    ("NutAssemblySquare", "Panda fits the square nut on its peg.", (64, 7)),
    ("NutAssemblyRound", "Panda fits the round nut on its peg.", (64, 7)),
    ("PickPlace", "Panda moves milk, bread, cereal and can into their bins.", (106, 7)),
    ("PickPlaceSingle", "Panda moves one object, chosen at random, into its bin.", (65, 7)),
    ("PickPlaceCan", "Panda moves the can into its bin.", (64, 7)),
    ("PickPlaceBread", "Panda moves the bread into its bin.", (64, 7)),
    ("PickPlaceMilk", "Panda moves the milk carton into its bin.", (64, 7)),
    ("PickPlaceCereal", "Panda moves the cereal box into its bin.", (64, 7)),
)

ENV_REGISTRY: dict[str, EnvSpec] = {}


def register_env_spec(spec: EnvSpec) -> EnvSpec:
    """Add ``spec`` to :data:`ENV_REGISTRY` (a name may be registered once)."""
    if spec.name in ENV_REGISTRY:
        raise ValueError(f"environment {spec.name!r} is already registered")
    ENV_REGISTRY[spec.name] = spec
    return spec


for _env_id, _description, (_obs_dim, _action_dim), _time_limit in _GYMNASIUM_ENVS:
    register_env_spec(
        EnvSpec(
            name=_env_id,
            family="gymnasium",
            options_model=GymnasiumOptions,
            default_horizon=_time_limit,  # = the registered TimeLimit: gym.make uses it as is
            description=_description,
            factory=functools.partial(make_gymnasium_env, _env_id),
            obs_dim=_obs_dim,
            action_dim=_action_dim,
        )
    )

for _task, _description, (_obs_dim, _action_dim) in _ROBOSUITE_TASKS:
    register_env_spec(
        EnvSpec(
            name=_task,
            family="robosuite",
            options_model=RobosuiteOptions,
            default_horizon=ROBOSUITE_DEFAULT_HORIZON,
            description=f"Robosuite {_task}: {_description} "
            f"{_obs_dim}-d obs, {_action_dim}-d action.",
            factory=functools.partial(make_robosuite_env, _task, None),
            obs_dim=_obs_dim,
            action_dim=_action_dim,
        )
    )

# Dexterous Gym catch and hand-over tasks (docs/design.md §6), also gymnasium ids lle/<name>.
register_gymnasium_ids()
for _dex_task in DEXGYM_TASKS:
    _obs_dim, _action_dim = declared_dims(_dex_task)
    register_env_spec(
        EnvSpec(
            name=_dex_task.name,
            family="dexgym",
            options_model=DexGymOptions,
            default_horizon=MAX_EPISODE_STEPS,
            description=describe_task(_dex_task),
            factory=functools.partial(make_dexgym_env, _dex_task.name),
            obs_dim=_obs_dim,
            action_dim=_action_dim,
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
    """Report an env's shape: from its declared dims, else by constructing it once (then closing).

    Returns ``{"name", "family", "obs_dim", "action_dim", "horizon", "description"}``; ``horizon``
    is the effective one (the given one, else the env's default / registered TimeLimit). Envs
    that declare their dims (every built-in env) are not built for their default options, so
    listing all envs takes no simulator time; other options build the env.
    """
    spec = get_env_spec(name)
    validated = spec.validate_options(options)
    declared = spec.declared_shape(validated)
    if declared is not None:
        (obs_dim, action_dim), effective_horizon = declared, spec.effective_horizon(horizon)
    else:
        env = spec.make(validated, horizon=horizon)
        try:
            obs_dim = int(np.prod(env.observation_space.shape))
            action_dim = int(np.prod(env.action_space.shape))
            effective_horizon = getattr(env, "horizon", None)
        finally:
            env.close()
    return {
        "name": spec.name,
        "family": spec.family,
        "obs_dim": obs_dim,
        "action_dim": action_dim,
        "horizon": effective_horizon,
        "description": spec.description,
    }
