"""Image and box transforms of the training and evaluation pipelines.

Images are HWC uint8 BGR numpy arrays (OpenCV's layout); boxes travel as ``labels`` float32
[n, 5] = (class, x1, y1, x2, y2) in pixels of the image they belong to.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import cv2
import numpy as np

from yoloz.schema import hyp_defaults

PAD_VALUE = 114
"""Grey used for letterbox and mosaic padding."""


# --------------------------------------------------------------------------- letterbox


def letterbox(
    img: np.ndarray,
    new_shape: int | tuple[int, int],
    color: tuple[int, int, int] = (PAD_VALUE, PAD_VALUE, PAD_VALUE),
    auto: bool = False,
    stride: int = 32,
    scale_up: bool = True,
) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """Resizes keeping the aspect ratio and pads to ``new_shape``.

    Args:
        img: uint8 [h0, w0, 3].
        new_shape: Target (height, width), or one int for a square.
        color: Padding colour.
        auto: Pad only up to the next multiple of ``stride`` instead of the full target.
        stride: Alignment used when ``auto`` is set.
        scale_up: Allow enlarging; when False images are only shrunk.

    Returns:
        ``(out, (gain_w, gain_h), (left, top))`` where out is uint8 [H, W, 3] and a point maps
        exactly as ``x_out = x_orig * gain_w + left``, ``y_out = y_orig * gain_h + top``. The
        gains are the realised ones (resized size / original size), so the inverse is exact.
    """
    target_h, target_w = (new_shape, new_shape) if isinstance(new_shape, int) else new_shape
    h0, w0 = img.shape[:2]
    r = min(target_h / h0, target_w / w0)
    if not scale_up:
        r = min(r, 1.0)
    new_w, new_h = max(1, round(w0 * r)), max(1, round(h0 * r))
    if auto:
        target_w = math.ceil(new_w / stride) * stride
        target_h = math.ceil(new_h / stride) * stride
    if (new_w, new_h) != (w0, h0):
        interpolation = cv2.INTER_AREA if r < 1 else cv2.INTER_LINEAR
        img = cv2.resize(img, (new_w, new_h), interpolation=interpolation)
    left, top = (target_w - new_w) // 2, (target_h - new_h) // 2
    right, bottom = target_w - new_w - left, target_h - new_h - top
    if left or top or right or bottom:
        img = cv2.copyMakeBorder(img, top, bottom, left, right, cv2.BORDER_CONSTANT, value=color)
    return img, (new_w / w0, new_h / h0), (left, top)


def unletterbox_boxes(
    boxes: np.ndarray, ratio: tuple[float, float], pad: tuple[int, int]
) -> np.ndarray:
    """Maps xyxy boxes from letterboxed pixels back to original pixels.

    Args:
        boxes: float [n, 4] xyxy in the letterboxed image.
        ratio: (gain_w, gain_h) from :func:`letterbox`.
        pad: (left, top) from :func:`letterbox`.

    Returns:
        float [n, 4] xyxy in original pixels.
    """
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[:, [0, 2]] = (out[:, [0, 2]] - pad[0]) / ratio[0]
    out[:, [1, 3]] = (out[:, [1, 3]] - pad[1]) / ratio[1]
    return out


# --------------------------------------------------------------------------- box filter


def _hyp_default(key: str) -> Any:
    return field(default_factory=lambda: hyp_defaults()[key])


@dataclass
class BoxFilter:
    """Which boxes survive a geometric transform.

    Defaults: the ``hyp`` values ``min_box_side``, ``min_box_area_ratio`` and
    ``max_box_aspect`` (`yoloz.schema.hyp_defaults`); `from_hyp` reads them from a hyp mapping.

    The tests are YOLOv5's ``box_candidates``, strict inequalities included: a box is kept when
    ``w > min_side and h > min_side and area ratio > min_area_ratio and aspect < max_aspect``.

    Attributes:
        min_side: Width and height must exceed this many output pixels (YOLOv5: 2).
        min_area_ratio: Visible area / area the box would have without clipping must exceed
            this; drops boxes that are mostly cut off by the crop (0: only empty boxes go).
        max_aspect: max(w/h, h/w) must stay below this (thin slivers left by clipping).
    """

    min_side: float = _hyp_default("min_box_side")
    min_area_ratio: float = _hyp_default("min_box_area_ratio")
    max_aspect: float = _hyp_default("max_box_aspect")

    @classmethod
    def from_hyp(cls, hyp: Mapping[str, Any] | None = None) -> BoxFilter:
        """The filter of a complete hyp (`yoloz.schema.complete_hyp`); None: the defaults."""
        hyp = hyp_defaults() if hyp is None else hyp
        return cls(
            min_side=float(hyp["min_box_side"]),
            min_area_ratio=float(hyp["min_box_area_ratio"]),
            max_aspect=float(hyp["max_box_aspect"]),
        )


@dataclass
class FilterCounts:
    """Boxes kept and dropped (by reason) by :func:`filter_boxes`."""

    kept: int = 0
    outside: int = 0
    small_side: int = 0
    small_area_ratio: int = 0
    aspect: int = 0

    def add(self, other: FilterCounts) -> None:
        """Adds another count in place."""
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    def as_array(self) -> np.ndarray:
        """int64 [5] in field order."""
        return np.asarray([getattr(self, f.name) for f in fields(self)], np.int64)

    @classmethod
    def names(cls) -> list[str]:
        """Field names in order."""
        return [f.name for f in fields(cls)]


def filter_boxes(
    unclipped: np.ndarray, clipped: np.ndarray, box_filter: BoxFilter
) -> tuple[np.ndarray, FilterCounts]:
    """Decides which transformed boxes to keep, counting each reason for dropping.

    Args:
        unclipped: float [n, 4] xyxy after the transform, before clipping to the image.
        clipped: float [n, 4] the same boxes clipped to the image.
        box_filter: Thresholds.

    Returns:
        Boolean keep mask [n] and the counts (a box is counted under its first failing test,
        in the order outside, small side, area ratio, aspect).
    """
    w_full = unclipped[:, 2] - unclipped[:, 0]
    h_full = unclipped[:, 3] - unclipped[:, 1]
    w = clipped[:, 2] - clipped[:, 0]
    h = clipped[:, 3] - clipped[:, 1]
    outside = (w <= 0) | (h <= 0)
    small = ~outside & ((w <= box_filter.min_side) | (h <= box_filter.min_side))
    ratio = (w * h) / np.maximum(w_full * h_full, 1e-9)
    low_area = ~outside & ~small & (ratio <= box_filter.min_area_ratio)
    aspect = np.maximum(w / np.maximum(h, 1e-9), h / np.maximum(w, 1e-9))
    thin = ~outside & ~small & ~low_area & (aspect >= box_filter.max_aspect)
    keep = ~(outside | small | low_area | thin)
    counts = FilterCounts(
        kept=int(keep.sum()),
        outside=int(outside.sum()),
        small_side=int(small.sum()),
        small_area_ratio=int(low_area.sum()),
        aspect=int(thin.sum()),
    )
    return keep, counts


# --------------------------------------------------------------------------- geometry


def perspective_matrix(
    in_shape: tuple[int, int],
    out_shape: tuple[int, int],
    rng: np.random.Generator,
    degrees: float = 0.0,
    translate: float = 0.0,
    scale: float = 0.0,
    shear: float = 0.0,
    perspective: float = 0.0,
) -> tuple[np.ndarray, float]:
    """Draws a random 3x3 warp: centre, perspective, rotate/scale, shear, translate.

    Every range defaults to 0 (no change of that kind); the training values are the ``hyp``
    keys of the same names (`yoloz.data.dataset.YoloDataset` passes them).

    Args:
        in_shape: (height, width) of the source image.
        out_shape: (height, width) of the output image.
        rng: Random generator.
        degrees: Rotation range +/- degrees.
        translate: Translation range +/- fraction of the output size around its centre.
        scale: Scale gain range 1 +/- scale.
        shear: Shear range +/- degrees.
        perspective: Perspective coefficient range +/- value (0 to 0.001 is sensible).

    Returns:
        The float64 [3, 3] matrix mapping source to output pixels, and the drawn scale gain.
    """
    h_in, w_in = in_shape
    h_out, w_out = out_shape
    to_centre = np.eye(3)
    to_centre[0, 2], to_centre[1, 2] = -w_in / 2, -h_in / 2
    persp = np.eye(3)
    persp[2, 0] = rng.uniform(-perspective, perspective)
    persp[2, 1] = rng.uniform(-perspective, perspective)
    angle = rng.uniform(-degrees, degrees)
    gain = rng.uniform(1 - scale, 1 + scale)
    rotate = np.eye(3)
    rotate[:2] = cv2.getRotationMatrix2D(center=(0, 0), angle=angle, scale=gain)
    shear_m = np.eye(3)
    shear_m[0, 1] = math.tan(math.radians(rng.uniform(-shear, shear)))
    shear_m[1, 0] = math.tan(math.radians(rng.uniform(-shear, shear)))
    move = np.eye(3)
    move[0, 2] = rng.uniform(0.5 - translate, 0.5 + translate) * w_out
    move[1, 2] = rng.uniform(0.5 - translate, 0.5 + translate) * h_out
    return move @ shear_m @ rotate @ persp @ to_centre, gain


def transform_boxes(boxes: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Warps xyxy boxes by a 3x3 matrix and takes the axis-aligned hull of the corners.

    Args:
        boxes: float [n, 4] xyxy.
        matrix: float [3, 3].

    Returns:
        float32 [n, 4] xyxy, not clipped.
    """
    n = len(boxes)
    if n == 0:
        return np.zeros((0, 4), np.float32)
    corners = np.ones((n * 4, 3))
    corners[:, :2] = boxes[:, [0, 1, 2, 3, 0, 3, 2, 1]].reshape(n * 4, 2)
    warped = corners @ matrix.T
    warped = warped[:, :2] / warped[:, 2:3]
    xs, ys = warped[:, 0].reshape(n, 4), warped[:, 1].reshape(n, 4)
    return np.stack([xs.min(1), ys.min(1), xs.max(1), ys.max(1)], 1).astype(np.float32)


