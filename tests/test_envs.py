"""Tests of the environment registry (lle_service.envs, docs/design.md §6).

Real environments throughout (robosuite Lift included; ~1-2 s per Lift construction); every
robosuite task is built once with its default robot(s) and compared with the measured table
(lle_service/envs/robosuite_dims.json). Gymnasium ids: tests/test_gymnasium_ids.py; installed
env plugins: tests/test_env_plugins.py.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import warnings

import gymnasium as gym
import numpy as np
import pydantic
import pytest
from gymnasium.utils.env_checker import check_env

from lle_service.envs import (
    BUILTIN_ENV_NAMES,
    ENV_REGISTRY,
    EnvSpec,
    UnknownEnvironmentError,
    describe_env,
    get_env_spec,
    known_env_names,
    make_env,
)

GYM_ENVS = ["Pendulum-v1", "InvertedPendulum-v5", "HalfCheetah-v5"]
REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(REPO_ROOT, "docs", "environments.md")
# Measured flat obs dims (object-state + robot0_proprio-state; the latter is 50 for the Panda);
# every task has a 7-d action (OSC_POSE 6 + gripper 1).
ROBOSUITE_OBS_DIMS = {
    "Lift": 60, "Stack": 73,
    "NutAssembly": 78, "NutAssemblySingle": 65, "NutAssemblySquare": 64, "NutAssemblyRound": 64,
    "PickPlace": 106, "PickPlaceSingle": 65, "PickPlaceCan": 64, "PickPlaceBread": 64,
    "PickPlaceMilk": 64, "PickPlaceCereal": 64,
}  # fmt: skip
ROBOSUITE_TASKS = list(ROBOSUITE_OBS_DIMS)
# The tasks added beside those twelve (every other task robosuite 1.5.2 ships), measured:
# (obs dim, action dim) with the default robot(s). Wipe's wiping tool and TwoArmPegInHole's peg
# and hole replace the grippers: 6 actions per arm, proprio-state 46 instead of 50 (no gripper
# joints; Wipe 47: robosuite adds its tool's contact flag).
NEW_ROBOSUITE_DIMS = {
    "Door": (64, 7), "Wipe": (55, 6), "ToolHang": (94, 7),
    "TwoArmLift": (119, 14), "TwoArmPegInHole": (109, 12), "TwoArmHandover": (116, 14),
    "TwoArmTransport": (141, 14),
}  # fmt: skip

# check_env warnings that are not ours to fix: gymnasium.make wraps its envs (TimeLimit, ...), and
# Pendulum / InvertedPendulum declare their stock torque ranges ([-2, 2], [-3, 3]), which check_env
# would like normalised; RLlib rescales actions itself, so we keep the stock envs' semantics.
_WRAPPED_NOTICE = "is different from the unwrapped version"
_ACTION_RANGE_NOTICE = "we recommend using a symmetric and normalized space"


def _check_env_warnings(env) -> list[str]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    return [str(w.message) for w in caught]


def _assert_obs_ok(env, obs):
    assert isinstance(obs, np.ndarray)
    assert obs.dtype == np.float32
    assert obs.shape == env.observation_space.shape
    assert env.observation_space.contains(obs), obs


def _assert_spaces_ok(env):
    for space in (env.observation_space, env.action_space):
        assert isinstance(space, gym.spaces.Box)
        assert space.dtype == np.float32
        assert len(space.shape) == 1


@pytest.fixture(scope="module")
def lift():
    env = make_env("Lift", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module", params=ROBOSUITE_TASKS)
def robosuite_task(request):
    """One instance per robosuite task (horizon 20), shared by the per-task tests."""
    env = make_env(request.param, horizon=20, seed=0)
    yield request.param, env
    env.close()


# ---------------------------------------------------------------- registry


def test_registry_contents_and_specs():
    assert set(GYM_ENVS + ROBOSUITE_TASKS) <= set(known_env_names())
    assert [n for n in known_env_names() if get_env_spec(n).family == "robosuite"] == (
        ROBOSUITE_TASKS + list(NEW_ROBOSUITE_DIMS)
    )
    assert known_env_names() == list(ENV_REGISTRY)  # the built-ins, then installed plugins'
    assert list(ENV_REGISTRY)[: len(BUILTIN_ENV_NAMES)] == list(BUILTIN_ENV_NAMES)
    for name in BUILTIN_ENV_NAMES:
        spec = ENV_REGISTRY[name]
        assert isinstance(spec, EnvSpec) and spec.name == name and spec.package == "lle-service"
        assert spec.family in ("gymnasium", "robosuite", "dexgym")
        assert spec.description
        model = spec.options_model
        assert issubclass(model, pydantic.BaseModel)
        assert model.model_config.get("extra") == "forbid"
        model()  # every field has a default
        for field_name, field in model.model_fields.items():
            assert field.description, f"{name}: option {field_name!r} is undocumented"
        if spec.family == "gymnasium":
            assert spec.default_horizon == gym.spec(name).max_episode_steps
        else:
            assert spec.default_horizon == {"robosuite": 1000, "dexgym": 75}[spec.family]
        # Declared for every built-in env: validation sizes the replay buffer without one.
        assert spec.obs_dim is not None and spec.action_dim is not None
    lift_fields = get_env_spec("Lift").options_model.model_fields
    assert {"robot", "obs_keys", "reward_shaping", "control_freq"} <= set(lift_fields)
    defaults = get_env_spec("Lift").options_model()
    assert defaults.robot == "Panda"
    assert defaults.obs_keys == ["object-state", "robot0_proprio-state"]
    assert defaults.reward_shaping is True and defaults.control_freq == 20


def test_unknown_name_lists_known_names():
    with pytest.raises(UnknownEnvironmentError) as excinfo:
        get_env_spec("NoSuchEnv-v0")
    err = excinfo.value
    assert isinstance(err, KeyError) and isinstance(err, ValueError)
    message = str(err)
    assert "NoSuchEnv-v0" in message
    for name in known_env_names():
        assert name in message
    with pytest.raises(UnknownEnvironmentError, match="NoSuchEnv-v0"):
        make_env("NoSuchEnv-v0")


@pytest.mark.parametrize("name", ["Pendulum-v1", "Lift"])
def test_unknown_option_key_raises_validation_error(name):
    with pytest.raises(pydantic.ValidationError) as excinfo:
        make_env(name, {"obs_keyz": ["object-state"]})
    assert "obs_keyz" in str(excinfo.value)
    assert any(e["loc"] == ("obs_keyz",) for e in excinfo.value.errors())


def test_bad_option_value_and_bad_horizon_or_seed():
    with pytest.raises(pydantic.ValidationError, match="control_freq"):
        make_env("Lift", {"control_freq": 0})
    with pytest.raises(ValueError, match="horizon"):
        make_env("Pendulum-v1", horizon=0)
    with pytest.raises(TypeError, match="horizon"):
        make_env("Pendulum-v1", horizon=2.5)
    with pytest.raises(ValueError, match="seed"):
        make_env("Pendulum-v1", seed=-1)


def test_import_does_not_import_robosuite_or_print():
    """Importing the registry imports no simulator package (robosuite, mujoco, and not
    gymnasium_robotics, whose import registers its suite and prints), and prints nothing."""
    code = textwrap.dedent(
        """
        import sys
        import lle_service.envs
        print(sorted(m for m in ("robosuite", "mujoco", "gymnasium_robotics") if m in sys.modules))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
    assert proc.stderr == ""


