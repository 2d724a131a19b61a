"""yoloz: YOLOv5 with swappable backbones, necks and heads for small-object detection.

``import yoloz`` registers every component, so ``yoloz.build_model`` and the registries
see all of them regardless of what else the caller imported. ``yoloz.Predictor`` (from
`yoloz.inference`) and its ``Detections`` (from `yoloz.detections`) are imported on first use:
OpenCV and torchvision load only for a caller that detects. The export subpackage is
``yoloz.export`` (``from yoloz.export import export``), also imported on first use.
"""

import importlib
from typing import TYPE_CHECKING, Any

from yoloz import models  # noqa: F401  (fills the registries)
from yoloz.models import build_model, list_models, model_summary
from yoloz.registry import BACKBONES, HEADS, NECKS, Registry, RegistryError

if TYPE_CHECKING:
    from yoloz.detections import Detections
    from yoloz.inference import Predictor

__version__ = "0.1.0"

_LAZY = {"Detections": "yoloz.detections", "Predictor": "yoloz.inference"}


def __getattr__(name: str) -> Any:
    """Imports the inference and export APIs on first access (PEP 562)."""
    if name == "export":  # the subpackage: yoloz.export.export(ckpt=..., format=...)
        return importlib.import_module("yoloz.export")
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'yoloz' has no attribute {name!r}")


__all__ = [
    "BACKBONES",
    "HEADS",
    "NECKS",
    "Detections",
    "Predictor",
    "Registry",
    "RegistryError",
    "__version__",
    "build_model",
    "export",
    "list_models",
    "model_summary",
]
