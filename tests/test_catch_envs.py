"""Tests of the re-created Dexterous Gym catch and hand-over tasks (lle_service.envs.catch).

Every expected number below is typed in from the catch task specification in
``docs/environments.md`` (its subsections §C1 to §C11 in the comments), not read from the
implementation's tables, so each test can fail.
Real MuJoCo throughout; one env build is ~0.05 s, an env step ~2 ms, a settling reset ~15 ms.
"""

from __future__ import annotations

import os
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pydantic
import pytest
from gymnasium.utils.env_checker import check_env

from lle_service.envs import describe_env, get_env_spec, known_env_names, make_env

OBJECTS = ("Block", "Egg", "Pen")
CATCH_SCENES = ("CatchUnderarm", "CatchUnderarmHard", "CatchOverarm")
ALL_SCENES = CATCH_SCENES + ("HandOver",)
TASK_NAMES = [
    f"{obj}{scene}{sparse}-v0"
    for scene in ALL_SCENES
    for obj in OBJECTS
    for sparse in ("", "Sparse")
]
N_STEPS = 75
_WRAPPED_NOTICE = "is different from the unwrapped version"

# §C3.3: palm body positions at qpos0 (+-1 mm).
PALMS = {
    "CatchUnderarm": ((1, 1.06, 0.34), (1, 0.29, 0.34)),
    "CatchUnderarmHard": ((1, 1.36, 0.34), (1, -0.01, 0.34)),
    "CatchOverarm": ((1, 1.36, 0.44), (1, -0.01, 0.44)),
    "HandOver": ((1, 0.96, 0.14), (1, 0.54, 0.14)),
}
# §C7: goal box 2, where every reset puts the goal (x, y, z intervals).
GOAL_BOX_2 = {
    "CatchUnderarm": ((0.90, 1.10), (0.85, 1.02), (0.10, 0.40)),
    "CatchUnderarmHard": ((0.97, 1.03), (1.20, 1.27), (0.15, 0.35)),
    "CatchOverarm": ((0.90, 1.10), (1.25, 1.35), (0.40, 0.50)),
    "HandOver": ((0.96, 1.04), (0.60, 0.68), (0.20, 0.26)),
}
GOAL_BOX_1 = {
    "CatchUnderarm": ((0.90, 1.10), (0.33, 0.50), (0.10, 0.40)),
    "CatchOverarm": ((0.90, 1.10), (-0.05, 0.05), (0.40, 0.50)),
}
# §C5: finger/wrist actuators of one hand: (name, ctrlrange, kp, force limit).
HAND_ACTUATORS = [
    ("WRJ1", (-0.489, 0.140), 5, 4.785), ("WRJ0", (-0.698, 0.489), 5, 2.175),
    ("FFJ3", (-0.349, 0.349), 1, 0.9), ("FFJ2", (0, 1.571), 1, 0.9),
    ("FFJ1", (0, 1.571), 1, 0.7245),
    ("MFJ3", (-0.349, 0.349), 1, 0.9), ("MFJ2", (0, 1.571), 1, 0.9),
    ("MFJ1", (0, 1.571), 1, 0.7245),
    ("RFJ3", (-0.349, 0.349), 1, 0.9), ("RFJ2", (0, 1.571), 1, 0.9),
    ("RFJ1", (0, 1.571), 1, 0.7245),
    ("LFJ4", (0, 0.785), 1, 0.9), ("LFJ3", (-0.349, 0.349), 1, 0.9), ("LFJ2", (0, 1.571), 1, 0.9),
    ("LFJ1", (0, 1.571), 1, 0.7245),
    ("THJ4", (-1.047, 1.047), 1, 2.3722), ("THJ3", (0, 1.222), 1, 1.45),
    ("THJ2", (-0.209, 0.209), 1, 0.99), ("THJ1", (-0.524, 0.524), 1, 0.99),
    ("THJ0", (-1.571, 0), 1, 0.81),
]  # fmt: skip
# §C4: base DoF (joint suffix, gain g, bias stiffness k, joint damping).
BASE = [
    ("Translation_x", 100, 500, 400), ("Translation_y", 100, 500, 400),
    ("Translation_z", 40, 500, 400), ("Rotation_x", 500, 700, 100),
    ("Rotation_y", 200, 1000, 100), ("Rotation_z", 200, 1000, 100),
]  # fmt: skip
# §C5: per-hand joint order.
HAND_JOINTS = (
    "WRJ1 WRJ0 FFJ3 FFJ2 FFJ1 FFJ0 MFJ3 MFJ2 MFJ1 MFJ0 RFJ3 RFJ2 RFJ1 RFJ0 "
    "LFJ4 LFJ3 LFJ2 LFJ1 LFJ0 THJ4 THJ3 THJ2 THJ1 THJ0"
).split()


