"""The SAC learner for the shared backbone.

Subclasses RLlib's ``SACTorchLearner`` and overrides the few hooks whose stock behaviour
does not fit (DESIGN.md §4, §7):

* ``configure_optimizers_for_module``: the optimizer split of the backbone. The critic
  optimizer owns the reward encoder and both Q heads (the representation is trained by
  the critic loss); the actor optimizer owns only the actor head (it sees detached
  features); a third owns log(alpha).
* ``_update``: one SAC step per minibatch in CleanRL's order: critic step; every
  ``policy_frequency``-th critic step, ``policy_frequency`` actor and alpha steps; a Polyak
  step of the targets every ``target_network_frequency`` critic steps. RLlib's stock hook
  (``after_gradient_based_update``) does one target update per ``update()`` call, which
  with 1,000 minibatches per call silently turns 1,000 target updates into one.
* ``after_gradient_based_update``: logs the minibatch means once per ``update()`` call
  instead of per minibatch, and skips the stock per-call target update.

Expects ``update(batch=MultiAgentBatch(...), minibatch_size=...)`` with the columns obs,
actions, rewards, new_obs, terminateds (see ``BackboneSAC.training_step``).
"""

from __future__ import annotations

from typing import Any

import torch

from ray.rllib.algorithms.sac.torch.sac_torch_learner import SACTorchLearner
from ray.rllib.core.columns import Columns
from ray.rllib.core.learner.learner import Learner
from ray.rllib.utils.typing import ModuleID

from rllib_models.sac_losses import (
    actor_loss,
    alpha_loss,
    critic_loss,
    polyak_update,
    soft_td_target,
    squashed_gaussian_sample,
)
from rllib_models.sac_module import SACBackboneRLModule

COUNTERS_STATE_KEY = "backbone_sac_counters"


