"""Where the learner runs (``sac.device``): the placement logic on a CPU
machine with faked CUDA device counts, and, only where CUDA exists, a short SAC-LLE training
with the learner on the GPU and the env runner acting on the CPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lle_service.config import ConfigError, Experiment


def experiment(device: str = "auto", method: str = "sac", **lle) -> Experiment:
    return Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 64, "batch_size": 16,
                     "lle_batch_size": 32},
        "sac": {"device": device, "feature_dim": 8, "encoder_hidden": [16],
                "actor_hidden": [16], "critic_hidden": [16]},
        "lle": {"token_size": 2, "n_max_z": 3, "update_interval": 5, **lle},
        "stop": {"env_steps": 1000},
        "tracking": {"enabled": False, "log_every_env_steps": 1},
    })


@pytest.mark.parametrize(("setting", "count", "expected"), [
    ("auto", 0, "cpu"), ("auto", 1, "cuda"), ("auto", 4, "cuda"),
    ("cpu", 0, "cpu"), ("cpu", 2, "cpu"), ("cuda", 1, "cuda"), ("cuda", 8, "cuda"),
])
def test_learner_device_resolves_the_setting(setting, count, expected):
    from lle_service.builder import learner_device

    assert learner_device(setting, count) == expected


def test_cuda_without_a_device_is_one_line_naming_the_field():
    from lle_service.builder import learner_device

    with pytest.raises(ConfigError) as err:
        learner_device("cuda", 0)
    assert len(err.value.errors) == 1 and err.value.errors[0].startswith("sac.device: 'cuda'")
    with pytest.raises(ValueError, match="sac.device"):
        experiment(device="gpu")


@pytest.mark.parametrize(("device", "count", "gpus"), [
    ("auto", 0, 0), ("auto", 1, 1), ("cuda", 2, 1), ("cpu", 1, 0)])
def test_rllib_config_puts_only_the_learner_on_the_gpu(monkeypatch, device, count, gpus):
    """The built RLlib config with a faked device count: the local learner gets a GPU
    (num_gpus_per_learner), the env runners never do."""
    from lle_service import builder

    monkeypatch.setattr(builder.torch.cuda, "device_count", lambda: count)
    config = builder.build_algorithm_config(experiment(device, method="sac_lle"))
    assert config.num_learners == 0
    assert config.num_gpus_per_learner == gpus
    assert config.num_gpus_per_env_runner == 0


def test_the_learner_moves_a_batch_to_its_device_once_through_pinned_memory():
    """The direct batch path's transfer on the CPU: the numpy column is used in place, no
    copy (the pinned transfer to a GPU runs in the CUDA test below)."""
    from rllib_models.sac_learner import BackboneSACLearner

    learner = BackboneSACLearner.__new__(BackboneSACLearner)
    learner._device = torch.device("cpu")
    column = np.arange(12, dtype=np.float32).reshape(4, 3)
    tensor = learner._to_device(column)
    assert tensor.data_ptr() == column.ctypes.data


@pytest.mark.integration
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_sac_lle_trains_with_the_learner_on_cuda_and_acts_on_the_cpu(ray_local):
    from ray.rllib.core import DEFAULT_MODULE_ID

    from lle_service.builder import build_algorithm_config

    algo = build_algorithm_config(experiment("cuda", method="sac_lle")).build_algo()
    try:
        learner = algo.learner_group._learner
        module = learner.module[DEFAULT_MODULE_ID].unwrapped()
        assert all(p.device.type == "cuda" for p in module.parameters())
        env_module = algo.get_module()
        assert all(p.device.type == "cpu" for p in env_module.parameters())
        algo.training_step()  # warm-up
        for _ in range(12):  # 12 updates, LLE updates after every 5th
            algo.training_step()
        assert learner._counters[DEFAULT_MODULE_ID].critic_updates == 12
        learner_state = {k: v.cpu() for k, v in module.state_dict().items()}
        for name, value in env_module.state_dict().items():
            torch.testing.assert_close(value, learner_state[name])  # copied after the cycle
        sampled = algo._train_batch(16).policy_batches[DEFAULT_MODULE_ID]
        assert learner._to_device(sampled["obs"]).device.type == "cuda"
        assert all(torch.isfinite(p).all() for p in module.parameters())
    finally:
        algo.stop()
