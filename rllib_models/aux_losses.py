"""Auxiliary-loss baselines on the shared backbone (paper §4.1; DESIGN.md §4 "Baselines").

Each baseline is one small ``AuxiliaryLoss`` subclass registered by method name. It acts on
the backbone's encoder output z = e_r(x) (the critic step's features, with gradients), its
loss is added to the critic loss with ``weight`` (so the critic optimizer trains the encoder
and the loss's own networks), and ``after_update`` runs after each critic step (e.g. an EMA
target). Its networks are learner-only: the module lists them as non-inference, so they
never reach the env runners.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import torch
from torch import nn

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
