"""The auxiliary-loss baselines (docs/design.md §4 "Baselines"): each loss trains the
encoder and the actor loss does not, each loss can learn a learnable target, SPR's target
moves only by its EMA, DBC's distance is a symmetric pseudometric, no auxiliary network
reaches the inference module, the schema validates the methods and settings, and each
method trains end to end through RLlib with its metric in MLflow."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from lle_service.builder import model_config_for
from lle_service.config import ConfigError, Experiment, parse_config
from lle_service.config.methods import get_method, known_methods
from rllib_models.aux_losses import bisimulation_distance, gaussian_w2
from rllib_models.sac_losses import actor_loss, squashed_gaussian_sample
from rllib_models.sac_module import SACBackboneRLModule
from rllib_models.sac_update import (
    SACCounters,
    SACHyperparameters,
    SACOptimizers,
    make_adam,
    sac_update,
)

BASELINES = ["sac_recon", "sac_next", "sac_reward", "sac_spr", "sac_dbc"]
OBS_DIM, ACTION_DIM, BATCH = 6, 2, 256
SMALL = {"feature_dim": 16, "encoder_hidden": [64], "actor_hidden": [32],
         "critic_hidden": [32]}


def experiment(method: str, **options: float) -> Experiment:
    return Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "stop": {"env_steps": 6000},
        "sac": {**SMALL, "auxiliary": {"hidden": 64}}, "method_options": options,
    })


def make_module(method: str, *, inference_only: bool = False,
                **options: float) -> SACBackboneRLModule:
    """The backbone module with the builder's model_config for ``method``, on a synthetic
    D = 6, A = 2 task (the model_config does not depend on the env)."""
    torch.manual_seed(0)
    module = SACBackboneRLModule(
        observation_space=gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
        action_space=gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
        inference_only=inference_only,
        model_config=model_config_for(experiment(method, **options)),
    )
    if not inference_only:
        module.make_target_networks()
    return module


def learnable_batch(seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed batch whose targets are learnable from (x, a): next state and reward are
    linear functions of state and action."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(BATCH, OBS_DIM, generator=g)
    actions = torch.rand(BATCH, ACTION_DIM, generator=g) * 2 - 1
    m_obs = torch.randn(OBS_DIM, OBS_DIM, generator=g) / math.sqrt(OBS_DIM)
    m_act = torch.randn(ACTION_DIM, OBS_DIM, generator=g)
    w_obs, w_act = torch.randn(OBS_DIM, generator=g), torch.randn(ACTION_DIM, generator=g)
    return {"obs": obs, "actions": actions, "rewards": obs @ w_obs + actions @ w_act,
            "next_obs": obs @ m_obs + actions @ m_act}


def aux_loss(module: SACBackboneRLModule, batch: dict[str, torch.Tensor],
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The method's loss and its metrics named as the critic step logs them (the loss as
    aux/<method>, the loss's own metrics as aux/<key>)."""
    aux = module.auxiliary
    loss, metrics = aux(module=module, z=module.features(batch["obs"]),
                        terminateds=torch.zeros(BATCH), **batch)
    return loss, {aux.metric: loss.detach(), **{f"aux/{k}": v for k, v in metrics.items()}}


def trainable_aux_params(module: SACBackboneRLModule) -> list[torch.nn.Parameter]:
    return [p for p in module.auxiliary.parameters() if p.requires_grad]


def sac_step(module: SACBackboneRLModule, batch: dict[str, torch.Tensor],
             optimizers: SACOptimizers, counters: SACCounters) -> dict[str, torch.Tensor]:
    hp = SACHyperparameters(gamma=0.99, tau=0.005, policy_frequency=1,
                            target_network_frequency=1, target_entropy=-float(ACTION_DIM),
                            autotune_alpha=True)
    return sac_update(module, optimizers, hp, counters, batch["obs"], batch["actions"],
                      batch["rewards"], batch["next_obs"], torch.zeros(BATCH))


def optimizers_for(module: SACBackboneRLModule) -> SACOptimizers:
    return SACOptimizers(critic=make_adam(module.critic_parameters(), 1e-3),
                         actor=make_adam(module.actor_parameters(), 1e-3),
                         alpha=make_adam([module.log_alpha], 1e-3))


# ---- gradients -------------------------------------------------------------------------


