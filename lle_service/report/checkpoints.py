"""Checkpoint-based parts of ``lle-service report``: the local reconstruction error of ``sac``
vs ``sac_lle`` (the paper's histogram, with ``sac_recon`` beside them) and the attention maps
of ``sac_lle``.

Each analysed run's ``checkpoint/`` artifact is loaded and its deterministic policy rolled
out on a fresh env with held-out seeds (:func:`lle_service.rollout.rollout`). The embedding
whose neighbourhood structure is measured:

* ``sac``: the reward encoder's features f(s) = e_r(s) (``module.features``), the only
  representation plain SAC has;
* ``sac_recon``: the same features f(s) = e_r(s), the z its decoder reconstructs x from (its
  auxiliary loss shapes them directly);
* ``sac_lle``: the LLE encoder's z_lle = e_lle(s) (``module.lle_embedding``), the
  representation the LLE losses shape.

All are d-dimensional. The error is :func:`rllib_models.lle.local_reconstruction_error`
over all states of a run's rollouts, with k = min(10, d) neighbours (the metric is only
informative for k <= d) and ``normalize=True`` (divided by the embedding's mean per-dimension
variance, so an embedding is not rewarded for merely being small: the two encoders' scales
are unrelated).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lle_service.checkpoints import load_checkpoint
from lle_service.report.attention import stage_means
from lle_service.rollout import rollout
from rllib_models.lle import local_reconstruction_error

#: Methods whose embedding is measured, and how each is described in the report.
EMBEDDINGS = {
    "sac": "reward encoder features f(s) = e_r(s) (module.features)",
    "sac_recon": "reward encoder features f(s) = e_r(s), the z its decoder reconstructs x "
                 "from (module.features)",
    "sac_lle": "LLE encoder z_lle = e_lle(s) (module.lle_embedding)",
}
ATTENTION_METHOD = "sac_lle"
MAX_NEIGHBOURS = 10
#: Rollout seeds start here: far from the training and evaluation seeds.
ROLLOUT_SEED = 2_000_000


@dataclass(frozen=True)
class CheckpointAnalysis:
    """One run's per-state local reconstruction errors and (sac_lle) stage attention maps."""

    errors: np.ndarray
    attention: dict[str, np.ndarray] | None
    returns: list[float]


def embedding(module: Any, method: str, obs: torch.Tensor) -> torch.Tensor:
    """The embedding measured for ``method`` (see the module docstring): [N, d]."""
    with torch.no_grad():
        if method in ("sac", "sac_recon"):
            return module.features(obs)
        if method == "sac_lle":
            return module.lle_embedding(obs)
    raise ValueError(f"no embedding defined for method {method!r}; known: {', '.join(EMBEDDINGS)}")


def local_errors(module: Any, method: str, observations: list[np.ndarray]) -> np.ndarray:
    """Per-state normalised local reconstruction error over all rollout states."""
    obs = torch.as_tensor(np.concatenate(observations), dtype=torch.float32)
    z = embedding(module, method, obs)
    k = min(MAX_NEIGHBOURS, z.shape[1])
    return local_reconstruction_error(obs, z, k=k, normalize=True).double().numpy()


def analyse_checkpoint(path: Path, method: str, *, episodes: int) -> CheckpointAnalysis:
    """Roll out a checkpoint's policy and measure it (attention only for sac_lle)."""
    module, experiment, _ = load_checkpoint(path)
    record = rollout(module, experiment, episodes, seed=ROLLOUT_SEED,
                     record_attention=method == ATTENTION_METHOD)
    return CheckpointAnalysis(
        errors=local_errors(module, method, record.observations),
        attention=stage_means(record.attention) if record.attention else None,
        returns=record.returns,
    )
