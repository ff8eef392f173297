"""Whether this machine can serve a config: its replay buffers and env-runner processes
against the memory available, checked when a config is loaded, before anything starts.
The schema bounds every size; this adds what depends on the machine.

The replay buffer's size is computed from the env's declared dims (the registry declares
them for every built-in env, so nothing is built); an env whose dims are not declared for
its options is not checked. A sweep is checked per trial (its largest) and, when
``max_concurrent_trials`` is set, for that many of its largest trial at once. ``submit``
skips the check here: the job re-validates on the cluster when it starts ``sweep``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

from lle_service.config.errors import line_of, short_repr, where
from lle_service.config.schema import Experiment
from lle_service.config.sweep import Sweep
from lle_service.envs import get_env_spec

#: Resident memory of one Ray worker running an RLlib env runner, estimated: a Python
#: process importing torch 2.13, Ray 2.60 and RLlib's SingleAgentEnvRunner peaks at
#: 524 MiB RSS on the build machine (`/usr/bin/time -f %M python -c "import torch, ray,
#: gymnasium; from ray.rllib.env.single_agent_env_runner import SingleAgentEnvRunner"`).
PROCESS_BYTES = 512 << 20
GIB = 1 << 30


def replay_buffer_bytes(capacity: int, obs_dim: int, action_dim: int) -> int:
    """Bytes of ``rllib_models.replay_buffer.TransitionRingBuffer(capacity, obs_dim,
    action_dim)``: obs and next obs (float32 x D each), action (float32 x A), reward
    (float32), terminated and truncated (bool), episode id, step and the two episode links
    (int64 each) per slot. ``tests/test_bad_inputs.py`` checks it against the buffer's
    own ``nbytes``."""
    return capacity * (4 * (2 * obs_dim + action_dim + 1) + 2 + 4 * 8)


def available_memory_bytes() -> int | None:
    """Memory this process could still allocate: the kernel's ``MemAvailable``, lowered to
    the cgroup's remaining limit inside a container; None where neither is readable."""
    found: list[int] = []
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                found.append(int(line.split()[1]) * 1024)
    except (OSError, ValueError, IndexError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
            found.append(max(int(limit) - used, 0))
    except (OSError, ValueError):
        pass
    return min(found) if found else None


@dataclass(frozen=True)
class TrialMemory:
    """What one run holds in memory, and the field that decides most of it."""

    total: int
    field: str  # "sac.buffer_size" or "sac.num_env_runners"
    explanation: str
    got: int


def trial_memory(experiment: Experiment, *, own_process: bool) -> TrialMemory | None:
    """The memory one run of ``experiment`` needs (its replay buffer, plus a process per
    remote env runner, plus its own process if ``own_process``: a Tune trial); None if the
    env's dims are not declared for these options."""
    spec = get_env_spec(experiment.env.name)
    shape = spec.declared_shape(spec.validate_options(experiment.env.options))
    if shape is None:
        return None
    obs_dim, action_dim = shape
    sac = experiment.sac
    per = replay_buffer_bytes(1, obs_dim, action_dim)
    buffer = sac.buffer_size * per
    processes = sac.num_env_runners + (1 if own_process else 0)
    explanation = (f"{_gib(buffer)} for the replay buffer ({sac.buffer_size:,} transitions x "
                   f"{per} bytes: {spec.name} obs {obs_dim}, action {action_dim})")
    if processes:
        explanation += f" + {processes} process(es) x {_gib(PROCESS_BYTES)}"
    runners = sac.num_env_runners * PROCESS_BYTES
    if runners > buffer:
        return TrialMemory(buffer + processes * PROCESS_BYTES, "sac.num_env_runners",
                           explanation, sac.num_env_runners)
    return TrialMemory(buffer + processes * PROCESS_BYTES, "sac.buffer_size", explanation,
                       sac.buffer_size)


def largest_trial(sweep: Sweep) -> tuple[TrialMemory, dict[str, Any]] | None:
    """The memory of the sweep's largest trial and its grid point (None: no dims known).
    A sampled buffer or env-runner count is as large as its upper bound at most; a batched
    trial holds one buffer per seed (its seeds' experiments differ in the seed alone)."""
    largest: tuple[TrialMemory, dict[str, Any]] | None = None
    per_trial = max(len(experiments) for _, experiments in sweep.trial_points())
    candidates = [(point, experiments[0], len(experiments))
                  for point, experiments in sweep.trial_points()] + [
        ({"search": label}, e, per_trial) for label, e in sweep.bound_points()]
    for point, experiment, seeds in candidates:
        need = batch_memory(experiment, seeds) if sweep.batched else trial_memory(
            experiment, own_process=True)
        if need is not None and (largest is None or need.total > largest[0].total):
            largest = (need, point)
    return largest


def batch_memory(experiment: Experiment, seeds: int) -> TrialMemory | None:
    """The memory of a batched trial of ``seeds`` seeds of ``experiment``: one replay buffer
    per seed and the trial's own process (a batch has no env runners)."""
    one = trial_memory(experiment, own_process=False)
    if one is None:
        return None
    return TrialMemory(seeds * one.total + PROCESS_BYTES, "sac.buffer_size",
                       f"{seeds} seed(s) x {one.explanation} + 1 process x "
                       f"{_gib(PROCESS_BYTES)}", one.got)


def _gib(n: int) -> str:
    return f"{n / GIB:,.1f} GiB"


def check_memory(
    config: Union[Experiment, Sweep],
    *,
    source: str,
    lines: dict[tuple, int] | None = None,
    available: int | None = None,
) -> list[str]:
    """Error lines if ``config`` cannot be served by ``available`` bytes (default: what
    this machine has available now); an empty list if it can or nothing is known."""
    if available is None:
        available = available_memory_bytes()
    if available is None:
        return []
    here = f"but {_gib(available)} of memory is available here"
    if not isinstance(config, Sweep):
        need = trial_memory(config, own_process=False)
        if need is None or need.total <= available:
            return []
        return [f"{where(source, line_of(lines, tuple(need.field.split('.'))))}: {need.field}: "
                f"the run needs {_gib(need.total)}: {need.explanation}, {here} (got {need.got})"]
    largest = largest_trial(config)
    if largest is None:
        return []
    need, point = largest
    if need.total > available:
        field = ("base",) + tuple(need.field.split("."))
        label = ", ".join(f"{k}={short_repr(v, 60)}" for k, v in point.items()) or "base"
        return [f"{where(source, line_of(lines, field))}: {'.'.join(field)}: a trial needs "
                f"{_gib(need.total)}: {need.explanation}, {here} (got {need.got}) "
                f"[grid point: {label}]"]
    concurrent = min(config.max_concurrent_trials or 1, config.num_trials)
    if concurrent > 1 and concurrent * need.total > available:
        return [f"{where(source, line_of(lines, ('max_concurrent_trials',)))}: "
                f"max_concurrent_trials: {concurrent} trials at once need up to "
                f"{_gib(concurrent * need.total)} ({_gib(need.total)} each for the largest: "
                f"{need.explanation}), {here}; lower max_concurrent_trials or the buffer "
                f"(got {config.max_concurrent_trials})"]
    return []
