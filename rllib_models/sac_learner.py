"""The SAC learner for the shared backbone.

Subclasses RLlib's ``SACTorchLearner`` and overrides the few hooks whose stock behaviour
does not fit (docs/design.md §4, §7):

* ``configure_optimizers_for_module``: the optimizer split of the backbone. The critic
  optimizer owns the reward encoder and both Q heads (the representation is trained by
  the critic loss); the actor optimizer owns only the actor head (it sees detached
  features); a third owns log(alpha); a fourth ("auxiliary") a method's auxiliary loss's
  parameters when the loss has its own learning rate (else the critic optimizer has them).
* ``_update``: one SAC step per minibatch (``rllib_models.sac_update.sac_update``, in
  CleanRL's order), including a Polyak step of the targets every
  ``target_network_frequency`` critic steps. RLlib's stock hook
  (``after_gradient_based_update``) does one target update per ``update()`` call, which
  with 1,000 minibatches per call silently turns 1,000 target updates into one.
* ``after_gradient_based_update``: logs the minibatch means once per ``update()`` call
  instead of per minibatch, and skips the stock per-call target update.

Expects ``update(batch=MultiAgentBatch(...), minibatch_size=...)`` with the columns obs,
actions, rewards, new_obs, terminateds (see ``BackboneSAC.training_step``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ray.rllib.algorithms.sac.torch.sac_torch_learner import SACTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import Learner
from ray.rllib.policy.sample_batch import MultiAgentBatch
from ray.rllib.utils.metrics import NUM_ENV_STEPS_SAMPLED_LIFETIME
from ray.rllib.utils.typing import ModuleID

from rllib_models.aux_losses import AuxiliaryLossError
from rllib_models.sac_module import SACBackboneRLModule
from rllib_models.sac_update import (
    EAGER,
    SACCounters,
    SACHyperparameters,
    SACOptimizers,
    compiled_objectives,
    make_adam,
    sac_update,
)

COUNTERS_STATE_KEY = "backbone_sac_counters"
#: The columns one SAC step reads (docs/design.md §7 batches carry exactly these).
_SAC_COLUMNS = (Columns.OBS, Columns.ACTIONS, Columns.REWARDS, Columns.NEXT_OBS,
                Columns.TERMINATEDS)


def target_entropy_of(module: SACBackboneRLModule, config) -> float:
    """The entropy target: -|A| for None or "auto", else the configured value."""
    if config.target_entropy in (None, "auto"):
        return -float(module.action_dim)
    return float(config.target_entropy)


def optimizer_groups(module: SACBackboneRLModule, config) -> list[tuple[str, list, float]]:
    """(name, parameters, learning rate) of each optimizer of the backbone's update: the
    critic (representation, Q heads and an auxiliary loss's networks unless it has its own
    rate), the actor head, log(alpha), an auxiliary loss's own, and SAC-LLE's "lle" (the LLE
    encoder and decoder A at lr_z). The RLlib learner registers these; the batched-seed
    learner (``rllib_models.seed_batch``) stacks them, so the split is defined once."""
    groups = [
        ("critic", module.critic_parameters(), config.critic_lr),
        ("actor", module.actor_parameters(), config.actor_lr),
        ("alpha", [module.log_alpha], config.alpha_lr),
    ]
    auxiliary = getattr(module, "auxiliary", None)
    if auxiliary is not None and auxiliary.lr is not None and module.auxiliary_parameters():
        groups.append(("auxiliary", module.auxiliary_parameters(), auxiliary.lr))
    if getattr(config, "lle", None) and hasattr(module, "lle_parameters"):
        groups.append(("lle", module.lle_parameters(), config.lle["lr_z"]))
    return groups


def sac_hyperparameters(module: SACBackboneRLModule, config) -> SACHyperparameters:
    """The update's settings of ``config`` (a ``BackboneSACConfig``) for ``module``."""
    lle = getattr(config, "lle", None)
    return SACHyperparameters(
        gamma=config.gamma, tau=config.tau, policy_frequency=config.policy_frequency,
        target_network_frequency=config.target_network_frequency,
        target_entropy=target_entropy_of(module, config),
        autotune_alpha=config.autotune_alpha,
        auxiliary_weight=config.auxiliary_weight,
        lambda_rec=lle["lambda_rec"] if lle else 0.0,
    )


