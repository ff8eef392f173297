"""The methods an experiment can name (``method:`` in YAML) and what each one changes.

This table is the schema's source of truth for which names are valid; the builder
(`lle_service.builder`) turns an entry into RLlib settings. Every method shares the backbone
of docs/design.md §4, so two methods differ exactly in what their entry says.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    description: str
    #: None: plain SAC. Otherwise the LLE branch is on, with this fusion (ignored if joint).
    fusion: str | None = None
    #: SAC-LLE (Joint): one encoder trained by SAC and the LLE losses, no fusion.
    joint: bool = False
    #: Forces lambda_rec (the no-regularizer ablation sets it to 0).
    lambda_rec: float | None = None
    #: An auxiliary-loss baseline (rllib_models.aux_losses) added to the critic loss.
    auxiliary: str | None = None

    @property
    def uses_lle(self) -> bool:
        return self.fusion is not None or self.joint


METHODS: dict[str, Method] = {
    "sac": Method("SAC on the shared backbone (reward encoder trained by the critic)."),
    "sac_lle": Method("SAC-LLE: LLE encoder fused with the reward encoder by "
                      "self-attention (the paper's method).", fusion="self_attention"),
    "sac_lle_joint": Method("SAC-LLE (Joint): one encoder trained by SAC + L_z + L_rec, "
                            "no fusion.", joint=True),
    "concat": Method("Fusion ablation: f = [z_rew ; z_lle] (static concatenation).",
                     fusion="concat"),
    "mlp_fusion": Method("Fusion ablation: f = MLP([z_rew ; z_lle]).", fusion="mlp"),
    "scalar_gate": Method("Fusion ablation: f = [(1-g) z_rew ; g z_lle], one learned gate.",
                          fusion="scalar_gate"),
    "no_regularizer": Method("Regularizer ablation: SAC-LLE with lambda_rec = 0 (no eq. 3).",
                             fusion="self_attention", lambda_rec=0.0),
    # Auxiliary-loss baselines (paper §4.1, docs/design.md §4): SAC plus one loss on z = e_r(x).
    "sac_recon": Method("Baseline: SAC + reconstruction of x from z (decoder, MSE).",
                        auxiliary="sac_recon"),
    "sac_next": Method("Baseline: SAC + next-observation prediction from [z, a] (MSE).",
                       auxiliary="sac_next"),
    "sac_reward": Method("Baseline: SAC + reward prediction from [z, a] (MSE).",
                         auxiliary="sac_reward"),
    "sac_spr": Method("Baseline: SAC + SPR (1-step latent prediction against an EMA target "
                      "encoder, negative cosine similarity).", auxiliary="sac_spr"),
    "sac_dbc": Method("Baseline: SAC + DBC (bisimulation metric on z with Gaussian latent "
                      "transition and reward models).", auxiliary="sac_dbc"),
}


def known_methods() -> list[str]:
    return sorted(METHODS)
