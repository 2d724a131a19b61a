import functools
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from yoloz.data import DatasetError
from yoloz.data.formats.convert import (
    convert_coco,
    convert_fsoco,
    seeded_split,
    split_image_lists,
)
from yoloz.data.formats.yolo import load_data_config, scan_split
from yoloz.data.stats import size_bin, write_report
from yoloz.metrics.keys import SIZE_BINS

ROOT = Path(__file__).resolve().parents[2]


def read_labels(path: Path) -> np.ndarray:
    return np.loadtxt(path, ndmin=2)


@pytest.fixture()
def fsoco_project(write_image):
    """``fsoco_project(root, n=6)``: a small FSOCO-like project (Supervisely JSON)."""
    return functools.partial(_fsoco_project, write_image)


def _fsoco_project(write_image, root: Path, n: int = 6) -> Path:
    for i in range(n):
        team = root / f"team{i % 2}"
        write_image(team / "img" / f"f{i}.png", h=400, w=600, seed=i)
        objects = [
            {
                "classTitle": "blue_cone",
                "geometryType": "rectangle",
                "points": {"exterior": [[200, 150], [220, 180]], "interior": []},
            },
            {
                "classTitle": "large_orange_cone",
                "geometryType": "rectangle",
                "points": {"exterior": [[330, 300], [300, 250]], "interior": []},
            },
            {
                "classTitle": "unknown_cone",
                "geometryType": "rectangle",
                "points": {"exterior": [[10, 10], [20, 20]], "interior": []},
            },
            {
                "classTitle": "yellow_cone",
                "geometryType": "rectangle",
                "points": {"exterior": [[5, 5], [100, 100]], "interior": []},
            },  # in the border
        ]
        ann = {"size": {"height": 400, "width": 600}, "objects": objects}
        (team / "ann").mkdir(parents=True, exist_ok=True)
        (team / "ann" / f"f{i}.png.json").write_text(json.dumps(ann))
    return root


def test_convert_fsoco(tmp_path, fsoco_project, tree_digest):
    src = fsoco_project(tmp_path / "fsoco")
    before = tree_digest(src)
    data, report = convert_fsoco(src, tmp_path / "out")
    assert report.images == 6 and report.boxes == 18 and report.skipped["class unknown_cone"] == 6
    config = load_data_config(data)
    assert config.names == ["yellow", "blue", "orange", "large_orange"]
    assert sum(scan_split(config, s, progress=False).summary.images for s in config.splits) == 6
    label = next((tmp_path / "out" / "labels").rglob("team1__f1.txt"))
    rows = read_labels(label)
    np.testing.assert_allclose(rows[0], [1, 210 / 600, 165 / 400, 20 / 600, 30 / 400], atol=1e-6)
    assert rows[1, 0] == 3
    assert tree_digest(src) == before


def test_convert_fsoco_watermark_removal(tmp_path, fsoco_project):
    src = fsoco_project(tmp_path / "fsoco", n=2)
    data, report = convert_fsoco(src, tmp_path / "out", remove_watermark=True, border=140)
    assert report.skipped["box inside the watermark border"] == 2
    image = next((tmp_path / "out" / "images").rglob("team0__f0.jpg"))
    assert cv2.imread(str(image)).shape[:2] == (120, 320)
    rows = read_labels(next((tmp_path / "out" / "labels").rglob("team0__f0.txt")))
    # blue cone 200..220 x 150..180 -> 60..80 x 10..40 in the 320x120 crop
    np.testing.assert_allclose(rows[0], [1, 70 / 320, 25 / 120, 20 / 320, 30 / 120], atol=1e-6)
    assert len(rows) == 2
    assert load_data_config(data).num_classes == 4


@pytest.fixture()
def coco_file(write_image):
    """``coco_file(tmp_path, split)``: a COCO annotation file and its image folder."""
    return functools.partial(_coco_file, write_image)


def _coco_file(write_image, tmp_path: Path, split: str) -> tuple[Path, Path]:
    images = tmp_path / f"coco_{split}"
    write_image(images / "a.jpg", 100, 200)
    write_image(images / "b.jpg", 50, 50)
    coco = {
        "images": [
            {"id": 1, "file_name": "a.jpg", "width": 200, "height": 100},
            {"id": 2, "file_name": "b.jpg", "width": 50, "height": 50},
            {"id": 3, "file_name": "missing.jpg", "width": 50, "height": 50},
        ],
        "annotations": [
            {"id": 1, "image_id": 1, "category_id": 7, "bbox": [10, 20, 30, 40], "iscrowd": 0},
            {"id": 2, "image_id": 1, "category_id": 3, "bbox": [0, 0, 200, 100], "iscrowd": 0},
            {"id": 3, "image_id": 1, "category_id": 3, "bbox": [0, 0, 5, 5], "iscrowd": 1},
        ],
        "categories": [{"id": 7, "name": "cone"}, {"id": 3, "name": "car"}],
    }
    path = tmp_path / f"instances_{split}.json"
    path.write_text(json.dumps(coco))
    return path, images


