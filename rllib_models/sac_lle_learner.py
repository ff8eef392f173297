"""The SAC-LLE learner: the backbone's SAC step plus the LLE objectives (Algorithms 1-2).

* Its own optimizer ("lle", Adam at lr_z) over the LLE encoder and the decoder A only
  (``rllib_models.sac_learner.optimizer_groups``), registered with RLlib so its state is
  checkpointed with the learner.
* Per SAC update (Algorithm 1, line "update z_LLE with eq. 3"): one L_rec step on the
  minibatch's states, taken with the critic step (one LLE-encoder forward, one backward over
  disjoint parameter sets: ``rllib_models.sac_update``); the joint variant, whose encoder
  SAC shares, takes it separately after the SAC update.
* ``lle_update``: the full LLE_Update (Algorithm 2) on a fresh batch of ``lle_batch_size``
  states with their temporal neighbours: W by the LLE learner connector (eq. 1), then the z
  loop on L_z + lambda_rec * L_rec (eqs. 2-3) with early stopping. The algorithm calls it
  on ``rllib_models.lle_schedule``'s schedule (every ``update_interval`` SAC updates or env
  steps) through ``LearnerGroup.foreach_learner``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.utils.typing import ModuleID

from rllib_models.lle_connector import (
    LLE_NEIGHBOUR_MASK,
    LLE_NEIGHBOUR_OBS,
    LLE_WEIGHT_INFO,
    LLE_WEIGHTS,
    AddLLENeighbourColumns,
)
from rllib_models.lle_update import lle_embedding_update, lle_reconstruction_step
from rllib_models.sac_learner import BackboneSACLearner
from rllib_models.sac_update import SACOptimizers
from rllib_models.sac_lle_module import SACLLERLModule


class SACLLELearner(BackboneSACLearner):
    def build(self) -> None:
        super().build()
        pieces = [p for p in self._learner_connector.connectors
                  if isinstance(p, AddLLENeighbourColumns)]
        if len(pieces) != 1:
            raise ValueError("SACLLELearner needs exactly one AddLLENeighbourColumns piece "
                             "in its learner connector (see BackboneSACConfig)")
        self._lle_connector = pieces[0]

    def _update_optimizers(self, module_id: ModuleID, module: SACLLERLModule) -> SACOptimizers:
        optimizers = super()._update_optimizers(module_id, module)
        if not module.joint:  # disjoint parameter sets: L_rec joins the critic's backward
            optimizers.lle = self.get_optimizer(module_id, "lle")
        return optimizers

    def _after_sac_step(self, module_id, module: SACLLERLModule, batch, stats) -> None:
        if not module.joint:
            return  # sac_update took the L_rec step with the critic step
        # Joint: the encoder is shared with SAC, so L_rec steps after the critic step, on the
        # encoder the critic step just moved (Algorithm 1's order).
        loss = lle_reconstruction_step(
            module, self.get_optimizer(module_id, "lle"), batch[Columns.OBS],
            self.config.get_config_for_module(module_id).lle["lambda_rec"],
        )
        if loss is not None:
            stats["lle_rec_loss"] = loss

    def lle_update(
        self,
        *,
        batch: dict[str, np.ndarray] | None = None,
        episodes: list | None = None,
        module_id: ModuleID = DEFAULT_MODULE_ID,
    ) -> dict[str, float]:
        """Algorithm 2 on ``batch`` (ring-buffer columns: obs, lle_neighbour_obs,
        lle_neighbour_mask) or on ``episodes`` (through the full learner pipeline).
        Returns the logged values (losses, iterations, seconds)."""
        t0 = time.perf_counter()
        config = self.config.get_config_for_module(module_id)
        module: SACLLERLModule = self.module[module_id].unwrapped()
        shared: dict[str, Any] = {}
        if episodes is not None:
            columns = self._learner_connector(
                rl_module=self.module, batch={}, episodes=episodes, shared_data=shared,
                metrics=self.metrics,
            )[module_id]
        else:
            columns = self._lle_connector(
                rl_module=self.module, batch={module_id: dict(batch)}, episodes=[],
                shared_data=shared,
            )[module_id]
        def tensor(column: str, dtype: torch.dtype) -> torch.Tensor:
            value = columns[column]
            value = value.cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
            return torch.as_tensor(value, dtype=dtype, device=self._device)

        x = tensor(Columns.OBS, torch.float32)
        x_n = tensor(LLE_NEIGHBOUR_OBS, torch.float32)
        mask = tensor(LLE_NEIGHBOUR_MASK, torch.bool)
        weights = tensor(LLE_WEIGHTS, torch.float32)
        z_result = lle_embedding_update(
            module, self.get_optimizer(module_id, "lle"), x, x_n, mask, weights,
            lambda_rec=config.lle["lambda_rec"], eps=config.lle["eps_z"],
            max_steps=config.lle["n_max_z"],
        )
        w_info = shared.get(LLE_WEIGHT_INFO, {})
        nan = float("nan")
        result = {
            **{key: w_info.get(key, nan) for key in (
                "loss_w", "loss_w_closed_form", "w_gap", "w_capped_fraction", "w_iterations",
                "w_seconds")},
            **z_result,
            "seconds": time.perf_counter() - t0,
        }
        self.metrics.log_dict(result, key=(module_id, "lle"), window=1)
        return result
