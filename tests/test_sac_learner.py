"""The learner: targets move once per minibatch update (or per target period), the optimizer
split trains what docs/design.md §4 says, the inference-only module carries no learner parts, and
non-finite losses never reach the weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.policy.sample_batch import MultiAgentBatch

pytestmark = pytest.mark.integration

SMALL_NETS = {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
              "critic_hidden": [16]}


def build_algo(**protocol):
    from lle_service.builder import build_algorithm_config
    from lle_service.config import Experiment

    exp = Experiment.model_validate({
        "env": "Pendulum-v1", "method": "sac", "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 64, "batch_size": 16, **protocol},
        "sac": {**SMALL_NETS, "tau": 0.1},
        "stop": {"env_steps": 1000},
        "tracking": {"enabled": False, "log_every_env_steps": 1},  # 1 cycle per training_step
    })
    algo = build_algorithm_config(exp).build_algo()
    algo.training_step()  # random warm-up fills the buffer
    return algo


def learner_of(algo):
    return algo.learner_group._learner


def module_of(algo):
    return learner_of(algo).module[DEFAULT_MODULE_ID].unwrapped()


def batch_of(algo, n: int, rewards: np.ndarray | None = None) -> MultiAgentBatch:
    batch = algo._train_batch(n)
    if rewards is not None:
        batch.policy_batches[DEFAULT_MODULE_ID][Columns.REWARDS] = rewards.astype(np.float32)
    return batch


def params(net) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


@pytest.mark.parametrize(("period", "minibatches"), [(1, 12), (5, 12), (4, 3)])
def test_targets_move_exactly_once_per_target_period(ray_local, period, minibatches):
    algo = build_algo(target_network_frequency=period)
    try:
        learner, module = learner_of(algo), module_of(algo)
        for opt_name in ("critic",):
            for group in learner.get_optimizer(DEFAULT_MODULE_ID, opt_name).param_groups:
                group["lr"] = 0.0  # freeze the online critic so only Polyak moves targets
        with torch.no_grad():
            for _, target in module.get_target_network_pairs():
                for p in target.parameters():
                    p.add_(1.0)  # target = online + 1 everywhere
        online = [params(main) for main, _ in module.get_target_network_pairs()]
        algo.learner_group.update(batch=batch_of(algo, 16 * minibatches), minibatch_size=16,
                                  num_epochs=1, shuffle_batch_per_epoch=False)
        expected_updates = minibatches // period
        for (main, target), before in zip(module.get_target_network_pairs(), online):
            for p_main, p_before, p_target in zip(main.parameters(), before, target.parameters()):
                torch.testing.assert_close(p_main.detach(), p_before)  # online frozen
                gap = p_target.detach() - p_main.detach()
                torch.testing.assert_close(
                    gap, torch.full_like(gap, 0.9 ** expected_updates), rtol=1e-5, atol=1e-6
                )
        assert learner._counters[DEFAULT_MODULE_ID].target_updates == expected_updates
        assert learner._counters[DEFAULT_MODULE_ID].critic_updates == minibatches
    finally:
        algo.stop()


def test_optimizer_split_and_policy_frequency(ray_local):
    algo = build_algo(policy_frequency=2)
    try:
        module = module_of(algo)
        before = {name: params(getattr(module, name)) for name in ("encoder", "actor", "q1", "q2")}
        alpha_before = module.log_alpha.detach().clone()
        # One minibatch: a critic step only (the actor waits for every 2nd critic step).
        algo.learner_group.update(batch=batch_of(algo, 16), minibatch_size=16)
        changed = {name: any(not torch.equal(a, b) for a, b in zip(before[name], params(getattr(module, name))))
                   for name in before}
        assert changed == {"encoder": True, "actor": False, "q1": True, "q2": True}
        assert torch.equal(module.log_alpha.detach(), alpha_before)
        # Second minibatch: critic step, then actor and alpha steps.
        actor_before, encoder_before = params(module.actor), params(module.encoder)
        algo.learner_group.update(batch=batch_of(algo, 16), minibatch_size=16)
        assert any(not torch.equal(a, b) for a, b in zip(actor_before, params(module.actor)))
        assert not torch.equal(module.log_alpha.detach(), alpha_before)
        # The actor's loss never trains the encoder: with the critic frozen, an actor
        # step leaves the encoder untouched.
        learner = learner_of(algo)
        for group in learner.get_optimizer(DEFAULT_MODULE_ID, "critic").param_groups:
            group["lr"] = 0.0
        encoder_before = params(module.encoder)
        algo.learner_group.update(batch=batch_of(algo, 32), minibatch_size=16)
        assert all(torch.equal(a, b) for a, b in zip(encoder_before, params(module.encoder)))
    finally:
        algo.stop()


def test_inference_module_has_only_encoder_and_actor_and_stays_in_sync(ray_local):
    algo = build_algo()
    try:
        env_module = algo.get_module()
        names = {name.split(".")[0] for name, _ in env_module.named_parameters()}
        assert names == {"encoder", "actor"}
        assert env_module.inference_only
        # Learner and env runner share one process: the env runner acts with the learner's
        # own parameter tensors (no weight sync needed), also right after an update.
        learner_params = dict(module_of(algo).named_parameters())
        for name, param in env_module.named_parameters():
            assert param.data_ptr() == learner_params[name].data_ptr(), name
        algo.training_step()
        learner_state = module_of(algo).state_dict()
        for name, tensor in env_module.state_dict().items():
            torch.testing.assert_close(tensor, learner_state[name])
    finally:
        algo.stop()


def test_non_finite_reward_skips_the_update_and_keeps_weights_finite(ray_local):
    algo = build_algo()
    try:
        module = module_of(algo)
        before = params(module.q1)
        rewards = np.zeros(16)
        rewards[3] = np.nan
        results = algo.learner_group.update(batch=batch_of(algo, 16, rewards), minibatch_size=16)
        assert all(torch.equal(a, b) for a, b in zip(before, params(module.q1)))
        assert all(torch.isfinite(p).all() for p in module.parameters())
        assert learner_of(algo)._counters[DEFAULT_MODULE_ID].skipped_updates == 1
        del results
    finally:
        algo.stop()


def test_fast_batch_path_computes_the_same_update_as_the_straightforward_paths(ray_local):
    """docs/design.md §7's direct batch path (BackboneSACLearner.update) against (a) RLlib's own
    Learner.update minibatch iterator and (b) plain calls of sac_update on a copy of the
    module: the same parameters after three minibatch updates, from the same state and RNG."""
    import copy

    from ray.rllib.core.learner.learner import Learner
    from ray.rllib.core.learner.training_data import TrainingData

    from rllib_models.sac_update import (
        SACCounters,
        SACHyperparameters,
        SACOptimizers,
        make_adam,
        sac_update,
    )

    algo = build_algo(policy_frequency=2, target_network_frequency=2)
    try:
        learner, module = learner_of(algo), module_of(algo)
        batch = batch_of(algo, 48)
        names = ("critic", "actor", "alpha")
        module_state = copy.deepcopy(module.state_dict())
        optimizer_states = {n: copy.deepcopy(learner.get_optimizer(DEFAULT_MODULE_ID, n).state_dict())
                            for n in names}

        def reset_learner():
            module.load_state_dict(module_state)
            for n in names:
                learner.get_optimizer(DEFAULT_MODULE_ID, n).load_state_dict(optimizer_states[n])
            learner._counters.clear()

        # (fast) the direct batch path.
        torch.manual_seed(123)
        algo.learner_group.update(batch=batch, minibatch_size=16, num_epochs=1,
                                  shuffle_batch_per_epoch=False)
        fast = copy.deepcopy(module.state_dict())
        assert learner._counters[DEFAULT_MODULE_ID].critic_updates == 3

        # (a) RLlib's own minibatch iterator (Learner.update, bypassing our override).
        reset_learner()
        torch.manual_seed(123)
        Learner.update(learner, training_data=TrainingData(batch=batch), minibatch_size=16,
                       num_epochs=1, shuffle_batch_per_epoch=False)
        iterator = copy.deepcopy(module.state_dict())

        # (b) the pure update function on a copy of the initial module and optimizers.
        reset_learner()
        reference = copy.deepcopy(module)
        lr = {"critic": 1e-3, "actor": 3e-4, "alpha": 1e-3}  # the default protocol's
        optimizers = SACOptimizers(
            critic=make_adam(reference.critic_parameters(), lr["critic"]),
            actor=make_adam(reference.actor_parameters(), lr["actor"]),
            alpha=make_adam([reference.log_alpha], lr["alpha"]))
        for n in names:
            getattr(optimizers, n).load_state_dict(optimizer_states[n])
        hp = SACHyperparameters(gamma=0.99, tau=0.1, policy_frequency=2,
                                target_network_frequency=2, target_entropy=-1.0,
                                autotune_alpha=True)
        columns = {k: torch.from_numpy(np.asarray(v))
                   for k, v in batch.policy_batches[DEFAULT_MODULE_ID].items()}
        counters = SACCounters()
        torch.manual_seed(123)
        for start in range(0, 48, 16):
            mb = {k: v[start:start + 16] for k, v in columns.items()}
            sac_update(reference, optimizers, hp, counters, mb[Columns.OBS], mb[Columns.ACTIONS],
                       mb[Columns.REWARDS], mb[Columns.NEXT_OBS], mb[Columns.TERMINATEDS])
        plain = reference.state_dict()

        assert any(not torch.equal(fast[k], module_state[k]) for k in fast)  # it trained
        for key, value in fast.items():
            torch.testing.assert_close(value, iterator[key], rtol=1e-6, atol=1e-7, msg=key)
            torch.testing.assert_close(value, plain[key], rtol=1e-6, atol=1e-7, msg=key)
    finally:
        algo.stop()
