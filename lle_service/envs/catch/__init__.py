"""Dexterous Gym's two-hand Shadow Hand tasks re-created on gymnasium-robotics' hand model.

* :mod:`.tasks`: the numbers of the catch task specification (``docs/environments.md``) as
  data (scenes, objects, the task list);
* :mod:`.scene`: the ``mujoco.MjSpec`` scene builder;
* :mod:`.env`: :class:`~.env.CatchEnv`, the goal-conditioned env;
* :mod:`.flatten`: :class:`~.flatten.FlattenGoalObservation`, observation + desired goal as one
  float32 vector.

The package ``__init__`` imports nothing, and :mod:`.tasks` and :mod:`.flatten` do not import
``mujoco``: the registry (``lle_service.envs.dexgym_envs``) uses only those two and refers to the
env by its entry-point string, so importing the registry stays cheap.
"""