def random_perspective(
    img: np.ndarray,
    labels: np.ndarray,
    out_shape: tuple[int, int],
    rng: np.random.Generator,
    box_filter: BoxFilter,
    degrees: float = 0.0,
    translate: float = 0.0,
    scale: float = 0.0,
    shear: float = 0.0,
    perspective: float = 0.0,
    matrix: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, FilterCounts]:
    """Random affine/perspective warp of an image and its boxes, then the box filter.

    Args:
        img: uint8 [h, w, 3].
        labels: float32 [n, 5] (class, x1, y1, x2, y2) in pixels of ``img``.
        out_shape: Output (height, width) (a mosaic canvas is warped into the smaller output).
        rng: Random generator.
        box_filter: Thresholds for dropping boxes after the warp.
        degrees: See :func:`perspective_matrix`.
        translate: See :func:`perspective_matrix`.
        scale: See :func:`perspective_matrix`.
        shear: See :func:`perspective_matrix`.
        perspective: See :func:`perspective_matrix`.
        matrix: The float64 [3, 3] warp, already drawn by :func:`perspective_matrix` with the
            same arguments (nothing is drawn from ``rng`` then); None draws it here.

    Returns:
        Warped uint8 [H, W, 3], surviving labels float32 [m, 5] clipped to the image, counts.
    """
    if matrix is None:
        matrix, _ = perspective_matrix(
            img.shape[:2], out_shape, rng, degrees, translate, scale, shear, perspective
        )
    h_out, w_out = out_shape
    border = (PAD_VALUE, PAD_VALUE, PAD_VALUE)
    if perspective:
        out = cv2.warpPerspective(img, matrix, (w_out, h_out), borderValue=border)
    else:
        out = cv2.warpAffine(img, matrix[:2], (w_out, h_out), borderValue=border)
    warped = transform_boxes(labels[:, 1:5], matrix)
    clipped = warped.copy()
    clipped[:, [0, 2]] = clipped[:, [0, 2]].clip(0, w_out)
    clipped[:, [1, 3]] = clipped[:, [1, 3]].clip(0, h_out)
    keep, counts = filter_boxes(warped, clipped, box_filter)
    kept = np.concatenate([labels[keep, :1], clipped[keep]], 1).astype(np.float32)
    return out, kept, counts


