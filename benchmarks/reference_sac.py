"""The plain-torch reference: exactly our SAC (and SAC-LLE) in one process, no Ray, no RLlib
machinery. It is the floor the RLlib path is measured against (benchmarks/throughput.py).

It builds the same RLModule class with the same model_config as the builder, the same
optimizers, the same ring buffer, and calls the same update functions
(``rllib_models.sac_update.sac_update``, ``rllib_models.lle_update``) in the same protocol
order (warm-up, then cycles of ``train_every`` env steps and ``gradient_steps`` updates, LLE
updates on the same ``rllib_models.lle_schedule`` schedule: after every interval-th SAC update,
or every interval env steps), so what it computes cannot drift from the product; only the
orchestration around it differs.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import torch

from lle_service.builder import lle_settings_for, model_config_for
from lle_service.config import Experiment
from lle_service.config.methods import get_method
from lle_service.envs import make_env
from rllib_models.lle_connector import AddLLENeighbourColumns
from rllib_models.lle_schedule import LLESchedule
from rllib_models.lle_update import lle_embedding_update, lle_reconstruction_step
from rllib_models.replay_buffer import TransitionRingBuffer
from rllib_models.sac_lle_module import SACLLERLModule
from rllib_models.sac_losses import squashed_gaussian_sample
from rllib_models.sac_module import SACBackboneRLModule, VanillaSACRLModule
from rllib_models.sac_update import (
    EAGER,
    SACCounters,
    SACHyperparameters,
    SACOptimizers,
    compiled_objectives,
    make_adam,
    sac_update,
)


@dataclass
class Phase:
    env_steps: int
    updates: int
    seconds: float


class ReferenceSAC:
    def __init__(self, experiment: Experiment):
        self.exp = experiment
        protocol, sac = experiment.protocol, experiment.sac
        torch.manual_seed(experiment.seed)
        np.random.seed(experiment.seed)
        self.env = make_env(experiment.env.name, experiment.env.options,
                            horizon=protocol.horizon, seed=experiment.seed)
        self.low, self.high = self.env.action_space.low, self.env.action_space.high
        self.lle = lle_settings_for(experiment)
        model_config = model_config_for(experiment)
        module_class = (SACLLERLModule if get_method(experiment.method).uses_lle
                        else VanillaSACRLModule if model_config.get("architecture") == "vanilla"
                        else SACBackboneRLModule)
        self.module = module_class(
            observation_space=self.env.observation_space, action_space=self.env.action_space,
            inference_only=False, model_config=model_config,
        )
        self.module.make_target_networks()
        self.optimizers = SACOptimizers(
            critic=make_adam(self.module.critic_parameters(), protocol.critic_lr),
            actor=make_adam(self.module.actor_parameters(), protocol.actor_lr),
            alpha=make_adam([self.module.log_alpha], protocol.alpha_lr),
        )
        target_entropy = sac.target_entropy
        self.hp = SACHyperparameters(
            gamma=sac.gamma, tau=sac.tau, policy_frequency=protocol.policy_frequency,
            target_network_frequency=protocol.target_network_frequency,
            target_entropy=-float(self.module.action_dim) if target_entropy == "auto"
            else float(target_entropy),
            autotune_alpha=sac.autotune_alpha,
            auxiliary_weight=sac.auxiliary.weight,
        )
        self.counters = SACCounters()
        self.objectives = compiled_objectives() if sac.compile else EAGER
        if self.lle:
            self.lle_optimizer = make_adam(self.module.lle_parameters(), self.lle["lr_z"])
            # As SACLLELearner: the L_rec step joins the critic step unless the encoder is
            # shared with SAC (joint), where it runs after the SAC update.
            if not self.module.joint:
                self.optimizers.lle = self.lle_optimizer
            self.hp = dataclasses.replace(self.hp, lambda_rec=self.lle["lambda_rec"])
            self.lle_weights = AddLLENeighbourColumns(
                window=self.lle["window"], w_solver=self.lle["w_solver"], lr_w=self.lle["lr_w"],
                eps_w=self.lle["eps_w"], n_max_w=self.lle["n_max_w"],
                closed_form_reg=self.lle["closed_form_reg"])
            unit = self.lle["update_interval_unit"]
            self.lle_schedule = LLESchedule(
                interval=self.lle["update_interval"], unit=unit,
                last=0 if unit == "updates" else protocol.learning_starts)
        self.buffer = TransitionRingBuffer(sac.buffer_size, self.module.obs_dim,
                                           self.module.action_dim, seed=experiment.seed)
        self.obs, _ = self.env.reset(seed=experiment.seed)
        self.env.action_space.seed(experiment.seed)
        self.episode, self.t = 0, 0
        self.num_updates = 0

    def _step(self, action: np.ndarray) -> None:
        """One env step with an action in [-1, 1], stored like the RLlib path stores it."""
        env_action = self.low + (action + 1.0) * 0.5 * (self.high - self.low)
        next_obs, reward, terminated, truncated, _ = self.env.step(env_action)
        self.buffer.add(self.obs[None], action[None], np.array([reward], np.float32),
                        next_obs[None], np.array([terminated]), np.array([truncated]),
                        np.array([self.episode]), np.array([self.t]))
        self.t += 1
        if terminated or truncated:
            self.obs, _ = self.env.reset()
            self.episode, self.t = self.episode + 1, 0
        else:
            self.obs = next_obs

    def warm_up(self) -> None:
        for _ in range(self.exp.protocol.learning_starts):
            self._step(np.random.uniform(-1.0, 1.0, self.module.action_dim).astype(np.float32))

    def _update(self, batch_size: int) -> None:
        sampled = self.buffer.sample(batch_size)
        obs, actions, rewards, next_obs, terminateds = (torch.from_numpy(a) for a in (
            sampled.obs, sampled.actions, sampled.rewards, sampled.next_obs, sampled.terminateds))
        stats = sac_update(self.module, self.optimizers, self.hp, self.counters,
                           obs, actions, rewards, next_obs, terminateds,
                           objectives=self.objectives)
        if stats and self.lle and self.module.joint:
            lle_reconstruction_step(self.module, self.lle_optimizer, obs, self.lle["lambda_rec"])
        self.num_updates += 1

    def _lle_updates_due(self) -> None:
        due = self.lle_schedule.take_due(updates=self.num_updates,
                                         env_steps=self.buffer.num_added)
        for _ in range(due):
            sampled = self.buffer.sample(self.lle["batch_size"])
            neighbours, mask = self.buffer.neighbours(sampled.indices, self.lle["window"])
            weights, _ = self.lle_weights.solve_weights(sampled.obs, neighbours, mask)
            lle_embedding_update(
                self.module, self.lle_optimizer, torch.from_numpy(sampled.obs),
                torch.from_numpy(neighbours), torch.from_numpy(mask), torch.from_numpy(weights),
                lambda_rec=self.lle["lambda_rec"], eps=self.lle["eps_z"],
                max_steps=self.lle["n_max_z"])

    def cycle(self) -> None:
        """One protocol cycle: train_every policy steps, then gradient_steps updates."""
        protocol = self.exp.protocol
        for _ in range(protocol.train_every):
            with torch.no_grad():
                mean, log_std = self.module.policy(
                    self.module.features(torch.as_tensor(self.obs[None])))
                action, _ = squashed_gaussian_sample(mean, log_std)
            self._step(action[0].numpy())
        for _ in range(protocol.gradient_steps):
            self._update(protocol.batch_size)
            if self.lle and self.lle_schedule.unit == "updates":
                self._lle_updates_due()
        if self.lle and self.lle_schedule.unit == "env_steps":
            self._lle_updates_due()

    def run(self, env_steps: int) -> Phase:
        """Measure ``env_steps`` env steps of protocol cycles (after the warm-up)."""
        start_steps, start_updates = self.buffer.num_added, self.num_updates
        t0 = time.perf_counter()
        while self.buffer.num_added - start_steps < env_steps:
            self.cycle()
        return Phase(self.buffer.num_added - start_steps, self.num_updates - start_updates,
                     time.perf_counter() - t0)
