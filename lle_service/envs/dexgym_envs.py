"""The Dexterous Gym catch and hand-over tasks in our registry and as ``lle/`` gymnasium ids.

Two ways to get a task:

* ``gymnasium.make("lle/BlockCatchOverarm-v0")`` (after ``import lle_service.envs``, or with
  the module prefix ``"lle_service.envs:lle/BlockCatchOverarm-v0"``): the goal-conditioned
  :class:`~lle_service.envs.catch.env.CatchEnv` (dict observation, ``compute_reward``) under
  ``TimeLimit(75)``, as the original registered them. Constructor options are keyword arguments.
* ``make_env("BlockCatchOverarm-v0", options, horizon=..., seed=...)`` (family ``dexgym``): that
  same gymnasium env, flattened by
  :class:`~lle_service.envs.catch.flatten.FlattenGoalObservation` into one float32 ``Box``
  (observation + desired goal: 140 values, hand-over 116) and adapted like the gymnasium smoke
  envs (constructor seed, ``horizon`` property). This is what SAC trains on.

Neither path imports ``mujoco`` until an env is made.
"""

from __future__ import annotations

from typing import Literal

import gymnasium as gym
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat

from .catch.flatten import FlattenGoalObservation
from .catch.tasks import MAX_EPISODE_STEPS, SCENES, TASKS, TaskId
from .gymnasium_envs import GymnasiumEnvAdapter

#: Our gymnasium namespace: ``lle/<task name>``.
GYM_NAMESPACE = "lle"
_ENTRY_POINT = "lle_service.envs.catch.env:CatchEnv"
_ACTION_DIM = {True: 52, False: 40}  # with / without base DoF
_OBS_DIM = {True: 133, False: 109}
_GOAL_DIM = 7


class DexGymOptions(BaseModel):
    """Options of a Dexterous Gym task (the original's constructor options, §C1).

    The reward type is part of the task name (``...Sparse-v0``) and the goal boxes are part of
    the scene, so neither is an option here.
    """

    model_config = ConfigDict(extra="forbid")

    target_rotation: Literal["xyz", "z", "ignore"] = Field(
        default="xyz",
        description="Goal orientation: random ('xyz'), random about world z ('z'), or a "
        "constant with the rotation distance ignored ('ignore').",
    )
    distance_threshold: PositiveFloat = Field(
        default=0.01, description="Success needs the object within this distance (m) of the goal."
    )
    rotation_threshold: PositiveFloat = Field(
        default=0.1, description="Success needs the rotation distance below this (rad)."
    )
    dist_multiplier: PositiveFloat | None = Field(
        default=None,
        description="Weight m of the position distance in the dense reward "
        "exp(-c (m d_pos + d_rot)); null = the task's (catch 50, hand-over 20).",
    )


def gym_id(task_name: str) -> str:
    """The gymnasium id of a task, e.g. ``lle/BlockCatchOverarm-v0``."""
    return f"{GYM_NAMESPACE}/{task_name}"


def declared_dims(task: TaskId) -> tuple[int, int]:
    """(flattened obs dim, action dim) of a task: (140, 52) catch, (116, 40) hand-over."""
    base_dof = SCENES[task.scene].base_dof
    return _OBS_DIM[base_dof] + _GOAL_DIM, _ACTION_DIM[base_dof]


def describe_task(task: TaskId) -> str:
    """One line for listings."""
    obs_dim, action_dim = declared_dims(task)
    scene = {
        "underarm": "underarm catch (palms up)",
        "underarm_hard": "underarm catch, hands 0.6 m further apart",
        "overarm": "overarm catch (hands upright)",
        "handover": "hand-over (fixed hands)",
    }[task.scene]
    return (
        f"Shadow Hands, {task.object_kind}, {scene}, {task.reward_type} reward; "
        f"{obs_dim}-d obs (observation {obs_dim - _GOAL_DIM} + goal {_GOAL_DIM}), "
        f"{action_dim}-d action."
    )


def register_gymnasium_ids() -> None:
    """Register every task as ``lle/<name>`` with gymnasium (idempotent, entry points only)."""
    for task in TASKS:
        env_id = gym_id(task.name)
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point=_ENTRY_POINT,
            max_episode_steps=MAX_EPISODE_STEPS,
            kwargs={
                "scene": task.scene,
                "object_kind": task.object_kind,
                "reward_type": task.reward_type,
            },
        )


def make_dexgym_env(
    task_name: str, options: BaseModel, horizon: int | None, seed: int | None
) -> gym.Env:
    """`EnvSpec.factory` of task ``task_name``: the flattened gymnasium env (see module doc)."""
    kwargs = options.model_dump(exclude_none=True)
    env = gym.make(gym_id(task_name), max_episode_steps=horizon, **kwargs)
    return GymnasiumEnvAdapter(FlattenGoalObservation(env), seed=seed)
