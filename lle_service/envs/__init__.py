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
* ``robosuite`` (1.5.2, BASIC controller, default horizon 1000): every task it ships, Lift,
  Stack, NutAssembly (+Single/Square/Round), PickPlace (+Single/Can/Bread/Milk/Cereal), Door,
  Wipe, ToolHang with one robot (Panda; any robot robosuite has), TwoArmLift, TwoArmPegInHole,
  TwoArmHandover, TwoArmTransport with two (two Pandas, opposed; or one bimanual robot); obs =
  ``object-state`` + each robot's ``proprio-state`` by default (Lift 60, Stack 73, PickPlaceCan
  64, TwoArmLift 119), action 7 per Panda (Wipe 6, TwoArmPegInHole 12: no grippers);
* ``dexgym`` (default horizon 75): the Dexterous Gym two-hand catch tasks (Block/Egg/Pen x
  CatchUnderarm/CatchUnderarmHard/CatchOverarm, dense and Sparse) and hand-over tasks, re-created
  on gymnasium-robotics' Shadow Hand (``lle_service.envs.catch``); flat obs = observation +
  desired goal (140, hand-over 116), action 52 (40). The goal-conditioned dict envs are also
  gymnasium ids ``lle/<name>``, registered on import;
* any Gymnasium id as ``gymnasium:<id>`` (``gymnasium_ids``: gymnasium's MuJoCo robots,
  gymnasium-robotics' Fetch / Shadow Hand / Adroit tasks, ``gymnasium:<module>:<id>`` for a
  package that registers its ids on import), flattened and adapted the same way;
* installed plugins: the ``lle_service.envs`` entry points of other distributions
  (``registry``), loaded only when a name is not built in, or when everything is listed.

Importing this package imports no simulator (robosuite, mujoco, gymnasium_robotics), reads no
entry point and prints nothing; ``describe_env`` answers from declared dims for the default
options, so listing every env builds none.
"""

from .gymnasium_ids import EnvCheckError
from .registry import (
    BUILTIN_ENV_NAMES,
    ENV_REGISTRY,
    describe_env,
    get_env_spec,
    known_env_names,
    make_env,
    plugin_problems,
    register_env_spec,
)
from .spec import EnvSpec, UnknownEnvironmentError

__all__ = [
    "BUILTIN_ENV_NAMES",
    "ENV_REGISTRY",
    "EnvCheckError",
    "EnvSpec",
    "UnknownEnvironmentError",
    "describe_env",
    "get_env_spec",
    "known_env_names",
    "make_env",
    "plugin_problems",
    "register_env_spec",
]
