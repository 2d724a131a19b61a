"""Model components and the detector; importing this package registers every component."""

from yoloz.models import backbones, heads, necks  # noqa: F401  (fills the registries)
from yoloz.models.builder import (
    build_model,
    build_model_from_config,
    component_configs,
    list_models,
    model_config,
    size_divisibility,
)
from yoloz.models.detector import Detector
from yoloz.models.summary import model_summary

__all__ = [
    "Detector",
    "build_model",
    "build_model_from_config",
    "component_configs",
    "list_models",
    "model_config",
    "model_summary",
    "size_divisibility",
]
