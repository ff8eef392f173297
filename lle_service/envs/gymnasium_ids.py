"""Any environment registered with Gymnasium, by its id: ``env: gymnasium:<id>``.

``gymnasium:Reacher-v5`` is ``gymnasium.make("Reacher-v5", **options)``: every id registered in
the process works, gymnasium's own (MuJoCo robots, classic control, Box2D if installed) and
gymnasium-robotics' (Fetch*, HandReach / HandManipulate*, AdroitHand*, mazes), which
``gymnasium_robotics`` registers on import: it is imported (quietly: it prints a notice to
stderr) only when an id is not found otherwise. ``gymnasium:<module>:<id>`` imports
``<module>`` first, gymnasium's own ``module:id`` form, for a package that registers its envs on
import. ``env.options`` are ``gymnasium.make`` keyword arguments.

What training gets (:func:`make_gymnasium_id_env`), on top of ``gymnasium.make`` with the
registered ``TimeLimit`` (or ``protocol.horizon`` instead):

* the observation flattened to one float32 vector: a ``Box`` raveled; a ``Dict`` of them
  (goal-conditioned tasks) concatenated in the ``Dict`` space's own key order, nested ``Dict`` s
  depth first. Gymnasium sorts the keys of a ``Dict`` built from a plain dict, so for Fetch and
  the Shadow Hand tasks that is ``achieved_goal``, ``desired_goal``, ``observation``;
* a float32 ``Box`` action space (a float64 one is cast back for the env);
* ``info["is_success"]`` as the env reports it (gymnasium-robotics' goal tasks: a float 0/1),
  or copied from ``info["success"]`` (the Adroit hand and maze tasks' name for it), so it is
  logged as ``success_rate`` like the built-in tasks' flag; an env with neither has none;
* the constructor seed and float32 observations of ``GymnasiumEnvAdapter``.

Config validation learns an id's flat dims by building it once, in a child process
(:func:`probe_shape`: ``python -m lle_service.envs.probe``, bounded by :data:`PROBE_TIMEOUT_S`
and an address-space limit of :data:`PROBE_MEMORY_BYTES`, never stepping it), cached per
(id, options) in the process; the horizon is the registered ``max_episode_steps`` (no build).
The child checks the options against the env constructor's signature and the spaces, so a
bad option, a non-``Box`` action space or an observation that cannot be flattened is one line.
"""

from __future__ import annotations

import contextlib
import difflib
import functools
import importlib
import importlib.util
import inspect
import io
import json
import os
import re
import subprocess
import sys
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from pydantic import BaseModel, ConfigDict

from .gymnasium_envs import FLOAT32_MAX, GymnasiumEnvAdapter
from .spec import EnvSpec, UnknownEnvironmentError

PREFIX = "gymnasium:"
ROBOTICS_MODULE = "gymnasium_robotics"
#: Wall-clock limit of the child that builds an id once (imports included: 1 s of CPU for
#: Reacher-v5 or a Fetch task here); the environment variable overrides it.
PROBE_TIMEOUT_S = 120.0
PROBE_TIMEOUT_VAR = "LLE_SERVICE_ENV_PROBE_TIMEOUT_S"
#: Address-space limit of that child (RLIMIT_AS). Building Humanoid-v5, a Fetch, Shadow Hand or
#: Adroit task peaks at 0.3 GiB of address space there; a limit far above that stops a
#: runaway build before it takes the machine's memory, whatever the thread count reserves.
PROBE_MEMORY_BYTES = 8 << 30
#: gymnasium.make's own keywords and render_mode: not env options (one line each says why).
RESERVED_OPTIONS = {
    "render_mode": "the service trains headless; no render mode is allowed",
    "max_episode_steps": "the episode length is protocol.horizon",
    "autoreset": "RLlib resets the envs itself",
    "apply_api_compatibility": "only gymnasium-API envs are supported",
    "disable_env_checker": "gymnasium's passive env checker always runs",
}
#: The marker of the child's one result line on stdout (the env may print too).
RESULT_MARKER = "LLE_ENV_PROBE "


class GymnasiumIdOptions(BaseModel):
    """Options of a Gymnasium id: ``gymnasium.make`` keyword arguments, checked against the env
    constructor's signature when the env is built once at validation."""

    model_config = ConfigDict(extra="allow")


