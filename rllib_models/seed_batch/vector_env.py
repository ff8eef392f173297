"""N seeds' training envs in one process, stepped together, each as RLlib's env runner
would step it alone.

Seed i's env is the one its unbatched run builds (the caller passes it, made with the same
constructor seed), and this loop reproduces what RLlib 2.60's ``SingleAgentEnvRunner`` (one
runner, one sub-env, ``gymnasium.vector`` autoreset in NEXT_STEP mode) does with it:

* the first reset is seeded with the run's seed, later resets are not;
* after an episode ends, the next loop iteration computes an action, discards it and resets
  (the autoreset step; it is not an env step);
* uniform-random warm-up actions come from the vector env's batched action space (shape
  [1, A], seeded with the run's seed: ``lle_service.builder._on_environment_created``), one
  draw per loop iteration including the autoreset ones;
* ``sample(k)`` takes exactly k env steps per seed; stored actions are in the module's
  [-1, 1] space (warm-up actions rescaled from the env's bounds as
  ``TransitionRingBuffer.add_episodes`` does), the env gets them in its bounds.

So seed i's warm-up transitions are exactly those of its unbatched run
(``tests/test_seed_batch.py``). The policy acts for all seeds in one batched forward pass,
each seed's exploration noise from its own generator.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector.utils import batch_space

from rllib_models.replay_buffer import TransitionRingBuffer

#: (obs [N, D] float32 tensor, acting mask [N]) -> tanh-Gaussian actions [N, A] in [-1, 1]
Policy = Callable[[torch.Tensor, Sequence[bool]], np.ndarray]


@dataclass
class EpisodeStats:
    """One seed's finished episodes, smoothed as RLlib's env-runner metrics are (the mean
    over the last ``window`` episodes)."""

    window: int
    returns: deque = field(default_factory=deque)
    lengths: deque = field(default_factory=deque)
    successes: deque = field(default_factory=deque)
    num_episodes: int = 0

    def __post_init__(self) -> None:
        for name in ("returns", "lengths", "successes"):
            setattr(self, name, deque(getattr(self, name), maxlen=self.window))

    def add(self, ret: float, length: int, info: dict) -> None:
        self.returns.append(ret)
        self.lengths.append(length)
        if isinstance(info, dict) and "is_success" in info:
            self.successes.append(float(bool(info["is_success"])))
        self.num_episodes += 1

    def metrics(self) -> dict[str, float]:
        """RLlib's keys (``ray.rllib.utils.metrics``): nothing before the first episode."""
        out: dict[str, float] = {"num_episodes_lifetime": float(self.num_episodes)}
        if self.returns:
            out["episode_return_mean"] = float(np.mean(self.returns))
            out["episode_len_mean"] = float(np.mean(self.lengths))
        if self.successes:
            out["success_rate"] = float(np.mean(self.successes))
        return out

    def state(self) -> dict:
        return {"returns": list(self.returns), "lengths": list(self.lengths),
                "successes": list(self.successes), "num_episodes": self.num_episodes}

    def load(self, state: dict) -> None:
        self.returns = deque(state["returns"], maxlen=self.window)
        self.lengths = deque(state["lengths"], maxlen=self.window)
        self.successes = deque(state["successes"], maxlen=self.window)
        self.num_episodes = int(state["num_episodes"])


