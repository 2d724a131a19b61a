import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from yoloz.data import DatasetError
from yoloz.data.formats import yolo
from yoloz.data.formats.yolo import label_path_for, load_data_config, scan_split


def scan(data_yaml: Path, split: str = "train", **kwargs):
    return scan_split(load_data_config(data_yaml), split, progress=False, **kwargs)


def test_valid_dataset_and_backgrounds(tmp_path, good_label, make_dataset):
    data = make_dataset(
        tmp_path,
        {"train/a": good_label, "train/b": "", "train/c": None, "val/d": good_label},
    )
    index = scan(data)
    s = index.summary
    assert (s.images, s.boxes, s.backgrounds, s.corrupt) == (3, 2, 2, 0)
    assert [p.name for p in index.image_files] == ["a.jpg", "b.jpg", "c.jpg"]
    assert index.shapes.tolist() == [[48, 64]] * 3
    np.testing.assert_allclose(index.labels[0], np.loadtxt(good_label.splitlines(), ndmin=2))
    assert "3 images, 2 boxes, 2 backgrounds" in s.line()


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("0 0.5 0.5 0.2\n", "expected 5 columns"),
        ("0 0.5 0.5 0.2 0.3 0.1\n", "expected 5 columns"),
        ("0 0.5 abc 0.2 0.3\n", "non-numeric value 'abc'"),
        ("0 0.5 0.5 0.2 nan\n", "non-finite"),
        ("0 1.2 0.5 0.2 0.3\n", "outside [0, 1]"),
        ("0 0.95 0.5 0.2 0.3\n", "outside [0, 1]"),
        ("0 0.5 0.5 0.0 0.3\n", "non-positive width or height"),
        ("0 0.5 0.5 0.2 -0.1\n", "non-positive width or height"),
        ("1.5 0.5 0.5 0.2 0.3\n", "not a non-negative integer"),
        ("-1 0.5 0.5 0.2 0.3\n", "not a non-negative integer"),
    ],
)
def test_each_label_defect_skips_the_image_with_a_warning(
    tmp_path, caplog, text, problem, good_label, make_dataset
):
    data = make_dataset(tmp_path, {"train/good": good_label, "train/bad": good_label + text})
    with caplog.at_level(logging.WARNING):
        index = scan(data)
    assert index.summary.corrupt == 1 and index.summary.images == 1
    bad_label = tmp_path / "labels" / "train" / "bad.txt"
    messages = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any(str(bad_label) in m and problem in m and "line 3" in m for m in messages), messages


def test_small_overshoot_is_tolerated_and_clipped(tmp_path, make_dataset):
    data = make_dataset(tmp_path, {"train/a": "0 0.9 0.5 0.2004 0.3\n"})
    index = scan(data)
    assert index.summary.corrupt == 0
    assert index.labels[0][0, 1] <= 1.0


