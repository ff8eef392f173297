"""The one good entry point of the package: its env must stay usable beside the broken ones."""

from lle_broken_envs._pendulum import pendulum

SPEC = pendulum("FinePendulum-v1")