def _dict_env(name: str) -> gym.Env:
    """The goal-conditioned env of the ``lle/`` gymnasium id (TimeLimit(75) included)."""
    return gym.make(f"lle/{name}")


def _object_qpos(env: gym.Env) -> np.ndarray:
    return env.unwrapped.data.joint("object:joint").qpos.copy()


def _hand_joint_names(prefix: str, base: bool = True) -> list[str]:
    names = [f"{prefix}base:{b[0]}" for b in BASE] if base else []
    return names + [f"{prefix}robot0:{j}" for j in HAND_JOINTS]


@pytest.fixture(scope="module", params=["CatchUnderarm", "CatchOverarm", "HandOver"])
def block_env(request):
    env = _dict_env(f"Block{request.param}-v0")
    yield request.param, env
    env.close()


# ---------------------------------------------------------------- registration and API


def test_every_task_is_registered_in_both_places():
    dexgym = [n for n in known_env_names() if get_env_spec(n).family == "dexgym"]
    assert dexgym == TASK_NAMES  # 24 tasks: 3 objects x (3 catch scenes + hand-over) x 2
    for name in TASK_NAMES:
        spec = get_env_spec(name)
        assert spec.default_horizon == N_STEPS
        assert f"lle/{name}" in gym.registry
        assert gym.spec(f"lle/{name}").max_episode_steps == N_STEPS
        assert gym.spec(f"lle/{name}").kwargs["reward_type"] == (
            "sparse" if "Sparse" in name else "dense"
        )


@pytest.mark.parametrize("name", TASK_NAMES)
def test_registry_env_passes_check_env_and_has_documented_dims(name):
    env = make_env(name, seed=0)
    try:
        catch = "HandOver" not in name
        assert env.observation_space == gym.spaces.Box(
            -np.finfo(np.float32).max, np.finfo(np.float32).max,
            shape=(140 if catch else 116,), dtype=np.float32,
        )  # fmt: skip
        assert env.action_space == gym.spaces.Box(-1, 1, (52 if catch else 40,), np.float32)
        assert env.horizon == N_STEPS
        described = describe_env(name)
        assert (described["obs_dim"], described["action_dim"]) == env.observation_space.shape + (
            env.action_space.shape[0],
        )
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env, skip_render_check=True)
        messages = [str(w.message) for w in caught]
        assert [m for m in messages if _WRAPPED_NOTICE not in m] == []
    finally:
        env.close()


@pytest.mark.parametrize("name", ["BlockCatchUnderarm-v0", "PenCatchOverarmSparse-v0",
                                  "EggHandOver-v0"])  # fmt: skip
def test_gymnasium_id_is_the_goal_conditioned_env(name):
    env = _dict_env(name)
    try:
        catch = "HandOver" not in name
        space = env.observation_space
        assert isinstance(space, gym.spaces.Dict)
        assert space["observation"].shape == ((133,) if catch else (109,))
        assert space["achieved_goal"].shape == space["desired_goal"].shape == (7,)
        assert env.action_space.shape == ((52,) if catch else (40,))
        assert env.unwrapped.dt == pytest.approx(0.04)
        assert env.metadata["render_fps"] == 25
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=True)
        assert [str(w.message) for w in caught] == []
        # The registry's flat observation is this dict's observation + desired goal.
        flat_env = make_env(name, seed=9)
        flat, _ = flat_env.reset()
        obs, _ = env.reset(seed=9)
        np.testing.assert_array_equal(flat, np.concatenate([obs["observation"],
                                                            obs["desired_goal"]]))
        action = flat_env.action_space.sample()
        flat, *_ = flat_env.step(action)
        obs, *_ = env.step(action)
        np.testing.assert_array_equal(flat, np.concatenate([obs["observation"],
                                                            obs["desired_goal"]]))
        flat_env.close()
    finally:
        env.close()


