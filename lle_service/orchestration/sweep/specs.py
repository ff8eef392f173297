"""Grid points -> Tune trial specs: labels, experiments, placement-group resources.

The experiments come from the sweep's own expansion (validated once, when the file was
loaded), and the driver's Tune callbacks (trial names, folders, placement
groups) look them up instead of validating each grid point again; only a trial's own
process, which gets its grid point as JSON, validates it (once)."""

from __future__ import annotations

import hashlib
import json
import logging
import re
from typing import Any, Callable

from lle_service.config import (
    VARIANTS_AXIS,
    Experiment,
    Sweep,
    apply_grid_point,
)
from lle_service.config.seed_batches import SEEDS_AXIS

logger = logging.getLogger(__name__)


def _short(value: Any) -> str:
    # Sampled floats have 17 digits; four tell trials apart in names and tables.
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def point_label(experiment: Experiment, point: dict[str, Any]) -> str:
    """The run name ``env-method-s<seed>`` (a batch: ``env-method-s0..9``) plus
    ``path=value`` of the hyperparameter axes and sampled paths (and of each override of a
    ``variants`` value)."""
    if SEEDS_AXIS in point:
        from lle_service.orchestration.seed_batch import seed_label

        label = seed_label(experiment, point[SEEDS_AXIS])
    else:
        label = experiment.run_name
    for path, value in point.items():
        if path in ("env", "method", "seed", SEEDS_AXIS):
            continue
        items = value.items() if path == VARIANTS_AXIS else [(path, value)]
        label += "".join(f"-{p}={_short(v)}" for p, v in items)
    return label


def _tracked(name: str, experiment: Experiment, point: dict[str, Any]
             ) -> tuple[str, Experiment]:
    """``experiment`` (of grid ``point``) tracked in the MLflow experiment ``name`` (the
    sweep's), named by its label; and the label."""
    label = point_label(experiment, point)
    tracking = experiment.tracking.model_copy(
        update={"experiment": name, "run_name": experiment.tracking.run_name or label})
    return label, experiment.model_copy(update={"tracking": tracking})


def point_experiment(name: str, base: dict[str, Any], point: dict[str, Any],
                     method_options: dict[str, dict[str, Any]] | None = None
                     ) -> tuple[str, Experiment]:
    """The experiment of one grid point (``point``: axis -> value; ``method_options``: the
    sweep's per method) and its label; it is tracked in the MLflow experiment ``name`` (the
    sweep's), named by the label."""
    data = apply_grid_point(base, point, method_options)
    return _tracked(name, Experiment.model_validate(data), point)


def point_experiments(name: str, base: dict[str, Any], point: dict[str, Any],
                      method_options: dict[str, dict[str, Any]] | None = None
                      ) -> tuple[str, list[Experiment]]:
    """A trial's label and experiments: one for a grid point; for a batched trial (its
    point has ``seeds``), one per seed, each tracked under its own run name (the grid
    point's label with that seed), and the batch's label."""
    if SEEDS_AXIS not in point:
        label, experiment = point_experiment(name, base, point, method_options)
        return label, [experiment]
    rest = {k: v for k, v in point.items() if k != SEEDS_AXIS}
    experiments = [point_experiment(name, base, {**rest, "seed": seed}, method_options)[1]
                   for seed in point[SEEDS_AXIS]]
    return point_label(experiments[0], point), experiments


#: This process's validated trials: key of (sweep name, base JSON, trial point) -> (label,
#: experiments), filled by ``trial_specs`` from the sweep's expansion.
_VALIDATED: dict[str, tuple[str, list[Experiment]]] = {}


def _trial_key(name: str, base_json: str, point: dict[str, Any]) -> str:
    return json.dumps([name, base_json, point], sort_keys=True)


def trial_specs(sweep: Sweep) -> list[dict[str, Any]]:
    """Every trial as ``{"label", "point", "experiment"}`` (experiment as JSON data; a
    batched trial's first seed's, and ``experiments``, one per seed), from the sweep's
    expansion (``Sweep.trial_points``: validated once, at load time)."""
    base_json = json.dumps(sweep.base)  # as the driver passes it to the trials
    specs = []
    for point, experiments in sweep.trial_points():
        rest = {k: v for k, v in point.items() if k != SEEDS_AXIS}
        tracked = [_tracked(sweep.name, e, {**rest, "seed": e.seed} if sweep.batched
                            else point)[1] for e in experiments]
        label = point_label(tracked[0], point) if sweep.batched else _tracked(
            sweep.name, experiments[0], point)[0]
        _VALIDATED[_trial_key(sweep.name, base_json, point)] = (label, tracked)
        spec = {"label": label, "point": point, "experiment": tracked[0].model_dump(mode="json")}
        if sweep.batched:
            spec["experiments"] = [e.model_dump(mode="json") for e in tracked]
        specs.append(spec)
    return specs


