"""SAC-LLE's representation updates as pure functions of (module, optimizer, tensors), shared
by the learner and the plain-torch reference loop (Algorithms 1-2 of the paper).

``module`` is a ``SACLLERLModule`` (or anything with ``lle_embedding`` and ``decoder``).
"""

from __future__ import annotations

import torch

from rllib_models.lle import (
    lle_embedding_loss,
    minimize_with_early_stopping,
    reconstruction_loss,
    valid_neighbour_mask,
)


def lle_reconstruction_step(
    module, optimizer: torch.optim.Optimizer, obs: torch.Tensor, lambda_rec: float
) -> torch.Tensor | None:
    """Algorithm 1's per-SAC-update step: one step on lambda_rec * L_rec (eq. 3) over the
    LLE encoder and A. obs [B, D]. Returns the detached loss, None if skipped."""
    if lambda_rec == 0:
        return None  # the no-regularizer ablation: no eq.-3 term anywhere
    loss = lambda_rec * reconstruction_loss(obs, module.decoder(module.lle_embedding(obs)))
    if not torch.isfinite(loss):
        return None
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.detach()


def lle_embedding_update(
    module,
    optimizer: torch.optim.Optimizer,
    x: torch.Tensor,
    neighbours: torch.Tensor,
    mask: torch.Tensor,
    weights: torch.Tensor,
    *,
    lambda_rec: float,
    eps: float,
    max_steps: int,
) -> dict[str, float]:
    """Algorithm 2's z loop: minimise L_z (eq. 2) + lambda_rec * L_rec (eq. 3) over the LLE
    encoder and A with W fixed, early-stopped.

    x [B, D], neighbours [B, K, D], mask [B, K] bool, weights [B, K]. Returns the last
    losses and the iterations used."""
    b, k, dim = neighbours.shape
    # Neighbours the W solve dropped (non-finite differences) must not enter L_z either.
    mask = valid_neighbour_mask(x, neighbours, mask)
    parts: dict[str, torch.Tensor] = {}

    def loss_fn() -> torch.Tensor:
        # One encoder pass over the states and their neighbours (eq. 2 needs both).
        z_all = module.lle_embedding(torch.cat([x, neighbours.reshape(b * k, dim)]))
        z, z_n = z_all[:b], z_all[b:].reshape(b, k, -1)
        parts["loss_z"] = lle_embedding_loss(z, z_n, weights, mask)
        parts["loss_rec"] = reconstruction_loss(x, module.decoder(z))
        return parts["loss_z"] + lambda_rec * parts["loss_rec"]

    def step_fn(loss: torch.Tensor) -> None:
        if not torch.isfinite(loss):
            return  # never write a non-finite step into the weights
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    info = minimize_with_early_stopping(loss_fn, step_fn, eps=eps, max_steps=max_steps)
    return {"loss_z": float(parts["loss_z"].detach()),
            "loss_rec": float(parts["loss_rec"].detach()),
            "z_iterations": float(info.iterations)}
