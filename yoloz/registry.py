"""Name-to-class registries: model components, evaluation metrics, Lightning callbacks.

A registry is a small dict-backed mapping filled by a decorator::

    @BACKBONES.register("cspdarknet")
    class CSPDarknet(nn.Module): ...

Duplicate names raise, and an unknown name raises with the closest matches and the full
list of registered names, so a typo in a config never surfaces as a bare ``KeyError``.
Each registry names the package whose import registers its components (`yoloz.models`) and
imports it on its first use, then the plugins of the ``yoloz.plugins`` entry points
(`yoloz.plugins.load_entry_points`), so registration never depends on what a user happened to
import, and ``import yoloz`` stays free of PyTorch until a model is needed. Each name keeps its
owner (`Registry.owner`): the plugin module whose import registered it, or the module of the
registered object; a name registered twice names both owners.

`METRICS` holds the metrics the size-binned mAP callback runs beside its own (the protocol and
the checks are in `yoloz.metrics.base`), `CALLBACKS` the Lightning callbacks a config may name
with ``name:`` instead of ``_target_`` (`yoloz.tasks.build.instantiate_group`).
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from yoloz.errors import YolozError
from yoloz.plugins import importing, is_builtin, load_entry_points

T = TypeVar("T")

#: Component packages being imported by a registry's first use (their registrations go in
#: without importing them again, and the plugins wait until they are complete).
_IMPORTING: set[str] = set()


class RegistryError(YolozError, KeyError):
    """Raised for duplicate or unknown names; the message names the valid choices."""

    def __str__(self) -> str:  # KeyError quotes its message; show it plainly instead.
        return str(self.args[0]) if self.args else ""


class Registry:
    """A named collection of component constructors.

    Args:
        kind: What the registry holds, used in error messages (e.g. ``"backbone"``).
        package: The package whose import registers the components (imported by name, once, on
            the registry's first use); None for a registry filled by its caller alone.
    """

    def __init__(self, kind: str, package: str | None = None) -> None:
        self.kind = kind
        self.package = package
        self._items: dict[str, Callable[..., Any]] = {}
        self._owners: dict[str, str] = {}
        self._filled = package is None

    def _registered(self) -> dict[str, Callable[..., Any]]:
        """The registered items, once `package` and the entry points' plugins are imported."""
        if self._filled or self.package in _IMPORTING:
            return self._items  # the package's own registrations come back here
        _IMPORTING.add(str(self.package))
        try:
            importlib.import_module(str(self.package))
        finally:
            _IMPORTING.discard(str(self.package))
        self._filled = True
        load_entry_points()
        return self._items

    def register(self, name: str) -> Callable[[T], T]:
        """Returns a decorator that registers a class or factory under ``name``.

        Raises:
            RegistryError: If ``name`` is already registered.
        """

        def decorator(obj: T) -> T:
            return self.add(name, obj, _owner_of(obj))

        return decorator

    def add(self, name: str, obj: T, owner: str) -> T:
        """Registers ``obj`` under ``name``, owned by ``owner`` (a module name); returns it.

        Raises:
            RegistryError: If ``name`` is already registered (naming both owners).
        """
        # yoloz's own registrations happen while its packages are imported, perhaps by an
        # import that is no registry's first use: filling the registry then would import
        # the plugins while those packages are incomplete (a plugin importing them fails)
        known = self._items if is_builtin(owner) else self._registered()
        if name in known:
            raise RegistryError(
                f"{self.kind} {name!r} is already registered by "
                f"{_described(self._owners[name], self._items[name])}; "
                f"{_described(owner, obj)} registers it again"
            )
        self._items[name] = obj  # type: ignore[assignment]
        self._owners[name] = owner
        return obj

    def get(self, name: str) -> Callable[..., Any]:
        """Returns the constructor registered under ``name``.

        Raises:
            RegistryError: If ``name`` is unknown; the message lists close matches and all names.
        """
        try:
            return self._registered()[name]
        except KeyError:
            raise RegistryError(self._unknown_message(name)) from None

    def owner(self, name: str) -> str:
        """The module that registered ``name``: a plugin module, or the object's own module.

        Raises:
            RegistryError: If ``name`` is unknown.
        """
        self.get(name)
        return self._owners[name]

    def build(self, name: str, **kwargs: Any) -> Any:
        """Constructs the component registered under ``name`` with ``kwargs``."""
        return self.get(name)(**kwargs)

    def names(self) -> list[str]:
        """Returns the registered names, sorted."""
        return sorted(self._registered())

    def in_order(self) -> list[str]:
        """Returns the registered names in the order they were registered."""
        return list(self._registered())

    def _unknown_message(self, name: str) -> str:
        close = difflib.get_close_matches(str(name), self._registered(), n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        names = ", ".join(self.names()) or "none"
        return f"unknown {self.kind} {name!r}.{hint} Registered: {names}"

    def __contains__(self, name: object) -> bool:
        return name in self._registered()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._registered())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"


def _owner_of(obj: object) -> str:
    """Who registers ``obj``: yoloz for its own objects, else the plugin being imported, if any."""
    module = str(getattr(obj, "__module__", None) or "?")
    return module if is_builtin(module) else importing() or module


def _described(owner: str, obj: object) -> str:
    """``mylab.necks (mylab.blocks.MyNet)``; the class alone when it lives in its owner.

    An object without a name of its own (a table's row) is described by its owner alone.
    """
    if not hasattr(obj, "__qualname__"):
        return owner
    qualified = f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', '?')}"
    return qualified if qualified.rpartition(".")[0] == owner else f"{owner} ({qualified})"


#: The component package: importing it registers every backbone, neck and head.
COMPONENTS = "yoloz.models"

BACKBONES = Registry("backbone", COMPONENTS)
NECKS = Registry("neck", COMPONENTS)
HEADS = Registry("head", COMPONENTS)

#: The module whose import registers yoloz's own metrics (`yoloz.metrics.base`).
METRIC_COMPONENTS = "yoloz.metrics.base"
#: The package whose import registers yoloz's own callbacks by name.
CALLBACK_COMPONENTS = "yoloz.callbacks"

METRICS = Registry("metric", METRIC_COMPONENTS)
CALLBACKS = Registry("callback", CALLBACK_COMPONENTS)
