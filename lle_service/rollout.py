"""Deterministic-policy rollouts of a trained module: what evaluation (``orchestration``) and
the analyses (``report``) both run, so there is one rollout loop."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lle_service.config import Experiment
from lle_service.envs import make_env


@dataclass
class Rollout:
    """Per-step records of deterministic-policy episodes."""

    observations: list[np.ndarray]  # one [T_e, D] array per episode
    attention: list[np.ndarray] | None  # one [T_e, T, T] array per episode
    returns: list[float]
    successes: list[float | None]  # the last step's is_success (None: the env has none)


def rollout(
    module: Any, experiment: Experiment, episodes: int, *, seed: int,
    env_name: str | None = None, record_attention: bool = False,
) -> Rollout:
    """Run the deterministic policy tanh(mean) for ``episodes`` episodes on a fresh env.

    A pure function of (module, experiment, episodes, seed, env_name): the env is built with
    ``seed`` as its constructor seed and episode ``e`` is reset with ``seed + e``, so two
    processes give bit-identical returns and observations."""
    # The constructor seed, not only the reset seeds: some envs draw randomness once, when
    # their model is built (robosuite's object sizes, e.g. Lift's cube, with hard_reset off),
    # and no later reset(seed=...) redraws it. Built unseeded, every process rolled out on a
    # differently sized cube.
    env = make_env(env_name or experiment.env.name,
                   experiment.env.options if env_name in (None, experiment.env.name) else {},
                   horizon=experiment.protocol.horizon, seed=seed)
    low, high = env.action_space.low, env.action_space.high
    all_obs, all_attn, returns, successes = [], [] if record_attention else None, [], []
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            done, ret, ep_obs, ep_attn, success = False, 0.0, [], [], None
            while not done:
                x = torch.as_tensor(obs[None], dtype=torch.float32)
                with torch.no_grad():
                    mean, _ = module.policy(module.features(x))
                    if record_attention:
                        ep_attn.append(module.attention_maps(x)[0].numpy())
                ep_obs.append(obs)
                action = low + (np.tanh(mean[0].numpy()) + 1.0) * 0.5 * (high - low)
                obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
                ret += float(reward)
                done = terminated or truncated
                if "is_success" in info:
                    success = float(bool(info["is_success"]))
            all_obs.append(np.asarray(ep_obs, np.float32))
            if record_attention:
                all_attn.append(np.asarray(ep_attn, np.float32))
            returns.append(ret)
            successes.append(success)
    finally:
        env.close()
    return Rollout(observations=all_obs, attention=all_attn, returns=returns,
                   successes=successes)
