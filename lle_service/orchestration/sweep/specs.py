"""Grid points -> Tune trial specs: labels, experiments, placement-group resources."""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import re
from typing import Any, Callable

from lle_service.config import (
    VARIANTS_AXIS,
    Experiment,
    Sweep,
    apply_grid_point,
    sweep_axes,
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


def point_experiment(name: str, base: dict[str, Any], point: dict[str, Any]
                     ) -> tuple[str, Experiment]:
    """The experiment of one grid point (``point``: axis -> value) and its label; it is
    tracked in the MLflow experiment ``name`` (the sweep's), named by the label."""
    experiment = Experiment.model_validate(apply_grid_point(base, point))
    label = point_label(experiment, point)
    tracking = experiment.tracking.model_copy(
        update={"experiment": name, "run_name": experiment.tracking.run_name or label})
    return label, experiment.model_copy(update={"tracking": tracking})


def trial_specs(sweep: Sweep) -> list[dict[str, Any]]:
    """Every grid point as ``{"label", "point", "experiment"}`` (experiment as JSON data);
    the file must have passed ``Sweep.expand`` (which reports every error at once)."""
    axes = sweep_axes(sweep)
    specs = []
    for combo in itertools.product(*(values for _, values in axes)):
        point = {path: value for (path, _), value in zip(axes, combo)}
        label, experiment = point_experiment(sweep.name, sweep.base, point)
        specs.append({"label": label, "point": point,
                      "experiment": experiment.model_dump(mode="json")})
    return specs


def specs_digest(specs: list[dict[str, Any]]) -> str:
    return hashlib.sha256(json.dumps(specs, sort_keys=True).encode()).hexdigest()[:16]


def trial_experiment(config: dict[str, Any]) -> tuple[str, Experiment]:
    """A Tune trial's experiment and label, from its config: the grid point (one key per
    axis, so Tune's progress table has a column per axis) on the sweep's base."""
    sweep = config["sweep"]
    point = {path: config[path] for path in sweep["axes"]}
    return point_experiment(sweep["name"], json.loads(sweep["base"]), point)


def trial_resources(cpus: float, gpus: float) -> Callable[[dict[str, Any]], Any]:
    """A trial's placement group: the trial process (cpus, gpus) plus one 1-CPU bundle per
    remote env runner (RLlib's env runners ask for ``num_cpus_per_env_runner=1``; Tune's
    placement group captures them)."""

    def resources(config: dict[str, Any]):
        from ray.tune import PlacementGroupFactory

        head = {"CPU": cpus}
        if gpus:
            head["GPU"] = gpus
        runners = trial_experiment(config)[1].sac.num_env_runners
        return PlacementGroupFactory([head] + [{"CPU": 1.0}] * runners)

    return resources


def trial_name(trial: Any) -> str:
    return trial_experiment(trial.config)[0]


def trial_dirname(trial: Any) -> str:
    label = re.sub(r"[^A-Za-z0-9_.=-]", "_", trial_name(trial))
    return f"{label[:100]}_{trial.trial_id}"
