"""`FlattenGoalObservation`: the goal-conditioned dict observation as one float32 vector for SAC.

The flat vector is ``observation`` followed by ``desired_goal``: 133 + 7 = 140 values for the
catch tasks, 109 + 7 = 116 for hand-over. ``achieved_goal`` is left out because it is already
inside ``observation`` (the object's free-joint qpos, indices 120-126 / 96-102), so the flat
vector carries everything the dict does, once. Rewards, ``info`` and the wrapped env's
``compute_reward`` are unchanged; HER-style relabelling needs the dict env (``env.unwrapped``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: The dict keys that are concatenated, in order.
FLAT_KEYS = ("observation", "desired_goal")


class FlattenGoalObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """Concatenate ``observation`` and ``desired_goal`` of a goal-conditioned env (float32)."""

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        space = env.observation_space
        if not isinstance(space, spaces.Dict) or any(k not in space.spaces for k in FLAT_KEYS):
            raise TypeError(f"expected a Dict space with keys {FLAT_KEYS}, got {space}")
        parts = [space[k] for k in FLAT_KEYS]
        self.observation_space = spaces.Box(
            low=np.concatenate([p.low for p in parts]).astype(np.float32),
            high=np.concatenate([p.high for p in parts]).astype(np.float32),
            dtype=np.float32,
        )

    def observation(self, observation: dict[str, Any]) -> np.ndarray:
        return np.concatenate(
            [np.asarray(observation[k], dtype=np.float32) for k in FLAT_KEYS]
        )
