"""Seeds batched into one learner (rllib_models.seed_batch) compute what each seed computes
alone: one batched update of three seeds equals three unbatched ``sac_update`` calls on the
same parameters and minibatches (parameters, Adam moments, log alpha, targets, counters) for
SAC, SAC-LLE with its LLE update, its joint variant and two baselines; a NaN in one seed's
minibatch leaves the other seeds exactly where a run without it leaves them; a seed trains
the same whichever seeds share its batch; and its warm-up transitions and initial weights
are those of its unbatched RLlib run."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from lle_service.builder import build_algorithm_config, env_constructor_seed
from lle_service.config import Experiment
from lle_service.envs import make_env
from rllib_models.lle_update import lle_embedding_update, lle_reconstruction_step
from rllib_models.sac_learner import optimizer_groups, sac_hyperparameters
from rllib_models.sac_update import SACCounters, SACOptimizers, make_adam, sac_update
from rllib_models.seed_batch.algorithm import SeedBatchSAC
from rllib_models.seed_batch.update import SeedBatchError
from tests.test_update_levers import assert_states_close

SEEDS = [3, 11, 7]


def experiment(method: str, **overrides) -> Experiment:
    data = {
        "env": "Pendulum-v1", "method": method, "seed": SEEDS[0],
        "protocol": {"preset": "default", "learning_starts": 60, "batch_size": 16,
                     "lle_batch_size": 32, "policy_frequency": 2,
                     "target_network_frequency": 2},
        "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16, 16],
                "critic_hidden": [16, 16], "buffer_size": 2000},
        "lle": {"token_size": 4, "n_max_w": 5, "n_max_z": 6},
        "stop": {"env_steps": 100},
        "eval": {"interval_env_steps": 0, "episodes": 1, "at_end": False},
        "tracking": {"enabled": False, "log_every_env_steps": 20},
    }
    for key, value in overrides.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    return Experiment.model_validate(data)


def batched(exp: Experiment, seeds=SEEDS) -> SeedBatchSAC:
    config = build_algorithm_config(exp)
    return SeedBatchSAC(config, seeds, lambda s: make_env(
        exp.env.name, exp.env.options, horizon=exp.protocol.horizon,
        seed=env_constructor_seed(s, 0, 0)))


def references(algo: SeedBatchSAC):
    """Each seed's module as its own copy, with torch's fused Adams on the learner's groups
    (``optimizer_groups``) and its own counters: the unbatched learner of that seed."""
    out = []
    for i in range(algo.size):
        module = copy.deepcopy(algo.module(i))
        groups = {name: make_adam(params, lr)
                  for name, params, lr in optimizer_groups(module, algo.config)}
        opts = SACOptimizers(critic=groups["critic"], actor=groups["actor"],
                             alpha=groups["alpha"], auxiliary=groups.get("auxiliary"),
                             lle=None if getattr(module, "joint", False) else groups.get("lle"))
        out.append((module, opts, groups, SACCounters()))
    return out


def minibatch(i: int, k: int, obs_dim: int = 3, act_dim: int = 1, b: int = 16, nan=False):
    g = torch.Generator().manual_seed(1000 * k + i)
    batch = {"obs": torch.randn(b, obs_dim, generator=g),
             "actions": torch.rand(b, act_dim, generator=g) * 2 - 1,
             "rewards": torch.randn(b, generator=g),
             "next_obs": torch.randn(b, obs_dim, generator=g),
             "terminateds": (torch.rand(b, generator=g) < 0.1).float()}
    if nan:
        batch["rewards"][0] = float("nan")
    return batch


def stacked_batch(batches: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {key: torch.stack([b[key] for b in batches]) for key in batches[0]}


def update_generators(n: int) -> list[torch.Generator]:
    return [torch.Generator().manual_seed(500 + i) for i in range(n)]


def batched_updates(algo: SeedBatchSAC, updates: int, nan_at: tuple[int, int] | None = None,
                    active=None) -> None:
    gens = update_generators(algo.size)
    for k in range(updates):
        batch = stacked_batch([minibatch(i, k, nan=(k, i) == nan_at) for i in range(algo.size)])
        from rllib_models.seed_batch.update import stacked_sac_update

        stacked_sac_update(algo.stack, algo.optimizers, algo.hp, algo.counters, batch, gens,
                           active or [True] * algo.size, algo._target_pairs,
                           algo._q_head_names, algo._actor_step_params)


def reference_updates(algo: SeedBatchSAC, refs, updates: int,
                      nan_at: tuple[int, int] | None = None) -> None:
    gens = update_generators(algo.size)
    hp = sac_hyperparameters(refs[0][0], algo.config)
    for k in range(updates):
        for i, (module, opts, groups, counters) in enumerate(refs):
            b = minibatch(i, k, nan=(k, i) == nan_at)
            stats = sac_update(module, opts, hp, counters, b["obs"], b["actions"],
                               b["rewards"], b["next_obs"], b["terminateds"], generator=gens[i])
            if getattr(module, "joint", False) and stats:  # the learner's _after_sac_step
                lle_reconstruction_step(module, groups["lle"], b["obs"], hp.lambda_rec)


def assert_seed_matches(algo: SeedBatchSAC, i: int, ref, rtol=1e-5, atol=1e-6) -> None:
    module, _opts, groups, counters = ref
    assert_states_close(algo.stack.state_of(i), module.state_dict(), rtol=rtol, atol=atol)
    assert vars(algo.counters[i]) == vars(counters)
    for name, stacked in algo._named_optimizers():
        torch_adam = groups[name]
        for param, m, v in zip(torch_adam.param_groups[0]["params"], stacked.exp_avg,
                               stacked.exp_avg_sq):
            state = torch_adam.state.get(param)
            if state is None:  # never stepped: the stacked moments stay zero
                assert torch.count_nonzero(m[i]) == 0 and torch.count_nonzero(v[i]) == 0
                continue
            torch.testing.assert_close(m[i], state["exp_avg"], rtol=1e-4, atol=1e-6)
            torch.testing.assert_close(v[i], state["exp_avg_sq"], rtol=1e-4, atol=1e-9)
            assert float(stacked.steps[i]) == float(state["step"]), name


@pytest.mark.parametrize("method", ["sac", "sac_lle", "sac_lle_joint", "sac_recon", "sac_spr"])
def test_batched_updates_equal_each_seeds_unbatched_sac_update(method):
    """Five updates (actor and target periods of 2: actor, alpha and Polyak steps happen,
    SPR's EMA target moves) of three seeds in one vmapped computation."""
    algo = batched(experiment(method))
    refs = references(algo)
    batched_updates(algo, 5)
    reference_updates(algo, refs, 5)
    for i, ref in enumerate(refs):
        assert_seed_matches(algo, i, ref)
    assert algo.counters[0].target_updates == 2 and algo.counters[0].critic_updates == 5


def test_batched_lle_update_equals_each_seeds_unbatched_z_loop():
    """Algorithm 2's z loop for three seeds at once: each seed's encoder, decoder, Adam
    moments and iteration count are those of ``lle_embedding_update`` on its own batch,
    each seed stopping by its own rule."""
    exp = experiment("sac_lle", lle={"n_max_z": 40, "eps_z": 1e-3})
    algo = batched(exp)
    refs = references(algo)
    lle = algo.config.lle
    g = torch.Generator().manual_seed(0)
    # Data of three scales: the small one's losses improve by less than eps_z at once.
    scale = torch.tensor([0.02, 1.0, 3.0])[:, None, None]
    x = scale * torch.randn(3, 32, 3, generator=g)
    neighbours = x[:, :, None, :] + 0.1 * scale[..., None] * torch.randn(3, 32, 4, 3, generator=g)
    mask = torch.rand(3, 32, 4, generator=g) > 0.1
    weights = torch.stack([torch.as_tensor(algo._lle_connector.solve_weights(
        x[i].numpy(), neighbours[i].numpy(), mask[i].numpy())[0]) for i in range(3)])
    from rllib_models.seed_batch.update import stacked_lle_embedding_update

    got = stacked_lle_embedding_update(
        algo.stack, algo.optimizers.lle, x, neighbours, mask, weights,
        lambda_rec=lle["lambda_rec"], eps=lle["eps_z"], max_steps=lle["n_max_z"],
        active=[True] * 3)
    iterations = []
    for i, (module, _opts, groups, _c) in enumerate(refs):
        expected = lle_embedding_update(module, groups["lle"], x[i], neighbours[i], mask[i],
                                        weights[i], lambda_rec=lle["lambda_rec"],
                                        eps=lle["eps_z"], max_steps=lle["n_max_z"])
        assert got[i]["z_iterations"] == expected["z_iterations"]
        assert got[i]["loss_z"] == pytest.approx(expected["loss_z"], rel=1e-4)
        assert_seed_matches(algo, i, refs[i])
        iterations.append(expected["z_iterations"])
    assert len(set(iterations)) > 1, f"every seed stopped alike ({iterations}): no per-seed rule tested"


def test_a_nan_in_one_seeds_batch_leaves_the_other_seeds_untouched():
    """Seed 1's third minibatch has a NaN reward: its update is skipped (counted, weights,
    moments and step counts unchanged), and seeds 0 and 2 end exactly where a run without
    the NaN leaves them; seed 1's later updates use its own (now lagging) periods."""
    clean, poisoned = batched(experiment("sac_lle")), batched(experiment("sac_lle"))
    refs = references(poisoned)
    batched_updates(clean, 5)
    batched_updates(poisoned, 5, nan_at=(2, 1))
    reference_updates(poisoned, refs, 5, nan_at=(2, 1))
    for i in (0, 2):
        for name, value in clean.stack.state_of(i).items():
            assert torch.equal(poisoned.stack.state_of(i)[name], value), (i, name)
    assert poisoned.counters[1].skipped_updates == 1 and poisoned.counters[1].critic_updates == 4
    assert all(torch.isfinite(v).all() for v in poisoned.stack.state_of(1).values())
    assert_seed_matches(poisoned, 1, refs[1])  # what sac_update does with the same NaN


def test_an_inactive_seed_is_not_updated_at_all():
    algo = batched(experiment("sac"))
    before = algo.stack.state_of(2)
    batched_updates(algo, 3, active=[True, True, False])
    assert all(torch.equal(algo.stack.state_of(2)[k], v) for k, v in before.items())
    assert vars(algo.counters[2]) == vars(SACCounters()) and algo.counters[0].critic_updates == 3


@pytest.mark.parametrize("method", ["sac", "sac_lle"])
def test_a_seed_trains_the_same_whichever_seeds_share_its_batch(method):
    """Seed 11 alone, first of three, and last of two: after the warm-up (60 random steps),
    80 protocol cycles of one env step and one update (for SAC-LLE four LLE updates) its
    weights agree to float rounding."""
    exp = experiment(method, lle={"n_max_w": 5, "n_max_z": 6, "update_interval": 20})
    states = []
    for seeds in ([11], [11, 3, 7], [5, 11]):
        algo = batched(exp, seeds)
        for _ in range(5):
            algo.train()
        assert algo.num_updates == 80 and algo.env.env_steps == 140
        states.append(algo.stack.state_of(seeds.index(11)))
        if method == "sac_lle":
            assert algo._lle_lifetime[seeds.index(11)]["num_updates"] == 4
        algo.stop()
    for other in states[1:]:
        # The attention's key bias has an identically zero gradient: Adam turns the float
        # noise of another batch size's summation order into steps there (test_update_levers
        # says why); it changes no output, so it is left out (key_bias_atol).
        assert_states_close(other, states[0], rtol=1e-4, atol=1e-5, key_bias_atol=1.0)


@pytest.mark.integration
def test_warm_up_transitions_and_initial_weights_are_the_unbatched_runs(ray_local):
    """Seeds 3 and 11 batched against each one's RLlib run (BackboneSAC, one local env
    runner): the same initial module weights, and the same random warm-up transitions in
    the replay buffer (observations, actions, rewards, episode boundaries)."""
    exp = experiment("sac", protocol={"learning_starts": 260}, stop={"env_steps": 400})
    # (Pendulum: an episode is 200 steps, so the warm-up crosses one boundary)
    algo = batched(exp, [3, 11])
    initial = [algo.stack.state_of(i) for i in range(2)]
    algo.train()  # the warm-up iteration
    for i, seed in enumerate([3, 11]):
        rllib = build_algorithm_config(exp.model_copy(update={"seed": seed})).build_algo()
        try:
            learner_state = rllib.learner_group.get_weights()["default_policy"]
            for name, value in initial[i].items():
                np.testing.assert_array_equal(learner_state[name], value.numpy(), err_msg=name)
            rllib.train()
            ours, theirs = algo.buffers[i], rllib.replay
            assert len(ours) == len(theirs) == 260
            for column in ("obs", "actions", "rewards", "next_obs", "terminateds",
                           "truncateds", "steps"):
                np.testing.assert_array_equal(getattr(ours, column)[:260],
                                              getattr(theirs, column)[:260], err_msg=column)
            assert ours.truncateds[:260].sum() == 1  # the episode boundary at step 200
        finally:
            rllib.stop()
    algo.stop()


def test_a_loss_that_cannot_be_vmapped_is_one_line_naming_the_plugin():
    """The tests' plugin method ``host_sync_loss`` reads its loss with ``.item()`` (a
    host value per seed is what vmap cannot give): the first batched update raises one line
    naming the plugin and the way out; unbatched, the same method trains."""
    algo = batched(experiment("host_sync_loss"))
    with pytest.raises(SeedBatchError) as err:
        batched_updates(algo, 1)
    line = str(err.value)
    assert "\n" not in line and "host_sync_loss" in line and "lle-test-envs" in line
    assert "seeds_per_trial: 1" in line
    refs = references(algo)
    reference_updates(algo, refs, 2)
    assert refs[0][3].critic_updates == 2


# --------------------------------------------------------------------------------------
# What a user writes: seeds_per_trial and --seeds
# --------------------------------------------------------------------------------------


def batched_sweep(**changes) -> dict:
    data = {"name": "packed", "base": {"env": "Pendulum-v1", "stop": {"env_steps": 6000}},
            "grid": {"method": ["sac", "sac_lle"], "seed": [4, 0, 1, 2, 3, 5, 6]},
            "seeds_per_trial": 3}
    data.update(changes)
    return data


def test_seeds_per_trial_packs_the_seed_axis_in_its_order_with_a_remainder():
    from lle_service.config import Sweep
    from lle_service.config.sweep import trial_axes
    from lle_service.orchestration.sweep.specs import trial_specs

    sweep = Sweep.model_validate(batched_sweep())
    trials = sweep.trial_points()
    assert [(p["method"], p["seeds"]) for p, _ in trials] == [
        ("sac", [4, 0, 1]), ("sac", [2, 3, 5]), ("sac", [6]),
        ("sac_lle", [4, 0, 1]), ("sac_lle", [2, 3, 5]), ("sac_lle", [6])]
    assert sweep.num_trials == 6 and len(sweep.grid_points()) == 14
    assert [[e.seed for e in exps] for _, exps in trials][:3] == [[4, 0, 1], [2, 3, 5], [6]]
    assert dict(trial_axes(sweep))["seeds"] == [[4, 0, 1], [2, 3, 5], [6]]
    specs = trial_specs(sweep)
    assert specs[0]["label"] == "Pendulum-v1-sac-s4,0,1"
    assert [e["tracking"]["run_name"] for e in specs[0]["experiments"]] == [
        "Pendulum-v1-sac-s4", "Pendulum-v1-sac-s0", "Pendulum-v1-sac-s1"]
    assert Sweep.model_validate(batched_sweep(seeds_per_trial=1)).num_trials == 14


@pytest.mark.parametrize("changes, field, words", [
    ({"grid": {"method": ["sac"]}}, "seeds_per_trial",
     "packs the grid's seed axis, but the grid has none"),
    ({"base": {"env": "Pendulum-v1", "stop": {"env_steps": 6000},
               "sac": {"num_env_runners": 2}}}, "base.sac.num_env_runners", "allowed 0"),
    ({"base": {"env": "Pendulum-v1", "stop": {"env_steps": 6000}, "sac": {"compile": True}}},
     "base.sac.compile", "allowed false"),
    ({"seeds_per_trial": 257}, "seeds_per_trial", "less than or equal to 256"),
])
def test_a_sweep_a_batch_cannot_run_is_one_line_naming_the_field(tmp_path, changes, field,
                                                                 words):
    import yaml

    from lle_service.config import ConfigError, load_config

    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(batched_sweep(**changes)))
    with pytest.raises(ConfigError) as err:
        load_config(path)
    lines = [line for line in err.value.errors if f": {field}: " in line]
    assert len(lines) == 1 and words in lines[0], err.value.errors