def test_module_prefixed_gymnasium_id_imports_the_registry():
    env = gym.make("lle_service.envs:lle/EggCatchOverarm-v0", target_rotation="z")
    assert env.unwrapped.target_rotation == "z"
    env.close()


def test_options_are_validated_and_applied():
    with pytest.raises(pydantic.ValidationError, match="reward_type"):
        make_env("BlockCatchUnderarm-v0", {"reward_type": "sparse"})  # part of the name
    with pytest.raises(pydantic.ValidationError, match="target_rotation"):
        make_env("BlockCatchUnderarm-v0", {"target_rotation": "xy"})
    env = make_env(
        "BlockCatchOverarm-v0",
        {"target_rotation": "ignore", "distance_threshold": 0.05, "dist_multiplier": 10.0},
        horizon=5,
    )
    u = env.unwrapped
    assert (u.target_rotation, u.distance_threshold, u.dist_multiplier) == ("ignore", 0.05, 10.0)
    assert env.horizon == 5
    assert describe_env("BlockCatchOverarm-v0", {"target_rotation": "z"}, horizon=5) == {
        "name": "BlockCatchOverarm-v0", "family": "dexgym", "package": "lle-service",
        "obs_dim": 140, "action_dim": 52,
        "horizon": 5, "description": get_env_spec("BlockCatchOverarm-v0").description,
    }  # fmt: skip
    env.close()


@pytest.mark.parametrize("name", TASK_NAMES)
def test_seeding(name):
    a, b, c = (make_env(name, seed=s) for s in (3, 3, 4))
    try:
        obs_a, obs_b, obs_c = a.reset()[0], b.reset()[0], c.reset()[0]
        np.testing.assert_array_equal(obs_a, obs_b)
        assert not np.array_equal(obs_a, obs_c)
        np.testing.assert_array_equal(obs_a, a.reset(seed=3)[0])
        action = a.action_space.sample()
        np.testing.assert_array_equal(a.step(action)[0], b.step(action)[0])
    finally:
        for env in (a, b, c):
            env.close()


@pytest.mark.parametrize("name", ["BlockCatchUnderarm-v0", "PenCatchOverarmSparse-v0",
                                  "EggHandOver-v0"])  # fmt: skip
def test_episodes_truncate_at_75_and_never_terminate(name):
    for env in (make_env(name, seed=0), _dict_env(name)):
        env.reset(seed=1)
        for t in range(1, N_STEPS + 1):
            _, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert terminated is False
            assert truncated is (t == N_STEPS)
            assert type(reward) is float
            assert set(info) == {"is_success"} and info["is_success"] in (0.0, 1.0)
        env.close()


def test_bad_constructor_arguments_and_wrapping_a_non_goal_env_raise():
    from lle_service.envs.catch.env import CatchEnv
    from lle_service.envs.catch.flatten import FlattenGoalObservation

    with pytest.raises(ValueError, match="target_rotation"):
        gym.make("lle/BlockCatchUnderarm-v0", target_rotation="xy")
    with pytest.raises(ValueError, match="reward_type"):
        CatchEnv("underarm", "block", reward_type="shaped")
    with pytest.raises(ValueError, match="scene"):
        CatchEnv("sideways", "block")
    with pytest.raises(ValueError, match="object"):
        CatchEnv("underarm", "ball")
    with pytest.raises(TypeError, match="Dict space"):
        FlattenGoalObservation(gym.make("Pendulum-v1"))