def test_robosuite_is_quiet_and_leaves_gymnasium_mujoco_working():
    """Making Lift prints nothing, keeps MUJOCO_GL as it was, and HalfCheetah and a catch task
    (which print nothing either) still work after it in the same process."""
    code = textwrap.dedent(
        """
        import json, os, sys
        before = os.environ.get("MUJOCO_GL")
        from lle_service.envs import make_env
        lift = make_env("Lift", horizon=3, seed=0)
        lift.reset()
        lift.step(lift.action_space.sample())
        lift.close()
        after = os.environ.get("MUJOCO_GL")
        dims = []
        for name in ("HalfCheetah-v5", "BlockCatchUnderarm-v0"):
            env = make_env(name, seed=0)
            obs, _ = env.reset()
            obs2, *_ = env.step(env.action_space.sample())
            env.close()
            dims.append(int(obs2.shape[0]))
        sys.stdout.write(json.dumps({"robosuite": "robosuite" in sys.modules, "before": before,
                                     "after": after, "dims": dims}))
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True, text=True, cwd=REPO_ROOT, timeout=180, env=env,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == "", proc.stderr
    result = json.loads(proc.stdout)  # nothing but our JSON on stdout
    assert result == {"robosuite": True, "before": None, "after": None, "dims": [17, 140]}


# ---------------------------------------------------------------- every env


@pytest.mark.parametrize("name", GYM_ENVS)
def test_gymnasium_env_passes_check_env(name):
    env = make_env(name, seed=0)
    try:
        assert isinstance(env, gym.Env)
        _assert_spaces_ok(env)
        messages = _check_env_warnings(env)
        expected = [_WRAPPED_NOTICE]
        low, high = env.action_space.low, env.action_space.high
        if np.any(low < -1) or np.any(high > 1):
            expected.append(_ACTION_RANGE_NOTICE)
        unexpected = [m for m in messages if not any(e in m for e in expected)]
        assert unexpected == []
    finally:
        env.close()


def test_lift_passes_check_env_without_warnings(lift):
    assert isinstance(lift, gym.Env)
    assert lift.unwrapped is lift
    _assert_spaces_ok(lift)
    assert _check_env_warnings(lift) == []


@pytest.mark.parametrize("name", GYM_ENVS + ["Lift"])
def test_observations_float32_inside_space(name, lift):
    env = lift if name == "Lift" else make_env(name, seed=1)
    obs, info = env.reset(seed=1)
    assert isinstance(info, dict)
    _assert_obs_ok(env, obs)
    for _ in range(10):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        _assert_obs_ok(env, obs)
        assert isinstance(reward, float)
        assert type(terminated) is bool and type(truncated) is bool
        if env is not lift:
            assert "is_success" not in info  # no success notion: none invented
    if env is not lift:
        env.close()


# ---------------------------------------------------------------- gymnasium envs


def test_gymnasium_default_horizon_is_registered_time_limit():
    env = make_env("Pendulum-v1", seed=0)
    assert env.horizon == gym.spec("Pendulum-v1").max_episode_steps == 200
    env.reset()
    for t in range(1, 201):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert terminated is False
        assert truncated is (t == 200)
    env.close()


@pytest.mark.parametrize("name", GYM_ENVS)
def test_gymnasium_declared_dims_and_horizon_match_the_built_env(name):
    spec = get_env_spec(name)
    env = make_env(name, seed=0)
    try:
        assert (spec.obs_dim, spec.action_dim) == (env.observation_space.shape[0],
                                                    env.action_space.shape[0])
        assert len(env.observation_space.shape) == len(env.action_space.shape) == 1
        assert spec.default_horizon == env.horizon == gym.spec(name).max_episode_steps
    finally:
        env.close()


@pytest.mark.parametrize("name", ["Pendulum-v1", "HalfCheetah-v5"])
def test_gymnasium_horizon_override_truncates_at_that_step(name):
    env = make_env(name, horizon=7, seed=0)
    assert describe_env(name, horizon=7)["horizon"] == 7
    env.reset()
    for t in range(1, 8):
        _, _, terminated, truncated, _ = env.step(np.zeros(env.action_space.shape, np.float32))
        assert terminated is False
        assert truncated is (t == 7)
    env.close()


def test_gymnasium_seeding():
    a, b, c = (make_env("HalfCheetah-v5", seed=s) for s in (3, 3, 4))
    obs_a, obs_b, obs_c = a.reset()[0], b.reset()[0], c.reset()[0]
    assert np.array_equal(obs_a, obs_b)
    assert not np.array_equal(obs_a, obs_c)
    assert np.array_equal(obs_a, a.reset(seed=3)[0])  # the first reset used the constructor seed
    samples = [[e.action_space.sample() for _ in range(3)] for e in (a, b, c)]
    assert all(np.array_equal(x, y) for x, y in zip(samples[0], samples[1]))
    assert not np.array_equal(samples[0][0], samples[2][0])
    for e in (a, b, c):
        e.close()


def test_describe_every_env_is_cheap_and_has_the_cli_keys():
    """Listing all envs (``lle-service envs``) uses the declared dims: no simulator starts."""
    code = textwrap.dedent(
        """
        import json, sys
        from lle_service.envs import describe_env, known_env_names
        rows = [describe_env(n, build=False) for n in known_env_names()]
        heavy = sorted(m for m in ("robosuite", "gymnasium_robotics") if m in sys.modules)
        sys.stdout.write(json.dumps({"rows": rows, "heavy": heavy}))
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO_ROOT, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["heavy"] == []  # no simulator was imported, so none was started
    rows = result["rows"]
    assert [r["name"] for r in rows] == known_env_names()
    keys = ["name", "family", "package", "obs_dim", "action_dim", "horizon", "description"]
    assert all(list(r) == keys for r in rows)


def test_describe_gymnasium_env():
    assert describe_env("HalfCheetah-v5") == {
        "name": "HalfCheetah-v5",
        "family": "gymnasium",
        "package": "lle-service",
        "obs_dim": 17,
        "action_dim": 6,
        "horizon": 1000,
        "description": get_env_spec("HalfCheetah-v5").description,
    }


# ---------------------------------------------------------------- every robosuite task


def test_robosuite_task_dims_match_the_table_and_the_declared_dims(robosuite_task):
    name, env = robosuite_task
    assert env.observation_space.shape == (ROBOSUITE_OBS_DIMS[name],)
    assert env.action_space.shape == (7,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    spec = get_env_spec(name)
    assert (spec.obs_dim, spec.action_dim) == (ROBOSUITE_OBS_DIMS[name], 7)
    described = describe_env(name)
    assert (described["obs_dim"], described["action_dim"], described["horizon"]) == (
        ROBOSUITE_OBS_DIMS[name], 7, 1000,
    )  # fmt: skip
    # object-state leads, robot0_proprio-state (50) follows, as the obs_keys default says
    raw_obs = env.raw_env._get_observations(force_update=True)
    assert raw_obs["object-state"].size + 50 == ROBOSUITE_OBS_DIMS[name]
    assert raw_obs["robot0_proprio-state"].size == 50


def test_robosuite_task_passes_check_env_without_warnings(robosuite_task):
    _, env = robosuite_task
    assert env.unwrapped is env
    _assert_spaces_ok(env)
    assert _check_env_warnings(env) == []


def test_robosuite_task_reset_seeds(robosuite_task):
    _, env = robosuite_task
    first, _ = env.reset(seed=21)
    again, _ = env.reset(seed=21)
    other, _ = env.reset(seed=22)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_robosuite_task_horizon_is_truncated_never_terminated(robosuite_task):
    _, env = robosuite_task
    obs, _ = env.reset(seed=3)
    for t in range(1, 21):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        _assert_obs_ok(env, obs)
        assert type(reward) is float
        assert terminated is False
        assert truncated is (t == 20)
        assert type(info["is_success"]) is bool


def test_robosuite_protocol_horizons():
    """The robosuite protocol's 500 steps and the default protocol's (robosuite's own) 1000."""
    assert get_env_spec("PickPlaceCan").default_horizon == 1000
    env = make_env("PickPlaceCan", horizon=500, seed=0)
    try:
        assert env.horizon == 500 and env.raw_env.horizon == 500
        env.reset()
        for t in range(1, 501):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            assert terminated is False
            assert truncated is (t == 500)
    finally:
        env.close()
    env = make_env("NutAssemblyRound", seed=0)
    assert env.horizon == 1000 and env.raw_env.horizon == 1000
    env.close()


def test_robosuite_single_object_variants_choose_the_object_from_the_seed():
    """PickPlaceSingle / NutAssemblySingle pick their object per reset from the task RNG, so
    equal constructor seeds give equal first observations and other seeds other ones."""
    for name in ("PickPlaceSingle", "NutAssemblySingle"):
        envs = [make_env(name, horizon=5, seed=s) for s in (7, 7, 8)]
        try:
            first = [e.reset()[0] for e in envs]
            np.testing.assert_array_equal(first[0], first[1])
            assert not np.array_equal(first[0], first[2])
        finally:
            for e in envs:
                e.close()


# ---------------------------------------------------------------- the other robosuite tasks


@pytest.mark.parametrize("name", list(NEW_ROBOSUITE_DIMS))
def test_other_robosuite_task_builds_with_the_measured_dims(name):
    """Each task beyond the twelve, built once with its default robot(s): its dims are the
    table's (declared, so validation builds nothing), it steps, truncates at the horizon
    unless the task itself ends (only Wipe's does) and reports a bool success flag."""
    spec = get_env_spec(name)
    assert (spec.obs_dim, spec.action_dim) == NEW_ROBOSUITE_DIMS[name]
    env = make_env(name, horizon=3, seed=0)
    try:
        _assert_spaces_ok(env)
        assert (env.observation_space.shape[0], env.action_space.shape[0]) == (
            NEW_ROBOSUITE_DIMS[name])
        robots = env.raw_env.robots
        assert len(robots) == (2 if name.startswith("TwoArm") else 1)
        assert all(type(r.robot_model).__name__ == "Panda" for r in robots)
        obs, _ = env.reset(seed=0)
        _assert_obs_ok(env, obs)
        for t in range(1, 4):
            obs, reward, terminated, truncated, info = env.step(
                np.zeros(env.action_space.shape, np.float32))
            _assert_obs_ok(env, obs)
            assert type(reward) is float and type(info["is_success"]) is bool
            assert truncated is (t == 3) and (terminated is False or name == "Wipe")
    finally:
        env.close()


def test_robosuite_dims_compose_for_other_robots_and_are_measured_otherwise():
    """Other robots' dims come from the table (object-state for their arm layout + their
    proprio-states and actions) and match a build; a task that fixes its grippers, or another
    controller, is not declared, so describe_env builds it."""
    cases = [("Lift", {"robot": "UR5e"}, (63, 7)),  # UR5e 53: 6 joints x 5, eef 11, gripper 6 + 6
             ("TwoArmLift", {"robots": ["UR5e", "Jaco"]}, (19 + 53 + 58, 14))]
    for name, options, dims in cases:
        spec = get_env_spec(name)
        assert spec.declared_shape(spec.validate_options(options)) == dims
        env = make_env(name, options, horizon=2, seed=0)
        try:
            assert (env.observation_space.shape[0], env.action_space.shape[0]) == dims
        finally:
            env.close()
    for name, options in (("Wipe", {"robot": "UR5e"}),
                          ("Lift", {"controller": "OSC_POSITION"})):
        spec = get_env_spec(name)
        assert spec.declared_shape(spec.validate_options(options)) is None
    described = describe_env("Lift", {"controller": "OSC_POSITION"}, horizon=2)
    assert (described["obs_dim"], described["action_dim"]) == (60, 4)  # position 3 + gripper


def test_a_part_controller_drives_every_arm_of_a_two_arm_task():
    """A part controller (robosuite 1.4's name, OSC_POSITION: 3 numbers per arm) is on every
    arm: both arms of one bimanual Baxter (checked on the built robot: its arm controllers
    and the action size, 2 arms x (3 + 1 gripper)), and the arm of each of two Pandas (their
    configs; a single-arm robot's arm is robosuite's "right")."""
    from lle_service.envs.robosuite_envs import controller_configs, import_robosuite

    import_robosuite()
    spec = get_env_spec("TwoArmLift")
    pandas = controller_configs(spec.validate_options({"controller": "OSC_POSITION"}))
    assert len(pandas) == 2
    assert [c["body_parts"]["right"]["type"] for c in pandas] == ["OSC_POSITION"] * 2
    baxter = {"robots": ["Baxter"], "controller": "OSC_POSITION"}
    (config,) = controller_configs(spec.validate_options(baxter))
    assert {side: config["body_parts"][side]["type"] for side in ("right", "left")} == {
        "right": "OSC_POSITION", "left": "OSC_POSITION"}
    env = make_env("TwoArmLift", baxter, horizon=2, seed=0)
    try:
        (robot,) = env.raw_env.robots
        assert robot.arms == ["right", "left"]
        for arm in robot.arms:
            controller = robot.part_controllers[arm]
            assert (controller.name, controller.control_dim) == ("OSC_POSITION", 3), arm
        assert env.action_space.shape == (2 * (3 + 1),)
    finally:
        env.close()


def test_robosuite_options_are_checked_against_the_table():
    """Robots, controllers and two-arm configurations are validated before anything is
    built, against what robosuite 1.5.2 offers (robosuite_dims.json)."""
    from lle_service.envs.robosuite_envs import dims_table

    lift = get_env_spec("Lift").options_model
    for field, value in (("robot", "Pandaa"), ("controller", "OSC"),
                         ("controller", "JOINT_VELOCITY")):
        with pytest.raises(pydantic.ValidationError, match="allowed: ") as excinfo:
            lift.model_validate({field: value})
        assert excinfo.value.errors()[0]["loc"] == (field,)
    assert set(dims_table()["controllers"]) == {"BASIC", "HYBRID_MOBILE_BASE", "WHOLE_BODY_IK"}
    assert set(dims_table()["arm_controllers"]) == {
        "JOINT_POSITION", "JOINT_TORQUE", "OSC_POSITION", "OSC_POSE", "IK_POSE"}
    assert {"Panda", "Sawyer", "IIWA", "Jaco", "Kinova3", "UR5e", "Baxter"} <= set(
        dims_table()["robots"])
    two_arm = get_env_spec("TwoArmLift").options_model
    defaults = two_arm()
    assert (defaults.robots, defaults.env_configuration, defaults.obs_keys) == (
        ["Panda", "Panda"], "opposed",
        ["object-state", "robot0_proprio-state", "robot1_proprio-state"])
    baxter = two_arm.model_validate({"robots": ["Baxter"]})
    assert (baxter.env_configuration, baxter.obs_keys) == (
        "single-robot", ["object-state", "robot0_proprio-state"])
    for options, loc in (({"robots": ["Panda"]}, "robots"),
                         ({"robots": ["Panda"] * 3}, "robots"),
                         ({"env_configuration": "single-robot"}, "env_configuration"),
                         ({"robots": ["Baxter"], "env_configuration": "parallel"},
                          "env_configuration")):
        with pytest.raises(pydantic.ValidationError) as excinfo:
            two_arm.model_validate(options)
        assert [e["loc"] for e in excinfo.value.errors()] == [(loc,)], options


# ---------------------------------------------------------------- the documented dims table


def _documented_dims() -> dict[str, tuple[str, int, int, int]]:
    """Rows ``| `name` | family | obs | action | horizon |`` of docs/environments.md's table."""
    rows = {}
    with open(DOCS, encoding="utf-8") as f:
        for line in f:
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) >= 5 and cells[0].startswith("`") and cells[2].isdigit():
                rows[cells[0].strip("`")] = (cells[1], int(cells[2]), int(cells[3]),
                                             int(cells[4]))  # fmt: skip
    return rows


def test_docs_table_lists_every_registered_env_with_its_dims():
    documented = _documented_dims()
    assert sorted(documented) == sorted(BUILTIN_ENV_NAMES)
    for name in BUILTIN_ENV_NAMES:
        row = describe_env(name)
        assert documented[name] == (
            row["family"], row["obs_dim"], row["action_dim"], row["horizon"]
        ), name
    for name, obs_dim in ROBOSUITE_OBS_DIMS.items():
        assert documented[name][1] == obs_dim
    for name, (obs_dim, action_dim) in NEW_ROBOSUITE_DIMS.items():
        assert documented[name][1:3] == (obs_dim, action_dim)


# ---------------------------------------------------------------- robosuite Lift


def test_lift_dims(lift):
    assert lift.observation_space.shape == (60,)
    assert lift.action_space.shape == (7,)  # Panda BASIC: OSC_POSE 6 + gripper 1
    assert np.all(lift.action_space.low == -1) and np.all(lift.action_space.high == 1)
    assert lift.horizon == 1000
    # object-state comes first: its first three entries are the cube position
    obs, _ = lift.reset(seed=0)
    raw = lift.raw_env
    cube_pos = raw.sim.data.body_xpos[raw.cube_body_id]
    np.testing.assert_allclose(obs[:3], cube_pos, atol=1e-6)


def test_lift_horizon_is_truncated_not_terminated():
    env = make_env("Lift", horizon=5, seed=0)
    try:
        env.reset()
        for t in range(1, 6):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            assert terminated is False
            assert truncated is (t == 5)
            assert type(info["is_success"]) is bool
        # a new episode starts a new count
        env.reset()
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert (terminated, truncated) == (False, False)
    finally:
        env.close()


def test_lift_is_success_follows_the_task(lift):
    lift.reset(seed=0)
    _, _, _, _, info = lift.step(np.zeros(7, np.float32))
    assert info["is_success"] is False  # cube resting on the table
    raw = lift.raw_env
    qpos = raw.sim.data.get_joint_qpos(raw.cube.joints[0]).copy()
    qpos[2] += 0.25  # teleport the cube 25 cm up: it cannot fall back below 4 cm in one step
    raw.sim.data.set_joint_qpos(raw.cube.joints[0], qpos)
    raw.sim.forward()
    _, _, terminated, _, info = lift.step(np.zeros(7, np.float32))
    assert info["is_success"] is True
    assert terminated is False  # success does not end a robosuite episode
    lift.reset(seed=0)


def test_lift_reset_seed_reseeds_the_task(lift):
    first, _ = lift.reset(seed=11)
    again, _ = lift.reset(seed=11)
    other, _ = lift.reset(seed=12)
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)
    # the cube placement itself differs (the placement sampler's RNG is really reseeded)
    assert not np.allclose(first[:2], other[:2])


