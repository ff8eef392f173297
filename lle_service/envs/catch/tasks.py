"""The catch and hand-over tasks as data: every number of the catch task specification in
``docs/environments.md``.

Nothing here runs MuJoCo. The scene builder (:mod:`.scene`) turns a :class:`SceneLayout` and an
:class:`ObjectKind` into a model, and the env (:mod:`.env`) reads the reset, goal and reward
parameters from the same two objects. Keeping the numbers in one table-like module lets a reader
check them against the specification line by line (the section numbers below, §C1 to §C11,
are its subsections).

Roles (§C3.2): **hand A** (attach prefix ``A_``) is the catcher, **hand B** (prefix ``B_``)
the thrower. In catch tasks the object starts on hand B and the goal lies at hand A; in hand-over
the object starts on hand A and the goal lies at hand B. Goal box 1 is the box next to the
object's start, box 2 the one at the other hand (§C7).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]
#: An axis-aligned box: (x_lo, x_hi), (y_lo, y_hi), (z_lo, z_hi).
Box3 = tuple[tuple[float, float], tuple[float, float], tuple[float, float]]

#: Episode length of every task (§C1); the gymnasium ids' TimeLimit and the registry default.
MAX_EPISODE_STEPS = 75
#: Physics timestep and substeps per env step (§C2): dt = 0.04 s, 25 Hz control.
TIMESTEP = 0.002
N_SUBSTEPS = 20
#: Solver iterations (§C2; MuJoCo 3's default is 100, the original scenes set 20).
SOLVER_ITERATIONS = 20
#: Zero-action env steps of the §C8.1 settling phase (10 x 20 substeps = 0.4 s).
SETTLE_STEPS = 10

#: The 24 joints of one gymnasium-robotics Shadow Hand in body (= qpos = observation) order (§C5).
HAND_JOINTS: tuple[str, ...] = (
    "WRJ1", "WRJ0",
    "FFJ3", "FFJ2", "FFJ1", "FFJ0",
    "MFJ3", "MFJ2", "MFJ1", "MFJ0",
    "RFJ3", "RFJ2", "RFJ1", "RFJ0",
    "LFJ4", "LFJ3", "LFJ2", "LFJ1", "LFJ0",
    "THJ4", "THJ3", "THJ2", "THJ1", "THJ0",
)  # fmt: skip


@dataclass(frozen=True)
class BaseDof:
    """One of the six "arm" joints added to each mount body, and its actuator (§C4).

    Attributes:
        name: suffix of the joint (``Translation_x`` ...); the scene names it
            ``{prefix}base:{name}`` and its actuator ``{prefix}base:A_{name}``.
        slide: True for a slide joint, False for a hinge.
        axis: the joint axis in the mount's local frame.
        damping: joint damping, the only velocity feedback of the base (no actuator velocity term).
        gain: actuator gain g in F = g*u - k*q.
        stiffness: actuator bias stiffness k.
    """

    name: str
    slide: bool
    axis: Vec3
    damping: float
    gain: float
    stiffness: float


#: The base joints in the order they are added to each mount (their qpos order, §C4).
BASE_DOFS: tuple[BaseDof, ...] = (
    BaseDof("Translation_x", True, (1.0, 0.0, 0.0), 400.0, 100.0, 500.0),
    BaseDof("Translation_y", True, (0.0, 1.0, 0.0), 400.0, 100.0, 500.0),
    BaseDof("Translation_z", True, (0.0, 0.0, 1.0), 400.0, 40.0, 500.0),
    BaseDof("Rotation_x", False, (1.0, 0.0, 0.0), 100.0, 500.0, 700.0),
    BaseDof("Rotation_y", False, (0.0, 1.0, 0.0), 100.0, 200.0, 1000.0),
    BaseDof("Rotation_z", False, (0.0, 0.0, 1.0), 100.0, 200.0, 1000.0),
)
#: The base joints' declared range (m or rad). Declared but *not* enforced (``limited=false``):
#: MuJoCo 2.0 ignored it (``limited`` defaulted to false), MuJoCo 3 would enforce it (§C4, §C11).
BASE_RANGE = (-1.0, 1.0)


@dataclass(frozen=True)
class MountPose:
    """World pose of a ``robot0:hand mount`` body (§C3.3).

    ``euler`` is MuJoCo's default ``xyz`` sequence in radians, with the original's rounded
    constants (1.5708, 3.14159, and 3.14 for overarm hand B), so the compiled quaternions equal
    the original's.
    """

    pos: Vec3
    euler: Vec3


_PALM_UP_A: Vec3 = (1.5708, 0.0, 3.14159)  # underarm hand A = gymnasium-robotics' default mount
_PALM_UP_B: Vec3 = (1.5708, 3.14159, 3.14159)  # the same, turned to face hand A


@dataclass(frozen=True)
class SceneLayout:
    """One of the four two-hand scenes.

    Attributes:
        name: ``underarm``, ``underarm_hard``, ``overarm`` or ``handover``.
        mount_a, mount_b: the mount poses of hands A and B (§C3.3).
        base_dof: whether each mount carries the six base joints and actuators (§C4): 52
            actions, 133 observations; without (hand-over): 40 and 109.
        floor_z: height of the invisible floor plane (§C2).
        object_pos: the object's position in the scene file, used by the settling reset (§C8.1).
        goal_box_1, goal_box_2: the goal sampling boxes (§C7); the goal goes in the one whose
            centre is farther from the object.
        settle: True for the §C8.1 reset (zero joints, random object rotation, 0.4 s of
            zero-action settling); False for the fixed overarm state of §C8.2.
        reward_scale: the factor c in the dense reward exp(-c * (m * d_pos + d_rot)) (§C9).
        dist_multiplier: the default m of that reward (§C1).
    """

    name: str
    mount_a: MountPose
    mount_b: MountPose
    base_dof: bool
    floor_z: float
    object_pos: Vec3
    goal_box_1: Box3
    goal_box_2: Box3
    settle: bool
    reward_scale: float
    dist_multiplier: float


SCENES: dict[str, SceneLayout] = {
    s.name: s
    for s in (
        SceneLayout(
            name="underarm",
            mount_a=MountPose((1.0, 1.35, 0.35), _PALM_UP_A),
            mount_b=MountPose((1.0, 0.0, 0.35), _PALM_UP_B),
            base_dof=True,
            floor_z=-1.0,
            object_pos=(1.0, 0.35, 0.40),
            goal_box_1=((0.90, 1.10), (0.33, 0.50), (0.10, 0.40)),
            goal_box_2=((0.90, 1.10), (0.85, 1.02), (0.10, 0.40)),
            settle=True,
            reward_scale=0.2,
            dist_multiplier=50.0,
        ),
        SceneLayout(
            name="underarm_hard",
            mount_a=MountPose((1.0, 1.65, 0.35), _PALM_UP_A),
            mount_b=MountPose((1.0, -0.30, 0.35), _PALM_UP_B),
            base_dof=True,
            floor_z=-1.0,
            object_pos=(1.0, 0.05, 0.40),
            goal_box_1=((0.97, 1.03), (0.08, 0.15), (0.15, 0.35)),
            goal_box_2=((0.97, 1.03), (1.20, 1.27), (0.15, 0.35)),
            settle=True,
            reward_scale=0.2,
            dist_multiplier=50.0,
        ),
        SceneLayout(
            name="overarm",
            mount_a=MountPose((1.0, 1.35, 0.15), (0.0, 0.0, 0.0)),
            mount_b=MountPose((1.0, 0.0, 0.15), (0.0, 0.0, 3.14)),
            base_dof=True,
            floor_z=-1.0,
            # The file's (1, 1.30, 0.45) is never used: every reset writes the §C8.2 state.
            object_pos=(1.0, -0.2, 0.40267),
            goal_box_1=((0.90, 1.10), (-0.05, 0.05), (0.40, 0.50)),
            goal_box_2=((0.90, 1.10), (1.25, 1.35), (0.40, 0.50)),
            settle=False,
            reward_scale=0.2,
            dist_multiplier=50.0,
        ),
        SceneLayout(
            name="handover",
            mount_a=MountPose((1.0, 1.25, 0.15), _PALM_UP_A),
            mount_b=MountPose((1.0, 0.25, 0.15), _PALM_UP_B),
            base_dof=False,
            floor_z=0.0,
            object_pos=(1.0, 0.87, 0.20),
            goal_box_1=((0.96, 1.04), (0.81, 0.89), (0.20, 0.26)),
            goal_box_2=((0.96, 1.04), (0.60, 0.68), (0.20, 0.26)),
            settle=True,
            reward_scale=1.0,
            dist_multiplier=20.0,
        ),
    )
}


def _euler_xyz_quat(rx: float, ry: float, rz: float) -> Quat:
    """Quaternion of MuJoCo's intrinsic ``xyz`` Euler sequence (q = qx * qy * qz)."""
    cx, sx = math.cos(rx / 2), math.sin(rx / 2)
    cy, sy = math.cos(ry / 2), math.sin(ry / 2)
    cz, sz = math.cos(rz / 2), math.sin(rz / 2)
    return (
        cx * cy * cz - sx * sy * sz,
        sx * cy * cz + cx * sy * sz,
        cx * sy * cz - sx * cy * sz,
        cx * cy * sz + sx * sy * cz,
    )


