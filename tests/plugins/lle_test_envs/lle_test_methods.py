"""Test-only method of the tests' plugin package (pydantic only: entry points load this in
``lle-service validate`` too): ``host_sync_loss``, whose loss reads a value back to the
host inside the loss (``lle_test_losses.HostSyncLoss``). One process computes it; a batch of
seeds (``seeds_per_trial`` > 1, torch.func.vmap) cannot, which ``tests/test_seed_batch.py``
checks is one line naming this plugin."""

from lle_service.config.methods import MethodSpec

HOST_SYNC_LOSS = MethodSpec(
    description="SAC + a reconstruction loss scaled by a host-side float (test plugin).",
    loss="lle_test_losses:HostSyncLoss")
