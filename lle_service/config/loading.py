"""Loading experiment and sweep files: YAML -> validated models, with every error reported
as ``file:line: field.path: message`` before Ray or MLflow start; ``--set`` overrides.

Order of the checks (the input is untrusted, so nothing expensive runs on it unchecked):
the file (``yaml_io``: kind, size, encoding), its YAML (depth, alias expansion, keys written
twice), the schema (every field), a sweep's grid (its size against ``max_trials`` before
expansion, then every grid point, once), and last what depends on the machine
(``resources``: memory).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Union

from pydantic import ValidationError

from lle_service.config.errors import ConfigError, field_part, format_validation_error
from lle_service.config.resources import check_memory
from lle_service.config.schema import Experiment
from lle_service.config.sweep import PathError, Sweep, set_path
from lle_service.config.yaml_io import parse_yaml, parse_yaml_value, read_config_text


def _is_sweep(data: dict[str, Any]) -> bool:
    return "base" in data or "grid" in data


def parse_config(
    data: Any,
    *,
    source: str = "<config>",
    lines: dict[tuple, int] | None = None,
    check_resources: bool = True,
) -> Union[Experiment, Sweep]:
    """Validate a parsed mapping as an experiment or (if it has base/grid) a sweep, whose
    grid is expanded and validated here, once; with ``check_resources``, also check that
    this machine's memory can hold it."""
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: expected a mapping at the top level, got "
                           f"{type(data).__name__}"])
    model = Sweep if _is_sweep(data) else Experiment
    try:
        config = model.model_validate(data)
    except ValidationError as err:
        errors = format_validation_error(err, source=source, lines=lines)
        base_reported = any(e["loc"][:1] == ("base",) for e in err.errors())
        if model is Sweep and isinstance(data.get("base"), dict) and not base_reported:
            # Also report the base experiment's own problems with their lines.
            try:
                Experiment.model_validate(data["base"])
            except ValidationError as base_err:
                errors += format_validation_error(
                    base_err, source=source, lines=lines, prefix="base"
                )
        raise ConfigError(errors) from None
    if isinstance(config, Sweep):
        config.grid_points(source=source, lines=lines)  # ConfigError listing every problem
    if check_resources:
        errors = check_memory(config, source=source, lines=lines)
        if errors:
            raise ConfigError(errors)
    return config


def load_config(
    path: str | Path, *, check_resources: bool = True
) -> Union[Experiment, Sweep]:
    """Load and validate an experiment or sweep YAML file; raises ConfigError."""
    source = str(path)
    text = read_config_text(path)
    data, lines = parse_yaml(text, source)
    return parse_config(data, source=source, lines=lines, check_resources=check_resources)


def load_experiment(path: str | Path) -> Experiment:
    config = load_config(path)
    if not isinstance(config, Experiment):
        raise ConfigError([f"{path}: is a sweep file; use `lle-service sweep` for it"])
    return config


def apply_overrides(
    experiment: Experiment, overrides: list[str], *, check_resources: bool = True
) -> Experiment:
    """Apply ``dotted.path=value`` overrides (values parsed as YAML, with the file's limits)
    and re-validate; every problem is one ``--set ...`` line of a ConfigError."""
    data = experiment.model_dump(mode="json")
    errors = []
    for item in overrides:
        path, sep, raw = item.partition("=")
        path = path.strip()
        if not sep or not path:
            errors.append(f"--set: expected dotted.path=value, e.g. stop.env_steps=2000 "
                          f"(got {item[:80]!r})")
            continue
        try:
            set_path(data, path, parse_yaml_value(raw, f"--set: {field_part(path)}"))
        except ConfigError as err:
            errors += err.errors
        except PathError as err:
            errors.append(f"--set: {field_part(path)}: {err}")
    if errors:
        raise ConfigError(errors)
    try:
        config = Experiment.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source="--set")) from None
    if check_resources:
        errors = check_memory(config, source="--set")
        if errors:
            raise ConfigError(errors)
    return config
