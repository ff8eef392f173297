"""Measure robosuite's tasks, robots and controllers, and write the table the registry declares
its robosuite dims from (``lle_service/envs/robosuite_dims.json``).

    python benchmarks/robosuite_dims.py [--check]

Run it after changing the robosuite pin (or ``RobosuiteGymEnv``'s settings); ``--check``
measures and compares with the committed table instead of writing it (exit 1 on a
difference). It builds every task robosuite ships with its default robot(s) and with the
other arm layout, every robot on Lift, and every composite and arm controller on Panda Lift,
each through ``RobosuiteGymEnv`` (the settings training uses), stepping each build once;
about 60 builds, 2-4 minutes on 2 cores.

What it records, and how the registry composes dims from it (``robosuite_envs.declared_dims``):

* ``robots``: per robot robosuite can instantiate (``robosuite.robots.ROBOT_CLASS_MAPPING``),
  its arm layout (``single`` / ``bimanual``), its ``robot<i>_proprio-state`` size and its
  action size under the ``BASIC`` controller;
* ``tasks``: per task, whether it is a two-arm task; the size of its ``object-state`` per arm
  layout of the robots it is given (``single`` / ``bimanual`` for a one-robot task,
  ``single+single`` / ``bimanual`` for a two-arm task: the gripper-to-object entries depend on
  how many grippers there are); the (obs, action) dims ``measured`` with its default robot(s)
  and with one bimanual robot; and whether those equal ``object-state`` + the robots'
  proprio-states and actions (``composes``: false for a task that fixes the grippers, Wipe and
  TwoArmPegInHole, whose other robots are then measured by building);
* ``controllers`` / ``arm_controllers``: the composite controllers that load and step with
  Panda (robosuite's own list, ``ALL_COMPOSITE_CONTROLLERS``, minus those without a config
  file), and the arm part controllers (``ALL_PART_CONTROLLERS``) that do inside ``BASIC``:
  both are values of the ``controller`` option.

With the default ``obs_keys`` and the ``BASIC`` controller the flat observation is
``object-state`` + every robot's proprio-state, and the action is the robots' actions
concatenated; other settings are measured by building the env.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from lle_service.envs.robosuite_envs import (  # noqa: E402
    DIMS_TABLE_PATH,
    TWO_ARM_TASKS,
    RobosuiteGymEnv,
    RobosuiteOptions,
    TwoArmRobosuiteOptions,
    default_obs_keys,
    import_robosuite,
)

#: The bimanual robot used to measure the other arm layout of each task.
BIMANUAL_PROBE = "Baxter"


def _single(**fields) -> RobosuiteOptions:
    # model_construct: the names are being measured, so the table's lists cannot check them.
    return RobosuiteOptions.model_construct(**fields)


def _two_arm(robots: list[str]) -> TwoArmRobosuiteOptions:
    return TwoArmRobosuiteOptions.model_construct(
        robots=robots, obs_keys=default_obs_keys(len(robots)),
        env_configuration="single-robot" if len(robots) == 1 else "opposed")


def _measure(task: str, options) -> dict:
    env = RobosuiteGymEnv(task, options, horizon=5, seed=0)
    try:
        env.reset(seed=0)
        env.step(env.action_space.sample())
        obs = env.raw_env._get_observations(force_update=True)
        return {
            "obs": int(env.observation_space.shape[0]),
            "action": int(env.action_space.shape[0]),
            "object_state": int(obs["object-state"].size),
            "proprio": [int(obs[k].size) for k in sorted(obs) if k.endswith("_proprio-state")],
            "arms": [r.robot_model.arm_type for r in env.raw_env.robots],
        }
    finally:
        env.close()


def measure() -> dict:
    suite = import_robosuite()
    from robosuite.controllers import ALL_COMPOSITE_CONTROLLERS, ALL_PART_CONTROLLERS
    from robosuite.environments.manipulation.two_arm_env import TwoArmEnv
    from robosuite.robots import ROBOT_CLASS_MAPPING

    composite_dir = Path(suite.__file__).parent / "controllers/config/default/composite"
    table: dict = {"robosuite": suite.__version__, "robots": {}, "tasks": {},
                   "controllers": [], "arm_controllers": []}
    for controller in ALL_COMPOSITE_CONTROLLERS:
        if not (composite_dir / f"{controller.lower()}.json").exists():
            continue  # an abstract base robosuite registers but cannot load
        try:
            _measure("Lift", _single(controller=controller))
        except Exception as err:  # report, and leave it out of the table
            print(f"controller {controller}: {type(err).__name__}: {err}", file=sys.stderr)
            continue
        table["controllers"].append(controller)
    for part in ALL_PART_CONTROLLERS:
        try:
            _measure("Lift", _single(controller=part))
        except Exception as err:
            print(f"arm controller {part}: {type(err).__name__}: {err}", file=sys.stderr)
            continue
        table["arm_controllers"].append(part)
    for robot in ROBOT_CLASS_MAPPING:
        got = _measure("Lift", _single(robot=robot))
        table["robots"][robot] = {"arms": got["arms"][0], "proprio": got["proprio"][0],
                                  "action": got["action"]}
        print(f"robot {robot}: {table['robots'][robot]}", file=sys.stderr)
    from robosuite.environments.base import REGISTERED_ENVS

    for task, cls in sorted(REGISTERED_ENVS.items()):
        two_arm = issubclass(cls, TwoArmEnv)
        if two_arm != (task in TWO_ARM_TASKS):
            raise SystemExit(f"{task}: robosuite_envs.TWO_ARM_TASKS is out of date")
        start = time.perf_counter()
        layouts = [["Panda", "Panda"], [BIMANUAL_PROBE]] if two_arm else [["Panda"],
                                                                          [BIMANUAL_PROBE]]
        row: dict = {"two_arm": two_arm, "object_state": {}, "measured": {}}
        composes = True
        for robots in layouts:
            options = _two_arm(robots) if two_arm else _single(robot=robots[0])
            got = _measure(task, options)
            layout = "+".join(got["arms"])
            row["object_state"][layout] = got["object_state"]
            row["measured"]["+".join(robots)] = [got["obs"], got["action"]]
            robot_rows = [table["robots"][r] for r in robots]
            composes &= (got["obs"] == got["object_state"] + sum(r["proprio"] for r in robot_rows)
                         and got["action"] == sum(r["action"] for r in robot_rows))
        # A task that fixes its grippers (Wipe's wiping tool, TwoArmPegInHole's peg and hole)
        # changes every robot's proprio-state and action: only its measured robots are declared.
        row["composes"] = composes
        table["tasks"][task] = row
        print(f"task {task}: {row} ({time.perf_counter() - start:.1f} s)", file=sys.stderr)
    return table


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="compare with the committed table instead of writing it")
    args = parser.parse_args()
    table = measure()
    text = json.dumps(table, indent=1, sort_keys=True) + "\n"
    if args.check:
        same = DIMS_TABLE_PATH.read_text() == text
        print("robosuite dims table: " + ("up to date" if same else "DIFFERS"))
        return 0 if same else 1
    DIMS_TABLE_PATH.write_text(text)
    print(f"wrote {DIMS_TABLE_PATH.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
