"""The YOLO dataset format: ``data.yaml``, image lists, label files, validation and scan cache.

A dataset is described by a ``data.yaml``::

    path: /data/cones          # root; relative: to this file's folder (else, with a
                               # warning, to the current directory, as in YOLOv5)
    train: images/train        # a folder, a .txt list of images, an image, or a list of these
    val: images/val
    test: images/test          # optional
    names: [yellow, blue, orange, large_orange]   # or {0: yellow, 1: blue, ...}

Labels live where ``/images/`` is replaced by ``/labels/`` and the suffix by ``.txt``; each row
is ``class cx cy w h`` normalised to [0, 1], or a polygon ``class x1 y1 x2 y2 x3 y3 ...``
(segmentation exports), which becomes the box around its points, as in YOLOv5. Scanning
validates every file, reports per-file problems as warnings that name the file, and raises
:class:`DatasetError` for problems that make the dataset unusable. Nothing is ever written
next to the data: the scan cache lives in :func:`yoloz.paths.cache_dir`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from PIL import Image
from tqdm import tqdm

from yoloz.data.errors import DatasetError
from yoloz.paths import cache_dir

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
SPLITS = ("train", "val", "test")
COORD_TOLERANCE = 1e-3
"""Normalised coordinates may exceed [0, 1] by this much (rounding in converters); clipped."""
SCAN_VERSION = 2  # 2: polygon rows become boxes
"""Bumped whenever the scan's rules change, so old cache files are ignored."""
_EXIF_ORIENTATION = 0x0112


@dataclass(frozen=True)
class DataConfig:
    """A parsed ``data.yaml``.

    Attributes:
        yaml_path: The ``data.yaml`` file.
        root: Dataset root that relative split paths are resolved against.
        splits: Split name -> list of sources (folders, .txt lists or image files), absolute.
            Splits missing from the file are absent.
        names: Class names, index = class id.
    """

    yaml_path: Path
    root: Path
    splits: dict[str, list[Path]]
    names: list[str]

    @property
    def num_classes(self) -> int:
        """Number of classes."""
        return len(self.names)


@dataclass
class ScanSummary:
    """What the scan of one split found.

    Attributes:
        split: Split name.
        images: Usable images.
        boxes: Boxes kept over all usable images.
        backgrounds: Usable images without any box (missing or empty label file).
        duplicates_removed: Duplicate label rows dropped.
        duplicate_images: Image paths listed more than once (kept once).
        corrupt: Images skipped because the image or its label file is broken.
        polygons: Polygon rows (segments) turned into their bounding boxes.
        warnings: One message per problem, each naming its file.
    """

    split: str
    images: int = 0
    boxes: int = 0
    backgrounds: int = 0
    duplicates_removed: int = 0
    duplicate_images: int = 0
    corrupt: int = 0
    polygons: int = 0
    warnings: list[str] = field(default_factory=list)

    def line(self) -> str:
        """One-line human summary (polygon rows are named only when there were some)."""
        polygons = f", {self.polygons} polygons turned into boxes" if self.polygons else ""
        return (
            f"{self.split}: {self.images} images, {self.boxes} boxes{polygons}, "
            f"{self.backgrounds} backgrounds, {self.duplicates_removed} duplicate rows removed, "
            f"{self.duplicate_images} duplicate images removed, {self.corrupt} corrupt skipped"
        )


@dataclass
class SplitIndex:
    """The validated content of one split.

    Attributes:
        split: Split name.
        image_files: Usable images, in a stable (sorted) order; the position is the image id.
        shapes: int64 [N, 2] original (height, width) of each image, EXIF orientation applied.
        labels: N arrays float32 [n_i, 5] of (class, cx, cy, w, h), normalised.
        summary: Counts and warnings.
    """

    split: str
    image_files: list[Path]
    shapes: np.ndarray
    labels: list[np.ndarray]
    summary: ScanSummary

    def __len__(self) -> int:
        return len(self.image_files)


# --------------------------------------------------------------------------- data.yaml