def specs_digest(specs: list[dict[str, Any]], sweep: Sweep | None = None) -> str:
    """What ``--resume`` compares: the grid's trials and, where set, the search and
    scheduler blocks (a resumed sweep draws and stops the way it started)."""
    data: Any = specs
    if sweep is not None and (sweep.search or sweep.scheduler):
        data = {"specs": specs, "search": sweep.search and sweep.search.model_dump(mode="json"),
                "scheduler": sweep.scheduler and sweep.scheduler.model_dump(mode="json")}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def sampled_values(config: dict[str, Any], sweep: dict[str, Any]) -> dict[str, Any]:
    """A trial's sampled values ``{path: value}`` (empty for a grid-only sweep)."""
    return {path: config[path] for path in (sweep.get("search") or {}).get("space", {})}


def config_id(values: dict[str, Any]) -> str:
    """A short id of a sampled configuration: the seeds (and other grid points) of one
    configuration share it."""
    return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:10]


def search_tags(config: dict[str, Any], sweep: dict[str, Any]) -> dict[str, str]:
    """The MLflow tags of a sampled trial: each sampled value (``sampled.<path>``, JSON),
    the configuration's id, the distributions and the searcher; and the scheduler. Empty
    for a grid-only sweep without a scheduler."""
    tags: dict[str, str] = {}
    search = sweep.get("search")
    if search:
        values = sampled_values(config, sweep)
        tags.update({f"sampled.{path}": json.dumps(value) for path, value in values.items()})
        tags.update({"search.algorithm": search["algorithm"], "search.metric": search["metric"],
                     "search.mode": search["mode"], "search.config_id": config_id(values),
                     "search.space": json.dumps(search["space"], sort_keys=True)})
    if sweep.get("scheduler"):
        tags["search.scheduler"] = sweep["scheduler"]["type"]
    return tags


def trial_experiments(config: dict[str, Any], sweep: dict[str, Any]
                      ) -> tuple[str, list[Experiment]]:
    """A Tune trial's label and experiments (one; a batched trial's, one per seed): its
    config is the grid point (one key per axis, so its params.json stays a few readable
    lines); ``sweep`` is the sweep's metadata (name, base as JSON, axes), passed to the
    trials with ``tune.with_parameters`` rather than in the config."""
    point = {path: config[path] for path in sweep["axes"]}
    point.update(sampled_values(config, sweep))
    key = _trial_key(sweep["name"], sweep["base"], point)
    known = _VALIDATED.get(key)
    if known is not None:  # the driver: validated when the sweep was loaded (or drawn)
        return known
    found = point_experiments(sweep["name"], json.loads(sweep["base"]), point,
                              sweep.get("method_options"))
    if sweep.get("search"):  # Tune names, places and files a drawn trial: validate it once
        _VALIDATED[key] = found
    return found


def trial_experiment(config: dict[str, Any], sweep: dict[str, Any]) -> tuple[str, Experiment]:
    """A Tune trial's label and (first) experiment (``trial_experiments``)."""
    label, experiments = trial_experiments(config, sweep)
    return label, experiments[0]


def trial_resources(cpus: float, gpus: float,
                    sweep: dict[str, Any]) -> Callable[[dict[str, Any]], Any]:
    """A trial's placement group: the trial process (cpus, gpus) plus one 1-CPU bundle per
    remote env runner (RLlib's env runners ask for ``num_cpus_per_env_runner=1``; Tune's
    placement group captures them)."""

    def resources(config: dict[str, Any]):
        from ray.tune import PlacementGroupFactory

        head = {"CPU": cpus}
        if gpus:
            head["GPU"] = gpus
        runners = trial_experiment(config, sweep)[1].sac.num_env_runners
        return PlacementGroupFactory([head] + [{"CPU": 1.0}] * runners)

    return resources


def trial_name(trial: Any, sweep: dict[str, Any]) -> str:
    return trial_experiment(trial.config, sweep)[0]


def trial_dirname(trial: Any, sweep: dict[str, Any]) -> str:
    label = re.sub(r"[^A-Za-z0-9_.=-]", "_", trial_name(trial, sweep))
    return f"{label[:100]}_{trial.trial_id}"