def test_duplicate_rows_are_dropped_and_counted(tmp_path, caplog, good_label, make_dataset):
    data = make_dataset(tmp_path, {"train/a": good_label + "0 0.5 0.5 0.2 0.3\n" + good_label})
    with caplog.at_level(logging.WARNING):
        index = scan(data)
    assert index.summary.duplicates_removed == 3
    assert len(index.labels[0]) == 2
    assert any("3 duplicate rows removed" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("defect", ["unreadable", "empty", "truncated"])
def test_image_defects(tmp_path, caplog, defect, good_label, make_dataset, write_image):
    data = make_dataset(tmp_path, {"train/good": good_label, "train/bad": good_label})
    bad = tmp_path / "images" / "train" / "bad.jpg"
    if defect == "unreadable":
        bad.write_bytes(b"this is not an image at all" * 10)
    elif defect == "empty":
        bad.write_bytes(b"")
    else:
        write_image(bad, 200, 200)
        bad.write_bytes(bad.read_bytes()[:-300])
    with caplog.at_level(logging.WARNING):
        index = scan(data)
    assert index.summary.corrupt == 1 and index.summary.images == 1
    expected = {"unreadable": "unreadable image", "empty": "empty image", "truncated": "truncated"}
    assert any(
        str(bad) in r.getMessage() and expected[defect] in r.getMessage() for r in caplog.records
    )


def test_truncated_png_is_rejected(tmp_path, good_label, make_dataset, write_image):
    data = make_dataset(tmp_path, {"train/good": good_label})
    png = tmp_path / "images" / "train" / "p.png"
    write_image(png, 100, 100)
    png.write_bytes(png.read_bytes()[:-40])
    (tmp_path / "labels" / "train" / "p.txt").write_text(good_label)
    index = scan(data)
    assert index.summary.corrupt == 1
    assert [p.name for p in index.image_files] == ["good.jpg"]


def test_mixed_defects_summary(tmp_path, caplog, good_label, make_dataset):
    data = make_dataset(
        tmp_path,
        {
            "train/ok1": good_label,
            "train/ok2": good_label + good_label,  # 2 duplicates
            "train/bg1": None,
            "train/bg2": "\n\n",
            "train/cols": "0 0.5 0.5\n",
            "train/nan": "0 x 0.5 0.1 0.1\n",
            "train/range": "2 0.5 1.5 0.1 0.1\n",
            "train/size": "2 0.5 0.5 0.1 0\n",
        },
    )
    (tmp_path / "images" / "train" / "broken.png").write_bytes(b"\x89PNG garbage")
    with caplog.at_level(logging.WARNING):
        s = scan(data).summary
    assert (s.images, s.boxes, s.backgrounds, s.duplicates_removed, s.corrupt) == (4, 4, 2, 2, 5)
    assert len(s.warnings) == 6


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("no_yaml", "data.yaml not found"),
        ("missing_split", "val path does not exist"),
        ("no_images", "no images found for split 'train'"),
        ("no_labels", "no labels at all in split 'train'"),
        ("bad_class", "class id 7 >= number of names (4)"),
        ("no_names", "'names' must be"),
        ("nc_mismatch", "nc=3 but names lists 4"),
    ],
)
def test_hard_errors(tmp_path, setup, message, good_label, make_dataset):
    data = tmp_path / "data.yaml"
    if setup != "no_yaml":
        data = make_dataset(tmp_path, {"train/a": good_label, "val/b": good_label})
    if setup == "missing_split":
        raw = yaml.safe_load(data.read_text())
        raw["val"] = "images/nowhere"
        data.write_text(yaml.safe_dump(raw))
    if setup == "no_images":
        for p in (tmp_path / "images" / "train").iterdir():
            p.unlink()
    if setup == "no_labels":
        (tmp_path / "labels" / "train" / "a.txt").unlink()
    if setup == "bad_class":
        (tmp_path / "labels" / "train" / "a.txt").write_text(good_label + "7 0.5 0.5 0.1 0.1\n")
    if setup in ("no_names", "nc_mismatch"):
        raw = yaml.safe_load(data.read_text())
        if setup == "no_names":
            del raw["names"]
        else:
            raw["nc"] = 3
        data.write_text(yaml.safe_dump(raw))
    with pytest.raises(DatasetError, match=message.replace("(", r"\(").replace(")", r"\)")) as e:
        scan(data)
    assert isinstance(e.value, ValueError)
    assert str(tmp_path) in str(e.value)
    if setup == "bad_class":
        assert "a.txt:3" in str(e.value)


def test_dataset_folder_is_never_written(tmp_path, good_label, make_dataset, tree_digest):
    root = tmp_path / "ds"
    data = make_dataset(
        root,
        {
            "train/a": good_label + good_label,
            "train/b": "0 0.5 x 1 1\n",
            "val/c": good_label,
            "val/d": None,
        },
    )
    (root / "images" / "train" / "broken.jpg").write_bytes(b"")
    before = tree_digest(root)
    for _ in range(2):  # the second pass reads the scan cache
        scan(data, "train")
        scan(data, "val")
    from yoloz.data.datamodule import YoloDataModule

    dm = YoloDataModule(
        str(data), img_size=64, batch_size=2, num_workers=0, progress=False, stride=32
    )
    dm.setup("fit")
    next(iter(dm.train_dataloader()))
    next(iter(dm.val_dataloader()))
    assert tree_digest(root) == before


def test_scan_cache_is_used_and_invalidated(tmp_path, monkeypatch, good_label, make_dataset):
    data = make_dataset(tmp_path, {"train/a": good_label, "train/b": good_label})
    first = scan(data)
    calls = []
    real = yolo._scan_files
    monkeypatch.setattr(yolo, "_scan_files", lambda *a, **k: calls.append(1) or real(*a, **k))
    again = scan(data)
    assert calls == [] and again.summary.boxes == first.summary.boxes
    np.testing.assert_array_equal(again.labels[1], first.labels[1])
    label = tmp_path / "labels" / "train" / "b.txt"
    label.write_text(good_label + "3 0.5 0.5 0.3 0.3\n")
    changed = scan(data)
    assert calls == [1] and changed.summary.boxes == 5
    assert not any(p.suffix == ".npz" for p in tmp_path.rglob("*"))


