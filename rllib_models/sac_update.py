"""SAC's update step on the shared backbone, as a pure function of (module, optimizers,
batch): the learner calls it once per minibatch, the plain-torch reference loop in
``benchmarks/`` calls it directly, so the two compute exactly the same thing.

Order (CleanRL's ``sac_continuous_action.py``): critic step (which also trains the state
representation); every ``policy_frequency``-th critic step, ``policy_frequency`` actor and
alpha steps on the critic step's detached features; a Polyak step of the targets every
``target_network_frequency`` critic steps.

SAC-LLE (Algorithm 1) also takes one L_rec step on the LLE encoder and decoder per update.
With an ``lle`` optimizer (and ``lambda_rec`` > 0) that step is part of the critic step,
which saves an encoder forward and a backward: the LLE encoder runs once on the minibatch
(f(s) reads it detached, L_rec with gradients), and one backward runs over critic loss +
lambda_rec * L_rec, whose parameter sets are disjoint, so each optimizer steps on exactly its
own loss's gradients, as two separate steps would (``tests/test_update_levers.py`` checks the
parameters).

A method's auxiliary loss (``rllib_models.aux_losses``) is added to the critic loss on the
same forward pass and backward; its parameters step with the critic optimizer, or with their
own (``SACOptimizers.auxiliary``) when the loss has its own learning rate.

The losses are pure tensor functions (:func:`critic_objective`, :func:`actor_objective`) so
``torch.compile`` can take them (:func:`compiled_objectives`); the Python bookkeeping, the
finiteness checks and the optimizer steps stay outside the compiled graphs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import torch

from rllib_models.aux_losses import AuxiliaryLossError
from rllib_models.lle import reconstruction_loss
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
    #: SAC-LLE's weight of the per-update L_rec term (Algorithm 1); used with an lle optimizer.
    lambda_rec: float = 0.0


@dataclass
class SACOptimizers:
    critic: torch.optim.Optimizer  # representation + Q heads
    actor: torch.optim.Optimizer  # actor head only
    alpha: torch.optim.Optimizer  # log(alpha)
    #: SAC-LLE: the LLE encoder + decoder A, stepped on the update's L_rec term (None: no
    #: such term, e.g. plain SAC, or the joint variant whose L_rec step runs separately).
    lle: torch.optim.Optimizer | None = None
    #: A method's auxiliary loss with its own learning rate (``AuxiliaryLoss.lr``): its
    #: parameters, stepped on the critic step's backward (None: they are in ``critic``).
    auxiliary: torch.optim.Optimizer | None = None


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


def critic_objective(
    module,
    obs: torch.Tensor,
    actions: torch.Tensor,
    rewards: torch.Tensor,
    next_obs: torch.Tensor,
    terminateds: torch.Tensor,
    alpha: torch.Tensor,
    gamma: float,
    auxiliary_weight: float,
    lambda_rec: float,
    next_noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor, dict[str, torch.Tensor]]:
    """The critic step's losses, a pure tensor function (no host syncs, no optimizer).

    Returns the critic loss (twin MSE plus a method's weighted auxiliary loss) [scalar],
    lambda_rec * L_rec (eq. 3) on the module's separately trained representation, or None
    (lambda_rec 0, or the module has none), the features f(s) [B, F] with gradients, and
    detached statistics. The TD target is computed without gradients; a' ~ pi(.|s') uses
    ``next_noise`` [B, A] (standard normal) if given, else fresh draws.
    """
    with torch.no_grad():
        next_features, next_target_features = module.next_features(next_obs)
        next_mean, next_log_std = module.policy(next_features)
        next_actions, next_logp = squashed_gaussian_sample(next_mean, next_log_std, next_noise)
        target = soft_td_target(
            rewards, terminateds, module.target_q_min_from_features(next_target_features,
                                                                    next_actions),
            next_logp, alpha, gamma,
        )
    features, separate = module.update_features(obs)
    q1, q2 = module.q_values(features, actions)
    loss_q = critic_loss(q1, q2, target)
    stats = {"critic_loss": loss_q.detach(), "q_mean": q1.detach().mean(),
             "target_q_mean": target.mean()}
    loss = loss_q
    auxiliary = getattr(module, "auxiliary", None)
    if auxiliary is not None:  # a method's auxiliary loss on its encoder's z, added here
        aux_loss, aux_stats = auxiliary(
            module=module, z=module.auxiliary_input(features, separate), obs=obs,
            actions=actions, rewards=rewards, next_obs=next_obs, terminateds=terminateds)
        if aux_loss.ndim != 0:  # a shape is known without a host sync
            raise AuxiliaryLossError(
                f"{auxiliary.describe()}: its loss has shape {list(aux_loss.shape)}, "
                "expected a scalar (shape [])")
        loss = loss + auxiliary_weight * aux_loss
        stats[auxiliary.metric] = aux_loss.detach()
        for key, value in aux_stats.items():
            stats[f"aux/{key}"] = value
    rec = None
    if lambda_rec > 0 and separate is not None:
        rec = lambda_rec * reconstruction_loss(obs, module.decoder(separate))
    return loss, rec, features, stats


def _check_installed_loss(module, stats: dict[str, torch.Tensor]) -> None:
    """After a non-finite critic loss: raise if an installed method's auxiliary loss is what
    made it so (a bug in the plugin, never to be skipped silently); a built-in method's
    update is skipped like any other. Runs only on that rare path: no cost per update."""
    auxiliary = getattr(module, "auxiliary", None)
    if auxiliary is None or auxiliary.origin is None:
        return
    value = stats[auxiliary.metric]
    if not bool(torch.isfinite(value)):
        raise AuxiliaryLossError(f"{auxiliary.describe()}: its loss is {value.item()}, "
                                 "expected a finite scalar")


def actor_objective(
    module, features: torch.Tensor, alpha: torch.Tensor, noise: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor loss on detached features [B, F] and log pi of the sampled actions [B]
    (pure; the caller freezes the Q heads so gradients reach the actor only); the actions
    use ``noise`` [B, A] (standard normal) if given, else fresh draws."""
    mean, log_std = module.policy(features)
    pi_actions, logp = squashed_gaussian_sample(mean, log_std, noise)
    q1_pi, q2_pi = module.q_values_of_actions(features, pi_actions)
    return actor_loss(logp, torch.min(q1_pi, q2_pi), alpha), logp