@dataclass(frozen=True)
class ObjectKind:
    """The manipulated object (§C2.1); the goal marker has the same shape.

    Attributes:
        name: ``block``, ``egg`` or ``pen``.
        geom_type: MuJoCo geom type name (``box``, ``ellipsoid``, ``capsule``).
        size: the geom's size parameters (half-extents / semi-axes / radius and half-length).
        density: kg/m^3 (the masses follow: block 0.0709 kg, egg 0.1508 kg, pen 0.0424 kg).
        quat: orientation in the scene files, the start orientation of the settling reset.
        randomise_rotation: whether the settling reset applies a random rotation offset (§C8.1:
            block and egg yes, pen no).
        overarm_quat: the object's orientation in the fixed overarm start state (§C8.2). The
            original stores the pen's as an unnormalised (1, 1, 1, 1); we store the unit
            quaternion it denotes (see docs/environments.md).
    """

    name: str
    geom_type: str
    size: tuple[float, ...]
    density: float
    quat: Quat
    randomise_rotation: bool
    overarm_quat: Quat


OBJECTS: dict[str, ObjectKind] = {
    o.name: o
    for o in (
        ObjectKind("block", "box", (0.025, 0.025, 0.025), 567.0, (1.0, 0.0, 0.0, 0.0), True,
                   (1.0, 0.0, 0.0, 0.0)),
        ObjectKind("egg", "ellipsoid", (0.03, 0.03, 0.04), 1000.0, (1.0, 0.0, 0.0, 0.0), True,
                   (1.0, 0.0, 0.0, 0.0)),
        ObjectKind("pen", "capsule", (0.008, 0.1), 1000.0, _euler_xyz_quat(-1.0, 1.0, 0.0), False,
                   (0.5, 0.5, 0.5, 0.5)),
    )
}  # fmt: skip

