"""The lean env-runner connectors: same observation batch and the same action semantics
(tanh-Gaussian in [-1, 1], rescaled to the env's bounds) as RLlib's default pipelines."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from ray.rllib.connectors.module_to_env import ModuleToEnvPipeline
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from rllib_models.env_runner_connectors import (
    LatestObservationsToTensor,
    SquashedGaussianToEnvActions,
)

SPACE = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([2.0, 1.0], np.float32))


def actions_pipeline() -> ModuleToEnvPipeline:
    pipeline = ModuleToEnvPipeline(input_observation_space=gym.spaces.Box(-1, 1, (3,)),
                                   input_action_space=SPACE, connectors=[])
    pipeline.append(SquashedGaussianToEnvActions())
    return pipeline


def test_latest_observations_are_stacked_in_env_order():
    episodes = []
    for k in range(3):
        e = SingleAgentEpisode()
        e.add_env_reset(observation=np.full(2, k, np.float32))
        e.add_env_step(observation=np.full(2, 10 + k, np.float32), action=np.zeros(1), reward=0.0)
        episodes.append(e)
    out = LatestObservationsToTensor()(rl_module=None, batch={}, episodes=episodes)
    assert out[Columns.OBS].dtype == torch.float32
    assert out[Columns.OBS].tolist() == [[10, 10], [11, 11], [12, 12]]


def test_deterministic_actions_are_tanh_of_the_mean_in_env_bounds():
    mean = torch.tensor([[0.0, 0.0], [10.0, -10.0], [0.5, 0.2]])
    inputs = torch.cat([mean, torch.full_like(mean, -1.0)], -1)
    out = actions_pipeline()(rl_module=None, batch={Columns.ACTION_DIST_INPUTS: inputs},
                             episodes=[], explore=False)
    np.testing.assert_allclose(out[Columns.ACTIONS], torch.tanh(mean).numpy(), rtol=1e-6)
    expected = SPACE.low + (np.tanh(mean.numpy()) + 1) / 2 * (SPACE.high - SPACE.low)
    np.testing.assert_allclose(out[Columns.ACTIONS_FOR_ENV], expected, rtol=1e-6, atol=1e-6)
    assert set(out) == {Columns.ACTIONS, Columns.ACTIONS_FOR_ENV}


def test_exploration_samples_the_tanh_gaussian():
    torch.manual_seed(0)
    mean = torch.zeros(20_000, 2)
    log_std = torch.full_like(mean, np.log(0.3))
    out = actions_pipeline()(rl_module=None,
                             batch={Columns.ACTION_DIST_INPUTS: torch.cat([mean, log_std], -1)},
                             episodes=[], explore=True)
    u = np.arctanh(np.clip(out[Columns.ACTIONS], -0.999999, 0.999999))
    np.testing.assert_allclose(u.std(0), [0.3, 0.3], rtol=0.03)  # std of the pre-tanh sample
    np.testing.assert_allclose(u.mean(0), [0.0, 0.0], atol=0.01)
    env_actions = out[Columns.ACTIONS_FOR_ENV]
    assert (env_actions >= SPACE.low).all() and (env_actions <= SPACE.high).all()
