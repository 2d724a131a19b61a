import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

TOOLS = Path(__file__).resolve().parents[2] / "tools"
RED = (0, 0, 255)


def det(*rows):
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, 6)


def gt(*rows):
    return torch.tensor(rows, dtype=torch.float32).reshape(-1, 5)


def test_match_objects_is_class_aware_and_one_to_one(compare_detections):
    truth = gt([0, 10, 10, 20, 30], [1, 50, 50, 60, 70], [0, 11, 10, 21, 30])
    found = compare_detections.match_objects(
        truth,
        det(
            [10, 10, 20, 30, 0.9, 0],  # exact match of object 0 (and IoU 0.9 with object 2)
            [50, 50, 60, 70, 0.8, 0],  # right place, wrong class: no match for object 1
            [10, 10, 20, 30, 0.3, 0],  # a duplicate: object 0 is taken, so object 2 matches
        ),
    )
    assert found.tolist() == [True, False, True]
    assert compare_detections.match_objects(truth, det()).tolist() == [False] * 3
    loose = det([10, 10, 20, 22, 0.9, 0])  # IoU 0.6 with object 0
    assert compare_detections.match_objects(truth[:1], loose, 0.5).tolist() == [True]
    assert compare_detections.match_objects(truth[:1], loose, 0.7).tolist() == [False]


def test_compose_marks_misses(compare_detections):
    img = np.full((120, 200, 3), 128, np.uint8)
    truth = gt([0, 20, 20, 30, 40], [1, 100, 20, 110, 40], [0, 150, 60, 160, 80])
    det_a = det([20, 20, 30, 40, 0.9, 0])  # A finds object 0 only
    det_b = det([20, 20, 30, 40, 0.9, 0], [100, 20, 110, 40, 0.8, 1])  # B finds 0 and 1
    canvas, counts = compare_detections.compose_comparison(
        img, truth, det_a, det_b, ["yellow", "blue"], ("A", "B")
    )
    assert counts == {
        "objects": 3,
        "found_a": 1,
        "found_b": 2,
        "missed_both": 1,
        "missed_a_found_b": 1,
        "missed_b_found_a": 0,
    }
    title = canvas.shape[0] - img.shape[0]
    gap = (canvas.shape[1] - 3 * img.shape[1]) // 2
    assert title > 0 and canvas.shape[1] == 3 * img.shape[1] + 2 * gap
    panels = [
        canvas[title:, i * (img.shape[1] + gap) : i * (img.shape[1] + gap) + 200] for i in range(3)
    ]

    def red_near(panel, x, y, radius=20):
        window = panel[max(0, y - radius) : y + radius, max(0, x - radius) : x + radius]
        return bool(np.all(window == RED, axis=-1).any())

    # Ground truth panel: no red at all.
    assert not np.all(panels[0] == RED, axis=-1).any()
    # Missed by both (object 2): red in both model panels.
    assert red_near(panels[1], 155, 70) and red_near(panels[2], 155, 70)
    # Missed by A, found by B (object 1): a red circle in A's panel only.
    assert red_near(panels[1], 105, 30, 25)
    assert not red_near(panels[2], 105, 30, 25)


def test_read_ground_truth_the_yolo_way(compare_detections, tmp_path):
    from yoloz.sources import SourceError

    image = tmp_path / "set" / "images" / "a.jpg"
    image.parent.mkdir(parents=True)
    labels = tmp_path / "set" / "labels" / "a.txt"
    labels.parent.mkdir(parents=True)
    labels.write_text("1 0.5 0.25 0.1 0.5\n")
    truth = compare_detections.read_ground_truth(image, (100, 200), 2)
    assert truth.tolist() == [[1.0, 90.0, 0.0, 110.0, 50.0]]
    assert (
        len(compare_detections.read_ground_truth(tmp_path / "set/images/b.jpg", (10, 10), 2)) == 0
    )
    labels.write_text("5 0.5 0.5 0.1 0.1\n")
    with pytest.raises(SourceError, match="class 5 but the models have 2"):
        compare_detections.read_ground_truth(image, (100, 200), 2)
    labels.write_text("1 0.5 0.5\n")
    with pytest.raises(SourceError, match="expected 5 columns"):
        compare_detections.read_ground_truth(image, (100, 200), 2)


@pytest.fixture(scope="module")
def two_checkpoints(tmp_path_factory):
    import lightning as L

    from yoloz.models import model_config
    from yoloz.module import YoloZModule

    root = tmp_path_factory.mktemp("compare_ckpts")
    paths = []
    for seed, preset in ((0, "yolov5_n"), (1, "yoloz_n")):
        torch.manual_seed(seed)
        module = YoloZModule(
            model=model_config(preset),
            num_classes=4,
            class_names=["yellow", "blue", "orange", "large_orange"],
            hyp={"lr0": 0.01, "lrf": 0.01},
            img_size=64,
        )
        trainer = L.Trainer(
            accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
        )
        trainer.strategy.connect(module)
        trainer.save_checkpoint(root / f"{preset}.ckpt")
        paths.append(root / f"{preset}.ckpt")
    return paths


def test_command_line(two_checkpoints, tmp_path):
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    data = generate_dataset(
        tmp_path / "d", SyntheticConfig(num_images=6, width=160, height=96), 1, False
    )
    images = sorted((data.parent / "images").rglob("*.jpg"))[:2]
    out = tmp_path / "cmp"
    a, b = two_checkpoints
    done = subprocess.run(
        [sys.executable, str(TOOLS / "compare_detections.py"), str(a), str(b), *map(str, images)]
        + ["--out", str(out), "--conf", "0.001"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "total" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["a"]["name"] == "yolov5_n" and summary["b"]["name"] == "yoloz_n"
    objects = sum(
        len((data.parent / "labels" / p.parent.name / f"{p.stem}.txt").read_text().split("\n")) - 1
        for p in images
    )
    assert summary["total"]["objects"] == objects
    for image in images:
        canvas = cv2.imread(str(out / f"{image.stem}.jpg"))
        assert canvas is not None and canvas.shape[1] > 3 * 160


def test_errors_are_one_line(two_checkpoints, tmp_path, capsys, compare_detections):
    a, _ = two_checkpoints
    image = tmp_path / "x.jpg"
    cv2.imwrite(str(image), np.zeros((32, 32, 3), np.uint8))
    with pytest.raises(SystemExit) as info:
        compare_detections.main([str(a), str(tmp_path / "nope.ckpt"), str(image)])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "nope.ckpt: checkpoint file not found" in err
    assert len(err.strip().splitlines()) == 1
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"garbage")
    with pytest.raises(SystemExit) as info:
        compare_detections.main([str(a), str(a), str(broken), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert info.value.code == 2 and "broken.png: cannot be read as an image" in err


def test_tools_never_import_the_commands():
    import ast

    for path in sorted(TOOLS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            else:
                continue
            assert not any(n == "yoloz.cli" or n.startswith("yoloz.cli.") for n in names), path