class EnvCheckError(ValueError):
    """A problem with an env's name or options, found by building it: ``field`` is ``name``,
    ``options`` or ``options.<key>`` (below ``env``), ``message`` one line."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"{field}: {message}")


def is_gymnasium_id(name: str) -> bool:
    return isinstance(name, str) and name.startswith(PREFIX)


def split_name(name: str) -> tuple[str | None, str]:
    """``gymnasium:[module:]id`` -> (module or None, id); EnvCheckError if malformed."""
    parts = name[len(PREFIX):].split(":")
    if len(parts) > 2 or not all(parts):
        raise EnvCheckError("name", f"expected gymnasium:<id> or gymnasium:<module>:<id>, got "
                                    f"{_clip(name)!r}")
    return (None, parts[0]) if len(parts) == 1 else (parts[0], parts[1])


def _clip(text: str, limit: int = 120) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    detail = _clip(text.splitlines()[0], 300) if text else ""
    return f"{type(err).__name__}{': ' + detail if detail else ''}"


def _import_quietly(module: str) -> None:
    # gymnasium_robotics prints a notice about its Adroit rewards to stderr on import: noise
    # in a command's one-line-per-problem output.
    with contextlib.redirect_stderr(io.StringIO()), contextlib.redirect_stdout(io.StringIO()):
        importlib.import_module(module)


@functools.lru_cache(maxsize=None)
def registered_spec(name: str) -> gym.envs.registration.EnvSpec:
    """Gymnasium's registration of ``gymnasium:[module:]id`` in this process: imports
    ``module`` if given, else ``gymnasium_robotics`` when the id is not registered yet.
    Raises UnknownEnvironmentError (with close matches) or EnvCheckError."""
    module, env_id = split_name(name)
    if module is not None:
        try:
            _import_quietly(module)
        except Exception as err:  # the user's module can raise anything: one line
            raise EnvCheckError("name", f"importing {_clip(module)!r} (to register "
                                        f"{_clip(env_id)!r}) failed: {_first_line(err)}") from None
    found = gym.registry.get(env_id)
    if found is None and module is None and importlib.util.find_spec(ROBOTICS_MODULE):
        _import_quietly(ROBOTICS_MODULE)
        found = gym.registry.get(env_id)
    if found is None:
        # Close matches are cheap for a short id (difflib over a few hundred ids).
        close = (difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
                 if len(env_id) <= 200 else [])
        hint = f"; close matches: {', '.join(PREFIX + c for c in close)}" if close else ""
        where = f" (after importing {module})" if module else ""
        raise UnknownEnvironmentError(
            name, [], message=f"no Gymnasium environment is registered as {_clip(env_id)!r}"
                              f"{where}{hint}")
    return found


def gymnasium_id_spec(name: str) -> EnvSpec:
    """The registry's `EnvSpec` of a Gymnasium id (not stored in ENV_REGISTRY)."""
    found = registered_spec(name)
    entry = found.entry_point if isinstance(found.entry_point, str) else (
        f"{found.entry_point.__module__}:{found.entry_point.__qualname__}")
    return EnvSpec(
        name=name,
        family="gymnasium",
        options_model=GymnasiumIdOptions,
        default_horizon=found.max_episode_steps,
        description=f"Gymnasium id {found.id} ({entry}).",
        factory=functools.partial(make_gymnasium_id_env, name),
        shape_of=functools.partial(probe_shape, name),
        package=entry.split(":")[0].split(".")[0],
    )


# ---- flattening and adapting --------------------------------------------------------------


def _leaves(space: spaces.Space, path: tuple[str, ...] = ()) -> list[tuple[tuple[str, ...],
                                                                             spaces.Box]]:
    """The Box leaves of an observation space in flattening order, each with its key path;
    TypeError if another kind of space is found."""
    if isinstance(space, spaces.Box):
        return [(path, space)]
    if isinstance(space, spaces.Dict):
        return [leaf for key, sub in space.spaces.items() for leaf in _leaves(sub, (*path, key))]
    where = f" at key {'.'.join(map(str, path))!r}" if path else ""
    raise TypeError(f"a {type(space).__name__} space{where}")


class FlattenObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """A Box or (nested) Dict-of-Box observation as one float32 vector (see the module doc)."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        try:
            self._leaves = _leaves(env.observation_space)
        except TypeError as err:
            env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
            raise EnvCheckError("name", f"the observation space of {env_id} cannot be "
                                        f"flattened: {err}; only Box spaces and Dict spaces of "
                                        "them are") from None
        low = np.concatenate([np.ravel(b.low).astype(np.float64) for _, b in self._leaves])
        high = np.concatenate([np.ravel(b.high).astype(np.float64) for _, b in self._leaves])
        self.observation_space = spaces.Box(
            low=np.clip(low, -FLOAT32_MAX, FLOAT32_MAX).astype(np.float32),
            high=np.clip(high, -FLOAT32_MAX, FLOAT32_MAX).astype(np.float32),
            dtype=np.float32,
        )

    def observation(self, observation: Any) -> np.ndarray:
        parts = []
        for path, _ in self._leaves:
            value = observation
            for key in path:
                value = value[key]
            parts.append(np.asarray(value, dtype=np.float32).ravel())
        return np.concatenate(parts)


class Float32Actions(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """A float32 Box action space for an env declaring another float dtype."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ActionWrapper.__init__(self, env)
        space = env.action_space
        self._dtype = space.dtype
        self.action_space = spaces.Box(low=space.low.astype(np.float32),
                                       high=space.high.astype(np.float32),
                                       shape=space.shape, dtype=np.float32)

    def action(self, action: Any) -> np.ndarray:
        return np.asarray(action, dtype=self._dtype)


class SuccessSignal(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """``info["is_success"]`` from ``info["success"]`` where the env uses that name."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if "is_success" not in info and "success" in info:
            info = {**info, "is_success": info["success"]}
        return obs, reward, terminated, truncated, info


def _check_action_space(env_id: str, space: spaces.Space) -> None:
    if not isinstance(space, spaces.Box) or not np.issubdtype(space.dtype, np.floating):
        raise EnvCheckError("name", f"{env_id} has the action space {space}; SAC needs a "
                                    "continuous (float) Box action space")
    if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        # The policy's tanh-squashed actions in [-1, 1] are rescaled to the bounds.
        raise EnvCheckError("name", f"{env_id} has an unbounded action space {space}; SAC "
                                    "needs finite action bounds")


def make_gymnasium_id_env(name: str, options: BaseModel, horizon: int | None,
                          seed: int | None) -> gym.Env:
    """`EnvSpec.factory` of ``gymnasium:<id>``: gymnasium.make, flattened and adapted."""
    found = registered_spec(name)
    env = gym.make(found.id, max_episode_steps=horizon, **options.model_dump())
    try:
        _check_action_space(found.id, env.action_space)
        env = FlattenObservation(SuccessSignal(env))
        if env.action_space.dtype != np.float32:
            env = Float32Actions(env)
        return GymnasiumEnvAdapter(env, seed=seed)
    except Exception:
        env.close()
        raise


# ---- checking the options and building once ---------------------------------------------


def check_options(name: str, options: dict[str, Any]) -> None:
    """Refuse the reserved keywords and keys the env's constructor does not take (when its
    signature has no ``**kwargs``); EnvCheckError names the key and the allowed ones."""
    for key in options:
        if key in RESERVED_OPTIONS:
            raise EnvCheckError(f"options.{key}", RESERVED_OPTIONS[key])
    found = registered_spec(name)
    named, open_ended = constructor_parameters(found)
    unknown = [k for k in options if k not in named]
    if unknown and not open_ended:
        raise not_an_option(found.id, unknown[0], named)


def not_an_option(env_id: str, key: str, named: list[str]) -> EnvCheckError:
    close = difflib.get_close_matches(key, named, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return EnvCheckError(f"options.{key}", f"not an option of {env_id}{hint}; allowed: "
                                           f"{', '.join(named) or 'none'}")


def constructor_parameters(found: gym.envs.registration.EnvSpec) -> tuple[list[str], bool]:
    """The keyword parameters of an id's entry point, and whether it also takes ``**kwargs``."""
    creator = found.entry_point
    if isinstance(creator, str):
        creator = gym.envs.registration.load_env_creator(creator)
    target = creator.__init__ if inspect.isclass(creator) else creator
    try:
        parameters = list(inspect.signature(target).parameters.values())
    except (TypeError, ValueError):  # a builtin or C extension: nothing to check
        return [], True
    if inspect.isclass(creator) and parameters and parameters[0].name == "self":
        parameters = parameters[1:]
    named = [p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
             and p.name not in RESERVED_OPTIONS]
    return named, any(p.kind == p.VAR_KEYWORD for p in parameters)


