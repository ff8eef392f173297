"""SAC's losses as pure torch functions (Haarnoja et al. 2018; CleanRL's
``sac_continuous_action.py`` is the reading guide). No RLlib imports: the learner and the
plain-torch reference loop in ``benchmarks/`` both call these, so they cannot drift apart.

Shapes: B = batch, A = action dim. Actions live in [-1, 1]^A (the module's squashed
space); the env runner's connector rescales them to the env's bounds.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


def bounded_log_std(raw_log_std: torch.Tensor) -> torch.Tensor:
    """Map an unbounded head output [B, A] smoothly into [LOG_STD_MIN, LOG_STD_MAX]
    (CleanRL / SpinningUp)."""
    return LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (torch.tanh(raw_log_std) + 1)


def squashed_gaussian_sample(
    mean: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised tanh-Gaussian sample.

    Args:
        mean, log_std: [B, A] pre-squash Gaussian parameters.
        noise: [B, A] standard-normal draws, or None to draw them here. Passing them lets a
            caller take them from its own generator (one per seed in a batch of seeds,
            ``rllib_models.seed_batch``), so a seed's samples do not depend on its batch.
    Returns:
        action [B, A] in (-1, 1) and its log-probability [B], with the tanh Jacobian
        log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) in its stable form.
    """
    std = log_std.exp()
    u = mean + std * (torch.randn_like(mean) if noise is None else noise)
    gaussian_logp = (-0.5 * ((u - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    log_det_jacobian = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), gaussian_logp - log_det_jacobian


def soft_td_target(
    reward: torch.Tensor,
    terminated: torch.Tensor,
    next_q_target: torch.Tensor,
    next_logp: torch.Tensor,
    alpha: torch.Tensor,
    gamma: float,
) -> torch.Tensor:
    """y = r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s')).

    All inputs [B] (``alpha`` a scalar tensor); truncation is *not* termination, so a
    time-limit end still bootstraps. Returns [B], detached.
    """
    soft_value = next_q_target - alpha * next_logp
    return (reward + gamma * (1.0 - terminated.float()) * soft_value).detach()


def critic_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Twin-critic MSE: mean (Q1 - y)^2 + mean (Q2 - y)^2. q1, q2, target: [B]."""
    return F.mse_loss(q1, target) + F.mse_loss(q2, target)


def actor_loss(logp: torch.Tensor, q_min: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """mean(alpha log pi(a|s) - min_k Q_k(s, a)), a ~ pi reparameterised. logp, q_min: [B]."""
    return (alpha.detach() * logp - q_min).mean()


def alpha_loss(log_alpha: torch.Tensor, logp: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """-mean(log_alpha (log pi + target_entropy)) with logp [B] detached."""
    return -(log_alpha * (logp.detach() + target_entropy)).mean()


@torch.no_grad()
def polyak_update(online: list[torch.Tensor], target: list[torch.Tensor], tau: float) -> None:
    """target <- tau * online + (1 - tau) * target, in place, for matching tensor lists."""
    torch._foreach_lerp_(target, online, tau)
