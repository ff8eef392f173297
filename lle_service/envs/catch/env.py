"""`CatchEnv`: the Dexterous Gym two-hand catch and hand-over tasks on the ``mujoco`` bindings.

A goal-conditioned ``gymnasium.Env`` (the gymnasium-robotics ``GoalEnv`` interface: dict
observation ``observation`` / ``achieved_goal`` / ``desired_goal``, batched
``compute_reward(achieved_goal, desired_goal, info)``, ``compute_terminated`` /
``compute_truncated``) that re-creates the tasks of the catch task specification in
``docs/environments.md`` (the §C numbers below are its subsections), which also says what
differs from the original. It subclasses ``gymnasium.Env`` rather than gymnasium-robotics'
``GoalEnv`` because importing ``gymnasium_robotics`` registers its whole suite and prints to
stderr.

The env never terminates and has no time limit of its own: the gymnasium ids add
``TimeLimit(75)`` and the registry adds the requested horizon, both as ``truncated``. It is
headless: no renderer, no OpenGL context, ``render_modes`` is empty.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from .scene import HAND_PREFIXES, base_joint_name, build_scene
from .tasks import (
    BASE_DOFS,
    HAND_JOINTS,
    N_SUBSTEPS,
    OBJECTS,
    OVERARM_QPOS,
    SCENES,
    SETTLE_STEPS,
    TIMESTEP,
)

FLOAT32_MAX = float(np.finfo(np.float32).max)
REWARD_TYPES = ("dense", "sparse")
TARGET_ROTATIONS = ("xyz", "z", "ignore")
#: The constant goal orientation of ``target_rotation="ignore"`` (rotation distance is then 0).
IGNORED_ROTATION_GOAL = np.array([0.5, 0.5, 0.5, 0.5])
#: Resets are repeated when the simulator reports a divergence; this many tries, then an error.
MAX_RESET_ATTEMPTS = 10
_DIVERGENCE_WARNINGS = (
    mujoco.mjtWarning.mjWARN_BADQACC,
    mujoco.mjtWarning.mjWARN_BADQPOS,
    mujoco.mjtWarning.mjWARN_BADQVEL,
)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions, batched over leading axes."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def goal_distance(
    achieved_goal: np.ndarray, desired_goal: np.ndarray, *, ignore_rotation: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Position and rotation distances between 7-d goals (position, quaternion), batched (§C9).

    ``d_pos`` is the Euclidean distance of the positions. ``d_rot = 2 arccos(clip(w, -1, 1))``
    with ``w`` the scalar part of ``a_q * conj(b_q)``, i.e. the dot product of the two
    quaternions. There is deliberately no ``|w|``: as in the original, an achieved quaternion of
    the opposite sign is 2*pi - angle away although it is the same orientation. With
    ``ignore_rotation`` it is 0.
    """
    a = np.asarray(achieved_goal, dtype=np.float64)
    b = np.asarray(desired_goal, dtype=np.float64)
    d_pos = np.linalg.norm(a[..., :3] - b[..., :3], axis=-1)
    if ignore_rotation:
        return d_pos, np.zeros_like(d_pos)
    w = np.sum(a[..., 3:7] * b[..., 3:7], axis=-1)
    return d_pos, 2.0 * np.arccos(np.clip(w, -1.0, 1.0))


def random_rotation(rng: np.random.Generator, axis: np.ndarray | None = None) -> np.ndarray:
    """The original's random rotation (§C7, §C8.1): angle ~ U[-pi, pi], axis ~ U[-1, 1]^3.

    Not uniform over SO(3) (the axis is drawn in a cube); ``w >= 0`` always. A given ``axis``
    (e.g. (0, 0, 1) for ``target_rotation="z"``) replaces the random one.
    """
    angle = rng.uniform(-np.pi, np.pi)
    if axis is None:
        axis = rng.uniform(-1.0, 1.0, size=3)
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    quat = np.concatenate([[np.cos(angle / 2.0)], np.sin(angle / 2.0) * axis])
    return quat / np.linalg.norm(quat)


