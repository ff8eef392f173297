"""Test-only environments, loaded into every process of a test sweep through
``LLE_SERVICE_ENV_PLUGINS=lle_test_envs`` (with this folder on PYTHONPATH).

``FlakyPendulum-v1``: Pendulum-v1 that raises on purpose when an env instance reaches
``fail_at_step`` steps, as long as the marker file records fewer than ``fail_times``
failures (one line each, written before raising): with ``fail_times: 1`` the retried trial
(a new process, restored from its checkpoint) runs through; with a large one it fails
every attempt.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
from pydantic import BaseModel, ConfigDict, Field

from lle_service.envs import EnvSpec, register_env_spec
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


try:
    register_env_spec(EnvSpec(
        name="FlakyPendulum-v1", family="gymnasium", options_model=FlakyOptions,
        default_horizon=None,
        description="Test only: Pendulum-v1 that fails once at fail_at_step.",
        factory=_make,
    ))
except ValueError:  # imported twice in one process
    pass
