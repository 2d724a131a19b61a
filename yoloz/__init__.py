"""yoloz: YOLOv5 with swappable backbones, necks and heads for small-object detection.

``import yoloz`` is light: PyTorch loads on first use of the models, so the commands answer
``--help`` and argument errors without it. The registries see every component whatever the
caller imported: their first lookup imports `yoloz.models`, which registers them all, and so does
first access to ``yoloz.build_model``, ``yoloz.list_models``, ``yoloz.model_summary`` or
``yoloz.models``. ``yoloz.Predictor`` (from `yoloz.inference`) and its ``Detections`` (from
`yoloz.detections`) are imported on first use too: OpenCV and torchvision load only for a caller
that detects. The export subpackage is ``yoloz.export`` (``from yoloz.export import export``),
also imported on first use.
"""

import importlib
from typing import TYPE_CHECKING, Any

from yoloz.registry import BACKBONES, HEADS, NECKS, Registry, RegistryError

if TYPE_CHECKING:
    from yoloz import models
    from yoloz.detections import Detections
    from yoloz.inference import Predictor
    from yoloz.models import build_model, list_models, model_summary

__version__ = "0.1.0"

_LAZY = {
    "Detections": "yoloz.detections",
    "Predictor": "yoloz.inference",
    "build_model": "yoloz.models",
    "list_models": "yoloz.models",
    "model_summary": "yoloz.models",
}


def __getattr__(name: str) -> Any:
    """Imports the models, inference and export APIs on first access (PEP 562)."""
    if name in ("export", "models"):  # subpackages: yoloz.export.export(ckpt=..., format=...)
        return importlib.import_module(f"yoloz.{name}")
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
    "models",
]
