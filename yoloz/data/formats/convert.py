"""Converters into the YOLO format (FSOCO Supervisely JSON, COCO JSON) and a seeded splitter.

Converters read the source dataset and write a new folder; the source is never modified.
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from yoloz.classes import CONE_CLASSES, FSOCO_CLASSES
from yoloz.data.errors import DatasetError
from yoloz.data.formats.yolo import IMAGE_SUFFIXES, list_images

FSOCO_WATERMARK_PX = 140
"""Width of the watermark border around FSOCO images."""
DEFAULT_FRACTIONS = (0.65, 0.15, 0.20)


@dataclass
class ConversionReport:
    """What a conversion wrote and skipped."""

    images: int = 0
    boxes: int = 0
    skipped: Counter = field(default_factory=Counter)

    def line(self) -> str:
        """One-line summary."""
        skipped = ", ".join(f"{n} {reason}" for reason, n in sorted(self.skipped.items()))
        return f"{self.images} images, {self.boxes} boxes written; skipped: {skipped or 'none'}"


def seeded_split(
    n: int, seed: int = 0, fractions: Sequence[float] = DEFAULT_FRACTIONS
) -> list[str]:
    """Assigns n items to train/val/test in the given proportions (seeded permutation).

    Args:
        n: Number of items.
        seed: Permutation seed.
        fractions: (train, val, test), summing to 1.

    Returns:
        Split name of each item, in item order.
    """
    if len(fractions) != 3 or abs(sum(fractions) - 1) > 1e-6 or min(fractions) < 0:
        raise ValueError(f"fractions must be 3 non-negative numbers summing to 1, got {fractions}")
    order = np.random.default_rng(seed).permutation(n)
    n_train = round(n * fractions[0])
    n_val = round(n * fractions[1])
    names = [""] * n
    for rank, i in enumerate(order.tolist()):
        names[i] = "train" if rank < n_train else "val" if rank < n_train + n_val else "test"
    return names


def _prepare_out(out_dir: Path) -> None:
    if out_dir.exists() and any(out_dir.iterdir()):
        raise DatasetError(f"{out_dir}: output folder exists and is not empty")
    out_dir.mkdir(parents=True, exist_ok=True)


def _write_data_yaml(out_dir: Path, names: Sequence[str], splits: Sequence[str]) -> Path:
    data: dict = {"path": "."}
    for split in ("train", "val", "test"):
        if split in splits:
            data[split] = f"images/{split}"
    data["names"] = list(names)
    path = out_dir / "data.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _yolo_rows(classes: Sequence[int], boxes: np.ndarray, w: int, h: int) -> str:
    rows = []
    for c, (x1, y1, x2, y2) in zip(classes, boxes.tolist(), strict=True):
        rows.append(
            f"{c} {(x1 + x2) / 2 / w:.6f} {(y1 + y2) / 2 / h:.6f} "
            f"{(x2 - x1) / w:.6f} {(y2 - y1) / h:.6f}\n"
        )
    return "".join(rows)


def _place_image(src: Path, dst: Path, link: bool) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    if link:
        os.symlink(src.resolve(), dst)
    else:
        shutil.copy2(src, dst)


# --------------------------------------------------------------------------- FSOCO


def _fsoco_pairs(root: Path) -> list[tuple[Path, Path]]:
    """(image, annotation) pairs of a Supervisely project: <team>/img/X and <team>/ann/X.json."""
    pairs = []
    for ann in sorted(root.glob("*/ann/*.json")):
        image = ann.parent.parent / "img" / ann.name[: -len(".json")]
        pairs.append((image, ann))
    if not pairs:
        raise DatasetError(f"{root}: no Supervisely annotations (<team>/ann/<image>.json) found")
    return pairs


def convert_fsoco(
    src: Path,
    out_dir: Path,
    remove_watermark: bool = False,
    border: int = FSOCO_WATERMARK_PX,
    seed: int = 0,
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
    link: bool = False,
) -> tuple[Path, ConversionReport]:
    """FSOCO bounding boxes (Supervisely JSON) to a split YOLO dataset.

    Classes: yellow_cone, blue_cone, orange_cone, large_orange_cone -> 0..3; other classes
    (unknown_cone) and non-rectangle objects are skipped and counted.

    Args:
        src: The FSOCO project folder (team folders with ``img/`` and ``ann/``).
        out_dir: New output folder.
        remove_watermark: Crop ``border`` pixels from every side (boxes shifted and clipped;
            boxes left with no area are dropped).
        border: Border width in pixels.
        seed: Seed of the 65:15:20 split.
        fractions: Split proportions.
        link: Symlink images instead of copying (only without watermark removal).

    Returns:
        The written ``data.yaml`` and a report.
    """
    pairs = _fsoco_pairs(src)
    _prepare_out(out_dir)
    splits = seeded_split(len(pairs), seed, fractions)
    report = ConversionReport()
    for (image, ann), split in zip(pairs, splits, strict=True):
        if not image.is_file():
            report.skipped["missing image"] += 1
            continue
        try:
            meta = json.loads(ann.read_text(encoding="utf-8"))
            w, h = int(meta["size"]["width"]), int(meta["size"]["height"])
        except (OSError, ValueError, KeyError, TypeError):
            report.skipped["unreadable annotation"] += 1
            continue
        classes, boxes = [], []
        for obj in meta.get("objects", []):
            cls = FSOCO_CLASSES.get(obj.get("classTitle"))
            if cls is None:
                report.skipped[f"class {obj.get('classTitle')}"] += 1
                continue
            if obj.get("geometryType") != "rectangle":
                report.skipped["non-rectangle object"] += 1
                continue
            (xa, ya), (xb, yb) = obj["points"]["exterior"][:2]
            classes.append(cls)
            boxes.append([min(xa, xb), min(ya, yb), max(xa, xb), max(ya, yb)])
        box_arr = np.asarray(boxes, np.float64).reshape(-1, 4)
        name = f"{ann.parent.parent.name}__{image.stem}"
        if remove_watermark:
            box_arr, classes, w, h = _crop_boxes(box_arr, classes, w, h, border, report)
            img = cv2.imread(str(image), cv2.IMREAD_COLOR)
            if img is None:
                report.skipped["unreadable image"] += 1
                continue
            dst = out_dir / "images" / split / f"{name}.jpg"
            dst.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(dst), img[border : border + h, border : border + w])
        else:
            _place_image(image, out_dir / "images" / split / f"{name}{image.suffix}", link)
        box_arr[:, [0, 2]] = box_arr[:, [0, 2]].clip(0, w)
        box_arr[:, [1, 3]] = box_arr[:, [1, 3]].clip(0, h)
        label = out_dir / "labels" / split / f"{name}.txt"
        label.parent.mkdir(parents=True, exist_ok=True)
        label.write_text(_yolo_rows(classes, box_arr, w, h))
        report.images += 1
        report.boxes += len(classes)
    return _write_data_yaml(out_dir, CONE_CLASSES, sorted(set(splits))), report


def _crop_boxes(
    boxes: np.ndarray, classes: list[int], w: int, h: int, border: int, report: ConversionReport
) -> tuple[np.ndarray, list[int], int, int]:
    new_w, new_h = w - 2 * border, h - 2 * border
    if new_w <= 0 or new_h <= 0:
        raise DatasetError(f"image of {w}x{h} px is smaller than twice the border ({border} px)")
    shifted = boxes - border
    shifted[:, [0, 2]] = shifted[:, [0, 2]].clip(0, new_w)
    shifted[:, [1, 3]] = shifted[:, [1, 3]].clip(0, new_h)
    keep = (shifted[:, 2] - shifted[:, 0] > 0) & (shifted[:, 3] - shifted[:, 1] > 0)
    report.skipped["box inside the watermark border"] += int((~keep).sum())
    return shifted[keep], [c for c, k in zip(classes, keep, strict=True) if k], new_w, new_h


# --------------------------------------------------------------------------- COCO


def convert_coco(
    annotations: Path,
    images_dir: Path,
    out_dir: Path,
    split: str = "train",
    link: bool = False,
    names: Sequence[str] | None = None,
) -> tuple[Path, ConversionReport]:
    """One COCO JSON file (one split) to YOLO labels in ``out_dir/{images,labels}/<split>``.

    Categories are mapped to 0..n-1 in increasing category id. Running it once per split with
    the same ``out_dir`` builds a full dataset; ``data.yaml`` lists every split present.

    Args:
        annotations: COCO instances JSON.
        images_dir: Folder the ``file_name`` entries are relative to.
        out_dir: Output folder (may already hold other splits, not this one).
        split: Split name to write.
        link: Symlink images instead of copying.
        names: Expected class names (to check consistency across splits); default from JSON.

    Returns:
        The written ``data.yaml`` and a report.
    """
    try:
        coco = json.loads(annotations.read_text(encoding="utf-8"))
        categories = sorted(coco["categories"], key=lambda c: c["id"])
        images = coco["images"]
        anns = coco.get("annotations", [])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DatasetError(f"{annotations}: not a COCO instances file ({exc})") from exc
    cat_index = {c["id"]: i for i, c in enumerate(categories)}
    cat_names = [str(c["name"]) for c in categories]
    if names is not None and list(names) != cat_names:
        raise DatasetError(f"{annotations}: categories {cat_names} differ from {list(names)}")
    if (out_dir / "images" / split).exists():
        raise DatasetError(f"{out_dir / 'images' / split}: split already written")
    existing = out_dir / "data.yaml"
    if existing.is_file():
        previous = yaml.safe_load(existing.read_text()).get("names")
        if previous != cat_names:
            raise DatasetError(f"{existing}: names {previous} differ from {annotations}")
    out_dir.mkdir(parents=True, exist_ok=True)
    by_image: dict[int, list[dict]] = {}
    for ann in anns:
        by_image.setdefault(ann["image_id"], []).append(ann)
    report = ConversionReport()
    for info in images:
        src = images_dir / info["file_name"]
        if not src.is_file():
            report.skipped["missing image"] += 1
            continue
        w, h = int(info["width"]), int(info["height"])
        classes, boxes = [], []
        for ann in by_image.get(info["id"], []):
            if ann.get("iscrowd", 0):
                report.skipped["crowd annotation"] += 1
                continue
            x, y, bw, bh = ann["bbox"]
            if bw <= 0 or bh <= 0:
                report.skipped["empty box"] += 1
                continue
            classes.append(cat_index[ann["category_id"]])
            boxes.append([max(0, x), max(0, y), min(w, x + bw), min(h, y + bh)])
        stem = Path(info["file_name"]).with_suffix("")
        _place_image(src, out_dir / "images" / split / f"{stem}{src.suffix}", link)
        label = out_dir / "labels" / split / f"{stem}.txt"
        label.parent.mkdir(parents=True, exist_ok=True)
        label.write_text(_yolo_rows(classes, np.asarray(boxes).reshape(-1, 4), w, h))
        report.images += 1
        report.boxes += len(classes)
    present = [s for s in ("train", "val", "test") if (out_dir / "images" / s).is_dir()]
    return _write_data_yaml(out_dir, cat_names, present), report


# --------------------------------------------------------------------------- split lists


def split_image_lists(
    images: Path,
    out_dir: Path,
    names: Sequence[str],
    seed: int = 0,
    fractions: Sequence[float] = DEFAULT_FRACTIONS,
) -> Path:
    """Seeded train/val/test image lists for an unsplit YOLO dataset, written to ``out_dir``.

    The dataset stays untouched: ``out_dir`` receives ``train.txt``, ``val.txt``, ``test.txt``
    (absolute image paths, so labels are still found next to the images) and a ``data.yaml``.

    Args:
        images: Folder of images (searched recursively).
        out_dir: Where the lists go (must not be inside ``images``).
        names: Class names.
        seed: Split seed.
        fractions: (train, val, test) proportions.

    Returns:
        The written ``data.yaml``.
    """
    images = images.resolve()
    out_dir = out_dir.resolve()
    if out_dir == images or images in out_dir.parents:
        raise DatasetError(f"{out_dir}: must not be inside the dataset folder {images}")
    if not images.is_dir():
        raise DatasetError(f"{images}: not a folder")
    files, _ = list_images([images])
    if not files:
        raise DatasetError(f"{images}: no images ({', '.join(IMAGE_SUFFIXES)}) found")
    assignment = seeded_split(len(files), seed, fractions)
    out_dir.mkdir(parents=True, exist_ok=True)
    data: dict = {"path": str(out_dir)}
    for split in ("train", "val", "test"):
        chosen = [str(f) for f, s in zip(files, assignment, strict=True) if s == split]
        if chosen:
            (out_dir / f"{split}.txt").write_text("\n".join(chosen) + "\n")
            data[split] = f"{split}.txt"
    data["names"] = list(names)
    (out_dir / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return out_dir / "data.yaml"
