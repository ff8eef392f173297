"""``sac.architecture: vanilla``: plain SAC in CleanRL's layout, independent
actor and twin critics on the raw observation, against the independent CleanRL-style loop of
``benchmarks/cleanrl_sac.py``; only method sac may use it."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core import DEFAULT_MODULE_ID

from lle_service.config import Experiment


def vanilla(method: str = "sac", **sac) -> Experiment:
    return Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 64, "batch_size": 16},
        "sac": {"architecture": "vanilla", **sac},
        "stop": {"env_steps": 1000},
        "tracking": {"enabled": False, "log_every_env_steps": 1},
    })


def test_vanilla_is_for_plain_sac_only():
    assert vanilla().sac.architecture == "vanilla"
    for method in ("sac_lle", "sac_recon", "concat"):
        with pytest.raises(ValueError, match="sac.architecture: 'vanilla' is for method sac only"):
            vanilla(method)
    with pytest.raises(ValueError, match="architecture"):
        vanilla(architecture="shared")


def test_vanilla_module_has_cleanrls_networks():
    """Same layers as CleanRL's Actor and SoftQNetwork (HalfCheetah's dims): no encoder, the
    actor on obs, the critics on [obs, a], 256 x 256 each, the same parameter counts."""
    from benchmarks.cleanrl_sac import Actor, SoftQNetwork
    from rllib_models.sac_module import VanillaSACRLModule

    obs_dim, action_dim = 17, 6
    space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    actions = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    module = VanillaSACRLModule(observation_space=space, action_space=actions,
                                inference_only=False, model_config={})
    module.make_target_networks()
    assert {n.split(".")[0] for n, _ in module.named_parameters()} == {
        "actor", "q1", "q2", "log_alpha", "target_q1", "target_q2"}
    count = lambda net: sum(p.numel() for p in net.parameters())  # noqa: E731
    low, high = -np.ones(action_dim), np.ones(action_dim)
    assert count(module.actor) == count(Actor(obs_dim, action_dim, low, high))
    assert count(module.q1) == count(module.q2) == count(SoftQNetwork(obs_dim, action_dim))
    obs = torch.randn(5, obs_dim)
    torch.testing.assert_close(module.features(obs), obs)
    assert module.policy(module.features(obs))[0].shape == (5, action_dim)
    inference = VanillaSACRLModule(observation_space=space, action_space=actions,
                                   inference_only=True, model_config={})
    assert {n.split(".")[0] for n, _ in inference.named_parameters()} == {"actor"}


@pytest.mark.integration
def test_vanilla_sac_trains_on_rllib_and_acts_with_the_learners_actor(ray_local):
    from lle_service.builder import build_algorithm_config

    algo = build_algorithm_config(vanilla(actor_hidden=[16], critic_hidden=[16])).build_algo()
    try:
        algo.training_step()  # warm-up
        learner = algo.learner_group._learner
        module = learner.module[DEFAULT_MODULE_ID].unwrapped()
        before = {k: v.clone() for k, v in module.state_dict().items()}
        for _ in range(4):
            algo.training_step()
        moved = {k.split(".")[0] for k, v in module.state_dict().items()
                 if not torch.equal(v, before[k])}
        assert moved == {"actor", "q1", "q2", "log_alpha", "target_q1", "target_q2"}
        env_module = algo.get_module()
        assert {n.split(".")[0] for n, _ in env_module.named_parameters()} == {"actor"}
        learner_params = dict(module.named_parameters())
        for name, param in env_module.named_parameters():
            assert param.data_ptr() == learner_params[name].data_ptr(), name
    finally:
        algo.stop()
