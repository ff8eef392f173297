"""SAC's losses (rllib_models/sac_losses.py) against independent references: the formulas of
the SAC paper written out in the test, and torch.distributions for the tanh-squashed Gaussian.
Bootstrapping is checked end to end from the replay buffer: a time-limit end (truncated) still
bootstraps, a terminal state (terminated) does not."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from torch.distributions import Independent, Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from rllib_models.replay_buffer import TransitionRingBuffer
from rllib_models.sac_losses import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    actor_loss,
    alpha_loss,
    bounded_log_std,
    critic_loss,
    polyak_update,
    soft_td_target,
    squashed_gaussian_sample,
)


def test_squashed_gaussian_log_probability_matches_torch_distributions():
    torch.manual_seed(0)
    mean = torch.randn(512, 3, dtype=torch.float64) * 2.0
    log_std = torch.rand(512, 3, dtype=torch.float64) * 3.0 - 2.0
    torch.manual_seed(1)
    action, logp = squashed_gaussian_sample(mean, log_std)
    # The same reparameterised draw: u = mean + std * eps with the same eps.
    torch.manual_seed(1)
    u = mean + log_std.exp() * torch.randn_like(mean)
    reference = TransformedDistribution(Independent(Normal(mean, log_std.exp()), 1),
                                        [TanhTransform()])
    torch.testing.assert_close(action, torch.tanh(u))
    torch.testing.assert_close(logp, reference.log_prob(torch.tanh(u)), rtol=1e-6, atol=1e-6)
    # And against the textbook form log N(u) - sum log(1 - tanh(u)^2) where it is stable.
    moderate = u.abs().max(dim=-1).values < 3
    textbook = (Normal(mean, log_std.exp()).log_prob(u)
                - torch.log1p(-torch.tanh(u) ** 2)).sum(-1)
    torch.testing.assert_close(logp[moderate], textbook[moderate], rtol=1e-9, atol=1e-9)
    assert moderate.sum() > 100


def test_soft_td_target_is_the_sac_formula():
    torch.manual_seed(2)
    r, q, logp = torch.randn(64), torch.randn(64), torch.randn(64)
    terminated = torch.rand(64) < 0.3
    alpha, gamma = torch.tensor(0.37), 0.97
    expected = [float(r[i]) + (0.0 if terminated[i] else gamma * (float(q[i]) - 0.37 * float(logp[i])))
                for i in range(64)]
    target = soft_td_target(r, terminated, q, logp, alpha, gamma)
    np.testing.assert_allclose(target.numpy(), expected, rtol=1e-5, atol=1e-6)
    assert not target.requires_grad


def test_truncated_ends_bootstrap_and_terminated_ends_do_not_from_the_buffer():
    """Episodes from RLlib's env runner in the ring buffer: the last step of an episode cut by
    the time limit carries terminated=False (so its target bootstraps), the last step of a
    terminal episode terminated=True (its target is the reward alone)."""
    from ray.rllib.env.single_agent_episode import SingleAgentEpisode

    def episode(n: int, *, terminated: bool, truncated: bool) -> SingleAgentEpisode:
        ep = SingleAgentEpisode(observation_space=gym.spaces.Box(-10, 10, (2,), np.float32),
                                action_space=gym.spaces.Box(-1, 1, (1,), np.float32))
        ep.add_env_reset(observation=np.zeros(2, np.float32))
        for t in range(n):
            last = t == n - 1
            ep.add_env_step(observation=np.full(2, t + 1, np.float32),
                            action=np.zeros(1, np.float32), reward=1.0,
                            terminated=terminated and last, truncated=truncated and last)
        return ep

    buffer = TransitionRingBuffer(capacity=100, obs_dim=2, action_dim=1, seed=0)
    buffer.add_episodes([episode(4, terminated=False, truncated=True),
                         episode(3, terminated=True, truncated=False)])
    done = buffer.terminateds[: len(buffer)]
    assert done.tolist() == [False] * 4 + [False, False, True]
    assert buffer.truncateds[: len(buffer)].tolist() == [False, False, False, True] + [False] * 3
    target = soft_td_target(torch.ones(7), torch.from_numpy(done), torch.full((7,), 10.0),
                            torch.zeros(7), torch.tensor(0.2), 0.99)
    assert target[3] == 1.0 + 0.99 * 10.0  # truncated: bootstraps
    assert target[6] == 1.0  # terminated: no bootstrap


def test_critic_actor_and_alpha_losses_are_the_sac_formulas():
    torch.manual_seed(3)
    q1, q2, y = torch.randn(32), torch.randn(32), torch.randn(32)
    assert math.isclose(float(critic_loss(q1, q2, y)),
                        float(((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()), rel_tol=1e-6)
    logp, q_min = torch.randn(32, requires_grad=True), torch.randn(32, requires_grad=True)
    alpha = torch.tensor(0.1, requires_grad=True)
    value = actor_loss(logp, q_min, alpha)
    assert math.isclose(float(value.detach()), float((0.1 * logp - q_min).mean().detach()), rel_tol=1e-6)
    value.backward()
    assert alpha.grad is None  # alpha is a constant in the actor loss
    torch.testing.assert_close(logp.grad, torch.full((32,), 0.1 / 32))
    torch.testing.assert_close(q_min.grad, torch.full((32,), -1 / 32))
    log_alpha = torch.tensor(-1.3, requires_grad=True)
    logp = torch.randn(32, requires_grad=True)
    loss = alpha_loss(log_alpha, logp, target_entropy=-2.0)
    assert math.isclose(float(loss), float(-(-1.3 * (logp.detach() - 2.0)).mean()), rel_tol=1e-6)
    loss.backward()
    assert logp.grad is None  # the policy's log-probs are constants in the alpha loss
    # d/d log_alpha = -mean(logp + target_entropy): alpha grows when entropy is too low.
    assert math.isclose(float(log_alpha.grad), float(-(logp.detach() - 2.0).mean()), rel_tol=1e-6)


def test_bounded_log_std_maps_onto_its_interval_and_polyak_is_a_lerp():
    raw = torch.linspace(-50, 50, 101)
    bounded = bounded_log_std(raw)
    expected = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (np.tanh(raw.numpy()) + 1)
    np.testing.assert_allclose(bounded.numpy(), expected, rtol=1e-6, atol=1e-6)
    assert bounded.min() >= LOG_STD_MIN and bounded.max() <= LOG_STD_MAX
    online = [torch.randn(3, 4), torch.randn(5)]
    target = [torch.randn(3, 4), torch.randn(5)]
    before = [t.clone() for t in target]
    polyak_update(online, target, 0.005)
    for o, t, b in zip(online, target, before):
        torch.testing.assert_close(t, 0.005 * o + 0.995 * b)