class SeedVectorEnv:
    """The envs ``envs`` (seed ``seeds[i]``'s is ``envs[i]``), stepped in lockstep."""

    def __init__(self, envs: Sequence[gym.Env], seeds: Sequence[int], episode_window: int):
        self.envs = list(envs)
        self.seeds = list(seeds)
        self.size = len(self.envs)
        space = self.envs[0].action_space
        if not isinstance(space, gym.spaces.Box):
            raise ValueError(f"SAC needs a Box action space, got {space}")
        self.action_low = space.low.astype(np.float32)
        self.action_high = space.high.astype(np.float32)
        self._half_range = ((space.high - space.low) / 2.0).astype(np.float32)
        self.stats = [EpisodeStats(episode_window) for _ in self.envs]
        self.env_steps = 0  # per seed (all seeds step equally)
        self.reset_spaces()

    def reset_spaces(self) -> None:
        """A new env runner's state: the seeded random-action spaces and a pending seeded
        first reset (RLlib rebuilds its env runner on a restore, so this runs again then)."""
        self._random_spaces = []
        for env, seed in zip(self.envs, self.seeds):
            batched = batch_space(env.action_space, 1)
            batched.seed(int(seed))
            self._random_spaces.append(batched)
        self._obs: list[np.ndarray | None] = [None] * self.size
        self._needs_reset = [True] * self.size
        self._first_reset = [True] * self.size
        self._episode = [(-1, 0, 0.0)] * self.size  # (buffer episode id, step index, return)

    def _reset(self, i: int, buffer: TransitionRingBuffer) -> None:
        seed = int(self.seeds[i]) if self._first_reset[i] else None
        obs, _info = self.envs[i].reset(seed=seed)
        self._first_reset[i] = False
        self._obs[i] = np.asarray(obs, np.float32).reshape(-1)
        self._needs_reset[i] = False
        self._episode[i] = (buffer.new_episode_id(), 0, 0.0)

    def sample(self, num_steps: int, buffers: Sequence[TransitionRingBuffer],
               policy: Policy | None, active: Sequence[bool], counted: bool = True) -> int:
        """``num_steps`` env steps for every active seed into its buffer, with uniform-random
        actions (``policy`` None) or the policy's; returns the steps per seed. ``counted``:
        whether they count towards ``env_steps`` (a refill after a restore does not)."""
        rows: list[list[tuple]] = [[] for _ in range(self.size)]
        taken = [0 if a else num_steps for a in active]
        for i in range(self.size):  # the initial (seeded) reset is not a loop iteration
            if active[i] and self._obs[i] is None:
                self._reset(i, buffers[i])
        while True:
            acting = [t < num_steps for t in taken]
            if not any(acting):
                break
            if policy is None:  # the env gets the sampled action as it is, as RLlib's does
                env_actions = np.zeros((self.size, len(self.action_low)), np.float32)
                for i in range(self.size):
                    if acting[i]:
                        env_actions[i] = self._random_spaces[i].sample()[0]
                actions = (2.0 * (env_actions - self.action_low)
                           / (self.action_high - self.action_low) - 1.0)
            else:
                obs = np.stack([o if o is not None else np.zeros_like(self._obs[0])
                                for o in self._obs])
                actions = policy(torch.from_numpy(obs), acting)
                env_actions = self.action_low + (actions + 1.0) * self._half_range
            for i in range(self.size):
                if not acting[i]:
                    continue
                if self._needs_reset[i]:  # the autoreset step: the action is discarded
                    self._reset(i, buffers[i])
                    continue
                next_obs, reward, terminated, truncated, info = self.envs[i].step(env_actions[i])
                next_obs = np.asarray(next_obs, np.float32).reshape(-1)
                eid, t, ret = self._episode[i]
                rows[i].append((self._obs[i], actions[i].copy(), float(reward), next_obs,
                                bool(terminated), bool(truncated), eid, t))
                ret += float(reward)
                self._episode[i] = (eid, t + 1, ret)
                self._obs[i] = next_obs
                taken[i] += 1
                if terminated or truncated:
                    self.stats[i].add(ret, t + 1, info)
                    self._needs_reset[i] = True
        for i, seed_rows in enumerate(rows):
            if seed_rows:
                obs, act, rew, nxt, term, trunc, eids, steps = zip(*seed_rows)
                buffers[i].add(obs=np.stack(obs), actions=np.stack(act),
                               rewards=np.asarray(rew, np.float32), next_obs=np.stack(nxt),
                               terminateds=np.asarray(term), truncateds=np.asarray(trunc),
                               episode_ids=np.asarray(eids, np.int64),
                               steps=np.asarray(steps, np.int64))
        if any(active) and counted:
            self.env_steps += num_steps
        return num_steps

    def close(self) -> None:
        for env in self.envs:
            env.close()
