"""The child process that builds an env once for config validation (``gymnasium_ids._probe``).

``python -m lle_service.envs.probe MEMORY_BYTES``: limits its own address space to
``MEMORY_BYTES`` (RLIMIT_AS), reads ``{"name", "options"}`` as JSON on stdin, checks the
options, builds the env as training does (never steps it), and prints one line
``LLE_ENV_PROBE {...}`` with ``obs_dim``, ``action_dim`` and ``horizon``, or with
``error: {field, message}`` for a problem that names its field; anything else (a crash) is
the exit status and stderr.
"""

from __future__ import annotations

import json
import resource
import sys

from lle_service.envs.gymnasium_ids import RESULT_MARKER, EnvCheckError, build_once
from lle_service.envs.spec import UnknownEnvironmentError


def main() -> int:
    limit = int(sys.argv[1])
    try:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    except (ValueError, OSError):  # a platform without RLIMIT_AS: the timeout still bounds it
        pass
    request = json.loads(sys.stdin.read())
    try:
        result: dict = build_once(request["name"], request["options"])
    except EnvCheckError as err:
        result = {"error": {"field": err.field, "message": err.message}}
    except UnknownEnvironmentError as err:
        result = {"error": {"field": "name", "message": str(err)}}
    sys.stdout.write(f"\n{RESULT_MARKER}{json.dumps(result)}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
