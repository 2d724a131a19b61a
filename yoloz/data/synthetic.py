"""Procedural traffic-cone scenes seen from a race car: the dataset that works offline.

Each image is drawn from its own generator seeded by ``(seed, image index)``, so a dataset is
deterministic for a seed and any image can be regenerated alone. A scene is a pinhole camera
(random field of view, height, pitch and roll) looking along a track whose centre line is a
random quadratic curve; blue cones line the left edge and yellow cones the right edge, small
and large orange cones mark start/finish lines and corners, and further rows of cones stand on
other parts of the circuit. Cones are drawn far to near with their stripes, a shaded side and a
ground shadow, over varied sky, background, ground and track surfaces; lighting, haze, blur,
sensor noise and an occluding car nose vary per image. Boxes are the hull of the drawn cone
polygon clipped to the image; cones hidden by nearer cones or the car, or cut by the border to a
sliver, are not labelled.

Class ids follow `yoloz.classes.CONE_CLASSES`: 0 yellow, 1 blue, 2 orange, 3 large_orange.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
import yaml
from tqdm import tqdm

from yoloz.classes import CONE_CLASSES
from yoloz.data.formats.convert import seeded_split
from yoloz.paths import cache_dir

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1
"""Bumped whenever the drawing changes; part of the cache key, so old datasets are rebuilt."""
YELLOW, BLUE, ORANGE, LARGE_ORANGE = range(len(CONE_CLASSES))
SPLIT_FRACTIONS = (0.65, 0.15, 0.20)

# Cone geometry in metres: height, base plate side, body width at the bottom and at the top.
_SMALL_CONE = (0.325, 0.228, 0.19, 0.035)
_LARGE_CONE = (0.505, 0.285, 0.25, 0.045)
# Body colour, stripe colour (BGR) and stripe bands as fractions of the body height.
_CONE_LOOK = {
    YELLOW: ((20, 200, 245), (35, 35, 35), ((0.42, 0.62),)),
    BLUE: ((170, 75, 15), (235, 235, 235), ((0.42, 0.62),)),
    ORANGE: ((25, 105, 250), (240, 240, 240), ((0.42, 0.60),)),
    LARGE_ORANGE: ((25, 100, 245), (240, 240, 240), ((0.30, 0.42), (0.58, 0.70))),
}
_MIN_LABEL_HEIGHT = 5.0
"""Cones whose drawn height is below this many pixels are not drawn (nor labelled)."""


@dataclass(frozen=True)
class SyntheticConfig:
    """What to generate.

    Attributes:
        num_images: Images in total (split 65:15:20 into train/val/test).
        width: Image width in pixels.
        height: Image height in pixels.
        seed: Base seed; image i uses the generator seeded by (seed, i).
        jpeg_quality: JPEG quality of the written images.
    """

    num_images: int = 400
    width: int = 640
    height: int = 384
    seed: int = 0
    jpeg_quality: int = 92

    def key(self) -> str:
        """Short hash of the generator version and parameters (the cache folder name)."""
        text = json.dumps({"version": GENERATOR_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


# --------------------------------------------------------------------------- camera


@dataclass
class Camera:
    """Pinhole camera at height ``height`` above flat ground, pitched down, rolled.

    World axes: x right, y up, z forward (metres); image axes: u right, v down (pixels).
    """

    focal: float
    cx: float
    cy: float
    height: float
    pitch: float
    roll: float

    def project(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, ...]:
        """World points (broadcast arrays) -> (u, v, depth); depth <= 0 is behind the camera."""
        sp, cp = math.sin(self.pitch), math.cos(self.pitch)
        dy = y - self.height
        depth = -dy * sp + z * cp
        down = -dy * cp - z * sp
        safe = np.maximum(depth, 1e-6)
        u = self.focal * x / safe
        v = self.focal * down / safe
        sr, cr = math.sin(self.roll), math.cos(self.roll)
        return self.cx + u * cr - v * sr, self.cy + u * sr + v * cr, depth

    def horizon(self, width: int) -> np.ndarray:
        """Image points [2, 2] of the horizon line at u = -width and u = 2*width."""
        v0 = -self.focal * math.tan(self.pitch)
        us = np.array([-1.5 * width, 1.5 * width])
        sr, cr = math.sin(self.roll), math.cos(self.roll)
        return np.stack([self.cx + us * cr - v0 * sr, self.cy + us * sr + v0 * cr], 1)


def _random_camera(rng: np.random.Generator, width: int, height: int, slow: bool) -> Camera:
    hfov = math.radians(rng.uniform(28.0, 42.0) if slow else rng.uniform(30.0, 56.0))
    return Camera(
        focal=width / (2 * math.tan(hfov / 2)),
        cx=width / 2 + rng.normal(0, 4),
        cy=height / 2 + rng.normal(0, 4),
        height=rng.uniform(0.55, 1.0) if slow else rng.uniform(0.75, 1.35),
        pitch=math.radians(rng.uniform(4.0, 11.0) if slow else rng.uniform(0.5, 7.0)),
        roll=math.radians(rng.normal(0, 1.5)),
    )


# --------------------------------------------------------------------------- scene layout


@dataclass
class ConeSpec:
    """One cone on the ground: class and base centre (x, z) in metres."""

    cls: int
    x: float
    z: float


@dataclass
class Track:
    """Centre line x(z) = offset + heading * z + curvature * z**2 and half width (metres)."""

    offset: float
    heading: float
    curvature: float
    half_width: float

    def centre(self, z: np.ndarray | float) -> np.ndarray | float:
        """Lateral position of the centre line at distance z."""
        return self.offset + self.heading * z + self.curvature * z * z


def _track_cones(rng: np.random.Generator, slow: bool) -> tuple[list[ConeSpec], Track]:
    """Cones of the track the car drives on, plus orange markers and other circuit parts.

    A slow section (tight, densely coned, seen up close) gives the larger boxes.
    """
    track = Track(
        offset=rng.uniform(-1.1, 1.1),
        heading=rng.uniform(-0.25, 0.25),
        curvature=rng.uniform(-0.006, 0.006) if rng.random() < 0.5 else rng.uniform(-0.035, 0.035),
        half_width=rng.uniform(1.3, 1.8) if slow else rng.uniform(1.5, 2.4),
    )
    centre, half_width, curvature = track.centre, track.half_width, track.curvature
    spacing = rng.uniform(1.3, 2.2) if slow else rng.uniform(1.8, 3.2)
    z_far = rng.uniform(14.0, 24.0) if slow else rng.uniform(26.0, 45.0)

    cones: list[ConeSpec] = []
    start_line = rng.uniform(4.0, 18.0) if rng.random() < 0.25 else None
    corner = abs(curvature) > 0.012 and rng.random() < 0.7
    corner_z = rng.uniform(6.0, 18.0)
    for side, cls, missing in ((-1, BLUE, 0.06), (1, YELLOW, 0.02)):
        z = rng.uniform(0.4, spacing) + 1.2
        while z < z_far:
            zj = z + rng.normal(0, 0.12)
            x = centre(zj) + side * (half_width + rng.normal(0, 0.06))
            z += spacing * rng.uniform(0.9, 1.1)
            if rng.random() < missing:
                continue
            kind = cls
            if start_line is not None and abs(zj - start_line) < 2.5 * spacing:
                kind = ORANGE
            outer_side = 1 if curvature < 0 else -1
            if corner and side == outer_side and abs(zj - corner_z) < 1.6 * spacing:
                kind = ORANGE
            cones.append(ConeSpec(kind, x, zj))
    if start_line is not None:
        for side in (-1, 1):
            for dz in (-0.6, 0.6):
                x = centre(start_line + dz) + side * (half_width + 0.45)
                cones.append(ConeSpec(LARGE_ORANGE, x, start_line + dz))
    for _ in range(int(rng.choice(3, p=[0.4, 0.4, 0.2]))):
        cones += _far_row(rng, z_far)
    if slow and rng.random() < 0.4:
        cones += _hairpin_row(rng, curvature)
    return cones, track


def _hairpin_row(rng: np.random.Generator, curvature: float) -> list[ConeSpec]:
    """The outer edge of a hairpin crossing the view a few metres ahead (the big boxes)."""
    z0 = rng.uniform(2.6, 6.0)
    tilt = rng.uniform(-0.3, 0.3)
    cls = BLUE if curvature > 0 else YELLOW  # the outer edge of a right turn is the left one
    xs = np.arange(rng.uniform(-2.0, -1.0), 2.0, rng.uniform(0.9, 1.5))
    return [ConeSpec(cls, float(x), z0 + tilt * float(x)) for x in xs]


def _far_row(rng: np.random.Generator, z_far: float) -> list[ConeSpec]:
    """A distant row of cones on another part of the circuit (mostly small in the image)."""
    side = rng.choice([-1, 1])
    lateral = side * rng.uniform(7.0, 16.0)
    slope = rng.uniform(-0.25, 0.25)
    cls = rng.choice([BLUE, YELLOW], p=[0.48, 0.52])
    z0 = rng.uniform(8.0, 16.0)
    n = int(rng.integers(3, 8))
    spacing = rng.uniform(2.5, 4.5)
    return [
        ConeSpec(int(cls), lateral + slope * k * spacing, z0 + k * spacing)
        for k in range(n)
        if z0 + k * spacing < z_far
    ]


# --------------------------------------------------------------------------- background


@dataclass
class Lighting:
    """Per-image light: sun side (-1 left, 1 right), shade depth, shadow strength and offset."""

    sun_side: float
    shade: float
    shadow: float
    shadow_dx: float
    shadow_dz: float


def _random_lighting(rng: np.random.Generator) -> Lighting:
    overcast = rng.random() < 0.35
    return Lighting(
        sun_side=float(rng.choice([-1.0, 1.0])),
        shade=rng.uniform(0.8, 0.92) if overcast else rng.uniform(0.55, 0.8),
        shadow=rng.uniform(0.1, 0.25) if overcast else rng.uniform(0.3, 0.55),
        shadow_dx=rng.uniform(-0.35, 0.35),
        shadow_dz=rng.uniform(0.05, 0.45),
    )


_SKIES = (
    ((235, 180, 110), (245, 225, 205)),  # clear blue
    ((190, 185, 180), (225, 222, 220)),  # overcast
    ((200, 160, 140), (170, 200, 240)),  # evening
    ((225, 200, 170), (250, 245, 240)),  # hazy bright
)
_GROUNDS = (
    (60, 130, 80),  # green grass
    (70, 150, 150),  # dry grass
    (95, 100, 105),  # asphalt lot
    (120, 135, 150),  # gravel / concrete
    (80, 115, 95),  # dark field
)


def _jitter_colour(rng: np.random.Generator, colour: tuple[int, ...], amount: float) -> np.ndarray:
    return np.clip(np.asarray(colour, np.float32) + rng.normal(0, amount, 3), 0, 255)


def _draw_background(
    rng: np.random.Generator, cam: Camera, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Sky gradient, skyline, ground; returns the image and the horizon line points."""
    horizon = cam.horizon(width)
    top, bottom = _SKIES[int(rng.integers(len(_SKIES)))]
    top = _jitter_colour(rng, top, 12)
    bottom = _jitter_colour(rng, bottom, 10)
    t = np.linspace(0, 1, height, dtype=np.float32)[:, None]
    column = (top[None] * (1 - t) + bottom[None] * t).astype(np.uint8)
    img = cv2.resize(column[:, None, :], (width, height), interpolation=cv2.INTER_NEAREST)
    _draw_skyline(rng, img, horizon, width)
    ground = _jitter_colour(rng, _GROUNDS[int(rng.integers(len(_GROUNDS)))], 10)
    far = 3 * height
    ground_poly = np.array(
        [horizon[0], horizon[1], [horizon[1][0], far], [horizon[0][0], far]], np.float32
    )
    _fill(img, ground_poly, ground)
    return img, horizon


