"""Auxiliary-loss baselines on the shared backbone (paper §4.1; docs/design.md §4 "Baselines").

Each baseline is one small ``AuxiliaryLoss`` subclass registered by method name. It acts on
the backbone's encoder output z = e_r(x) (the critic step's features, with gradients), its
loss is added to the critic loss with ``weight`` (so the critic optimizer trains the encoder
and the loss's own networks), and ``after_update`` runs after each critic step (e.g. an EMA
target). Its networks are learner-only: the module lists them as non-inference, so they
never reach the env runners.
"""

from __future__ import annotations

import abc
from copy import deepcopy
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from rllib_models.sac_losses import polyak_update

AUXILIARY_LOSSES: dict[str, type["AuxiliaryLoss"]] = {}


class AuxiliaryLoss(nn.Module, abc.ABC):
    """Base class. Subclasses set ``name`` and implement ``forward``.

    Args:
        obs_dim, action_dim, feature_dim: D, A and the width of z.
        gamma: the discount (DBC's bisimulation target uses it).
        settings: ``sac.auxiliary`` of the experiment (hidden width, EMA tau, ...).
    """

    name: ClassVar[str]

    def __init__(self, *, obs_dim: int, action_dim: int, feature_dim: int, gamma: float,
                 settings: dict[str, Any]):
        super().__init__()
        self.obs_dim, self.action_dim, self.feature_dim = obs_dim, action_dim, feature_dim
        self.gamma = gamma
        self.settings = settings

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if getattr(cls, "name", None):
            AUXILIARY_LOSSES[cls.name] = cls

    @abc.abstractmethod
    def forward(
        self,
        *,
        module: nn.Module,
        z: torch.Tensor,
        obs: torch.Tensor,
        actions: torch.Tensor,
        rewards: torch.Tensor,
        next_obs: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(scalar loss, detached statistics named ``aux/<name>...``). z [B, d] carries
        gradients into the encoder; obs/next_obs [B, D], actions [B, A], rewards [B]."""

    def attach(self, module: nn.Module) -> None:
        """Called once by the module's ``setup`` after its representation exists, for losses
        that need a copy of it (SPR's EMA target encoder); default: nothing."""

    @torch.no_grad()
    def after_update(self, module: nn.Module) -> None:
        """Called after each critic step (EMA targets); default: nothing."""


def make_auxiliary_loss(name: str, **kwargs: Any) -> AuxiliaryLoss:
    try:
        cls = AUXILIARY_LOSSES[name]
    except KeyError:
        raise ValueError(
            f"unknown auxiliary loss {name!r}; known: {', '.join(sorted(AUXILIARY_LOSSES))}"
        ) from None
    return cls(**kwargs)


# --------------------------------------------------------------------------------------
# The baselines (docs/design.md §4 "Baselines"). Shapes: B batch, D obs dim, A action dim,
# d = feature_dim; every extra network is one hidden layer of ``settings["hidden"]`` (256),
# the depth of the backbone's encoder D -> 256 -> d.
# --------------------------------------------------------------------------------------


def _mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """in_dim -> hidden -> out_dim with a ReLU (no output activation)."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, out_dim))


def _frozen_copy(net: nn.Module) -> nn.Module:
    """A copy of ``net`` that no gradient reaches (``requires_grad=False``, so it is also
    left out of the critic optimizer): an EMA target, moved only by ``polyak_update``."""
    frozen = deepcopy(net)
    frozen.requires_grad_(False)
    return frozen


class ReconstructionLoss(AuxiliaryLoss):
    """``sac_recon``: decoder z [B, d] -> x_hat [B, D], MSE to x (SAC-AE, Yarats et al.
    2021, on state inputs)."""

    name = "sac_recon"

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.decoder = _mlp(self.feature_dim, self.settings["hidden"], self.obs_dim)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = F.mse_loss(self.decoder(z), obs)
        return loss, {f"aux/{self.name}": loss.detach()}


class NextObservationLoss(AuxiliaryLoss):
    """``sac_next``: forward model [z, a] [B, d+A] -> x'_hat [B, D], MSE to x' in
    observation space."""

    name = "sac_next"

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.model = _mlp(self.feature_dim + self.action_dim, self.settings["hidden"],
                          self.obs_dim)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        loss = F.mse_loss(self.model(torch.cat([z, actions], dim=-1)), next_obs)
        return loss, {f"aux/{self.name}": loss.detach()}


class RewardLoss(AuxiliaryLoss):
    """``sac_reward``: reward model [z, a] [B, d+A] -> r_hat [B], MSE to r."""

    name = "sac_reward"

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.model = _mlp(self.feature_dim + self.action_dim, self.settings["hidden"], 1)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        predicted = self.model(torch.cat([z, actions], dim=-1)).squeeze(-1)
        loss = F.mse_loss(predicted, rewards)
        return loss, {f"aux/{self.name}": loss.detach()}


class SPRLoss(AuxiliaryLoss):
    """``sac_spr``: self-predictive representations (Schwarzer et al. 2021), 1 step, no
    augmentation (state inputs).

    online: z [B, d] -> transition [z, a] -> z'_hat [B, d] -> projection g -> prediction q
            -> y_hat [B, d]
    target: x' [B, D] -> target encoder -> target projection g' -> y' [B, d]   (no gradient)
    loss = -mean_i cos(y_hat_i, y'_i)

    The target encoder is a copy of the backbone's reward encoder (``module.encoder``, made in
    ``attach``) and g' a copy of g; both move only by their own EMA in ``after_update``:
    target <- tau * online + (1 - tau) * target, tau = ``settings["spr_target_tau"]``.
    """

    name = "sac_spr"
    target_encoder: nn.Module  # made by attach(module)

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        d, hidden = self.feature_dim, self.settings["hidden"]
        self.tau = float(self.settings["spr_target_tau"])
        self.transition = _mlp(d + self.action_dim, hidden, d)
        self.projection = _mlp(d, hidden, d)
        self.prediction = _mlp(d, hidden, d)
        self.target_projection = _frozen_copy(self.projection)

    def attach(self, module: nn.Module) -> None:
        self.target_encoder = _frozen_copy(module.encoder)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        predicted_next = self.transition(torch.cat([z, actions], dim=-1))
        online = self.prediction(self.projection(predicted_next))
        with torch.no_grad():
            target = self.target_projection(self.target_encoder(next_obs))
        loss = -F.cosine_similarity(online, target, dim=-1).mean()
        return loss, {f"aux/{self.name}": loss.detach()}

    @torch.no_grad()
    def after_update(self, module: nn.Module) -> None:
        polyak_update(
            [*module.encoder.parameters(), *self.projection.parameters()],
            [*self.target_encoder.parameters(), *self.target_projection.parameters()],
            self.tau,
        )


def gaussian_w2(mu_i: torch.Tensor, sigma_i: torch.Tensor, mu_j: torch.Tensor,
                sigma_j: torch.Tensor) -> torch.Tensor:
    """2-Wasserstein distance [B] between diagonal Gaussians N(mu, diag(sigma^2)), all
    inputs [B, d]: sqrt(||mu_i - mu_j||^2 + ||sigma_i - sigma_j||^2) (closed form for
    commuting covariances)."""
    return ((mu_i - mu_j).pow(2).sum(-1) + (sigma_i - sigma_j).pow(2).sum(-1)).sqrt()


def bisimulation_distance(r_i: torch.Tensor, r_j: torch.Tensor, mu_i: torch.Tensor,
                          sigma_i: torch.Tensor, mu_j: torch.Tensor, sigma_j: torch.Tensor,
                          gamma: float) -> torch.Tensor:
    """DBC's target distance [B] (Zhang et al. 2021, eq. 4): |r_i - r_j| + gamma * W2 of the
    predicted next-latent distributions; rewards [B], Gaussian parameters [B, d]."""
    return (r_i - r_j).abs() + gamma * gaussian_w2(mu_i, sigma_i, mu_j, sigma_j)


class DBCLoss(AuxiliaryLoss):
    """``sac_dbc``: deep bisimulation for control (Zhang et al. 2021) on state inputs.

    transition P: [z, a] [B, d+A] -> N(mu, diag(sigma^2)) over z' [B, d] each
    reward R:     z'_hat ~ P(.|z, a) (reparameterised, as the authors' code) [B, d] -> r_hat [B]
    j = a random permutation of the batch;
    bisim      = mean_i (||z_i - z_j||_1 - (|r_i - r_j| + gamma W2(P_i, P_j)))^2,
                 P_i, P_j detached (the target moves no network)
    transition = mean Gaussian NLL of the detached next latent e_r(x') under P
    reward     = mean (R(z'_hat) - r)^2
    loss = bisim + transition + reward

    The transition loss is the Gaussian NLL (as in the authors' code), not an MSE on mu: the
    W2 in the target uses the predicted sigma, and an MSE would never train sigma, leaving
    that half of the distance to the untrained head's output.
    """

    name = "sac_dbc"
    #: Bounds of the predicted sigma (the authors' ProbabilisticTransitionModel): the NLL's
    #: log(sigma) cannot run to -inf, nor sigma absorb every error.
    MIN_SIGMA, MAX_SIGMA = 1e-4, 10.0

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        d, hidden = self.feature_dim, self.settings["hidden"]
        self.transition = _mlp(d + self.action_dim, hidden, 2 * d)
        self.reward_model = _mlp(d, hidden, 1)

    def next_latent(self, z: torch.Tensor, actions: torch.Tensor,
                    ) -> tuple[torch.Tensor, torch.Tensor]:
        """P(.|z, a): (mu, sigma) [B, d] each, sigma in (MIN_SIGMA, MAX_SIGMA)."""
        mu, raw_sigma = self.transition(torch.cat([z, actions], dim=-1)).chunk(2, dim=-1)
        return mu, self.MIN_SIGMA + (self.MAX_SIGMA - self.MIN_SIGMA) * torch.sigmoid(raw_sigma)

    def losses(self, module: nn.Module, z: torch.Tensor, actions: torch.Tensor,
               rewards: torch.Tensor, next_obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """The three scalar losses {bisim, transition, reward}, with their graphs."""
        mu, sigma = self.next_latent(z, actions)
        j = torch.randperm(z.shape[0], device=z.device)
        mu_t, sigma_t = mu.detach(), sigma.detach()
        target = bisimulation_distance(rewards, rewards[j], mu_t, sigma_t, mu_t[j], sigma_t[j],
                                       self.gamma)
        bisim = ((z - z[j]).abs().sum(-1) - target).pow(2).mean()
        with torch.no_grad():
            next_z = module.features(next_obs)
        # Gaussian NLL per dimension, without the constant 0.5 log(2 pi).
        transition = (0.5 * ((next_z - mu) / sigma).pow(2) + sigma.log()).mean()
        sampled_next = mu + sigma * torch.randn_like(sigma)
        reward = F.mse_loss(self.reward_model(sampled_next).squeeze(-1), rewards)
        return {"bisim": bisim, "transition": transition, "reward": reward}

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        parts = self.losses(module, z, actions, rewards, next_obs)
        loss = parts["bisim"] + parts["transition"] + parts["reward"]
        stats = {f"aux/dbc_{key}": value.detach() for key, value in parts.items()}
        return loss, {f"aux/{self.name}": loss.detach(), **stats}
