"""The LLE update interval's unit (docs/design.md §4): counted in SAC updates
(the paper's Algorithm 1, the default) or in env steps, under both protocol presets, in the
pure schedule and in the RLlib algorithm."""

from __future__ import annotations

import pytest
from ray.rllib.core import DEFAULT_MODULE_ID

from lle_service.config import Experiment
from lle_service.config.schema import PROTOCOL_PRESETS
from rllib_models.lle_schedule import LLESchedule


def simulate(preset: str, unit: str, cycles: int) -> tuple[int, int, list[int]]:
    """The algorithm's protocol loop over ``cycles`` cycles of a preset, with the schedule
    deciding (and splitting cycles) as BackboneSAC.training_step does. Returns the SAC
    updates, env steps after the warm-up and the update counts at which LLE updates ran."""
    p = PROTOCOL_PRESETS[preset]
    start = 0 if unit == "updates" else p["learning_starts"]
    schedule = LLESchedule(interval=p["lle_batch_size"], unit=unit, last=start)
    updates, env_steps, at = 0, p["learning_starts"], []
    for _ in range(cycles):
        env_steps += p["train_every"]
        remaining = p["gradient_steps"]
        while remaining:
            until = schedule.updates_until_due(updates)
            n = remaining if until is None else min(remaining, until)
            updates += n
            remaining -= n
            if unit == "updates":
                at += [updates] * schedule.take_due(updates=updates, env_steps=env_steps)
        if unit == "env_steps":
            at += [updates] * schedule.take_due(updates=updates, env_steps=env_steps)
    return updates, env_steps - p["learning_starts"], at


@pytest.mark.parametrize("preset", ["robosuite", "default"])
def test_lle_updates_per_sac_update_under_both_presets_and_units(preset):
    p = PROTOCOL_PRESETS[preset]
    interval = p["lle_batch_size"]
    cycles = 1000 if preset == "robosuite" else 2048 * 50
    updates, env_steps, at = simulate(preset, "updates", cycles)
    # The paper's reading: exactly one LLE update after each interval-th SAC update.
    assert at == [interval * k for k in range(1, updates // interval + 1)]
    _, _, at_env = simulate(preset, "env_steps", cycles)
    assert len(at_env) == env_steps // interval
    per_1000_updates = 1000 * len(at) / updates
    per_1000_env = 1000 * len(at_env) / updates
    if preset == "robosuite":  # 1,000 updates per 2,500 env steps; interval 1,024
        assert per_1000_updates == pytest.approx(1000 / 1024, abs=2e-3)  # 0.98
        assert per_1000_env == pytest.approx(2500 / 1024, abs=2e-3)  # 2.44
    else:  # UTD 1: both units count the same, one per 2,048
        assert per_1000_updates == per_1000_env == pytest.approx(1000 / 2048, abs=1e-3)


def test_schedule_rejects_bad_settings_and_counts_overdue_updates():
    with pytest.raises(ValueError, match="allowed: updates, env_steps"):
        LLESchedule(interval=4, unit="iterations")
    with pytest.raises(ValueError, match=">= 1"):
        LLESchedule(interval=0)
    s = LLESchedule(interval=4, unit="env_steps", last=10)
    assert s.updates_until_due(3) is None
    assert s.take_due(updates=0, env_steps=13) == 0
    assert s.take_due(updates=0, env_steps=23) == 3 and s.last == 22
    assert s.take_due(updates=0, env_steps=25) == 0


def test_schema_default_unit_is_updates_and_interval_defaults_to_lle_batch_size():
    from lle_service.builder import lle_settings_for

    exp = Experiment.model_validate({"env": "Pendulum-v1", "method": "sac_lle",
                                     "protocol": "robosuite", "stop": {"env_steps": 5000}})
    assert exp.lle.update_interval_unit == "updates"
    settings = lle_settings_for(exp)
    assert settings["update_interval"] == 1024 and settings["update_interval_unit"] == "updates"
    with pytest.raises(ValueError, match="update_interval_unit"):
        Experiment.model_validate({"env": "Pendulum-v1", "method": "sac_lle",
                                   "lle": {"update_interval_unit": "iterations"},
                                   "stop": {"env_steps": 5000}})


@pytest.mark.integration
@pytest.mark.parametrize(("preset", "unit"), [("robosuite", "updates"),
                                              ("robosuite", "env_steps"),
                                              ("default", "updates")])
def test_algorithm_runs_lle_updates_on_the_schedule(ray_local, preset, unit):
    """The RLlib algorithm: a preset's cycle shape scaled down (many updates per cycle vs
    UTD 1), the LLE updates counted and placed by the learner's critic-update counter."""
    from lle_service.builder import build_algorithm_config

    cycle = {"train_every": 50, "gradient_steps": 20} if preset == "robosuite" else {}
    exp = Experiment.model_validate({
        "env": "Pendulum-v1", "method": "concat", "seed": 0,
        "protocol": {"preset": preset, "learning_starts": 100, "batch_size": 8,
                     "lle_batch_size": 32, **cycle},
        "sac": {"feature_dim": 4, "encoder_hidden": [8], "actor_hidden": [8],
                "critic_hidden": [8]},
        "lle": {"n_max_w": 2, "n_max_z": 2, "update_interval": 14,
                "update_interval_unit": unit},
        "stop": {"env_steps": 1000},
        "tracking": {"enabled": False, "log_every_env_steps": 1},
    })
    algo = build_algorithm_config(exp).build_algo()
    try:
        learner = algo.learner_group._learner
        original, at = learner.lle_update, []

        def recording(**kwargs):
            at.append(learner._counters[DEFAULT_MODULE_ID].critic_updates)
            return original(**kwargs)

        learner.lle_update = recording
        algo.training_step()  # warm-up
        for _ in range(4 if preset == "robosuite" else 60):
            algo.training_step()
        updates, env_steps = algo._num_updates, algo.replay.num_added - 100
        assert learner._counters[DEFAULT_MODULE_ID].critic_updates == updates
        if unit == "updates":
            # Right after every 14th SAC update, also inside a cycle of 20 updates.
            assert at == [14 * k for k in range(1, updates // 14 + 1)]
        else:
            # After the cycle's updates: the count follows the env steps (50 per cycle).
            assert len(at) == env_steps // 14
            assert all(u % 20 == 0 for u in at)
        assert len(at) > 0
    finally:
        algo.stop()
