"""Datasets of the YOLO pipeline and the collate function that builds batches.

A sample is a dict ``{"image": uint8 [3, H, W] RGB, "labels": float32 [n, 5] (class, x1, y1,
x2, y2) in pixels of that image, "meta": dict}``; :func:`collate` pads images to a common size
and turns labels into the batch ``targets`` [N, 6] = (image index, class, cx, cy, w, h),
normalised to the batch image size.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, get_worker_info

from yoloz.data.augment import (
    PAD_VALUE,
    BoxFilter,
    FilterCounts,
    augment_hsv,
    flip_horizontal,
    flip_vertical,
    letterbox,
    mixup,
    random_perspective,
)
from yoloz.data.errors import DatasetError
from yoloz.data.formats.yolo import IMAGE_SUFFIXES, SplitIndex, list_images
from yoloz.schema import complete_hyp

_COUNTER_SLOTS = 65
"""Rows of the shared drop counters: row 0 for the main process, 1.. for loader workers."""


def read_image(path: Path) -> np.ndarray:
    """Reads an image as uint8 [h, w, 3] BGR (EXIF orientation applied).

    Raises:
        DatasetError: The file cannot be decoded.
    """
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: cannot be decoded (changed since the scan?)")
    return img


def to_chw_rgb(img: np.ndarray) -> torch.Tensor:
    """uint8 [h, w, 3] BGR -> uint8 tensor [3, h, w] RGB."""
    return torch.from_numpy(np.ascontiguousarray(img[:, :, ::-1].transpose(2, 0, 1)))


def normalised_to_pixels(labels: np.ndarray, width: float, height: float) -> np.ndarray:
    """(class, cx, cy, w, h) normalised [n, 5] -> (class, x1, y1, x2, y2) pixels [n, 5]."""
    out = np.empty((len(labels), 5), np.float32)
    out[:, 0] = labels[:, 0]
    out[:, 1] = (labels[:, 1] - labels[:, 3] / 2) * width
    out[:, 2] = (labels[:, 2] - labels[:, 4] / 2) * height
    out[:, 3] = (labels[:, 1] + labels[:, 3] / 2) * width
    out[:, 4] = (labels[:, 2] + labels[:, 4] / 2) * height
    return out


def rect_batch_shapes(
    shapes: np.ndarray, batch_size: int, img_size: int, stride: int
) -> tuple[np.ndarray, np.ndarray]:
    """Orders images by aspect ratio and gives each batch the smallest stride-aligned shape.

    Args:
        shapes: int [N, 2] original (height, width).
        batch_size: Images per batch.
        img_size: Long side of the network input.
        stride: Largest model stride; every shape is a multiple of it.

    Returns:
        ``order`` int [N] (dataset position -> image index) and ``batch_shape`` int [N, 2]
        (height, width) per dataset position.
    """
    aspect = shapes[:, 0] / shapes[:, 1]
    order = np.argsort(aspect, kind="stable")
    out = np.zeros((len(order), 2), np.int64)
    for start in range(0, len(order), batch_size):
        ar = aspect[order[start : start + batch_size]]
        if ar.max() < 1:  # all landscape: full width, height of the tallest
            h_rel, w_rel = float(ar.max()), 1.0
        elif ar.min() > 1:  # all portrait: full height, width of the widest
            h_rel, w_rel = 1.0, float(1 / ar.min())
        else:
            h_rel, w_rel = 1.0, 1.0
        h = math.ceil(img_size * h_rel / stride) * stride
        w = math.ceil(img_size * w_rel / stride) * stride
        out[start : start + batch_size] = (h, w)
    return order, out


class YoloDataset(Dataset):
    """Images and boxes of one split, with the YOLOv5 training pipeline or plain letterboxing.

    Training (``augment=True``): mosaic of 4 images (probability ``hyp["mosaic"]``) or a single
    letterboxed image, random perspective, the small-box filter, HSV jitter, flips and optional
    mixup; output ``img_size`` x ``img_size``. Evaluation: letterbox to a stride-aligned shape
    (per batch when ``rect`` is set), no augmentation; meta holds the original boxes.

    Randomness comes from a numpy generator seeded by ``seed``, the process's torch seed (which
    differs per loader worker and follows ``lightning.seed_everything``) and the DDP rank.
    Mosaic can be switched off at run time by :meth:`set_mosaic`; the switch and the drop
    counters live in shared memory so persistent loader workers see and update them.

    Args:
        index: The validated split.
        img_size: Network input long side (multiple of ``stride``).
        augment: Training pipeline when True.
        hyp: Augmentation values (``conf/hyp`` keys); missing keys, or all with None, take the
            defaults of `yoloz.schema.complete_hyp`.
        stride: Largest model stride.
        rect: Evaluation only: batch images of similar aspect ratio with per-batch shapes.
        batch_size: Batch size used to compute the rectangular shapes.
        cache_images: Keep the resized images in memory (loaded at construction).
        seed: Base seed of the augmentation.
    """

    def __init__(
        self,
        index: SplitIndex,
        img_size: int = 640,
        augment: bool = False,
        hyp: Mapping[str, Any] | None = None,
        stride: int = 32,
        rect: bool = False,
        batch_size: int = 16,
        cache_images: bool = False,
        seed: int = 0,
    ) -> None:
        if img_size % stride:
            raise ValueError(f"img_size {img_size} is not a multiple of the stride {stride}")
        self.index = index
        self.img_size = img_size
        self.augment = augment
        self.hyp = complete_hyp(hyp)
        self.stride = stride
        self.seed = seed
        self.box_filter = BoxFilter.from_hyp(self.hyp)
        n = len(index)
        if rect and not augment:
            self.order, self.batch_shapes = rect_batch_shapes(
                index.shapes, batch_size, img_size, stride
            )
        else:
            self.order = np.arange(n)
            self.batch_shapes = np.full((n, 2), img_size, np.int64)
        self._mosaic_on = torch.ones(1, dtype=torch.int64).share_memory_()
        self._drops = torch.zeros(_COUNTER_SLOTS, 5, dtype=torch.int64).share_memory_()
        self._rng: np.random.Generator | None = None
        self._rng_key: tuple[int, int] | None = None
        self._cache: list[np.ndarray] | None = None
        if cache_images:
            self._cache = [self._load_resized(i, use_cache=False) for i in range(n)]

    def __len__(self) -> int:
        return len(self.index)

    # ----------------------------------------------------------------- run-time switches

    def set_mosaic(self, enabled: bool) -> None:
        """Turns mosaic on or off for all workers (takes effect on batches not yet prefetched)."""
        self._mosaic_on.fill_(int(enabled))

    @property
    def mosaic_enabled(self) -> bool:
        """Whether mosaic is currently allowed."""
        return bool(self._mosaic_on.item())

    def filter_counts(self) -> FilterCounts:
        """Boxes kept and dropped by the small-box filter so far, summed over workers."""
        totals = self._drops.sum(0).tolist()
        return FilterCounts(**dict(zip(FilterCounts.names(), totals, strict=True)))

    def reset_filter_counts(self) -> None:
        """Zeroes the drop counters."""
        self._drops.zero_()

    # ----------------------------------------------------------------- randomness

    def _generator(self) -> np.random.Generator:
        key = (os.getpid(), torch.initial_seed())
        if self._rng is None or key != self._rng_key:
            rank = int(os.environ.get("RANK", os.environ.get("LOCAL_RANK", 0)))
            self._rng = np.random.default_rng([self.seed, key[1] % (2**63), rank])
            self._rng_key = key
        return self._rng

    def _count(self, counts: FilterCounts) -> None:
        info = get_worker_info()
        slot = 0 if info is None else 1 + info.id % (_COUNTER_SLOTS - 1)
        self._drops[slot] += torch.from_numpy(counts.as_array())

    # ----------------------------------------------------------------- loading

    def _load_resized(self, i: int, use_cache: bool = True) -> np.ndarray:
        """Image ``i`` resized so its long side is ``img_size``; uint8 [h, w, 3] BGR."""
        if use_cache and self._cache is not None:
            return self._cache[i]
        img = read_image(self.index.image_files[i])
        h0, w0 = img.shape[:2]
        r = self.img_size / max(h0, w0)
        if r != 1:
            interpolation = cv2.INTER_LINEAR if (self.augment or r > 1) else cv2.INTER_AREA
            size = (max(1, round(w0 * r)), max(1, round(h0 * r)))
            img = cv2.resize(img, size, interpolation=interpolation)
        return img

    def _pixel_labels(self, i: int, img: np.ndarray) -> np.ndarray:
        h, w = img.shape[:2]
        return normalised_to_pixels(self.index.labels[i], w, h)

    def _base_meta(self, i: int) -> dict[str, Any]:
        h0, w0 = (int(v) for v in self.index.shapes[i])
        return {"path": str(self.index.image_files[i]), "image_id": int(i), "orig_shape": (h0, w0)}

    # ----------------------------------------------------------------- samples

    def __getitem__(self, position: int) -> dict[str, Any]:
        i = int(self.order[position])
        if self.augment:
            return self._train_sample(i)
        return self._eval_sample(i, tuple(int(v) for v in self.batch_shapes[position]))

    def _eval_sample(self, i: int, shape: tuple[int, int]) -> dict[str, Any]:
        img0 = read_image(self.index.image_files[i])
        img, ratio, pad = letterbox(img0, shape, scale_up=True)
        labels = normalised_to_pixels(self.index.labels[i], img0.shape[1], img0.shape[0])
        meta = self._base_meta(i)
        meta.update(
            ratio=ratio,
            pad=pad,
            boxes=torch.from_numpy(labels[:, 1:5].astype(np.float32)),
            labels=torch.from_numpy(labels[:, 0].astype(np.int64)),
        )
        boxes = labels.copy()
        boxes[:, [1, 3]] = boxes[:, [1, 3]] * ratio[0] + pad[0]
        boxes[:, [2, 4]] = boxes[:, [2, 4]] * ratio[1] + pad[1]
        return {"image": to_chw_rgb(img), "labels": boxes, "meta": meta}

    def _train_sample(self, i: int) -> dict[str, Any]:
        rng = self._generator()
        hyp = self.hyp
        use_mosaic = self.mosaic_enabled and rng.random() < float(hyp["mosaic"])
        meta = self._base_meta(i)
        if use_mosaic:
            img, labels = self._mosaic(i, rng)
            meta.update(ratio=(1.0, 1.0), pad=(0, 0), mosaic=True)
            if rng.random() < float(hyp["mixup"]):
                other = int(rng.integers(len(self)))
                img2, labels2 = self._mosaic(other, rng)
                img, labels = mixup(img, labels, img2, labels2, rng)
        else:
            img, labels, ratio, pad = self._single(i, rng)
            meta.update(ratio=ratio, pad=pad, mosaic=False)
        augment_hsv(
            img,
            rng,
            float(hyp["hsv_h"]),
            float(hyp["hsv_s"]),
            float(hyp["hsv_v"]),
        )
        if rng.random() < float(hyp["flipud"]):
            img, labels = flip_vertical(img, labels)
        if rng.random() < float(hyp["fliplr"]):
            img, labels = flip_horizontal(img, labels)
        return {"image": to_chw_rgb(img), "labels": labels, "meta": meta}

    def _warp(
        self, img: np.ndarray, labels: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        hyp = self.hyp
        out, kept, counts = random_perspective(
            img,
            labels,
            (self.img_size, self.img_size),
            rng,
            self.box_filter,
            degrees=float(hyp["degrees"]),
            translate=float(hyp["translate"]),
            scale=float(hyp["scale"]),
            shear=float(hyp["shear"]),
            perspective=float(hyp["perspective"]),
        )
        self._count(counts)
        return out, kept

    def _single(
        self, i: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, tuple[float, float], tuple[int, int]]:
        resized = self._load_resized(i)
        img, ratio, pad = letterbox(resized, self.img_size, scale_up=False)
        labels = self._pixel_labels(i, resized)
        labels[:, [1, 3]] = labels[:, [1, 3]] * ratio[0] + pad[0]
        labels[:, [2, 4]] = labels[:, [2, 4]] * ratio[1] + pad[1]
        h0, w0 = self.index.shapes[i]
        total_ratio = (resized.shape[1] * ratio[0] / w0, resized.shape[0] * ratio[1] / h0)
        img, labels = self._warp(img, labels, rng)
        return img, labels, total_ratio, pad

    def _mosaic(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Four images around a random centre of a 2s x 2s canvas, warped to s x s."""
        s = self.img_size
        xc, yc = (int(v) for v in rng.uniform(s / 2, 3 * s / 2, 2))
        tiles = [i, *rng.integers(0, len(self), 3).tolist()]
        canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, np.uint8)
        all_labels = []
        for corner, tile in enumerate(tiles):
            img = self._load_resized(int(tile))
            h, w = img.shape[:2]
            (x1a, y1a, x2a, y2a), (x1b, y1b, x2b, y2b) = _mosaic_regions(corner, xc, yc, w, h, s)
            canvas[y1a:y2a, x1a:x2a] = img[y1b:y2b, x1b:x2b]
            labels = self._pixel_labels(int(tile), img)
            labels[:, [1, 3]] += x1a - x1b
            labels[:, [2, 4]] += y1a - y1b
            all_labels.append(labels)
        labels = np.concatenate(all_labels, 0)
        labels[:, 1:] = labels[:, 1:].clip(0, 2 * s)
        return self._warp(canvas, labels, rng)


