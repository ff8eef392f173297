"""The environment registry: name -> `EnvSpec`, and the functions the rest of the service uses.

Three sources of names, looked up in this order by :func:`get_env_spec`:

* the built-ins, registered here at import from the tables below;
* ``gymnasium:<id>`` (``gymnasium_ids``): any Gymnasium id, resolved on demand, not stored;
* installed plugins: the ``lle_service.envs`` entry points (``lle_service/plugins.py``), read
  and loaded only when a name is neither of the above, or when everything is listed
  (:func:`known_env_names`). Each entry point loads an `EnvSpec`, an iterable of them, or a
  callable returning either; its specs go through :func:`register_env_spec` like the
  built-ins. A plugin that fails to load, returns the wrong kind of object, or registers a
  name that exists (built in, or from another plugin: then neither package's is used) is one
  line in :func:`plugin_problems`; every other env stays usable.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Iterable, Mapping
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
from lle_service.plugins import BUILTIN_PACKAGE, ENV_GROUP, Plugin, PluginError, load, plugins

from .gymnasium_envs import GymnasiumOptions, make_gymnasium_env
from .gymnasium_ids import PREFIX as GYMNASIUM_PREFIX
from .gymnasium_ids import gymnasium_id_spec, is_gymnasium_id
from .robosuite_envs import (
    ROBOSUITE_DEFAULT_HORIZON,
    make_robosuite_env,
    options_model_for,
)
from .robosuite_envs import declared_dims as robosuite_dims
from .spec import EnvSpec, UnknownEnvironmentError

# Gymnasium smoke environments (docs/design.md §6): (registered gymnasium id, description,
# (obs dim, action dim), registered TimeLimit). Declared so that config validation (replay
# buffer size, temporal window vs episode length) and `lle-service envs` build no
# env; tests/test_envs.py checks each against `gymnasium.spec` and a constructed env.
_GYMNASIUM_ENVS: tuple[tuple[str, str, tuple[int, int], int], ...] = (
    ("Pendulum-v1", "Classic-control pendulum swing-up; 3-d obs, 1-d torque, 200 steps.",
     (3, 1), 200),
    ("InvertedPendulum-v5", "MuJoCo cart-pole balance; 4-d obs, 1-d force, 1000 steps.",
     (4, 1), 1000),
    ("HalfCheetah-v5", "MuJoCo planar cheetah running; 17-d obs, 6-d torques, 1000 steps.",
     (17, 6), 1000),
)

# Robosuite tasks (docs/design.md §6): every task robosuite 1.5.2 ships, registry name =
# robosuite env name, with a description. Single-arm tasks: Panda; two-arm tasks: two Pandas,
# opposed; BASIC controller. Their dims come from the measured table robosuite_dims.json
# (benchmarks/robosuite_dims.py; tests/test_envs.py rebuilds each task and compares), documented
# in docs/environments.md: object-state (the task's part) + each robot's proprio-state (Panda 50).
_ROBOSUITE_TASKS: tuple[tuple[str, str], ...] = (
    ("Lift", "Panda lifts a cube > 4 cm off the table."),
    ("Stack", "Panda stacks the red cube on the green one."),
    ("NutAssembly", "Panda fits the square and the round nut on their pegs."),
    ("NutAssemblySingle", "Panda fits one nut, square or round at random, on its peg."),
    ("NutAssemblySquare", "Panda fits the square nut on its peg."),
    ("NutAssemblyRound", "Panda fits the round nut on its peg."),
    ("PickPlace", "Panda moves milk, bread, cereal and can into their bins."),
    ("PickPlaceSingle", "Panda moves one object, chosen at random, into its bin."),
    ("PickPlaceCan", "Panda moves the can into its bin."),
    ("PickPlaceBread", "Panda moves the bread into its bin."),
    ("PickPlaceMilk", "Panda moves the milk carton into its bin."),
    ("PickPlaceCereal", "Panda moves the cereal box into its bin."),
    ("Door", "Panda turns the handle and opens the door."),
    ("Wipe", "Panda wipes the markers off the table (ends early on a collision or when done)."),
    ("ToolHang", "Panda inserts the stand's hook, then hangs the tool on it (sparse reward)."),
    ("TwoArmLift", "Two Pandas lift the pot by its two handles."),
    ("TwoArmPegInHole", "Two Pandas insert the peg one holds into the hole the other holds."),
    ("TwoArmHandover", "Two Pandas: one lifts the hammer and hands it to the other."),
    ("TwoArmTransport", "Two Pandas carry a payload to the other bin, clearing trash (sparse)."),
)

ENV_REGISTRY: dict[str, EnvSpec] = {}


def register_env_spec(spec: EnvSpec) -> EnvSpec:
    """Add ``spec`` to :data:`ENV_REGISTRY` (a name may be registered once)."""
    if spec.name in ENV_REGISTRY:
        raise ValueError(f"environment {spec.name!r} is already registered")
    if is_gymnasium_id(spec.name):
        raise ValueError(f"environment names starting with {GYMNASIUM_PREFIX!r} are Gymnasium "
                         f"ids, not registrable: {spec.name!r}")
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

for _task, _description in _ROBOSUITE_TASKS:
    _obs_dim, _action_dim = robosuite_dims(_task, options_model_for(_task)()) or (None, None)
    register_env_spec(
        EnvSpec(
            name=_task,
            family="robosuite",
            options_model=options_model_for(_task),
            default_horizon=ROBOSUITE_DEFAULT_HORIZON,
            description=f"Robosuite {_task}: {_description} "
            f"{_obs_dim}-d obs, {_action_dim}-d action.",
            factory=functools.partial(make_robosuite_env, _task, None),
            obs_dim=_obs_dim,
            action_dim=_action_dim,
            shape_of=functools.partial(robosuite_dims, _task),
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


#: The names registered at import (the built-ins).
BUILTIN_ENV_NAMES: tuple[str, ...] = tuple(ENV_REGISTRY)


@dataclasses.dataclass
class _PluginState:
    loaded: bool = False
    problems: list[str] = dataclasses.field(default_factory=list)
    #: plugin env name -> the plugins (labels) registering it, in loading order.
    registrants: dict[str, list[str]] = dataclasses.field(default_factory=dict)
    #: names several plugins register (none of them is used) -> the one-line problem.
    clashes: dict[str, str] = dataclasses.field(default_factory=dict)


_PLUGINS = _PluginState()


def _specs_of(plugin: Plugin, loaded: Any) -> list[EnvSpec]:
    """The EnvSpecs an entry point's object stands for; PluginError if it is not one."""
    where = f"plugin {plugin.label} ({plugin.group} = {plugin.value!r})"
    if callable(loaded) and not isinstance(loaded, EnvSpec):
        try:
            loaded = loaded()
        except Exception as err:  # a plugin's function can raise anything: one line
            detail = str(err).strip().splitlines()[0] if str(err).strip() else ""
            raise PluginError(f"{where} failed when called: "
                              f"{type(err).__name__}{': ' + detail if detail else ''}") from None
    items = [loaded] if isinstance(loaded, EnvSpec) else loaded
    if isinstance(items, (str, bytes, Mapping)) or not isinstance(items, Iterable):
        raise PluginError(f"{where} gave a {type(loaded).__name__}, not an "
                          "lle_service.envs.EnvSpec, an iterable of them, or a callable "
                          "returning those")
    specs = list(items)
    bad = [item for item in specs if not isinstance(item, EnvSpec)]
    if bad:
        raise PluginError(f"{where} gave a {type(bad[0]).__name__} among its items, not an "
                          "lle_service.envs.EnvSpec")
    return specs


