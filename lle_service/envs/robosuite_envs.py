"""Robosuite 1.5.2 manipulation tasks as proper ``gymnasium.Env`` s (docs/design.md §6).

Every task robosuite ships: the single-arm ones (one robot, ``RobosuiteOptions``) and the
two-arm ones (``TwoArm...``: two robots or one bimanual robot, ``TwoArmRobosuiteOptions``).
Settings: Panda (two-arm: two Pandas, opposed), ``BASIC`` composite controller
(``load_composite_controller_config``; a part controller's name, robosuite 1.4's way of
naming one, is ``BASIC`` with that controller on every arm),
``use_camera_obs=False``, ``has_renderer=False``, ``has_offscreen_renderer=False``,
``use_object_obs=True``, ``reward_shaping=True``, ``control_freq=20``, horizon 1000 by default.
The robot and controller names are checked against the measured table
``robosuite_dims.json`` (``benchmarks/robosuite_dims.py`` writes it), which also gives every
task's dims without building it (:func:`declared_dims`).

Measured dims (Lift, Panda BASIC, default ``obs_keys``):

* observation: **60** float32 = ``object-state`` (10: ``cube_pos`` 3, ``cube_quat`` 4,
  ``gripper_to_cube_pos`` 3) followed by ``robot0_proprio-state`` (50: joint pos/cos/sin/vel/acc
  7 each, eef pos 3, eef quat 4, eef site quat 4, gripper qpos 2, gripper qvel 2);
* action: **7** in [-1, 1] (OSC_POSE arm 6 + gripper 1).

What :class:`RobosuiteGymEnv` fixes relative to robosuite's own ``GymWrapper``:

* it subclasses ``gymnasium.Env`` directly (``GymWrapper.unwrapped`` is the robosuite env, which
  fails gymnasium's ``env.spec`` handling inside RLlib);
* the horizon is ``truncated``, never ``terminated``: robosuite runs with ``ignore_done=True`` and
  this class counts steps itself (robosuite's ``done`` is then only a genuine task termination:
  ``Wipe``'s, on a collision, a joint limit or all markers wiped, is ``terminated``; no other
  task has one);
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

import copy
import functools
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec as GymEnvSpec
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

FLOAT32_MAX = float(np.finfo(np.float32).max)
#: robosuite's own default horizon (every task's).
ROBOSUITE_DEFAULT_HORIZON = 1000
_ROBOSUITE_LOGGER_NAME = "robosuite_logs"  # robosuite.utils.log_utils.DefaultLogger's name
#: The measured table: robots, controllers, per-task object-state sizes.
DIMS_TABLE_PATH = Path(__file__).with_name("robosuite_dims.json")
#: The two-arm tasks robosuite 1.5.2 ships (subclasses of its TwoArmEnv).
TWO_ARM_TASKS = ("TwoArmHandover", "TwoArmLift", "TwoArmPegInHole", "TwoArmTransport")
#: Tasks robosuite implements no shaped reward for: always sparse. (TwoArmTransport would
#: print a warning to stdout on its first reward and switch to sparse itself.)
SPARSE_ONLY_TASKS = ("ToolHang", "TwoArmTransport")


@functools.lru_cache(maxsize=None)
def dims_table() -> dict[str, Any]:
    """``robosuite_dims.json`` (robots, controllers, tasks), read once a process."""
    return json.loads(DIMS_TABLE_PATH.read_text())


def _one_of(kind: str, value: str, allowed: list[str]) -> str:
    if value not in allowed:
        raise ValueError(f"unknown robosuite {kind} {value!r}; allowed: {', '.join(allowed)}")
    return value


class _ControllerOptions(BaseModel):
    """The controller choice, shared by single- and two-arm tasks."""

    model_config = ConfigDict(extra="forbid")

    @field_validator("controller", check_fields=False)
    @classmethod
    def _known_controller(cls, controller: str) -> str:
        table = dims_table()
        return _one_of("controller", controller, [*table["controllers"],
                                                  *table["arm_controllers"]])


_CONTROLLER_DOC = ("robosuite controller: a composite controller, loaded with "
                   "load_composite_controller_config(controller=..., robot=...): BASIC (each "
                   "arm's OSC_POSE + gripper, every other body part its default), "
                   "HYBRID_MOBILE_BASE or WHOLE_BODY_IK; or an arm part controller (robosuite "
                   "1.4's names): BASIC with robosuite's default config of it on every arm, "
                   "JOINT_POSITION, JOINT_TORQUE, OSC_POSITION, OSC_POSE or IK_POSE "
                   "(JOINT_VELOCITY fails to build in robosuite 1.5.2). The names are "
                   "robosuite_dims.json's.")


class RobosuiteOptions(_ControllerOptions):
    """Options of a single-arm robosuite task (docs/design.md §6 defaults)."""

    robot: str = Field(
        default="Panda",
        description="robosuite robot name: any robot robosuite 1.5.2 can instantiate "
        "(robosuite.robots.ROBOT_CLASS_MAPPING, listed in robosuite_dims.json): Panda, Sawyer, "
        "IIWA, Jaco, Kinova3, UR5e, XArm7, PandaDexRH, PandaDexLH, SpotWithArm, "
        "SpotWithArmFloating, PandaOmron; bimanual ones (Baxter, Tiago, GR1, ...) too.",
    )
    controller: str = Field(default="BASIC", description=_CONTROLLER_DOC)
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

    @field_validator("robot")
    @classmethod
    def _known_robot(cls, robot: str) -> str:
        return _one_of("robot", robot, sorted(dims_table()["robots"]))

    @property
    def robots(self) -> list[str]:
        return [self.robot]


class TwoArmRobosuiteOptions(_ControllerOptions):
    """Options of a two-arm robosuite task: two robots of any kind, or one bimanual robot."""

    robots: list[str] = Field(
        default_factory=lambda: ["Panda", "Panda"], min_length=1, max_length=2,
        description="Two robot names (any of `robot`'s), or one bimanual robot (Baxter, Tiago, "
        "GR1, GR1FixedLowerBody, GR1FloatingBody, GR1ArmsOnly).",
    )
    env_configuration: Literal["opposed", "parallel", "single-robot"] | None = Field(
        default=None, validate_default=True,
        description="How robosuite places the robots: 'opposed' (facing each other across the "
        "table) or 'parallel' (side by side) for two robots, 'single-robot' for one bimanual "
        "robot; null = 'opposed' for two robots, 'single-robot' for one.",
    )
    controller: str = Field(default="BASIC", description=_CONTROLLER_DOC)
    obs_keys: list[str] | None = Field(
        default=None, min_length=1, validate_default=True,
        description="robosuite observation keys, flattened and concatenated in this order; "
        "null = object-state, then robot0_proprio-state (and robot1_proprio-state with two "
        "robots).",
    )
    reward_shaping: bool = Field(default=True, description="Dense shaped reward (else sparse).")
    control_freq: int = Field(default=20, gt=0, description="Policy steps per simulated second.")
    hard_reset: bool = Field(
        default=False,
        description="Rebuild the MuJoCo model on every reset (see the single-arm tasks').",
    )

    @field_validator("robots")
    @classmethod
    def _known_robots(cls, robots: list[str]) -> list[str]:
        allowed = sorted(dims_table()["robots"])
        robots = [_one_of("robot", robot, allowed) for robot in robots]
        # robosuite's own rule (TwoArmEnv._check_robot_configuration), checked here so that a
        # wrong combination is one line at validation, not an error inside a trial.
        arms = dims_table()["robots"][robots[0]]["arms"]
        if len(robots) == 1 and arms != "bimanual":
            raise ValueError(f"one robot must be bimanual, {robots[0]} is {arms}-arm; give two "
                             f"robots or one of {', '.join(bimanual_robots())}")
        return robots

    @field_validator("env_configuration", mode="after")
    @classmethod
    def _fits_the_robots(cls, configuration: str | None, info: ValidationInfo) -> str | None:
        robots = info.data.get("robots")
        if robots is None:
            return configuration  # the robots are invalid: reported there
        if len(robots) == 1:
            if configuration not in (None, "single-robot"):
                raise ValueError(f"{configuration!r} needs two robots; allowed with one "
                                 "bimanual robot: single-robot")
            return "single-robot"
        if configuration == "single-robot":
            raise ValueError("'single-robot' needs one bimanual robot; allowed with two "
                             "robots: opposed, parallel")
        return configuration or "opposed"

    @field_validator("obs_keys", mode="after")
    @classmethod
    def _default_keys(cls, obs_keys: list[str] | None, info: ValidationInfo) -> list[str] | None:
        robots = info.data.get("robots")
        return default_obs_keys(len(robots)) if obs_keys is None and robots else obs_keys


def bimanual_robots() -> list[str]:
    """The robots of the table with two arms."""
    return sorted(r for r, row in dims_table()["robots"].items() if row["arms"] == "bimanual")


def default_obs_keys(n_robots: int) -> list[str]:
    """object-state, then each robot's proprio-state."""
    return ["object-state", *(f"robot{i}_proprio-state" for i in range(n_robots))]


