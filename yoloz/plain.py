"""Plain values: what checkpoints, run files and config nodes are converted to before storing.

Checkpoints must only hold what ``torch.load(weights_only=True)`` accepts, and run files (YAML,
JSON) only what their writers accept, so everything yoloz stores goes through `to_plain`
first. This module imports nothing of PyTorch, NumPy or OmegaConf: a value of one of those
libraries can only exist once the library is imported, so `to_plain` looks the library up in
``sys.modules`` when it meets such a value. The command-line checks (before PyTorch loads) and
the schema use it as freely as the training code.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["to_plain"]


def _omegaconf_container(value: Any) -> Any:
    """A resolved plain container of an OmegaConf node; any other value unchanged."""
    omegaconf = sys.modules.get("omegaconf")
    if omegaconf is not None and isinstance(value, omegaconf.DictConfig | omegaconf.ListConfig):
        return omegaconf.OmegaConf.to_container(value, resolve=True)
    return value


def _array_value(value: Any) -> tuple[bool, Any]:
    """``(True, plain)`` for a tensor or a NumPy array or scalar, else ``(False, value)``."""
    numpy = sys.modules.get("numpy")
    if numpy is not None:
        if isinstance(value, numpy.generic):
            return True, value.item()
        if isinstance(value, numpy.ndarray):
            return True, value.tolist()
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        return True, value.item() if value.numel() == 1 else value.tolist()
    return False, value


def to_plain(value: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """Converts a value into plain Python containers, numbers and strings.

    Conversions: OmegaConf containers are resolved; mappings become dicts with string keys,
    lists and tuples become lists (recursively); NumPy scalars become Python numbers and NumPy
    arrays nested lists; a one-element tensor becomes a number, any other tensor nested lists;
    paths become strings. ``None``, booleans, numbers and strings stay as they are.

    Args:
        value: The value to convert.
        default: Applied to any other object (e.g. ``str`` for JSON); None leaves such objects
            unchanged.

    Returns:
        The plain value.
    """
    value = _omegaconf_container(value)
    converted, plain = _array_value(value)  # first: numpy.float64 is a float too
    if converted:
        return plain
    if value is None or isinstance(value, bool | int | float | str):
        return value
    if isinstance(value, Mapping):
        return {str(k): to_plain(v, default) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_plain(v, default) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value if default is None else default(value)
