"""SAC-LLE on RLlib: the dual-representation module, the LLE learner connector on both
learner paths, the buffer's temporal neighbours, the LLE update and its optimizer, fusion
variants, and a short end-to-end training logged to MLflow."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.core.columns import Columns
from ray.rllib.env.single_agent_episode import SingleAgentEpisode

from lle_service.config import Experiment
from rllib_models.fusion import (
    ConcatFusion,
    MLPFusion,
    ScalarGateFusion,
    SelfAttentionFusion,
    make_fusion,
)
from rllib_models.lle_connector import (
    LLE_NEIGHBOUR_MASK,
    LLE_NEIGHBOUR_OBS,
    LLE_WEIGHTS,
    AddLLENeighbourColumns,
)
from rllib_models.replay_buffer import TransitionRingBuffer

SMALL = {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16], "critic_hidden": [16]}


def lle_experiment(method: str = "sac_lle", **overrides) -> Experiment:
    data = {
        "env": "Pendulum-v1", "method": method, "seed": 0,
        "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32,
                     "lle_batch_size": 64},
        "sac": SMALL,
        "lle": {"token_size": 2, "n_max_w": 20, "n_max_z": 10, "update_interval": 50},
        "stop": {"env_steps": 400},
        "tracking": {"enabled": False, "log_every_env_steps": 1},  # 1 cycle per training_step
    }
    for key, value in overrides.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return Experiment.model_validate(data)


def build(method: str = "sac_lle", **overrides):
    from lle_service.builder import build_algorithm_config

    algo = build_algorithm_config(lle_experiment(method, **overrides)).build_algo()
    algo.training_step()  # random warm-up
    return algo


def learner_module(algo):
    learner = algo.learner_group._learner
    return learner, learner.module[DEFAULT_MODULE_ID].unwrapped()


def snapshot(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def changed(before: dict[str, torch.Tensor], after: torch.nn.Module) -> set[str]:
    now = after.state_dict()
    return {k.split(".")[0] for k, v in before.items() if not torch.equal(v, now[k])}


# ---- fusion ----------------------------------------------------------------------------


def textbook_attention_fusion(fusion: SelfAttentionFusion, f_cat: torch.Tensor
                              ) -> tuple[torch.Tensor, torch.Tensor]:
    """The fusion and its maps written as docs/design.md §4 states them, from the module's
    parameters: tokens -> W_in t + p -> [Q K V] = x W_qkv^T + b (one matmul, chunked) ->
    softmax(Q K^T / sqrt(e)) V -> W_out -> residual. (f [B, 2d], maps [B, T, T])"""
    b = f_cat.shape[0]
    tokens = f_cat.reshape(b, fusion.num_tokens, fusion.token_size)
    x = tokens @ fusion.token_in.weight.T + fusion.token_in.bias + fusion.position
    q, k, v = (x @ fusion.qkv.weight.T + fusion.qkv.bias).chunk(3, dim=-1)
    maps = torch.softmax(q @ k.transpose(-1, -2) / fusion.embed_dim ** 0.5, dim=-1)
    out = (maps @ v) @ fusion.token_out.weight.T + fusion.token_out.bias
    return f_cat + out.reshape(b, -1), maps


@pytest.mark.parametrize("token_size", [1, 4])
def test_attention_fusion_computes_the_textbook_layer_and_its_gradients(token_size):
    torch.manual_seed(0)
    fusion = SelfAttentionFusion(16, token_size=token_size, embed_dim=8)
    with torch.no_grad():  # positions of the size training gives them, not the 0.02 init
        fusion.position.normal_()
    f_cat = torch.randn(5, 16, requires_grad=True)
    maps = fusion.attention_weights(f_cat)
    assert maps.shape == (5, 16 // token_size, 16 // token_size)
    torch.testing.assert_close(maps.sum(-1), torch.ones(5, 16 // token_size))
    expected, expected_maps = textbook_attention_fusion(fusion, f_cat)
    torch.testing.assert_close(maps, expected_maps, rtol=1e-5, atol=1e-6)
    got = fusion(f_cat)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    # The layer's evaluation order (scale on q's weights, three projections) changes no
    # gradient beyond float rounding: of the parameters and of the input.
    weights = torch.randn(5, 16)
    params = [*fusion.parameters(), f_cat]
    got_grads = torch.autograd.grad((got * weights).sum(), params)
    expected_grads = torch.autograd.grad((expected * weights).sum(), params)
    for name, g, e in zip([*dict(fusion.named_parameters()), "f_cat"], got_grads, expected_grads):
        torch.testing.assert_close(g, e, rtol=1e-4, atol=1e-6, msg=name)
    # And what torch's SDPA computes from the same unscaled projections.
    b = f_cat.shape[0]
    x = fusion.token_in(f_cat.reshape(b, -1, token_size)) + fusion.position
    q, k, v = fusion.qkv(x).chunk(3, dim=-1)
    sdpa = f_cat + fusion.token_out(
        torch.nn.functional.scaled_dot_product_attention(q, k, v)).reshape(b, -1)
    torch.testing.assert_close(got, sdpa, rtol=1e-5, atol=1e-5)


def test_fusions_keep_the_width_and_do_what_they_say():
    f_cat = torch.randn(3, 8)
    assert isinstance(make_fusion("concat", 8), ConcatFusion)
    torch.testing.assert_close(make_fusion("concat", 8)(f_cat), f_cat)
    gate = make_fusion("scalar_gate", 8)
    assert isinstance(gate, ScalarGateFusion)
    with torch.no_grad():
        gate.gate_logit.fill_(2.0)
    g = torch.sigmoid(torch.tensor(2.0))
    torch.testing.assert_close(gate(f_cat), torch.cat([(1 - g) * f_cat[:, :4], g * f_cat[:, 4:]], -1))
    assert isinstance(make_fusion("mlp", 8), MLPFusion) and make_fusion("mlp", 8)(f_cat).shape == (3, 8)
    with pytest.raises(ValueError, match="token_size 3 must divide"):
        SelfAttentionFusion(8, token_size=3)
    with pytest.raises(ValueError, match="allowed"):
        make_fusion("transformer", 8)


def test_schema_rejects_token_size_that_does_not_divide_the_fused_width():
    with pytest.raises(ValueError, match="lle.token_size"):
        lle_experiment(lle={"token_size": 3})


# ---- neighbours in the ring buffer ------------------------------------------------------


def fill(buf: TransitionRingBuffer, code: int, length: int, chunk: int) -> None:
    """One episode whose obs is [code, t]; cut into chunks like RLlib's env runner."""
    episode = SingleAgentEpisode()
    episode.add_env_reset(observation=np.array([code, 0], np.float32))
    for t in range(length):
        episode.add_env_step(observation=np.array([code, t + 1], np.float32),
                             action=np.zeros(1, np.float32), reward=0.0,
                             truncated=t == length - 1)
        if (t + 1) % chunk == 0 and t != length - 1:
            buf.add_episodes([episode])
            episode = episode.cut()
    buf.add_episodes([episode])


