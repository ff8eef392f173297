"""Plugins: the environments and methods other installed packages add, found by entry point.

A package adds environments and methods by declaring entry points in its ``pyproject.toml``
(the way Gymnasium and Stable-Baselines3 find third-party code), so ``pip install my-method``
is all it takes::

    [project.entry-points."lle_service.methods"]
    my_method = "my_method:METHOD"          # name = the `method:` value it registers
    [project.entry-points."lle_service.envs"]
    my_tasks = "my_tasks:ENV_SPECS"          # an EnvSpec, an iterable of them, or a callable

Built-in methods and envs are registered by the same ``register_*`` functions from tables in
this package (``lle_service/config/methods.py``, ``lle_service/envs/registry.py``), not by
entry points of our own distribution: a Ray job runs the service from a copied working_dir
that is not an installed distribution, where our own entry points would not exist.

Entry points are read only when a name is not built in, or when everything is listed: an
installed plugin costs nothing when it is not used. Every failure (a plugin that does not
import, registers a name twice, or returns the wrong kind of object) is a `PluginError`
whose message is one line naming the plugin (distribution and entry point) and the problem.

Standard library only: the config layer and every ``--help`` import it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Any

ENV_GROUP = "lle_service.envs"
METHOD_GROUP = "lle_service.methods"
#: Where a built-in comes from, in listings.
BUILTIN_PACKAGE = "lle-service"


class PluginError(ValueError):
    """A plugin could not be loaded or registered: one line naming it and what is wrong."""


@dataclass(frozen=True)
class Plugin:
    """One entry point of an installed distribution."""

    group: str
    name: str
    value: str
    package: str

    @property
    def label(self) -> str:
        """``package:name`` as error lines and listings name it."""
        return f"{self.package}:{self.name}"


@functools.lru_cache(maxsize=None)
def plugins(group: str) -> tuple[Plugin, ...]:
    """The entry points of ``group`` in every installed distribution (read once a process).

    A distribution installed twice on ``sys.path`` (e.g. editable and regular) lists its
    entry points twice; those are one plugin, not a name clash."""
    found: dict[tuple[str, str, str], Plugin] = {}
    for ep in entry_points(group=group):
        package = ep.dist.name if ep.dist is not None else "?"
        found.setdefault((ep.name, ep.value, package),
                         Plugin(group=group, name=ep.name, value=ep.value, package=package))
    return tuple(found.values())


def load(plugin: Plugin) -> Any:
    """Import the object ``plugin`` points at; any failure is one `PluginError` line."""
    try:
        return EntryPoint(plugin.name, plugin.value, plugin.group).load()
    except Exception as err:  # a plugin's import can raise anything: report, never crash
        detail = str(err).strip().splitlines()[0] if str(err).strip() else ""
        raise PluginError(
            f"plugin {plugin.label} ({plugin.group} = {plugin.value!r}) failed to load: "
            f"{type(err).__name__}{': ' + detail if detail else ''}"
        ) from None


def clear_cache() -> None:
    """Forget the entry points read so far (after installing a package in this process)."""
    plugins.cache_clear()
