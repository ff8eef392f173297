"""Robosuite 1.5.2 manipulation tasks as proper ``gymnasium.Env`` s (docs/design.md §6).

Settings: Panda, ``BASIC`` composite controller (``load_composite_controller_config``),
``use_camera_obs=False``, ``has_renderer=False``, ``has_offscreen_renderer=False``,
``use_object_obs=True``, ``reward_shaping=True``, ``control_freq=20``, horizon 1000 by default.

Measured dims (Lift, Panda BASIC, default ``obs_keys``):

* observation: **60** float32 = ``object-state`` (10: ``cube_pos`` 3, ``cube_quat`` 4,
  ``gripper_to_cube_pos`` 3) followed by ``robot0_proprio-state`` (50: joint pos/cos/sin/vel/acc
  7 each, eef pos 3, eef quat 4, eef site quat 4, gripper qpos 2, gripper qvel 2);
* action: **7** in [-1, 1] (OSC_POSE arm 6 + gripper 1).

What :class:`RobosuiteGymEnv` fixes relative to robosuite's own ``GymWrapper``:

* it subclasses ``gymnasium.Env`` directly (``GymWrapper.unwrapped`` is the robosuite env, which
  fails gymnasium's ``env.spec`` handling inside RLlib);
* the horizon is ``truncated``, never ``terminated``: robosuite runs with ``ignore_done=True`` and
  this class counts steps itself (robosuite's ``done`` is then only a genuine task termination,
  which none of the registered tasks has);
* seeding really reseeds the task. In 1.5.2 every random draw of a task (the placement
  initializer's object positions, the robot's initial joint noise, the randomised object sizes,
  ``single_object_mode`` choices) comes from one ``np.random.Generator``, ``env.rng``, created
  from the constructor's ``seed`` and shared *by reference* with the placement sampler and the
  objects. ``GymWrapper.reset(seed=...)`` only calls ``np.random.seed`` (the legacy global RNG,
  which nothing there uses), so it does not reseed anything. Here ``reset(seed=s)`` resets that
  shared generator's state in place to ``np.random.default_rng(s)``, so every holder sees it;
* observations are float32, inside a declared float32 ``Box`` (bounds +-float32 max: finite
  values, as check_env recommends); actions are a float32 ``Box``;
* ``info["is_success"]`` (bool) on every step, from the task's ``_check_success()``;
* robosuite is imported lazily and quietly (its ``robosuite_logs`` logger is filtered to errors
  before import, which also hides the import-time "No private macro file found!" warnings and
  the per-construction controller messages), and the ``MUJOCO_GL`` it sets at import time is
  restored, so gymnasium's MuJoCo envs made afterwards see the process's original setting.

With ``hard_reset=False`` (the default here, ~2 ms per reset instead of ~200 ms) the model is
built once, so per-construction randomness (Lift's cube size) is drawn once per env instance
from the constructor seed; ``reset(seed=s)`` then reproduces everything else. Two instances
built with the same seed give identical episodes for identical reset seeds.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec as GymEnvSpec
from pydantic import BaseModel, ConfigDict, Field

FLOAT32_MAX = float(np.finfo(np.float32).max)
#: robosuite's own default horizon.
ROBOSUITE_DEFAULT_HORIZON = 1000
_ROBOSUITE_LOGGER_NAME = "robosuite_logs"  # robosuite.utils.log_utils.DefaultLogger's name


class RobosuiteOptions(BaseModel):
    """Options of a robosuite task (docs/design.md §6 defaults)."""

    model_config = ConfigDict(extra="forbid")

    robot: str = Field(default="Panda", description="robosuite robot name.")
    controller: str = Field(
        default="BASIC",
        description="robosuite composite controller, loaded with "
        "load_composite_controller_config(controller=..., robot=robot).",
    )
    obs_keys: list[str] = Field(
        default_factory=lambda: ["object-state", "robot0_proprio-state"],
        min_length=1,
        description="robosuite observation keys, flattened and concatenated in this order.",
    )
    reward_shaping: bool = Field(default=True, description="Dense shaped reward (else sparse).")
    control_freq: int = Field(default=20, gt=0, description="Policy steps per simulated second.")
    hard_reset: bool = Field(
        default=False,
        description="Rebuild the MuJoCo model on every reset (robosuite's default; ~0.2 s per "
        "reset, redraws per-model randomness such as Lift's cube size each episode). False "
        "keeps one model per env instance and resets in ~2 ms.",
    )


class _DropBelowError(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.ERROR


def import_robosuite():
    """Import robosuite quietly and without leaking its ``MUJOCO_GL`` change; return the module."""
    logger = logging.getLogger(_ROBOSUITE_LOGGER_NAME)
    if not any(isinstance(f, _DropBelowError) for f in logger.filters):
        logger.addFilter(_DropBelowError())
    if "robosuite" in sys.modules and hasattr(sys.modules["robosuite"], "make"):
        return sys.modules["robosuite"]
    saved_gl = os.environ.get("MUJOCO_GL")
    try:
        import robosuite
        from robosuite.utils.log_utils import ROBOSUITE_DEFAULT_LOGGER
    finally:
        if saved_gl is None:
            os.environ.pop("MUJOCO_GL", None)
        else:
            os.environ["MUJOCO_GL"] = saved_gl
    ROBOSUITE_DEFAULT_LOGGER.setLevel(logging.ERROR)
    return robosuite


class RobosuiteGymEnv(gym.Env):
    """A robosuite task as a ``gymnasium.Env`` (see the module docstring for the contract)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str,
        options: RobosuiteOptions | dict[str, Any] | None = None,
        *,
        horizon: int | None = None,
        seed: int | None = None,
        task_kwargs: dict[str, Any] | None = None,
    ):
        if not isinstance(options, RobosuiteOptions):
            options = RobosuiteOptions.model_validate(options or {})
        self.task = task
        self.options = options
        self.horizon = ROBOSUITE_DEFAULT_HORIZON if horizon is None else int(horizon)
        self._closed = False

        suite = import_robosuite()
        from robosuite.controllers import load_composite_controller_config

        controller_config = load_composite_controller_config(
            controller=options.controller, robot=options.robot
        )
        self._env = suite.make(
            task,
            robots=options.robot,
            controller_configs=controller_config,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=options.reward_shaping,
            control_freq=options.control_freq,
            horizon=self.horizon,
            ignore_done=True,  # this class owns the horizon (-> truncated)
            hard_reset=options.hard_reset,
            seed=seed,
            **(task_kwargs or {}),
        )
        obs_dict = self._env.reset()
        missing = [k for k in options.obs_keys if k not in obs_dict]
        if missing:
            self._env.close()
            raise ValueError(
                f"unknown robosuite observation key(s) {missing} for {task!r}; "
                f"available: {sorted(obs_dict)}"
            )
        self.obs_keys = list(options.obs_keys)
        dim = sum(int(np.asarray(obs_dict[k]).size) for k in self.obs_keys)
        self.observation_space = spaces.Box(
            low=-FLOAT32_MAX, high=FLOAT32_MAX, shape=(dim,), dtype=np.float32
        )
        low, high = self._env.action_spec
        self.action_space = spaces.Box(
            low=np.asarray(low, dtype=np.float32),
            high=np.asarray(high, dtype=np.float32),
            dtype=np.float32,
        )
        self._pending_seed = seed
        if seed is not None:
            self.action_space.seed(seed)
            self.observation_space.seed(seed)
        self._elapsed_steps = 0
        self._needs_reset = True
        # A spec lets gymnasium (check_env, gym.make(env.spec)) rebuild this exact env and check
        # its seeded determinism; RLlib's gym.make replaces it with its own.
        self.spec = GymEnvSpec(
            id=f"lle_service/{task}",
            entry_point=f"{__name__}:{type(self).__name__}",
            nondeterministic=False,
            kwargs={
                "task": task,
                "options": options.model_dump(),
                "horizon": self.horizon,
                "seed": seed,
                "task_kwargs": dict(task_kwargs) if task_kwargs else None,
            },
        )

    @property
    def raw_env(self):
        """The underlying robosuite environment."""
        return self._env

    def _flatten(self, obs_dict) -> np.ndarray:
        return np.concatenate(
            [np.asarray(obs_dict[k], dtype=np.float32).ravel() for k in self.obs_keys]
        )

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        super().reset(seed=seed)
        if seed is not None:
            # Reseed robosuite's one task RNG *in place*: the placement sampler and the objects
            # hold references to this very Generator, so replacing env.rng would not reach them.
            self._env.rng.bit_generator.state = np.random.default_rng(seed).bit_generator.state
        obs_dict = self._env.reset()
        self._elapsed_steps = 0
        self._needs_reset = False
        return self._flatten(obs_dict), {}

    def step(self, action):
        if self._needs_reset:
            raise gym.error.ResetNeeded("call reset() before step()")
        obs_dict, reward, done, info = self._env.step(np.asarray(action, dtype=np.float64))
        self._elapsed_steps += 1
        info = dict(info)
        info["is_success"] = bool(self._env._check_success())
        # With ignore_done=True robosuite's `done` is only a genuine task termination.
        terminated = bool(done)
        truncated = self._elapsed_steps >= self.horizon
        return self._flatten(obs_dict), float(reward), terminated, truncated, info

    def close(self):
        if not self._closed:
            self._closed = True
            self._env.close()

    def __repr__(self) -> str:
        return f"<RobosuiteGymEnv {self.task} robot={self.options.robot} horizon={self.horizon}>"


def make_robosuite_env(
    task: str,
    task_kwargs: dict[str, Any] | None,
    options: BaseModel,
    horizon: int | None,
    seed: int | None,
) -> gym.Env:
    """`EnvSpec.factory` of robosuite task ``task`` (bind ``task``, ``task_kwargs`` with partial)."""
    return RobosuiteGymEnv(task, options, horizon=horizon, seed=seed, task_kwargs=task_kwargs)
