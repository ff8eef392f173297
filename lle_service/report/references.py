"""Fixed per-environment reference scores that ``lle-service report`` normalises by.

A report normalises an env's evaluation returns as ``(score - random) / (upper - random)``
with two references that never depend on the runs being compared (so adding a method never
moves another method's normalised score):

* **random**: the mean undiscounted return of the uniform-random policy (every action drawn
  uniformly from the action box), measured by :func:`measure_random_policy` for a fixed
  number of episodes with fixed seeds (episode ``i`` resets with ``seed + i`` and draws its
  actions from ``numpy.random.default_rng([seed, i])``), at the same horizon and env options
  as the runs. ``lle-service references`` measures it and stores it in the versioned table
  :data:`TABLE_FILE` (JSON, committed to the repository) with the commit, versions, seeds
  and per-episode returns of the measurement.
* **upper**: the env's maximum return where it is known (:func:`upper_reference`, each with
  its derivation), else none. There is no published upper reference for the envs here that
  is comparable at our budgets; where the maximum is unknown the table says so plainly and
  the env is never normalised.

The Gymnasium and Dexterous Gym measurements are exactly reproducible from their seeds; the
robosuite ones are not quite: two fresh ``Lift`` envs reset with the same seeds diverge within
30 steps (an env-layer issue, not this module's), so a re-measurement moves by a fraction of
the per-episode spread (Lift, 10 episodes: 9.45 and 8.76, std 10). The table keeps the
per-episode returns so the spread is visible.

A run uses an entry only if env name, effective horizon and resolved env options all match
(:func:`find_reference`); an env without a usable entry (no entry, or no upper reference) is
aggregated only within itself, on raw scores.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

#: The versioned table the report reads (package data: it ships with the code).
TABLE_FILE = Path(__file__).with_name("reference_scores.json")
TABLE_FORMAT = 1
DEFAULT_EPISODES = 10
DEFAULT_SEED = 0

# Upper references: the maximum undiscounted return, derived from each reward's definition.
_PENDULUM = ("0: the per-step reward -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2) is <= 0 "
             "(gymnasium Pendulum-v1 documentation); not attainable from a random start")
_INVERTED_PENDULUM = ("horizon x 1: the reward is +1 per step while the pole is upright "
                      "(gymnasium InvertedPendulum-v5 documentation)")
_DEXGYM_DENSE = ("horizon x 1: the dense reward exp(-c (m d_pos + d_rot)) is in (0, 1] per "
                 "step (docs/environments.md; Dexterous Gym); 1 only with the object exactly "
                 "on the goal pose")
_DEXGYM_SPARSE = "0: the sparse reward success - 1 is in {-1, 0} per step (Dexterous Gym)"
_ROBOSUITE = ("horizon x reward_scale (1.0): robosuite normalises every task's reward so that "
              "its maximum per step equals reward_scale (robosuite 1.5 task docstrings, e.g. "
              "Lift.reward)")
_NONE = {"HalfCheetah-v5": "none: the return has no maximum, and no published score at a "
                           "comparable budget is used; raw scores only"}


@dataclass(frozen=True)
class UpperReference:
    """An env's upper reference: ``value`` None means none exists (``source`` says why)."""

    value: float | None
    source: str


@dataclass(frozen=True)
class RandomScore:
    """The uniform-random policy's scores over ``episodes`` seeded episodes."""

    return_mean: float
    return_std: float
    returns: list[float]
    success_rate: float | None
    episodes: int
    seed: int
    episode_length: int


@dataclass
class ReferenceEntry:
    """One row of the table: an env configuration and its two references."""

    env: str
    horizon: int
    options: dict[str, Any]
    random: RandomScore
    upper: UpperReference
    measured: dict[str, Any] = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        """Both references exist and differ (normalisation is defined)."""
        return self.upper.value is not None and self.upper.value != self.random.return_mean

    def normalize(self, score: float) -> float:
        """(score - random) / (upper - random): 0 = random policy, 1 = the env's maximum."""
        assert self.upper.value is not None
        return (score - self.random.return_mean) / (self.upper.value - self.random.return_mean)

    def to_json(self) -> dict[str, Any]:
        return {"env": self.env, "horizon": self.horizon, "options": self.options,
                "random": asdict(self.random), "upper": asdict(self.upper),
                "measured": self.measured}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "ReferenceEntry":
        return cls(env=str(data["env"]), horizon=int(data["horizon"]),
                   options=dict(data.get("options") or {}),
                   random=RandomScore(**data["random"]), upper=UpperReference(**data["upper"]),
                   measured=dict(data.get("measured") or {}))


def upper_reference(env: str, options: Mapping[str, Any], horizon: int) -> UpperReference:
    """The env's maximum return at ``horizon`` where its reward definition bounds it."""
    from lle_service.envs import get_env_spec

    del options  # no option of the registered envs changes the reward's bound
    family = get_env_spec(env).family
    if env == "Pendulum-v1":
        return UpperReference(0.0, _PENDULUM)
    if env == "InvertedPendulum-v5":
        return UpperReference(float(horizon), _INVERTED_PENDULUM)
    if family == "dexgym":
        if "Sparse" in env:
            return UpperReference(0.0, _DEXGYM_SPARSE)
        return UpperReference(float(horizon), _DEXGYM_DENSE)
    if family == "robosuite":
        return UpperReference(float(horizon), _ROBOSUITE)
    return UpperReference(None, _NONE.get(env, "none known for this env; raw scores only"))