class BackboneSACLearner(SACTorchLearner):
    def build(self) -> None:
        super().build()
        # Per module: SAC steps done, used for the policy and target periods.
        self._num_critic_updates: dict[ModuleID, int] = {}
        self._num_target_updates: dict[ModuleID, int] = {}
        self._num_skipped_updates: dict[ModuleID, int] = {}
        # Minibatch statistics summed as tensors (no host sync on the hot path) and
        # logged once per update() call.
        self._stat_sums: dict[ModuleID, dict[str, torch.Tensor]] = {}
        self._stat_counts: dict[ModuleID, dict[str, int]] = {}

    def configure_optimizers_for_module(self, module_id: ModuleID, config=None) -> None:
        module: SACBackboneRLModule = self._module[module_id].unwrapped()
        for name, params, lr in (
            ("critic", module.critic_parameters(), config.critic_lr),
            ("actor", module.actor_parameters(), config.actor_lr),
            ("alpha", [module.log_alpha], config.alpha_lr),
        ):
            self.register_optimizer(
                module_id=module_id,
                optimizer_name=name,
                optimizer=torch.optim.Adam(params),
                params=params,
                lr_or_lr_schedule=lr,
            )

    def _target_entropy(self, module: SACBackboneRLModule, config) -> float:
        if config.target_entropy in (None, "auto"):
            return -float(module.action_dim)
        return float(config.target_entropy)

    def _update(self, batch: dict[str, Any], **kwargs) -> tuple[dict, dict, dict]:
        loss_per_module = {}
        for module_id, module_batch in batch.items():
            loss_per_module[module_id] = self._sac_step(module_id, module_batch)
        return {}, loss_per_module, {}

    def _sac_step(self, module_id: ModuleID, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """One SAC update on one minibatch; returns the critic loss (detached)."""
        config = self.config.get_config_for_module(module_id)
        module: SACBackboneRLModule = self.module[module_id].unwrapped()
        critic_opt = self.get_optimizer(module_id, "critic")
        obs, actions = batch[Columns.OBS], batch[Columns.ACTIONS]
        rewards, next_obs = batch[Columns.REWARDS], batch[Columns.NEXT_OBS]
        terminateds = batch[Columns.TERMINATEDS]
        stats: dict[str, torch.Tensor] = {}

        # Critic (and, through it, the shared encoder).
        alpha = module.log_alpha.detach().exp()
        with torch.no_grad():
            next_mean, next_log_std = module.policy(module.features(next_obs))
            next_actions, next_logp = squashed_gaussian_sample(next_mean, next_log_std)
            target = soft_td_target(
                rewards, terminateds, module.target_q_min(next_obs, next_actions),
                next_logp, alpha, config.gamma,
            )
        features = module.features(obs)
        q1, q2 = module.q_values(features, actions)
        loss_q = critic_loss(q1, q2, target)
        if not torch.isfinite(loss_q):
            # A NaN/inf reward or an exploded target: skip the step instead of writing
            # NaN into the weights and the Adam moments.
            self._num_skipped_updates[module_id] = self._num_skipped_updates.get(module_id, 0) + 1
            return loss_q.detach()
        critic_opt.zero_grad(set_to_none=True)
        loss_q.backward()
        critic_opt.step()
        n = self._num_critic_updates[module_id] = self._num_critic_updates.get(module_id, 0) + 1
        stats.update(critic_loss=loss_q.detach(), q_mean=q1.detach().mean(),
                     target_q_mean=target.mean())

        # Actor and alpha, delayed (CleanRL's policy_frequency with compensation).
        if n % config.policy_frequency == 0:
            actor_opt = self.get_optimizer(module_id, "actor")
            alpha_opt = self.get_optimizer(module_id, "alpha")
            target_entropy = self._target_entropy(module, config)
            # The critic step's features, detached: the actor never trains the
            # representation, and the (expensive, for attention fusion) forward is reused.
            features = features.detach()
            q_head_params = module.q_head_parameters()
            for _ in range(config.policy_frequency):
                mean, log_std = module.policy(features)
                pi_actions, logp = squashed_gaussian_sample(mean, log_std)
                # Gradients flow into the actor through the actions only.
                for p in q_head_params:
                    p.requires_grad_(False)
                q1_pi, q2_pi = module.q_values(features, pi_actions)
                for p in q_head_params:
                    p.requires_grad_(True)
                loss_pi = actor_loss(logp, torch.min(q1_pi, q2_pi), alpha)
                actor_opt.zero_grad(set_to_none=True)
                loss_pi.backward()
                actor_opt.step()
                if config.autotune_alpha:
                    loss_alpha = alpha_loss(module.log_alpha, logp, target_entropy)
                    alpha_opt.zero_grad(set_to_none=True)
                    loss_alpha.backward()
                    alpha_opt.step()
                    alpha = module.log_alpha.detach().exp()
                    stats["alpha_loss"] = loss_alpha.detach()
            stats.update(actor_loss=loss_pi.detach(), entropy=-logp.detach().mean())
        stats["alpha"] = alpha

        # Targets: one Polyak step per target period, counted in critic updates.
        if n % config.target_network_frequency == 0:
            online, target_params = [], []
            for main_net, target_net in module.get_target_network_pairs():
                online += list(main_net.parameters())
                target_params += list(target_net.parameters())
            polyak_update(online, target_params, config.tau)
            self._num_target_updates[module_id] = self._num_target_updates.get(module_id, 0) + 1

        self._after_sac_step(module_id, module, batch, stats)

        sums = self._stat_sums.setdefault(module_id, {})
        counts = self._stat_counts.setdefault(module_id, {})
        for key, value in stats.items():
            sums[key] = sums[key] + value if key in sums else value
            counts[key] = counts.get(key, 0) + 1
        return loss_q.detach()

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
        for module_id in self._num_critic_updates.keys() | self._num_skipped_updates.keys():
            sums = self._stat_sums.get(module_id, {})
            counts = self._stat_counts.get(module_id, {})
            means = {k: (v / counts[k]).item() for k, v in sums.items()}
            self.metrics.log_dict(means, key=module_id, window=1)
            # Lifetime counters: reduced by max, so the iteration reports the latest.
            self.metrics.log_dict(
                {
                    "num_critic_updates": self._num_critic_updates.get(module_id, 0),
                    "num_target_updates": self._num_target_updates.get(module_id, 0),
                    "num_skipped_updates": self._num_skipped_updates.get(module_id, 0),
                },
                key=module_id,
                reduce="max",
            )
        self._stat_sums.clear()
        self._stat_counts.clear()

    def get_state(self, *args, **kwargs) -> dict:
        state = super().get_state(*args, **kwargs)
        state[COUNTERS_STATE_KEY] = {
            "critic": dict(self._num_critic_updates),
            "target": dict(self._num_target_updates),
            "skipped": dict(self._num_skipped_updates),
        }
        return state

    def set_state(self, state: dict) -> None:
        counters = state.get(COUNTERS_STATE_KEY)
        if counters:
            self._num_critic_updates = dict(counters["critic"])
            self._num_target_updates = dict(counters["target"])
            self._num_skipped_updates = dict(counters["skipped"])
        super().set_state({k: v for k, v in state.items() if k != COUNTERS_STATE_KEY})
