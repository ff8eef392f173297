"""What every command prints for a user's mistake, and its exit code; below the command line
and the layers' command modules, so those use it without importing the layer above them.
Standard library only: command modules import it at module level (``--help`` stays
instant)."""

from __future__ import annotations

import sys

#: The exit code of a user's mistake (a bad config, an unreachable tracking server).
USAGE_ERROR = 2


def print_config_errors(errors: list[str]) -> int:
    """Print a ConfigError's lines to stderr; the exit code of a user's mistake."""
    for line in errors:
        print(line, file=sys.stderr)
    return USAGE_ERROR