def test_a_diverged_settling_reset_is_repeated(monkeypatch):
    """§C8.1 step 4: a reset during which MuJoCo reports a divergence is done again."""
    import lle_service.envs.catch.env as catch_module

    env = _dict_env("EggCatchUnderarm-v0").unwrapped
    real_step, calls = mujoco.mj_step, []

    def step_diverging_first(model, data, nstep=1):
        real_step(model, data, nstep=nstep)
        calls.append(nstep)
        if len(calls) == 1:
            data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number += 1

    monkeypatch.setattr(catch_module.mujoco, "mj_step", step_diverging_first)
    obs, _ = env.reset(seed=0)
    assert calls == [200, 200]  # two settling phases: the first one diverged
    assert abs(obs["achieved_goal"][1] - 0.35) < 0.03  # the second one settled on hand B

    def always_diverging(model, data, nstep=1):
        data.warning[mujoco.mjtWarning.mjWARN_BADQVEL].number += 1

    monkeypatch.setattr(catch_module.mujoco, "mj_step", always_diverging)
    with pytest.raises(RuntimeError, match="diverged in 10 consecutive resets"):
        env.reset(seed=0)


def test_step_before_reset_raises():
    env = _dict_env("BlockCatchOverarm-v0").unwrapped
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(52, np.float32))


# ---------------------------------------------------------------- the scene


@pytest.mark.parametrize("scene", ALL_SCENES)
def test_scene_structure_and_palm_positions(scene):
    env = _dict_env(f"Pen{scene}-v0").unwrapped
    model = env.model
    base = scene != "HandOver"
    assert (model.nq, model.nv, model.nu) == ((67, 66, 52) if base else (55, 54, 40))
    assert (model.ntendon, model.npair, model.nsensor) == (88, 38, 58)  # two hands' worth
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    for prefix, expected in zip(("A_", "B_"), PALMS[scene]):
        np.testing.assert_allclose(data.body(f"{prefix}robot0:palm").xpos, expected, atol=1e-3)
        # each hand is gymnasium-robotics' 5.011 kg hand
        mass = model.body_subtreemass[model.body(f"{prefix}robot0:hand mount").id]
        assert mass == pytest.approx(5.011, abs=1e-6)
    # The object on a damped free joint; the goal marker a collision-free mocap body.
    obj = model.joint("object:joint")
    assert obj.type == mujoco.mjtJoint.mjJNT_FREE and model.dof_damping[obj.dofadr[0]] == 0.01
    target = model.body("target")
    assert target.mocapid[0] >= 0 and model.body_jntnum[target.id] == 0
    geom = model.geom("target")
    assert (geom.contype[0], geom.conaffinity[0], geom.group[0]) == (0, 0, 2)
    floor = model.geom("floor")
    assert floor.pos[2] == (-1.0 if base else 0.0)
    assert model.opt.timestep == 0.002 and model.opt.iterations == 20
    assert model.body_mass[model.body("object").id] == pytest.approx(0.0424, abs=1e-4)


def test_object_masses():
    for obj, mass in (("Block", 0.0709), ("Egg", 0.1508), ("Pen", 0.0424)):
        model = _dict_env(f"{obj}CatchOverarm-v0").unwrapped.model
        assert model.body_mass[model.body("object").id] == pytest.approx(mass, abs=1e-4)