@pytest.mark.parametrize("method", BASELINES)
def test_aux_loss_reaches_encoder_and_actor_loss_does_not(method):
    module, batch = make_module(method), learnable_batch()
    loss, stats = aux_loss(module, batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert f"aux/{method}" in stats and not stats[f"aux/{method}"].requires_grad
    loss.backward()
    for name, p in module.encoder.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    for p in trainable_aux_params(module):
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert all(p.grad is None for p in module.actor.parameters())

    # The actor loss as the update computes it: on detached features.
    module.zero_grad(set_to_none=True)
    features = module.features(batch["obs"]).detach()
    pi_actions, logp = squashed_gaussian_sample(*module.policy(features))
    q1, q2 = module.q_values(features, pi_actions)
    actor_loss(logp, torch.min(q1, q2), module.log_alpha.exp()).backward()
    assert all(p.grad is not None for p in module.actor.parameters())
    assert all(p.grad is None for p in module.encoder.parameters())
    assert all(p.grad is None for p in module.auxiliary.parameters())

    # Through the real update (critic step + actor step): each encoder parameter gets
    # exactly one gradient (the critic step's, with the auxiliary loss), the actor exactly
    # one (its own step's).
    module.zero_grad(set_to_none=True)
    accumulated: dict[str, int] = {}

    def count(name: str):
        return lambda _p: accumulated.__setitem__(name, accumulated.get(name, 0) + 1)

    for prefix, net in (("encoder", module.encoder), ("actor", module.actor)):
        for name, p in net.named_parameters():
            p.register_post_accumulate_grad_hook(count(f"{prefix}.{name}"))
    stats = sac_step(module, batch, optimizers_for(module), SACCounters())
    assert f"aux/{method}" in stats and "actor_loss" in stats
    assert accumulated == {name: 1 for name in accumulated}
    assert len(accumulated) == len(list(module.encoder.parameters())) + len(
        list(module.actor.parameters()))


# ---- each loss learns a learnable target ------------------------------------------------


@pytest.mark.parametrize("method", BASELINES)
def test_aux_loss_decreases_on_a_fixed_learnable_batch(method):
    module, batch = make_module(method), learnable_batch()
    params = [*module.encoder.parameters(), *trainable_aux_params(module)]
    optimizer = torch.optim.Adam(params, lr=1e-3)
    history: list[dict[str, float]] = []
    for _ in range(300):
        loss, stats = aux_loss(module, batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        module.auxiliary.after_update(module)
        history.append({k: float(v) for k, v in stats.items()})

    def mean(key: str, rows: list[dict[str, float]]) -> float:
        return float(np.mean([row[key] for row in rows]))

    key = f"aux/{method}"
    first, last = mean(key, history[:5]), mean(key, history[-5:])
    if method == "sac_spr":
        # Negative cosine similarity in [-1, 1]: from about 0 to near-perfect prediction.
        assert last < -0.9 and last < first - 0.5, (first, last)
    elif method == "sac_dbc":
        # The NLL part can go negative: demand a clear drop of the total and of each
        # part that is an error (bisimulation fit, reward MSE).
        assert last < first - 1.0, (first, last)
        for part in ("aux/dbc_bisim", "aux/dbc_reward"):
            assert mean(part, history[-5:]) < 0.5 * mean(part, history[:5]), part
        assert mean("aux/dbc_transition", history[-5:]) < mean("aux/dbc_transition", history[:5])
    else:
        assert last < 0.05 * first, (first, last)


# ---- SPR's EMA target ----------------------------------------------------------------------


def test_spr_target_encoder_moves_only_by_its_ema():
    tau = 0.3
    module, batch = make_module("sac_spr", target_tau=tau), learnable_batch()
    aux = module.auxiliary
    online_nets, target_nets = (module.encoder, aux.projection), (aux.target_encoder,
                                                                  aux.target_projection)
    # Starts as a copy of the reward encoder (and of the projection), distinct tensors.
    for online, target in zip(online_nets, target_nets):
        for p, t in zip(online.parameters(), target.parameters()):
            torch.testing.assert_close(t, p, rtol=0, atol=0)
            assert t.data_ptr() != p.data_ptr() and not t.requires_grad
    target_ids = {id(t) for net in target_nets for t in net.parameters()}
    assert not target_ids & {id(p) for p in module.critic_parameters()}
    assert all(p is not module.target_encoder for p in target_nets)

    encoder_before = [p.detach().clone() for p in module.encoder.parameters()]
    optimizers, counters = optimizers_for(module), SACCounters()
    with torch.no_grad():  # a gap, so the EMA step is visible in every entry
        for net in target_nets:
            for t in net.parameters():
                t.add_(1.0)
    for _ in range(3):
        before = [t.detach().clone() for net in target_nets for t in net.parameters()]
        sac_step(module, batch, optimizers, counters)
        online_after = [p.detach() for net in online_nets for p in net.parameters()]
        after = [t.detach() for net in target_nets for t in net.parameters()]
        for t_before, p, t_after in zip(before, online_after, after):
            torch.testing.assert_close(t_after, tau * p + (1 - tau) * t_before,
                                       rtol=1e-6, atol=1e-6)
    assert all(t.grad is None for net in target_nets for t in net.parameters())
    # The online encoder did train, so the targets tracked a moving encoder.
    assert counters.critic_updates == 3
    assert all(not torch.equal(a, b) for a, b in zip(encoder_before, module.encoder.parameters()))


# ---- DBC's distance ----------------------------------------------------------------------


def test_dbc_distance_is_symmetric_and_zero_on_identical_pairs():
    g = torch.Generator().manual_seed(1)
    r_i, r_j = torch.randn(32, generator=g), torch.randn(32, generator=g)
    mu_i, mu_j = torch.randn(32, 8, generator=g), torch.randn(32, 8, generator=g)
    sigma_i, sigma_j = torch.rand(32, 8, generator=g) + 0.1, torch.rand(32, 8, generator=g) + 0.1
    d_ij = bisimulation_distance(r_i, r_j, mu_i, sigma_i, mu_j, sigma_j, 0.9)
    d_ji = bisimulation_distance(r_j, r_i, mu_j, sigma_j, mu_i, sigma_i, 0.9)
    torch.testing.assert_close(d_ij, d_ji, rtol=0, atol=0)
    assert (d_ij > 0).all()
    zero = bisimulation_distance(r_i, r_i, mu_i, sigma_i, mu_i, sigma_i, 0.9)
    torch.testing.assert_close(zero, torch.zeros(32), rtol=0, atol=0)
    # The closed form on one 2-d pair: W2^2 = ||mu_i - mu_j||^2 + ||sigma_i - sigma_j||^2.
    w2 = gaussian_w2(torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 1.0]]),
                     torch.tensor([[3.0, 0.0]]), torch.tensor([[1.0, 5.0]]))
    torch.testing.assert_close(w2, torch.tensor([5.0]))
    torch.testing.assert_close(
        bisimulation_distance(torch.tensor([1.0]), torch.tensor([-1.0]),
                              torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 1.0]]),
                              torch.tensor([[3.0, 0.0]]), torch.tensor([[1.0, 5.0]]), 0.5),
        torch.tensor([2.0 + 0.5 * 5.0]))