def _unbounded_box(dim: int) -> spaces.Box:
    """A float32 Box with bounds +-float32 max: any finite value is inside (check_env warns
    about infinite bounds, and a non-finite observation is then outside the space)."""
    return spaces.Box(-FLOAT32_MAX, FLOAT32_MAX, shape=(dim,), dtype=np.float32)


class CatchEnv(gym.Env):
    """A two-hand Shadow Hand task: catch (Block/Egg/Pen x Underarm/UnderarmHard/Overarm) or
    hand-over.

    Args:
        scene: ``underarm``, ``underarm_hard``, ``overarm`` or ``handover``.
        object_kind: ``block``, ``egg`` or ``pen``.
        reward_type: ``dense`` (exp(-c * (m * d_pos + d_rot))) or ``sparse`` (success - 1).
        target_rotation: ``xyz`` (random goal orientation), ``z`` (random about world z) or
            ``ignore`` (constant goal orientation, rotation distance 0).
        distance_threshold: success needs ``d_pos`` below this (m).
        rotation_threshold: success needs ``d_rot`` below this (rad).
        dist_multiplier: m in the dense reward; None takes the scene's (catch 50, hand-over 20).

    Spaces: ``action`` Box(-1, 1, (52,)) (hand-over (40,)); ``observation`` (133,) (hand-over
    (109,)), ``achieved_goal`` and ``desired_goal`` (7,), all float32. ``info["is_success"]``
    is 1.0 or 0.0 on every step.
    """

    metadata = {"render_modes": [], "render_fps": int(round(1.0 / (TIMESTEP * N_SUBSTEPS)))}

    def __init__(
        self,
        scene: str,
        object_kind: str,
        reward_type: str = "dense",
        target_rotation: str = "xyz",
        distance_threshold: float = 0.01,
        rotation_threshold: float = 0.1,
        dist_multiplier: float | None = None,
    ):
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}; known: {', '.join(SCENES)}")
        if object_kind not in OBJECTS:
            raise ValueError(f"unknown object {object_kind!r}; known: {', '.join(OBJECTS)}")
        if reward_type not in REWARD_TYPES:
            raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")
        if target_rotation not in TARGET_ROTATIONS:
            raise ValueError(
                f"target_rotation must be one of {TARGET_ROTATIONS}, got {target_rotation!r}"
            )
        self.layout = SCENES[scene]
        self.object = OBJECTS[object_kind]
        self.reward_type = reward_type
        self.target_rotation = target_rotation
        self.distance_threshold = float(distance_threshold)
        self.rotation_threshold = float(rotation_threshold)
        self.dist_multiplier = float(
            self.layout.dist_multiplier if dist_multiplier is None else dist_multiplier
        )

        self.model = build_scene(self.layout, self.object)
        self.data = mujoco.MjData(self.model)
        self.dt = TIMESTEP * N_SUBSTEPS

        # Per hand: base joints (if any) then the 24 hand joints, selected by attach prefix.
        #: Joint names per hand prefix, in qpos and observation order.
        self.hand_joint_names: dict[str, list[str]] = {
            prefix: (
                [base_joint_name(prefix, d.name) for d in BASE_DOFS]
                if self.layout.base_dof
                else []
            )
            + [f"{prefix}robot0:{j}" for j in HAND_JOINTS]
            for prefix in HAND_PREFIXES
        }
        self._hand_qpos = {
            p: np.array([self.model.joint(n).qposadr[0] for n in names])
            for p, names in self.hand_joint_names.items()
        }
        self._hand_qvel = {
            p: np.array([self.model.joint(n).dofadr[0] for n in names])
            for p, names in self.hand_joint_names.items()
        }
        obj_joint = self.model.joint("object:joint")
        self._obj_qpos = slice(int(obj_joint.qposadr[0]), int(obj_joint.qposadr[0]) + 7)
        self._obj_qvel = slice(int(obj_joint.dofadr[0]), int(obj_joint.dofadr[0]) + 6)
        self._target_mocap = int(self.model.body("target").mocapid[0])
        self._goal_boxes = np.array([self.layout.goal_box_1, self.layout.goal_box_2])

        lo, hi = self.model.actuator_ctrlrange.T.copy()
        self._ctrl_low, self._ctrl_high = lo, hi
        self._ctrl_centre = (lo + hi) / 2.0
        self._ctrl_half = (hi - lo) / 2.0

        # qpos and qvel of both hands, then the object's qpos (7) and qvel (6).
        n_obs = 2 * 2 * len(self.hand_joint_names["A_"]) + 13
        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.model.nu,), dtype=np.float32)
        self.observation_space = spaces.Dict(
            {
                "observation": _unbounded_box(n_obs),
                "achieved_goal": _unbounded_box(7),
                "desired_goal": _unbounded_box(7),
            }
        )
        self.goal: np.ndarray | None = None

    # ------------------------------------------------------------------ GoalEnv interface

    def compute_reward(
        self,
        achieved_goal: np.ndarray,
        desired_goal: np.ndarray,
        info: Mapping[str, Any] | None = None,
    ) -> np.ndarray:
        """The reward of §C9 for (batches of) 7-d goals; what ``step`` returns (HER-safe).

        Dense: ``exp(-c * (m * d_pos + d_rot))`` (c = 0.2, m = 50 for catch tasks; c = 1,
        m = 20 for hand-over), in (0, 1]. Sparse: ``success - 1``, in {-1, 0}.
        """
        del info  # the reward depends on the goals only
        if self.reward_type == "sparse":
            return self.compute_success(achieved_goal, desired_goal) - 1.0
        d_pos, d_rot = self._distances(achieved_goal, desired_goal)
        return np.exp(-self.layout.reward_scale * (self.dist_multiplier * d_pos + d_rot))

    def compute_success(self, achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
        """1.0 where ``d_pos < distance_threshold`` and ``d_rot < rotation_threshold``, else 0.0."""
        d_pos, d_rot = self._distances(achieved_goal, desired_goal)
        return ((d_pos < self.distance_threshold) & (d_rot < self.rotation_threshold)).astype(
            np.float64
        )

    def compute_terminated(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Mapping[str, Any]
    ) -> bool:
        """Never: the object may be dropped, the episode still runs to its time limit."""
        del achieved_goal, desired_goal, info
        return False

    def compute_truncated(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Mapping[str, Any]
    ) -> bool:
        """Never here: the time limit is a ``TimeLimit`` wrapper's (75 steps by default)."""
        del achieved_goal, desired_goal, info
        return False

    # ------------------------------------------------------------------ gymnasium API

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Reset the simulation (§C8), then sample the goal (§C7); returns ``(obs, {})``."""
        del options  # the tasks take no reset options
        super().reset(seed=seed)
        for _ in range(MAX_RESET_ATTEMPTS):
            if self._reset_simulation():
                break
        else:
            raise RuntimeError(
                f"the simulation diverged in {MAX_RESET_ATTEMPTS} consecutive resets"
            )
        self.goal = self.sample_goal()
        self.data.mocap_pos[self._target_mocap] = self.goal[:3]
        self.data.mocap_quat[self._target_mocap] = self.goal[3:]
        mujoco.mj_kinematics(self.model, self.data)  # place the marker (cosmetic)
        return self._get_obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Absolute control of every actuator for 20 substeps (§C6.1, §C10)."""
        if self.goal is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        self._apply_action(action)
        mujoco.mj_step(self.model, self.data, nstep=N_SUBSTEPS)
        obs = self._get_obs()
        # Reward and success from the float64 state, as the original; compute_reward on the
        # float32 observed goals agrees to float32 precision.
        achieved = self.data.qpos[self._obj_qpos].copy()
        info = {"is_success": float(self.compute_success(achieved, self.goal))}
        reward = float(self.compute_reward(achieved, self.goal, info))
        return obs, reward, False, False, info

    # ------------------------------------------------------------------ internals

    def _distances(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return goal_distance(
            achieved_goal, desired_goal, ignore_rotation=self.target_rotation == "ignore"
        )

    def _apply_action(self, action: np.ndarray) -> None:
        """ctrl_i = centre_i + a_i * half-range_i, a clipped to [-1, 1] and ctrl to its range."""
        action = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        self.data.ctrl[:] = np.clip(
            self._ctrl_centre + action * self._ctrl_half, self._ctrl_low, self._ctrl_high
        )

    def _reset_simulation(self) -> bool:
        """One reset attempt; False if the simulator reported a divergence (§C8.1 step 4)."""
        mujoco.mj_resetData(self.model, self.data)  # time 0, qpos0, qvel 0, act 0, warnings 0
        obj = self.object
        if self.layout.settle:
            for idx in self._hand_qpos.values():
                self.data.qpos[idx] = 0.0
            quat = np.array(obj.quat)
            if obj.randomise_rotation:
                # The offset is applied on the right, i.e. in the object's frame.
                quat = quat_mul(quat, random_rotation(self.np_random))
            self.data.qpos[self._obj_qpos] = np.concatenate(
                [self.layout.object_pos, quat / np.linalg.norm(quat)]
            )
            mujoco.mj_forward(self.model, self.data)
            self._apply_action(np.zeros(self.model.nu))
            mujoco.mj_step(self.model, self.data, nstep=SETTLE_STEPS * N_SUBSTEPS)
        else:
            for prefix, values in OVERARM_QPOS.items():
                self.data.qpos[self._hand_qpos[prefix]] = values
            self.data.qpos[self._obj_qpos] = np.concatenate(
                [self.layout.object_pos, obj.overarm_quat]
            )
            mujoco.mj_forward(self.model, self.data)
        return not any(self.data.warning[w].number for w in _DIVERGENCE_WARNINGS)

    def sample_goal(self) -> np.ndarray:
        """A goal for the object's current position (§C7), drawn from ``self.np_random``.

        The position is uniform in the goal box whose centre is farther from the object (ties:
        box 2); the orientation follows ``target_rotation``. ``reset`` calls this after settling.
        """
        position = self.data.qpos[self._obj_qpos][:3]
        centre_1, centre_2 = self._goal_boxes.mean(axis=2)
        box = self._goal_boxes[
            0 if np.linalg.norm(position - centre_1) > np.linalg.norm(position - centre_2) else 1
        ]
        goal_pos = self.np_random.uniform(box[:, 0], box[:, 1])
        if self.target_rotation == "xyz":
            goal_quat = random_rotation(self.np_random)
        elif self.target_rotation == "z":
            goal_quat = random_rotation(self.np_random, axis=np.array([0.0, 0.0, 1.0]))
        else:
            goal_quat = IGNORED_ROTATION_GOAL.copy()
        return np.concatenate([goal_pos, goal_quat])

    def _get_obs(self) -> dict[str, np.ndarray]:
        """§C6.2: hand A qpos, qvel, hand B qpos, qvel, object qpos (7), qvel (6)."""
        qpos, qvel = self.data.qpos, self.data.qvel
        parts = []
        for prefix in HAND_PREFIXES:
            parts += [qpos[self._hand_qpos[prefix]], qvel[self._hand_qvel[prefix]]]
        achieved = qpos[self._obj_qpos]
        parts += [achieved, qvel[self._obj_qvel]]
        return {
            "observation": np.concatenate(parts).astype(np.float32),
            "achieved_goal": achieved.astype(np.float32),
            "desired_goal": self.goal.astype(np.float32),
        }
