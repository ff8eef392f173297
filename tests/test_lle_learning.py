"""SAC-LLE learns: the LLE updates shape the embedding on a trajectory with
real structure, and SAC-LLE with the default LLE settings solves Pendulum-v1."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from ray.rllib.core import DEFAULT_MODULE_ID

from conftest import PENDULUM_BACKBONE
from lle_service.config import Experiment
from rllib_models.lle_connector import LLE_NEIGHBOUR_MASK, LLE_NEIGHBOUR_OBS, episode_neighbours

pytestmark = pytest.mark.integration


def pendulum_sac_lle(seed: int, steps: int, **overrides) -> Experiment:
    """SAC-LLE on Pendulum-v1 with the small backbone; every LLE setting other than the
    token size is the schema's default."""
    data = {
        "env": "Pendulum-v1", "method": "sac_lle", "seed": seed,
        "protocol": {"preset": "default", "learning_starts": 1000, "batch_size": 128,
                     "lle_batch_size": 256},
        "sac": PENDULUM_BACKBONE,
        "lle": {"token_size": 8},
        "stop": {"env_steps": steps},
        "eval": {"interval_env_steps": 0, "episodes": 10},
        "tracking": {"enabled": False},
    }
    data.update(overrides)
    return Experiment.model_validate(data)


def closed_form_weights(x: np.ndarray, neighbours: np.ndarray, mask: np.ndarray,
                        reg: float = 1e-3) -> np.ndarray:
    """LLE weights written here (Roweis & Saul 2000): per state, the sum-to-one w minimising
    ||x_i - sum_j w_j x_j||^2 over its valid neighbours, Gram matrix regularised by
    reg * trace. Independent of the service's W solver."""
    weights = np.zeros(mask.shape)
    for i in range(len(x)):
        idx = np.flatnonzero(mask[i])
        diff = neighbours[i, idx] - x[i]
        gram = diff @ diff.T
        gram += reg * max(np.trace(gram), 1e-12) * np.eye(len(idx)) / len(idx)
        w = np.linalg.solve(gram, np.ones(len(idx)))
        weights[i, idx] = w / w.sum()
    return weights


def relative_embedding_residual(module, batch: dict[str, np.ndarray], weights: np.ndarray) -> float:
    """mean ||z_i - sum_j w_ij z_j||^2 / mean ||z_i - mean z||^2: L_z made scale-free (the
    reconstruction term grows the embedding, which alone would raise an absolute L_z)."""
    x = torch.as_tensor(batch["obs"])
    neighbours = torch.as_tensor(batch[LLE_NEIGHBOUR_OBS])
    with torch.no_grad():
        z = module.lle_embedding(x).numpy()
        zn = module.lle_embedding(neighbours.reshape(-1, x.shape[1])).numpy()
    zn = zn.reshape(*neighbours.shape[:2], -1)
    residual = z - np.einsum("bk,bkf->bf", weights * batch[LLE_NEIGHBOUR_MASK], zn)
    return float((residual ** 2).sum(-1).mean() / ((z - z.mean(0)) ** 2).sum(-1).mean())


def lle_columns(episodes, window: int, shuffle: bool) -> dict[str, np.ndarray]:
    """The ring buffer's LLE columns for the episodes' states: temporal neighbours within each
    episode, of the true time order or (``shuffle``) of a random order (no structure)."""
    rng = np.random.default_rng(0)
    parts = []
    for episode in episodes:
        obs = np.asarray(episode.get_observations())[:-1].astype(np.float32)
        if shuffle:
            obs = obs[rng.permutation(len(obs))]
        parts.append((obs, *episode_neighbours(obs, window)))
    return {"obs": np.concatenate([p[0] for p in parts]),
            LLE_NEIGHBOUR_OBS: np.concatenate([p[1] for p in parts]),
            LLE_NEIGHBOUR_MASK: np.concatenate([p[2] for p in parts])}


