"""One class palette and box drawing, shared by detection, evaluation plots and tools.

Colours are RGB tuples of ints in 0..255 everywhere in this module. Cone classes get their cone
colour (:data:`CONE_COLORS`, keyed by :func:`~yoloz.classes.normalise_class_name`, so
``yellow_cone`` or ``Large Orange`` find theirs); any other dataset gets
:func:`palette_color`. Drawing works on uint8 ``[h, w, 3]`` images in either channel order:
pass ``bgr=True`` for OpenCV's BGR images (what ``cv2.imread`` returns and ``cv2.imwrite``
expects) and the RGB colours are swapped when drawn. Matplotlib takes :func:`to_hex`.
"""

from __future__ import annotations

import colorsys
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from torch import Tensor

from yoloz.classes import CONE_CLASSES, normalise_class_name

Color = tuple[int, int, int]

#: RGB colour of each cone class (`yoloz.classes.CONE_CLASSES`), by normalised class name. They
#: read on photos and on the white background of plots alike (a pure yellow would vanish on
#: white).
CONE_COLORS: dict[str, Color] = dict(
    zip(
        CONE_CLASSES,
        (
            (255, 204, 0),  # yellow
            (30, 80, 220),  # blue
            (255, 128, 0),  # orange
            (204, 68, 0),  # large orange
        ),
        strict=True,
    )
)
#: RGB colour of the marks for missed objects (no class colour is this pure red).
MISS_COLOR: Color = (255, 0, 0)


def palette_color(index: int) -> Color:
    """A distinct, deterministic RGB colour for class ``index`` (golden-ratio hue steps)."""
    hue = (0.12 + index * 0.618033988749895) % 1.0
    r, g, b = colorsys.hsv_to_rgb(hue, 0.85, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


def class_colors(class_names: Sequence[str]) -> list[Color]:
    """RGB colour per class: cone colours when every class is a known cone, else the palette.

    Mixing cone colours with palette colours could give two classes nearly the same colour, so
    the cone colours are used only for a dataset made entirely of cone classes.
    """
    keys = [normalise_class_name(n) for n in class_names]
    if keys and all(k in CONE_COLORS for k in keys):
        return [CONE_COLORS[k] for k in keys]
    return [palette_color(i) for i in range(len(class_names))]


def to_bgr(color: Color) -> Color:
    """Swaps an RGB colour into OpenCV's BGR order (and back)."""
    return color[2], color[1], color[0]


def to_hex(color: Color) -> str:
    """An RGB colour as matplotlib's ``"#rrggbb"``."""
    return "#{:02x}{:02x}{:02x}".format(*color)


def line_width_for(shape: Sequence[int]) -> int:
    """Box line width in pixels for an image of ``(h, w, ...)``: about 1 px per 400 px of side."""
    return max(1, round((shape[0] + shape[1]) / 800))


def text_color(color: Color) -> Color:
    """Black or white, whichever reads better on a tag of RGB ``color``."""
    r, g, b = color
    return (0, 0, 0) if 0.299 * r + 0.587 * g + 0.114 * b > 140 else (255, 255, 255)


def draw_box(
    img: np.ndarray,
    box: Sequence[float],
    color: Color,
    label: str | None = None,
    line_width: int | None = None,
    bgr: bool = False,
) -> None:
    """Draws one xyxy box (and a filled label tag above it) into ``img``, in place.

    Args:
        img: uint8 ``[h, w, 3]``, RGB (or BGR with ``bgr``); must be writable and contiguous.
        box: (x1, y1, x2, y2) in ``img`` pixels.
        color: RGB colour.
        label: Text of the tag; None or empty draws the box only.
        line_width: Line width in pixels (default :func:`line_width_for` the image).
        bgr: ``img`` is in OpenCV's BGR order.
    """
    lw = line_width or line_width_for(img.shape)
    ink = to_bgr(color) if bgr else color
    x1, y1, x2, y2 = (round(float(v)) for v in box)
    cv2.rectangle(img, (x1, y1), (x2, y2), ink, lw, cv2.LINE_AA)
    if not label:
        return
    scale = max(lw / 3, 0.35)
    thickness = max(lw - 1, 1)
    (tw, th), baseline = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    above = y1 - th - baseline - 2 >= 0
    top = y1 - th - baseline - 2 if above else y1
    cv2.rectangle(img, (x1, top), (x1 + tw + 2, top + th + baseline + 2), ink, -1)
    cv2.putText(
        img,
        label,
        (x1 + 1, top + th + 1),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        text_color(color),  # black or white: the same in both channel orders
        thickness,
        cv2.LINE_AA,
    )


def detection_rows(detections: Any) -> np.ndarray:
    """Detections as a float ``[n, 6]`` array (x1, y1, x2, y2, confidence, class).

    Args:
        detections: A ``[n, 6]`` tensor or array, or any object with ``to_tensor()`` giving one
            (such as :class:`yoloz.inference.Detections`).
    """
    if hasattr(detections, "to_tensor"):
        detections = detections.to_tensor()
    if isinstance(detections, Tensor):
        detections = detections.detach().float().cpu().numpy()
    return np.asarray(detections, dtype=np.float64).reshape(-1, 6)


def draw_detections(
    img: np.ndarray,
    detections: Any,
    class_names: Sequence[str],
    colors: Sequence[Color] | None = None,
    show_labels: bool = True,
    show_conf: bool = True,
    line_width: int | None = None,
    bgr: bool = False,
) -> np.ndarray:
    """Returns a copy of ``img`` with detections drawn in class colours.

    Args:
        img: uint8 ``[h, w, 3]``, RGB (or BGR with ``bgr``).
        detections: ``[n, 6]`` (x1, y1, x2, y2, confidence, class) in ``img`` pixels, as a tensor
            or array, or a :class:`yoloz.inference.Detections`.
        class_names: Names by class index (all of the model's classes: they pick the colours).
        colors: RGB colour per class (default :func:`class_colors`).
        show_labels: Write the class name next to each box.
        show_conf: Append the confidence to the label.
        line_width: Box line width (default from the image size).
        bgr: ``img`` is in OpenCV's BGR order.

    Returns:
        uint8 ``[h, w, 3]`` in the channel order of ``img``.
    """
    out = np.ascontiguousarray(img).copy()
    colors = list(colors) if colors is not None else class_colors(class_names)
    rows = detection_rows(detections)
    # Lowest confidence first so the most confident boxes end up on top.
    for row in rows[np.argsort(rows[:, 4], kind="stable")]:
        cls = int(row[5])
        name = class_names[cls] if 0 <= cls < len(class_names) else str(cls)
        label = None
        if show_labels:
            label = f"{name} {row[4]:.2f}" if show_conf else name
        color = colors[cls] if 0 <= cls < len(colors) else palette_color(cls)
        draw_box(out, row[:4], color, label, line_width, bgr=bgr)
    return out
