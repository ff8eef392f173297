"""The configuration layer: schema, sweeps, loading and the method table.

Everything a user writes in an experiment or sweep file is validated here, completely and
before Ray or MLflow start. The modules, bottom up:

* ``methods``: the methods an experiment can name (built in and installed) and what
  each changes;
* ``schema``: the experiment models (every field documented in one place);
* ``search``: a sweep's sampled hyperparameters (distributions, searcher) and its
  early-stopping scheduler;
* ``sweep``: the sweep model and its expansion into experiments;
* ``errors``: ``ConfigError`` and the one-line error format (bounded, secrets scrubbed);
* ``yaml_io``: reading a config file and its YAML as hostile input (kind, size, encoding,
  depth, alias expansion, keys written twice);
* ``resources``: whether this machine's memory can serve a config;
* ``loading``: YAML files and ``--set`` overrides -> validated models.

This package imports no torch, Ray, MLflow or matplotlib (``lle-service validate`` is fast).
"""

from lle_service.config.errors import ConfigError, format_validation_error
from lle_service.config.loading import (
    apply_overrides,
    load_config,
    load_experiment,
    parse_config,
)
from lle_service.config.methods import (
    BUILTIN_METHODS,
    METHODS,
    MethodSpec,
    get_method,
    known_methods,
)
from lle_service.config.schema import (
    PROTOCOL_PRESETS,
    AuxiliarySettings,
    EnvSelection,
    EvalSettings,
    Experiment,
    LLESettings,
    Protocol,
    SACSettings,
    StopCriteria,
    TrackingSettings,
)
from lle_service.config.search import Distribution, SweepScheduler, SweepSearch
from lle_service.config.sweep import (
    DEFAULT_MAX_TRIALS,
    VARIANTS_AXIS,
    Sweep,
    SweepCheckpointing,
    SweepGrid,
    TrialResources,
    apply_grid_point,
    sweep_axes,
)

__all__ = [
    "BUILTIN_METHODS",
    "DEFAULT_MAX_TRIALS",
    "METHODS",
    "PROTOCOL_PRESETS",
    "VARIANTS_AXIS",
    "AuxiliarySettings",
    "ConfigError",
    "Distribution",
    "EnvSelection",
    "EvalSettings",
    "Experiment",
    "LLESettings",
    "MethodSpec",
    "Protocol",
    "SACSettings",
    "StopCriteria",
    "Sweep",
    "SweepCheckpointing",
    "SweepGrid",
    "SweepScheduler",
    "SweepSearch",
    "TrackingSettings",
    "TrialResources",
    "apply_grid_point",
    "apply_overrides",
    "format_validation_error",
    "get_method",
    "known_methods",
    "load_config",
    "load_experiment",
    "parse_config",
    "sweep_axes",
]