def options_model_for(task: str) -> type[BaseModel]:
    """The options model of robosuite task ``task``."""
    return TwoArmRobosuiteOptions if task in TWO_ARM_TASKS else RobosuiteOptions


def declared_dims(task: str, options: BaseModel) -> tuple[int, int] | None:
    """(obs dim, action dim) of ``task`` with ``options``, from the measured table, without
    building it. Known for the default ``obs_keys`` (object-state + every robot's
    proprio-state) under the ``BASIC`` controller: the robots the
    table measured on this task, and any other robots of a task whose dims compose (its
    object-state for the robots' arm layout + their proprio-states; their actions); else None
    (the env is built to measure it)."""
    if options.controller != "BASIC":
        return None
    robots = list(options.robots)
    if options.obs_keys != default_obs_keys(len(robots)):
        return None
    table = dims_table()
    task_row = table["tasks"].get(task)
    if task_row is None:
        return None
    measured = task_row["measured"].get("+".join(robots))
    if measured is not None:
        return measured[0], measured[1]
    rows = [table["robots"].get(r) for r in robots]
    if not task_row["composes"] or None in rows:
        return None
    object_state = task_row["object_state"].get("+".join(row["arms"] for row in rows))
    if object_state is None:
        return None
    return (object_state + sum(row["proprio"] for row in rows),
            sum(row["action"] for row in rows))


