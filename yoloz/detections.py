"""The prediction result: `Detections` of one image, and `predict_batch`, which makes them.

A low floor: the training module's ``predict_step``, the `~yoloz.inference.Predictor`, sliced
inference and the detect task all return `Detections` made here, so they agree box for box.
Boxes are in the pixels of the original image (`yoloz.ops.detections_to_original` inverts the
letterbox of the data pipeline).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from yoloz.ops import detections_to_original, non_max_suppression
from yoloz.settings import DETECT, NMSSettings


@dataclass
class Detections:
    """The detections of one image, in the pixels of that image.

    Attributes:
        boxes: float32 ``[n, 4]`` (x1, y1, x2, y2) in original-image pixels, clipped to it.
        scores: float32 ``[n]`` confidences (objectness x class probability), decreasing.
        labels: int64 ``[n]`` class indices.
        names: ``n`` class names (``str(label)`` for a model without names).
        orig_shape: (height, width) of the image.
        path: The image file, when the input was a path.
    """

    boxes: Tensor
    scores: Tensor
    labels: Tensor
    names: list[str]
    orig_shape: tuple[int, int]
    path: str | None = None

    def __len__(self) -> int:
        return len(self.labels)

    def to_tensor(self) -> Tensor:
        """``[n, 6]`` float32 rows (x1, y1, x2, y2, confidence, class) on the CPU."""
        return torch.cat(
            (
                self.boxes.float().reshape(-1, 4),
                self.scores.float().reshape(-1, 1),
                self.labels.float().reshape(-1, 1),
            ),
            1,
        ).cpu()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``path``, ``width``, ``height`` and ``detections``.

        Each detection is ``{"class_id", "class_name", "confidence", "box_xyxy"}`` with the box
        in original pixels (2 decimals) and the confidence to 5 decimals.
        """
        records = []
        for (x1, y1, x2, y2), conf, cls, name in zip(
            self.boxes.tolist(), self.scores.tolist(), self.labels.tolist(), self.names, strict=True
        ):
            records.append(
                {
                    "class_id": int(cls),
                    "class_name": name,
                    "confidence": round(conf, 5),
                    "box_xyxy": [round(x1, 2), round(y1, 2), round(x2, 2), round(y2, 2)],
                }
            )
        return {
            "path": self.path,
            "width": int(self.orig_shape[1]),
            "height": int(self.orig_shape[0]),
            "detections": records,
        }


def to_detections(
    detections: Sequence[Tensor], metas: Sequence[Mapping[str, Any]], class_names: Sequence[str]
) -> list[Detections]:
    """Turns NMS output in network-input pixels into `Detections` in original pixels.

    Args:
        detections: Per image ``[n, 6]`` (x1, y1, x2, y2, score, class) in input pixels.
        metas: Per image dicts with ``ratio`` (gain_w, gain_h), ``pad`` (left, top),
            ``orig_shape`` (h0, w0) and optionally ``path``, as the data pipeline writes them.
        class_names: Names by class index.

    Returns:
        One `Detections` per image, tensors on the CPU.
    """
    converted = detections_to_original([d.detach().float().cpu() for d in detections], metas)
    out = []
    for pred, meta in zip(converted, metas, strict=True):
        labels = pred["labels"]
        names = [class_names[c] if 0 <= c < len(class_names) else str(c) for c in labels.tolist()]
        path = meta.get("path")
        out.append(
            Detections(
                boxes=pred["boxes"].float(),
                scores=pred["scores"].float(),
                labels=labels,
                names=names,
                orig_shape=(int(meta["orig_shape"][0]), int(meta["orig_shape"][1])),
                path=None if path is None else str(path),
            )
        )
    return out


def first_parameter(model: Any) -> Tensor | None:
    """The first parameter of a torch model, None for a runtime or a model without any."""
    parameters = getattr(model, "parameters", None)
    return next(parameters(), None) if callable(parameters) else None


def input_dtype(model: Any) -> torch.dtype:
    """The dtype a model takes: that of its parameters (float16 for a half model), else float32."""
    param = first_parameter(model)
    return param.dtype if param is not None and param.is_floating_point() else torch.float32


def predict_batch(
    model: nn.Module | Callable[[Tensor], Tensor],
    images: Tensor,
    metas: Sequence[Mapping[str, Any]],
    class_names: Sequence[str],
    settings: NMSSettings = DETECT,
) -> list[Detections]:
    """Forward, NMS and letterbox inverse of one batch of the data pipeline.

    Args:
        model: Maps float ``[B, 3, H, W]`` in 0..1 to decoded ``[B, N, 5 + nc]`` (an eval-mode
            `~yoloz.models.detector.Detector`, a `YoloZModule`, whose ``forward`` decodes, or
            any callable runtime).
        images: uint8 ``[B, 3, H, W]`` RGB letterboxed images on the model's device
            (`yoloz.data.dataset.collate`'s ``images``); cast to the dtype of the model's
            parameters (float16 for a half model).
        metas: Per image ``ratio``, ``pad``, ``orig_shape`` (and ``path``), as ``collate`` gives.
        class_names: Names by class index.
        settings: The NMS (`yoloz.settings.DETECT` by default).

    Returns:
        One `Detections` per image, in original-image pixels, on the CPU.
    """
    pred = model(images.to(input_dtype(model)) / 255.0)
    detections = non_max_suppression(pred.float(), settings)
    return to_detections(detections, metas, class_names)