def _draw_skyline(rng: np.random.Generator, img: np.ndarray, horizon: np.ndarray, w: int) -> None:
    """Tree line or buildings standing on the horizon."""
    (u0, v0), (u1, v1) = horizon
    xs = np.linspace(-0.2 * w, 1.2 * w, 24)
    base = v0 + (xs - u0) * (v1 - v0) / (u1 - u0)
    kind = rng.random()
    if kind < 0.55:
        heights = np.abs(rng.normal(0, 1, len(xs))).cumsum()
        heights = 4 + 18 * (heights - heights.min()) / (np.ptp(heights) + 1e-6) * rng.uniform(
            0.3, 1.0
        )
        colour = _jitter_colour(rng, (50, 85, 55), 12)
        pts = np.concatenate([np.stack([xs, base - heights], 1), [[xs[-1], base[-1] + 2]]])
        pts = np.concatenate([pts, [[xs[0], base[0] + 2]]])
        _fill(img, pts.astype(np.float32), colour)
    elif kind < 0.85:
        for _ in range(int(rng.integers(2, 7))):
            x0 = rng.uniform(-0.1, 1.0) * w
            bw, bh = rng.uniform(20, 120), rng.uniform(6, 30)
            y0 = v0 + (x0 - u0) * (v1 - v0) / (u1 - u0)
            colour = _jitter_colour(rng, (150, 150, 150), 30)
            rect = np.array([[x0, y0 - bh], [x0 + bw, y0 - bh], [x0 + bw, y0 + 2], [x0, y0 + 2]])
            _fill(img, rect.astype(np.float32), colour)