def test_names_map_list_files_and_label_paths(tmp_path, good_label, make_dataset):
    root = tmp_path / "ds"
    make_dataset(root, {"train/a": good_label, "train/b": good_label})
    (root / "train.txt").write_text(
        "images/train/a.jpg\n./images/train/b.jpg\nimages/train/a.jpg\n"
    )
    data = root / "custom.yaml"
    data.write_text(yaml.safe_dump({"train": "train.txt", "names": {1: "b", 0: "a"}}))
    config = load_data_config(data)
    assert config.names == ["a", "b"] and config.root == root
    index = scan_split(config, "train", progress=False)
    assert index.summary.images == 2 and index.summary.duplicate_images == 1
    assert label_path_for(root / "images" / "train" / "a.jpg") == root / "labels/train/a.txt"
    assert label_path_for(tmp_path / "flat" / "x.png") == tmp_path / "flat" / "x.txt"


def test_exif_rotation_swaps_the_shape(tmp_path, good_label, make_dataset):
    from PIL import Image

    data = make_dataset(tmp_path, {"train/a": good_label})
    img = Image.fromarray(np.zeros((40, 90, 3), np.uint8))
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "images" / "train" / "a.jpg"
    img.save(path, exif=exif)
    index = scan(data)
    assert index.shapes.tolist() == [[90, 40]]
    assert cv2.imread(str(path)).shape[:2] == (90, 40)


def test_polygon_rows_become_boxes_and_are_counted(tmp_path, caplog, good_label, make_dataset):
    # A triangle and a quadrilateral (Roboflow's segmentation export), next to a box row.
    polygons = "2 0.1 0.2 0.3 0.2 0.2 0.6\n3 0.5 0.5 0.9 0.4 0.8 0.9 0.6 0.7\n"
    data = make_dataset(tmp_path, {"train/a": good_label + polygons, "train/b": good_label})
    with caplog.at_level(logging.INFO):
        index = scan(data)
    assert (index.summary.corrupt, index.summary.polygons, index.summary.boxes) == (0, 2, 6)
    np.testing.assert_allclose(
        index.labels[0][-2:],
        [[2, 0.2, 0.4, 0.2, 0.4], [3, 0.7, 0.65, 0.4, 0.5]],
        atol=1e-6,
    )
    assert "2 polygons turned into boxes" in index.summary.line()
    assert any("2 polygons turned into boxes" in r.getMessage() for r in caplog.records)
    # An odd coordinate count is still a defect.
    assert (
        "expected 5 columns"
        in yolo.parse_label_file(_label(tmp_path, "0 0.1 0.2 0.3 0.4 0.5 0.6 0.7\n"), 4).problem
    )


def _label(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "one.txt"
    path.write_text(text)
    return path


def test_detect_save_txt_rows_read_back_as_labels(tmp_path):
    import torch

    from yoloz.tasks.detect import yolo_label_lines

    det = torch.tensor([[10.0, 20.0, 30.0, 60.0, 0.9, 2.0]])
    label = _label(tmp_path, "\n".join(yolo_label_lines(det, (100, 200), conf=False)) + "\n")
    parsed = yolo.parse_label_file(label, 4)
    assert parsed.problem is None
    np.testing.assert_allclose(parsed.labels, [[2, 0.1, 0.4, 0.1, 0.4]], atol=1e-6)


def test_relative_path_under_the_current_directory_as_in_yolov5(
    tmp_path, monkeypatch, caplog, good_label, make_dataset
):
    make_dataset(tmp_path / "datasets" / "cones", {"train/a": good_label})
    config_dir = tmp_path / "yolov5" / "data"
    config_dir.mkdir(parents=True)
    data = yaml.safe_load((tmp_path / "datasets" / "cones" / "data.yaml").read_text())
    data["path"] = "../datasets/cones"  # YOLOv5 resolves it against its repository folder
    (config_dir / "cones.yaml").write_text(yaml.safe_dump(data))
    monkeypatch.chdir(tmp_path / "yolov5")
    with caplog.at_level(logging.WARNING):
        config = load_data_config(config_dir / "cones.yaml")
    assert config.root == (tmp_path / "datasets" / "cones").resolve()
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "current directory" in warnings[0]
    # Beside the yaml wins when both exist, silently.
    make_dataset((config_dir / "../datasets/cones").resolve(), {"train/b": good_label})
    caplog.clear()
    config = load_data_config(config_dir / "cones.yaml")
    assert config.root == (config_dir / "../datasets/cones").resolve()
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]
