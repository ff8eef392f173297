"""The LLE learner connector: temporal-neighbour columns for the LLE update (docs/design.md §4).

Adds, for every state of the batch,

* ``lle_neighbour_obs``  [B, w-1, D]: its trajectory-local neighbours (zeros where masked),
* ``lle_neighbour_mask`` [B, w-1] bool: which neighbour slots are real,
* ``lle_weights``        [B, w-1]: the reconstruction weights W of eq. 1, if a solver is set.

It works on both of RLlib's learner paths:

* **episodes** (``Learner.update(episodes=...)``, RLlib's own pipeline): it sits before
  ``BatchIndividualItems`` and derives the neighbours of each step from its episode, in the
  same per-episode order ``AddObservationsFromEpisodesToBatch`` adds the observations;
* **batch** (docs/design.md §7: ``Learner.update(batch=...)`` skips the pipeline): the ring
  buffer already gathered the neighbours by index arithmetic, so the piece validates them and
  adds the weights; the SAC-LLE learner calls this piece itself for its LLE update.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from ray.rllib.connectors.connector_v2 import ConnectorV2
from ray.rllib.core.columns import Columns

from rllib_models.lle import (
    lle_weight_loss,
    solve_weights_closed_form,
    solve_weights_gradient_descent,
    temporal_window,
)

LLE_NEIGHBOUR_OBS = "lle_neighbour_obs"
LLE_NEIGHBOUR_MASK = "lle_neighbour_mask"
LLE_WEIGHTS = "lle_weights"
#: shared_data key under which the piece reports its W solve (loss_w, loss_w_closed_form,
#: w_gap, w_capped_fraction, w_iterations, w_seconds).
LLE_WEIGHT_INFO = "lle_weight_info"


def episode_neighbours(obs: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Neighbours of every step of one episode chunk. obs [n, D] -> ([n, w-1, D], [n, w-1])."""
    n = len(obs)
    steps = torch.arange(n)
    cap = window - 1
    offsets, mask = temporal_window(
        torch.clamp(steps, max=cap), torch.clamp(n - 1 - steps, max=cap), window
    )
    index = (steps[:, None] + offsets).clamp(0, n - 1).numpy()
    mask_np = mask.numpy()
    neighbours = obs[index] * mask_np[..., None]
    return neighbours.astype(np.float32), mask_np


