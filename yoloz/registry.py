"""Name-to-class registries for model components.

A registry is a small dict-backed mapping filled by a decorator::

    @BACKBONES.register("cspdarknet")
    class CSPDarknet(nn.Module): ...

Duplicate names raise, and an unknown name raises with the closest matches and the full
list of registered names, so a typo in a config never surfaces as a bare ``KeyError``.
Each registry names the package whose import registers its components (`yoloz.models`) and
imports it on its first use, so registration never depends on what a user happened to import,
and ``import yoloz`` stays free of PyTorch until a model is needed.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

from yoloz.errors import YolozError

T = TypeVar("T")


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
        self._filled = package is None

    def _registered(self) -> dict[str, Callable[..., Any]]:
        """The registered items, once `package` has been imported (its modules register)."""
        if not self._filled:
            self._filled = True  # first: the package's own registrations come back here
            importlib.import_module(str(self.package))
        return self._items

    def register(self, name: str) -> Callable[[T], T]:
        """Returns a decorator that registers a class or factory under ``name``.

        Raises:
            RegistryError: If ``name`` is already registered.
        """

        def decorator(obj: T) -> T:
            if name in self._registered():
                raise RegistryError(
                    f"{self.kind} {name!r} is already registered "
                    f"(by {self._items[name].__module__}.{self._items[name].__qualname__})"
                )
            self._items[name] = obj  # type: ignore[assignment]
            return obj

        return decorator

    def get(self, name: str) -> Callable[..., Any]:
        """Returns the constructor registered under ``name``.

        Raises:
            RegistryError: If ``name`` is unknown; the message lists close matches and all names.
        """
        try:
            return self._registered()[name]
        except KeyError:
            raise RegistryError(self._unknown_message(name)) from None

    def build(self, name: str, **kwargs: Any) -> Any:
        """Constructs the component registered under ``name`` with ``kwargs``."""
        return self.get(name)(**kwargs)

    def names(self) -> list[str]:
        """Returns the registered names, sorted."""
        return sorted(self._registered())

    def _unknown_message(self, name: str) -> str:
        close = difflib.get_close_matches(str(name), self._registered(), n=3, cutoff=0.5)
        hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
        return f"unknown {self.kind} {name!r}.{hint} Registered: {', '.join(self.names())}"

    def __contains__(self, name: object) -> bool:
        return name in self._registered()

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._registered())

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {self.names()})"


#: The component package: importing it registers every backbone, neck and head.
COMPONENTS = "yoloz.models"

BACKBONES = Registry("backbone", COMPONENTS)
NECKS = Registry("neck", COMPONENTS)
HEADS = Registry("head", COMPONENTS)