def test_loss_z_falls_during_lle_updates_on_a_trajectory_with_structure(ray_local):
    """Two Pendulum episodes (400 random-action steps, env seed 0): consecutive states lie on
    a smooth trajectory, so each state is reconstructed from its temporal neighbours almost
    exactly (relative residual in x 5.7e-5); shuffled in time they are not (2.6e-2).
    Measured once after the lead merge (default LLE settings: closed-form W, 100 z steps per
    update; the module's initial weights are not seeded here), 6 LLE updates: on the
    trajectory the logged loss_z (after each update's z steps) went 0.0113, 0.0113, 0.0106,
    0.0100, 0.0093, 0.0087 and the scale-free L_z under the weights written above fell from
    8.9e-4 before the first update to 1.7e-4, while loss_rec fell 0.078 -> 0.0016 (the
    embedding did not collapse); on the shuffled states the logged loss_z stayed 18x higher
    (0.16 after 6 updates)."""
    from lle_service.builder import build_algorithm_config

    experiment = pendulum_sac_lle(0, 1000, protocol={"preset": "default", "learning_starts": 400,
                                                     "batch_size": 32, "lle_batch_size": 256})
    algo = build_algorithm_config(experiment).build_algo()
    try:
        learner = algo.learner_group._learner
        module = learner.module[DEFAULT_MODULE_ID].unwrapped()
        episodes = algo.env_runner.sample(num_timesteps=400, random_actions=True)
        initial = copy.deepcopy(learner.get_state())
        logged = {}
        for shuffle in (False, True):
            learner.set_state(initial)
            batch = lle_columns(episodes, experiment.lle.window, shuffle)
            weights = closed_form_weights(batch["obs"], batch[LLE_NEIGHBOUR_OBS],
                                          batch[LLE_NEIGHBOUR_MASK])
            x_residual = batch["obs"] - np.einsum(
                "bk,bkf->bf", weights * batch[LLE_NEIGHBOUR_MASK], batch[LLE_NEIGHBOUR_OBS])
            x_relative = (x_residual ** 2).sum(-1).mean() / batch["obs"].var(0).sum()
            before = relative_embedding_residual(module, batch, weights)
            results = [learner.lle_update(batch=batch) for _ in range(6)]
            after = relative_embedding_residual(module, batch, weights)
            assert all(np.isfinite(r["loss_z"]) and np.isfinite(r["loss_rec"]) for r in results)
            logged[shuffle] = results[-1]["loss_z"]
            if not shuffle:
                assert x_relative < 1e-3  # the trajectory is locally linear
                assert results[-1]["loss_z"] < results[0]["loss_z"], results
                assert after < 0.5 * before, (before, after)
                # The embedding did not collapse: it still reconstructs x linearly.
                assert results[-1]["loss_rec"] < 0.5 * results[0]["loss_rec"]
            else:
                assert x_relative > 1e-2  # shuffled: no neighbourhood structure
        assert logged[False] < 0.25 * logged[True], logged
    finally:
        algo.stop()


#: Env steps and the evaluation-return threshold of the learning test (see its docstring).
STEPS = 5000
THRESHOLD = -400.0


def test_sac_lle_learns_pendulum(ray_local, in_tmp_cwd):
    """SAC-LLE (default LLE settings after the lead merge: closed-form W, LLE update every
    lle_batch_size SAC updates; the quick-start backbone) solves Pendulum-v1: the
    deterministic policy's return over 10 episodes is above THRESHOLD after STEPS env steps
    (1,000 random warm-up), as SAC's test in test_training.py asks of SAC.

    Measured curve, this configuration with eval every 1,000 steps (10 episodes), seed 0
    (the test's seed): -1117, -1554, -676, -156, -148, -147, -148, -147 at 1,000 ... 8,000
    steps, i.e. solved (about -150, the random policy is about -1200) from 4,000 steps on and
    flat after; -400 leaves the 5,000-step score a margin of 250 on a curve that moved by
    under 10 over the last 4,000 steps. A second seed (1) was at -1233, -1737, -876 at
    1,000-3,000 steps when its run was lost to a Ray GCS timeout under machine load; the
    threshold rests on seed 0. Re-check it when the LLE solver or schedule defaults change."""
    from lle_service.orchestration.training import train

    result = train(pendulum_sac_lle(0, STEPS), progress=None)
    assert result.final_eval_return is not None
    assert result.final_eval_return > THRESHOLD, result.final_eval_return