def test_lift_constructor_seed():
    a, b, c = (make_env("Lift", seed=s) for s in (5, 5, 6))
    try:
        obs_a, obs_b, obs_c = a.reset()[0], b.reset()[0], c.reset()[0]
        assert np.array_equal(obs_a, obs_b)
        assert not np.array_equal(obs_a, obs_c)
        # the first unseeded reset used the constructor seed
        assert np.array_equal(obs_a, a.reset(seed=5)[0])
        # and the episodes continue identically
        action = np.full(7, 0.3, np.float32)
        assert np.array_equal(a.step(action)[0], b.step(action)[0])
        samples = [[e.action_space.sample() for _ in range(3)] for e in (a, b, c)]
        assert all(np.array_equal(x, y) for x, y in zip(samples[0], samples[1]))
        assert not np.array_equal(samples[0][0], samples[2][0])
        assert a.observation_space.sample().dtype == np.float32
    finally:
        for e in (a, b, c):
            e.close()


def test_lift_obs_keys_option_and_describe():
    info = describe_env("Lift", {"obs_keys": ["robot0_proprio-state"]}, horizon=50)
    assert info["obs_dim"] == 50 and info["action_dim"] == 7 and info["horizon"] == 50
    assert info["family"] == "robosuite" and info["name"] == "Lift"
    with pytest.raises(ValueError, match="cube_poz") as excinfo:
        make_env("Lift", {"obs_keys": ["cube_poz"]})
    assert "cube_pos" in str(excinfo.value)  # the error lists the available keys


