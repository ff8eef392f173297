"""Gymnasium smoke environments (Pendulum-v1, InvertedPendulum-v5, HalfCheetah-v5).

They are made with ``gymnasium.make`` (so the registered ``TimeLimit`` applies, or the given
horizon replaces it) and wrapped once by :class:`GymnasiumEnvAdapter`, which

* casts observations to float32 and declares a float32 ``Box`` (InvertedPendulum and HalfCheetah
  return float64); infinite bounds become +-float32 max, so "inside the space" also means finite;
* returns rewards as Python floats (InvertedPendulum-v5 returns an int);
* applies the constructor seed: the first ``reset()`` without a seed uses it, and the action and
  observation spaces are seeded with it.

These tasks have no success notion, so no ``info["is_success"]`` is added.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit
from pydantic import BaseModel, ConfigDict

FLOAT32_MAX = float(np.finfo(np.float32).max)


class GymnasiumOptions(BaseModel):
    """Options of the gymnasium smoke environments: none (unknown keys are rejected)."""

    model_config = ConfigDict(extra="forbid")


def float32_box(space: spaces.Space) -> spaces.Box:
    """The float32 version of a ``Box`` space, with infinite bounds clipped to +-float32 max."""
    if not isinstance(space, spaces.Box):
        raise TypeError(f"only Box observation spaces are supported, got {space}")
    low = np.clip(np.asarray(space.low, dtype=np.float64), -FLOAT32_MAX, FLOAT32_MAX)
    high = np.clip(np.asarray(space.high, dtype=np.float64), -FLOAT32_MAX, FLOAT32_MAX)
    return spaces.Box(low=low.astype(np.float32), high=high.astype(np.float32), dtype=np.float32)


class GymnasiumEnvAdapter(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """float32 observations and constructor seeding for a ``gymnasium.make`` env."""

    def __init__(self, env: gym.Env, seed: int | None = None):
        gym.utils.RecordConstructorArgs.__init__(self, seed=seed)
        gym.ObservationWrapper.__init__(self, env)
        action_space = env.action_space
        if not (isinstance(action_space, spaces.Box) and action_space.dtype == np.float32):
            raise TypeError(f"expected a float32 Box action space, got {action_space}")
        self.observation_space = float32_box(env.observation_space)
        self._pending_seed = seed
        if seed is not None:
            self.action_space.seed(seed)
            self.observation_space.seed(seed)

    @property
    def horizon(self) -> int | None:
        """Steps until ``truncated=True`` (the TimeLimit in the wrapper stack), or None."""
        env = self.env
        while isinstance(env, gym.Wrapper):
            if isinstance(env, TimeLimit):
                return env._max_episode_steps
            env = env.env
        return None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            seed = self._pending_seed
        self._pending_seed = None
        return super().reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        # InvertedPendulum returns an int reward; every env here returns a float.
        return obs, float(reward), terminated, truncated, info

    def observation(self, observation: Any) -> np.ndarray:
        return np.asarray(observation, dtype=np.float32)


def make_gymnasium_env(
    env_id: str, options: BaseModel, horizon: int | None, seed: int | None
) -> gym.Env:
    """``gymnasium.make(env_id)`` (horizon overrides ``max_episode_steps``), adapted."""
    del options  # no options for these envs
    env = gym.make(env_id, max_episode_steps=horizon)
    return GymnasiumEnvAdapter(env, seed=seed)