def _mosaic_regions(
    corner: int, xc: int, yc: int, w: int, h: int, s: int
) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int]]:
    """Canvas region and source region (x1, y1, x2, y2) of a mosaic tile.

    Corner 0 ends at the centre from the top left, 1 starts top right, 2 bottom left, 3 bottom
    right; the source region is the part of the tile that lands inside the 2s x 2s canvas.
    """
    if corner == 0:
        canvas = (max(xc - w, 0), max(yc - h, 0), xc, yc)
    elif corner == 1:
        canvas = (xc, max(yc - h, 0), min(xc + w, 2 * s), yc)
    elif corner == 2:
        canvas = (max(xc - w, 0), yc, xc, min(yc + h, 2 * s))
    else:
        canvas = (xc, yc, min(xc + w, 2 * s), min(yc + h, 2 * s))
    cw, ch = canvas[2] - canvas[0], canvas[3] - canvas[1]
    x1b = w - cw if corner in (0, 2) else 0
    y1b = h - ch if corner in (0, 1) else 0
    return canvas, (x1b, y1b, x1b + cw, y1b + ch)


class ImageFolderDataset(Dataset):
    """Unlabelled images for prediction, letterboxed to the smallest stride-aligned shape.

    Args:
        source: A folder (searched recursively), an image file, a .txt list, or a sequence of
            image paths.
        img_size: Network input long side.
        stride: Largest model stride.
    """

    def __init__(
        self,
        source: str | os.PathLike | Sequence[str | os.PathLike],
        img_size: int = 640,
        stride: int = 32,
    ) -> None:
        sources = (
            [Path(source)] if isinstance(source, str | os.PathLike) else list(map(Path, source))
        )
        for path in sources:
            if not path.exists():
                raise DatasetError(f"{path}: prediction source does not exist")
        self.files, _ = list_images(sources)
        if not self.files:
            raise DatasetError(
                f"{', '.join(map(str, sources))}: no images ({', '.join(IMAGE_SUFFIXES)}) found"
            )
        self.img_size = img_size
        self.stride = stride

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict[str, Any]:
        img0 = read_image(self.files[i])
        img, ratio, pad = letterbox(img0, self.img_size, auto=True, stride=self.stride)
        meta = {
            "path": str(self.files[i]),
            "image_id": i,
            "orig_shape": tuple(img0.shape[:2]),
            "ratio": ratio,
            "pad": pad,
        }
        return {"image": to_chw_rgb(img), "meta": meta}


