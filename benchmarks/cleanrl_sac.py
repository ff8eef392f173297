"""An independent, CleanRL-style SAC in plain torch: the floor our RLlib ``sac`` is measured
against (``benchmarks/throughput.py --baseline cleanrl``, ``benchmarks/learning_parity.py``).

Written after CleanRL's ``sac_continuous_action.py`` (Huang et al. 2022) and deliberately
independent of this project: no RLlib, and no project code in its hot path (its own networks,
optimizers, replay buffer, losses and loop; the project is used only to build the same env,
outside the timed loop). Separate actor and twin-Q MLPs of 256 x 256, Adam with CleanRL's
defaults, the default protocol of docs/design.md §5 (CleanRL's: batch 256, UTD 1, actor /
alpha every 2nd critic update with compensation, Polyak every update, tau 0.005, gamma 0.99,
q lr 1e-3, policy lr 3e-4, alpha autotuned towards -|A| at the q lr).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

LOG_STD_MAX, LOG_STD_MIN = 2.0, -5.0


class SoftQNetwork(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim + action_dim, 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc3 = nn.Linear(256, 1)

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        x = F.relu(self.fc1(torch.cat([x, a], 1)))
        return self.fc3(F.relu(self.fc2(x)))


class Actor(nn.Module):
    def __init__(self, obs_dim: int, action_dim: int, low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.fc1 = nn.Linear(obs_dim, 256)
        self.fc2 = nn.Linear(256, 256)
        self.fc_mean = nn.Linear(256, action_dim)
        self.fc_logstd = nn.Linear(256, action_dim)
        self.register_buffer("action_scale", torch.tensor((high - low) / 2.0, dtype=torch.float32))
        self.register_buffer("action_bias", torch.tensor((high + low) / 2.0, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = F.relu(self.fc2(F.relu(self.fc1(x))))
        log_std = torch.tanh(self.fc_logstd(x))
        return self.fc_mean(x), LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)

    def get_action(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        mean, log_std = self(x)
        normal = torch.distributions.Normal(mean, log_std.exp())
        x_t = normal.rsample()
        y_t = torch.tanh(x_t)
        action = y_t * self.action_scale + self.action_bias
        log_prob = normal.log_prob(x_t)
        log_prob -= torch.log(self.action_scale * (1 - y_t.pow(2)) + 1e-6)
        return action, log_prob.sum(1, keepdim=True), torch.tanh(mean) * self.action_scale + self.action_bias


class ReplayBuffer:
    """Preallocated numpy ring (what SB3's ReplayBuffer, which CleanRL uses, stores)."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, seed: int):
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.actions = np.zeros((capacity, action_dim), np.float32)
        self.rewards = np.zeros(capacity, np.float32)
        self.dones = np.zeros(capacity, np.float32)
        self.capacity, self.pos, self.size = capacity, 0, 0
        self.rng = np.random.default_rng(seed)

    def add(self, obs, next_obs, action, reward, terminated) -> None:
        self.obs[self.pos], self.next_obs[self.pos] = obs, next_obs
        self.actions[self.pos], self.rewards[self.pos], self.dones[self.pos] = action, reward, terminated
        self.pos = (self.pos + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int):
        idx = self.rng.integers(0, self.size, n)
        return tuple(torch.from_numpy(a[idx]) for a in
                     (self.obs, self.actions, self.next_obs, self.rewards, self.dones))


@dataclass
class CleanRLSettings:
    learning_starts: int = 5000
    batch_size: int = 256
    gamma: float = 0.99
    tau: float = 0.005
    policy_lr: float = 3e-4
    q_lr: float = 1e-3
    policy_frequency: int = 2
    target_network_frequency: int = 1
    buffer_size: int = 1_000_000


class CleanRLSAC:
    """CleanRL's loop, one env step and one update at a time. ``env`` is a gymnasium env."""

    def __init__(self, env: gym.Env, settings: CleanRLSettings, seed: int = 0):
        self.env, self.s = env, settings
        torch.manual_seed(seed)
        np.random.seed(seed)
        obs_dim = int(np.prod(env.observation_space.shape))
        action_dim = int(np.prod(env.action_space.shape))
        low, high = env.action_space.low, env.action_space.high
        self.actor = Actor(obs_dim, action_dim, low, high)
        self.qf1, self.qf2 = SoftQNetwork(obs_dim, action_dim), SoftQNetwork(obs_dim, action_dim)
        self.qf1_target, self.qf2_target = (SoftQNetwork(obs_dim, action_dim),
                                            SoftQNetwork(obs_dim, action_dim))
        self.qf1_target.load_state_dict(self.qf1.state_dict())
        self.qf2_target.load_state_dict(self.qf2.state_dict())
        self.q_optimizer = torch.optim.Adam(list(self.qf1.parameters()) + list(self.qf2.parameters()),
                                            lr=settings.q_lr)
        self.actor_optimizer = torch.optim.Adam(list(self.actor.parameters()), lr=settings.policy_lr)
        self.target_entropy = -float(action_dim)
        self.log_alpha = torch.zeros(1, requires_grad=True)
        self.alpha = self.log_alpha.exp().item()
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=settings.q_lr)
        self.rb = ReplayBuffer(settings.buffer_size, obs_dim, action_dim, seed)
        env.action_space.seed(seed)
        self.obs, _ = env.reset(seed=seed)
        self.global_step = 0
        self.episode_return, self.episode_returns = 0.0, []  # (env step, return) per episode

    def env_step(self) -> None:
        if self.global_step < self.s.learning_starts:
            action = self.env.action_space.sample()
        else:
            with torch.no_grad():
                action, _, _ = self.actor.get_action(torch.as_tensor(self.obs[None], dtype=torch.float32))
            action = action[0].numpy()
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.rb.add(self.obs, next_obs, action, reward, terminated)
        self.episode_return += float(reward)
        self.global_step += 1
        if terminated or truncated:
            self.episode_returns.append((self.global_step, self.episode_return))
            self.episode_return = 0.0
            self.obs, _ = self.env.reset()
        else:
            self.obs = next_obs
        if self.global_step > self.s.learning_starts:
            self.update()

    def update(self) -> None:
        s = self.s
        obs, actions, next_obs, rewards, dones = self.rb.sample(s.batch_size)
        with torch.no_grad():
            next_actions, next_log_pi, _ = self.actor.get_action(next_obs)
            min_qf_next = torch.min(self.qf1_target(next_obs, next_actions),
                                    self.qf2_target(next_obs, next_actions)) - self.alpha * next_log_pi
            next_q = rewards + (1 - dones) * s.gamma * min_qf_next.view(-1)
        qf1_a, qf2_a = self.qf1(obs, actions).view(-1), self.qf2(obs, actions).view(-1)
        qf_loss = F.mse_loss(qf1_a, next_q) + F.mse_loss(qf2_a, next_q)
        self.q_optimizer.zero_grad()
        qf_loss.backward()
        self.q_optimizer.step()
        if self.global_step % s.policy_frequency == 0:
            for _ in range(s.policy_frequency):
                pi, log_pi, _ = self.actor.get_action(obs)
                min_qf_pi = torch.min(self.qf1(obs, pi), self.qf2(obs, pi))
                actor_loss = ((self.alpha * log_pi) - min_qf_pi).mean()
                self.actor_optimizer.zero_grad()
                actor_loss.backward()
                self.actor_optimizer.step()
                with torch.no_grad():
                    _, log_pi, _ = self.actor.get_action(obs)
                alpha_loss = (-self.log_alpha.exp() * (log_pi + self.target_entropy)).mean()
                self.a_optimizer.zero_grad()
                alpha_loss.backward()
                self.a_optimizer.step()
                self.alpha = self.log_alpha.exp().item()
        if self.global_step % s.target_network_frequency == 0:
            for net, target in ((self.qf1, self.qf1_target), (self.qf2, self.qf2_target)):
                for p, tp in zip(net.parameters(), target.parameters()):
                    tp.data.copy_(s.tau * p.data + (1 - s.tau) * tp.data)

    def run(self, env_steps: int) -> float:
        """``env_steps`` env steps (with their updates); returns the seconds taken."""
        t0 = time.perf_counter()
        for _ in range(env_steps):
            self.env_step()
        return time.perf_counter() - t0
