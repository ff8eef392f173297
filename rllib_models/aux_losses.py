"""The auxiliary-loss interface of a representation-learning method on the shared backbone,
and the built-in baselines that use it (paper §4.1; docs/design.md §4 "Baselines";
docs/extending.md "Add a method").

A method's loss is one ``AuxiliaryLoss`` subclass, named by its spec
(``lle_service.config.methods.MethodSpec.loss``, an import path). It acts on the features z
of the encoder it trains (the backbone's reward encoder z = e_r(x), from the critic step's
forward pass, with gradients; or the method's own second encoder), its loss is added to the
critic loss with ``sac.auxiliary.weight`` in the one backward of the critic step, and
``after_update`` runs after each critic step (e.g. an EMA target). Its parameters train with
the critic optimizer, or with their own Adam when the loss sets ``lr``; either way the
encoder gets the loss's gradient through the critic step. Its networks are learner-only:
the module lists them as non-inference, so they never reach the env runners.
"""

from __future__ import annotations

import abc
import importlib
from copy import deepcopy
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from rllib_models.sac_losses import polyak_update


class AuxiliaryLossError(RuntimeError):
    """A method's loss broke its contract at run time (not a scalar, or not finite for an
    installed method): one line naming the method, what it returned and where."""


class AuxiliaryLoss(nn.Module, abc.ABC):
    """Base class of a method's loss. Subclasses implement ``forward``; the module builds
    them with keyword arguments only (pass ``**kwargs`` on to this constructor).

    Attributes set here:
        name: the method's name; the loss is logged as ``aux/<name>``.
        obs_dim, action_dim, feature_dim: D, A and d, the width of z.
        gamma: the discount (DBC's bisimulation target uses it).
        hidden: ``sac.auxiliary.hidden``, the width the built-in baselines' MLPs use.
        options: the method's ``method_options``, an instance of its spec's options model.
        origin: ``package:name`` of an installed method's plugin, None for a built-in one;
            an installed method's loss is checked to be finite (the update fails with one
            line if not), a built-in one skips the update like any non-finite critic loss.
        lr: None (default): the loss's parameters train with the critic optimizer at
            ``protocol.critic_lr``. A float (set it in ``__init__``, e.g. from an option):
            they get their own Adam at this rate (checkpointed with the learner), while the
            encoder still gets the loss's gradient through the critic step.
    """

    lr: float | None = None

    def __init__(self, *, name: str, obs_dim: int, action_dim: int, feature_dim: int,
                 gamma: float, hidden: int, options: Any, origin: str | None = None):
        super().__init__()
        self.name, self.origin = name, origin
        self.metric = f"aux/{name}"
        self.obs_dim, self.action_dim, self.feature_dim = obs_dim, action_dim, feature_dim
        self.gamma, self.hidden, self.options = gamma, hidden, options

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
        terminateds: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """(loss [] with its graph, detached scalar metrics logged as ``aux/<key>``).

        z [B, d]: the features of the encoder this loss trains (``module.auxiliary_encoder()``
        applied to obs), with gradients; obs / next_obs [B, D], actions [B, A] in [-1, 1],
        rewards / terminateds [B] (float). ``module`` is the learner's RL module (its
        encoders, heads and targets; call ``module.auxiliary_encoder()(next_obs)`` for z')."""

    def attach(self, module: nn.Module) -> None:
        """Called once by the module's ``setup`` after its representation exists, for losses
        that need a copy of it (SPR's EMA target encoder); default: nothing."""

    @torch.no_grad()
    def after_update(self, module: nn.Module) -> None:
        """Called after each critic step (EMA targets); default: nothing."""

    def describe(self) -> str:
        """How error lines name this loss's method."""
        return f"method {self.name}" + (f" (plugin {self.origin})" if self.origin else "")


def import_object(path: str) -> Any:
    """The object at ``package.module:Qualified.name`` (a spec's loss or fusion class)."""
    module_name, _, qualname = path.partition(":")
    obj: Any = importlib.import_module(module_name)
    for part in qualname.split("."):
        obj = getattr(obj, part)
    return obj