def test_lift_step_before_reset_raises():
    env = make_env("Lift", horizon=5)
    try:
        with pytest.raises(gym.error.ResetNeeded):
            env.step(env.action_space.sample())
    finally:
        env.close()
        env.close()  # closing twice is allowed


def test_lift_hard_reset_reseeds_per_model_randomness_too():
    """hard_reset=True rebuilds the model each reset, so the cube size follows the reset seed:
    instances built with different seeds agree after reset(seed=s). (With the default
    hard_reset=False the cube size is drawn once per instance, from the constructor seed.)"""
    a, b = (make_env("Lift", {"hard_reset": True}, horizon=5, seed=s) for s in (0, 1))
    try:
        obs_a, obs_b = a.reset(seed=9)[0], b.reset(seed=9)[0]
        assert np.array_equal(obs_a, obs_b)
        assert a.raw_env.cube.size == b.raw_env.cube.size
        assert not np.array_equal(obs_a, a.reset(seed=10)[0])
    finally:
        a.close()
        b.close()


def test_specs_pickle():
    import pickle

    for name in known_env_names():
        spec = pickle.loads(pickle.dumps(get_env_spec(name)))
        assert spec.name == name and spec.family == get_env_spec(name).family
    env = pickle.loads(pickle.dumps(get_env_spec("Pendulum-v1"))).make(horizon=3)
    assert env.horizon == 3
    env.close()


