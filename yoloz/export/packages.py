"""Optional runtime packages: imported on use, with a one-line error naming the pip extra."""

from __future__ import annotations

import importlib
from typing import Any

from yoloz.errors import ConfigError

#: The pip extra that installs each backend's runtime package.
EXTRAS = {"onnxruntime": "onnx", "openvino": "openvino", "tensorrt": "tensorrt"}


def require_package(module: str, backend: str) -> Any:
    """Imports a runtime package or raises a one-line error naming the extra to install.

    Raises:
        ConfigError: If the package is not installed.
    """
    try:
        return importlib.import_module(module)
    except ImportError:
        extra = EXTRAS.get(backend, backend)
        hint = (
            "install TensorRT from NVIDIA's wheels (pip install tensorrt) on a CUDA machine"
            if backend == "tensorrt"
            else f'pip install "yoloz[{extra}]"'
        )
        raise ConfigError(f"backend {backend} needs the {module} package: {hint}") from None
