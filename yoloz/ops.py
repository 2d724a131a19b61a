"""Box conversions, non-maximum suppression and the letterbox inverse, with their defaults.

Frames: the network sees a letterboxed image ("input" pixels); a dataset's labels and a
user's image live in "original" pixels. The data pipeline records, per image, ``ratio =
(gain_w, gain_h)`` and ``pad = (left, top)`` such that ``x_input = x_orig * gain_w + left`` and
``y_input = y_orig * gain_h + top``. :func:`boxes_to_input` and :func:`boxes_to_original` are
the two directions of that mapping.

This module imports only `yoloz.settings` of yoloz, so every floor (data, models, metrics,
callbacks, inference, export) reads the network input size here (:data:`DEFAULT_IMG_SIZE`);
NMS takes the validated settings of `yoloz.settings` (``EVAL``, ``DETECT``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor
from torchvision.ops import batched_nms

from yoloz.settings import NMSSettings

#: The network input size (long side, pixels) when nothing else sets one: YOLOv5's 640, the
#: ``img_size`` of ``conf/train.yaml``.
DEFAULT_IMG_SIZE = 640

# At most this many candidates per image enter NMS (highest scores first); guards against
# an untrained model that scores every anchor above the threshold.
MAX_NMS_CANDIDATES = 30000


def xywh_to_xyxy(boxes: Tensor) -> Tensor:
    """Converts centre-size boxes to corner boxes.

    Args:
        boxes: ``[..., 4]`` as (cx, cy, w, h).

    Returns:
        ``[..., 4]`` as (x1, y1, x2, y2), same dtype and device.
    """
    cx, cy, w, h = boxes.unbind(-1)
    return torch.stack((cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2), dim=-1)


def xyxy_to_xywh(boxes: Tensor) -> Tensor:
    """Converts corner boxes to centre-size boxes.

    Args:
        boxes: ``[..., 4]`` as (x1, y1, x2, y2).

    Returns:
        ``[..., 4]`` as (cx, cy, w, h).
    """
    x1, y1, x2, y2 = boxes.unbind(-1)
    return torch.stack(((x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1), dim=-1)


def clip_boxes(boxes: Tensor, shape: Sequence[int]) -> Tensor:
    """Clips corner boxes to an image.

    Args:
        boxes: ``[n, 4]`` xyxy.
        shape: (height, width) of the image.

    Returns:
        A new ``[n, 4]`` tensor with x in [0, width] and y in [0, height].
    """
    height, width = float(shape[0]), float(shape[1])
    out = boxes.clone()
    out[..., 0::2] = out[..., 0::2].clamp(0.0, width)
    out[..., 1::2] = out[..., 1::2].clamp(0.0, height)
    return out


def _gains_and_pad(
    ratio: Sequence[float] | float, pad: Sequence[float], like: Tensor
) -> tuple[Tensor, Tensor]:
    """Returns ``[4]`` gain and offset vectors (x, y, x, y) for the letterbox mapping."""
    if isinstance(ratio, (int, float)):
        gain_w = gain_h = float(ratio)
    else:
        gain_w, gain_h = float(ratio[0]), float(ratio[1])
    left, top = float(pad[0]), float(pad[1])
    dtype = like.dtype if like.is_floating_point() else torch.float32
    gain = torch.tensor([gain_w, gain_h, gain_w, gain_h], dtype=dtype, device=like.device)
    offset = torch.tensor([left, top, left, top], dtype=dtype, device=like.device)
    return gain, offset


def boxes_to_input(boxes: Tensor, ratio: Sequence[float] | float, pad: Sequence[float]) -> Tensor:
    """Maps xyxy boxes from original-image pixels to letterboxed network-input pixels.

    Args:
        boxes: ``[n, 4]`` xyxy in original pixels.
        ratio: (gain_w, gain_h), or one gain for both axes.
        pad: (left, top) padding in input pixels.

    Returns:
        ``[n, 4]`` xyxy in input pixels: ``x * gain_w + left``, ``y * gain_h + top``.
    """
    gain, offset = _gains_and_pad(ratio, pad, boxes)
    return boxes.to(gain.dtype) * gain + offset


def boxes_to_original(
    boxes: Tensor,
    ratio: Sequence[float] | float,
    pad: Sequence[float],
    orig_shape: Sequence[int] | None = None,
) -> Tensor:
    """Maps xyxy boxes from letterboxed network-input pixels back to original-image pixels.

    The exact inverse of :func:`boxes_to_input` (up to float rounding) for boxes inside the
    image; with ``orig_shape`` the result is also clipped to the original image.

    Args:
        boxes: ``[n, 4]`` xyxy in input pixels.
        ratio: (gain_w, gain_h) as recorded by the letterbox, or one gain for both axes.
        pad: (left, top) padding in input pixels.
        orig_shape: (h0, w0) of the original image; None skips clipping.

    Returns:
        ``[n, 4]`` xyxy in original pixels: ``(x - left) / gain_w``, ``(y - top) / gain_h``.
    """
    gain, offset = _gains_and_pad(ratio, pad, boxes)
    out = (boxes.to(gain.dtype) - offset) / gain
    return clip_boxes(out, orig_shape) if orig_shape is not None else out


def non_max_suppression(pred: Tensor, settings: NMSSettings) -> list[Tensor]:
    """Confidence filter and class-aware NMS of decoded detector output.

    The score of a (box, class) pair is ``objectness * class probability``; pairs with a score
    strictly above ``settings.conf_thres`` are kept. Without ``multi_label`` each box keeps its
    best class only; with it, every class above the threshold makes its own candidate (as
    YOLOv5 does for evaluation). NMS runs per class through ``torchvision.ops.batched_nms`` (or
    over all classes at once with ``agnostic``), discarding a box whose IoU with a
    higher-scoring kept box exceeds ``iou_thres``; the best ``max_det`` survivors are returned.

    Args:
        pred: ``[B, N, 5 + nc]`` decoded output (cx, cy, w, h in input pixels, objectness
            probability, class probabilities).
        settings: The NMS (`yoloz.settings.EVAL` for evaluation, `DETECT` for detection, or a
            changed copy).

    Returns:
        B tensors ``[n, 6]`` = (x1, y1, x2, y2, score, class) in input pixels, sorted by
        decreasing score, on ``pred``'s device and dtype.
    """
    if pred.ndim != 3 or pred.shape[-1] < 6:
        raise ValueError(f"pred must be [B, N, 5 + num_classes], got {tuple(pred.shape)}")
    return [_nms_one_image(x, settings) for x in pred]


def _nms_one_image(x: Tensor, settings: NMSSettings) -> Tensor:
    """NMS of one image's ``[N, 5 + nc]`` predictions; see :func:`non_max_suppression`."""
    conf_thres, classes = settings.conf_thres, settings.classes
    # score = obj * cls <= obj, so boxes with obj <= conf_thres can never pass.
    x = x[x[:, 4] > conf_thres]
    if x.shape[0] == 0:
        return x.new_zeros((0, 6))
    boxes = xywh_to_xyxy(x[:, :4])
    scores = x[:, 5:] * x[:, 4:5]
    if settings.multi_label:
        box_idx, cls_idx = (scores > conf_thres).nonzero(as_tuple=True)
        det = torch.cat(
            (boxes[box_idx], scores[box_idx, cls_idx, None], cls_idx[:, None].to(x.dtype)), 1
        )
    else:
        best, cls_idx = scores.max(1, keepdim=True)
        det = torch.cat((boxes, best, cls_idx.to(x.dtype)), 1)[best.view(-1) > conf_thres]
    if classes is not None:
        wanted = torch.tensor(list(classes), device=det.device, dtype=det.dtype)
        det = det[(det[:, 5:6] == wanted).any(1)]
    if det.shape[0] == 0:
        return det
    if det.shape[0] > MAX_NMS_CANDIDATES:
        det = det[det[:, 4].argsort(descending=True)[:MAX_NMS_CANDIDATES]]
    groups = torch.zeros_like(det[:, 5]) if settings.agnostic else det[:, 5]
    keep = batched_nms(det[:, :4].float(), det[:, 4].float(), groups.long(), settings.iou_thres)
    return det[keep[: settings.max_det]]