@dataclass(frozen=True)
class Objectives:
    """The loss functions :func:`sac_update` calls: eager by default, or compiled."""

    critic: Callable[..., Any] = critic_objective
    actor: Callable[..., Any] = actor_objective


EAGER = Objectives()


def compiled_objectives(**compile_kwargs: Any) -> Objectives:
    """:func:`critic_objective` and :func:`actor_objective` under ``torch.compile`` (inductor;
    forward and backward are compiled on first use, one graph each, recompiled only if a
    shape or a module's structure changes). ``sac.compile`` in the schema."""
    return Objectives(critic=torch.compile(critic_objective, **compile_kwargs),
                      actor=torch.compile(actor_objective, **compile_kwargs))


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
    objectives: Objectives = EAGER,
    generator: torch.Generator | None = None,
) -> dict[str, torch.Tensor]:
    """One SAC update on one minibatch (obs/next_obs [B, D], actions [B, A] in [-1, 1],
    rewards/terminateds [B]). Returns detached scalar statistics; an empty dict if the
    step was skipped because the critic loss was not finite (NaN rewards, exploded
    targets), in which case nothing was written to the weights or the Adam moments. A
    non-finite L_rec term alone skips only the LLE optimizer's step.

    The policy's samples draw their noise from ``generator`` if given (the critic step's
    a' first, then one draw per actor step: the order ``rllib_models.seed_batch`` draws a
    seed's noise in), else from torch's global generator."""
    alpha = module.log_alpha.detach().exp()
    lambda_rec = hp.lambda_rec if optimizers.lle is not None else 0.0

    def noise() -> torch.Tensor | None:
        if generator is None:
            return None
        return torch.randn(actions.shape, generator=generator, device=actions.device)

    loss, rec, features, stats = objectives.critic(
        module, obs, actions, rewards, next_obs, terminateds, alpha, hp.gamma,
        hp.auxiliary_weight, lambda_rec, noise())
    # One host sync for both checks: a NaN must never reach the weights or Adam's moments.
    finite = torch.isfinite(torch.stack([loss, rec]) if rec is not None else loss).tolist()
    finite = finite if isinstance(finite, list) else [finite]
    if not finite[0]:
        _check_installed_loss(module, stats)
        counters.skipped_updates += 1
        return {}
    if rec is not None and not finite[1]:
        rec = None
    optimizers.critic.zero_grad(set_to_none=True)
    if optimizers.auxiliary is not None:
        optimizers.auxiliary.zero_grad(set_to_none=True)
    if rec is None:
        loss.backward()
    else:
        optimizers.lle.zero_grad(set_to_none=True)
        # Disjoint parameter sets (f(s) reads the LLE encoder detached; L_rec touches only
        # the LLE encoder and the decoder): one backward gives each optimizer its own grads.
        (loss + rec).backward()
    optimizers.critic.step()
    if optimizers.auxiliary is not None:
        optimizers.auxiliary.step()
    if rec is not None:
        optimizers.lle.step()
        stats["lle_rec_loss"] = rec.detach()
    auxiliary = getattr(module, "auxiliary", None)
    if auxiliary is not None:
        auxiliary.after_update(module)
    counters.critic_updates += 1
    n = counters.critic_updates

    if n % hp.policy_frequency == 0:
        # The critic step's features, detached: the actor never trains the representation,
        # and the (for attention fusion, expensive) forward pass is reused.
        features = features.detach()
        q_head_params = module.q_head_parameters()
        for _ in range(hp.policy_frequency):
            # Gradients reach the actor through the actions only.
            for p in q_head_params:
                p.requires_grad_(False)
            loss_pi, logp = objectives.actor(module, features, alpha, noise())
            for p in q_head_params:
                p.requires_grad_(True)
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
