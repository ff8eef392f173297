"""Any Gymnasium id as an environment (``env: gymnasium:<id>``, lle_service/envs/gymnasium_ids.py):
real gymnasium MuJoCo and gymnasium-robotics envs, flattened and adapted like the built-ins,
and validation's one bounded build per (id, options). The one-line errors of bad ids and
options are in tests/test_bad_inputs.py."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings
from collections import OrderedDict
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env

from lle_service.config import load_config
from lle_service.envs import describe_env, get_env_spec, make_env
from lle_service.envs.gymnasium_ids import _probe

REPO = Path(__file__).resolve().parents[1]


def _assert_flat_float32(env):
    for space in (env.observation_space, env.action_space):
        assert isinstance(space, gym.spaces.Box) and space.dtype == np.float32
        assert len(space.shape) == 1


def test_a_gymnasium_mujoco_robot_by_its_id():
    """gymnasium:Reacher-v5: the registered TimeLimit (50) as horizon, truncated never
    terminated, float32 obs inside its space, seeded, no success flag invented."""
    spec = get_env_spec("gymnasium:Reacher-v5")
    assert (spec.family, spec.default_horizon, spec.package) == ("gymnasium", 50, "gymnasium")
    envs = [make_env("gymnasium:Reacher-v5", seed=s) for s in (3, 3, 4)]
    env = envs[0]
    try:
        _assert_flat_float32(env)
        assert (env.observation_space.shape, env.action_space.shape) == ((10,), (2,))
        assert env.horizon == 50
        first = [e.reset()[0] for e in envs]
        assert np.array_equal(first[0], first[1]) and not np.array_equal(first[0], first[2])
        for t in range(1, 51):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert obs.dtype == np.float32 and env.observation_space.contains(obs)
            assert type(reward) is float and terminated is False and truncated is (t == 50)
            assert "is_success" not in info
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        assert [str(w.message) for w in caught
                if "is different from the unwrapped version" not in str(w.message)] == []
    finally:
        for e in envs:
            e.close()


def test_a_goal_conditioned_robotics_task_is_flattened_in_key_order_with_its_success():
    """gymnasium:FetchReachDense-v4 (gymnasium-robotics, imported on demand): the Dict
    observation becomes achieved_goal (3), desired_goal (3), observation (10), the Dict's
    sorted key order; info["is_success"] is Fetch's own float 0/1, which the success-rate
    metrics read as a flag."""
    env = make_env("gymnasium:FetchReachDense-v4", seed=0)
    try:
        _assert_flat_float32(env)
        assert env.observation_space.shape == (16,) and env.action_space.shape == (4,)
        assert list(env.unwrapped.observation_space.spaces) == [
            "achieved_goal", "desired_goal", "observation"]
        flat, _ = env.reset(seed=0)
        raw = env.unwrapped._get_obs()
        np.testing.assert_allclose(flat, np.concatenate(
            [raw["achieved_goal"], raw["desired_goal"], raw["observation"]]).astype(np.float32))
        _, _, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        assert float(info["is_success"]) in (0.0, 1.0) and not isinstance(info["is_success"], bool)
        assert float(bool(info["is_success"])) == float(info["is_success"])  # as builder reads it
        assert (terminated, truncated, env.horizon) == (False, False, 50)
    finally:
        env.close()


class _UnsortedDictEnv(gym.Env):
    """A Dict observation whose key order is not sorted: gymnasium keeps an OrderedDict's
    order (a plain dict's keys it sorts), nested Dict included. Every leaf has its own
    bounds and values, so a leaf out of place shows in the flat vector and its bounds."""

    def __init__(self):
        box = lambda k, shape: gym.spaces.Box(-10.0 * (k + 1), 10.0 * (k + 1), shape,
                                              np.float64)
        self.observation_space = gym.spaces.Dict(OrderedDict([
            ("zeta", box(0, (2,))),
            ("alpha", box(1, (2, 3))),
            ("mid", gym.spaces.Dict(OrderedDict([("y", box(2, (1,))), ("b", box(3, (2,)))]))),
        ]))
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self._t = 0

    def _obs(self):
        t = self._t
        return {"alpha": np.arange(6.0).reshape(2, 3) + 10 + t,  # a plain dict, sorted keys
                "mid": {"b": np.array([30.0, 31.0]) + t, "y": np.array([20.0]) + t},
                "zeta": np.array([0.0, 1.0]) + t}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self._obs(), {}

    def step(self, action):
        self._t += 1
        return self._obs(), 0.0, False, False, {}


def test_a_dict_observation_is_flattened_in_the_spaces_own_unsorted_key_order():
    """The Dict's own order (zeta, alpha, mid.y, mid.b; depth first), not the sorted one
    (alpha, mid.b, mid.y, zeta), for the vector and for its bounds."""
    env_id = "LleTestUnsortedDict-v0"
    gym.register(env_id, entry_point=_UnsortedDictEnv, max_episode_steps=5)
    try:
        raw = gym.make(env_id)
        assert list(raw.unwrapped.observation_space.spaces) == [
            "zeta", "alpha", "mid"]  # gymnasium kept the order: the premise of this test
        raw.close()
        env = make_env(f"gymnasium:{env_id}", seed=0)
        try:
            _assert_flat_float32(env)
            assert env.observation_space.shape == (2 + 6 + 1 + 2,)
            np.testing.assert_array_equal(env.observation_space.high, np.concatenate(
                [np.full(2, 10.0), np.full(6, 20.0), np.full(1, 30.0), np.full(2, 40.0)]))
            np.testing.assert_array_equal(env.observation_space.low,
                                          -env.observation_space.high)
            flat, _ = env.reset(seed=0)
            for t in range(3):
                expected = np.concatenate([np.array([0.0, 1.0]) + t,
                                           np.arange(6.0) + 10 + t,
                                           np.array([20.0]) + t,
                                           np.array([30.0, 31.0]) + t]).astype(np.float32)
                np.testing.assert_array_equal(flat, expected)
                flat, *_ = env.step(np.zeros(1, np.float32))
        finally:
            env.close()
    finally:
        del gym.registry[env_id]


def test_the_success_signal_of_an_env_that_calls_it_success():
    """Adroit hand tasks report info["success"]; it becomes info["is_success"]."""
    env = make_env("gymnasium:AdroitHandDoor-v1", horizon=2, seed=0)
    try:
        env.reset(seed=0)
        _, _, _, _, info = env.step(env.action_space.sample())
        assert info["is_success"] is info["success"]
        assert isinstance(info["success"], (bool, np.bool_))
    finally:
        env.close()


def test_validation_builds_an_id_once_per_options_in_a_child(tmp_path):
    """A sweep over seeds and one option validates with one build per (id, options), each in
    a child process; describe_env and the memory check answer from it."""
    path = tmp_path / "sweep.yaml"
    path.write_text(
        "name: ids\nbase:\n  env: gymnasium:Reacher-v5\n  method: sac\n"
        "  stop: {env_steps: 6000}\ngrid:\n  seed: [0, 1, 2, 3, 4]\n"
        "  env: [gymnasium:Reacher-v5, {name: gymnasium:Reacher-v5, options: "
        "{reward_control_weight: 0.5}}]\n")
    _probe.cache_clear()
    sweep = load_config(path)
    assert len(sweep.grid_points()) == 10
    assert _probe.cache_info().misses == 2  # two (id, options), whatever the trial count
    before = _probe.cache_info().misses
    assert describe_env("gymnasium:Reacher-v5")["obs_dim"] == 10
    assert describe_env("gymnasium:Reacher-v5", {"reward_control_weight": 0.5})[
        "action_dim"] == 2
    assert _probe.cache_info().misses == before


def test_the_build_is_bounded_in_time_and_memory(tmp_path):
    """The one validation build runs in a child with a wall-clock limit (here 5 s) and an
    address-space limit: an env that never finishes building, and one reserving 12 GiB, are
    one line each (the test envs come from the installed tests/plugins/lle_test_envs, whose
    import registers them: gymnasium's module:id form)."""
    for name, expected in (("SlowBuild-v0", "took over 5 s (the limit; "
                                            "LLE_SERVICE_ENV_PROBE_TIMEOUT_S sets it)"),
                           ("AddressSpaceHog-v0", "MemoryError: Unable to allocate 12.0 GiB")):
        path = tmp_path / f"{name}.yaml"
        path.write_text(f"env: gymnasium:lle_test_envs:LleTest/{name}\nmethod: sac\n"
                        "stop: {env_steps: 6000}\n")
        res = subprocess.run([sys.executable, "-m", "lle_service.cli", "validate", str(path)],
                             capture_output=True, text=True, timeout=120, cwd=tmp_path,
                             env={**os.environ, "PYTHONPATH": str(REPO),
                                  "LLE_SERVICE_ENV_PROBE_TIMEOUT_S": "5"})
        assert res.returncode == 1 and res.stdout == "", res.stderr
        header, line = res.stderr.splitlines()
        assert header == f"INVALID {path}: 1 error(s)"
        assert line.startswith(f"  {path}:1: env.name: building LleTest/{name}") and (
            expected in line), line