def test_actuators_and_action_mapping(block_env):
    scene, env = block_env
    u = env.unwrapped
    model, data = u.model, u.data
    names = [model.actuator(i).name for i in range(model.nu)]
    expected = [f"A_robot0:A_{a[0]}" for a in HAND_ACTUATORS]
    expected += [f"B_robot0:A_{a[0]}" for a in HAND_ACTUATORS]
    if scene != "HandOver":  # §C6.1: base blocks B (40-45) before A (46-51)
        expected += [f"{p}base:A_{b[0]}" for p in ("B_", "A_") for b in BASE]
    assert names == expected
    lo, hi = model.actuator_ctrlrange.T
    for i, (_, (low, high), kp, force) in enumerate(HAND_ACTUATORS * 2):
        assert (lo[i], hi[i]) == pytest.approx((low, high), abs=1e-9)
        assert model.actuator_gainprm[i, 0] == kp and model.actuator_biasprm[i, 1] == -kp
        assert model.actuator_forcerange[i, 1] == pytest.approx(force)
    if scene != "HandOver":
        for i, (_, gain, stiffness, damping) in zip(range(40, 52), BASE * 2):
            assert (lo[i], hi[i]) == (-1.0, 1.0)
            assert model.actuator_gainprm[i, 0] == gain
            assert tuple(model.actuator_biasprm[i, :3]) == (0.0, -stiffness, 0.0)
            assert not model.actuator_forcelimited[i]
            joint = model.actuator_trnid[i, 0]
            assert model.dof_damping[model.jnt_dofadr[joint]] == damping
            assert not model.jnt_limited[joint]  # inactive under MuJoCo 2.0 (§C4)
    env.reset(seed=0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    for action, ctrl in (
        (np.ones(model.nu), hi), (-np.ones(model.nu), lo), (np.zeros(model.nu), centre),
        (np.full(model.nu, 3.0), hi),  # clipped to [-1, 1] first
    ):  # fmt: skip
        env.step(action.astype(np.float32))
        np.testing.assert_allclose(data.ctrl, ctrl, atol=1e-12)
    action = np.random.default_rng(0).uniform(-1, 1, model.nu).astype(np.float32)
    env.step(action)
    np.testing.assert_allclose(data.ctrl, centre + action.astype(np.float64) * half, atol=1e-12)


def test_observation_layout(block_env):
    scene, env = block_env
    u = env.unwrapped
    base = scene != "HandOver"
    obs, _ = env.reset(seed=2)
    for _ in range(3):
        obs, *_ = env.step(env.action_space.sample())  # non-zero velocities everywhere
    data = u.data
    expected = []
    for prefix in ("A_", "B_"):
        joints = [data.joint(n) for n in _hand_joint_names(prefix, base)]
        expected += [j.qpos[0] for j in joints] + [j.qvel[0] for j in joints]
    obj = data.joint("object:joint")
    expected += list(obj.qpos) + list(obj.qvel)
    assert obs["observation"].shape == ((133,) if base else (109,))
    np.testing.assert_array_equal(obs["observation"], np.array(expected, dtype=np.float32))
    np.testing.assert_array_equal(obs["achieved_goal"], obj.qpos.astype(np.float32))
    np.testing.assert_array_equal(obs["desired_goal"], u.goal.astype(np.float32))
    # the goal marker sits at the goal and is not part of the observation
    np.testing.assert_allclose(data.mocap_pos[0], u.goal[:3])
    np.testing.assert_allclose(data.mocap_quat[0], u.goal[3:])
    assert np.all(np.abs(obs["observation"][-13:-6] - obj.qpos) < 1e-6)


# ---------------------------------------------------------------- reward and success


def _reference_reward(achieved, desired, scene, sparse):
    d_pos = np.linalg.norm(achieved[..., :3] - desired[..., :3], axis=-1)
    w = np.clip(np.sum(achieved[..., 3:] * desired[..., 3:], axis=-1), -1, 1)
    d_rot = 2 * np.arccos(w)
    success = ((d_pos < 0.01) & (d_rot < 0.1)).astype(float)
    if sparse:
        return success - 1, success
    if scene == "HandOver":
        return np.exp(-(20 * d_pos + d_rot)), success
    return np.exp(-0.2 * (50 * d_pos + d_rot)), success


def _axis_angle_quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def _rotated(quat, axis, angle):
    """quat * rotation(axis, angle) (Hamilton product, (w, x, y, z))."""
    w1, v1 = quat[0], np.asarray(quat[1:])
    r = _axis_angle_quat(axis, angle)
    w2, v2 = r[0], r[1:]
    return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])


