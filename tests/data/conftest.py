"""Data-test fixtures: tiny YOLO datasets written into temporary folders."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from yoloz.classes import CONE_CLASSES

GOOD_LABEL = "0 0.5 0.5 0.2 0.3\n1 0.25 0.25 0.1 0.1\n"


def _write_image(path: Path, h: int = 48, w: int = 64, seed: int = 0) -> Path:
    """Writes a seeded noise image of ``h`` x ``w`` (parents created)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    cv2.imwrite(str(path), img)
    return path


def _make_dataset(
    root: Path,
    labels: dict[str, str | None],
    splits: tuple[str, ...] = ("train", "val"),
    names: list[str] | dict[int, str] | None = None,
) -> Path:
    """Writes images (all valid jpgs) and label texts; None means no label file.

    Keys look like "train/a"; the split folder decides where the image goes. The classes are
    the cones' unless ``names`` says otherwise.
    """
    for key, text in labels.items():
        split, stem = key.split("/")
        _write_image(root / "images" / split / f"{stem}.jpg", seed=hash(key) % 1000)
        if text is not None:
            label = root / "labels" / split / f"{stem}.txt"
            label.parent.mkdir(parents=True, exist_ok=True)
            label.write_text(text)
    data = {"path": ".", "names": names if names is not None else list(CONE_CLASSES)}
    for split in splits:
        (root / "images" / split).mkdir(parents=True, exist_ok=True)
        data[split] = f"images/{split}"
    (root / "data.yaml").write_text(yaml.safe_dump(data))
    return root / "data.yaml"


def _tree_digest(root: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file (and '<dir>' for folders) under root."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "<dir>" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture()
def good_label() -> str:
    """A valid label file: two boxes of classes 0 and 1."""
    return GOOD_LABEL


@pytest.fixture()
def write_image() -> Callable[..., Path]:
    """``write_image(path, h=48, w=64, seed=0)``: a seeded noise image."""
    return _write_image


@pytest.fixture()
def make_dataset() -> Callable[..., Path]:
    """``make_dataset(root, {"train/a": label text or None}, splits, names)``: its data.yaml."""
    return _make_dataset


@pytest.fixture()
def tree_digest() -> Callable[[Path], dict[str, str]]:
    """``tree_digest(root)``: relative path -> sha256 of every file under ``root``."""
    return _tree_digest
