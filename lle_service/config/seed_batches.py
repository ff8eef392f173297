"""Seeds packed into trials: a sweep's ``seeds_per_trial`` and ``lle-service train --seeds``.

A batched trial trains several seeds of one experiment in one process as one batched
computation (``rllib_models.seed_batch``); what it requires of the experiment is checked
here, before anything starts, with one line per broken rule naming the field.
"""

from __future__ import annotations

from typing import Any, Sequence

from lle_service.config.schema import Experiment

#: The Tune config key of a batched trial's seeds (in place of the grid's ``seed``).
SEEDS_AXIS = "seeds"
#: The most seeds one trial may batch (each holds its own env, buffer and parameters).
MAX_SEEDS_PER_TRIAL = 256


def seed_batch_problems(experiment: Experiment) -> list[tuple[str, str]]:
    """(field, message) for every setting a batched trial cannot run with."""
    sac = experiment.sac
    problems = []
    if sac.num_env_runners != 0:
        problems.append(("sac.num_env_runners", f"{sac.num_env_runners}, but a batch of seeds "
                         "steps every seed's env in its own process: allowed 0"))
    if sac.num_envs_per_env_runner != 1:
        problems.append(("sac.num_envs_per_env_runner", f"{sac.num_envs_per_env_runner}, but "
                         "a batch of seeds runs one env per seed: allowed 1"))
    if sac.compile:
        problems.append(("sac.compile", "true, but a batch of seeds runs its update under "
                         "torch.func.vmap, not torch.compile: allowed false"))
    return problems


def parse_seed_list(text: str) -> list[int]:
    """``--seeds 0,1,2`` (or ``0-9``, or both: ``0-4,10``) -> distinct seeds; ValueError
    with what is allowed."""
    from lle_service.config.schema import MAX_SEED

    seeds: list[int] = []
    for part in text.split(","):
        part = part.strip()
        low, sep, high = part.partition("-")
        try:
            values = (list(range(int(low), int(high) + 1)) if sep else [int(part)])
        except ValueError:
            raise ValueError(f"{part!r} is not a seed or a range like 0-9; expected "
                             "comma-separated integers, e.g. 0,1,2 or 0-9") from None
        seeds += values
    if not seeds:
        raise ValueError("no seeds given; expected e.g. 0,1,2 or 0-9")
    bad = [s for s in seeds if not 0 <= s <= MAX_SEED]
    if bad:
        raise ValueError(f"seed {bad[0]} is outside [0, {MAX_SEED}]")
    if len(set(seeds)) != len(seeds):
        again = next(s for i, s in enumerate(seeds) if s in seeds[:i])
        raise ValueError(f"seed {again} is given twice: every seed must be distinct")
    if len(seeds) > MAX_SEEDS_PER_TRIAL:
        raise ValueError(f"{len(seeds)} seeds; one batch takes at most {MAX_SEEDS_PER_TRIAL}")
    return seeds


def pack_seeds(points: Sequence[tuple[dict[str, Any], Experiment]], seeds_per_trial: int
               ) -> list[tuple[dict[str, Any], list[Experiment]]]:
    """The grid points that differ only in their seed, packed ``seeds_per_trial`` at a time
    (in the grid's seed order; the last trial takes the remainder): (the trial's point, with
    ``seeds`` in place of ``seed``, and its experiments, one per seed). Trials come in the
    order of their first grid point."""
    groups: dict[str, tuple[dict[str, Any], list[Experiment]]] = {}
    import json

    for point, experiment in points:
        rest = {k: v for k, v in point.items() if k != "seed"}
        key = json.dumps(rest, sort_keys=True)
        groups.setdefault(key, (rest, []))[1].append(experiment)
    trials = []
    for rest, experiments in groups.values():
        for start in range(0, len(experiments), seeds_per_trial):
            chunk = experiments[start:start + seeds_per_trial]
            point = dict(rest)
            point[SEEDS_AXIS] = [e.seed for e in chunk]
            trials.append((point, chunk))
    return trials