def source_window(
    matrix: np.ndarray, out_shape: tuple[int, int], margin: float = 3.0
) -> tuple[float, float, float, float] | None:
    """The part of the source image a warp by ``matrix`` into ``out_shape`` can read.

    The output rectangle is mapped back through the inverse warp; its bounding box, widened by
    ``margin`` pixels for the bilinear neighbours and OpenCV's fixed-point coordinates, holds
    every source pixel that influences the output. A mosaic tile outside it need not be decoded.

    Args:
        matrix: float [3, 3] source -> output.
        out_shape: Output (height, width).
        margin: Pixels added on every side.

    Returns:
        (x1, y1, x2, y2) in source pixels, or None when the inverse warp is not bounded there
        (a perspective whose horizon crosses the output).
    """
    h, w = out_shape
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], np.float64)
    src = corners @ np.linalg.inv(matrix).T
    if not (src[:, 2] > 1e-9).all() and not (src[:, 2] < -1e-9).all():
        return None
    xy = src[:, :2] / src[:, 2:3]
    x1, y1 = xy.min(0) - margin
    x2, y2 = xy.max(0) + margin
    return float(x1), float(y1), float(x2), float(y2)


# --------------------------------------------------------------------------- photometric


def augment_hsv(
    img: np.ndarray, rng: np.random.Generator, hgain: float, sgain: float, vgain: float
) -> np.ndarray:
    """Random hue, saturation and value gains through lookup tables (YOLOv5's HSV jitter).

    One draw ``r = uniform(-1, 1, 3) * (hgain, sgain, vgain) + 1`` (three values from ``rng``,
    none when every gain is 0) gives three multiplicative gains, applied in OpenCV's HSV
    space: ``h' = (h * r[0]) % 180`` (OpenCV hue is 0..179), ``s' = clip(s * r[1], 0, 255)``
    and ``v' = clip(v * r[2], 0, 255)``, truncated to uint8, as YOLOv5's ``augment_hsv``.
    The hue is scaled, not shifted: a hue of 0 (red) never moves.

    Args:
        img: uint8 [h, w, 3] BGR, modified in place.
        rng: Random generator.
        hgain: Hue gain range 1 +/- hgain.
        sgain: Saturation gain range 1 +/- sgain.
        vgain: Value gain range 1 +/- vgain.

    Returns:
        ``img`` (the same array).
    """
    if not (hgain or sgain or vgain):
        return img
    gh, gs, gv = rng.uniform(-1, 1, 3) * (hgain, sgain, vgain) + 1
    ramp = np.arange(256, dtype=np.float64)
    lut = np.empty((256, 1, 3), np.uint8)
    lut[:, 0, 0] = (ramp * gh) % 180
    lut[:, 0, 1] = np.clip(ramp * gs, 0, 255)
    lut[:, 0, 2] = np.clip(ramp * gv, 0, 255)
    # One 3-channel table lookup does what a split, three lookups and a merge would.
    hsv = cv2.LUT(cv2.cvtColor(img, cv2.COLOR_BGR2HSV), lut)
    cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR, dst=img)
    return img


