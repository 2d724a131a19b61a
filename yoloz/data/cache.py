"""Caches of decoded, resized training images: in RAM or as ``.npy`` files in our cache dir.

``cache_images`` takes YOLOv5's values: ``ram`` keeps every resized training image in memory
(built once, shared copy-on-write with forked loader workers); ``disk`` writes each one as an
uncompressed ``.npy`` under ``yoloz.paths.cache_dir()/images/`` (never beside the dataset, unlike
YOLOv5's ``--cache disk``), so later epochs and later runs load an array instead of decoding a
JPEG. A disk entry is named by a hash of the image's resolved path, size and modification time;
its folder by the resize it holds, so a changed image or setting is decoded again.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from yoloz.data.errors import DatasetError
from yoloz.paths import cache_dir

log = logging.getLogger(__name__)

CACHE_MODES = ("ram", "disk")
"""The values of ``cache_images`` that cache (False, None or "none" do not)."""


def cache_mode(value: object) -> str | None:
    """Normalises a ``cache_images`` value: ``"ram"``, ``"disk"`` or None (no cache).

    True means ``"ram"`` (YOLOv5's ``--cache`` without a value); False, None, ``"none"``,
    ``"false"`` and ``""`` mean no cache.

    Raises:
        DatasetError: Any other value.
    """
    if value is None or value is False:
        return None
    if value is True:
        return "ram"
    text = str(value).strip().lower()
    if text in ("", "none", "false", "no", "off"):
        return None
    if text == "true":
        return "ram"
    if text in CACHE_MODES:
        return text
    raise DatasetError(f"cache_images={value!r}: expected false, ram or disk")


def _load_many(
    load: Callable[[int], np.ndarray], indices: Sequence[int], threads: int
) -> list[np.ndarray]:
    """``[load(i) for i in indices]`` on a few threads (decoding and resizing release the GIL)."""
    if threads <= 1 or len(indices) < 2:
        return [load(i) for i in indices]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(load, indices))


def _threads() -> int:
    return max(1, min(8, os.cpu_count() or 1))


def _available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where it cannot be read)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def build_ram_cache(
    load: Callable[[int], np.ndarray], count: int, expected_bytes: int, what: str
) -> list[np.ndarray]:
    """Decodes and resizes ``count`` images into memory.

    Args:
        load: Image ``i`` -> uint8 [h, w, 3], decoded and resized.
        count: Number of images.
        expected_bytes: Bytes the cache will take (from the scanned shapes).
        what: Name of the split, for the messages.

    Raises:
        DatasetError: The cache cannot fit into the memory available now.
    """
    available = _available_memory()
    gib = expected_bytes / 2**30
    if available is not None and expected_bytes > 0.9 * available:
        raise DatasetError(
            f"cache_images=ram: {what} needs {gib:.1f} GiB, {available / 2**30:.1f} GiB "
            "available; use cache_images=disk or false"
        )
    start = time.perf_counter()
    images = _load_many(load, range(count), _threads())
    log.info(
        "%s: %d images cached in RAM (%.2f GiB, %.1f s)",
        what,
        count,
        gib,
        time.perf_counter() - start,
    )
    return images


class DiskImageCache:
    """Resized images as ``.npy`` files under ``root/<variant>/``.

    Args:
        files: The images, in dataset order.
        variant: Names the resize (size, interpolation, decode); a folder per variant.
        root: Parent folder; default ``yoloz.paths.cache_dir()/images``.

    Raises:
        DatasetError: The folder cannot be created or written.
    """

    def __init__(
        self, files: Sequence[Path], variant: str, root: str | os.PathLike | None = None
    ) -> None:
        base = Path(root) if root is not None else cache_dir() / "images"
        self.folder = base / variant
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            probe = self.folder / f".write-test-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as error:
            raise DatasetError(
                f"cache_images=disk: cannot write to {self.folder} ({error.strerror or error})"
            ) from error
        self.paths = [self.folder / f"{_entry_name(f)}.npy" for f in files]

    def fill(self, load: Callable[[int], np.ndarray], what: str) -> None:
        """Writes every missing entry (decoded and resized by ``load``)."""
        missing = [i for i, p in enumerate(self.paths) if not p.is_file()]
        if not missing:
            log.info("%s: %d images cached on disk in %s", what, len(self.paths), self.folder)
            return
        start = time.perf_counter()

        def write(i: int) -> int:
            img = load(i)
            self._write(i, img)
            return img.nbytes

        written = sum(_load_many(write, missing, _threads()))
        log.info(
            "%s: %d of %d images written to the disk cache %s (%.2f GiB, %.1f s)",
            what,
            len(missing),
            len(self.paths),
            self.folder,
            written / 2**30,
            time.perf_counter() - start,
        )

    def _write(self, i: int, img: np.ndarray) -> None:
        path = self.paths[i]
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.{id(img)}.npy")
        try:
            np.save(tmp, np.ascontiguousarray(img), allow_pickle=False)
            os.replace(tmp, path)
        except OSError as error:
            tmp.unlink(missing_ok=True)
            raise DatasetError(
                f"cache_images=disk: cannot write {path} ({error.strerror or error})"
            ) from error

    def load(self, i: int, fallback: Callable[[int], np.ndarray]) -> np.ndarray:
        """Entry ``i``; a missing or unreadable entry is decoded by ``fallback`` and rewritten."""
        try:
            return np.load(self.paths[i], allow_pickle=False)
        except (OSError, ValueError, EOFError):
            img = fallback(i)
            self._write(i, img)
            return img


def _entry_name(path: Path) -> str:
    """Hash of the resolved path, size and modification time of an image."""
    resolved = path.resolve()
    stat = resolved.stat()
    key = f"{resolved}|{stat.st_size}|{stat.st_mtime_ns}"
    return hashlib.sha1(key.encode()).hexdigest()[:24]