def test_validate_reports_the_runs_seeds_per_trial_and_the_largest_trials_memory(tmp_path,
                                                                                  capsys):
    import yaml

    from lle_service.cli import main

    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(batched_sweep()))
    assert main(["validate", str(path)]) == 0
    out = capsys.readouterr().out
    # Pendulum: 1,000,000 transitions x 66 bytes per buffer, 3 buffers + the process.
    assert (f"OK {path}: sweep 'packed' with 6 trial(s), 14 runs: up to 3 seeds per trial; "
            "the largest trial needs 0.7 GiB (3 seed(s) x 0.1 GiB for the replay buffer "
            "(1,000,000 transitions x 66 bytes") in out


@pytest.mark.parametrize("text, expected", [
    ("0,1,2", [0, 1, 2]), ("0-3", [0, 1, 2, 3]), ("7, 0-1", [7, 0, 1]),
])
def test_seed_lists(text, expected):
    from lle_service.config.seed_batches import parse_seed_list

    assert parse_seed_list(text) == expected


@pytest.mark.parametrize("text, words", [
    ("0,x", "'x' is not a seed or a range"), ("1,1", "seed 1 is given twice"),
    ("-3", "is not a seed or a range"), ("0-300", "one batch takes at most 256"),
    ("4294967296", "outside [0, 4294967295]"),
])
def test_bad_seed_lists_are_one_line_before_anything_starts(tmp_path, capsys, text, words):
    from lle_service.cli import main

    path = tmp_path / "exp.yaml"
    path.write_text("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\n")
    assert main(["train", str(path), "--seeds", text, "--no-tracking"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("--seeds: ") and words in err[0], err


def test_train_seeds_refuses_what_a_batch_cannot_run(tmp_path, capsys):
    from lle_service.cli import main

    path = tmp_path / "exp.yaml"
    path.write_text("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\n"
                    "sac: {num_env_runners: 1}\n")
    assert main(["train", str(path), "--seeds", "0,1", "--no-tracking"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("sac.num_env_runners: 1, but a batch of seeds") and "(--seeds)" in line


def test_a_restored_batch_has_every_seeds_weights_moments_counters_and_buffers(tmp_path):
    """get_state -> torch.save -> torch.load(weights_only=True) -> a fresh batch's set_state:
    the stacked weights, each optimizer's per-seed moments and step counts, the counters,
    the generators and (stored) the replay buffers come back exactly; without the buffers the
    restored batch refills them with steps that do not count as env steps."""
    exp = experiment("sac_lle", lle={"n_max_w": 5, "n_max_z": 6, "update_interval": 20})
    algo = batched(exp, [3, 11])
    for _ in range(3):
        algo.train()
    for with_buffers in (True, False):
        path = tmp_path / f"state-{with_buffers}.pt"
        torch.save(algo.get_state(with_buffers=with_buffers), path)
        restored = batched(exp, [3, 11])
        restored.set_state(torch.load(path, weights_only=True))
        for i in range(2):
            for name, value in algo.stack.state_of(i).items():
                assert torch.equal(restored.stack.state_of(i)[name], value), name
            assert vars(restored.counters[i]) == vars(algo.counters[i])
        for (name, ours), (_, theirs) in zip(algo._named_optimizers(),
                                             restored._named_optimizers()):
            assert torch.equal(ours.steps, theirs.steps), name
            assert all(torch.equal(a, b) for a, b in zip(ours.exp_avg_sq, theirs.exp_avg_sq))
        assert [g.get_state().tolist() for g in restored.update_generators] == [
            g.get_state().tolist() for g in algo.update_generators]
        assert restored.num_updates == algo.num_updates and restored.env.env_steps == 100
        if with_buffers:
            assert len(restored.buffers[1]) == len(algo.buffers[1]) == 100
            np.testing.assert_array_equal(restored.buffers[1].obs[:100], algo.buffers[1].obs[:100])
        else:
            assert len(restored.buffers[0]) == 0
            results = restored.train()  # the refill (60 policy steps), then 20 cycles
            assert restored.refilled_steps == 60
            assert results[0]["env_runners"]["num_env_steps_sampled_lifetime"] == 120
            assert restored.num_updates == algo.num_updates + 20
        restored.stop()
    algo.stop()