def test_buffer_neighbours_stay_in_their_episode_and_slide_at_the_edges():
    buf = TransitionRingBuffer(capacity=100, obs_dim=2, action_dim=1)
    fill(buf, code=1, length=8, chunk=3)
    fill(buf, code=2, length=3, chunk=2)  # shorter than the window: masked
    idx = np.arange(len(buf))
    neighbours, mask = buf.neighbours(idx, window=5)
    for i in idx:
        code, t = buf.obs[i]
        real = neighbours[i][mask[i]]
        assert (real[:, 0] == code).all()  # never from another episode
        steps = sorted(real[:, 1].astype(int))
        if code == 1:
            start = min(max(int(t) - 2, 0), 8 - 5)
            assert steps == [s for s in range(start, start + 5) if s != t]
        else:
            assert mask[i].sum() == 2 and steps == [s for s in range(3) if s != t]
        assert (neighbours[i][~mask[i]] == 0).all()


def test_buffer_neighbours_never_reach_into_evicted_slots():
    buf = TransitionRingBuffer(capacity=10, obs_dim=2, action_dim=1)
    fill(buf, code=1, length=8, chunk=3)
    fill(buf, code=2, length=6, chunk=4)  # evicts steps 0..3 of episode 1
    idx = np.arange(len(buf))
    neighbours, mask = buf.neighbours(idx, window=5)
    for i in idx:
        code, t = buf.obs[i]
        real = neighbours[i][mask[i]]
        assert (real[:, 0] == code).all()
        if code == 1:  # only steps 4..7 of episode 1 survive: 3 neighbours each
            assert mask[i].sum() == 3
            assert sorted(real[:, 1].astype(int)) == [s for s in range(4, 8) if s != t]