def test_dbc_bisimulation_loss_is_zero_when_every_pair_is_identical():
    module = make_module("sac_dbc")
    row = learnable_batch()
    batch = {k: v[:1].expand(BATCH, *v.shape[1:]).contiguous() for k, v in row.items()}
    _, stats = aux_loss(module, batch)
    assert float(stats["aux/dbc_bisim"]) == 0.0
    assert set(stats) == {"aux/sac_dbc", "aux/dbc_bisim", "aux/dbc_transition",
                          "aux/dbc_reward"}


def test_dbc_bisimulation_target_is_detached_and_the_models_train_the_encoder():
    module, batch = make_module("sac_dbc"), learnable_batch()
    dbc = module.auxiliary
    z = module.features(batch["obs"])
    parts = dbc.losses(module, z, batch["actions"], batch["rewards"], batch["next_obs"])
    models = [*dbc.transition.parameters(), *dbc.reward_model.parameters()]
    encoder = list(module.encoder.parameters())
    # The bisimulation loss moves the encoder only: its target (rewards and the predicted
    # next-latent Gaussians) is a constant.
    grads = torch.autograd.grad(parts["bisim"], [*models, *encoder], allow_unused=True,
                                retain_graph=True)
    assert all(g is None for g in grads[:len(models)])
    assert all(g is not None and g.abs().sum() > 0 for g in grads[len(models):])
    # The transition NLL trains the transition model and the encoder (through z); the
    # reward loss the reward model.
    transition = list(dbc.transition.parameters())
    grads = torch.autograd.grad(parts["transition"], [*transition, *encoder],
                                retain_graph=True)
    assert all(g.abs().sum() > 0 for g in grads)
    reward_grads = torch.autograd.grad(parts["reward"], list(dbc.reward_model.parameters()))
    assert all(g.abs().sum() > 0 for g in reward_grads)
    # With z detached nothing reaches the encoder: the NLL's target e_r(x') is detached.
    parts = dbc.losses(module, z.detach(), batch["actions"], batch["rewards"], batch["next_obs"])
    assert not parts["bisim"].requires_grad
    for name in ("transition", "reward"):
        grads = torch.autograd.grad(parts[name], encoder, allow_unused=True, retain_graph=True)
        assert all(g is None for g in grads), name


