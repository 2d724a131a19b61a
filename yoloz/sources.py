"""What detection reads: image and video files, folders and glob patterns, and image arrays.

`list_sources` expands a ``source=`` value into files, `read_image_bgr` and `video_frames`
decode them (OpenCV, BGR), and `as_bgr` checks an in-memory image array. Errors are
`SourceError`, one line naming the file.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, TypeAlias

import cv2
import numpy as np

from yoloz.data.formats.yolo import IMAGE_SUFFIXES
from yoloz.errors import YolozError

if TYPE_CHECKING:
    from PIL.Image import Image as PILImage

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv", ".webm")


#: Source prefixes of streams and downloads, which detection does not read.
URL_PREFIXES = ("http://", "https://", "rtsp://", "rtmp://", "rtp://", "udp://", "tcp://")


ImageInput: TypeAlias = "np.ndarray | str | os.PathLike[str] | PILImage"
"""One image: uint8 ``[h, w, 3]`` RGB array (or ``[h, w]`` grey), PIL image, or file path."""


class SourceError(YolozError):
    """A detection source is missing, empty or cannot be decoded."""


def as_bgr(image: np.ndarray, bgr: bool = False) -> np.ndarray:
    """Checks an image array and returns it as contiguous uint8 ``[h, w, 3]`` BGR.

    Args:
        image: uint8 ``[h, w, 3]`` RGB (BGR with ``bgr``) or ``[h, w]`` grey.
        bgr: The array is already BGR.

    Raises:
        ValueError: If the array is not uint8 ``[h, w]`` or ``[h, w, 3]``.
    """
    array = np.asarray(image)
    if array.dtype != np.uint8:
        raise ValueError(f"images must be uint8 arrays (0..255), got {array.dtype}")
    if array.ndim == 2:
        return np.ascontiguousarray(np.repeat(array[:, :, None], 3, axis=2))
    if array.ndim != 3 or array.shape[2] != 3:
        raise ValueError(f"images must be [h, w, 3] (or [h, w] grey), got {list(array.shape)}")
    return np.ascontiguousarray(array if bgr else array[:, :, ::-1])


@dataclass
class SourceItem:
    """One image file or video file to run detection on."""

    path: Path
    is_video: bool
    stem: str = ""


def list_sources(source: str | os.PathLike) -> list[SourceItem]:
    """Expands a source (image, video, folder or glob pattern) into files, sorted.

    A folder contributes its images and videos (not recursively). Output stems are made unique
    (``a.jpg`` and ``a.png`` become ``a`` and ``a_png``) so no output file overwrites another.

    Raises:
        SourceError: If the source does not exist, has an unsupported suffix or holds nothing,
            or is a webcam index (``source=0``) or a URL/stream, which are not supported.
    """
    text = str(source)
    if text.strip().isdigit():
        raise SourceError(
            f"source={text}: webcams are not supported; give an image, a folder, a video file "
            "or a glob pattern"
        )
    if text.lower().startswith(URL_PREFIXES):
        raise SourceError(
            f"source={text}: URLs and streams are not supported; download the file and give "
            "its path"
        )
    path = Path(text).expanduser()
    if any(ch in text for ch in "*?["):
        root = Path(text).parent if not any(ch in str(Path(text).parent) for ch in "*?[") else None
        pattern = Path(text).name
        if root is None:
            raise SourceError(f"{text}: wildcards are supported in the file name only")
        files = sorted(p for p in root.glob(pattern) if p.is_file())
    elif path.is_dir():
        files = sorted(p for p in path.iterdir() if p.is_file())
    elif path.is_file():
        suffix = path.suffix.lower()
        if suffix not in IMAGE_SUFFIXES + VIDEO_SUFFIXES:
            raise SourceError(
                f"{path}: unsupported file type {suffix or '(none)'}; images "
                f"{', '.join(IMAGE_SUFFIXES)} or videos {', '.join(VIDEO_SUFFIXES)}"
            )
        files = [path]
    else:
        raise SourceError(f"{path}: no such file or folder")
    items = [
        SourceItem(p, p.suffix.lower() in VIDEO_SUFFIXES)
        for p in files
        if p.suffix.lower() in IMAGE_SUFFIXES + VIDEO_SUFFIXES
    ]
    if not items:
        raise SourceError(f"{text}: no images or videos found")
    seen: set[str] = set()
    for item in items:
        stem = item.path.stem
        if stem in seen:
            stem = f"{stem}_{item.path.suffix.lower().lstrip('.')}"
        seen.add(stem)
        item.stem = stem
    return items


def read_image_bgr(path: str | os.PathLike) -> np.ndarray:
    """Reads an image file as uint8 ``[h, w, 3]`` BGR.

    Raises:
        SourceError: If the file cannot be decoded.
    """
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise SourceError(f"{path}: cannot be read as an image (unreadable, corrupt or empty)")
    return img


def video_frames(
    path: str | os.PathLike,
) -> tuple[Iterator[np.ndarray], int, float, tuple[int, int]]:
    """Opens a video: (frame iterator of uint8 BGR, frame count, fps, (width, height)).

    Raises:
        SourceError: If the file cannot be opened or has no frames.
    """
    capture = cv2.VideoCapture(str(path))
    ok, first = capture.read() if capture.isOpened() else (False, None)
    if not ok or first is None:
        capture.release()
        raise SourceError(f"{path}: cannot be read as a video (unreadable, corrupt or empty)")
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) or 0
    fps = float(capture.get(cv2.CAP_PROP_FPS)) or 25.0

    def frames() -> Iterator[np.ndarray]:
        frame = first
        try:
            while frame is not None:
                yield frame
                ok, frame = capture.read()
                if not ok:
                    break
        finally:
            capture.release()

    return frames(), count, fps, (first.shape[1], first.shape[0])
