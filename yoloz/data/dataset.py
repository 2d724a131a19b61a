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
    perspective_matrix,
    random_perspective,
    source_window,
)
from yoloz.data.cache import DiskImageCache, build_ram_cache, cache_mode
from yoloz.data.errors import DatasetError
from yoloz.data.formats.yolo import IMAGE_SUFFIXES, SplitIndex, list_images
from yoloz.ops import DEFAULT_IMG_SIZE
from yoloz.schema import hyp_defaults

_COUNTER_SLOTS = 65
"""Rows of the shared drop counters: row 0 for the main process, 1.. for loader workers."""


_REDUCED_READ = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
"""OpenCV read mode per JPEG downscale factor (libjpeg's DCT scaling: 1/2, 1/4, 1/8)."""

JPEG_SUFFIXES = (".jpg", ".jpeg")
"""Files whose decoder can shrink while decoding (`read_image`'s ``reduce``)."""


def read_image(path: Path, reduce: int = 1) -> np.ndarray:
    """Reads an image as uint8 [h, w, 3] BGR (EXIF orientation applied).

    Args:
        path: Image file.
        reduce: 1, 2, 4 or 8: decode a JPEG at 1/reduce of its size (each side rounded up), as
            libjpeg's DCT scaling does, which costs a fraction of a full decode.

    Raises:
        DatasetError: The file cannot be decoded.
    """
    img = cv2.imread(str(path), _REDUCED_READ[reduce])
    if img is None:
        raise DatasetError(f"{path}: cannot be decoded (changed since the scan?)")
    return img