# ---- the LLE learner connector, both paths ----------------------------------------------


def test_connector_episode_path_aligns_with_the_observations():
    piece = AddLLENeighbourColumns(window=3, w_solver="closed_form")
    episode = SingleAgentEpisode()
    episode.add_env_reset(observation=np.array([0.0], np.float32))
    for t in range(4):
        episode.add_env_step(observation=np.array([t + 1.0], np.float32),
                             action=np.zeros(1, np.float32), reward=0.0)
    batch: dict = {}
    piece(rl_module=None, batch=batch, episodes=[episode], shared_data={})
    (neighbours,) = batch[LLE_NEIGHBOUR_OBS].values()
    (weights,) = batch[LLE_WEIGHTS].values()
    neighbours, weights = neighbours[0], weights[0]
    # Steps 0..3; window 3 slides inwards at both ends.
    assert neighbours[:, :, 0].tolist() == [[1, 2], [0, 2], [1, 3], [1, 2]]
    np.testing.assert_allclose(weights.sum(-1), 1.0, rtol=1e-5)
    # Obs 1 is exactly the midpoint of 0 and 2: weights 1/2, 1/2.
    np.testing.assert_allclose(weights[1], [0.5, 0.5], atol=1e-3)


def test_connector_batch_path_adds_weights_and_checks_shapes():
    piece = AddLLENeighbourColumns(window=3, w_solver="gradient_descent", n_max_w=200)
    obs = np.random.default_rng(0).normal(size=(6, 4)).astype(np.float32)
    columns = {Columns.OBS: obs, LLE_NEIGHBOUR_OBS: np.stack([obs, obs], 1) + 0.1,
               LLE_NEIGHBOUR_MASK: np.ones((6, 2), bool)}
    out = piece(rl_module=None, batch={"m": columns}, episodes=[], shared_data={})
    assert out["m"][LLE_WEIGHTS].shape == (6, 2)
    with pytest.raises(ValueError, match="expected"):
        piece(rl_module=None, batch={"m": {**columns, LLE_WEIGHTS: None,
                                           LLE_NEIGHBOUR_MASK: np.ones((6, 3), bool)}},
              episodes=[], shared_data={})


@pytest.mark.parametrize("solver", ["gradient_descent", "closed_form"])
def test_connector_reports_w_gap_and_capped_rows(solver):
    """lle/w_gap is L_W of the solver's W over L_W of the closed form, minus 1 (computed here
    with numpy), 0 for the closed form itself; GD that has not converged stays above it."""
    from rllib_models.lle_connector import LLE_WEIGHT_INFO

    g = np.random.default_rng(1)
    walk = g.normal(size=(70, 6)).cumsum(0)  # close temporal neighbours, like replay data
    t = np.arange(2, 68)
    obs = walk[t].astype(np.float32)
    neighbours = np.stack([walk[t - 2], walk[t - 1], walk[t + 1], walk[t + 2]], 1).astype(np.float32)
    columns = {Columns.OBS: obs, LLE_NEIGHBOUR_OBS: neighbours,
               LLE_NEIGHBOUR_MASK: np.ones((len(t), 4), bool)}
    piece = AddLLENeighbourColumns(window=5, w_solver=solver, lr_w=1e-2, n_max_w=5)
    shared: dict = {}
    piece(rl_module=None, batch={"m": columns}, episodes=[], shared_data=shared)
    info = shared[LLE_WEIGHT_INFO]
    cf_piece = AddLLENeighbourColumns(window=5, w_solver="closed_form")
    w_cf, _ = cf_piece.solve_weights(obs, neighbours, columns[LLE_NEIGHBOUR_MASK])

    def l_w(w):
        residual = obs.astype(np.float64) - np.einsum("bk,bkd->bd", w.astype(np.float64),
                                                      neighbours.astype(np.float64))
        return float((residual ** 2).sum())

    assert info["loss_w"] == pytest.approx(l_w(columns[LLE_WEIGHTS]), rel=1e-5)
    assert info["loss_w_closed_form"] == pytest.approx(l_w(w_cf), rel=1e-5)
    assert info["w_gap"] == pytest.approx(info["loss_w"] / info["loss_w_closed_form"] - 1, rel=1e-9)
    if solver == "closed_form":
        assert info["w_gap"] == 0 and info["w_capped_fraction"] == 0 and info["w_iterations"] == 0
    else:
        assert info["w_gap"] > 0.05 and info["w_iterations"] == 5
        assert info["w_capped_fraction"] == 0  # lr 1e-2 < the stable step on normalised data
        piece = AddLLENeighbourColumns(window=5, w_solver=solver, lr_w=1.0, n_max_w=5)
        _, big = piece.solve_weights(obs, neighbours, columns[LLE_NEIGHBOUR_MASK])
        assert 0 < big["w_capped_fraction"] <= 1 and big["w_gap"] < info["w_gap"]