def detections_to_original(
    detections: Sequence[Tensor], metas: Sequence[Mapping]
) -> list[dict[str, Tensor]]:
    """Turns NMS output into the metric's prediction format, in original-image pixels.

    Args:
        detections: per image ``[n, 6]`` (x1, y1, x2, y2, score, class) in input pixels.
        metas: per image dicts with "ratio" (gain_w, gain_h), "pad" (left, top) and
            "orig_shape" (h0, w0), as the data pipeline writes them.

    Returns:
        Per image ``{"boxes": [n, 4] float xyxy original px, "scores": [n], "labels": [n] int64}``.
    """
    out = []
    for det, meta in zip(detections, metas, strict=True):
        boxes = boxes_to_original(det[:, :4], meta["ratio"], meta["pad"], meta["orig_shape"])
        out.append({"boxes": boxes, "scores": det[:, 4], "labels": det[:, 5].long()})
    return out


def targets_from_meta(metas: Sequence[Mapping]) -> list[dict[str, Tensor]]:
    """Builds the metric's target format from val/test batch metadata.

    Args:
        metas: per image dicts with "boxes" (``[n, 4]`` xyxy original pixels) and "labels"
            (``[n]`` int).

    Returns:
        Per image ``{"boxes": [n, 4] float32, "labels": [n] int64}`` on the CPU.
    """
    out = []
    for meta in metas:
        boxes = torch.as_tensor(meta["boxes"], dtype=torch.float32).reshape(-1, 4)
        labels = torch.as_tensor(meta["labels"], dtype=torch.int64).reshape(-1)
        out.append({"boxes": boxes, "labels": labels})
    return out


def evaluation_outputs(
    decoded: Tensor, metas: Sequence[Mapping[str, Any]], settings: NMSSettings
) -> dict[str, Any]:
    """Evaluation NMS of a batch and its targets, both in original-image pixels.

    What a test or validation step returns to `yoloz.callbacks.SizeBinnedMAPCallback`, for
    the eager model and an export's runtime alike.

    Args:
        decoded: ``[B, N, 5 + nc]`` decoded predictions in network-input pixels.
        metas: The batch's per-image ``meta`` (letterbox ``ratio``, ``pad``, ``orig_shape``,
            and the ground truth).
        settings: The evaluation NMS (`yoloz.settings.EVAL` unless a test changed it).

    Returns:
        ``{"preds": [{"boxes", "scores", "labels"}], "target": [{"boxes", "labels"}]}``.
    """
    detections = non_max_suppression(decoded.float(), settings)
    preds = detections_to_original([d.cpu() for d in detections], metas)
    return {"preds": preds, "target": targets_from_meta(metas)}