# ---------------------------------------------------------------- Ray env runners


def test_training_envs_get_distinct_deterministic_constructor_seeds(monkeypatch):
    """The env creator gives every env of a run its own constructor seed, the same in every
    run of that seed: per env runner (worker index) and per sub-env (the order RLlib builds
    a vector env's sub-envs in, all from one EnvContext); no seed in the config: unseeded."""
    from ray.rllib.env.env_context import EnvContext

    import lle_service.builder as builder

    seeds = []
    monkeypatch.setattr(builder, "make_env", lambda *args, seed, **kwargs: seeds.append(seed))
    config = {"name": "Pendulum-v1", "options": {}, "horizon": 5, "seed": 3}
    for worker in (0, 2, 2):  # a rebuilt runner's fresh context numbers its envs from 0 again
        context = EnvContext(config, worker_index=worker)
        for _sub_env in range(3):
            builder.rllib_env_creator(context)
    stride = builder.MAX_PROCESSES
    assert seeds == [3, 4, 5] + [3 + 2 * stride + i for i in range(3)] * 2
    seeds.clear()
    builder.rllib_env_creator(EnvContext({**config, "seed": None}, worker_index=1))
    builder.rllib_env_creator({"name": "Pendulum-v1", "options": {}, "horizon": 5})
    assert seeds == [None, None]


