"""Build a two-hand catch scene with ``mujoco.MjSpec`` from gymnasium-robotics' Shadow Hand.

The hand is gymnasium-robotics' model, unchanged (§C3.1): each hand is the
``robot0:hand mount`` subtree of a freshly loaded ``hand/manipulate_block.xml`` (which includes
``shared.xml``, ``shared_asset.xml`` and ``robot.xml``), attached under a prefix (``A_``, ``B_``)
so that its 24 joints, 20 actuators, 44 tendons, 19 contact pairs and 29 sensors come along,
renamed. On top of that the builder adds only what the catch task specification
(``docs/environments.md``, §C1 to §C11) tabulates: the mount poses, the six base joints and
actuators per mount, the floor, the object and the goal marker. The original scene files are
not used (they are unlicensed); every number comes from :mod:`.tasks`.

Model layout (scenes with base DoF): qpos = hand A (6 base + 24), hand B (6 + 24), object free
joint (7): nq = 67, nv = 66. Actuators: hand A's 20, hand B's 20, hand B's 6 base, hand A's 6
base (nu = 52), which is exactly the original action order (§C6.1). Hand-over has no base DoF:
nq = 55, nu = 40. The goal marker ``target`` is a mocap body with collisions off, so it has no
qpos, never touches anything and never falls (the original's free-falling target only made sense
with a render callback).
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import mujoco

from .tasks import BASE_DOFS, BASE_RANGE, SOLVER_ITERATIONS, TIMESTEP, ObjectKind, SceneLayout

#: Attach prefixes of hands A and B; every name of a hand starts with its prefix.
HAND_PREFIXES = ("A_", "B_")
_HAND_FILE = "manipulate_block.xml"
_MOUNT = "robot0:hand mount"
_GEOM_TYPES = {
    "box": mujoco.mjtGeom.mjGEOM_BOX,
    "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID,
    "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
}
_OBJECT_RGBA = (0.46, 0.81, 0.88, 1.0)
_TARGET_RGBA = (0.46, 0.81, 0.88, 0.5)


def base_joint_name(prefix: str, dof: str) -> str:
    """Name of a base joint in the scene, e.g. ``A_base:Translation_x``."""
    return f"{prefix}base:{dof}"


def base_actuator_name(prefix: str, dof: str) -> str:
    """Name of a base actuator in the scene, e.g. ``B_base:A_Rotation_z``."""
    return f"{prefix}base:A_{dof}"


def hand_assets_dir() -> Path:
    """gymnasium-robotics' ``envs/assets/hand`` directory.

    Found without importing ``gymnasium_robotics``: its ``__init__`` registers all its envs and
    prints a deprecation notice on stderr, neither of which we want in our processes.
    """
    found = importlib.util.find_spec("gymnasium_robotics")
    if found is None or not found.submodule_search_locations:
        raise ImportError("gymnasium-robotics is required for the catch tasks")
    path = Path(next(iter(found.submodule_search_locations))) / "envs" / "assets" / "hand"
    if not (path / _HAND_FILE).is_file():
        raise FileNotFoundError(f"gymnasium-robotics' Shadow Hand model not found at {path}")
    return path


def _load_hand() -> mujoco.MjSpec:
    """A fresh spec of one hand: the manipulate-block scene minus its object, target and floor.

    A fresh one per hand, because attaching the same child body twice fails ("incompatible id
    in body array").
    """
    child = mujoco.MjSpec.from_file(str(hand_assets_dir() / _HAND_FILE))
    for body in ("object", "target", "floor0"):
        child.delete(child.body(body))
    child.delete(child.geom("floor0"))
    return child


def _add_base_joints(mount: mujoco.MjsBody, prefix: str) -> None:
    """The six base joints of §C4 on ``mount``, anchored at its origin, along its local axes.

    They take MuJoCo's built-in defaults (no armature, no friction loss), not the hand's asset
    class, and are declared unlimited: MuJoCo 2.0 ignored the original's +-1 range (``limited``
    defaulted to false), while MuJoCo 3's autolimits would enforce it.
    """
    for dof in BASE_DOFS:
        mount.add_joint(
            name=base_joint_name(prefix, dof.name),
            type=mujoco.mjtJoint.mjJNT_SLIDE if dof.slide else mujoco.mjtJoint.mjJNT_HINGE,
            axis=list(dof.axis),
            pos=[0.0, 0.0, 0.0],
            range=list(BASE_RANGE),
            limited=mujoco.mjtLimited.mjLIMITED_FALSE,
            damping=dof.damping,
            armature=0.0,
            frictionloss=0.0,
        )


def _add_base_actuators(spec: mujoco.MjSpec, prefix: str) -> None:
    """The six "general" base actuators of §C4: F = g*u - k*q, ctrl in [-1, 1], no force limit."""
    for dof in BASE_DOFS:
        spec.add_actuator(
            name=base_actuator_name(prefix, dof.name),
            target=base_joint_name(prefix, dof.name),
            trntype=mujoco.mjtTrn.mjTRN_JOINT,
            gear=[1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            gaintype=mujoco.mjtGain.mjGAIN_FIXED,
            gainprm=[dof.gain] + [0.0] * 9,
            biastype=mujoco.mjtBias.mjBIAS_AFFINE,
            biasprm=[0.0, -dof.stiffness, 0.0] + [0.0] * 7,
            ctrlrange=[-1.0, 1.0],
            ctrllimited=mujoco.mjtLimited.mjLIMITED_TRUE,
            forcelimited=mujoco.mjtLimited.mjLIMITED_FALSE,
        )


def _add_object(spec: mujoco.MjSpec, layout: SceneLayout, obj: ObjectKind) -> None:
    """The object on its damped free joint (collides with hands and floor), and the goal marker.

    The marker is a mocap body of the same shape with contype = conaffinity = 0 in geom group 2:
    the env moves it to the goal on every reset; it has no state, no contacts and is not observed.
    """
    body = spec.worldbody.add_body(name="object", pos=list(layout.object_pos), quat=list(obj.quat))
    body.add_joint(name="object:joint", type=mujoco.mjtJoint.mjJNT_FREE, damping=0.01)
    body.add_geom(
        name="object",
        type=_GEOM_TYPES[obj.geom_type],
        size=list(obj.size) + [0.0] * (3 - len(obj.size)),
        density=obj.density,
        condim=4,
        rgba=list(_OBJECT_RGBA),
    )
    target = spec.worldbody.add_body(
        name="target", pos=list(layout.object_pos), quat=list(obj.quat), mocap=True
    )
    target.add_geom(
        name="target",
        type=_GEOM_TYPES[obj.geom_type],
        size=list(obj.size) + [0.0] * (3 - len(obj.size)),
        contype=0,
        conaffinity=0,
        group=2,
        rgba=list(_TARGET_RGBA),
    )


def build_scene_spec(layout: SceneLayout, obj: ObjectKind) -> mujoco.MjSpec:
    """The uncompiled scene (see the module docstring for its layout)."""
    spec = mujoco.MjSpec()
    spec.modelname = f"lle_catch_{layout.name}_{obj.name}"
    # Euler angles below are radians; the attached hand's own are too.
    spec.compiler.degree = False
    # The parent inherits neither the child's <option> nor its <size>. Newton, pyramidal cone,
    # Euler integrator (implicit joint damping left on), warm start and gravity (0, 0, -9.81)
    # are MuJoCo's defaults, as in the original.
    spec.option.timestep = TIMESTEP
    spec.option.iterations = SOLVER_ITERATIONS
    # The floor: an invisible infinite plane centred at (1, 1); a dropped object stays there.
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[1.0, 1.0, layout.floor_z],
        size=[0.0, 0.0, 1.0],
        condim=3,
        rgba=[0.2, 0.2, 0.2, 0.0],
    )
    spec.worldbody.add_light(
        name="light0", pos=[0.0, 1.0, 4.0], dir=[0.0, 0.0, -1.0], castshadow=False,
        diffuse=[0.8, 0.8, 0.8], ambient=[0.2, 0.2, 0.2], specular=[0.3, 0.3, 0.3],
        type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL,
    )  # fmt: skip
    # Hand A first, so that its joints, and then hand B's, lead qpos and the observation.
    for prefix, pose in zip(HAND_PREFIXES, (layout.mount_a, layout.mount_b)):
        mount = spec.worldbody.add_frame().attach_body(_load_hand().body(_MOUNT), prefix, "")
        # The attached mount keeps robot.xml's own pose unless replaced (its euler alternative
        # would override a plain quat, so set the euler itself).
        mount.pos = list(pose.pos)
        mount.alt.type = mujoco.mjtOrientation.mjORIENTATION_EULER
        mount.alt.euler = list(pose.euler)
        if layout.base_dof:
            _add_base_joints(mount, prefix)
    if layout.base_dof:
        # Base actuators B before A: the original's action order (§C6.1).
        for prefix in reversed(HAND_PREFIXES):
            _add_base_actuators(spec, prefix)
    _add_object(spec, layout, obj)
    return spec


def build_scene(layout: SceneLayout, obj: ObjectKind) -> mujoco.MjModel:
    """Compile the scene for ``layout`` and ``obj`` (~0.2 s: the hand meshes are loaded twice)."""
    return build_scene_spec(layout, obj).compile()
