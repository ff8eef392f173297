"""Same seed, same config: the same run. Two short trainings of each kind through the whole
RLlib path (env runner sampling, the ring buffer, the learner, evaluation) must log identical
metrics, and a different seed must not; otherwise a seed is not a replicate and no comparison
across methods is meaningful. Lift is the case that needs each training env's constructor seed:
robosuite draws its cube size when the env is built, and no reset seed redraws it."""

from __future__ import annotations

from pathlib import Path

import pytest

from lle_service.checkpoints import WEIGHTS_FILE
from lle_service.config import Experiment
from lle_service.orchestration.training import train

pytestmark = pytest.mark.integration

#: Wall-clock metrics differ between runs by nature; everything else must not.
TIMING = ("perf/", "lle/seconds", "lle/w_seconds", "lle/seconds_total")


def experiment(method: str, seed: int) -> Experiment:
    tiny = [16]
    return Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "seed": seed,
        "protocol": {"preset": "default", "learning_starts": 150, "batch_size": 32,
                     "lle_batch_size": 64},
        "sac": {"feature_dim": 8, "encoder_hidden": tiny, "actor_hidden": tiny,
                "critic_hidden": tiny, "buffer_size": 2000},
        "lle": {"token_size": 4, "n_max_w": 5, "n_max_z": 5},
        "stop": {"env_steps": 400},
        "eval": {"interval_env_steps": 200, "episodes": 1},
        "tracking": {"enabled": False, "log_every_env_steps": 100},
    })


def metrics(method: str, seed: int) -> list[dict[str, float]]:
    result = train(experiment(method, seed), progress=None)
    return [{k: v for k, v in row.items() if not k.startswith(TIMING)}
            for row in result.history]


@pytest.mark.parametrize("method", ["sac", "sac_lle"])
def test_same_seed_same_metrics(method, ray_local, in_tmp_cwd):
    first, second = metrics(method, 3), metrics(method, 3)
    assert len(first) == len(second) >= 3
    assert any("eval/episode_return_mean" in row for row in first)
    assert any("learner/critic_loss" in row for row in first)
    if method == "sac_lle":
        assert any("lle/loss_z" in row for row in first)
    for a, b in zip(first, second):
        assert a == b  # bit-identical: the same floats, not merely close
    if method == "sac":  # the seed is what makes them equal: another one differs
        other = metrics(method, 4)
        assert [r.get("learner/critic_loss") for r in other] != [
            r.get("learner/critic_loss") for r in first]


def lift_experiment(seed: int) -> Experiment:
    """A tiny Lift training: six 50-step episodes, 200 updates of 16-wide nets."""
    tiny = [16]
    return Experiment.model_validate({
        "env": "Lift", "method": "sac", "seed": seed,
        "protocol": {"preset": "default", "horizon": 50, "learning_starts": 100,
                     "batch_size": 32},
        "sac": {"feature_dim": 8, "encoder_hidden": tiny, "actor_hidden": tiny,
                "critic_hidden": tiny, "buffer_size": 2000},
        "stop": {"env_steps": 300},
        "eval": {"interval_env_steps": 0, "episodes": 1},
        "tracking": {"enabled": False, "log_every_env_steps": 100},
    })


def test_same_seed_same_weights_on_lift(ray_local, in_tmp_cwd):
    """Two Lift trainings of one seed end with byte-identical weights and the same
    evaluation return. Built without a constructor seed, each training's env drew its own
    cube size, and the two runs' data, weights and returns drifted apart."""
    runs = []
    for _ in range(2):  # both write the same checkpoint folder: read each one at once
        result = train(lift_experiment(3), progress=None)
        runs.append((result.final_eval_return,
                     (Path(result.checkpoint) / WEIGHTS_FILE).read_bytes()))
    (first_return, first_weights), (second_return, second_weights) = runs
    assert first_return is not None
    assert first_return == second_return  # exact floats
    assert first_weights == second_weights