@pytest.mark.integration
def test_robosuite_env_steps_inside_a_ray_env_runner_process(ray_local):
    """A robosuite task samples in a remote RLlib env runner (another process), headless; its
    import leaves MUJOCO_GL as the process had it, and a catch task still works there after."""
    from ray.rllib.algorithms.sac import SACConfig
    from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
    from ray.tune.registry import register_env

    from lle_service.builder import RLLIB_ENV_NAME, rllib_env_creator

    register_env(RLLIB_ENV_NAME, rllib_env_creator)
    config = SACConfig().environment(
        env=RLLIB_ENV_NAME, env_config={"name": "PickPlaceCan", "options": {}, "horizon": 5}
    )
    runner = ray_local.remote(num_cpus=1)(SingleAgentEnvRunner).remote(config=config)

    def probe(_runner):
        gl_after_robosuite = os.environ.get("MUJOCO_GL", "<unset>")
        catch = make_env("BlockCatchOverarm-v0", horizon=3, seed=0)
        catch.reset()
        obs, *_ = catch.step(catch.action_space.sample())
        catch.close()
        return os.getpid(), gl_after_robosuite, int(obs.shape[0])

    try:
        episodes = ray_local.get(runner.sample.remote(num_timesteps=12, random_actions=True))
        pid, gl, catch_dim = ray_local.get(runner.apply.remote(probe))
    finally:
        ray_local.kill(runner)
    assert pid != os.getpid()
    assert gl == os.environ.get("MUJOCO_GL", "<unset>")
    assert catch_dim == 140
    assert sum(len(e) for e in episodes) == 12
    done = [e for e in episodes if e.is_done]
    assert len(done) == 2 and all(e.is_truncated and not e.is_terminated for e in done)
    assert done[0].get_observations().shape == (6, 64)
    # (the runner's vector env hands infos back as numpy scalars)
    assert isinstance(done[0].get_infos(-1)["is_success"], (bool, np.bool_))