def _draw_track(rng: np.random.Generator, img: np.ndarray, cam: Camera, track: Track) -> None:
    """Asphalt surface between the track edges (sometimes none: cones alone mark the track)."""
    if rng.random() < 0.25:
        return
    zs = np.geomspace(0.3, 150.0, 40)
    margin = track.half_width + rng.uniform(0.3, 1.0)
    xs = np.concatenate([track.centre(zs) - margin, (track.centre(zs) + margin)[::-1]])
    zz = np.concatenate([zs, zs[::-1]])
    u, v, _ = cam.project(xs, np.zeros_like(xs), zz)
    _fill(img, np.stack([u, v], 1).astype(np.float32), _jitter_colour(rng, (85, 88, 92), 12))


@lru_cache(maxsize=4)
def _noise_bank(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Fixed noise textures (uint8 around 128): fine sensor noise and smooth ground blotches."""
    rng = np.random.default_rng([GENERATOR_VERSION, height, width])
    fine = np.clip(rng.normal(128, 40, (2 * height, 2 * width, 3)), 0, 255).astype(np.uint8)
    coarse = rng.normal(0, 1, (2 * height // 16, 2 * width // 16)).astype(np.float32)
    coarse = cv2.resize(coarse, (2 * width, 2 * height), interpolation=cv2.INTER_CUBIC)
    coarse = np.clip(128 + 40 * coarse, 0, 255).astype(np.uint8)
    return fine, cv2.merge([coarse] * 3)


def _crop(bank: np.ndarray, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    y, x = int(rng.integers(0, height)), int(rng.integers(0, width))
    return bank[y : y + height, x : x + width]


# --------------------------------------------------------------------------- cones


_SHIFT = 4  # fixed-point bits for sub-pixel polygon drawing
_SCALE = 1 << _SHIFT


def _fill(img: np.ndarray, pts: np.ndarray, colour: np.ndarray | tuple) -> None:
    poly = np.round(pts * _SCALE).astype(np.int32)
    cv2.fillPoly(img, [poly], tuple(float(c) for c in colour), cv2.LINE_AA, _SHIFT)


@dataclass
class DrawnCone:
    """A cone in image space: class, depth, the hull box (x1, y1, x2, y2) and its polygons."""

    cls: int
    depth: float
    box: np.ndarray
    polygons: list[tuple[np.ndarray, np.ndarray]]
    shadow: tuple[np.ndarray, float]


def _cone_geometry(
    spec: ConeSpec, cam: Camera, light: Lighting, rng: np.random.Generator, width: int
) -> DrawnCone | None:
    """Projects one cone into coloured image polygons (back to front), or None if not visible."""
    h, base, bottom_w, top_w = _LARGE_CONE if spec.cls == LARGE_ORANGE else _SMALL_CONE
    size_jitter = rng.uniform(0.95, 1.05)
    h, base, bottom_w, top_w = (v * size_jitter for v in (h, base, bottom_w, top_w))
    u_axis, v_axis, depth = cam.project(
        np.array([spec.x, spec.x]), np.array([0.0, h]), np.array([spec.z, spec.z])
    )
    if float(depth[0]) < 0.4 or abs(v_axis[0] - v_axis[1]) < _MIN_LABEL_HEIGHT:
        return None
    px_per_m = cam.focal / float(depth[0])
    detail_px = abs(v_axis[0] - v_axis[1])
    reach = base * px_per_m
    if u_axis.max() < -reach or u_axis.min() > width + reach:
        return None
    body, stripe, bands = _CONE_LOOK[spec.cls]
    body = _jitter_colour(rng, body, 8)
    stripe = _jitter_colour(rng, stripe, 6)

    def width_at(t: float) -> float:
        return bottom_w + (top_w - bottom_w) * t

    # Quads in the cone's vertical plane: lateral offsets xs and heights ys (metres), 4 each.
    plate_h = 0.03 * h / 0.325
    xs = [np.array([-base, base, base, -base]) / 2]
    ys = [np.array([0, 0, plate_h, plate_h])]
    colours = [body * 0.55]
    edges = [plate_h / h] + [t for band in bands for t in band] + [1.0]
    shaded = -light.sun_side  # the side away from the sun
    for k in range(len(edges) - 1):
        t0, t1 = edges[k], edges[k + 1]
        w0, w1 = width_at(t0), width_at(t1)
        colour = stripe if k % 2 == 1 else body
        band_ys = np.array([t0, t0, t1, t1]) * h
        xs += [
            np.array([-w0, w0, w1, -w1]) / 2,
            np.array([0.0, shaded * w0 / 2, shaded * w1 / 2, 0.0]),
            -shaded * np.array([0.12 * w0, 0.26 * w0, 0.26 * w1, 0.12 * w1]),
        ]
        ys += [band_ys] * 3
        colours += [colour, colour * light.shade, np.minimum(colour * 1.15, 255)]
        if detail_px < 14:  # shading and highlights are invisible on tiny cones
            xs, ys, colours = xs[:-1], ys[:-1], colours[:-1]
            if detail_px < 8:
                xs, ys, colours = xs[:-1], ys[:-1], colours[:-1]
    lateral, height = np.concatenate(xs), np.concatenate(ys)
    u, v, _ = cam.project(spec.x + lateral, height, np.full_like(lateral, spec.z))
    quads = np.stack([u, v], 1).astype(np.float32).reshape(-1, 4, 2)
    box = np.array([u.min(), v.min(), u.max(), v.max()], np.float32)
    sx, sz = spec.x + light.shadow_dx * h * 2, spec.z + light.shadow_dz * h * 2
    su, sv, _ = cam.project(np.array(sx), np.array(0.0), np.array(sz))
    shadow = (np.array([float(su), float(sv), base * px_per_m * 0.9, base * px_per_m * 0.3]), 1.0)
    return DrawnCone(spec.cls, float(depth[0]), box, list(zip(quads, colours, strict=True)), shadow)


def _draw_shadows(img: np.ndarray, cones: list[DrawnCone], strength: float) -> None:
    mask = np.zeros(img.shape[:2], np.uint8)
    for cone in cones:
        (u, v, a, b), _ = cone.shadow
        cv2.ellipse(
            mask,
            (round(u * _SCALE), round(v * _SCALE)),
            (max(1, round(a * _SCALE)), max(1, round(b * _SCALE))),
            0,
            0,
            360,
            255,
            -1,
            cv2.LINE_AA,
            _SHIFT,
        )
    factor = 255 - (mask.astype(np.float32) * strength).astype(np.uint8)
    cv2.multiply(img, cv2.merge([factor] * 3), dst=img, scale=1 / 255)


def _draw_cone(img: np.ndarray, cone: DrawnCone) -> None:
    fixed = np.round(np.stack([p for p, _ in cone.polygons]) * _SCALE).astype(np.int32)
    for poly, (_, colour) in zip(fixed, cone.polygons, strict=True):
        cv2.fillPoly(img, [poly], colour.tolist(), cv2.LINE_AA, _SHIFT)


def _visible_fraction(box: np.ndarray, nearer: list[np.ndarray]) -> float:
    """Area of ``box`` not covered by the largest single overlap with nearer boxes."""
    area = max((box[2] - box[0]) * (box[3] - box[1]), 1e-6)
    worst = 0.0
    for other in nearer:
        iw = min(box[2], other[2]) - max(box[0], other[0])
        ih = min(box[3], other[3]) - max(box[1], other[1])
        if iw > 0 and ih > 0:
            worst = max(worst, iw * ih / area)
    return 1.0 - worst


# --------------------------------------------------------------------------- one image


def render_scene(
    rng: np.random.Generator, width: int = 640, height: int = 384
) -> tuple[np.ndarray, np.ndarray]:
    """Draws one cone scene.

    Args:
        rng: Generator that decides everything about the scene.
        width: Image width in pixels.
        height: Image height in pixels.

    Returns:
        Image uint8 [height, width, 3] BGR, and labels float32 [n, 5] of (class, x1, y1, x2, y2)
        in pixels, clipped to the image.
    """
    for _ in range(_LAYOUT_ATTEMPTS):
        layout = _random_layout(rng, width, height)
        if _CONES_PER_IMAGE[0] <= len(layout.labels) <= _CONES_PER_IMAGE[1]:
            break
    img, _ = _draw_background(rng, layout.cam, width, height)
    _draw_track(rng, img, layout.cam, layout.track)
    fine, coarse = _noise_bank(height, width)
    # Ground and sky blotches (uneven surfaces, clouds).
    blotch = rng.uniform(0.08, 0.3)
    cv2.addWeighted(img, 1.0, _crop(coarse, rng, height, width), blotch, -128 * blotch, dst=img)
    _draw_shadows(img, layout.cones, layout.light.shadow)
    for cone in layout.cones:
        _draw_cone(img, cone)
    if layout.nose is not None:
        _draw_car_nose(rng, img, layout.nose)
    _finish_photometric(rng, img, fine)
    return img, layout.labels


_LAYOUT_ATTEMPTS = 6
_CONES_PER_IMAGE = (10, 25)
"""Layouts are redrawn (up to _LAYOUT_ATTEMPTS times) until the labelled count is in range."""


@dataclass
class Layout:
    """Everything about a scene that decides the labels: camera, light, track, cones, car."""

    cam: Camera
    light: Lighting
    track: Track
    cones: list[DrawnCone]
    nose: np.ndarray | None
    labels: np.ndarray


def _random_layout(rng: np.random.Generator, width: int, height: int) -> Layout:
    slow = rng.random() < 0.3
    cam = _random_camera(rng, width, height, slow)
    light = _random_lighting(rng)
    specs, track = _track_cones(rng, slow)
    drawn = [c for s in specs if (c := _cone_geometry(s, cam, light, rng, width)) is not None]
    drawn.sort(key=lambda c: -c.depth)
    nose = _car_nose_shape(rng, width, height) if rng.random() < 0.3 else None
    occluder = None if nose is None else np.array([*nose.min(0), *nose.max(0)], np.float32)
    labels = _visible_labels(drawn, occluder, width, height)
    return Layout(cam, light, track, drawn, nose, labels)


def _car_nose_shape(rng: np.random.Generator, w: int, h: int) -> np.ndarray:
    """Outline float32 [4, 2] of the car's nose rising from the bottom edge."""
    centre, half = w * rng.uniform(0.35, 0.65), w * rng.uniform(0.12, 0.3)
    top = h * (1 - rng.uniform(0.06, 0.16))
    return np.array(
        [
            [centre - half, h],
            [centre - 0.6 * half, top],
            [centre + 0.6 * half, top],
            [centre + half, h],
        ],
        np.float32,
    )


def _draw_car_nose(rng: np.random.Generator, img: np.ndarray, outline: np.ndarray) -> None:
    grey = rng.uniform(25, 70)
    _fill(img, outline, np.clip(grey + rng.normal(0, 6, 3), 0, 255))


def _visible_labels(
    drawn: list[DrawnCone], occluder: np.ndarray | None, width: int, height: int
) -> np.ndarray:
    """Boxes of cones that remain recognisable after occlusion and truncation."""
    rows = []
    for k, cone in enumerate(drawn):
        box = cone.box
        nearer = [c.box for c in drawn[k + 1 :]]
        if occluder is not None:
            nearer.append(occluder)
        if _visible_fraction(box, nearer) < 0.45:
            continue
        clipped = box.copy()
        clipped[[0, 2]] = clipped[[0, 2]].clip(0, width)
        clipped[[1, 3]] = clipped[[1, 3]].clip(0, height)
        full_area = (box[2] - box[0]) * (box[3] - box[1])
        cw, ch = clipped[2] - clipped[0], clipped[3] - clipped[1]
        if cw < 2 or ch < 3 or cw * ch < 0.35 * full_area:
            continue
        rows.append([cone.cls, *clipped])
    return np.asarray(rows, np.float32).reshape(-1, 5)


def _finish_photometric(rng: np.random.Generator, img: np.ndarray, fine: np.ndarray) -> None:
    """Exposure, white balance, contrast and haze (one LUT), then blur and sensor noise."""
    h, w = img.shape[:2]
    gain = rng.uniform(0.65, 1.25)
    balance = rng.normal(1.0, 0.05, 3)
    contrast = rng.uniform(0.7, 1.15)
    haze = rng.uniform(0.0, 0.3) if rng.random() < 0.35 else 0.0
    ramp = np.arange(256, dtype=np.float32)[:, None]
    lut = (ramp - 128) * contrast + 128
    lut = lut * gain * balance[None]
    lut = lut * (1 - haze) + 200 * haze
    cv2.LUT(img, np.clip(lut, 0, 255).astype(np.uint8).reshape(256, 1, 3), dst=img)
    blur = rng.random()
    if blur < 0.3:
        cv2.GaussianBlur(img, (0, 0), rng.uniform(0.5, 1.1), dst=img)
    elif blur < 0.42:
        length = int(rng.integers(3, 7))
        kernel = np.zeros((length, length), np.float32)
        kernel[length // 2] = 1.0 / length
        cv2.filter2D(img, -1, kernel, dst=img)
    sigma = rng.uniform(0.02, 0.12)
    cv2.addWeighted(img, 1.0, _crop(fine, rng, h, w), sigma, -128 * sigma, dst=img)


# --------------------------------------------------------------------------- dataset


def _render_and_write(args: tuple[Path, SyntheticConfig, int, str]) -> tuple[int, np.ndarray]:
    out_dir, config, i, split = args
    rng = np.random.default_rng([config.seed, i])
    img, labels = render_scene(rng, config.width, config.height)
    name = f"{i:06d}"
    cv2.imwrite(
        str(out_dir / "images" / split / f"{name}.jpg"),
        img,
        [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality],
    )
    rows = [
        f"{int(c)} {(x1 + x2) / 2 / config.width:.6f} {(y1 + y2) / 2 / config.height:.6f} "
        f"{(x2 - x1) / config.width:.6f} {(y2 - y1) / config.height:.6f}"
        for c, x1, y1, x2, y2 in labels.tolist()
    ]
    (out_dir / "labels" / split / f"{name}.txt").write_text("".join(r + "\n" for r in rows))
    return i, labels


def split_assignment(num_images: int, seed: int) -> list[str]:
    """Seeded 65:15:20 split of image indices; returns the split name of each index."""
    return seeded_split(num_images, seed, SPLIT_FRACTIONS)


def generate_dataset(
    out_dir: str | os.PathLike,
    config: SyntheticConfig = SyntheticConfig(),
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Writes a synthetic cone dataset in YOLO format.

    Layout: ``images/{train,val,test}/NNNNNN.jpg``, ``labels/...txt``, ``data.yaml`` and
    ``generator.json`` (parameters and box counts).

    Args:
        out_dir: Target folder; must not exist or be empty.
        config: What to generate.
        workers: Processes used for drawing.
        progress: Show a progress bar.

    Returns:
        Path of the written ``data.yaml``.

    Raises:
        FileExistsError: ``out_dir`` exists and is not empty.
    """
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out}: exists and is not empty; choose a new folder")
    splits = split_assignment(config.num_images, config.seed)
    for split in ("train", "val", "test"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    jobs = [(out, config, i, splits[i]) for i in range(config.num_images)]
    counts = np.zeros(len(CONE_CLASSES), np.int64)
    if workers > 1:
        with ProcessPoolExecutor(workers) as pool:
            results = pool.map(_render_and_write, jobs, chunksize=8)
            for _, labels in tqdm(results, total=len(jobs), disable=not progress, desc="cones"):
                counts += np.bincount(labels[:, 0].astype(int), minlength=len(CONE_CLASSES))
    else:
        for job in tqdm(jobs, disable=not progress, desc="cones"):
            _, labels = _render_and_write(job)
            counts += np.bincount(labels[:, 0].astype(int), minlength=len(CONE_CLASSES))
    data = {
        "path": ".",
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "names": list(CONE_CLASSES),
    }
    (out / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    info = {
        "generator_version": GENERATOR_VERSION,
        **asdict(config),
        "boxes_per_class": dict(zip(CONE_CLASSES, counts.tolist(), strict=True)),
    }
    (out / "generator.json").write_text(json.dumps(info, indent=2) + "\n")
    return out / "data.yaml"


def ensure_synthetic_dataset(
    num_images: int = 400,
    width: int = 640,
    height: int = 384,
    seed: int = 0,
    root: str | os.PathLike | None = None,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Returns the synthetic dataset's ``data.yaml``, generating it on first use.

    The dataset lives in ``<root>/synthetic_cones/<key>`` where the key hashes the generator
    version and parameters, so a change of either produces a fresh dataset. Generation writes
    to a temporary folder and renames it, so concurrent callers (DDP ranks) are safe.

    Args:
        num_images: Images in total.
        width: Image width.
        height: Image height.
        seed: Base seed.
        root: Parent folder; default :func:`yoloz.paths.cache_dir`.
        workers: Processes used for drawing.
        progress: Show a progress bar while generating.

    Returns:
        Path of ``data.yaml``.
    """
    config = SyntheticConfig(num_images=num_images, width=width, height=height, seed=seed)
    base = Path(root) if root is not None else cache_dir()
    target = base / "synthetic_cones" / f"n{num_images}-{width}x{height}-s{seed}-{config.key()}"
    if (target / "data.yaml").is_file():
        return target / "data.yaml"
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    log.info("generating %d synthetic cone images into %s", num_images, target)
    generate_dataset(tmp, config, workers=workers, progress=progress)
    try:
        os.rename(tmp, target)
    except OSError:  # another process finished first
        shutil.rmtree(tmp, ignore_errors=True)
        if not (target / "data.yaml").is_file():
            raise
    return target / "data.yaml"
