"""SAC's update step on the shared backbone, as a pure function of (module, optimizers,
batch): the learner calls it once per minibatch, the plain-torch reference loop in
``benchmarks/`` calls it directly, so the two compute exactly the same thing.

Order (CleanRL's ``sac_continuous_action.py``): critic step (which also trains the state
representation); every ``policy_frequency``-th critic step, ``policy_frequency`` actor and
alpha steps on the critic step's detached features; a Polyak step of the targets every
``target_network_frequency`` critic steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from rllib_models.sac_losses import (
    actor_loss,
    alpha_loss,
    critic_loss,
    polyak_update,
    soft_td_target,
    squashed_gaussian_sample,
)


@dataclass(frozen=True)
class SACHyperparameters:
    gamma: float
    tau: float
    policy_frequency: int
    target_network_frequency: int
    target_entropy: float
    autotune_alpha: bool
    auxiliary_weight: float = 1.0


@dataclass
class SACOptimizers:
    critic: torch.optim.Optimizer  # representation + Q heads
    actor: torch.optim.Optimizer  # actor head only
    alpha: torch.optim.Optimizer  # log(alpha)


@dataclass
class SACCounters:
    """Lifetime counts; the policy and target periods are counted in critic updates."""

    critic_updates: int = 0
    target_updates: int = 0
    skipped_updates: int = 0


def make_adam(params: list[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel: the same update as the default implementation, 2.3x
    faster per step on this CPU for the backbone's tensors (0.36 vs 0.83 ms per critic
    step, torch 2.13), which matters when three to four optimizers step per update."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def target_network_parameters(module) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    online, target = [], []
    for main_net, target_net in module.get_target_network_pairs():
        online += list(main_net.parameters())
        target += list(target_net.parameters())
    return online, target


def sac_update(
    module,
    optimizers: SACOptimizers,
    hp: SACHyperparameters,
    counters: SACCounters,
    obs: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    next_obs: torch.Tensor,
    terminateds: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """One SAC update on one minibatch (obs/next_obs [B, D], actions [B, A] in [-1, 1],
    rewards/terminateds [B]). Returns detached scalar statistics; an empty dict if the
    step was skipped because the critic loss was not finite (NaN rewards, exploded
    targets), in which case nothing was written to the weights or the Adam moments."""
    stats: dict[str, torch.Tensor] = {}
    alpha = module.log_alpha.detach().exp()
    with torch.no_grad():
        next_mean, next_log_std = module.policy(module.features(next_obs))
        next_actions, next_logp = squashed_gaussian_sample(next_mean, next_log_std)
        target = soft_td_target(
            rewards, terminateds, module.target_q_min(next_obs, next_actions),
            next_logp, alpha, hp.gamma,
        )
    features = module.features(obs)
    q1, q2 = module.q_values(features, actions)
    loss_q = critic_loss(q1, q2, target)
    loss = loss_q
    auxiliary = getattr(module, "auxiliary", None)
    if auxiliary is not None:  # a baseline's auxiliary loss on z = e_r(x), added here
        aux_loss, aux_stats = auxiliary(module=module, z=features, obs=obs, actions=actions,
                                        rewards=rewards, next_obs=next_obs)
        loss = loss_q + hp.auxiliary_weight * aux_loss
        stats.update(aux_stats)
    if not torch.isfinite(loss):
        counters.skipped_updates += 1
        return {}
    optimizers.critic.zero_grad(set_to_none=True)
    loss.backward()
    optimizers.critic.step()
    if auxiliary is not None:
        auxiliary.after_update(module)
    counters.critic_updates += 1
    n = counters.critic_updates
    stats.update(critic_loss=loss_q.detach(), q_mean=q1.detach().mean(),
                 target_q_mean=target.mean())

    if n % hp.policy_frequency == 0:
        # The critic step's features, detached: the actor never trains the representation,
        # and the (for attention fusion, expensive) forward pass is reused.
        features = features.detach()
        q_head_params = module.q_head_parameters()
        for _ in range(hp.policy_frequency):
            mean, log_std = module.policy(features)
            pi_actions, logp = squashed_gaussian_sample(mean, log_std)
            # Gradients reach the actor through the actions only.
            for p in q_head_params:
                p.requires_grad_(False)
            q1_pi, q2_pi = module.q_values(features, pi_actions)
            for p in q_head_params:
                p.requires_grad_(True)
            loss_pi = actor_loss(logp, torch.min(q1_pi, q2_pi), alpha)
            optimizers.actor.zero_grad(set_to_none=True)
            loss_pi.backward()
            optimizers.actor.step()
            if hp.autotune_alpha:
                loss_alpha = alpha_loss(module.log_alpha, logp, hp.target_entropy)
                optimizers.alpha.zero_grad(set_to_none=True)
                loss_alpha.backward()
                optimizers.alpha.step()
                alpha = module.log_alpha.detach().exp()
                stats["alpha_loss"] = loss_alpha.detach()
        stats.update(actor_loss=loss_pi.detach(), entropy=-logp.detach().mean())
    stats["alpha"] = alpha

    if n % hp.target_network_frequency == 0:
        polyak_update(*target_network_parameters(module), hp.tau)
        counters.target_updates += 1
    return stats
