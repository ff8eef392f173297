"""The method specs and options of the inverse-dynamics plugin (pydantic only: this module is
what the entry points load, in ``lle-service validate`` too, so it imports no torch).

Two methods, one loss (``lle_inverse_dynamics.loss.InverseDynamicsLoss``):

* ``sac_inverse``: the loss trains the backbone's reward encoder, z = e_r(x);
* ``sac_inverse_fused``: the loss trains a second encoder e_2 of its own, fused with the
  reward encoder by self-attention, f = fusion([e_r(x) ; e_2(x).detach()]), as SAC-LLE fuses
  its LLE encoder.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from lle_service.config.methods import MethodSpec


class InverseDynamicsOptions(BaseModel):
    """``method_options`` of both methods."""

    model_config = ConfigDict(extra="forbid")

    lr: float | None = Field(
        None, gt=0,
        description="Own Adam learning rate of the inverse model (and of sac_inverse_fused's "
        "second encoder); null: they train with the critic optimizer at protocol.critic_lr.",
    )
    detach_next: bool = Field(
        False, description="Stop the gradient through z' = e(x') (only z = e(x) is trained).")


_LOSS = "lle_inverse_dynamics.loss:InverseDynamicsLoss"

SAC_INVERSE = MethodSpec(
    description="SAC + inverse dynamics: predict a from [z, z'], z = e_r(x), z' = e_r(x') (MSE).",
    loss=_LOSS, options=InverseDynamicsOptions)

SAC_INVERSE_FUSED = MethodSpec(
    description="SAC + a second encoder trained by inverse dynamics only, fused with e_r by "
    "self-attention.",
    loss=_LOSS, options=InverseDynamicsOptions, second_encoder_fusion="self_attention")
