"""Time-limit ends bootstrap, terminal ends do not, in what the learner actually receives and
computes: episodes go into the ring buffer through the algorithm's path (``add_episodes``), a
sampled batch is built as ``BackboneSAC`` builds it, and the real learner's update reports the
critic target of each transition, checked against y = r + gamma (1 - terminated)
(min Q'(s', a') - alpha log pi(a'|s')) written out here (docs/design.md §4 "SAC itself").
Treating truncation as termination (the classic SAC bug) passes every check of the stored
arrays alone; these look at the sampled batch and the target."""

from __future__ import annotations

import math
import types

import gymnasium as gym
import numpy as np
import pytest
import torch
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch

from rllib_models.replay_buffer import TransitionRingBuffer

GAMMA = 0.9  # not the default 0.99, so the learner must be using the configured discount
#: (code, length, how it ends): obs at step t is [code, t], so every sampled row says which
#: episode and step it is, and so whether it is an end and of which kind.
EPISODES = ((1, 3, "truncated"), (2, 2, "terminated"), (3, 4, "truncated"),
            (4, 3, "terminated"), (5, 1, "truncated"), (6, 1, "terminated"))
END_OF = {code: (length - 1, end) for code, length, end in EPISODES}


def episode(code: int, length: int, end: str) -> SingleAgentEpisode:
    ep = SingleAgentEpisode(observation_space=gym.spaces.Box(-10, 10, (2,), np.float32),
                            action_space=gym.spaces.Box(-1, 1, (1,), np.float32))
    ep.add_env_reset(observation=np.array([code, 0], np.float32))
    for t in range(length):
        last = t == length - 1
        ep.add_env_step(observation=np.array([code, t + 1], np.float32),
                        action=np.array([0.1 * code - 0.3], np.float32),
                        reward=0.5 * code - 0.1 * t,
                        terminated=last and end == "terminated",
                        truncated=last and end == "truncated")
    return ep


def filled_buffer() -> TransitionRingBuffer:
    buffer = TransitionRingBuffer(capacity=100, obs_dim=2, action_dim=1, seed=4)
    buffer.add_episodes([episode(*spec) for spec in EPISODES])
    return buffer


def ground_truth_terminated(obs: np.ndarray) -> np.ndarray:
    """From the sampled obs alone: True only for the last step of a terminated episode."""
    return np.array([END_OF[int(code)] == (int(t), "terminated") for code, t in obs])


def train_batch(buffer: TransitionRingBuffer, n: int) -> MultiAgentBatch:
    """The batch ``BackboneSAC.training_step`` hands the learner, built by the algorithm's own
    ``_train_batch``: it reads nothing of the algorithm but its buffer, so a stand-in that
    holds the buffer avoids starting env runners and Ray for a batch conversion."""
    from rllib_models.sac_algorithm import BackboneSAC

    return BackboneSAC._train_batch(types.SimpleNamespace(replay=buffer), n)


def test_sampled_batch_marks_only_terminal_ends_as_terminated():
    buffer = filled_buffer()
    sampled = buffer.sample(200)
    truth = ground_truth_terminated(sampled.obs)
    is_end = np.array([END_OF[int(code)][0] == int(t) for code, t in sampled.obs])
    # The draw covers both kinds of end and mid-episode steps (a fixed seed).
    assert truth.any() and (is_end & ~truth).any() and (~is_end).any()
    np.testing.assert_array_equal(sampled.terminateds, truth)
    np.testing.assert_array_equal(sampled.truncateds, is_end & ~truth)
    # What the learner receives: the algorithm's batch carries the same column.
    columns = train_batch(filled_buffer(), 200).policy_batches[DEFAULT_MODULE_ID]
    np.testing.assert_array_equal(columns[Columns.TERMINATEDS],
                                  ground_truth_terminated(columns[Columns.OBS]))


