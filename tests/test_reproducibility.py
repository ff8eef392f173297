"""Same seed, same config: the same run. Two short trainings of each kind through the whole
RLlib path (env runner sampling, the ring buffer, the learner, evaluation) must log identical
metrics, and a different seed must not; otherwise a seed is not a replicate and no comparison
across methods is meaningful."""

from __future__ import annotations

import pytest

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