def jpeg_reduction(shape: tuple[int, int], target: tuple[int, int]) -> int:
    """The largest DCT downscale factor (1, 2, 4, 8) that keeps an image at least ``target``.

    Args:
        shape: (height, width) of the stored image.
        target: (height, width) the image is resized to afterwards.

    Returns:
        The factor k with ceil(h / k) >= target height and ceil(w / k) >= target width, so the
        reduced decode is only ever shrunk, never enlarged, to the target.
    """
    (h, w), (th, tw) = shape, target
    for k in (8, 4, 2):
        if -(-h // k) >= th and -(-w // k) >= tw:
            return k
    return 1


def to_chw_rgb(img: np.ndarray) -> torch.Tensor:
    """uint8 [h, w, 3] BGR (any strides, e.g. a flipped view) -> uint8 tensor [3, h, w] RGB."""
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

    Randomness is a function of ``(seed, epoch, image)``: each training sample draws from a numpy
    generator seeded by ``seed``, the epoch and the image's index, so the augmentation does not
    depend on the number of loader workers, on the DDP rank or on whether the run was resumed.
    The epoch comes with the key (the training samplers of `yoloz.data.datamodule` yield
    ``(epoch, position)``) or, for a plain integer key, from :meth:`set_epoch`.
    Mosaic can be switched off at run time by :meth:`set_mosaic`; the switch and the drop
    counters live in shared memory so persistent loader workers see and update them.

    Args:
        index: The validated split.
        img_size: Network input long side (multiple of ``stride``).
        augment: Training pipeline when True.
        hyp: A complete hyp (`yoloz.schema.complete_hyp`, as the data module passes it);
            None: the defaults.
        stride: Largest model stride.
        rect: Evaluation only: batch images of similar aspect ratio with per-batch shapes.
        batch_size: Batch size used to compute the rectangular shapes.
        cache_images: Resized images cached at construction: ``"ram"`` (or True) in memory,
            ``"disk"`` as ``.npy`` files in ``cache_root`` (`yoloz.data.cache`); None or False:
            decoded at every use. Only the training pipeline reads the cache.
        seed: Base seed of the augmentation.
        reduced_decode: Decode JPEGs at 1/2, 1/4 or 1/8 of their size (libjpeg's DCT scaling)
            when that still holds ``img_size``, then resize as usual: much faster for large
            images, the same boxes, pixels that differ by the resampling (README, Data loading
            speed). False: the full decode YOLOv5 does.
        cache_root: Folder of the disk cache; default ``yoloz.paths.cache_dir()/images``.

    Raises:
        DatasetError: ``cache_images`` is not one of the values above, the disk cache cannot be
            written, or the RAM cache cannot fit into the available memory.
    """

    def __init__(
        self,
        index: SplitIndex,
        img_size: int = DEFAULT_IMG_SIZE,
        augment: bool = False,
        hyp: Mapping[str, Any] | None = None,
        stride: int = 32,
        rect: bool = False,
        batch_size: int = 16,
        cache_images: bool | str | None = None,
        seed: int = 0,
        reduced_decode: bool = False,
        cache_root: str | os.PathLike | None = None,
    ) -> None:
        if img_size % stride:
            raise ValueError(f"img_size {img_size} is not a multiple of the stride {stride}")
        self.index = index
        self.img_size = img_size
        self.augment = augment
        self.hyp = hyp_defaults() if hyp is None else dict(hyp)
        self.stride = stride
        self.seed = seed
        self.reduced_decode = bool(reduced_decode)
        self.cache_mode = cache_mode(cache_images)
        self.box_filter = BoxFilter.from_hyp(self.hyp)
        self._mosaic_p = float(self.hyp["mosaic"])
        self._mixup_p = float(self.hyp["mixup"])
        self._hsv = (float(self.hyp["hsv_h"]), float(self.hyp["hsv_s"]), float(self.hyp["hsv_v"]))
        self._flip_p = (float(self.hyp["flipud"]), float(self.hyp["fliplr"]))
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
        self._drops_view: tuple[int, np.ndarray] | None = None
        self.epoch = 0
        self._cache: list[np.ndarray] | None = None
        self._disk: DiskImageCache | None = None
        what = f"{index.split} image cache"
        if self.cache_mode == "ram":
            self._cache = build_ram_cache(self.decode_resized, n, self._cached_bytes(), what)
        elif self.cache_mode == "disk":
            variant = f"{img_size}-{self._interpolation_name()}-" + (
                "reduced" if self.reduced_decode else "full"
            )
            self._disk = DiskImageCache(index.image_files, variant, cache_root)
            self._disk.fill(self.decode_resized, what)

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

    def set_epoch(self, epoch: int) -> None:
        """The epoch whose augmentation integer keys get (keys ``(epoch, position)`` carry it)."""
        self.epoch = int(epoch)

    def sample_generator(self, epoch: int, i: int) -> np.random.Generator:
        """The augmentation randomness of image ``i`` in ``epoch``: the same in every process."""
        return np.random.default_rng([self.seed, epoch, i])

    def _count(self, counts: FilterCounts) -> None:
        # A numpy view of the shared counters (made once per process: a worker's tensor is its
        # own handle on the shared memory) adds without a torch dispatch per sample.
        pid = os.getpid()
        if self._drops_view is None or self._drops_view[0] != pid:
            self._drops_view = (pid, self._drops.numpy())
        info = get_worker_info()
        slot = 0 if info is None else 1 + info.id % (_COUNTER_SLOTS - 1)
        self._drops_view[1][slot] += counts.as_array()

    # ----------------------------------------------------------------- loading

    def _interpolation_name(self) -> str:
        return "linear" if self.augment else "area"

    def _target_size(self, h0: int, w0: int) -> tuple[int, int]:
        """(width, height) of an h0 x w0 image with its long side at ``img_size``."""
        r = self.img_size / max(h0, w0)
        return max(1, round(w0 * r)), max(1, round(h0 * r))

    def _cached_bytes(self) -> int:
        sizes = [self._target_size(int(h), int(w)) for h, w in self.index.shapes]
        return sum(3 * w * h for w, h in sizes)

    def load_resized(self, i: int) -> np.ndarray:
        """Image ``i`` resized so its long side is ``img_size`` (from the cache, if any).

        Returns:
            uint8 [h, w, 3] BGR; a cached image is shared, so it must not be modified.
        """
        if self._cache is not None:
            return self._cache[i]
        if self._disk is not None:
            return self._disk.load(i, self.decode_resized)
        return self.decode_resized(i)

    def decode_resized(self, i: int) -> np.ndarray:
        """Image ``i`` decoded and resized so its long side is ``img_size``; uint8 [h, w, 3].

        Training resizes bilinearly (as YOLOv5); evaluation shrinks with area averaging. With
        ``reduced_decode`` a JPEG is decoded at the smallest DCT scale that still holds the
        target size, then resized to exactly the size a full decode would give.
        """
        path = self.index.image_files[i]
        reduce = 1
        if self.reduced_decode and path.suffix.lower() in JPEG_SUFFIXES:
            h0, w0 = (int(v) for v in self.index.shapes[i])
            size = self._target_size(h0, w0)
            reduce = jpeg_reduction((h0, w0), (size[1], size[0]))
        if reduce > 1:
            img = read_image(path, reduce)
            if img.shape[:2] == (-(-h0 // reduce), -(-w0 // reduce)):
                if img.shape[:2] != (size[1], size[0]):
                    img = cv2.resize(img, size, interpolation=self._interpolation(0.5))
                return img
        img = read_image(path)  # also when a reduced read disagrees with the scanned shape
        h0, w0 = img.shape[:2]
        r = self.img_size / max(h0, w0)
        if r != 1:
            img = cv2.resize(img, self._target_size(h0, w0), interpolation=self._interpolation(r))
        return img

    def _interpolation(self, r: float) -> int:
        return cv2.INTER_LINEAR if (self.augment or r > 1) else cv2.INTER_AREA

    def _pixel_labels(self, i: int, img: np.ndarray) -> np.ndarray:
        h, w = img.shape[:2]
        return normalised_to_pixels(self.index.labels[i], w, h)

    def _base_meta(self, i: int) -> dict[str, Any]:
        h0, w0 = (int(v) for v in self.index.shapes[i])
        return {"path": str(self.index.image_files[i]), "image_id": int(i), "orig_shape": (h0, w0)}

    # ----------------------------------------------------------------- samples

    def __getitem__(self, key: int | tuple[int, int]) -> dict[str, Any]:
        epoch, position = key if isinstance(key, tuple) else (self.epoch, key)
        i = int(self.order[position])
        if self.augment:
            return self._train_sample(i, int(epoch))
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

    def _train_sample(self, i: int, epoch: int) -> dict[str, Any]:
        rng = self.sample_generator(epoch, i)
        use_mosaic = self.mosaic_enabled and rng.random() < self._mosaic_p
        meta = self._base_meta(i)
        if use_mosaic:
            img, labels = self._mosaic(i, rng)
            meta.update(ratio=(1.0, 1.0), pad=(0, 0), mosaic=True)
            if rng.random() < self._mixup_p:
                other = int(rng.integers(len(self)))
                img2, labels2 = self._mosaic(other, rng)
                img, labels = mixup(img, labels, img2, labels2, rng)
        else:
            img, labels, ratio, pad = self._single(i, rng)
            meta.update(ratio=ratio, pad=pad, mosaic=False)
        augment_hsv(img, rng, *self._hsv)
        # Flips are views; the one copy is the HWC BGR -> CHW RGB conversion below.
        if rng.random() < self._flip_p[0]:
            img, labels = flip_vertical(img, labels, contiguous=False)
        if rng.random() < self._flip_p[1]:
            img, labels = flip_horizontal(img, labels, contiguous=False)
        return {"image": to_chw_rgb(img), "labels": labels, "meta": meta}

    def _warp_ranges(self) -> dict[str, float]:
        return {
            k: float(self.hyp[k]) for k in ("degrees", "translate", "scale", "shear", "perspective")
        }

    def _warp(
        self,
        img: np.ndarray,
        labels: np.ndarray,
        rng: np.random.Generator,
        matrix: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        out, kept, counts = random_perspective(
            img,
            labels,
            (self.img_size, self.img_size),
            rng,
            self.box_filter,
            matrix=matrix,
            **self._warp_ranges(),
        )
        self._count(counts)
        return out, kept

    def _single(
        self, i: int, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, tuple[float, float], tuple[int, int]]:
        resized = self.load_resized(i)
        img, ratio, pad = letterbox(resized, self.img_size, scale_up=False)
        labels = self._pixel_labels(i, resized)
        labels[:, [1, 3]] = labels[:, [1, 3]] * ratio[0] + pad[0]
        labels[:, [2, 4]] = labels[:, [2, 4]] * ratio[1] + pad[1]
        h0, w0 = self.index.shapes[i]
        total_ratio = (resized.shape[1] * ratio[0] / w0, resized.shape[0] * ratio[1] / h0)
        img, labels = self._warp(img, labels, rng)
        return img, labels, total_ratio, pad

    def _tile_shape(self, i: int) -> tuple[int, int]:
        """(height, width) that `load_resized` gives for image ``i``, without decoding it."""
        if self._cache is not None:
            return self._cache[i].shape[:2]
        h0, w0 = (int(v) for v in self.index.shapes[i])
        w, h = self._target_size(h0, w0)
        return h, w

    def _mosaic(self, i: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Four images around a random centre of a 2s x 2s canvas, warped to s x s.

        The warp is drawn before the tiles are read (the random draws keep their order), so a
        tile that lies outside the part of the canvas the warp reads is not decoded: its
        pixels could not reach the output, which is bit-identical either way.
        """
        s = self.img_size
        xc, yc = (int(v) for v in rng.uniform(s / 2, 3 * s / 2, 2))
        tiles = [i, *rng.integers(0, len(self), 3).tolist()]
        matrix, _ = perspective_matrix((2 * s, 2 * s), (s, s), rng, **self._warp_ranges())
        window = source_window(matrix, (s, s))
        canvas = np.full((2 * s, 2 * s, 3), PAD_VALUE, np.uint8)
        all_labels = []
        for corner, tile in enumerate(tiles):
            tile = int(tile)
            h, w = self._tile_shape(tile)
            (x1a, y1a, x2a, y2a), (x1b, y1b, x2b, y2b) = _mosaic_regions(corner, xc, yc, w, h, s)
            seen = window is None or (
                x1a < window[2] and x2a > window[0] and y1a < window[3] and y2a > window[1]
            )
            if seen and x2a > x1a and y2a > y1a:
                img = self.load_resized(tile)
                if img.shape[:2] != (h, w):  # the file changed since the scan
                    h, w = img.shape[:2]
                    regions = _mosaic_regions(corner, xc, yc, w, h, s)
                    (x1a, y1a, x2a, y2a), (x1b, y1b, x2b, y2b) = regions
                canvas[y1a:y2a, x1a:x2a] = img[y1b:y2b, x1b:x2b]
            labels = normalised_to_pixels(self.index.labels[tile], w, h)
            labels[:, [1, 3]] += x1a - x1b
            labels[:, [2, 4]] += y1a - y1b
            all_labels.append(labels)
        labels = np.concatenate(all_labels, 0)
        labels[:, 1:] = labels[:, 1:].clip(0, 2 * s)
        return self._warp(canvas, labels, rng, matrix)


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
        img_size: int = DEFAULT_IMG_SIZE,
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