def flip_horizontal(
    img: np.ndarray, labels: np.ndarray, contiguous: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Mirrors left-right.

    Args:
        img: uint8 [h, w, 3].
        labels: float32 [n, 5] (class, x1, y1, x2, y2) pixels.
        contiguous: Return a contiguous copy; False returns a view, for a caller that copies
            the image anyway (the training pipeline's final HWC -> CHW copy).

    Returns:
        Flipped image and labels.
    """
    w = img.shape[1]
    out = labels.copy()
    out[:, 1], out[:, 3] = w - labels[:, 3], w - labels[:, 1]
    return (cv2.flip(img, 1) if contiguous else img[:, ::-1]), out


def flip_vertical(
    img: np.ndarray, labels: np.ndarray, contiguous: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """Mirrors top-bottom; same arguments as :func:`flip_horizontal`."""
    h = img.shape[0]
    out = labels.copy()
    out[:, 2], out[:, 4] = h - labels[:, 4], h - labels[:, 2]
    return (cv2.flip(img, 0) if contiguous else img[::-1]), out


def mixup(
    img: np.ndarray,
    labels: np.ndarray,
    other_img: np.ndarray,
    other_labels: np.ndarray,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Blends two same-size training images and keeps the boxes of both.

    Args:
        img: uint8 [h, w, 3].
        labels: float32 [n, 5].
        other_img: uint8 [h, w, 3].
        other_labels: float32 [m, 5].
        rng: Random generator (blend weight ~ Beta(32, 32), i.e. close to 0.5).

    Returns:
        Blended uint8 [h, w, 3] and labels [n + m, 5].
    """
    weight = rng.beta(32.0, 32.0)
    blended = cv2.addWeighted(img, weight, other_img, 1.0 - weight, 0.0)
    return blended, np.concatenate([labels, other_labels], 0)
