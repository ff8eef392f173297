"""Environment registry (DESIGN.md §6).

Every env made here is a proper ``gymnasium.Env`` with a flat float32 ``Box`` observation space
(observations are float32 and inside it) and a float32 ``Box`` action space; a given ``horizon``
ends episodes with ``truncated=True`` (never ``terminated``); the constructor ``seed`` seeds the
first ``reset()`` and both spaces; ``reset(seed=s)`` reseeds; tasks with a success notion
(robosuite) report ``info["is_success"]`` (bool) on every step. Each passes
``gymnasium.utils.env_checker.check_env``.

Registered: ``Pendulum-v1``, ``InvertedPendulum-v5``, ``HalfCheetah-v5`` (gymnasium smoke envs:
no options, registered TimeLimit unless a horizon is given) and ``Lift`` (robosuite 1.5.2, Panda,
BASIC controller; obs dim 60 = object-state 10 + robot0_proprio-state 50, action dim 7; default
horizon 1000). Robosuite is imported only when a robosuite env is made: importing this package
does not import it and prints nothing.
"""

from .registry import (
    ENV_REGISTRY,
    describe_env,
    get_env_spec,
    known_env_names,
    make_env,
    register_env_spec,
)
from .spec import EnvSpec, UnknownEnvironmentError

__all__ = [
    "ENV_REGISTRY",
    "EnvSpec",
    "UnknownEnvironmentError",
    "describe_env",
    "get_env_spec",
    "known_env_names",
    "make_env",
    "register_env_spec",
]