@pytest.mark.parametrize("scene", ["CatchUnderarm", "HandOver"])
@pytest.mark.parametrize("sparse", [False, True])
def test_reward_on_constructed_goals(scene, sparse):
    env = _dict_env(f"Egg{scene}{'Sparse' if sparse else ''}-v0").unwrapped
    goal = np.concatenate([[1.0, 0.9, 0.3], _axis_angle_quat([1, 2, 3], 0.7)])
    q = goal[3:]
    cases = {
        "at the goal": goal,
        "5 mm off": goal + [0.005, 0, 0, 0, 0, 0, 0],
        "2 cm off": goal + [0, 0.02, 0, 0, 0, 0, 0],
        "rotated 0.05 rad": np.concatenate([goal[:3], _rotated(q, [0, 0, 1], 0.05)]),
        "rotated 0.5 rad": np.concatenate([goal[:3], _rotated(q, [1, 0, 0], 0.5)]),
        "negated quaternion": np.concatenate([goal[:3], -q]),  # same pose, d_rot = 2 pi (§C9)
    }  # fmt: skip
    achieved = np.stack(list(cases.values()))
    desired = np.broadcast_to(goal, achieved.shape)
    expected_reward, expected_success = _reference_reward(achieved, desired, scene, sparse)
    np.testing.assert_allclose(env.compute_reward(achieved, desired, {}), expected_reward,
                               rtol=1e-7, atol=1e-7)  # fmt: skip
    np.testing.assert_array_equal(env.compute_success(achieved, desired), expected_success)
    assert list(expected_success) == [1, 1, 0, 1, 0, 0]
    at_goal = env.compute_reward(goal, goal, {})
    assert at_goal == pytest.approx(0.0 if sparse else 1.0, abs=1e-7)
    if not sparse:
        rewards = dict(zip(cases, expected_reward))
        c, m = (1.0, 20) if scene == "HandOver" else (0.2, 50)
        assert rewards["2 cm off"] == pytest.approx(np.exp(-c * m * 0.02))
        assert rewards["negated quaternion"] == pytest.approx(np.exp(-c * 2 * np.pi))


def test_ignore_rotation_makes_the_rotation_distance_zero():
    env = make_env("BlockCatchUnderarm-v0", {"target_rotation": "ignore"}, seed=0).unwrapped
    env.reset(seed=0)
    np.testing.assert_array_equal(env.goal[3:], [0.5, 0.5, 0.5, 0.5])
    achieved = np.concatenate([env.goal[:3], [0.0, 1.0, 0.0, 0.0]])  # any orientation
    assert env.compute_reward(achieved, env.goal, {}) == pytest.approx(1.0)
    assert env.compute_success(achieved, env.goal) == 1.0


def test_step_reports_success_and_the_formula_reward_with_the_object_at_the_goal():
    """Teleport the resting object to a goal in free air: after one step (0.04 s of free fall,
    7.8 mm) the step's reward is the formula's and the task reports success."""
    for name, scene, sparse in (("BlockCatchOverarm-v0", "CatchOverarm", False),
                                ("BlockCatchOverarmSparse-v0", "CatchOverarm", True)):  # fmt: skip
        env = _dict_env(name)
        u = env.unwrapped
        env.reset(seed=0)
        u.goal = np.concatenate([[1.0, 0.7, 1.0], _axis_angle_quat([0, 1, 1], 1.0)])
        joint = u.data.joint("object:joint")
        joint.qpos[:] = u.goal
        joint.qvel[:] = 0.0
        mujoco.mj_forward(u.model, u.data)
        obs, reward, terminated, truncated, info = env.step(np.zeros(52, np.float32))
        achieved = joint.qpos.copy()
        assert 0.007 < np.linalg.norm(achieved[:3] - u.goal[:3]) < 0.0085
        expected, success = _reference_reward(achieved, u.goal, scene, sparse)
        assert reward == pytest.approx(float(expected), rel=1e-9)
        assert info["is_success"] == 1.0 == success
        assert reward == pytest.approx(0.0 if sparse else np.exp(-10 * 0.0078), abs=1e-2)
        # compute_reward on the observed (float32) goals gives the step's reward
        assert u.compute_reward(obs["achieved_goal"], obs["desired_goal"], info) == (
            pytest.approx(reward, abs=2e-3)
        )
        env.close()


# ---------------------------------------------------------------- goals


