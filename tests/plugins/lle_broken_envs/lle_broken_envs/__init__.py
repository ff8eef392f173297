"""Test-only: an env plugin package with broken entry points (tests/test_env_plugins.py).

Importing it appends one line to the file named by ``LLE_BROKEN_ENVS_MARKER`` (if set), so a
test can tell whether lle-service read its entry points at all.
"""

import os

if os.environ.get("LLE_BROKEN_ENVS_MARKER"):
    with open(os.environ["LLE_BROKEN_ENVS_MARKER"], "a") as f:
        f.write(f"imported in {os.getpid()}\n")