# ---- learner-only networks ---------------------------------------------------------------


@pytest.mark.parametrize("method", BASELINES)
def test_inference_module_has_no_auxiliary_networks(method):
    learner_module = make_module(method)
    inference_module = make_module(method, inference_only=True)
    assert not hasattr(inference_module, "auxiliary")
    names = {name.split(".")[0] for name, _ in inference_module.named_parameters()}
    assert names == {"encoder", "actor"}
    # What the learner ships to env runners carries no auxiliary weights, and is exactly
    # what the inference module holds.
    shipped = learner_module.get_state(inference_only=True)
    assert not [key for key in shipped if key.startswith("auxiliary")]
    assert set(shipped) == set(inference_module.state_dict())
    assert [key for key in learner_module.state_dict() if key.startswith("auxiliary.")]


# ---- schema ----------------------------------------------------------------------------


def test_schema_knows_the_baselines_and_rejects_bad_names_and_settings():
    for method in BASELINES:
        spec = get_method(method)
        assert method in known_methods() and spec.loss.startswith("rllib_models.aux_losses:")
        assert not spec.uses_lle
    base = {"env": "Pendulum-v1", "stop": {"env_steps": 6000}}

    def errors(**data) -> list[str]:
        with pytest.raises(ConfigError) as info:
            parse_config({**base, **data})
        return info.value.errors

    (error,) = errors(method="sac_bisim")
    assert ": method: " in error and "sac_bisim" in error and "sac_dbc" in error
    (error,) = errors(method="sac_dbc", sac={"auxiliary": {"weight": -0.5}})
    assert ": sac.auxiliary.weight: " in error and "-0.5" in error
    for tau in (0.0, 1.5):
        (error,) = errors(method="sac_spr", method_options={"target_tau": tau})
        assert ": method_options.target_tau: " in error
    (error,) = errors(method="sac_spr", method_options={"spr_tau": 0.1})
    assert ": method_options.spr_tau: Extra inputs are not permitted" in error
    (error,) = errors(method="sac_recon", method_options={"target_tau": 0.1})
    assert ": method_options.target_tau: Extra inputs are not permitted" in error
    (error,) = errors(method="sac_spr", sac={"auxiliary": {"spr_target_tau": 0.1}})
    assert ": sac.auxiliary.spr_target_tau: moved to method_options.target_tau" in error
    edge = parse_config({**base, "method": "sac_spr", "sac": {"auxiliary": {"weight": 0}},
                         "method_options": {"target_tau": 1}})
    assert isinstance(edge, Experiment)  # the closed ends of both ranges are allowed
    assert (edge.sac.auxiliary.weight, edge.method_options) == (0.0, {"target_tau": 1.0})
    default = parse_config({**base, "method": "sac_spr"})
    assert default.method_options == {"target_tau": 0.01}  # stored with its defaults


# ---- end to end --------------------------------------------------------------------------


@pytest.mark.integration
@pytest.mark.parametrize("method", BASELINES)
def test_baseline_trains_end_to_end_and_logs_its_aux_metric(method, ray_local, mlflow_server,
                                                            in_tmp_cwd):
    from lle_service.orchestration.training import train

    tiny = [16]
    exp = Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32},
        "sac": {"feature_dim": 16, "encoder_hidden": tiny, "actor_hidden": tiny,
                "critic_hidden": tiny, "auxiliary": {"hidden": 16}},
        "stop": {"env_steps": 400},
        "eval": {"at_end": False},
        "tracking": {"experiment": "test-baselines", "log_every_env_steps": 200,
                     "log_checkpoint": False},
    })
    result = train(exp, tracking_uri=mlflow_server, progress=None)
    assert result.env_steps >= 400 and result.num_updates >= 200

    client = MlflowClient(tracking_uri=mlflow_server)
    run = client.get_run(result.run_id)
    assert run.info.status == "FINISHED" and run.data.tags["method"] == method
    names = [f"aux/{method}"] + (
        ["aux/dbc_bisim", "aux/dbc_transition", "aux/dbc_reward"] if method == "sac_dbc" else [])
    for name in names:
        history = client.get_metric_history(result.run_id, name)
        assert history and all(math.isfinite(m.value) for m in history), name
        assert history[-1].step >= 400
    critic = client.get_metric_history(result.run_id, "learner/critic_loss")
    assert len(critic) >= 1 and all(math.isfinite(m.value) and m.value >= 0 for m in critic)