@pytest.mark.parametrize("scene", ALL_SCENES)
def test_goals_lie_in_the_spec_box_next_to_the_other_hand(scene):
    env = _dict_env(f"Block{scene}-v0").unwrapped
    box = np.array(GOAL_BOX_2[scene])
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        goal = obs["desired_goal"].astype(np.float64)
        assert np.all(goal[:3] >= box[:, 0]) and np.all(goal[:3] <= box[:, 1]), goal
        assert np.linalg.norm(goal[3:]) == pytest.approx(1.0, abs=1e-6)
        assert goal[3] >= 0  # the sampled angle is in [-pi, pi]
    goals = np.stack([env.sample_goal() for _ in range(300)])
    assert np.all(goals[:, :3] >= box[:, 0]) and np.all(goals[:, :3] <= box[:, 1])
    # the box is covered, not a corner of it (uniform per axis)
    spans = goals[:, :3].max(axis=0) - goals[:, :3].min(axis=0)
    assert np.all(spans > 0.8 * (box[:, 1] - box[:, 0]))
    assert goals[:, 3:].std(axis=0).min() > 0.1  # random 'xyz' orientations


@pytest.mark.parametrize("scene", ["CatchUnderarm", "CatchOverarm"])
def test_goal_goes_in_the_box_farther_from_the_object(scene):
    env = _dict_env(f"Egg{scene}-v0").unwrapped
    env.reset(seed=0)
    joint = env.data.joint("object:joint")
    box_1, box_2 = np.array(GOAL_BOX_1[scene]), np.array(GOAL_BOX_2[scene])
    joint.qpos[:3] = box_2.mean(axis=1)  # the object next to hand A: the goal goes to box 1
    goal = env.sample_goal()
    assert np.all(goal[:3] >= box_1[:, 0]) and np.all(goal[:3] <= box_1[:, 1])
    joint.qpos[:3] = (box_1.mean(axis=1) + box_2.mean(axis=1)) / 2  # a tie: box 2
    goal = env.sample_goal()
    assert np.all(goal[:3] >= box_2[:, 0]) and np.all(goal[:3] <= box_2[:, 1])


def test_z_target_rotation_turns_about_world_z_only():
    env = make_env("PenCatchUnderarm-v0", {"target_rotation": "z"}, seed=0).unwrapped
    env.reset(seed=0)
    quats = np.stack([env.sample_goal()[3:] for _ in range(50)])
    np.testing.assert_allclose(quats[:, 1:3], 0.0, atol=1e-12)
    assert quats[:, 3].std() > 0.1


# ---------------------------------------------------------------- resets and dynamics


@pytest.mark.parametrize("obj", OBJECTS)
@pytest.mark.parametrize("scene", ["CatchUnderarm", "CatchUnderarmHard"])
def test_underarm_reset_settles_on_hand_b_and_zero_action_keeps_it_there(scene, obj):
    env = _dict_env(f"{obj}{scene}-v0")
    y0 = 0.35 if scene == "CatchUnderarm" else 0.05  # §C8.1
    for seed in (0, 1):
        env.reset(seed=seed)
        u = env.unwrapped
        pos = _object_qpos(env)[:3]
        assert abs(pos[0] - 1.0) < 0.03 and abs(pos[1] - y0) < 0.03, pos
        assert 0.30 < pos[2] < 0.345, pos
        assert u.data.time == pytest.approx(0.4)  # 10 settle steps x 20 x 2 ms
        for prefix in ("A_", "B_"):  # the hands sag under gravity (§C4)
            assert u.data.joint(f"{prefix}base:Translation_y").qpos[0] == pytest.approx(0.038,
                                                                                       abs=3e-3)
            assert u.data.joint(f"{prefix}base:Rotation_x").qpos[0] == pytest.approx(-0.020,
                                                                                    abs=3e-3)
        zero = np.zeros(52, np.float32)
        for _ in range(N_STEPS):
            env.step(zero)
        pos = _object_qpos(env)[:3]
        assert abs(pos[1] - y0) < 0.05 and 0.2 < pos[2] < 0.3, pos  # still in hand B, sunk
    env.close()