class AddLLENeighbourColumns(ConnectorV2):
    """Learner-connector piece adding the LLE columns (see module docstring).

    Args:
        window: temporal window w (w-1 neighbours per state).
        w_solver: None (no weights column), "gradient_descent" or "closed_form".
        lr_w, eps_w, n_max_w: the gradient-descent solver's settings (Algorithm 2).
        closed_form_reg: the closed form's regulariser (times trace(C)).
    """

    def __init__(
        self,
        input_observation_space=None,
        input_action_space=None,
        *,
        window: int = 5,
        w_solver: str | None = None,
        lr_w: float = 1e-2,
        eps_w: float = 1e-15,
        n_max_w: int = 100,
        closed_form_reg: float = 1e-3,
        **kwargs: Any,
    ):
        super().__init__(input_observation_space, input_action_space, **kwargs)
        if w_solver not in (None, "gradient_descent", "closed_form"):
            raise ValueError(f"unknown w_solver {w_solver!r}")
        self.window = window
        self.w_solver = w_solver
        self.lr_w, self.eps_w, self.n_max_w = lr_w, eps_w, n_max_w
        self.closed_form_reg = closed_form_reg

    def solve_weights(
        self, obs: np.ndarray, neighbours: np.ndarray, mask: np.ndarray
    ) -> tuple[np.ndarray, dict[str, float]]:
        """W [B, w-1] for obs [B, D], neighbours [B, w-1, D], mask [B, w-1], and what the
        solve did: L_W (eq. 1, summed over states, float64), the closed form's L_W on the
        same batch, ``w_gap`` = L_W / L_W(closed form) - 1 (0: as good as the closed form;
        slightly negative is possible, the closed form is regularised), the share of rows
        whose GD step the stability cap decided, iterations and seconds."""
        t0 = time.perf_counter()
        x, x_n, m = (torch.as_tensor(a) for a in (obs, neighbours, mask))
        w_closed = solve_weights_closed_form(x, x_n, m, reg=self.closed_form_reg)
        if self.w_solver == "closed_form":
            w, iterations, capped = w_closed, 0, 0.0
        else:
            w, solve_info = solve_weights_gradient_descent(
                x, x_n, m, lr=self.lr_w, eps=self.eps_w, max_steps=self.n_max_w
            )
            iterations, capped = solve_info.iterations, solve_info.capped_fraction
        seconds = time.perf_counter() - t0  # the closed form for the gap costs ~1 ms
        x64, x_n64 = x.double(), x_n.double()  # float64: no cancellation when |x| >> |dx|
        loss_w = float(lle_weight_loss(x64, x_n64, w.double(), m))
        loss_cf = loss_w if w is w_closed else float(
            lle_weight_loss(x64, x_n64, w_closed.double(), m))
        info = {
            "loss_w": loss_w,
            "loss_w_closed_form": loss_cf,
            "w_gap": loss_w / loss_cf - 1.0 if loss_cf > 0 else 0.0,
            "w_capped_fraction": capped,
            "w_iterations": float(iterations),
            "w_seconds": seconds,
        }
        return w.numpy().astype(np.float32), info

    def __call__(
        self,
        *,
        rl_module,
        batch: dict[str, Any],
        episodes: list,
        explore: bool | None = None,
        shared_data: dict | None = None,
        **kwargs: Any,
    ) -> Any:
        if episodes:
            self._from_episodes(batch, episodes, shared_data)
        else:
            for module_batch in batch.values():
                self._complete_module_batch(module_batch, shared_data)
        return batch

    def _from_episodes(self, batch: dict, episodes: list, shared_data: dict | None) -> None:
        if LLE_NEIGHBOUR_OBS in batch:
            return
        for sa_episode in self.single_agent_episode_iterator(
            episodes, agents_that_stepped_only=False
        ):
            n = len(sa_episode)
            obs = np.asarray(sa_episode.get_observations(slice(0, n)), np.float32).reshape(n, -1)
            neighbours, mask = episode_neighbours(obs, self.window)
            self.add_n_batch_items(batch, LLE_NEIGHBOUR_OBS, neighbours, n, sa_episode)
            self.add_n_batch_items(batch, LLE_NEIGHBOUR_MASK, mask, n, sa_episode)
            if self.w_solver:
                weights, info = self.solve_weights(obs, neighbours, mask)
                self.add_n_batch_items(batch, LLE_WEIGHTS, weights, n, sa_episode)
                if shared_data is not None:  # one report over all episodes
                    total = shared_data.setdefault(LLE_WEIGHT_INFO, {
                        "loss_w": 0.0, "loss_w_closed_form": 0.0, "w_iterations": 0.0,
                        "w_seconds": 0.0, "w_capped_rows": 0.0, "w_rows": 0.0})
                    rows = float(mask.any(-1).sum())
                    for key in ("loss_w", "loss_w_closed_form", "w_seconds"):
                        total[key] += info[key]
                    total["w_iterations"] = max(total["w_iterations"], info["w_iterations"])
                    total["w_capped_rows"] += info["w_capped_fraction"] * rows
                    total["w_rows"] += rows
                    cf = total["loss_w_closed_form"]
                    total["w_gap"] = total["loss_w"] / cf - 1.0 if cf > 0 else 0.0
                    total["w_capped_fraction"] = total["w_capped_rows"] / max(total["w_rows"], 1.0)

    def _complete_module_batch(self, columns: dict, shared_data: dict | None) -> None:
        obs = np.asarray(columns[Columns.OBS], np.float32)
        if LLE_NEIGHBOUR_OBS not in columns:
            raise ValueError(
                f"batch path: the batch needs the {LLE_NEIGHBOUR_OBS!r} and "
                f"{LLE_NEIGHBOUR_MASK!r} columns (TransitionRingBuffer.sample_with_neighbours)"
            )
        neighbours = np.asarray(columns[LLE_NEIGHBOUR_OBS], np.float32)
        mask = np.asarray(columns[LLE_NEIGHBOUR_MASK], bool)
        expected = (len(obs), self.window - 1)
        if neighbours.shape != (*expected, obs.shape[-1]) or mask.shape != expected:
            raise ValueError(
                f"LLE columns have shapes {neighbours.shape} / {mask.shape}; expected "
                f"{(*expected, obs.shape[-1])} / {expected} for window {self.window}"
            )
        if self.w_solver and LLE_WEIGHTS not in columns:
            columns[LLE_WEIGHTS], info = self.solve_weights(obs, neighbours, mask)
            if shared_data is not None:
                shared_data[LLE_WEIGHT_INFO] = info
