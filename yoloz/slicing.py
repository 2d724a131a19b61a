"""Sliced inference: a detector on overlapping tiles of an image and on the whole image.

A far cone is a few pixels tall once a large image is letterboxed down to the network input.
Running the same detector on tiles cut from the original image magnifies it by
``original long side / tile side``; running it on the whole image as well keeps the large,
near objects that no tile holds entirely. The candidates of every pass are shifted to the
pixels of the image and merged by class-aware NMS::

    from yoloz import Predictor

    predictor = Predictor("best.ckpt", slice={"size": 640, "overlap": 0.2})
    dets = predictor("frame_1280x768.jpg")  # tiles 640 px (6 of them) plus the whole image

Each pass is one `yoloz.inference.Predictor` input, letterboxed as the predictor letterboxes any
image (long side ``img_size``, stride-aligned padding) and reduced by the predictor's own NMS
(thresholds, ``max_det``, ``multi_label``, ``classes``); tiles of the same letterboxed shape
share forward passes. The merge keeps the predictor's best ``max_det`` boxes.

Cost: ``len(tile_windows(h, w, size, overlap)) + full`` forward passes per image, e.g. 7 for a
1280x768 image with 640 px tiles and 0.2 overlap (6 tiles and the whole image).
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import torch
from torch import Tensor
from torchvision.ops import batched_nms

from yoloz.detections import Detections
from yoloz.settings import NMSSettings, SliceOptions

#: Pixels (original image) from an inner tile edge within which a tile's box counts as cut.
CUT_MARGIN = 2.0


def _starts(length: int, size: int, overlap: float) -> list[int]:
    """Tile starts along one axis of ``length`` pixels: 0, step, 2 step, ..., ``length - size``.

    ``step = floor(size * (1 - overlap))``, so neighbours share at least ``overlap * size``
    pixels; the last tile is shifted back inside the image (sharing more).
    """
    if length <= size:
        return [0]
    step = max(1, int(size * (1.0 - overlap)))
    return [*range(0, length - size, step), length - size]


def tile_windows(
    height: int, width: int, size: int, overlap: float = 0.2
) -> list[tuple[int, int, int, int]]:
    """The tiles covering an image of ``(height, width)`` pixels.

    Tiles are ``size`` x ``size`` (cut to the image along an axis shorter than ``size``) and
    lie inside the image: the last tile of a row or column is shifted back so that it ends on
    the image's edge. Neighbours share at least ``overlap * size`` pixels.

    Args:
        height: Image height in pixels.
        width: Image width in pixels.
        size: Tile side in pixels.
        overlap: Fraction of ``size`` shared by neighbouring tiles, in [0, 1).

    Returns:
        ``n`` windows ``(x1, y1, x2, y2)`` in image pixels (``x2``/``y2`` exclusive, as in
        ``image[y1:y2, x1:x2]``), row by row from the top left; one window ``(0, 0, width,
        height)`` when the image fits in a tile.

    Raises:
        ConfigError: For a bad ``size`` or ``overlap`` (as `SliceOptions` checks them).
    """
    options = SliceOptions(size=size, overlap=overlap)
    size, overlap = options.size, options.overlap
    tile_w, tile_h = min(size, int(width)), min(size, int(height))
    return [
        (x, y, x + tile_w, y + tile_h)
        for y in _starts(int(height), size, overlap)
        for x in _starts(int(width), size, overlap)
    ]


def merge_detections(boxes: Tensor, scores: Tensor, labels: Tensor, nms: NMSSettings) -> Tensor:
    """Indices of the candidates that survive class-aware NMS (``torchvision.ops.batched_nms``).

    A candidate is dropped when a higher-scoring kept candidate of the same class (any class
    with ``nms.agnostic``) overlaps it by an IoU above ``nms.iou_thres``; the best
    ``nms.max_det`` are kept (the candidates passed a score threshold already).

    Args:
        boxes: ``[n, 4]`` xyxy in one frame (the original image's pixels).
        scores: ``[n]`` confidences.
        labels: ``[n]`` int64 class indices.
        nms: The merge's NMS (its ``iou_thres``, ``max_det`` and ``agnostic``).

    Returns:
        int64 ``[k]`` indices into the candidates, ``k <= max_det``, by decreasing score.
    """
    if boxes.shape[0] == 0:
        return torch.zeros(0, dtype=torch.int64, device=boxes.device)
    groups = torch.zeros_like(labels) if nms.agnostic else labels
    keep = batched_nms(boxes.float(), scores.float(), groups.long(), nms.iou_thres)
    return keep[: nms.max_det]


def merge_settings(nms: NMSSettings, options: SliceOptions) -> NMSSettings:
    """The NMS of the merge: the passes' with ``options.merge_iou`` and ``options.agnostic``."""
    iou = nms.iou_thres if options.merge_iou is None else float(options.merge_iou)
    return dataclasses.replace(nms, iou_thres=iou, agnostic=options.agnostic or nms.agnostic)


def cut_by_window(
    boxes: Tensor, window: tuple[int, int, int, int], shape: tuple[int, int]
) -> Tensor:
    """Which boxes of a tile touch one of its edges that lie inside the image.

    Args:
        boxes: ``[n, 4]`` xyxy in image pixels (a tile's boxes, shifted by its origin).
        window: The tile ``(x1, y1, x2, y2)`` in image pixels.
        shape: (height, width) of the image.

    Returns:
        bool ``[n]``: True for a box within `CUT_MARGIN` pixels of an inner edge.
    """
    x1, y1, x2, y2 = (float(v) for v in window)
    height, width = float(shape[0]), float(shape[1])
    cut = torch.zeros(boxes.shape[0], dtype=torch.bool)
    if x1 > 0:
        cut |= boxes[:, 0] <= x1 + CUT_MARGIN
    if y1 > 0:
        cut |= boxes[:, 1] <= y1 + CUT_MARGIN
    if x2 < width:
        cut |= boxes[:, 2] >= x2 - CUT_MARGIN
    if y2 < height:
        cut |= boxes[:, 3] >= y2 - CUT_MARGIN
    return cut


class UnslicedPredictor(Protocol):
    """What sliced inference needs of a `~yoloz.inference.Predictor`: NMS settings, whole passes."""

    nms: NMSSettings

    def predict_unsliced(self, images: list[np.ndarray], bgr: bool = False) -> list[Detections]:
        """One `Detections` per image, each image run whole."""
        ...


def predict_sliced(
    predictor: UnslicedPredictor,
    image_bgr: np.ndarray,
    options: SliceOptions,
    path: str | None = None,
) -> Detections:
    """Sliced detection of one image: the tiles and (with ``options.full``) the whole image.

    The passes run through ``predictor.predict_unsliced`` (one call, so tiles of the same
    letterboxed shape share forward passes), their boxes are shifted by each tile's origin,
    the boxes the tiles cut are dropped (``options.drop_cut``, with ``options.full``) and the
    rest merged by `merge_detections` at ``options.merge_iou`` (default the predictor's
    ``iou_thres``; `merge_settings`), class-aware unless ``options.agnostic`` or the
    predictor's ``agnostic``, keeping the predictor's ``max_det`` best. An image that fits in
    one tile runs once (the whole image), and a single pass is returned as the predictor gave
    it, unmerged: its boxes equal those of the unsliced predictor exactly.

    Args:
        predictor: The `yoloz.inference.Predictor` (its model, letterbox and NMS settings).
        image_bgr: uint8 ``[h, w, 3]`` BGR image.
        options: Tiling and merging.
        path: The image's file, recorded in the result.

    Returns:
        `Detections` in the pixels of ``image_bgr``, by decreasing score.
    """
    height, width = image_bgr.shape[:2]
    windows = tile_windows(height, width, options.size, options.overlap)
    if windows == [(0, 0, width, height)]:
        windows = []  # the only tile is the whole image
    crops = [image_bgr[y1:y2, x1:x2] for x1, y1, x2, y2 in windows]
    origins = [(x1, y1) for x1, y1, _, _ in windows]
    if options.full or not windows:
        crops.insert(0, image_bgr)
        origins.insert(0, (0, 0))
    parts = predictor.predict_unsliced(crops, bgr=True)
    if len(parts) == 1:
        (single,) = parts
        single.path = path
        return single
    shifted = [
        part.boxes.float().reshape(-1, 4) + torch.tensor([x, y, x, y], dtype=torch.float32)
        for part, (x, y) in zip(parts, origins, strict=True)
    ]
    kept = [torch.ones(len(b), dtype=torch.bool) for b in shifted]
    if options.full and options.drop_cut:
        first = len(parts) - len(windows)  # the whole image comes first
        for k, window in enumerate(windows, start=first):
            kept[k] = ~cut_by_window(shifted[k], window, (height, width))
    boxes = torch.cat([b[m] for b, m in zip(shifted, kept, strict=True)])
    scores = torch.cat([p.scores.float().reshape(-1)[m] for p, m in zip(parts, kept, strict=True)])
    labels = torch.cat([p.labels.long().reshape(-1)[m] for p, m in zip(parts, kept, strict=True)])
    names = [
        name
        for part, mask in zip(parts, kept, strict=True)
        for name, keep in zip(part.names, mask.tolist(), strict=True)
        if keep
    ]
    keep = merge_detections(boxes, scores, labels, merge_settings(predictor.nms, options))
    return Detections(
        boxes=boxes[keep],
        scores=scores[keep],
        labels=labels[keep],
        names=[names[i] for i in keep.tolist()],
        orig_shape=(int(height), int(width)),
        path=path,
    )


def describe(options: SliceOptions | None) -> str:
    """One line for a command's output: the tiling, or "no slicing"."""
    if options is None:
        return "no slicing"
    text = f"sliced: {options.size} px tiles, overlap {options.overlap:g}"
    return text + (", plus the whole image" if options.full else ", tiles only")