def test_convert_coco_two_splits(tmp_path, coco_file):
    out = tmp_path / "ds"
    for split in ("train", "val"):
        ann, images = coco_file(tmp_path, split)
        data, report = convert_coco(ann, images, out, split)
        assert report.images == 2 and report.boxes == 2
        assert report.skipped == {"missing image": 1, "crowd annotation": 1}
    config = load_data_config(data)
    assert config.names == ["car", "cone"] and set(config.splits) == {"train", "val"}
    rows = read_labels(out / "labels" / "train" / "a.txt")
    np.testing.assert_allclose(
        rows, [[1, 25 / 200, 40 / 100, 30 / 200, 40 / 100], [0, 0.5, 0.5, 1, 1]]
    )
    assert (out / "labels" / "train" / "b.txt").read_text() == ""
    with pytest.raises(DatasetError, match="split already written"):
        convert_coco(ann, images, out, "val")


def test_split_lists_leave_the_dataset_alone(tmp_path, good_label, make_dataset, tree_digest):
    root = tmp_path / "ds"
    make_dataset(root, {f"all/i{k}": good_label for k in range(20)})
    before = tree_digest(root)
    data = split_image_lists(root / "images", tmp_path / "lists", ["a", "b", "c", "d"], seed=3)
    config = load_data_config(data)
    counts = {s: scan_split(config, s, progress=False).summary.images for s in config.splits}
    assert counts == {"train": 13, "val": 3, "test": 4}
    assert scan_split(config, "train", progress=False).summary.boxes == 26
    assert tree_digest(root) == before
    with pytest.raises(DatasetError, match="must not be inside"):
        split_image_lists(root / "images", root / "images" / "lists", ["a"])


def test_seeded_split_is_reproducible():
    assert seeded_split(50, 1) == seeded_split(50, 1) != seeded_split(50, 2)
    with pytest.raises(ValueError, match="summing to 1"):
        seeded_split(5, 0, (0.5, 0.5, 0.5))


def test_stats_report_and_plots(tmp_path, good_label, make_dataset):
    root = tmp_path / "ds"
    data = make_dataset(
        root, {"train/a": "0 0.5 0.5 0.1 0.2\n1 0.5 0.5 0.8 0.9\n", "val/b": good_label}
    )
    config = load_data_config(data)
    indexes = {s: scan_split(config, s, progress=False) for s in config.splits}
    files = write_report(indexes, config.names, tmp_path / "stats")
    text = files["text"].read_text()
    assert "train: 1 images, 2 boxes" in text
    for key in ("classes", "correlogram", "sizes"):
        assert files[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert size_bin(np.array([[31.0, 32.0], [32.0, 32.0], [96.0, 96.0]])).tolist() == [0, 1, 2]
    # The bins are the metric's (yoloz.metrics.keys), stated the same way as before.
    assert text.startswith("size bins (original pixels): small < 32^2 <= medium < 96^2 <= large")
    header = next(line for line in text.splitlines() if line.lstrip().startswith("class"))
    assert header.split()[3:6] == list(SIZE_BINS)
    assert size_bin(np.array([[10.0, 10.0], [40.0, 40.0]]), edges=(8, 16, 32)).tolist() == [1, 3]


def test_tool_errors_are_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "dataset_stats.py"), str(tmp_path / "x.yaml")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"error: {tmp_path / 'x.yaml'}: data.yaml not found"
    ]


def test_make_synthetic_cones_tool(tmp_path):
    out = tmp_path / "cones"
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools" / "make_synthetic_cones.py"),
            "--out",
            str(out),
            "--images",
            "8",
            "--width",
            "320",
            "--height",
            "192",
            "--seed",
            "4",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr
    raw = yaml.safe_load((out / "data.yaml").read_text())
    assert raw["names"] == ["yellow", "blue", "orange", "large_orange"]
    assert len(list((out / "images").rglob("*.jpg"))) == 8
