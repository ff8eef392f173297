"""Environment registry (docs/design.md §6; tables and layouts in docs/environments.md).

Every env made here is a proper ``gymnasium.Env`` with a flat float32 ``Box`` observation space
(observations are float32 and inside it) and a float32 ``Box`` action space; a given ``horizon``
ends episodes with ``truncated=True`` (never ``terminated``); the constructor ``seed`` seeds the
first ``reset()`` and both spaces; ``reset(seed=s)`` reseeds; tasks with a success notion
report ``info["is_success"]`` on every step (robosuite: bool; dexgym: float 0/1, as the
original). Each passes ``gymnasium.utils.env_checker.check_env``.

Families:

* ``gymnasium``: ``Pendulum-v1``, ``InvertedPendulum-v5``, ``HalfCheetah-v5`` (smoke envs: no
  options, registered TimeLimit unless a horizon is given);
* ``robosuite`` (1.5.2, Panda, BASIC controller, default horizon 1000): Lift, Stack,
  NutAssembly (+Single/Square/Round), PickPlace (+Single/Can/Bread/Milk/Cereal); obs =
  ``object-state`` + ``robot0_proprio-state`` by default (Lift 60, Stack 73, PickPlaceCan 64),
  action 7;
* ``dexgym`` (default horizon 75): the Dexterous Gym two-hand catch tasks (Block/Egg/Pen x
  CatchUnderarm/CatchUnderarmHard/CatchOverarm, dense and Sparse) and hand-over tasks, re-created
  on gymnasium-robotics' Shadow Hand (``lle_service.envs.catch``); flat obs = observation +
  desired goal (140, hand-over 116), action 52 (40). The goal-conditioned dict envs are also
  gymnasium ids ``lle/<name>``, registered on import.

Importing this package imports no simulator (robosuite, mujoco, gymnasium_robotics) and prints
nothing; ``describe_env`` answers from declared dims for the default options, so listing every
env builds none.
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

#: Comma-separated modules imported here, in every process that imports the registry (the
#: CLI, Tune trials, env runners), so they can add envs with `register_env_spec`: e.g. a
#: site's own tasks, or the tests' fault-injection env. Processes inherit it from the
#: environment (Ray workers from the process that started Ray, Ray jobs via runtime_env).
ENV_PLUGINS_VAR = "LLE_SERVICE_ENV_PLUGINS"


def _load_env_plugins() -> None:
    import importlib
    import os

    for name in filter(None, (n.strip() for n in os.environ.get(ENV_PLUGINS_VAR, "").split(","))):
        importlib.import_module(name)


_load_env_plugins()