def load_data_config(path: str | os.PathLike) -> DataConfig:
    """Reads and checks a ``data.yaml``.

    Args:
        path: The ``data.yaml`` file.

    Returns:
        The parsed configuration with absolute split sources.

    Raises:
        DatasetError: The file is missing or unreadable, ``names`` is missing or malformed,
            ``nc`` disagrees with ``names``, ``train`` is missing, or a split path does not exist.
    """
    yaml_path = Path(path).expanduser().resolve()
    if not yaml_path.is_file():
        raise DatasetError(f"{yaml_path}: data.yaml not found")
    try:
        raw = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as exc:
        raise DatasetError(f"{yaml_path}: cannot be read as YAML ({exc})") from exc
    if not isinstance(raw, dict):
        raise DatasetError(f"{yaml_path}: expected a mapping with train/val/names keys")

    names = _parse_names(raw.get("names"), yaml_path)
    if "nc" in raw and int(raw["nc"]) != len(names):
        raise DatasetError(f"{yaml_path}: nc={raw['nc']} but names lists {len(names)} classes")

    root = _dataset_root(raw.get("path"), yaml_path)

    if not raw.get("train"):
        raise DatasetError(f"{yaml_path}: no 'train' split given")
    splits: dict[str, list[Path]] = {}
    for split in SPLITS:
        value = raw.get(split)
        if not value:
            continue
        entries = value if isinstance(value, list) else [value]
        sources = []
        for entry in entries:
            source = Path(str(entry)).expanduser()
            source = source if source.is_absolute() else root / source
            if not source.exists():
                raise DatasetError(f"{yaml_path}: {split} path does not exist: {source}")
            sources.append(source)
        splits[split] = sources
    return DataConfig(yaml_path=yaml_path, root=root, splits=splits, names=names)


def _dataset_root(path: object, yaml_path: Path) -> Path:
    """The dataset root of a ``data.yaml``'s ``path`` key (its folder when unset).

    A relative ``path`` is taken relative to the yaml's folder; when nothing is there but the
    path exists under the current directory, that one is used with a warning: YOLOv5 resolves
    ``path`` against its own folder, where its users run it, so their files expect that.
    """
    root = Path(str(path or ".")).expanduser()
    if root.is_absolute():
        return root.resolve()
    beside = (yaml_path.parent / root).resolve()
    here = root.resolve()
    if not beside.exists() and here.exists():
        log.warning(
            "%s: path %s does not exist beside the yaml; using %s (relative to the current "
            "directory, as YOLOv5 does)",
            yaml_path,
            root,
            here,
        )
        return here
    return beside


def _parse_names(names: object, yaml_path: Path) -> list[str]:
    """Turns ``names`` (a list, or a map id -> name with ids 0..n-1) into a list."""
    if isinstance(names, list) and names:
        return [str(n) for n in names]
    if isinstance(names, dict) and names:
        try:
            by_id = {int(k): str(v) for k, v in names.items()}
        except (TypeError, ValueError) as exc:
            raise DatasetError(f"{yaml_path}: names keys must be integer class ids") from exc
        if sorted(by_id) != list(range(len(by_id))):
            raise DatasetError(f"{yaml_path}: names ids must be 0..{len(by_id) - 1} without gaps")
        return [by_id[i] for i in range(len(by_id))]
    raise DatasetError(f"{yaml_path}: 'names' must be a non-empty list or id->name mapping")


# --------------------------------------------------------------------------- file lists


def list_images(sources: Sequence[Path]) -> tuple[list[Path], int]:
    """Collects image files from folders (recursively), .txt lists and single images.

    Relative lines of a .txt list are relative to the list's folder.

    Args:
        sources: Existing folders, .txt files or image files.

    Returns:
        Sorted unique image paths, and how many duplicate entries were dropped.

    Raises:
        DatasetError: A list file names an image that does not exist.
    """
    found: list[Path] = []
    for source in sources:
        if source.is_dir():
            found += [
                p for p in source.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()
            ]
        elif source.suffix.lower() == ".txt":
            found += _read_image_list(source)
        elif source.suffix.lower() in IMAGE_SUFFIXES:
            found.append(source)
        else:
            raise DatasetError(f"{source}: not a folder, .txt image list or image file")
    resolved = [p.resolve() for p in found]
    unique = sorted(set(resolved))
    return unique, len(resolved) - len(unique)


def _read_image_list(list_file: Path) -> list[Path]:
    """Reads a .txt list of image paths (one per line)."""
    images = []
    for lineno, line in enumerate(list_file.read_text(encoding="utf-8").splitlines(), 1):
        entry = line.strip()
        if not entry:
            continue
        path = Path(entry).expanduser()
        path = path if path.is_absolute() else list_file.parent / path
        if not path.is_file():
            raise DatasetError(f"{list_file}:{lineno}: image not found: {path}")
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            raise DatasetError(f"{list_file}:{lineno}: not an image file: {path}")
        images.append(path)
    return images


