"""NMS inside an exported graph (``yoloz-export nms=true``).

`GraphNMS` wraps a fused detector so that the exported graph returns final detections instead
of the decoded candidates: per image, each box keeps its best class (score = objectness *
class probability, detection setting), boxes at or below ``conf_thres`` are dropped,
class-aware NMS at ``iou_thres`` (``torchvision.ops.batched_nms``, exported as ONNX's
NonMaxSuppression; across classes with ``agnostic``) keeps the best ``max_det``, and the rows
are padded with zeros to ``max_det``. The settings are a `yoloz.settings.NMSSettings`
(`yoloz.settings.GRAPH` by default). The batch loop is unrolled by the tracer, so the batch
size is fixed.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torchvision.ops import batched_nms

from yoloz.errors import ConfigError
from yoloz.settings import NMSSettings


class GraphNMS(nn.Module):
    """A detector followed by detection NMS, returning ``[B, max_det, 6]``.

    Args:
        model: Fused eval-mode detector returning decoded ``[B, N, 5 + nc]``.
        settings: Its ``conf_thres``, ``iou_thres``, ``max_det`` (rows per image: detections
            first, by decreasing score; then zero rows) and ``agnostic``.

    Raises:
        ConfigError: For ``multi_label`` or ``classes``, which the graph does not offer.
    """

    def __init__(self, model: nn.Module, settings: NMSSettings):
        super().__init__()
        if settings.multi_label or settings.classes is not None:
            raise ConfigError(
                "the in-graph NMS keeps each box's best class of every class: "
                "multi_label and classes are not offered"
            )
        self.model = model
        self.settings = settings
        self.size_divisibility = int(model.size_divisibility)

    def forward(self, x: Tensor) -> Tensor:
        """Detections of a batch.

        Args:
            x: float ``[B, 3, H, W]`` in 0..1.

        Returns:
            ``[B, max_det, 6]``: x1, y1, x2, y2 (input pixels), score, class; rows past an
            image's detections are zeros.
        """
        pred = self.model(x)
        return torch.stack([self._one_image(p) for p in pred.unbind(0)])

    def _one_image(self, p: Tensor) -> Tensor:
        """``[N, 5 + nc]`` candidates of one image to ``[max_det, 6]`` rows."""
        scores, labels = (p[:, 5:] * p[:, 4:5]).max(dim=1)
        keep = scores > self.settings.conf_thres
        centre, size = p[keep, :2], p[keep, 2:4]
        boxes = torch.cat((centre - size / 2, centre + size / 2), dim=1)
        scores, labels = scores[keep], labels[keep]
        groups = torch.zeros_like(labels) if self.settings.agnostic else labels
        order = batched_nms(boxes, scores, groups, self.settings.iou_thres)
        order = order[: self.settings.max_det]
        rows = torch.cat(
            (boxes[order], scores[order, None], labels[order, None].to(boxes.dtype)), dim=1
        )
        return nn.functional.pad(rows, (0, 0, 0, self.settings.max_det - rows.shape[0]))
