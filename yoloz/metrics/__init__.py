"""Evaluation metrics, one file each: size-binned COCO mAP, P/R at best F1, confusion matrix."""

from yoloz.metrics.best_f1 import precision_recall_at_best_f1
from yoloz.metrics.confusion import DetectionConfusionMatrix
from yoloz.metrics.size_binned_map import SizeBinnedMAP

__all__ = ["DetectionConfusionMatrix", "SizeBinnedMAP", "precision_recall_at_best_f1"]
