"""Entry points registering names that exist: a built-in one, and one of lle-test-envs."""

from lle_broken_envs._pendulum import pendulum

BUILTIN_NAME = [pendulum("Pendulum-v1"), pendulum("AlsoFromBuiltinName-v0")]
TAKEN_NAME = pendulum("FlakyPendulum-v1")