def _register_plugin(plugin: Plugin) -> None:
    """Register the specs of one entry point: all of them, or (PluginError) none."""
    specs = _specs_of(plugin, load(plugin))
    for spec in specs:
        if spec.name in BUILTIN_ENV_NAMES:
            raise PluginError(f"plugin {plugin.label} registers {spec.name!r}, which is built "
                              f"in ({BUILTIN_PACKAGE}); rename it (the plugin is not used)")
        if is_gymnasium_id(spec.name):
            raise PluginError(f"plugin {plugin.label} registers {spec.name!r}: names starting "
                              f"with {GYMNASIUM_PREFIX!r} are Gymnasium ids; rename it (the "
                              "plugin is not used)")
    for spec in specs:
        owners = _PLUGINS.registrants.setdefault(spec.name, [])
        owners.append(plugin.label)
        if len(owners) == 1:
            register_env_spec(dataclasses.replace(spec, package=plugin.package))
        else:  # a name two packages claim is neither's: which one a run got would be luck
            ENV_REGISTRY.pop(spec.name, None)
            _PLUGINS.clashes[spec.name] = (
                f"environment {spec.name!r} is registered by several plugins "
                f"({', '.join(sorted(set(owners)))}); none of them is used, uninstall all but "
                "one")


def load_env_plugins() -> list[str]:
    """Load every installed env plugin (once a process); the one-line problems found."""
    if not _PLUGINS.loaded:
        _PLUGINS.loaded = True
        # Sorted: the same problems in the same order whatever order sys.path lists them in.
        for plugin in sorted(plugins(ENV_GROUP), key=lambda p: (p.package, p.name)):
            try:
                _register_plugin(plugin)
            except PluginError as err:
                _PLUGINS.problems.append(str(err))
            except ValueError as err:  # register_env_spec: a name this process registered itself
                _PLUGINS.problems.append(f"plugin {plugin.label}: {err}")
    return [*_PLUGINS.problems, *_PLUGINS.clashes.values()]