def build_once(name: str, options: dict[str, Any]) -> dict[str, int | None]:
    """Check the options, build the env as training does, read its spaces, close it: the child
    process's work. Raises EnvCheckError naming the field."""
    from .registry import get_env_spec

    spec = get_env_spec(name)
    check_options(name, options)
    try:
        env = spec.make(options)
    except EnvCheckError:
        raise
    except TypeError as err:
        key = _unexpected_keyword(err)
        if key is not None and key in options:
            # The constructor passed its **kwargs on to one that refused this key.
            named, _ = constructor_parameters(registered_spec(name))
            raise not_an_option(split_name(name)[1], key, named) from None
        raise _build_failed(name, options, err) from None
    except Exception as err:  # an env's constructor can raise anything: one line
        raise _build_failed(name, options, err) from None
    try:
        return {"obs_dim": int(np.prod(env.observation_space.shape)),
                "action_dim": int(np.prod(env.action_space.shape)),
                "horizon": getattr(env, "horizon", None)}
    finally:
        env.close()


def _unexpected_keyword(err: TypeError) -> str | None:
    found = re.search(r"unexpected keyword argument '([^']+)'", str(err))
    return found.group(1) if found else None


def _build_failed(name: str, options: dict[str, Any], err: BaseException) -> EnvCheckError:
    field = "options" if options else "name"
    with_options = " with these options" if options else ""
    limit = (f" (validation builds it under a {PROBE_MEMORY_BYTES >> 30} GiB address-space "
             "limit)" if isinstance(err, MemoryError) else "")
    return EnvCheckError(field, f"building {split_name(name)[1]}{with_options} failed: "
                                f"{_first_line(err)}{limit}")


@dataclass(frozen=True)
class _Probe:
    obs_dim: int | None = None
    action_dim: int | None = None
    error: EnvCheckError | None = None


@functools.lru_cache(maxsize=256)
def _probe(name: str, options_json: str) -> _Probe:
    request = json.dumps({"name": name, "options": json.loads(options_json)})
    # The child imports what this process can (the same sys.path: a --target folder, a
    # checkout that is not installed).
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    timeout = float(os.environ.get(PROBE_TIMEOUT_VAR) or PROBE_TIMEOUT_S)
    try:
        # The child limits its own address space (probe.main): a preexec_fn could deadlock
        # in a process with threads, such as a Tune trial's.
        proc = subprocess.run(
            [sys.executable, "-m", "lle_service.envs.probe", str(PROBE_MEMORY_BYTES)],
            input=request, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return _Probe(error=EnvCheckError("name", f"building {split_name(name)[1]} once to learn "
                                                  f"its dims took over {timeout:g} s (the limit; "
                                                  f"{PROBE_TIMEOUT_VAR} sets it)"))
    results = [line[len(RESULT_MARKER):] for line in proc.stdout.splitlines()
               if line.startswith(RESULT_MARKER)]
    if proc.returncode != 0 or not results:
        last = [line for line in proc.stderr.strip().splitlines() if line.strip()][-1:]
        why = ("it ran out of memory (limit "
               f"{PROBE_MEMORY_BYTES >> 30} GiB)" if "MemoryError" in proc.stderr
               else f"exit status {proc.returncode}" + (f": {_clip(last[0], 300)}" if last else ""))
        return _Probe(error=EnvCheckError("name", f"building {split_name(name)[1]} once to learn "
                                                  f"its dims failed ({why})"))
    result = json.loads(results[-1])
    if "error" in result:
        return _Probe(error=EnvCheckError(result["error"]["field"], result["error"]["message"]))
    return _Probe(obs_dim=result["obs_dim"], action_dim=result["action_dim"])


def probe_shape(name: str, options: BaseModel) -> tuple[int, int]:
    """(obs dim, action dim) of ``gymnasium:<id>`` with ``options``, from one build in a child
    process (cached per id and options in this process); EnvCheckError names the field."""
    result = _probe(name, json.dumps(options.model_dump(mode="json"), sort_keys=True))
    if result.error is not None:
        raise result.error
    return result.obs_dim, result.action_dim