def label_path_for(image: Path) -> Path:
    """The label file of an image: last ``/images/`` -> ``/labels/``, suffix -> ``.txt``."""
    text = str(image)
    marker, replacement = f"{os.sep}images{os.sep}", f"{os.sep}labels{os.sep}"
    if marker in text:
        head, tail = text.rsplit(marker, 1)
        text = head + replacement + tail
    return Path(text).with_suffix(".txt")


# --------------------------------------------------------------------------- per-file checks


def inspect_image(path: Path) -> tuple[tuple[int, int] | None, str | None]:
    """Checks an image file without decoding all its pixels.

    Args:
        path: Image file.

    Returns:
        ``((height, width), None)`` with EXIF orientation applied, or ``(None, problem)``.
    """
    try:
        if path.stat().st_size == 0:
            return None, "empty image file (0 bytes)"
        with Image.open(path) as im:
            width, height = im.size
            image_format = im.format
            im.verify()  # must come straight after open
        with Image.open(path) as im:
            orientation = im.getexif().get(_EXIF_ORIENTATION, 1)
    except Exception as exc:  # PIL raises many types for broken files
        return None, f"unreadable image ({type(exc).__name__}: {exc})"
    if image_format == "JPEG" and not _jpeg_has_end_marker(path):
        return None, "truncated JPEG (no end-of-image marker)"
    if width < 2 or height < 2:
        return None, f"image too small ({width}x{height})"
    if orientation in (5, 6, 7, 8):
        width, height = height, width
    return (height, width), None


def _jpeg_has_end_marker(path: Path) -> bool:
    with open(path, "rb") as f:
        f.seek(-2, os.SEEK_END)
        return f.read(2) == b"\xff\xd9"


@dataclass
class LabelFile:
    """A parsed label file.

    Attributes:
        labels: float32 [n, 5] (class, cx, cy, w, h), duplicates removed, clipped to [0, 1].
        duplicates: Duplicate rows removed.
        missing: The file does not exist.
        problem: Why the file cannot be used, or None.
        bad_class: ``(line, class id)`` of the first class id >= num_classes, or None.
        polygons: Rows that were polygons (``class x1 y1 x2 y2 x3 y3 ...``, as segmentation
            exports such as Roboflow's write), turned into their bounding boxes.
    """

    labels: np.ndarray
    duplicates: int = 0
    polygons: int = 0
    missing: bool = False
    problem: str | None = None
    bad_class: tuple[int, int] | None = None


def parse_label_file(path: Path, num_classes: int) -> LabelFile:
    """Reads and validates one label file.

    Args:
        path: Label file (may be missing: a background image).
        num_classes: Number of class names; ids at or above it are reported in ``bad_class``.

    Returns:
        The parsed file; ``problem`` is set when it cannot be used.
    """
    empty = np.zeros((0, 5), np.float32)
    if not path.is_file():
        return LabelFile(empty, missing=True)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        return LabelFile(empty, problem=f"unreadable label file ({exc})")
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    polygons = 0
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        is_polygon = len(parts) >= 7 and len(parts) % 2 == 1
        if len(parts) != 5 and not is_polygon:
            return LabelFile(
                empty,
                problem=(
                    f"line {lineno}: expected 5 columns (class cx cy w h) or a polygon (class "
                    f"x1 y1 x2 y2 x3 y3 ...), found {len(parts)}"
                ),
            )
        try:
            values = [float(p) for p in parts]
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            return LabelFile(empty, problem=f"line {lineno}: non-numeric value {bad!r}")
        if not all(np.isfinite(values)):
            return LabelFile(empty, problem=f"line {lineno}: non-finite value")
        if values[0] < 0 or values[0] != int(values[0]):
            return LabelFile(
                empty, problem=f"line {lineno}: class id {parts[0]!r} is not a non-negative integer"
            )
        if is_polygon:
            values = [values[0], *polygon_to_box(values[1:])]
            polygons += 1
        rows.append(values)
        line_numbers.append(lineno)
    if not rows:
        return LabelFile(empty)
    labels = np.asarray(rows, np.float32)
    problem = _coordinate_problem(labels, line_numbers)
    if problem:
        return LabelFile(empty, problem=problem)
    over = np.nonzero(labels[:, 0] >= num_classes)[0]
    bad_class = (line_numbers[over[0]], int(labels[over[0], 0])) if len(over) else None
    labels[:, 1:] = np.clip(labels[:, 1:], 0.0, 1.0)
    unique, first = np.unique(labels, axis=0, return_index=True)
    deduplicated = labels[np.sort(first)]
    return LabelFile(
        deduplicated,
        duplicates=len(labels) - len(unique),
        bad_class=bad_class,
        polygons=polygons,
    )