def default_horizon(env: str) -> int | None:
    """The env's episode limit when the protocol sets none (no env is built); None for an
    env this version does not register (its runs are then never normalised)."""
    import gymnasium as gym

    from lle_service.envs import get_env_spec

    try:  # a built-in, a plugin's env, or a gymnasium:<id> (its registered TimeLimit)
        spec = get_env_spec(env)
    except (KeyError, ValueError):
        return None
    horizon = spec.effective_horizon(None)
    if horizon is None and spec.family == "gymnasium":
        horizon = gym.spec(env).max_episode_steps
    return horizon


def measure_random_policy(env: str, options: Mapping[str, Any] | None, horizon: int | None,
                          *, episodes: int, seed: int) -> tuple[RandomScore, int]:
    """Roll out the uniform-random policy (see the module docstring); returns its scores and
    the env's effective horizon."""
    import numpy as np

    from lle_service.envs import make_env

    instance = make_env(env, options, horizon=horizon)
    low, high = instance.action_space.low, instance.action_space.high
    returns, successes, lengths = [], [], []
    try:
        for i in range(episodes):
            rng = np.random.default_rng([seed, i])
            instance.reset(seed=seed + i)
            done, total, steps, success = False, 0.0, 0, None
            while not done:
                action = rng.uniform(low, high).astype(np.float32)
                _, reward, terminated, truncated, info = instance.step(action)
                total += float(reward)
                steps += 1
                done = terminated or truncated
                if "is_success" in info:
                    success = float(bool(info["is_success"]))  # the last step's, as eval
            returns.append(total)
            successes.append(success)
            lengths.append(steps)
        effective = getattr(instance, "horizon", None) or max(lengths)
    finally:
        instance.close()
    known = [s for s in successes if s is not None]
    score = RandomScore(
        return_mean=float(np.mean(returns)), return_std=float(np.std(returns)),
        returns=[float(r) for r in returns],
        success_rate=float(np.mean(known)) if known else None,
        episodes=episodes, seed=seed, episode_length=int(max(lengths)))
    return score, int(effective)


def resolved_options(env: str, options: Mapping[str, Any] | None) -> dict[str, Any]:
    """The env's options with defaults filled in, as a run stores them (EnvSelection)."""
    from lle_service.envs import get_env_spec

    return get_env_spec(env).options_model.model_validate(dict(options or {})).model_dump(
        mode="json")


def load_table(path: Path = TABLE_FILE) -> list[ReferenceEntry]:
    """The table's entries ([] when the file does not exist)."""
    if not path.exists():
        return []
    data = json.loads(path.read_text())
    if data.get("format") != TABLE_FORMAT:
        raise ValueError(f"{path}: reference table format {data.get('format')!r}, this "
                         f"version reads format {TABLE_FORMAT}")
    return [ReferenceEntry.from_json(e) for e in data["entries"]]


def _key(entry: ReferenceEntry) -> tuple[str, int, str]:
    return entry.env, entry.horizon, json.dumps(entry.options, sort_keys=True)


def save_table(entries: Sequence[ReferenceEntry], path: Path = TABLE_FILE) -> Path:
    """Write the table (entries sorted by env, horizon, options)."""
    ordered = sorted(entries, key=_key)
    path.write_text(json.dumps({
        "format": TABLE_FORMAT,
        "about": "Fixed per-env references of lle-service report's normalisation "
                 "(lle_service/report/references.py). Regenerate an entry with "
                 "`lle-service references ENV [--protocol P] [--episodes N] [--seed S]`.",
        "entries": [e.to_json() for e in ordered],
    }, indent=1) + "\n")
    return path


def measure_entry(env: str, *, horizon: int | None, episodes: int, seed: int,
                  options: Mapping[str, Any] | None = None) -> ReferenceEntry:
    """Measure one table entry (random policy now, upper reference from the reward)."""
    from lle_service.provenance import provenance_tags

    started = time.perf_counter()
    score, effective = measure_random_policy(env, options, horizon, episodes=episodes, seed=seed)
    tags = provenance_tags()
    resolved = resolved_options(env, options)
    return ReferenceEntry(
        env=env, horizon=effective, options=resolved, random=score,
        upper=upper_reference(env, resolved, effective),
        measured={"at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                  "wall_s": round(time.perf_counter() - started, 2),
                  **{k: v for k, v in tags.items() if k.startswith(("provenance.", "version."))}})


def upsert(entries: Sequence[ReferenceEntry], new: ReferenceEntry) -> list[ReferenceEntry]:
    """The entries with ``new`` replacing the one with the same env, horizon and options."""
    return [e for e in entries if _key(e) != _key(new)] + [new]


def run_configuration(params: Mapping[str, str], env: str) -> tuple[int | None, dict[str, str]]:
    """(effective horizon, flattened env options) of a run from its MLflow params."""
    raw = params.get("protocol.horizon")
    horizon = (int(raw) if raw not in (None, "", "null", "None") else default_horizon(env))
    options = {k: v for k, v in params.items() if k.startswith("env.options.")}
    return horizon, options


def find_reference(entries: Sequence[ReferenceEntry], env: str, horizon: int | None,
                   options: Mapping[str, str]) -> ReferenceEntry | None:
    """The entry of ``env`` at ``horizon`` whose options, flattened the way MLflow params are,
    equal the run's ``env.options.*`` params; None if there is none."""
    from lle_service.tracking import flatten_params

    for entry in entries:
        if entry.env != env or entry.horizon != horizon:
            continue
        if flatten_params({"env": {"options": entry.options}}) == dict(options):
            return entry
    return None