# ---- module, learner, optimizers ----------------------------------------------------


@pytest.mark.integration
def test_inference_module_has_no_decoder_or_learner_parts(ray_local):
    algo = build()
    try:
        names = {n.split(".")[0] for n, _ in algo.get_module().named_parameters()}
        assert names == {"encoder", "lle_encoder", "fusion", "actor"}
        _, module = learner_module(algo)
        learner_names = {n.split(".")[0] for n, _ in module.named_parameters()}
        assert {"decoder", "q1", "q2", "log_alpha", "target_encoder", "target_fusion"} <= learner_names
        algo.training_step()  # update + weight sync
        state = module.state_dict()
        for key, value in algo.get_module().state_dict().items():
            torch.testing.assert_close(value, state[key])
        maps = module.attention_maps(torch.randn(3, 3))
        assert maps.shape == (3, 8, 8)  # 2d / token_size = 16 / 2
        torch.testing.assert_close(maps.sum(-1), torch.ones(3, 8))
    finally:
        algo.stop()


@pytest.mark.integration
def test_lle_optimizer_trains_only_lle_parts_and_sac_never_does(ray_local):
    algo = build()
    try:
        learner, module = learner_module(algo)
        buf = algo.replay
        sampled = buf.sample(64)
        neighbours, mask = buf.neighbours(sampled.indices, 5)
        before = snapshot(module)
        result = learner.lle_update(batch={Columns.OBS: sampled.obs,
                                           LLE_NEIGHBOUR_OBS: neighbours,
                                           LLE_NEIGHBOUR_MASK: mask})
        assert changed(before, module) == {"lle_encoder", "decoder"}
        assert 1 <= result["z_iterations"] <= 10 and result["w_iterations"] == 0  # closed form
        assert result["w_gap"] == 0 and result["w_capped_fraction"] == 0
        assert np.isfinite([result["loss_w"], result["loss_z"], result["loss_rec"],
                            result["loss_w_closed_form"]]).all()
        # SAC updates with lambda_rec (the per-update L_rec step) off: the LLE branch is
        # detached in every SAC loss, so nothing of it moves.
        for group in learner.get_optimizer(DEFAULT_MODULE_ID, "lle").param_groups:
            group["lr"] = 0.0
        before = snapshot(module)
        algo.learner_group.update(batch=algo._train_batch(64), minibatch_size=32)
        moved = changed(before, module)
        assert "lle_encoder" not in moved and "decoder" not in moved
        assert {"encoder", "fusion", "q1", "q2"} <= moved
    finally:
        algo.stop()


@pytest.mark.integration
@pytest.mark.parametrize("method", ["sac_lle_joint", "concat", "mlp_fusion", "scalar_gate",
                                    "no_regularizer"])
def test_every_variant_trains_a_few_steps(ray_local, method):
    algo = build(method)
    try:
        _, module = learner_module(algo)
        before = snapshot(module)
        for _ in range(60):  # crosses one LLE update interval (50 env steps)
            algo.training_step()
        moved = changed(before, module)
        assert "encoder" in moved and "actor" in moved
        if method == "sac_lle_joint":
            assert not hasattr(module, "lle_encoder") and not hasattr(module, "fusion")
        elif method == "no_regularizer":
            assert "decoder" not in moved and "lle_encoder" in moved
        else:
            assert {"lle_encoder", "decoder"} <= moved
        assert all(torch.isfinite(p).all() for p in module.parameters())
    finally:
        algo.stop()


