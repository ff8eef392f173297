"""An entry point whose module fails on import (a dependency that is not installed)."""

import lle_no_such_dependency  # noqa: F401

ENV_SPECS = ()