def plugin_problems() -> list[str]:
    """One line per installed env plugin that could not be used (loads the plugins)."""
    return load_env_plugins()


def known_env_names() -> list[str]:
    """All registered environment names: the built-ins in registration order, then the
    installed plugins' (their entry points are loaded)."""
    load_env_plugins()
    return list(ENV_REGISTRY)


def get_env_spec(name: str) -> EnvSpec:
    """The spec of ``name``: built in, a Gymnasium id (``gymnasium:<id>``), or from an installed
    plugin (entry points are read only now, for a name that is neither). Raises
    `UnknownEnvironmentError` (lists the known names and any plugin that failed to load),
    `PluginError` (two plugins register the name) or ``gymnasium_ids.EnvCheckError`` (a
    malformed id, or its module fails to import)."""
    spec = ENV_REGISTRY.get(name) if isinstance(name, str) else None
    if spec is not None:
        return spec
    if is_gymnasium_id(name):
        return _gymnasium_spec(name)
    if isinstance(name, str):
        load_env_plugins()
        if name in _PLUGINS.clashes:
            raise PluginError(_PLUGINS.clashes[name])
        if name in ENV_REGISTRY:
            return ENV_REGISTRY[name]
    raise UnknownEnvironmentError(str(name), list(ENV_REGISTRY), problems=_PLUGINS.problems)


@functools.lru_cache(maxsize=256)
def _gymnasium_spec(name: str) -> EnvSpec:
    return gymnasium_id_spec(name)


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
    build: bool = True,
) -> dict[str, Any]:
    """Report an env's shape: from its declared dims, else by constructing it once (then closing).

    Returns ``{"name", "family", "package", "obs_dim", "action_dim", "horizon",
    "description"}``; ``horizon`` is the effective one (the given one, else the env's default /
    registered TimeLimit). Envs that declare their dims (every built-in env) are not built for
    their default options, so listing all envs takes no simulator time; robosuite tasks compose
    other robots' dims from their table, a Gymnasium id is built once in a child process;
    other options build the env, unless ``build`` is False (then the dims are None).
    """
    spec = get_env_spec(name)
    validated = spec.validate_options(options)
    declared = spec.declared_shape(validated)
    effective_horizon = spec.effective_horizon(horizon)
    if declared is not None:
        obs_dim, action_dim = declared
    elif not build:
        obs_dim = action_dim = None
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
        "package": spec.package,
        "obs_dim": obs_dim,
        "action_dim": action_dim,
        "horizon": effective_horizon,
        "description": spec.description,
    }