#: The fixed overarm start state (§C8.2), per hand, in observation order: the six base joints
#: (Tx, Ty, Tz, Rx, Ry, Rz), then :data:`HAND_JOINTS`. Hand A is open and upright; hand B is
#: tipped back 0.438 rad with its fingers curled round the object. Both sag 0.098 m.
OVERARM_QPOS: dict[str, tuple[float, ...]] = {
    "A_": (
        -1.7e-16, 1.3e-13, -0.0983158, 0.00671436, 8.81e-05, -6.2e-07,
        0.00953895, 0.00197672,
        0.000177327, 0.00967983, 0.00965064, 0.0203301,
        0.000178503, 0.0096801, 0.00965076, 0.0203529,
        0.000178503, 0.00968019, 0.00965077, 0.0203259,
        0.00969491, 0.000176805, 0.00967987, 0.00965127, 0.021756,
        -0.000176283, 0.00969183, 0.000157871, 0.00720181, -0.00959593,
    ),
    "B_": (
        1.5e-12, 2.1e-12, -0.0983158, -0.438026, 6.86e-06, 3.17e-06,
        -0.111061, -0.688919,
        -0.00154806, 0.0115532, 0.746703, 0.994549,
        -0.0971119, 0.201292, 0.777997, 0.885088,
        -0.0269409, 0.0686252, 0.903907, 1.11351,
        0.00921815, -0.00116265, 0.00948305, 1.32187, 1.56106,
        -0.322045, 0.199435, 0.0400855, -0.51436, -1.41563,
    ),
}  # fmt: skip


@dataclass(frozen=True)
class TaskId:
    """One registered task: a scene, an object and a reward type.

    ``name`` is the original's registered id (exact spelling, §C1), e.g. ``BlockCatchOverarm-v0``,
    ``PenCatchUnderarmHardSparse-v0``, ``EggHandOver-v0``.
    """

    name: str
    scene: str
    object_kind: str
    reward_type: str


_SCENE_ID_PART = {
    "underarm": "CatchUnderarm",
    "underarm_hard": "CatchUnderarmHard",
    "overarm": "CatchOverarm",
    "handover": "HandOver",
}

#: Every task the package provides, in listing order.
TASKS: tuple[TaskId, ...] = tuple(
    TaskId(
        f"{obj.capitalize()}{_SCENE_ID_PART[scene]}{'Sparse' if reward == 'sparse' else ''}-v0",
        scene,
        obj,
        reward,
    )
    for scene in ("underarm", "underarm_hard", "overarm", "handover")
    for obj in ("block", "egg", "pen")
    for reward in ("dense", "sparse")
)