@pytest.mark.integration
def test_lle_update_from_episodes_through_the_learner_pipeline(ray_local):
    algo = build()
    try:
        learner, module = learner_module(algo)
        episodes = algo.env_runner.sample(num_timesteps=40, random_actions=True)
        before = snapshot(module)
        result = learner.lle_update(episodes=episodes)
        assert changed(before, module) == {"lle_encoder", "decoder"}
        assert np.isfinite(result["loss_z"])
    finally:
        algo.stop()


@pytest.mark.integration
def test_sac_lle_training_logs_lle_metrics_and_its_checkpoint_feeds_attention(
        ray_local, mlflow_server, in_tmp_cwd):
    from mlflow.tracking import MlflowClient

    from lle_service.orchestration.training import train

    exp = lle_experiment(stop={"env_steps": 500}, eval={"episodes": 1},
                         tracking={"enabled": True, "experiment": "test-lle",
                                   "log_every_env_steps": 100})
    result = train(exp, tracking_uri=mlflow_server, progress=None)
    client = MlflowClient(tracking_uri=mlflow_server)
    for name in ("lle/loss_w", "lle/loss_z", "lle/loss_rec", "lle/w_iterations",
                 "lle/w_gap", "lle/w_capped_fraction", "lle/loss_w_closed_form",
                 "lle/z_iterations", "lle/seconds", "learner/lle_rec_loss"):
        assert client.get_metric_history(result.run_id, name), name
    updates = client.get_metric_history(result.run_id, "lle/num_updates")[-1].value
    assert updates == (result.env_steps - 200) // 50

    assert client.list_artifacts(result.run_id, "checkpoint")

    # `lle-service attention` on the final checkpoint: heatmaps per stage, logged to the run.
    from lle_service.cli import main

    out = in_tmp_cwd / "attn"
    assert main(["attention", result.checkpoint, "--episodes", "1", "--out", str(out),
                 "--tracking-uri", mlflow_server]) == 0
    maps = np.load(out / "attention_maps.npz")
    assert set(maps.files) == {"early", "middle", "late"}
    for stage in maps.files:
        assert maps[stage].shape == (8, 8)
        np.testing.assert_allclose(maps[stage].sum(-1), 1.0, rtol=1e-5)
    for stage in ("early", "middle", "late", "stages"):
        png = (out / f"attention_{stage}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5_000
    logged = {a.path for a in client.list_artifacts(result.run_id, "attention")}
    assert "attention/attention_stages.png" in logged and "attention/attention_maps.npz" in logged


@pytest.mark.integration
def test_checkpoint_restores_identical_lle_optimizer_state(ray_local, tmp_path):
    import copy

    from rllib_models.sac_algorithm import BackboneSAC

    algo = build()
    try:
        for _ in range(60):  # SAC updates with L_rec steps, and one LLE update
            algo.training_step()
        learner, module = learner_module(algo)
        saved_state = copy.deepcopy(learner.get_optimizer(DEFAULT_MODULE_ID, "lle").state_dict())
        saved_weights = snapshot(module)
        algo.save_to_path(str(tmp_path / "ckpt"))
    finally:
        algo.stop()
    assert saved_state["state"], "no LLE optimizer moments to compare"
    restored = BackboneSAC.from_checkpoint(str(tmp_path / "ckpt"))
    try:
        learner, module = learner_module(restored)
        state = learner.get_optimizer(DEFAULT_MODULE_ID, "lle").state_dict()
        assert state["state"].keys() == saved_state["state"].keys()
        for key, moments in saved_state["state"].items():
            for name, value in moments.items():
                torch.testing.assert_close(state["state"][key][name], value)
        assert state["param_groups"][0]["lr"] == saved_state["param_groups"][0]["lr"]
        for key, value in saved_weights.items():
            torch.testing.assert_close(module.state_dict()[key], value)
    finally:
        restored.stop()