def load_loss_class(path: str) -> type[AuxiliaryLoss]:
    """The ``AuxiliaryLoss`` subclass at import path ``path``; TypeError if it is none."""
    cls = import_object(path)
    if not (isinstance(cls, type) and issubclass(cls, AuxiliaryLoss)):
        raise TypeError(f"{path} is a {type(cls).__name__}, not a subclass of "
                        "rllib_models.aux_losses.AuxiliaryLoss")
    return cls


# --------------------------------------------------------------------------------------
# The baselines (docs/design.md §4 "Baselines"). Shapes: B batch, D obs dim, A action dim,
# d = feature_dim; every extra network is one hidden layer of ``hidden`` (256),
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

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.decoder = _mlp(self.feature_dim, self.hidden, self.obs_dim)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                terminateds: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return F.mse_loss(self.decoder(z), obs), {}


class NextObservationLoss(AuxiliaryLoss):
    """``sac_next``: forward model [z, a] [B, d+A] -> x'_hat [B, D], MSE to x' in
    observation space."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.model = _mlp(self.feature_dim + self.action_dim, self.hidden, self.obs_dim)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                terminateds: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return F.mse_loss(self.model(torch.cat([z, actions], dim=-1)), next_obs), {}


class RewardLoss(AuxiliaryLoss):
    """``sac_reward``: reward model [z, a] [B, d+A] -> r_hat [B], MSE to r."""

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.model = _mlp(self.feature_dim + self.action_dim, self.hidden, 1)

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                terminateds: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        predicted = self.model(torch.cat([z, actions], dim=-1)).squeeze(-1)
        return F.mse_loss(predicted, rewards), {}


class SPRLoss(AuxiliaryLoss):
    """``sac_spr``: self-predictive representations (Schwarzer et al. 2021), 1 step, no
    augmentation (state inputs).

    online: z [B, d] -> transition [z, a] -> z'_hat [B, d] -> projection g -> prediction q
            -> y_hat [B, d]
    target: x' [B, D] -> target encoder -> target projection g' -> y' [B, d]   (no gradient)
    loss = -mean_i cos(y_hat_i, y'_i)

    The target encoder is a copy of the backbone's reward encoder (``module.encoder``, made in
    ``attach``) and g' a copy of g; both move only by their own EMA in ``after_update``:
    target <- tau * online + (1 - tau) * target, tau = ``method_options.target_tau``.
    """

    target_encoder: nn.Module  # made by attach(module)

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        d, hidden = self.feature_dim, self.hidden
        self.tau = float(self.options.target_tau)
        self.transition = _mlp(d + self.action_dim, hidden, d)
        self.projection = _mlp(d, hidden, d)
        self.prediction = _mlp(d, hidden, d)
        self.target_projection = _frozen_copy(self.projection)

    def attach(self, module: nn.Module) -> None:
        self.target_encoder = _frozen_copy(module.auxiliary_encoder())

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                terminateds: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        predicted_next = self.transition(torch.cat([z, actions], dim=-1))
        online = self.prediction(self.projection(predicted_next))
        with torch.no_grad():
            target = self.target_projection(self.target_encoder(next_obs))
        return -F.cosine_similarity(online, target, dim=-1).mean(), {}

    @torch.no_grad()
    def after_update(self, module: nn.Module) -> None:
        polyak_update(
            [*module.auxiliary_encoder().parameters(), *self.projection.parameters()],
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

    #: Bounds of the predicted sigma (the authors' ProbabilisticTransitionModel): the NLL's
    #: log(sigma) cannot run to -inf, nor sigma absorb every error.
    MIN_SIGMA, MAX_SIGMA = 1e-4, 10.0

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        d, hidden = self.feature_dim, self.hidden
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
            next_z = module.auxiliary_encoder()(next_obs)
        # Gaussian NLL per dimension, without the constant 0.5 log(2 pi).
        transition = (0.5 * ((next_z - mu) / sigma).pow(2) + sigma.log()).mean()
        sampled_next = mu + sigma * torch.randn_like(sigma)
        reward = F.mse_loss(self.reward_model(sampled_next).squeeze(-1), rewards)
        return {"bisim": bisim, "transition": transition, "reward": reward}

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                terminateds: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        parts = self.losses(module, z, actions, rewards, next_obs)
        loss = parts["bisim"] + parts["transition"] + parts["reward"]
        return loss, {f"dbc_{key}": value.detach() for key, value in parts.items()}
