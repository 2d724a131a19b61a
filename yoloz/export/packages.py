"""Optional runtime packages: imported on use, with a one-line error naming the pip extra."""

from __future__ import annotations

import importlib
from typing import Any

from yoloz.errors import ConfigError
from yoloz.export.formats import BACKENDS


def require_package(module: str, backend: str) -> Any:
    """Imports a runtime package or raises a one-line error naming the extra to install.

    Raises:
        ConfigError: If the package is not installed.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        extra = BACKENDS[backend].extra if backend in BACKENDS else backend
        hint = (
            f'pip install "yoloz[{extra}]"'
            if extra
            else f"install {module} from its vendor's wheels (pip install {module}) on a CUDA "
            "machine"
        )
        raise ConfigError(f"backend {backend} needs the {module} package: {hint}") from None
