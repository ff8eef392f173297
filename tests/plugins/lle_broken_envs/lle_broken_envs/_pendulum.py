"""A Pendulum-v1 EnvSpec under any name (the specs below differ only in their names)."""

import functools

from lle_service.envs import EnvSpec
from lle_service.envs.gymnasium_envs import GymnasiumOptions, make_gymnasium_env


def pendulum(name: str) -> EnvSpec:
    return EnvSpec(name=name, family="test", options_model=GymnasiumOptions,
                   default_horizon=200, description=f"Test only: Pendulum-v1 as {name}.",
                   factory=functools.partial(make_gymnasium_env, "Pendulum-v1"),
                   obs_dim=3, action_dim=1)
