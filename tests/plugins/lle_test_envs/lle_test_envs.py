"""Test-only environments: an installed env plugin (this folder is the ``lle-test-envs``
project; ``make test`` installs it editable into the test venv), so every process of a test
sweep, on every node, finds them through the ``lle_service.envs`` entry point ``ENV_SPECS``.

``FlakyPendulum-v1``: Pendulum-v1 that raises on purpose when an env instance reaches
``fail_at_step`` steps, as long as the marker file records fewer than ``fail_times``
failures (one line each, written before raising): with ``fail_times: 1`` the retried trial
(a new process, restored from its checkpoint) runs through; with a large one it fails
every attempt.

``ProbePendulum-v1``: Pendulum-v1 with hooks for the cluster fault tests:
``step_sleep_s`` paces a trial in wall time without using CPU; ``pid_file`` gets one line
``<pid> <node ip>`` per env built (so a test finds, and can SIGKILL, the trial's process);
``kill_in_checkpoint`` SIGKILLs the trial's process halfway through uploading its
``kill_in_checkpoint``-th checkpoint to Tune's storage (once per ``pid_file``: the
restored attempt runs through).
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import gymnasium as gym
from pydantic import BaseModel, ConfigDict, Field

from lle_service.envs import EnvSpec
from lle_service.envs.gymnasium_envs import make_gymnasium_env


class InjectedFailure(RuntimeError):
    pass


class FlakyOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    marker: str = Field("", description="File counting the failures so far (one line each).")
    fail_at_step: int = Field(10**9, description="Env steps (per instance) before failing.")
    fail_times: int = Field(1, description="Failures in all, counted in the marker file.")


class FlakyWrapper(gym.Wrapper):
    def __init__(self, env: gym.Env, options: FlakyOptions):
        super().__init__(env)
        self._marker = Path(options.marker) if options.marker else None
        self._fail_at = options.fail_at_step
        self._fail_times = options.fail_times
        self._steps = 0

    def _failures(self) -> int:
        return len(self._marker.read_text().splitlines()) if self._marker.exists() else 0

    def step(self, action):
        self._steps += 1
        if (self._marker is not None and self._steps >= self._fail_at
                and self._failures() < self._fail_times):
            with self._marker.open("a") as f:
                f.write(f"failed at instance step {self._steps}\n")
            raise InjectedFailure(f"injected failure at env step {self._steps}")
        return self.env.step(action)


def _make(options: FlakyOptions, horizon, seed):
    env = make_gymnasium_env("Pendulum-v1", None, horizon, seed)
    return FlakyWrapper(env, options)


FLAKY = EnvSpec(
    name="FlakyPendulum-v1", family="gymnasium", options_model=FlakyOptions,
    default_horizon=None,
    description="Test only: Pendulum-v1 that fails once at fail_at_step.",
    factory=_make,
)


class ProbeOptions(BaseModel):
    model_config = ConfigDict(extra="forbid")
    step_sleep_s: float = Field(0.0, description="Seconds slept per env step.")
    pid_file: str = Field("", description="File getting '<pid> <node ip>' per env built.")
    kill_in_checkpoint: int = Field(0, description="SIGKILL the process halfway through "
                                    "persisting its n-th Tune checkpoint (0 = never).")


class ProbeWrapper(gym.Wrapper):
    def __init__(self, env: gym.Env, options: ProbeOptions):
        super().__init__(env)
        self._sleep = options.step_sleep_s

    def step(self, action):
        if self._sleep:
            import time

            time.sleep(self._sleep)
        return self.env.step(action)


def _kill_in_checkpoint(n: int, marker: Path) -> None:
    """Patch Ray Train's copy of a checkpoint into the storage (what ``tune.report`` with a
    checkpoint calls): the n-th checkpoint this process persists gets half of its files,
    then the process SIGKILLs itself; once per marker file, which records it."""
    from ray.train._internal import storage

    original = storage._pyarrow_fs_copy_files
    if getattr(original, "_lle_probe", False):
        return
    calls = {"n": 0}

    def copy(source, destination, **kwargs):
        if not str(destination).rstrip("/").split("/")[-1].startswith("checkpoint_"):
            return original(source, destination, **kwargs)  # a download, experiment files
        calls["n"] += 1
        if calls["n"] != n or (marker.exists() and "killed" in marker.read_text()):
            return original(source, destination, **kwargs)
        import shutil
        import tempfile

        files = sorted(p for p in Path(source).rglob("*") if p.is_file())
        half = tempfile.mkdtemp(prefix="probe-half-")
        for path in files[: max(1, len(files) // 2)]:
            target = Path(half) / path.relative_to(source)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(path, target)
        original(half, destination, **kwargs)
        with marker.open("a") as f:
            f.write(f"killed {os.getpid()} in checkpoint {destination} after "
                    f"{max(1, len(files) // 2)} of {len(files)} files\n")
        os.kill(os.getpid(), signal.SIGKILL)

    copy._lle_probe = True
    storage._pyarrow_fs_copy_files = copy


def _make_probe(options: ProbeOptions, horizon, seed):
    if options.pid_file:
        import ray

        ip = ray.util.get_node_ip_address() if ray.is_initialized() else "-"
        with open(options.pid_file, "a") as f:
            f.write(f"{os.getpid()} {ip}\n")
        if options.kill_in_checkpoint:
            _kill_in_checkpoint(options.kill_in_checkpoint,
                                Path(options.pid_file + ".checkpoint-kill"))
    return ProbeWrapper(make_gymnasium_env("Pendulum-v1", None, horizon, seed), options)


PROBE = EnvSpec(
    name="ProbePendulum-v1", family="gymnasium", options_model=ProbeOptions,
    default_horizon=None,
    description="Test only: Pendulum-v1 with pacing, pid and checkpoint-kill hooks.",
    factory=_make_probe,
)

#: The entry point (pyproject.toml): lle-service registers these when a name is not built in.
ENV_SPECS = (FLAKY, PROBE)


class TupleObservationEnv(gym.Env):
    """A Gymnasium env whose observation cannot be flattened (a Tuple space), for the
    validation of ``gymnasium:lle_test_envs:LleTest/TupleObservation-v0``: importing this
    module registers it (gymnasium's ``module:id`` form)."""

    observation_space = gym.spaces.Tuple((gym.spaces.Discrete(3), gym.spaces.Box(-1, 1, (2,))))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


class SlowBuildEnv(gym.Env):
    """Takes ``build_s`` seconds to build: validation's one build must be cut off in time."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,))
    action_space = gym.spaces.Box(-1.0, 1.0, (1,))

    def __init__(self, build_s: float = 600.0):
        import time

        time.sleep(build_s)


class AddressSpaceHogEnv(SlowBuildEnv):
    """Reserves 12 GiB of address space when built (np.empty: no page is touched, so without
    the validation build's address-space limit it would just succeed)."""

    def __init__(self):
        import numpy as np

        self._reserved = np.empty(12 << 30, dtype=np.uint8)


# Importing this module registers these (gymnasium's `module:id` form,
# gymnasium:lle_test_envs:LleTest/...-v0).
for _id, _cls in (("LleTest/TupleObservation-v0", "TupleObservationEnv"),
                  ("LleTest/SlowBuild-v0", "SlowBuildEnv"),
                  ("LleTest/AddressSpaceHog-v0", "AddressSpaceHogEnv")):
    if _id not in gym.registry:
        gym.register(id=_id, entry_point=f"{__name__}:{_cls}", max_episode_steps=10)
