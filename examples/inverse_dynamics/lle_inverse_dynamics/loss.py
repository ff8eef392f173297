"""The inverse-dynamics loss: predict the action a from the features of x and x'.

    z = e(x) [B, d] (with gradients), z' = e(x') [B, d] (same encoder)
    a_hat = tanh(MLP([z ; z'])) [B, A]     (MLP: 2d -> hidden -> A; actions lie in [-1, 1])
    loss  = mean_i ||a_hat_i - a_i||^2 / A (MSE)

A representation that must tell which action led from x to x' keeps what the agent controls
(Pathak et al. 2017's inverse model, without their forward model and on state inputs).
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from lle_inverse_dynamics import InverseDynamicsOptions
from rllib_models.aux_losses import AuxiliaryLoss


class InverseDynamicsLoss(AuxiliaryLoss):
    options: InverseDynamicsOptions

    def __init__(self, **kwargs: Any):
        super().__init__(**kwargs)
        self.lr = self.options.lr  # None: trained by the critic optimizer
        self.model = nn.Sequential(
            nn.Linear(2 * self.feature_dim, self.hidden), nn.ReLU(),
            nn.Linear(self.hidden, self.action_dim), nn.Tanh())

    def forward(self, *, module: nn.Module, z: torch.Tensor, obs: torch.Tensor,
                actions: torch.Tensor, rewards: torch.Tensor, next_obs: torch.Tensor,
                terminateds: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        next_z = module.auxiliary_encoder()(next_obs)  # z' [B, d]
        if self.options.detach_next:
            next_z = next_z.detach()
        predicted = self.model(torch.cat([z, next_z], dim=-1))  # a_hat [B, A]
        loss = F.mse_loss(predicted, actions)
        return loss, {"inverse_abs_error": (predicted - actions).abs().mean().detach()}
