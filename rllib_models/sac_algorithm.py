"""SAC on the shared backbone with the data path of docs/design.md §7.

``BackboneSAC.training_step`` samples env steps with RLlib's env runners, writes them into
the array-backed ``TransitionRingBuffer``, samples the protocol's minibatches in one call
and hands them to the learner as one ready batch
(``learner_group.update(batch=..., minibatch_size=...)``): no ``EpisodeReplayBuffer`` and
no per-transition episode objects on the hot path.

The protocol:

* warm-up (once): ``learning_starts`` env steps with uniform-random actions, no updates;
* then cycles: ``train_every`` env steps with the current policy, followed by
  ``gradient_steps`` SAC updates of ``batch_size`` each, the LLE updates that fell due
  (``rllib_models.lle_schedule``: counted in SAC updates, an LLE update runs right after
  every interval-th one, splitting the cycle's learner call there; or counted in env steps,
  after the cycle's updates), and a weight sync to remote env runners (a local one shares
  the learner's weights). The default protocol is 1 step / 1 update; the robosuite protocol
  2,500 / 1,000.

One ``training_step`` call runs ``cycles_per_training_step`` cycles and reduces the metrics
once (the builder sets one iteration's worth).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch

from ray.rllib.algorithms.sac import SAC, SACConfig
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.core.rl_module.multi_rl_module import MultiRLModule
from ray.rllib.core.rl_module.rl_module import RLModuleSpec
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from ray.rllib.connectors.common.batch_individual_items import BatchIndividualItems
from ray.rllib.utils.metrics import (
    ENV_RUNNER_RESULTS,
    ENV_RUNNER_SAMPLING_TIMER,
    LEARNER_RESULTS,
    NUM_ENV_STEPS_SAMPLED_LIFETIME,
    TIMERS,
)

from rllib_models.env_runner_connectors import (
    LatestObservationsToTensor,
    SquashedGaussianToEnvActions,
)
from rllib_models.lle_connector import (
    LLE_NEIGHBOUR_MASK,
    LLE_NEIGHBOUR_OBS,
    AddLLENeighbourColumns,
)
from rllib_models.lle_schedule import LLESchedule
from rllib_models.replay_buffer import TransitionRingBuffer
from rllib_models.sac_learner import BackboneSACLearner
from rllib_models.sac_lle_learner import SACLLELearner
from rllib_models.sac_lle_module import SACLLERLModule
from rllib_models.sac_module import SACBackboneRLModule, VanillaSACRLModule
from rllib_models.second_encoder_module import SecondEncoderRLModule

NUM_UPDATES_LIFETIME = "num_sac_updates_lifetime"
#: Env steps sampled only to refill an empty replay buffer after a restore, over the run's
#: lifetime: not the run's env steps (a restore must not change what a run measures), so
#: the training loop subtracts them from the env runners' count.
REFILLED_ENV_STEPS = "num_env_steps_refilled_lifetime"
BUFFER_SIZE = "replay_buffer_size"


class BackboneSACConfig(SACConfig):
    """``SACConfig`` plus the protocol fields of the paper's table.

    New ``training()`` arguments:
        train_every: env steps collected per cycle.
        gradient_steps: SAC updates per cycle.
        policy_frequency: actor/alpha period in critic updates (with compensation).
        target_network_frequency: Polyak period in critic updates.
        buffer_capacity: transitions kept in the ring buffer.
        autotune_alpha: learn alpha (else keep ``initial_alpha``).
        lle: SAC-LLE's settings (switches to the SAC-LLE module and learner).
        auxiliary_weight: weight of a baseline's auxiliary loss in the critic loss.
    ``num_steps_sampled_before_learning_starts`` is the random warm-up length;
    ``torch_threads``, ``cycles_per_training_step`` and ``compile_update`` are plain
    attributes.
    """

    def __init__(self, algo_class: type | None = None):
        super().__init__(algo_class=algo_class or BackboneSAC)
        self.train_every = 1
        self.gradient_steps = 1
        self.policy_frequency = 1
        self.target_network_frequency = 1
        self.buffer_capacity = 1_000_000
        self.autotune_alpha = True
        # torch intra-op threads in each env-runner process (set by a callback).
        self.torch_threads = 1
        # Protocol cycles per training_step() call (see BackboneSAC.training_step).
        self.cycles_per_training_step = 1
        # torch.compile the update's loss functions (rllib_models.sac_update).
        self.compile_update = False
        # SAC-LLE settings (None = plain SAC): window, lr_w, lr_z, eps_w, eps_z, n_max_w,
        # n_max_z, lambda_rec, w_solver, closed_form_reg, batch_size, update_interval,
        # update_interval_unit.
        self.lle: dict[str, Any] | None = None
        # Weight of a method's auxiliary loss in the critic loss (if the module has one,
        # see rllib_models.aux_losses).
        self.auxiliary_weight = 1.0
        # The stock EpisodeReplayBuffer is not created (our ring buffer replaces it).
        self.replay_buffer_config = {
            "type": "EpisodeReplayBuffer",
            "capacity": 1,
            "no_local_replay_buffer": True,
        }
        # RLlib's default target update (per update() call) is replaced by ours.
        self.target_network_update_freq = 0
        # The env runners use the lean connectors of rllib_models.env_runner_connectors
        # instead of RLlib's general default pipelines (see build_*_connector below).
        self.add_default_connectors_to_env_to_module_pipeline = False
        self.add_default_connectors_to_module_to_env_pipeline = False

    def training(
        self,
        *,
        train_every: int | None = None,
        gradient_steps: int | None = None,
        policy_frequency: int | None = None,
        target_network_frequency: int | None = None,
        buffer_capacity: int | None = None,
        autotune_alpha: bool | None = None,
        lle: dict[str, Any] | None = None,
        auxiliary_weight: float | None = None,
        **kwargs: Any,
    ) -> "BackboneSACConfig":
        super().training(**kwargs)
        for name, value in (
            ("train_every", train_every),
            ("gradient_steps", gradient_steps),
            ("policy_frequency", policy_frequency),
            ("target_network_frequency", target_network_frequency),
            ("buffer_capacity", buffer_capacity),
            ("autotune_alpha", autotune_alpha),
            ("lle", lle),
            ("auxiliary_weight", auxiliary_weight),
        ):
            if value is not None:
                setattr(self, name, value)
        return self

    def get_default_learner_class(self) -> type[BackboneSACLearner]:
        return SACLLELearner if self.lle else BackboneSACLearner

    def get_default_rl_module_spec(self) -> RLModuleSpec:
        if self.lle:
            return RLModuleSpec(module_class=SACLLERLModule)
        if self.model_config.get("architecture") == "vanilla":
            return RLModuleSpec(module_class=VanillaSACRLModule)
        if self.model_config.get("second_encoder_fusion"):
            return RLModuleSpec(module_class=SecondEncoderRLModule)
        return RLModuleSpec(module_class=SACBackboneRLModule)

    def build_env_to_module_connector(self, env=None, spaces=None, device=None):
        pipeline = super().build_env_to_module_connector(env=env, spaces=spaces, device=device)
        pipeline.append(LatestObservationsToTensor())
        return pipeline

    def build_module_to_env_connector(self, env=None, spaces=None):
        pipeline = super().build_module_to_env_connector(env=env, spaces=spaces)
        pipeline.append(SquashedGaussianToEnvActions())
        return pipeline

    def build_learner_connector(self, input_observation_space, input_action_space, device=None):
        pipeline = super().build_learner_connector(
            input_observation_space=input_observation_space,
            input_action_space=input_action_space,
            device=device,
        )
        if self.lle:
            # Before batching, so the episodes path adds per-episode items in the same order
            # as the observations (docs/design.md §7 batch path: the learner calls it itself).
            pipeline.insert_before(
                BatchIndividualItems,
                AddLLENeighbourColumns(
                    window=self.lle["window"], w_solver=self.lle["w_solver"],
                    lr_w=self.lle["lr_w"], eps_w=self.lle["eps_w"], n_max_w=self.lle["n_max_w"],
                    closed_form_reg=self.lle["closed_form_reg"],
                ),
            )
        return pipeline

    def validate(self) -> None:
        super().validate()
        for name in ("train_every", "gradient_steps", "policy_frequency",
                     "target_network_frequency", "buffer_capacity", "cycles_per_training_step"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


class BackboneSAC(SAC):
    @classmethod
    def get_default_config(cls) -> BackboneSACConfig:
        return BackboneSACConfig()

    def setup(self, config: BackboneSACConfig) -> None:
        super().setup(config)
        obs_space, action_space = self._spaces()
        if not (np.all(np.isfinite(action_space.low)) and np.all(np.isfinite(action_space.high))):
            raise ValueError(
                "SAC needs a bounded Box action space (its tanh policy is rescaled to the "
                f"bounds); got low={action_space.low}, high={action_space.high}"
            )
        self._action_low = action_space.low.astype(np.float32)
        self._action_high = action_space.high.astype(np.float32)
        self.replay = TransitionRingBuffer(
            capacity=config.buffer_capacity,
            obs_dim=int(np.prod(obs_space.shape)),
            action_dim=int(np.prod(action_space.shape)),
            seed=config.seed,
        )
        self._num_updates = 0
        self._lle_schedule = self._new_lle_schedule() if config.lle else None
        # True after a restore without the buffer: the warm-up refill acts with the policy.
        self._refill_with_policy = False
        # Env steps of such refills, over the run's lifetime (checkpointed).
        self._refilled_steps = 0
        # (env-runner parameter, learner parameter) pairs copied after each cycle when the
        # learner runs on another device in this process (see below); else empty.
        self._weight_copies: list[tuple[Any, Any]] = []
        self._weights_shared = self._share_weights_with_local_env_runner()

    def _share_weights_with_local_env_runner(self) -> bool:
        """Where the learner and the only env runner live in this process, make the env
        runner's inference module use the learner's parameter tensors, so the policy that
        acts is always the one just trained and no weight sync is needed.

        The measured alternative, ``sync_weights`` after every update, cost 12% of a UTD-1
        training step here (most of it a ``ray.put`` of the weights). Optimizers and
        ``load_state_dict`` update parameters in place, so the sharing survives training
        and checkpoint restores. With the learner on a GPU (``sac.device``) the env runner
        keeps acting on the CPU: its parameters are then refreshed by an in-place device ->
        host copy after each cycle (``_weight_copies``), still without ``ray.put``.
        """
        runner = self.env_runner_group.local_env_runner
        if self.env_runner_group.num_remote_workers() > 0 or runner is None or runner.module is None:
            return False
        if not self.learner_group.is_local:
            return False
        (learner_module,) = [r.get() for r in self.learner_group.foreach_learner(
            lambda learner: learner.module[DEFAULT_MODULE_ID].unwrapped())]
        env_module = runner.module
        if isinstance(env_module, MultiRLModule):
            env_module = env_module[DEFAULT_MODULE_ID]
        env_module = env_module.unwrapped()
        learner_params = dict(learner_module.named_parameters())
        pairs = [(param, learner_params[name]) for name, param in env_module.named_parameters()]
        if any(p.device != q.device for p, q in pairs):
            self._weight_copies = pairs
            self._copy_weights()
            return True
        for param, learner_param in pairs:
            param.data = learner_param.data
        return True

    def _copy_weights(self) -> None:
        """Learner (GPU) -> local env runner (CPU) parameters, in place (one copy each)."""
        with torch.no_grad():
            for env_param, learner_param in self._weight_copies:
                env_param.copy_(learner_param)

    def _new_lle_schedule(self) -> LLESchedule:
        """Counting starts at update 0, or after the random warm-up's env steps."""
        lle = self.config.lle
        unit = lle.get("update_interval_unit", "updates")
        start = 0 if unit == "updates" else self.config.num_steps_sampled_before_learning_starts
        return LLESchedule(interval=lle["update_interval"], unit=unit, last=start)

    def _spaces(self):
        if self.env_runner is not None:
            spaces = self.env_runner.get_spaces()
        else:
            spaces = self.env_runner_group.foreach_env_runner(
                lambda er: er.get_spaces(), remote_worker_ids=[1], local_env_runner=False
            )[0]
        return spaces[DEFAULT_MODULE_ID]

    def _sample(self, num_steps: int, random_actions: bool) -> int:
        """Collect about ``num_steps`` env steps into the ring buffer; returns how many.
        The env runners' metrics stay with them until ``_collect_metrics``."""
        group = self.env_runner_group
        if group.num_remote_workers() == 0:
            episodes = group.local_env_runner.sample(
                num_timesteps=num_steps, random_actions=random_actions)
        else:
            per_runner = math.ceil(num_steps / group.num_remote_workers())
            episodes = [e for sampled in group.foreach_env_runner(
                lambda er: er.sample(num_timesteps=per_runner, random_actions=random_actions),
                local_env_runner=False,
                timeout_seconds=self.config.sample_timeout_s,
            ) for e in sampled]
        bounds = (self._action_low, self._action_high) if random_actions else (None, None)
        return self.replay.add_episodes(episodes, *bounds)

    def _collect_metrics(self, learner_updated: bool) -> None:
        """Reduce the env runners' and the learner's metrics of this training step once
        and merge them into the algorithm's (per cycle, this cost ~5% of a UTD-1 step)."""
        group = self.env_runner_group
        if group.num_remote_workers() == 0:
            runner_metrics = [group.local_env_runner.get_metrics()]
        else:
            runner_metrics = group.foreach_env_runner(
                lambda er: er.get_metrics(), local_env_runner=False,
                timeout_seconds=self.config.sample_timeout_s)
        self.metrics.aggregate(runner_metrics, key=ENV_RUNNER_RESULTS)
        if learner_updated:
            def reduce(learner):
                learner.flush_stats()
                return learner.metrics.reduce()

            learner_results = [r.get() for r in self.learner_group.foreach_learner(reduce)]
            self.metrics.aggregate(learner_results, key=LEARNER_RESULTS)
        self.metrics.log_value(NUM_UPDATES_LIFETIME, self._num_updates, reduce="max")
        self.metrics.log_value(REFILLED_ENV_STEPS, self._refilled_steps, reduce="max")
        self.metrics.log_value(BUFFER_SIZE, len(self.replay), window=1)

    def _train_batch(self, num_items: int) -> MultiAgentBatch:
        sampled = self.replay.sample(num_items)
        columns = SampleBatch(
            {
                Columns.OBS: sampled.obs,
                Columns.ACTIONS: sampled.actions,
                Columns.REWARDS: sampled.rewards,
                Columns.NEXT_OBS: sampled.next_obs,
                Columns.TERMINATEDS: sampled.terminateds,
            }
        )
        return MultiAgentBatch({DEFAULT_MODULE_ID: columns}, env_steps=num_items)

    def training_step(self) -> None:
        """The warm-up, or ``cycles_per_training_step`` protocol cycles.

        A cycle is exactly the protocol's (``train_every`` env steps with the current
        policy, then ``gradient_steps`` updates, then LLE updates that fell due, then a
        weight sync unless the weights are shared); running several per call only
        amortises RLlib's per-call metric reductions over them.
        """
        config: BackboneSACConfig = self.config
        warmup_left = config.num_steps_sampled_before_learning_starts - self.replay.num_added
        if warmup_left > 0:
            with self.metrics.log_time((TIMERS, ENV_RUNNER_SAMPLING_TIMER)):
                sampled = self._sample(warmup_left, random_actions=not self._refill_with_policy)
            if self._refill_with_policy:
                self._refilled_steps += sampled
            self._collect_metrics(learner_updated=False)
            return

        sample_s = update_s = 0.0
        for _ in range(config.cycles_per_training_step):
            t0 = time.perf_counter()
            self._sample(config.train_every, random_actions=False)
            t1 = time.perf_counter()
            remaining = config.gradient_steps
            while remaining > 0:
                # Counted in SAC updates, an LLE update falls due after a given update: the
                # cycle's updates are split there (one learner call per piece).
                until = self._lle_schedule.updates_until_due(self._num_updates) \
                    if self._lle_schedule else None
                n = remaining if until is None else min(remaining, until)
                self.learner_group.update(
                    batch=self._train_batch(n * config.train_batch_size_per_learner),
                    minibatch_size=config.train_batch_size_per_learner,
                    num_epochs=1,
                    shuffle_batch_per_epoch=False,
                    timesteps={NUM_ENV_STEPS_SAMPLED_LIFETIME: self.replay.num_added},
                    _no_metrics_reduce=True,
                )
                self._num_updates += n
                remaining -= n
                if self._lle_schedule and self._lle_schedule.unit == "updates":
                    self._lle_updates_due()
            if self._lle_schedule and self._lle_schedule.unit == "env_steps":
                self._lle_updates_due()
            if self._weight_copies:
                self._copy_weights()
            elif not self._weights_shared:
                self.env_runner_group.sync_weights(
                    from_worker_or_learner_group=self.learner_group, inference_only=True)
            sample_s += t1 - t0
            update_s += time.perf_counter() - t1
        # Seconds per training step spent sampling and updating (incl. LLE updates).
        self.metrics.log_value((TIMERS, "cycles_sampling_s"), sample_s, window=1)
        self.metrics.log_value((TIMERS, "cycles_update_s"), update_s, window=1)
        self._collect_metrics(learner_updated=True)

    def _lle_updates_due(self) -> None:
        """Algorithm 1: the LLE_Updates due (every ``update_interval`` SAC updates or env
        steps, ``rllib_models.lle_schedule``), each on a fresh minibatch of ``batch_size``
        states with their temporal neighbours."""
        lle = self.config.lle
        due = self._lle_schedule.take_due(updates=self._num_updates,
                                          env_steps=self.replay.num_added)
        for _ in range(due):
            sampled = self.replay.sample(lle["batch_size"])
            neighbour_obs, mask = self.replay.neighbours(sampled.indices, lle["window"])
            batch = {Columns.OBS: sampled.obs, LLE_NEIGHBOUR_OBS: neighbour_obs,
                     LLE_NEIGHBOUR_MASK: mask}
            # One local learner (num_learners=0), so one result.
            results = [r.get() for r in self.learner_group.foreach_learner(
                lambda learner: learner.lle_update(batch=batch)
            )]
            self.metrics.log_dict(results[0], key="lle", window=1)
            self.metrics.log_value(("lle", "num_updates"), 1, reduce="lifetime_sum")
            self.metrics.log_value(("lle", "seconds_total"), results[0]["seconds"],
                                   reduce="lifetime_sum")

    def get_state(self, *args, **kwargs) -> dict:
        state = super().get_state(*args, **kwargs)
        state["num_sac_updates"] = self._num_updates
        state["refilled_env_steps"] = self._refilled_steps
        if self._lle_schedule:
            state["lle_updated_at"] = self._lle_schedule.last
        if self.config.get("store_buffer_in_checkpoints"):
            state["transition_buffer"] = self.replay.get_state()
        return state

    def set_state(self, state: dict) -> None:
        super().set_state(state)
        if self._weight_copies:  # restored in place on the learner's device: refresh the CPU copy
            self._copy_weights()
        self._num_updates = state.get("num_sac_updates", self._num_updates)
        self._refilled_steps = state.get("refilled_env_steps", self._refilled_steps)
        schedule = self._lle_schedule
        if "transition_buffer" in state:
            self.replay.set_state(state["transition_buffer"])
            if schedule:
                schedule.last = state.get("lle_updated_at", schedule.last)
        elif "num_sac_updates" in state:
            # A checkpoint without the buffer (store_buffer_in_checkpoints=False): the
            # buffer starts empty and is refilled with `learning_starts` env steps of the
            # restored policy (not uniform-random actions: the policy is trained), then
            # updates resume. The refill is not the run's env steps (REFILLED_ENV_STEPS), so
            # the run ends with the updates an uninterrupted one has at the same env steps.
            # The LLE schedule counts the new buffer's steps, as at setup.
            self._refill_with_policy = True
            if schedule and schedule.unit == "updates":
                # The update count is restored, so the schedule continues where it was.
                schedule.last = state.get("lle_updated_at", schedule.last)
            elif schedule:
                schedule.last = self.config.num_steps_sampled_before_learning_starts
