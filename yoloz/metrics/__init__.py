"""Evaluation metrics, one file each: size-binned COCO mAP, P/R at best F1, confusion matrix.

`yoloz.metrics.keys` names the size bins and result keys (nothing of yoloz or PyTorch
imported); `yoloz.metrics.base` is the protocol of the metrics registered in
`yoloz.registry.METRICS`, which the size-binned mAP callback runs beside its own. The metric
classes load on first use (PEP 562), so that readers of the key table alone (the report,
dataset statistics) do not import torchmetrics and the evaluator.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from yoloz.metrics.best_f1 import precision_recall_at_best_f1
    from yoloz.metrics.confusion import DetectionConfusionMatrix
    from yoloz.metrics.size_binned_map import SizeBinnedMAP

_LAZY = {
    "DetectionConfusionMatrix": "yoloz.metrics.confusion",
    "SizeBinnedMAP": "yoloz.metrics.size_binned_map",
    "precision_recall_at_best_f1": "yoloz.metrics.best_f1",
}


def __getattr__(name: str) -> Any:
    """Imports a metric's module on first access of the metric."""
    if name not in _LAZY:
        raise AttributeError(f"module 'yoloz.metrics' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value


__all__ = ["DetectionConfusionMatrix", "SizeBinnedMAP", "precision_recall_at_best_f1"]
