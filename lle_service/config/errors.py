"""Config errors: one line per problem, ``file:line: field.path: message (got value)``."""

from __future__ import annotations

from pydantic import ValidationError


class ConfigError(ValueError):
    """A config file failed to load; ``errors`` holds one line per problem."""

    def __init__(self, errors: list[str]):
        self.errors = errors
        super().__init__("\n".join(errors))


def format_validation_error(
    err: ValidationError,
    *,
    source: str,
    lines: dict[tuple, int] | None = None,
    prefix: str | None = None,
) -> list[str]:
    """One ``file:line: field.path: message (got value)`` line per pydantic error."""
    out = []
    for e in err.errors():
        loc = [str(p) for p in e["loc"] if not str(p).startswith("function-")]
        full = ([prefix] if prefix else []) + loc
        line = None
        if lines:
            probe = tuple(full)
            while probe and probe not in lines:
                probe = probe[:-1]
            line = lines.get(probe)
        where = f"{source}:{line}" if line else source
        field = ".".join(full) or "<top level>"
        msg = e["msg"].removeprefix("Value error, ")
        got = ""
        if e["type"] not in ("missing",) and "input" in e and not isinstance(
            e["input"], dict
        ):
            got = f" (got {e['input']!r})"
        out.append(f"{where}: {field}: {msg}{got}")
    return out
