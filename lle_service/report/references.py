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
* **upper** (:func:`upper_reference`, each with its source), of one of two kinds:
  ``maximum``, the env's maximum return where its reward definition bounds it (0 for
  Pendulum, the horizon for the dense catch tasks and robosuite, 0 for the dense Fetch
  tasks), or ``published``, where the return has no useful bound, a published score that a
  competent SAC reaches, at the budget its source states (HalfCheetah, Reacher, Pusher), so a
  normalised score above 1 beats that result. A published score holds only at the registered
  horizon and default options it was reached with; elsewhere, and for an env with neither,
  the table says so plainly and the env is never normalised.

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
import re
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
_FETCH_DENSE = ("0: the dense reward -||achieved_goal - desired_goal|| is <= 0 per step "
                "(gymnasium-robotics Fetch documentation, https://robotics.farama.org/envs/fetch/); "
                "not attainable: the goal is sampled up to 0.15 m per axis from the start "
                "(target_range), so the first steps go to getting there; no published return of "
                "the dense tasks was found")
#: Fetch tasks with the dense reward (every version: the reward is the same since v1).
_FETCH_DENSE_ID = re.compile(r"^Fetch(?:Reach|Push|Slide|PickAndPlace)Dense-v\d+$")
#: Published scores of a competent SAC, per Gymnasium id, with the horizon they were reached
#: at (the id's registered TimeLimit): (horizon, score, source). These returns have no bound
#: that says anything (HalfCheetah has none at all; Reacher's and Pusher's 0 needs every
#: distance in the reward at 0 from the first step), so the reference is a stated good score.
_PUBLISHED: dict[str, tuple[int, float, str]] = {
    "HalfCheetah-v5": (1000, 9634.89, (
        "published: CleanRL sac_continuous_action.py on HalfCheetah-v2, 1M env steps, "
        "training episodic return 9634.89 +- 1423.73 over 3 seeds, "
        "https://docs.cleanrl.dev/rl-algorithms/sac/#experiment-results (the same table "
        "reads ~11,250 at 1M steps off the SAC paper's figure, arXiv 1812.05905); above "
        "Gymnasium's registered reward_threshold 4800")),
    "Pusher-v5": (100, -22.45, (
        "published: CleanRL sac_continuous_action.py on Pusher-v4, 1M env steps, training "
        "episodic return -22.45 +- 0.51 over 3 seeds, "
        "https://docs.cleanrl.dev/rl-algorithms/sac/#experiment-results; v5 keeps v4's "
        "reward weights (it takes the distances after the physics step and makes the object "
        "denser than air); Gymnasium's registered reward_threshold 0.0 is only the bound")),
    "Reacher-v5": (50, -2.6, (
        "published: Tianshou SAC on Reacher-v2, 1M env steps, max average "
        "return -2.6 +- 0.2 over 10 seeds, "
        "https://github.com/thu-ml/tianshou/blob/master/examples/mujoco/README.md#sac; above "
        "Gymnasium's registered reward_threshold -3.75")),
}


#: Kinds of upper reference: a bound from the reward's definition, a published score of a
#: competent agent (normalised scores above 1 beat it), or none (``value`` None).
UPPER_KINDS = ("maximum", "published", "none")


@dataclass(frozen=True)
class UpperReference:
    """An env's upper reference: ``value`` None means none exists (``source`` says why);
    ``kind`` is one of :data:`UPPER_KINDS`."""

    value: float | None
    source: str
    kind: str = "maximum"

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "UpperReference":
        """Read an entry's ``upper``; one written before ``kind`` existed (every upper was
        then a bound) is a ``maximum``, or ``none`` without a value."""
        value = data["value"]
        kind = data.get("kind") or ("maximum" if value is not None else "none")
        if kind not in UPPER_KINDS:
            raise ValueError(f"upper reference kind {kind!r}, expected one of "
                             f"{', '.join(UPPER_KINDS)}")
        return cls(value=None if value is None else float(value), source=str(data["source"]),
                   kind=kind)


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
        """Both references exist and the upper one is above the random policy's, so the
        normalised score increases with the score (returns may be negative: Reacher,
        Pusher, Fetch)."""
        return self.upper.value is not None and self.upper.value > self.random.return_mean

    def normalize(self, score: float) -> float:
        """(score - random) / (upper - random): 0 = random policy, 1 = the upper reference
        (the env's maximum, or a published score)."""
        assert self.usable, f"{self.env}: no usable upper reference"
        return (score - self.random.return_mean) / (self.upper.value - self.random.return_mean)

    def to_json(self) -> dict[str, Any]:
        return {"env": self.env, "horizon": self.horizon, "options": self.options,
                "random": asdict(self.random), "upper": asdict(self.upper),
                "measured": self.measured}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> "ReferenceEntry":
        return cls(env=str(data["env"]), horizon=int(data["horizon"]),
                   options=dict(data.get("options") or {}),
                   random=RandomScore(**data["random"]),
                   upper=UpperReference.from_json(data["upper"]),
                   measured=dict(data.get("measured") or {}))


def upper_reference(env: str, options: Mapping[str, Any], horizon: int) -> UpperReference:
    """The env's upper reference at ``horizon`` with resolved ``options``: its maximum return
    where its reward definition bounds it, else a published score where one is known (for
    the id's default options at its registered horizon only), else none."""
    from lle_service.envs import get_env_spec
    from lle_service.envs.gymnasium_ids import is_gymnasium_id, split_name

    family = get_env_spec(env).family
    if family == "gymnasium":
        # A built-in gymnasium env is named by its id; gymnasium:[module:]<id> names one too.
        gym_id = split_name(env)[1] if is_gymnasium_id(env) else env
        if options:  # gymnasium.make keyword arguments can change the reward itself
            return UpperReference(None, "none: the references hold for the id's default "
                                        "options; raw scores only", "none")
        if gym_id == "Pendulum-v1":
            return UpperReference(0.0, _PENDULUM)
        if gym_id == "InvertedPendulum-v5":
            return UpperReference(float(horizon), _INVERTED_PENDULUM)
        if _FETCH_DENSE_ID.match(gym_id):
            return UpperReference(0.0, _FETCH_DENSE)
        if gym_id in _PUBLISHED:
            at, score, source = _PUBLISHED[gym_id]
            if horizon == at:
                return UpperReference(score, source, "published")
            return UpperReference(None, f"none: the published score {score:g} was reached at "
                                        f"horizon {at}, not {horizon}; raw scores only", "none")
    # The other families: no option of theirs changes the reward's bound.
    if family == "dexgym":
        if "Sparse" in env:
            return UpperReference(0.0, _DEXGYM_SPARSE)
        return UpperReference(float(horizon), _DEXGYM_DENSE)
    if family == "robosuite":
        return UpperReference(float(horizon), _ROBOSUITE)
    return UpperReference(None, "none known for this env; raw scores only", "none")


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
