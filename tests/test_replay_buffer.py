"""The array-backed replay buffer: what it stores equals what the env produced, episode ids
and step indices stay consistent through chunking and ring wrap-around."""

from __future__ import annotations

import numpy as np
import pytest
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from rllib_models.replay_buffer import TransitionRingBuffer


def chunked_episode(code: int, length: int, chunk: int, terminated: bool):
    """An episode whose obs at step t is [code, t], cut every `chunk` steps like RLlib's
    env runner cuts ongoing episodes at each sample() call; yields the chunks."""
    episode = SingleAgentEpisode()
    episode.add_env_reset(observation=np.array([code, 0], np.float32))
    for t in range(length):
        last = t == length - 1
        episode.add_env_step(
            observation=np.array([code, t + 1], np.float32),
            action=np.array([code / 100.0], np.float32),
            reward=float(code * 1000 + t),
            terminated=terminated and last,
            truncated=(not terminated) and last,
        )
        if (t + 1) % chunk == 0 and not last:
            yield episode
            episode = episode.cut()
    yield episode


def test_chunks_of_one_episode_share_an_id_and_continue_step_indices():
    buf = TransitionRingBuffer(capacity=100, obs_dim=2, action_dim=1)
    chunks_a = list(chunked_episode(code=1, length=7, chunk=3, terminated=True))
    chunks_b = list(chunked_episode(code=2, length=5, chunk=2, terminated=False))
    # Interleave chunks of the two episodes, as two vector envs would produce them.
    for a, b in zip(chunks_a, chunks_b):
        buf.add_episodes([a, b])
    n = len(buf)
    assert n == 12
    ids = buf.episode_ids[:n]
    for code, length, terminated in ((1, 7, True), (2, 5, False)):
        rows = np.where(buf.obs[:n, 0] == code)[0]
        assert len(rows) == length
        assert len(set(ids[rows])) == 1
        order = np.argsort(buf.steps[rows])
        rows = rows[order]
        np.testing.assert_array_equal(buf.steps[rows], np.arange(length))
        np.testing.assert_array_equal(buf.obs[rows, 1], np.arange(length))
        np.testing.assert_array_equal(buf.next_obs[rows, 1], np.arange(1, length + 1))
        np.testing.assert_array_equal(buf.rewards[rows], code * 1000 + np.arange(length))
        # Only the last step carries the end flag, of the right kind.
        assert buf.terminateds[rows].tolist() == [False] * (length - 1) + [terminated]
        assert buf.truncateds[rows].tolist() == [False] * (length - 1) + [not terminated]
    assert len(set(ids)) == 2


def test_wrap_around_keeps_episode_ids_consistent():
    capacity = 10
    buf = TransitionRingBuffer(capacity=capacity, obs_dim=2, action_dim=1)
    code_of_id: dict[int, int] = {}
    for code in range(1, 6):  # 5 episodes x 7 steps = 35 transitions through 10 slots
        for chunk in chunked_episode(code=code, length=7, chunk=3, terminated=code % 2 == 0):
            buf.add_episodes([chunk])
        # Every slot must still be self-consistent after each episode.
        for slot in range(len(buf)):
            eid, step = int(buf.episode_ids[slot]), int(buf.steps[slot])
            code_here = int(buf.obs[slot, 0])
            assert code_of_id.setdefault(eid, code_here) == code_here
            assert buf.obs[slot, 1] == step and buf.next_obs[slot, 1] == step + 1
    assert len(buf) == capacity and buf.num_added == 35
    # The 10 newest transitions survive: the last 3 steps of episode 4 and all of 5.
    survivors = sorted(zip(buf.obs[:, 0].astype(int), buf.steps.tolist()))
    assert survivors == [(4, 4), (4, 5), (4, 6)] + [(5, t) for t in range(7)]
    # Episode ids are never reused for a different episode.
    assert len(code_of_id) == len(set(code_of_id.values()))