def polygon_to_box(points: Sequence[float]) -> list[float]:
    """The box ``[cx, cy, w, h]`` of a polygon ``[x1, y1, x2, y2, ...]``: min/max of its points.

    YOLOv5 trains detection on segment labels the same way (the box around the points).
    """
    xy = np.asarray(points, np.float64).reshape(-1, 2)
    (x1, y1), (x2, y2) = xy.min(0), xy.max(0)
    return [(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1]


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _coordinate_problem(labels: np.ndarray, line_numbers: list[int]) -> str | None:
    """Describes the first non-positive size or out-of-range coordinate, if any."""
    size_bad = np.nonzero((labels[:, 3] <= 0) | (labels[:, 4] <= 0))[0]
    if len(size_bad):
        i = size_bad[0]
        w, h = labels[i, 3], labels[i, 4]
        return f"line {line_numbers[i]}: non-positive width or height ({w:g}, {h:g})"
    lo, hi = -COORD_TOLERANCE, 1.0 + COORD_TOLERANCE
    xywh = labels[:, 1:]
    x1, x2 = xywh[:, 0] - xywh[:, 2] / 2, xywh[:, 0] + xywh[:, 2] / 2
    y1, y2 = xywh[:, 1] - xywh[:, 3] / 2, xywh[:, 1] + xywh[:, 3] / 2
    outside = (xywh < lo).any(1) | (xywh > hi).any(1)
    outside |= (x1 < lo) | (y1 < lo) | (x2 > hi) | (y2 > hi)
    bad = np.nonzero(outside)[0]
    if len(bad):
        i = bad[0]
        values = " ".join(f"{v:g}" for v in xywh[i])
        return f"line {line_numbers[i]}: coordinates outside [0, 1] ({values})"
    return None


# --------------------------------------------------------------------------- split scan


def scan_split(
    config: DataConfig,
    split: str,
    use_cache: bool = True,
    progress: bool = True,
    workers: int = 8,
) -> SplitIndex:
    """Validates every image and label of a split (or loads the result from the scan cache).

    Per-file problems are logged as warnings naming the file; the image is skipped. The cache
    file is keyed by the file list with sizes and mtimes, so any change triggers a fresh scan.

    Args:
        config: Parsed ``data.yaml``.
        split: "train", "val" or "test".
        use_cache: Read and write the scan cache in :func:`yoloz.paths.cache_dir`.
        progress: Show a progress bar while scanning.
        workers: Threads used to inspect files.

    Returns:
        The usable images and labels of the split.

    Raises:
        DatasetError: The split is not defined, has no images or no usable image, a class id is
            >= the number of names, or (train only) no image has any label.
    """
    if split not in config.splits:
        raise DatasetError(f"{config.yaml_path}: split '{split}' is not defined")
    images, duplicate_images = list_images(config.splits[split])
    if not images:
        sources = ", ".join(str(s) for s in config.splits[split])
        raise DatasetError(f"{config.yaml_path}: no images found for split '{split}' in {sources}")
    label_files = [label_path_for(p) for p in images]
    key = _cache_key(images, label_files, config.num_classes)
    cache_file = cache_dir() / "scans" / f"{split}-{key}.npz"

    index = _load_cache(cache_file, split, images) if use_cache else None
    if index is None:
        index = _scan_files(config, split, images, label_files, progress, workers)
        index.summary.duplicate_images = duplicate_images
        if duplicate_images:
            index.summary.warnings.append(
                f"{split}: {duplicate_images} image paths listed more than once (kept once)"
            )
        if use_cache:
            _save_cache(cache_file, index)
    for message in index.summary.warnings:
        log.warning(message)
    log.info("%s", index.summary.line())
    _check_usable(config, index)
    return index


def _check_usable(config: DataConfig, index: SplitIndex) -> None:
    if not len(index):
        raise DatasetError(
            f"{config.yaml_path}: split '{index.split}' has no usable image "
            f"({index.summary.corrupt} corrupt skipped)"
        )
    if index.split == "train" and index.summary.boxes == 0:
        raise DatasetError(
            f"{config.yaml_path}: no labels at all in split 'train' "
            f"(label files expected next to images with /images/ replaced by /labels/, "
            f"e.g. {label_path_for(index.image_files[0])})"
        )


def _scan_files(
    config: DataConfig,
    split: str,
    images: list[Path],
    label_files: list[Path],
    progress: bool,
    workers: int,
) -> SplitIndex:
    summary = ScanSummary(split=split)
    kept_images: list[Path] = []
    shapes: list[tuple[int, int]] = []
    labels: list[np.ndarray] = []
    bad_classes: list[str] = []

    def check(i: int) -> tuple[tuple[int, int] | None, str | None, LabelFile]:
        shape, problem = inspect_image(images[i])
        return shape, problem, parse_label_file(label_files[i], config.num_classes)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        results = pool.map(check, range(len(images)), chunksize=32)
        bar = tqdm(
            results, total=len(images), desc=f"scan {split}", disable=not progress, leave=False
        )
        for i, (shape, image_problem, label) in enumerate(bar):
            if label.bad_class is not None:
                line, cls = label.bad_class
                bad_classes.append(f"{label_files[i]}:{line}: class id {cls}")
            if image_problem:
                summary.corrupt += 1
                summary.warnings.append(f"{images[i]}: {image_problem}; skipped")
                continue
            if label.problem:
                summary.corrupt += 1
                summary.warnings.append(f"{label_files[i]}: {label.problem}; image skipped")
                continue
            if label.duplicates:
                summary.duplicates_removed += label.duplicates
                summary.warnings.append(
                    f"{label_files[i]}: {label.duplicates} duplicate rows removed"
                )
            summary.polygons += label.polygons
            kept_images.append(images[i])
            shapes.append(shape)  # type: ignore[arg-type]
            labels.append(label.labels)
            summary.boxes += len(label.labels)
            summary.backgrounds += int(len(label.labels) == 0)
    if bad_classes:
        more = f" (and {len(bad_classes) - 3} more files)" if len(bad_classes) > 3 else ""
        raise DatasetError(
            f"{bad_classes[0]} >= number of names ({config.num_classes}) in "
            f"{config.yaml_path}; also: {'; '.join(bad_classes[1:3]) or 'none'}{more}"
        )
    summary.images = len(kept_images)
    return SplitIndex(
        split=split,
        image_files=kept_images,
        shapes=np.asarray(shapes, np.int64).reshape(-1, 2),
        labels=labels,
        summary=summary,
    )


# --------------------------------------------------------------------------- scan cache


def _file_signature(path: Path) -> tuple[int, int]:
    try:
        st = path.stat()
    except FileNotFoundError:
        return -1, -1
    return st.st_size, st.st_mtime_ns


def _cache_key(images: Iterable[Path], label_files: Iterable[Path], num_classes: int) -> str:
    digest = hashlib.sha256(f"v{SCAN_VERSION};nc={num_classes}".encode())
    for image, label in zip(images, label_files, strict=True):
        digest.update(
            f"{image}|{_file_signature(image)}|{label}|{_file_signature(label)}\n".encode()
        )
    return digest.hexdigest()[:32]


def _save_cache(cache_file: Path, index: SplitIndex) -> None:
    cache_file.parent.mkdir(parents=True, exist_ok=True)
    counts = np.asarray([len(lab) for lab in index.labels], np.int64)
    stacked = np.concatenate(index.labels) if index.labels else np.zeros((0, 5), np.float32)
    summary = {k: v for k, v in vars(index.summary).items() if k != "warnings"}
    tmp = cache_file.with_name(cache_file.name + f".{os.getpid()}.tmp.npz")
    np.savez(
        tmp,
        images=np.asarray([str(p) for p in index.image_files], dtype=str),
        shapes=index.shapes,
        counts=counts,
        labels=stacked.astype(np.float32),
        warnings=np.asarray(index.summary.warnings, dtype=str),
        summary=np.asarray(json.dumps(summary)),
    )
    os.replace(tmp, cache_file)


def _load_cache(cache_file: Path, split: str, images: list[Path]) -> SplitIndex | None:
    if not cache_file.is_file():
        return None
    try:
        with np.load(cache_file, allow_pickle=False) as data:
            files = [Path(p) for p in data["images"].tolist()]
            counts = data["counts"]
            stacked = data["labels"]
            shapes = data["shapes"]
            warnings = data["warnings"].tolist()
            summary = ScanSummary(**json.loads(str(data["summary"])), warnings=warnings)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("%s: unreadable scan cache (%s); rescanning", cache_file, exc)
        return None
    if not set(files) <= set(images) or summary.split != split:
        return None
    labels = np.split(stacked, np.cumsum(counts)[:-1]) if len(counts) else []
    return SplitIndex(split, files, shapes.reshape(-1, 2), list(labels), summary)