def test_underarm_start_rotation_is_random_for_block_and_egg_but_not_for_the_pen():
    """§C8.1: only block and egg get a random start rotation, so only their settled states
    depend on the reset seed (the physics itself is deterministic)."""
    for obj, randomised in (("Block", True), ("Egg", True), ("Pen", False)):
        env = _dict_env(f"{obj}CatchUnderarm-v0")
        first = env.reset(seed=0)[0]["observation"]
        second = env.reset(seed=1)[0]["observation"]
        assert (not np.array_equal(first, second)) is randomised, obj
        env.close()


@pytest.mark.parametrize("obj", OBJECTS)
def test_overarm_reset_is_the_fixed_state_and_zero_action_drops_the_object(obj):
    env = _dict_env(f"{obj}CatchOverarm-v0")
    env.reset(seed=0)
    u = env.unwrapped
    qpos = _object_qpos(env)
    np.testing.assert_allclose(qpos[:3], (1.0, -0.2, 0.40267))
    expected_quat = (0.5, 0.5, 0.5, 0.5) if obj == "Pen" else (1.0, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(qpos[3:], expected_quat)
    assert np.all(u.data.qvel == 0.0) and u.data.time == 0.0  # no settling
    hand_b = {"base:Translation_z": -0.0983158, "base:Rotation_x": -0.438026,
              "robot0:WRJ0": -0.688919, "robot0:THJ0": -1.41563, "robot0:LFJ1": 1.32187}
    for joint, value in hand_b.items():
        assert u.data.joint(f"B_{joint}").qpos[0] == pytest.approx(value)
    assert u.data.joint("A_base:Translation_z").qpos[0] == pytest.approx(-0.0983158)
    assert u.data.joint("A_robot0:FFJ0").qpos[0] == pytest.approx(0.0203301)
    np.testing.assert_allclose(u.data.body("B_robot0:palm").xpos, (1.004, -0.132, 0.310),
                               atol=2e-3)  # fmt: skip
    zero = np.zeros(52, np.float32)
    heights = []
    for _ in range(N_STEPS):
        env.step(zero)
        heights.append(_object_qpos(env)[2])
    assert heights[-1] < -0.9  # on the floor at z = -1 (§C8.2)
    # identical resets: the overarm start is not randomised
    obs_a, _ = env.reset(seed=1)
    obs_b, _ = env.reset(seed=2)
    np.testing.assert_array_equal(obs_a["observation"], obs_b["observation"])
    assert not np.array_equal(obs_a["desired_goal"], obs_b["desired_goal"])
    env.close()


def test_handover_settles_on_hand_a():
    env = _dict_env("BlockHandOver-v0")
    env.reset(seed=0)
    np.testing.assert_allclose(_object_qpos(env)[:3], (1.01, 0.87, 0.167), atol=0.02)
    env.close()


# ---------------------------------------------------------------- Ray


@pytest.mark.integration
def test_catch_env_steps_inside_a_ray_env_runner_process(ray_local):
    from ray.rllib.algorithms.sac import SACConfig
    from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner
    from ray.tune.registry import register_env

    from lle_service.builder import RLLIB_ENV_NAME, rllib_env_creator

    register_env(RLLIB_ENV_NAME, rllib_env_creator)
    config = SACConfig().environment(
        env=RLLIB_ENV_NAME,
        env_config={"name": "PenCatchUnderarmHard-v0", "options": {}, "horizon": 6},
    )
    runner = ray_local.remote(num_cpus=1)(SingleAgentEnvRunner).remote(config=config)
    try:
        episodes = ray_local.get(runner.sample.remote(num_timesteps=15, random_actions=True))
        pid = ray_local.get(runner.apply.remote(lambda r: os.getpid()))
    finally:
        ray_local.kill(runner)
    assert pid != os.getpid()
    assert sum(len(e) for e in episodes) == 15
    done = [e for e in episodes if e.is_done]
    assert len(done) == 2 and all(e.is_truncated and not e.is_terminated for e in done)
    assert done[0].get_observations().shape == (7, 140)
    assert done[0].get_infos(-1)["is_success"] in (0.0, 1.0)
