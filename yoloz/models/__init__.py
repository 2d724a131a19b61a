"""Model components and the detector; importing this package registers every component."""

from yoloz.models import backbones, heads, necks  # noqa: F401  (fills the registries)
from yoloz.models.builder import (
    build_model,
    build_model_from_config,
    check_img_size,
    component_configs,
    component_plugins,
    list_models,
    model_config,
    require_plugins,
    size_divisibility,
)
from yoloz.models.detector import Detector
from yoloz.models.summary import model_summary
from yoloz.models.transfer import init_from, load_matching
from yoloz.models.yolov5_import import import_yolov5, read_yolov5

__all__ = [
    "Detector",
    "build_model",
    "build_model_from_config",
    "check_img_size",
    "component_configs",
    "component_plugins",
    "import_yolov5",
    "init_from",
    "list_models",
    "load_matching",
    "model_config",
    "model_summary",
    "read_yolov5",
    "require_plugins",
    "size_divisibility",
]
