"""The dual-representation RLModule of SAC-LLE (paper §3; docs/design.md §4).

    obs x [B, D] -> reward encoder e_r : D -> 256 -> d  -> z_rew [B, d]   (trained by the critic)
                 -> LLE encoder    e_lle: D -> 256 -> d  -> z_lle [B, d]   (trained by L_z, L_rec only)
    f_cat = [z_rew ; z_lle.detach()] [B, 2d]  -> fusion -> f(s) [B, 2d] -> actor / critic heads
    decoder A: d -> D (linear, learner-only) reconstructs x from z_lle (eq. 3)

The LLE branch is detached in every SAC loss; the reward encoder and the fusion are trained
through the critic and Polyak-copied into the targets, which use the online LLE encoder
(from SAC's point of view it is an independently trained feature extractor).

``joint=True`` is the SAC-LLE (Joint) ablation: one encoder trained by the critic loss and
by L_z + L_rec together, no second branch and no fusion.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from rllib_models.fusion import SelfAttentionFusion, make_fusion
from rllib_models.sac_module import DEFAULT_MODEL_CONFIG, SACBackboneRLModule, mlp

DEFAULT_LLE_MODEL_CONFIG: dict[str, Any] = {
    **DEFAULT_MODEL_CONFIG,
    "lle_encoder_hidden": [256],
    "fusion": "self_attention",
    "token_size": 1,
    "token_embed_dim": 16,
    "joint": False,
}


class SACLLERLModule(SACBackboneRLModule):
    def _build_representation(self, cfg: dict[str, Any]) -> int:
        cfg = {**DEFAULT_LLE_MODEL_CONFIG, **cfg}
        d = int(cfg["feature_dim"])
        self.joint = bool(cfg["joint"])
        self.lle_feature_dim = d
        self.encoder = mlp(self.obs_dim, list(cfg["encoder_hidden"]), d)
        if not self.inference_only:
            self.decoder = nn.Linear(d, self.obs_dim)
        if self.joint:
            self.representation_names = ("encoder",)
            return d
        self.fusion_kind = str(cfg["fusion"])
        self.lle_encoder = mlp(self.obs_dim, list(cfg["lle_encoder_hidden"]), d)
        self.fusion = make_fusion(
            self.fusion_kind, 2 * d,
            token_size=int(cfg["token_size"]), embed_dim=int(cfg["token_embed_dim"]),
        )
        self.representation_names = ("encoder", "fusion")
        return 2 * d

    # ---- representation --------------------------------------------------------------

    def lle_embedding(self, obs: torch.Tensor) -> torch.Tensor:
        """z_lle [B, d]: the embedding the LLE losses shape."""
        return self.encoder(obs) if self.joint else self.lle_encoder(obs)

    def fused_input(self, obs: torch.Tensor, encoder: nn.Module) -> torch.Tensor:
        """f_cat = [z_rew ; z_lle.detach()] [B, 2d] (reward first, as in the paper's maps)."""
        return torch.cat([encoder(obs), self.lle_encoder(obs).detach()], dim=-1)

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        if self.joint:
            return self.encoder(obs)
        return self.fusion(self.fused_input(obs, self.encoder))

    def target_features(self, obs: torch.Tensor) -> torch.Tensor:
        if self.joint:
            return self.target_encoder(obs)
        return self.target_fusion(self.fused_input(obs, self.target_encoder))

    def update_features(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """f(s) and z_lle from ONE forward of the LLE encoder (a second one would cost time
        for the same values): f(s) reads it detached, the L_rec term of the same update reads
        it with gradients. Joint: the one encoder is shared with SAC, so there is no separate
        branch (None)."""
        if self.joint:
            return self.encoder(obs), None
        z_rew, z_lle = self.encoder(obs), self.lle_encoder(obs)
        return self.fusion(torch.cat([z_rew, z_lle.detach()], dim=-1)), z_lle

    @torch.no_grad()
    def next_features(self, next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """f(s') and f'(s') with one forward of the LLE encoder (the targets use the online
        LLE encoder, docs/design.md §4)."""
        if self.joint:
            return self.encoder(next_obs), self.target_encoder(next_obs)
        z_lle = self.lle_encoder(next_obs)
        z_rew, z_target = self.encoder(next_obs), self.target_encoder(next_obs)
        return (self.fusion(torch.cat([z_rew, z_lle], dim=-1)),
                self.target_fusion(torch.cat([z_target, z_lle], dim=-1)))

    def lle_parameters(self) -> list[nn.Parameter]:
        """What the LLE optimizer trains: the LLE encoder (the shared one if joint) and A."""
        encoder = self.encoder if self.joint else self.lle_encoder
        return [*encoder.parameters(), *self.decoder.parameters()]

    @torch.no_grad()
    def attention_maps(self, obs: torch.Tensor) -> torch.Tensor:
        """Self-attention weights [B, T, T] of the fusion (T = 2d / token_size)."""
        if self.joint or not isinstance(self.fusion, SelfAttentionFusion):
            raise ValueError("attention maps exist only for the self_attention fusion")
        return self.fusion.attention_weights(self.fused_input(obs, self.encoder))

    def get_non_inference_attributes(self) -> list[str]:
        return [*super().get_non_inference_attributes(), "decoder"]
