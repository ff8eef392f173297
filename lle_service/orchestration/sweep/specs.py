"""Grid points -> Tune trial specs: labels, experiments, placement-group resources.

The experiments come from the sweep's own expansion (validated once, when the file was
loaded; issue 12), and the driver's Tune callbacks (trial names, folders, placement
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

logger = logging.getLogger(__name__)


def point_label(experiment: Experiment, point: dict[str, Any]) -> str:
    """The run name ``env-method-s<seed>`` plus ``path=value`` of the hyperparameter axes
    (and of each override of a ``variants`` value)."""
    label = experiment.run_name
    for path, value in point.items():
        if path in ("env", "method", "seed"):
            continue
        items = value.items() if path == VARIANTS_AXIS else [(path, value)]
        label += "".join(f"-{p}={v}" for p, v in items)
    return label


def _tracked(name: str, experiment: Experiment, point: dict[str, Any]
             ) -> tuple[str, Experiment]:
    """``experiment`` (of grid ``point``) tracked in the MLflow experiment ``name`` (the
    sweep's), named by its label; and the label."""
    label = point_label(experiment, point)
    tracking = experiment.tracking.model_copy(
        update={"experiment": name, "run_name": experiment.tracking.run_name or label})
    return label, experiment.model_copy(update={"tracking": tracking})


def point_experiment(name: str, base: dict[str, Any], point: dict[str, Any]
                     ) -> tuple[str, Experiment]:
    """The experiment of one grid point (``point``: axis -> value) and its label; it is
    tracked in the MLflow experiment ``name`` (the sweep's), named by the label."""
    return _tracked(name, Experiment.model_validate(apply_grid_point(base, point)), point)


#: This process's validated trials: key of (sweep name, base JSON, grid point) -> (label,
#: experiment), filled by ``trial_specs`` from the sweep's expansion.
_VALIDATED: dict[str, tuple[str, Experiment]] = {}


def _trial_key(name: str, base_json: str, point: dict[str, Any]) -> str:
    return json.dumps([name, base_json, point], sort_keys=True)


def trial_specs(sweep: Sweep) -> list[dict[str, Any]]:
    """Every grid point as ``{"label", "point", "experiment"}`` (experiment as JSON data),
    from the sweep's expansion (``Sweep.grid_points``: validated once, at load time)."""
    base_json = json.dumps(sweep.base)  # as the driver passes it to the trials
    specs = []
    for point, experiment in sweep.grid_points():
        label, tracked = _tracked(sweep.name, experiment, point)
        _VALIDATED[_trial_key(sweep.name, base_json, point)] = (label, tracked)
        specs.append({"label": label, "point": point,
                      "experiment": tracked.model_dump(mode="json")})
    return specs


def specs_digest(specs: list[dict[str, Any]]) -> str:
    return hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest()[:16]


def trial_experiment(config: dict[str, Any], sweep: dict[str, Any]) -> tuple[str, Experiment]:
    """A Tune trial's experiment and label: its config is the grid point (one key per axis,
    so Tune's progress table has a column per axis and its per-trial config box stays two
    readable rows); ``sweep`` is the sweep's metadata (name, base as JSON, axes), passed to
    the trials with ``tune.with_parameters`` rather than in the config."""
    point = {path: config[path] for path in sweep["axes"]}
    known = _VALIDATED.get(_trial_key(sweep["name"], sweep["base"], point))
    if known is not None:  # the driver: validated when the sweep was loaded
        return known
    return point_experiment(sweep["name"], json.loads(sweep["base"]), point)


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
