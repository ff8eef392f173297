"""The backbone with a method's own second encoder, fused with the reward encoder
(``MethodSpec.second_encoder_fusion``; docs/extending.md "Add a method"): SAC-LLE's layout
(docs/design.md §4) with the method's auxiliary loss in place of the LLE losses.

    obs x [B, D] -> reward encoder e_r: D -> 256 -> d -> z_rew [B, d]  (trained by the critic)
                 -> second encoder e_2: D -> 256 -> d -> z_2   [B, d]  (trained by the loss only)
    f_cat = [z_rew ; z_2.detach()] [B, 2d] -> fusion -> f(s) [B, 2d] -> actor / critic heads

The method's loss gets z = z_2 with gradients; the critic trains the reward encoder and the
fusion, which the targets Polyak-copy; the targets use the online second encoder (from SAC's
point of view an independently trained feature extractor, as SAC-LLE's LLE encoder).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from rllib_models.aux_losses import import_object
from rllib_models.fusion import FUSIONS, make_fusion
from rllib_models.sac_module import SACBackboneRLModule, mlp


def build_fusion(kind: str, num_features: int, *, token_size: int = 1,
                 embed_dim: int = 16) -> nn.Module:
    """A built-in fusion by name, or ``Class(num_features=...)`` for a ``package.module:Class``
    import path (an nn.Module mapping [B, num_features] -> [B, num_features])."""
    if kind in FUSIONS:
        return make_fusion(kind, num_features, token_size=token_size, embed_dim=embed_dim)
    cls = import_object(kind)
    fusion = cls(num_features=num_features)
    if not isinstance(fusion, nn.Module):
        raise TypeError(f"fusion {kind} built a {type(fusion).__name__}, not an nn.Module")
    return fusion


class SecondEncoderRLModule(SACBackboneRLModule):
    """``model_config`` keys on top of the backbone's: ``second_encoder_fusion`` (a fusion
    name or import path), ``token_size`` and ``token_embed_dim`` (the self-attention
    fusion's)."""

    def _build_representation(self, cfg: dict[str, Any]) -> int:
        d = int(cfg["feature_dim"])
        self.encoder = mlp(self.obs_dim, list(cfg["encoder_hidden"]), d)
        self.second_encoder = mlp(self.obs_dim, list(cfg["encoder_hidden"]), d)
        self.fusion = build_fusion(
            str(cfg["second_encoder_fusion"]), 2 * d,
            token_size=int(cfg.get("token_size", 1)), embed_dim=int(cfg.get("token_embed_dim", 16)))
        self.representation_names = ("encoder", "fusion")
        self.auxiliary_feature_dim = d
        return 2 * d

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.fusion(torch.cat([self.encoder(obs), self.second_encoder(obs).detach()], -1))

    def target_features(self, obs: torch.Tensor) -> torch.Tensor:
        return self.target_fusion(
            torch.cat([self.target_encoder(obs), self.second_encoder(obs).detach()], -1))

    def update_features(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """f(s) and z_2 from one forward of the second encoder: f(s) reads it detached, the
        method's loss with gradients."""
        z_rew, z_2 = self.encoder(obs), self.second_encoder(obs)
        return self.fusion(torch.cat([z_rew, z_2.detach()], dim=-1)), z_2

    @torch.no_grad()
    def next_features(self, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z_2 = self.second_encoder(next_obs)
        return (self.fusion(torch.cat([self.encoder(next_obs), z_2], dim=-1)),
                self.target_fusion(torch.cat([self.target_encoder(next_obs), z_2], dim=-1)))

    def auxiliary_encoder(self) -> nn.Module:
        return self.second_encoder

    def auxiliary_input(self, features: torch.Tensor,
                        separate: torch.Tensor | None) -> torch.Tensor:
        return separate

    def auxiliary_parameters(self) -> list[nn.Parameter]:
        # The second encoder trains with the loss (the critic never reaches it: detached).
        return [*super().auxiliary_parameters(), *self.second_encoder.parameters()]