class BackboneSACLearner(SACTorchLearner):
    def build(self) -> None:
        super().build()
        # Per module: lifetime counters (the policy and target periods count critic
        # updates), and the update's settings and optimizers, resolved on first use.
        self._counters: dict[ModuleID, SACCounters] = {}
        self._hyperparameters: dict[ModuleID, SACHyperparameters] = {}
        self._optimizers: dict[ModuleID, SACOptimizers] = {}
        # Minibatch statistics summed as tensors (no host sync on the hot path) and
        # logged once per update() call.
        self._stat_sums: dict[ModuleID, dict[str, torch.Tensor]] = {}
        self._stat_counts: dict[ModuleID, dict[str, int]] = {}
        # The update's loss functions: compiled with torch.compile if the config asks.
        self._objectives = (compiled_objectives() if getattr(self.config, "compile_update", False)
                            else EAGER)
        # Env steps sampled when the current update() call began (for error lines).
        self._env_steps: int | None = None

    def configure_optimizers_for_module(self, module_id: ModuleID, config=None) -> None:
        module: SACBackboneRLModule = self._module[module_id].unwrapped()
        for name, params, lr in optimizer_groups(module, config):
            self.register_optimizer(
                module_id=module_id,
                optimizer_name=name,
                optimizer=make_adam(params, lr),
                params=params,
                lr_or_lr_schedule=lr,
            )

    def _update(self, batch: dict[str, Any], **kwargs) -> tuple[dict, dict, dict]:
        loss_per_module = {}
        for module_id, module_batch in batch.items():
            loss_per_module[module_id] = self._sac_step(module_id, module_batch)
        return {}, loss_per_module, {}

    def _sac_step(self, module_id: ModuleID, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """One SAC update on one minibatch (rllib_models.sac_update); returns the critic loss."""
        config = self.config.get_config_for_module(module_id)
        module: SACBackboneRLModule = self.module[module_id].unwrapped()
        if module_id not in self._hyperparameters:
            self._hyperparameters[module_id] = self._update_hyperparameters(module, config)
            self._optimizers[module_id] = self._update_optimizers(module_id, module)
        counters = self._counters.setdefault(module_id, SACCounters())
        try:
            stats = sac_update(
                module, self._optimizers[module_id], self._hyperparameters[module_id], counters,
                batch[Columns.OBS], batch[Columns.ACTIONS], batch[Columns.REWARDS],
                batch[Columns.NEXT_OBS], batch[Columns.TERMINATEDS],
                objectives=self._objectives,
            )
        except AuxiliaryLossError as err:
            at = f"env step {self._env_steps:,}, " if self._env_steps is not None else ""
            raise AuxiliaryLossError(
                f"{err} (at {at}critic update {counters.critic_updates + 1:,})") from None
        if not stats:
            return torch.tensor(float("nan"))
        self._after_sac_step(module_id, module, batch, stats)
        sums = self._stat_sums.setdefault(module_id, {})
        counts = self._stat_counts.setdefault(module_id, {})
        for key, value in stats.items():
            sums[key] = sums[key] + value if key in sums else value
            counts[key] = counts.get(key, 0) + 1
        return stats["critic_loss"]

    def _update_hyperparameters(self, module: SACBackboneRLModule, config) -> SACHyperparameters:
        return sac_hyperparameters(module, config)

    def _update_optimizers(self, module_id: ModuleID, module: SACBackboneRLModule) -> SACOptimizers:
        names = self.get_optimizers_for_module(module_id)
        return SACOptimizers(
            critic=self.get_optimizer(module_id, "critic"),
            actor=self.get_optimizer(module_id, "actor"),
            alpha=self.get_optimizer(module_id, "alpha"),
            auxiliary=(self.get_optimizer(module_id, "auxiliary")
                       if any(name == "auxiliary" for name, _ in names) else None),
        )

    def _after_sac_step(
        self,
        module_id: ModuleID,
        module: SACBackboneRLModule,
        batch: dict[str, torch.Tensor],
        stats: dict[str, torch.Tensor],
    ) -> None:
        """Hook for representation objectives that step once per SAC update (SAC-LLE's
        L_rec step, auxiliary-loss baselines); add scalar tensors to ``stats``."""

    def after_gradient_based_update(self, *, timesteps: dict[str, Any]) -> None:
        # Learner's hook (lr schedules), deliberately not DQNLearner's per-call target
        # update: ours runs per minibatch in _sac_step.
        Learner.after_gradient_based_update(self, timesteps=timesteps)

    def flush_stats(self) -> None:
        """Log the means of the minibatch statistics since the last flush, and the
        lifetime counters, into ``self.metrics`` (one host sync per statistic)."""
        for module_id, counters in self._counters.items():
            sums = self._stat_sums.get(module_id, {})
            counts = self._stat_counts.get(module_id, {})
            means = {k: (v / counts[k]).item() for k, v in sums.items()}
            self.metrics.log_dict(means, key=module_id, window=1)
            # Lifetime counters: reduced by max, so the iteration reports the latest.
            self.metrics.log_dict(
                {
                    "num_critic_updates": counters.critic_updates,
                    "num_target_updates": counters.target_updates,
                    "num_skipped_updates": counters.skipped_updates,
                },
                key=module_id,
                reduce="max",
            )
        self._stat_sums.clear()
        self._stat_counts.clear()

    def update(self, *args: Any, **kwargs: Any):
        """``Learner.update``, with a direct path for docs/design.md §7's ready batches.

        For a numpy ``MultiAgentBatch`` split into minibatches in order (one epoch, no
        shuffle), the batch is converted to tensors once and sliced into contiguous
        minibatches, skipping RLlib's per-minibatch iterator, batch checks and metric
        logging; the SAC step per minibatch is the same ``_update``. Anything else goes
        through RLlib's ``update``. Statistics are flushed when the caller asks for
        reduced results (``_no_metrics_reduce`` False) or calls ``flush_stats``.
        """
        self._env_steps = (kwargs.get("timesteps") or {}).get(NUM_ENV_STEPS_SAMPLED_LIFETIME)
        training_data = kwargs.get("training_data")
        batch = kwargs.get("batch", training_data.batch if training_data is not None else None)
        minibatch_size = kwargs.get("minibatch_size")
        direct = (
            not args and isinstance(batch, MultiAgentBatch) and minibatch_size
            and kwargs.get("num_epochs", 1) == 1
            and not kwargs.get("shuffle_batch_per_epoch", False)
            and (training_data is None or training_data.episodes is None)
        )
        if not direct:
            result = super().update(*args, **kwargs)
            if not kwargs.get("_no_metrics_reduce", False):
                self.flush_stats()
                return self.metrics.reduce()
            return result
        self._check_is_built()
        timesteps = kwargs.get("timesteps") or {}
        self.before_gradient_based_update(timesteps=timesteps)
        self._weights_seq_no += 1
        for module_id, columns in batch.policy_batches.items():
            tensors = {key: self._to_device(columns[key]) for key in _SAC_COLUMNS}
            n = len(tensors[Columns.REWARDS])
            for start in range(0, n - minibatch_size + 1, minibatch_size):
                self._sac_step(module_id, {k: v[start:start + minibatch_size]
                                           for k, v in tensors.items()})
        self._log_steps_trained_metrics(batch)
        self.after_gradient_based_update(timesteps=timesteps)
        if kwargs.get("_no_metrics_reduce", False):
            return None
        self.flush_stats()
        return self.metrics.reduce()

    def _to_device(self, column) -> torch.Tensor:
        """A numpy column of a whole update() call's batch -> a tensor on the learner's
        device, moved once (then sliced into minibatches). For a GPU it goes through pinned
        host memory, so the copy is one asynchronous DMA transfer the updates queue behind."""
        tensor = torch.from_numpy(np.asarray(column))
        if self._device.type == "cpu":
            return tensor
        return tensor.pin_memory().to(self._device, non_blocking=True)

    def get_state(self, *args, **kwargs) -> dict:
        state = super().get_state(*args, **kwargs)
        state[COUNTERS_STATE_KEY] = {mid: vars(c).copy() for mid, c in self._counters.items()}
        return state

    def set_state(self, state: dict) -> None:
        counters = state.get(COUNTERS_STATE_KEY)
        if counters is not None:
            self._counters = {mid: SACCounters(**c) for mid, c in counters.items()}
        super().set_state({k: v for k, v in state.items() if k != COUNTERS_STATE_KEY})
