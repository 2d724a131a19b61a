"""Plugins: a team's own components and config presets, from its own package.

A plugin is a Python module that registers components with the registries' decorators
(``@NECKS.register("mynet")``). It reaches every command through one of two doors:

- an entry point of the group `ENTRY_POINT_GROUP` (``yoloz.plugins``) naming the module, in the
  plugin package's metadata; the registries import every such module on their first use
  (`load_entry_points`), after yoloz's own components;
- the config key `CONFIG_KEY` (``plugins: [mylab.necks]``), a list of module names a command
  imports before it builds anything, in every job of a sweep too (`import_plugins`).

A plugin's presets (``conf/model/mynet_n.yaml``, experiments) live in a package of its own and
reach Hydra through its search path: the entry point group `SEARCHPATH_GROUP`
(``yoloz.searchpath``) names the package (``mylab.conf`` becomes ``pkg://mylab.conf``), or,
without packaging, Hydra's own ``hydra.searchpath=[pkg://mylab.conf]`` (`searchpath`).

Errors name the plugin: a module that fails to import is one `PluginError` line naming it and
the cause, and `importing` tells the registries which plugin registers a name, so a name
registered twice names both owners and a checkpoint names the plugin its components need.
This module imports nothing of PyTorch or Hydra: reading the entry points is metadata only.
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterable, Iterator
from importlib import metadata
from typing import Any

from yoloz.errors import ConfigError, YolozError

__all__ = [
    "CONFIG_KEY",
    "ENTRY_POINT_GROUP",
    "SEARCHPATH_GROUP",
    "PluginError",
    "import_plugin",
    "import_plugins",
    "importing",
    "is_builtin",
    "load_entry_points",
    "searchpath",
]

#: The entry point group whose entries name plugin modules (imported on first registry use).
ENTRY_POINT_GROUP = "yoloz.plugins"
#: The entry point group whose entries name config packages (added to Hydra's search path).
SEARCHPATH_GROUP = "yoloz.searchpath"
#: The config key listing plugin modules to import before anything is built.
CONFIG_KEY = "plugins"
#: The owner of yoloz's own components.
BUILTIN = "yoloz"

#: Plugin modules being imported, innermost last (the owner of what registers meanwhile).
_loading: list[str] = []
#: Whether the entry points were imported, and the error to raise again if that failed.
_entry_points_loaded = False
_entry_point_error: YolozError | None = None


class PluginError(ConfigError):
    """A plugin module cannot be imported, or a checkpoint needs a plugin that is missing."""


def importing() -> str | None:
    """The plugin module whose import is running (None outside a plugin's import)."""
    return _loading[-1] if _loading else None


def is_builtin(owner: str) -> bool:
    """Whether a component's owner (a module name) is yoloz itself."""
    return owner == BUILTIN or owner.startswith(f"{BUILTIN}.")


@contextlib.contextmanager
def _owning(module: str) -> Iterator[None]:
    """Marks ``module`` as the owner of the registrations made inside the block."""
    _loading.append(module)
    try:
        yield
    finally:
        _loading.pop()


def _cause(exc: BaseException) -> str:
    """An exception as one line: ``ModuleNotFoundError: No module named 'mylab'``."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def import_plugin(module: str, door: str = f"{CONFIG_KEY}:") -> None:
    """Imports one plugin module; its registrations are owned by ``module``.

    Args:
        module: The module's dotted name (``mylab.necks``).
        door: How the plugin was named, for the error (``plugins:`` or the entry point).

    Raises:
        PluginError: ``plugin mylab.necks (plugins:) failed to import: ModuleNotFoundError:
            No module named 'mylab'``. An error of yoloz's own raised by the import (a name
            registered twice) passes unchanged: it names the plugin already.
    """
    name = str(module).strip()
    if not name:
        raise PluginError(f"plugin {module!r} ({door}): a module name is required")
    with _owning(name):
        try:
            importlib.import_module(name)
        except YolozError:
            raise
        except Exception as exc:  # noqa: BLE001 - any failure of a user's module is one line
            raise PluginError(f"plugin {name} ({door}) failed to import: {_cause(exc)}") from exc


def import_plugins(modules: Iterable[str] | str | None) -> list[str]:
    """Imports the plugin modules a config lists under `CONFIG_KEY` (each once; in order).

    Args:
        modules: Module names (``["mylab.necks"]``), one name, or None for none.

    Returns:
        The module names.

    Raises:
        PluginError: For the first module that fails to import.
    """
    if modules is None:
        return []
    names = [modules] if isinstance(modules, str) else [str(m) for m in modules]
    for name in names:
        import_plugin(name, f"{CONFIG_KEY}:")
    return names


def _entry_points(group: str) -> list[metadata.EntryPoint]:
    """The installed entry points of ``group``, sorted by name (one per name and value)."""
    found = {(ep.name, ep.value): ep for ep in metadata.entry_points(group=group)}
    return [found[key] for key in sorted(found)]


def _door(entry_point: metadata.EntryPoint) -> str:
    """``entry point mylab of mylab-tools`` (the distribution named when it is known)."""
    dist: Any = getattr(entry_point, "dist", None)
    owner = f" of {dist.name}" if dist is not None and getattr(dist, "name", None) else ""
    return f"entry point {entry_point.name}{owner}"


def load_entry_points() -> None:
    """Imports the module of every `ENTRY_POINT_GROUP` entry point (once per process).

    The registries call it on their first use; a later call does nothing, or raises the first
    call's error again.

    Raises:
        PluginError: For the first plugin module that fails to import (or the registry's error
            for a name it registers twice).
    """
    global _entry_points_loaded, _entry_point_error
    if _entry_point_error is not None:
        raise _entry_point_error
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    for entry_point in _entry_points(ENTRY_POINT_GROUP):
        try:
            import_plugin(entry_point.module, _door(entry_point))
        except YolozError as exc:
            _entry_point_error = exc
            raise


def searchpath() -> list[str]:
    """The config packages the installed plugins declare, as Hydra search path entries.

    Each `SEARCHPATH_GROUP` entry point names a package holding config groups (``mylab.conf``,
    with ``model/mynet_n.yaml``); it becomes ``pkg://mylab.conf``. Nothing is imported.
    """
    paths = [f"pkg://{ep.value.strip()}" for ep in _entry_points(SEARCHPATH_GROUP)]
    return list(dict.fromkeys(paths))
