"""N seeds of one experiment trained in one process as one batched computation.

``SeedBatchSAC`` runs the protocol of ``rllib_models.sac_algorithm.BackboneSAC`` (the same
``BackboneSACConfig``, the same warm-up, cycles, LLE schedule and iteration length) for the
seeds ``seeds`` at once:

* seed i's module is built as its unbatched learner builds it (global seed set to the seed,
  then the RLModule spec, then the target networks), its env as its env runner builds it,
  its replay buffer seeded as ``BackboneSAC``'s; the envs step in lockstep
  (``vector_env.SeedVectorEnv``) and the policy acts for all seeds in one forward pass;
* the modules' parameters are stacked (``stacked.StackedModules``) and every SAC update,
  L_rec step and LLE z loop is one vmapped computation for all seeds
  (``update.stacked_sac_update``, ``update.stacked_lle_embedding_update``), each seed on
  minibatches drawn from its own buffer by its own generator; W (eq. 1) is solved per seed
  by the LLE connector piece;
* ``train()`` returns one result per seed, with the keys ``Algorithm.train()`` returns for an
  unbatched run (what ``lle_service.orchestration.training.TrainingLoop`` reads), so each seed
  is logged, evaluated and checkpointed as its own run.

The LLE schedule is one for all seeds: it counts attempted SAC updates or env steps, which
are the same for every seed of the batch. State for checkpoints (``get_state``) holds only
tensors and plain data, so it loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import gymnasium as gym
import numpy as np
import torch

from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.utils.debug import update_global_seed_if_necessary
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    LEARNER_RESULTS,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    TIMERS,
)

from rllib_models.lle_connector import AddLLENeighbourColumns
from rllib_models.lle_schedule import LLESchedule
from rllib_models.replay_buffer import TransitionRingBuffer
from rllib_models.sac_algorithm import BUFFER_SIZE, NUM_UPDATES_LIFETIME
from rllib_models.sac_learner import optimizer_groups, sac_hyperparameters
from rllib_models.sac_update import SACCounters, target_network_parameters
from rllib_models.seed_batch.adam import StackedAdam
from rllib_models.seed_batch.stacked import StackedModules
from rllib_models.seed_batch.update import (
    StackedOptimizers,
    stacked_lle_embedding_update,
    stacked_sac_update,
)
from rllib_models.seed_batch.vector_env import SeedVectorEnv

#: Generators per seed, one per purpose, so acting and updating draw independent streams.
_ACTING, _UPDATE = 1, 2


def seed_generator(seed: int, purpose: int, device: torch.device) -> torch.Generator:
    """A torch generator for ``purpose`` of the run with seed ``seed`` (its state depends on
    the seed alone, never on the other seeds of the batch)."""
    state = np.random.SeedSequence([int(seed) % 2**32, purpose]).generate_state(2, np.uint64)
    return torch.Generator(device=device).manual_seed(int(state[0] % 2**63))


class SeedBatchSAC:
    """``config``'s experiment for each of ``seeds``; ``make_env(seed)`` builds a seed's
    training env as its unbatched run's env runner would (same constructor seed)."""

    def __init__(self, config: Any, seeds: Sequence[int], make_env: Callable[[int], gym.Env]):
        self.config = config
        self.seeds = [int(s) for s in seeds]
        if len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct, got {self.seeds}")
        n = len(self.seeds)
        self.device = torch.device("cuda" if config.num_gpus_per_learner else "cpu")
        envs = [make_env(seed) for seed in self.seeds]
        self.env = SeedVectorEnv(envs, self.seeds, config.metrics_num_episodes_for_smoothing)
        obs_space, action_space = envs[0].observation_space, envs[0].action_space
        spec = config.get_rl_module_spec(
            spaces={DEFAULT_MODULE_ID: (obs_space, action_space)}, inference_only=False)
        modules = []
        for seed in self.seeds:  # as the learner builds it: seeded, then the module, targets
            update_global_seed_if_necessary("torch", seed)
            module = spec.build()
            module.make_target_networks()
            modules.append(module.to(self.device))
        self.stack = StackedModules(modules)
        module = modules[0]
        self.hp = sac_hyperparameters(module, config)
        groups = {name: StackedAdam(self.stack.param_list(params), lr)
                  for name, params, lr in optimizer_groups(module, config)}
        self.joint = bool(getattr(module, "joint", False))
        self.optimizers = StackedOptimizers(
            critic=groups["critic"], actor=groups["actor"], alpha=groups["alpha"],
            lle=groups.get("lle"), joint=self.joint, auxiliary=groups.get("auxiliary"))
        online, target = target_network_parameters(module)
        self._target_pairs = (self.stack.param_list(online), self.stack.param_list(target))
        self._q_head_names = self.stack.names_of(module.q_head_parameters())
        # What acting reads: the inference-only module RLlib's env runner holds.
        self._acting_params = [n for n in self.stack.params if n not in set(
            self.stack.names_under(module.get_non_inference_attributes()))]
        # What the actor step reads (actor_objective: the policy head and the Q heads).
        self._actor_step_params = self.stack.names_under(["actor", "q1", "q2"])
        self.counters = [SACCounters() for _ in self.seeds]
        obs_dim = int(np.prod(obs_space.shape))
        action_dim = int(np.prod(action_space.shape))
        self.buffers = [TransitionRingBuffer(config.buffer_capacity, obs_dim, action_dim, seed=s)
                        for s in self.seeds]
        self.acting_generators = [seed_generator(s, _ACTING, self.device) for s in self.seeds]
        self.update_generators = [seed_generator(s, _UPDATE, self.device) for s in self.seeds]
        self.num_updates = 0
        self.lle_schedule = self._new_lle_schedule() if config.lle else None
        self._lle_connector = None
        if config.lle:
            lle = config.lle
            self._lle_connector = AddLLENeighbourColumns(
                window=lle["window"], w_solver=lle["w_solver"], lr_w=lle["lr_w"],
                eps_w=lle["eps_w"], n_max_w=lle["n_max_w"],
                closed_form_reg=lle["closed_form_reg"])
        self.refill_with_policy = False
        #: Env steps sampled only to refill the buffers after restores (not counted).
        self.refilled_steps = 0
        self.active = [True] * n
        self._reset_iteration_stats()
        self._lle_results: list[dict[str, float]] = [{} for _ in self.seeds]
        self._lle_lifetime = [{"num_updates": 0.0, "seconds_total": 0.0} for _ in self.seeds]

    # ---- what the training loop reads --------------------------------------------------

    @property
    def size(self) -> int:
        return len(self.seeds)

    def module(self, index: int) -> torch.nn.Module:
        """Seed ``index``'s module (an ordinary RLModule; its parameters are its slices)."""
        return self.stack.modules[index]

    def _new_lle_schedule(self) -> LLESchedule:
        lle = self.config.lle
        unit = lle.get("update_interval_unit", "updates")
        start = 0 if unit == "updates" else self.config.num_steps_sampled_before_learning_starts
        return LLESchedule(interval=lle["update_interval"], unit=unit, last=start)

    def train(self) -> list[dict[str, Any]]:
        """One iteration (``Algorithm.train()``'s length: training steps until
        ``min_sample_timesteps_per_iteration`` env steps); one result per seed."""
        sampled = 0
        while True:
            sampled += self._training_step()
            if sampled >= (self.config.min_sample_timesteps_per_iteration or 0):
                break
        results = [self._result(i) for i in range(self.size)]
        self._reset_iteration_stats()
        return results

    # ---- the protocol ----------------------------------------------------------------

    @torch.no_grad()
    def _act(self, obs: torch.Tensor, acting: Sequence[bool]) -> np.ndarray:
        """tanh-Gaussian actions [N, A] for obs [N, D] (each seed's noise from its acting
        generator; none drawn for a seed that does not act)."""
        obs = obs.to(self.device)[:, None, :]
        mean, log_std = self.stack.vmap(lambda m, o: m.policy(m.features(o)), obs,
                                        only=self._acting_params)
        mean, log_std = mean[:, 0], log_std[:, 0]
        noise = torch.stack([
            torch.randn(mean.shape[1:], generator=g, device=self.device) if a else
            torch.zeros(mean.shape[1:], device=self.device)
            for g, a in zip(self.acting_generators, acting)])
        return torch.tanh(mean + log_std.exp() * noise).cpu().numpy()

    def _sample(self, num_steps: int, random_actions: bool, counted: bool = True) -> int:
        return self.env.sample(num_steps, self.buffers, None if random_actions else self._act,
                               self.active, counted=counted)

    def _training_step(self) -> int:
        """The warm-up, or ``cycles_per_training_step`` protocol cycles; returns the env
        steps that count towards the run's (a refill after a restore does not)."""
        config = self.config
        warmup_left = config.num_steps_sampled_before_learning_starts - self.buffers[0].num_added
        if warmup_left > 0:
            if self.refill_with_policy:
                # A restore without the buffers: refilled with the restored policy, not
                # counted, so the run ends with the updates an uninterrupted run has at the
                # same env steps.
                self._sample(warmup_left, random_actions=False, counted=False)
                self.refilled_steps += warmup_left
                return 0
            return self._sample(warmup_left, random_actions=True)
        sampled = 0
        for _ in range(config.cycles_per_training_step):
            t0 = time.perf_counter()
            sampled += self._sample(config.train_every, random_actions=False)
            t1 = time.perf_counter()
            remaining = config.gradient_steps
            while remaining > 0:
                until = (self.lle_schedule.updates_until_due(self.num_updates)
                         if self.lle_schedule else None)
                n = remaining if until is None else min(remaining, until)
                self._updates(n)
                self.num_updates += n
                remaining -= n
                if self.lle_schedule and self.lle_schedule.unit == "updates":
                    self._lle_updates_due()
            if self.lle_schedule and self.lle_schedule.unit == "env_steps":
                self._lle_updates_due()
            self._timers["cycles_sampling_s"] += t1 - t0
            self._timers["cycles_update_s"] += time.perf_counter() - t1
        self._updated = True
        return sampled

    def _updates(self, n: int) -> None:
        """n SAC updates of every active seed; each seed samples its n minibatches in one
        draw from its own buffer, as ``BackboneSAC._train_batch`` does."""
        size = self.config.train_batch_size_per_learner
        sampled = [buffer.sample(n * size) for buffer in self.buffers]
        columns = {
            "obs": np.stack([s.obs for s in sampled]),
            "actions": np.stack([s.actions for s in sampled]),
            "rewards": np.stack([s.rewards for s in sampled]),
            "next_obs": np.stack([s.next_obs for s in sampled]),
            "terminateds": np.stack([s.terminateds for s in sampled]).astype(np.float32),
        }
        tensors = {k: torch.from_numpy(v).to(self.device) for k, v in columns.items()}
        for start in range(0, n * size, size):
            batch = {k: v[:, start:start + size] for k, v in tensors.items()}
            stats, present = stacked_sac_update(
                self.stack, self.optimizers, self.hp, self.counters, batch,
                self.update_generators, self.active, self._target_pairs, self._q_head_names,
                self._actor_step_params)
            self._accumulate(stats, present)

    def _accumulate(self, stats: dict[str, torch.Tensor], present: dict[str, list[bool]]) -> None:
        for key, value in stats.items():
            mask = torch.tensor(present[key], device=value.device)
            value = torch.where(mask, value.float(), torch.zeros_like(value, dtype=torch.float32))
            if key in self._sums:
                self._sums[key] = self._sums[key] + value
                self._counts[key] = [c + int(p) for c, p in zip(self._counts[key], present[key])]
            else:
                self._sums[key], self._counts[key] = value, [int(p) for p in present[key]]

    def _reset_iteration_stats(self) -> None:
        #: Seconds of this iteration's cycles spent sampling and updating (all seeds).
        self._timers = {"cycles_sampling_s": 0.0, "cycles_update_s": 0.0}
        self._sums: dict[str, torch.Tensor] = {}
        self._counts: dict[str, list[int]] = {}
        self._updated = False

    def _lle_updates_due(self) -> None:
        """Algorithm 1's LLE_Updates due, each on a fresh minibatch of ``batch_size`` states
        per seed with their temporal neighbours: W per seed, then one batched z loop."""
        lle = self.config.lle
        due = self.lle_schedule.take_due(updates=self.num_updates,
                                         env_steps=self.buffers[0].num_added)
        for _ in range(due):
            t0 = time.perf_counter()
            xs, neighbours, masks, weights, w_infos = [], [], [], [], []
            for buffer in self.buffers:
                sampled = buffer.sample(lle["batch_size"])
                nb, mask = buffer.neighbours(sampled.indices, lle["window"])
                w, info = self._lle_connector.solve_weights(sampled.obs, nb, mask)
                xs.append(sampled.obs), neighbours.append(nb), masks.append(mask)
                weights.append(w), w_infos.append(info)

            def stacked(arrays: list[np.ndarray], dtype: torch.dtype) -> torch.Tensor:
                return torch.as_tensor(np.stack(arrays), dtype=dtype, device=self.device)

            z_results = stacked_lle_embedding_update(
                self.stack, self.optimizers.lle, stacked(xs, torch.float32),
                stacked(neighbours, torch.float32), stacked(masks, torch.bool),
                stacked(weights, torch.float32), lambda_rec=lle["lambda_rec"],
                eps=lle["eps_z"], max_steps=lle["n_max_z"], active=self.active)
            seconds = time.perf_counter() - t0
            for i, z_result in enumerate(z_results):
                if z_result is None:
                    continue
                info = w_infos[i]
                self._lle_results[i] = {
                    **{key: info[key] for key in ("loss_w", "loss_w_closed_form", "w_gap",
                                                  "w_capped_fraction", "w_iterations",
                                                  "w_seconds")},
                    **z_result, "seconds": seconds}
                self._lle_lifetime[i]["num_updates"] += 1
                self._lle_lifetime[i]["seconds_total"] += seconds

    def _result(self, i: int) -> dict[str, Any]:
        """Seed i's result in ``Algorithm.train()``'s shape (the keys ``TrainingLoop`` reads)."""
        result: dict[str, Any] = {
            ENV_RUNNER_RESULTS: {NUM_ENV_STEPS_SAMPLED_LIFETIME: self.env.env_steps,
                                 **self.env.stats[i].metrics()},
            NUM_UPDATES_LIFETIME: self.num_updates,
            BUFFER_SIZE: len(self.buffers[i]),
            TIMERS: dict(self._timers),
        }
        if self._updated:
            c = self.counters[i]
            learner = {key: float(self._sums[key][i] / self._counts[key][i])
                       for key in self._sums if self._counts[key][i]}
            learner.update(num_critic_updates=c.critic_updates,
                           num_target_updates=c.target_updates,
                           num_skipped_updates=c.skipped_updates)
            result[LEARNER_RESULTS] = {DEFAULT_MODULE_ID: learner}
        if self._lle_results[i]:
            result["lle"] = {**self._lle_results[i], **self._lle_lifetime[i]}
        return result

    # ---- checkpoints -----------------------------------------------------------------

    def get_state(self, with_buffers: bool) -> dict[str, Any]:
        """Everything a restore needs, as tensors and plain data (``torch.load`` with
        ``weights_only=True`` reads it back); the replay buffers only if ``with_buffers``."""
        state: dict[str, Any] = {
            "seeds": list(self.seeds),
            "params": {k: v.detach().cpu().clone() for k, v in self.stack.params.items()},
            "buffers": {k: v.detach().cpu().clone() for k, v in self.stack.buffers.items()},
            "optimizers": {name: opt.state_dict() for name, opt in self._named_optimizers()},
            "counters": [vars(c).copy() for c in self.counters],
            "num_updates": self.num_updates,
            "lle_updated_at": self.lle_schedule.last if self.lle_schedule else None,
            "generators": {"acting": [g.get_state() for g in self.acting_generators],
                           "update": [g.get_state() for g in self.update_generators]},
            "episodes": [s.state() for s in self.env.stats],
            "env_steps": self.env.env_steps,
            "refilled_steps": self.refilled_steps,
            "lle_results": [dict(r) for r in self._lle_results],
            "lle_lifetime": [dict(r) for r in self._lle_lifetime],
        }
        if with_buffers:
            state["replay"] = [_buffer_state(b) for b in self.buffers]
        return state

    def set_state(self, state: dict[str, Any]) -> None:
        if [int(s) for s in state["seeds"]] != self.seeds:
            raise ValueError(f"checkpoint of seeds {state['seeds']}, this trial's {self.seeds}")
        with torch.no_grad():
            for name, value in state["params"].items():
                self.stack.params[name].copy_(value)
            for name, value in state["buffers"].items():
                self.stack.buffers[name].copy_(value)
        for name, opt in self._named_optimizers():
            opt.load_state_dict(state["optimizers"][name])
        self.counters = [SACCounters(**c) for c in state["counters"]]
        self.num_updates = int(state["num_updates"])
        for gens, saved in ((self.acting_generators, state["generators"]["acting"]),
                            (self.update_generators, state["generators"]["update"])):
            for g, s in zip(gens, saved):
                g.set_state(s)
        for stats, saved in zip(self.env.stats, state["episodes"]):
            stats.load(saved)
        self.env.env_steps = int(state["env_steps"])
        self.refilled_steps = int(state.get("refilled_steps", 0))
        self._lle_results = [dict(r) for r in state["lle_results"]]
        self._lle_lifetime = [dict(r) for r in state["lle_lifetime"]]
        # A restored trial's env loop starts as RLlib's rebuilt env runner does.
        self.env.reset_spaces()
        if "replay" in state:
            for buffer, saved in zip(self.buffers, state["replay"]):
                _load_buffer(buffer, saved)
            if self.lle_schedule:
                self.lle_schedule.last = int(state["lle_updated_at"])
        else:
            # No buffer in the checkpoint: refilled with the restored policy, as
            # BackboneSAC.set_state does.
            self.refill_with_policy = True
            if self.lle_schedule and self.lle_schedule.unit == "updates":
                self.lle_schedule.last = int(state["lle_updated_at"])
            elif self.lle_schedule:
                self.lle_schedule.last = self.config.num_steps_sampled_before_learning_starts

    def _named_optimizers(self) -> list[tuple[str, StackedAdam]]:
        o = self.optimizers
        named = [("critic", o.critic), ("actor", o.actor), ("alpha", o.alpha),
                 ("lle", o.lle), ("auxiliary", o.auxiliary)]
        return [(name, opt) for name, opt in named if opt is not None]

    def stop(self) -> None:
        self.env.close()


def _buffer_state(buffer: TransitionRingBuffer) -> dict[str, Any]:
    state = buffer.get_state()
    state["arrays"] = {k: torch.from_numpy(v) for k, v in state["arrays"].items()}
    return state


def _load_buffer(buffer: TransitionRingBuffer, state: dict[str, Any]) -> None:
    state = dict(state)
    state["arrays"] = {k: v.numpy() for k, v in state["arrays"].items()}
    buffer.set_state(state)
