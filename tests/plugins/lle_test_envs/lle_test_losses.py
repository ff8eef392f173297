"""The loss of the tests' plugin method ``host_sync_loss`` (``lle_test_methods``)."""

import torch.nn.functional as F
from torch import nn

from rllib_models.aux_losses import AuxiliaryLoss


class HostSyncLoss(AuxiliaryLoss):
    """MSE of a linear decoder of z to x, divided by its own value read as a Python float
    (``.item()``): a data-dependent host value, fine for one seed, impossible under vmap."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.decoder = nn.Linear(self.feature_dim, self.obs_dim)

    def forward(self, *, module, z, obs, actions, rewards, next_obs, terminateds):
        loss = F.mse_loss(self.decoder(z), obs)
        return loss / (1.0 + loss.item()), {}