def collate(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stacks samples into a batch, padding images at the bottom/right to a common size.

    Args:
        samples: Items of :class:`YoloDataset` or :class:`ImageFolderDataset`.

    Returns:
        ``{"images": uint8 [B, 3, H, W], "targets": float32 [N, 6], "meta": list[dict]}``;
        targets are (image index, class, cx, cy, w, h) normalised by (W, H) and are absent for
        unlabelled (prediction) samples. Padding does not move pixels, so meta stays valid.
    """
    height = max(s["image"].shape[1] for s in samples)
    width = max(s["image"].shape[2] for s in samples)
    images = torch.full((len(samples), 3, height, width), PAD_VALUE, dtype=torch.uint8)
    for b, sample in enumerate(samples):
        _, h, w = sample["image"].shape
        images[b, :, :h, :w] = sample["image"]
    batch: dict[str, Any] = {"images": images, "meta": [s["meta"] for s in samples]}
    if all("labels" in s for s in samples):
        rows = [_targets(b, s["labels"], width, height) for b, s in enumerate(samples)]
        batch["targets"] = torch.from_numpy(np.concatenate(rows, 0) if rows else np.zeros((0, 6)))
        batch["targets"] = batch["targets"].float()
    return batch


def _targets(b: int, labels: np.ndarray, width: int, height: int) -> np.ndarray:
    out = np.empty((len(labels), 6), np.float32)
    out[:, 0] = b
    out[:, 1] = labels[:, 0]
    out[:, 2] = (labels[:, 1] + labels[:, 3]) / 2 / width
    out[:, 3] = (labels[:, 2] + labels[:, 4]) / 2 / height
    out[:, 4] = (labels[:, 3] - labels[:, 1]) / width
    out[:, 5] = (labels[:, 4] - labels[:, 2]) / height
    return out