def controller_configs(options: BaseModel) -> list[dict[str, Any]]:
    """One composite controller config per robot of ``options``."""
    from robosuite.controllers import (
        ALL_PART_CONTROLLERS,
        load_composite_controller_config,
        load_part_controller_config,
    )

    part = options.controller in ALL_PART_CONTROLLERS  # robosuite's list, not the table's
    configs = []
    for robot in options.robots:
        config = load_composite_controller_config(
            controller="BASIC" if part else options.controller, robot=robot)
        if part:  # what robosuite's refactor_composite_controller_config does with a 1.4 config
            arm = load_part_controller_config(default_controller=options.controller)
            for side in ("right", "left"):  # load_composite_controller_config's arm keys
                if side in config["body_parts"]:
                    config["body_parts"][side] = {**copy.deepcopy(arm), "gripper": {"type": "GRIP"}}
        configs.append(config)
    return configs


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
        model = options_model_for(task)
        if not isinstance(options, model):
            options = model.model_validate(options or {})
        self.task = task
        self.options = options
        self.horizon = ROBOSUITE_DEFAULT_HORIZON if horizon is None else int(horizon)
        self._closed = False

        suite = import_robosuite()
        configs = controller_configs(options)
        if task in TWO_ARM_TASKS:
            robot_kwargs = {"robots": list(options.robots),
                            "env_configuration": options.env_configuration,
                            "controller_configs": configs}
        else:
            robot_kwargs = {"robots": options.robot, "controller_configs": configs[0]}
        self._env = suite.make(
            task,
            **robot_kwargs,
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=options.reward_shaping and task not in SPARSE_ONLY_TASKS,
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
        robots = ",".join(self.options.robots)
        return f"<RobosuiteGymEnv {self.task} robots={robots} horizon={self.horizon}>"


def make_robosuite_env(
    task: str,
    task_kwargs: dict[str, Any] | None,
    options: BaseModel,
    horizon: int | None,
    seed: int | None,
) -> gym.Env:
    """`EnvSpec.factory` of robosuite task ``task`` (bind ``task``, ``task_kwargs`` with partial)."""
    return RobosuiteGymEnv(task, options, horizon=horizon, seed=seed, task_kwargs=task_kwargs)