def build_learner():
    """The real ``BackboneSACLearner`` with its module, built from an experiment the way the
    algorithm builds it, in this process (no Ray): small nets on the 2-d obs of EPISODES."""
    from lle_service.builder import build_algorithm_config
    from lle_service.config import Experiment

    exp = Experiment.model_validate({
        "env": "Pendulum-v1", "method": "sac", "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 64, "batch_size": 16},
        "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
                "critic_hidden": [16], "gamma": GAMMA},
        "stop": {"env_steps": 1000},
        "tracking": {"enabled": False},
    })
    spaces = {DEFAULT_MODULE_ID: (gym.spaces.Box(-np.inf, np.inf, (2,), np.float32),
                                  gym.spaces.Box(-1.0, 1.0, (1,), np.float32))}
    torch.manual_seed(0)
    return build_algorithm_config(exp).build_learner(spaces=spaces)


def expected_target(module, row: dict[str, np.ndarray], terminated: bool, seed: int) -> float:
    """y = r + gamma (1 - terminated)(min_k Q'_k(s', a') - alpha log pi(a'|s')) for one
    transition, with a' = tanh(u), u = mean + std * eps drawn from ``seed`` as the update
    draws it, and log pi from torch's Normal plus the tanh change of variables."""
    next_obs = torch.from_numpy(row[Columns.NEXT_OBS])
    with torch.no_grad():
        mean, raw_log_std = module.actor(module.encoder(next_obs)).chunk(2, dim=-1)
        log_std = -5.0 + 3.5 * (torch.tanh(raw_log_std) + 1.0)  # onto [-5, 2]
        torch.manual_seed(seed)
        u = mean + log_std.exp() * torch.randn_like(mean)
        a = torch.tanh(u)
        logp = (torch.distributions.Normal(mean.double(), log_std.exp().double())
                .log_prob(u.double()) - torch.log(1.0 - torch.tanh(u.double()) ** 2)).sum()
        x = torch.cat([module.target_encoder(next_obs), a], dim=-1)
        q_next = torch.min(module.target_q1(x), module.target_q2(x)).double().item()
        alpha = math.exp(module.log_alpha.item())
    reward = float(row[Columns.REWARDS][0])
    return reward + GAMMA * (1.0 - float(terminated)) * (q_next - alpha * logp.item())


def test_learner_target_bootstraps_time_limit_ends_and_not_terminal_ones():
    """Each transition of a sampled batch with both kinds of end goes through the learner's
    update (its direct batch path, one minibatch per call), which reports that minibatch's
    mean critic target: here that one transition's. The target critics are raised by V = 50,
    so a wrongly cut bootstrap moves a target by about gamma * V."""
    learner = build_learner()
    module = learner.module[DEFAULT_MODULE_ID].unwrapped()
    with torch.no_grad():
        for net in (module.target_q1, module.target_q2):
            net[-1].bias.add_(50.0)
    columns = train_batch(filled_buffer(), 24).policy_batches[DEFAULT_MODULE_ID]
    truth = ground_truth_terminated(columns[Columns.OBS])
    is_end = np.array([END_OF[int(code)][0] == int(t) for code, t in columns[Columns.OBS]])
    assert truth.any() and (is_end & ~truth).any() and (~is_end).any()
    for i in range(len(truth)):
        row = SampleBatch({k: columns[k][i:i + 1] for k in columns.keys()})
        expected = expected_target(module, row, bool(truth[i]), seed=100 + i)
        torch.manual_seed(100 + i)
        results = learner.update(batch=MultiAgentBatch({DEFAULT_MODULE_ID: row}, env_steps=1),
                                 minibatch_size=1)
        reported = results[DEFAULT_MODULE_ID]["target_q_mean"].peek()
        kind = "terminal" if truth[i] else ("time-limit end" if is_end[i] else "mid-episode")
        assert reported == pytest.approx(expected, rel=1e-5, abs=1e-4), (i, kind)
        if truth[i]:  # no bootstrap: the reward alone
            assert reported == pytest.approx(float(row[Columns.REWARDS][0]), abs=1e-6)
        else:  # bootstraps from a target critic near V
            assert reported - float(row[Columns.REWARDS][0]) > GAMMA * 40.0, (i, kind)
    assert learner._counters[DEFAULT_MODULE_ID].critic_updates == len(truth)