def test_random_actions_are_rescaled_to_the_module_space():
    buf = TransitionRingBuffer(capacity=10, obs_dim=1, action_dim=1)
    episode = SingleAgentEpisode()
    episode.add_env_reset(observation=np.zeros(1, np.float32))
    for a in (-2.0, 0.0, 2.0):  # env bounds [-2, 2]
        episode.add_env_step(observation=np.zeros(1, np.float32),
                             action=np.array([a], np.float32), reward=0.0)
    buf.add_episodes([episode], np.array([-2.0], np.float32), np.array([2.0], np.float32))
    np.testing.assert_allclose(buf.actions[:3, 0], [-1.0, 0.0, 1.0])


def test_sampling_is_seeded_and_state_round_trips():
    def filled(seed):
        buf = TransitionRingBuffer(capacity=8, obs_dim=2, action_dim=1, seed=seed)
        for code in (1, 2):
            buf.add_episodes(list(chunked_episode(code, 6, 4, terminated=False)))
        return buf

    a, b = filled(3), filled(3)
    np.testing.assert_array_equal(a.sample_indices(50), b.sample_indices(50))
    restored = TransitionRingBuffer(capacity=8, obs_dim=2, action_dim=1, seed=99)
    restored.set_state(a.get_state())
    s1, s2 = a.sample(16), restored.sample(16)
    np.testing.assert_array_equal(s1.obs, s2.obs)
    np.testing.assert_array_equal(s1.episode_ids, s2.episode_ids)
    with pytest.raises(ValueError, match="empty"):
        TransitionRingBuffer(4, 1, 1).sample(1)


@pytest.mark.integration
def test_buffer_holds_exactly_what_pendulum_produced(ray_local):
    """Sample through RLlib's env runner (random warm-up and policy steps), then replay
    every stored transition through Pendulum's own dynamics: (obs, action) must give the
    stored reward and next obs."""
    import gymnasium as gym

    from lle_service.builder import build_algorithm_config
    from lle_service.config import Experiment

    exp = Experiment.model_validate({
        "env": "Pendulum-v1", "method": "sac", "seed": 5,
        "protocol": {"preset": "default", "learning_starts": 300, "batch_size": 32},
        "sac": {"feature_dim": 16, "encoder_hidden": [32], "actor_hidden": [32],
                "critic_hidden": [32]},
        "stop": {"env_steps": 600},
        # One protocol cycle (1 env step, 1 update) per training_step() call.
        "tracking": {"enabled": False, "log_every_env_steps": 1},
    })
    config = build_algorithm_config(exp)
    algo = config.build_algo()
    try:
        algo.training_step()  # 300 uniform-random steps
        for _ in range(150):  # policy steps with updates in between
            algo.training_step()
        buf = algo.replay
    finally:
        algo.stop()
    n = len(buf)
    assert n == 450
    env = gym.make("Pendulum-v1").unwrapped
    env.reset(seed=0)
    high = env.action_space.high
    for i in range(n):
        cos, sin, thdot = buf.obs[i].astype(np.float64)
        env.state = np.array([np.arctan2(sin, cos), thdot])
        next_obs, reward, *_ = env.step(buf.actions[i] * high)  # stored in [-1, 1]
        np.testing.assert_allclose(buf.next_obs[i], next_obs, atol=1e-4)
        np.testing.assert_allclose(buf.rewards[i], reward, rtol=1e-4, atol=1e-4)
    # Pendulum's time limit (200) arrives as truncation, with consecutive step indices.
    assert buf.truncateds[:n].sum() == 2 and not buf.terminateds[:n].any()
    assert buf.steps[:n].max() == 199
    same_episode = buf.episode_ids[1:n] == buf.episode_ids[: n - 1]
    np.testing.assert_array_equal(buf.obs[1:n][same_episode], buf.next_obs[: n - 1][same_episode])
    # Warm-up actions spread over the whole action range; policy actions stay inside it.
    assert buf.actions[:300].min() < -0.9 and buf.actions[:300].max() > 0.9
    assert np.abs(buf.actions[:n]).max() <= 1.0
