"""Lean env-runner connectors for the backbone's single-agent, stateless SAC policy.

RLlib's default env-to-module pipeline (AddObservationsFromEpisodesToBatch,
AddTimeDimToBatchAndZeroPad, AddStatesFromEpisodesToBatch, BatchIndividualItems,
NumpyToTensor) and module-to-env pipeline (GetActions, TensorToNumpy,
UnBatchToIndividualItems, RemoveSingleTsTimeRankFromBatch, NormalizeAndClipActions,
ListifyDataForVectorEnv) are general over multi-agent, recurrent and dict-space cases; for
our flat Box observations and tanh-Gaussian policy they cost ~5% of a UTD-1 training step
(profiled, docs/design.md §7 lists ~1 ms per env step). These two pieces do the same work for
our case:

* ``LatestObservationsToTensor``: the latest observation of each vector sub-env's episode
  -> ``{obs: Tensor[N, D]}``.
* ``SquashedGaussianToEnvActions``: ``action_dist_inputs`` [N, 2A] -> ``actions`` (the
  sampled tanh-Gaussian action in [-1, 1], stored in the episodes as with
  ``normalize_actions=True``) and ``actions_for_env`` (rescaled to the env's bounds);
  deterministic tanh(mean) when ``explore`` is False.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns


class LatestObservationsToTensor(ConnectorV2):
    def __call__(self, *, rl_module, batch: dict, episodes: list, explore=None,
                 shared_data=None, **kwargs: Any) -> Any:
        obs = np.stack([np.asarray(e.get_observations(-1), np.float32) for e in episodes])
        batch[Columns.OBS] = torch.from_numpy(obs.reshape(len(episodes), -1))
        return batch


class SquashedGaussianToEnvActions(ConnectorV2):
    _bounds: tuple[np.ndarray, np.ndarray] | None = None

    def _env_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, half range) of the env's Box action space (the pipeline sets the space
        after construction, so this resolves on first use)."""
        if self._bounds is None:
            space = self.input_action_space
            if not isinstance(space, gym.spaces.Box):
                raise ValueError(f"{type(self).__name__} needs a Box action space, got {space}")
            self._bounds = (space.low.astype(np.float32),
                            ((space.high - space.low) / 2.0).astype(np.float32))
        return self._bounds

    def __call__(self, *, rl_module, batch: dict, episodes: list, explore=None,
                 shared_data=None, **kwargs: Any) -> Any:
        low, half_range = self._env_bounds()
        mean, log_std = batch[Columns.ACTION_DIST_INPUTS].chunk(2, dim=-1)
        with torch.no_grad():
            u = mean + log_std.exp() * torch.randn_like(mean) if explore else mean
            actions = torch.tanh(u).numpy()
        return {
            Columns.ACTIONS: actions,
            Columns.ACTIONS_FOR_ENV: low + (actions + 1.0) * half_range,
        }
