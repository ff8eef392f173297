"""The update's speed levers compute what the plain update computed: one LLE-encoder forward
shared by the critic input and L_rec, one backward over losses with disjoint parameter sets,
and the compiled loss functions."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
import torch

from benchmarks.update_cost import separate_steps_update
from rllib_models.sac_lle_module import SACLLERLModule
from rllib_models.sac_update import (
    SACCounters,
    SACHyperparameters,
    SACOptimizers,
    compiled_objectives,
    make_adam,
    sac_update,
)

SMALL = {"feature_dim": 8, "encoder_hidden": [16], "lle_encoder_hidden": [16],
         "actor_hidden": [16, 16],
         "critic_hidden": [16, 16], "fusion": "self_attention", "token_size": 2}


def make_module(**config) -> SACLLERLModule:
    torch.manual_seed(0)
    module = SACLLERLModule(
        observation_space=gym.spaces.Box(-np.inf, np.inf, (5,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (2,), np.float32),
        inference_only=False, model_config={**SMALL, **config})
    module.make_target_networks()
    return module


def optimizers_for(module) -> tuple[SACOptimizers, torch.optim.Optimizer]:
    return (SACOptimizers(critic=make_adam(module.critic_parameters(), 1e-2),
                          actor=make_adam(module.actor_parameters(), 1e-2),
                          alpha=make_adam([module.log_alpha], 1e-2)),
            make_adam(module.lle_parameters(), 1e-2))


def batches(n: int, b: int = 16):
    g = torch.Generator().manual_seed(3)
    return [(torch.randn(b, 5, generator=g), torch.rand(b, 2, generator=g) * 2 - 1,
             torch.randn(b, generator=g), torch.randn(b, 5, generator=g),
             torch.rand(b, generator=g) < 0.2) for _ in range(n)]


def assert_states_close(got_state: dict, expected_state: dict, rtol: float, atol: float,
                        key_bias_atol: float = 1e-3) -> None:
    """Every tensor of two state dicts equal to tolerance. The attention's key bias has an
    identically zero gradient (softmax is invariant to a constant added to a query's scores),
    so Adam turns float noise of a different summation order (inductor's kernels, the fused
    update's one backward) into normalised steps of either sign there (Adam moves a parameter
    by at most about lr per update): that slice gets ``key_bias_atol`` instead."""
    for key, value in expected_state.items():
        got = got_state[key]
        if key.endswith("qkv.bias"):
            e = value.shape[0] // 3
            torch.testing.assert_close(got[e:2 * e], value[e:2 * e], rtol=0, atol=key_bias_atol,
                                       msg=key)
            got, value = torch.cat([got[:e], got[2 * e:]]), torch.cat([value[:e], value[2 * e:]])
        torch.testing.assert_close(got, value, rtol=rtol, atol=atol, msg=key)


HP = SACHyperparameters(gamma=0.99, tau=0.1, policy_frequency=2, target_network_frequency=2,
                        target_entropy=-2.0, autotune_alpha=True, lambda_rec=1.0)


@pytest.mark.parametrize("lambda_rec", [1.0, 0.0])
def test_one_forward_one_backward_equals_the_separate_steps(lambda_rec):
    """Six updates (three actor periods, three Polyak steps) from one state and RNG: the fused
    update (``sac_update`` with the LLE optimizer) leaves every parameter and every Adam
    moment where the separate critic step + L_rec step (the update before the levers) does."""
    hp = SACHyperparameters(**{**vars(HP), "lambda_rec": lambda_rec})
    reference = make_module()
    fused = copy.deepcopy(reference)
    ref_opt, ref_lle = optimizers_for(reference)
    fused_opt, fused_lle = optimizers_for(fused)
    fused_opt.lle = fused_lle
    data = batches(6)
    torch.manual_seed(7)
    ref_counters = SACCounters()
    for batch in data:
        separate_steps_update(reference, ref_opt, ref_lle, hp, ref_counters, *batch)
    torch.manual_seed(7)
    counters = SACCounters()
    for batch in data:
        stats = sac_update(fused, fused_opt, hp, counters, *batch)
        assert ("lle_rec_loss" in stats) == (lambda_rec > 0)
    initial = make_module().state_dict()
    ref_state, fused_state = reference.state_dict(), fused.state_dict()
    moved = {k.split(".")[0] for k in ref_state if not torch.equal(ref_state[k], initial[k])}
    expected = {"encoder", "fusion", "q1", "q2", "actor", "log_alpha", "target_encoder",
                "target_fusion", "target_q1", "target_q2"}
    assert moved == (expected | {"lle_encoder", "decoder"} if lambda_rec else expected)
    assert_states_close(fused_state, ref_state, rtol=1e-5, atol=1e-6)
    for a, b in zip(ref_lle.state_dict()["state"].values(),
                    fused_lle.state_dict()["state"].values()):
        torch.testing.assert_close(a["exp_avg_sq"], b["exp_avg_sq"], rtol=1e-5, atol=1e-9)


def test_non_finite_reconstruction_skips_only_the_lle_step():
    module = make_module()
    optimizers, lle = optimizers_for(module)
    optimizers.lle = lle
    obs, actions, rewards, next_obs, terminateds = batches(1)[0]
    with torch.no_grad():
        module.decoder.bias[0] = float("inf")  # L_rec = inf; the critic loss is finite
    lle_before = [p.detach().clone() for p in module.lle_parameters()]
    q_before = [p.detach().clone() for p in module.q1.parameters()]
    stats = sac_update(module, optimizers, HP, SACCounters(), obs, actions, rewards, next_obs,
                       terminateds)
    assert "critic_loss" in stats and "lle_rec_loss" not in stats
    assert all(torch.equal(a, b) for a, b in zip(lle_before, module.lle_parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(q_before, module.q1.parameters()))


@pytest.mark.integration
def test_compiled_objectives_compute_the_eager_update():
    """torch.compile (inductor) of the loss functions: the same parameters after three updates
    as eager, to float tolerance (inductor reorders float arithmetic; its own random numbers
    are switched to eager's so both sample the same actions)."""
    import torch._inductor.config as inductor_config

    eager_module = make_module(token_size=8)
    compiled_module = copy.deepcopy(eager_module)
    results = []
    compiled = compiled_objectives()
    for module, objectives in ((eager_module, None), (compiled_module, compiled)):
        optimizers, lle = optimizers_for(module)
        optimizers.lle = lle
        counters = SACCounters()
        torch.manual_seed(5)
        with inductor_config.patch(fallback_random=True):
            for batch in batches(3):
                kwargs = {} if objectives is None else {"objectives": objectives}
                sac_update(module, optimizers, HP, counters, *batch, **kwargs)
        results.append(module.state_dict())
    # Three Adam steps at lr 1e-2 bound the key bias's noise-driven drift.
    assert_states_close(results[1], results[0], rtol=1e-4, atol=1e-5, key_bias_atol=3e-2)


def test_sac_compile_reaches_the_learner_config():
    from lle_service.builder import build_algorithm_config
    from lle_service.config import Experiment

    def config(compile_update: bool):
        return build_algorithm_config(Experiment.model_validate({
            "env": "Pendulum-v1", "method": "sac_lle", "sac": {"compile": compile_update},
            "stop": {"env_steps": 6000}}))

    assert config(True).compile_update is True and config(False).compile_update is False


def test_actor_q_values_split_the_first_layer_and_compute_the_same_q_and_action_gradient():
    """``q_values_of_actions`` (the actor loss's Q, first layer split into feature and action
    columns) against Q on the concatenated input, the layout docs/design.md §4 states."""
    module = make_module()
    features = torch.randn(16, module.lle_feature_dim * 2)
    actions = (torch.rand(16, 2) * 2 - 1).requires_grad_(True)

    def concatenated(q: torch.nn.Sequential) -> torch.Tensor:
        return q(torch.cat([features, actions], dim=-1)).squeeze(-1)

    got = module.q_values_of_actions(features, actions)
    expected = (concatenated(module.q1), concatenated(module.q2))
    weights = torch.randn(2, 16)
    got_grad, = torch.autograd.grad((torch.stack(got) * weights).sum(), actions)
    expected_grad, = torch.autograd.grad((torch.stack(expected) * weights).sum(), actions)
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got_grad, expected_grad, rtol=1e-5, atol=1e-6)
    assert got_grad.abs().sum() > 0  # the policy's gradient does reach the actions
