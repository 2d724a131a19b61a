"""Detection confusion matrix (classes plus background) as a torchmetrics Metric."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric
from torchvision.ops import box_iou

from yoloz.settings import DETECT, NMSSettings


class DetectionConfusionMatrix(Metric):
    """Counts of predicted class versus true class, with a background row and column.

    Per image, detections scoring at least ``conf_thres`` are matched one-to-one to ground
    truth boxes of any class, greedily by decreasing IoU among pairs with IoU above
    ``iou_thres``. A matched pair adds one to ``[predicted class, true class]``; an unmatched
    ground truth box to ``[background, true class]`` (missed); an unmatched detection to
    ``[predicted class, background]`` (false alarm). Background is index ``num_classes``.

    Args:
        num_classes: number of classes.
        settings: its ``conf_thres`` is the lowest detection score counted and its
            ``iou_thres`` the IoU a pair must exceed to match (default: detection's,
            `yoloz.settings.DETECT`, as YOLOv5's confusion matrix).
        **kwargs: passed to ``torchmetrics.Metric``.
    """

    is_differentiable = False
    full_state_update = False

    def __init__(
        self,
        num_classes: int,
        settings: NMSSettings = DETECT,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self.num_classes = int(num_classes)
        self.settings = settings
        size = self.num_classes + 1
        self.add_state(
            "matrix", default=torch.zeros(size, size, dtype=torch.long), dist_reduce_fx="sum"
        )

    def update(
        self, preds: Sequence[Mapping[str, Tensor]], target: Sequence[Mapping[str, Tensor]]
    ) -> None:
        """Adds a batch in the detection format of :class:`~yoloz.metrics.SizeBinnedMAP`.

        Args:
            preds: per image ``{"boxes": [n, 4] xyxy, "scores": [n], "labels": [n]}``.
            target: per image ``{"boxes": [m, 4] xyxy, "labels": [m]}``.
        """
        for pred, gt in zip(preds, target, strict=True):
            keep = torch.as_tensor(pred["scores"]).reshape(-1) >= self.settings.conf_thres
            det_boxes = torch.as_tensor(pred["boxes"]).reshape(-1, 4)[keep].float().cpu()
            det_labels = torch.as_tensor(pred["labels"]).reshape(-1)[keep].long().cpu()
            gt_boxes = torch.as_tensor(gt["boxes"]).reshape(-1, 4).float().cpu()
            gt_labels = torch.as_tensor(gt["labels"]).reshape(-1).long().cpu()
            self.matrix += self._image_counts(det_boxes, det_labels, gt_boxes, gt_labels).to(
                self.matrix.device
            )

    def _image_counts(
        self, det_boxes: Tensor, det_labels: Tensor, gt_boxes: Tensor, gt_labels: Tensor
    ) -> Tensor:
        """``[nc + 1, nc + 1]`` counts of one image."""
        bg = self.num_classes
        counts = torch.zeros(bg + 1, bg + 1, dtype=torch.long)
        det_used = torch.zeros(len(det_boxes), dtype=torch.bool)
        gt_used = torch.zeros(len(gt_boxes), dtype=torch.bool)
        if len(det_boxes) and len(gt_boxes):
            iou = box_iou(gt_boxes, det_boxes)
            gi, di = torch.nonzero(iou > self.settings.iou_thres, as_tuple=True)
            order = iou[gi, di].argsort(descending=True, stable=True)
            for g, d in zip(gi[order].tolist(), di[order].tolist(), strict=True):
                if gt_used[g] or det_used[d]:
                    continue
                gt_used[g] = det_used[d] = True
                counts[det_labels[d], gt_labels[g]] += 1
        counts[bg].index_add_(0, gt_labels[~gt_used], torch.ones_like(gt_labels[~gt_used]))
        counts[:, bg].index_add_(0, det_labels[~det_used], torch.ones_like(det_labels[~det_used]))
        return counts

    def compute(self) -> Tensor:
        """Returns the ``[nc + 1, nc + 1]`` matrix: rows predicted class, columns true class."""
        return self.matrix.clone()
