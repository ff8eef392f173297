"""Loading experiment and sweep files: YAML -> validated models, with every error reported
as ``file:line: field.path: message`` before Ray or MLflow start; ``--set`` overrides."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Union

import yaml
from pydantic import ValidationError

from lle_service.config.errors import ConfigError, format_validation_error
from lle_service.config.schema import Experiment
from lle_service.config.sweep import Sweep, expand_sweep, set_path


def _line_index(node: yaml.Node, path: tuple = ()) -> dict[tuple, int]:
    """Map each key path of a composed YAML document to its 1-based line number."""
    index = {path: node.start_mark.line + 1}
    if isinstance(node, yaml.MappingNode):
        for key_node, value_node in node.value:
            key = path + (key_node.value,)
            index.update(_line_index(value_node, key))
            index[key] = key_node.start_mark.line + 1
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            index.update(_line_index(item, path + (str(i),)))
    return index


def _is_sweep(data: dict[str, Any]) -> bool:
    return "base" in data or "grid" in data


def parse_config(
    data: Any, *, source: str = "<config>", lines: dict[tuple, int] | None = None
) -> Union[Experiment, Sweep]:
    """Validate a parsed mapping as an experiment or (if it has base/grid) a sweep."""
    if not isinstance(data, dict):
        raise ConfigError([f"{source}: expected a mapping at the top level, got {type(data).__name__}"])
    model = Sweep if _is_sweep(data) else Experiment
    try:
        config = model.model_validate(data)
    except ValidationError as err:
        errors = format_validation_error(err, source=source, lines=lines)
        if model is Sweep and isinstance(data.get("base"), dict):
            # Also report the base experiment's own problems with their lines.
            try:
                Experiment.model_validate(data["base"])
            except ValidationError as base_err:
                errors += format_validation_error(
                    base_err, source=source, lines=lines, prefix="base"
                )
        raise ConfigError(errors) from None
    if isinstance(config, Sweep):
        _, errors = expand_sweep(config, source=source)
        if errors:
            # Point at the grid line where we can; the message names the field.
            raise ConfigError(errors)
    return config


def load_config(path: str | Path) -> Union[Experiment, Sweep]:
    """Load and validate an experiment or sweep YAML file; raises ConfigError."""
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ConfigError([f"{source}: cannot read: {err.strerror}"]) from None
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{source}:{mark.line + 1}" if mark else source
        raise ConfigError([f"{where}: invalid YAML: {getattr(err, 'problem', err)}"]) from None
    lines = _line_index(node) if node is not None else {}
    return parse_config(data, source=source, lines=lines)


def load_experiment(path: str | Path) -> Experiment:
    config = load_config(path)
    if not isinstance(config, Experiment):
        raise ConfigError([f"{path}: is a sweep file; use `lle-service sweep` for it"])
    return config


def apply_overrides(experiment: Experiment, overrides: list[str]) -> Experiment:
    """Apply ``dotted.path=value`` overrides (values parsed as YAML) and re-validate."""
    data = experiment.model_dump(mode="json")
    for item in overrides:
        if "=" not in item:
            raise ConfigError([f"--set {item!r}: expected dotted.path=value"])
        path, raw = item.split("=", 1)
        set_path(data, path.strip(), yaml.safe_load(raw))
    try:
        return Experiment.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source="--set")) from None
