import json
import os
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module

from yoloz.classes import CONE_CLASSES, normalise_class_name
from yoloz.cli.common import report_errors
from yoloz.sources import SourceError, list_sources
from yoloz.tasks.detect import detect, yolo_label_lines
from yoloz.viz import CONE_COLORS, class_colors, palette_color, to_bgr

CONE_NAMES = list(CONE_CLASSES)


def build_tiny_images(root: Path) -> Path:
    """A 12-image synthetic cone dataset at 320x192 (YOLO layout); returns its folder."""
    folder = root / "cones"
    if (folder / "data.yaml").exists():
        return folder
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    generate_dataset(
        folder, SyntheticConfig(num_images=12, width=320, height=192, seed=3), 1, False
    )
    return folder


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory, untrained_checkpoint) -> Path:
    return untrained_checkpoint(tmp_path_factory.getbasetemp() / "tiny_ckpt")


@pytest.fixture(scope="session")
def cone_images(tmp_path_factory) -> Path:
    return build_tiny_images(tmp_path_factory.getbasetemp() / "tiny_data") / "images" / "test"


def detect_cfg(**values):
    overrides = [f"{k}={v}" for k, v in values.items()]
    with initialize_config_module("yoloz.conf", version_base=None):
        return compose(config_name="detect", overrides=overrides)


def test_cone_colours_and_palette():
    assert class_colors(CONE_NAMES) == [CONE_COLORS[n] for n in CONE_NAMES]
    fsoco = ["yellow_cone", "Blue Cone", "orange-cone", "large_orange_cone"]
    assert class_colors(fsoco) == class_colors(CONE_NAMES)
    assert normalise_class_name("Big Orange") == "large_orange"
    (blue,) = class_colors(["blue"])  # RGB: blue is the last channel, BGR's first
    assert blue[2] == max(blue) and to_bgr(blue)[0] == max(blue)
    others = class_colors(["car", "person", "yellow"])  # not all cones: palette for all
    assert others == [palette_color(i) for i in range(3)]
    palette = {palette_color(i) for i in range(20)}
    assert len(palette) == 20


def test_list_sources(tmp_path):
    img = np.zeros((8, 8, 3), np.uint8)
    for name in ("b.jpg", "a.jpg", "a.png"):
        cv2.imwrite(str(tmp_path / name), img)
    (tmp_path / "notes.txt").write_text("x")
    items = list_sources(tmp_path)
    assert [i.path.name for i in items] == ["a.jpg", "a.png", "b.jpg"]
    assert [i.stem for i in items] == ["a", "a_png", "b"]
    assert [i.path.name for i in list_sources(tmp_path / "*.png")] == ["a.png"]
    with pytest.raises(SourceError, match="unsupported file type .txt"):
        list_sources(tmp_path / "notes.txt")
    with pytest.raises(SourceError, match="no such file or folder"):
        list_sources(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(SourceError, match="no images or videos found"):
        list_sources(empty)


def test_yolo_label_lines_are_normalised():
    det = torch.tensor([[10.0, 20.0, 30.0, 60.0, 0.9, 2.0]])
    assert yolo_label_lines(det, (100, 200)) == ["2 0.100000 0.400000 0.100000 0.400000 0.90000"]


def test_detect_writes_images_labels_and_json(tiny_ckpt, cone_images, tmp_path):
    out = tmp_path / "out"
    cfg = detect_cfg(
        ckpt=tiny_ckpt, source=cone_images, out_dir=out, conf_thres=0.001, save_conf=True
    )
    summary = detect(cfg)
    inputs = sorted(cone_images.glob("*.jpg"))
    assert summary.images == len(inputs) == 2 and summary.boxes > 0
    document = json.loads((out / "detections.json").read_text())
    assert document["class_names"] == CONE_NAMES
    assert document["conf_thres"] == 0.001 and document["model"] == "yolov5_n"
    assert [Path(r["path"]).name for r in document["images"]] == [p.name for p in inputs]
    assert [r["file"] for r in document["images"]] == [p.name for p in inputs]
    for path, record in zip(inputs, document["images"], strict=True):
        original = cv2.imread(str(path))
        annotated = cv2.imread(str(out / path.name))
        assert annotated.shape == original.shape
        assert not np.array_equal(annotated, original)  # boxes were drawn
        rows = [
            line.split()
            for line in (out / "labels" / f"{path.stem}.txt").read_text().split("\n")
            if line
        ]
        assert len(rows) == len(record["detections"]) > 0
        values = np.array(rows, dtype=np.float64)
        assert values.shape[1] == 6
        assert np.all((values[:, 1:] >= 0) & (values[:, 1:] <= 1))
        assert set(values[:, 0].astype(int)) <= {0, 1, 2, 3}
        first = record["detections"][0]
        x1, y1, x2, y2 = first["box_xyxy"]
        assert 0 <= x1 <= x2 <= record["width"] and 0 <= y1 <= y2 <= record["height"]
        assert first["class_name"] == CONE_NAMES[first["class_id"]]
        assert first["confidence"] == pytest.approx(values[0, 5], abs=1e-5)
        assert values[0, 1] == pytest.approx((x1 + x2) / 2 / record["width"], abs=1e-4)


def test_detect_video(tiny_ckpt, cone_images, tmp_path):
    video = tmp_path / "lap.mp4"
    frames = [cv2.imread(str(p)) for p in sorted(cone_images.glob("*.jpg"))] * 2
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 5, (w, h))
    for frame in frames:
        writer.write(frame)
    writer.release()
    out = tmp_path / "out"
    summary = detect(detect_cfg(ckpt=tiny_ckpt, source=video, out_dir=out, conf_thres=0.001))
    assert summary.frames == 4 and summary.images == 0
    capture = cv2.VideoCapture(str(out / "lap.mp4"))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 4
    capture.release()
    assert sorted(p.name for p in (out / "labels").iterdir()) == [f"lap_{i}.txt" for i in range(4)]
    records = json.loads((out / "detections.json").read_text())["images"]
    assert [r["frame"] for r in records] == [0, 1, 2, 3]


def _run_reported(cfg, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exit_info:
        report_errors(detect)(cfg)
    err = capsys.readouterr().err
    return exit_info.value.code, err


def _error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.startswith("error")]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


class _Evil:
    """Pickles to a call of os.system: loading it with weights_only=False would run it."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_bad_checkpoints_are_one_line_errors(tmp_path, cone_images, capsys):
    image = next(cone_images.glob("*.jpg"))
    state_dict = tmp_path / "plain.pt"
    torch.save({"weight": torch.zeros(3)}, state_dict)
    random_file = tmp_path / "random.ckpt"
    random_file.write_bytes(np.random.default_rng(0).bytes(2048))
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": {}, "hyper_parameters": _Evil(marker)}, evil)
    cases = {
        tmp_path / "missing.ckpt": "not found",
        state_dict: "not a Lightning checkpoint",
        random_file: "not a readable checkpoint",
        evil: "refused to load",
    }
    for ckpt, message in cases.items():
        code, err = _run_reported(
            detect_cfg(ckpt=ckpt, source=image, out_dir=tmp_path / "o"), capsys
        )
        line = _error_line(err)
        assert code == 2, err
        assert str(ckpt) in line and message in line, line
    assert not marker.exists()


def test_bad_sources_and_config_are_one_line_errors(tiny_ckpt, tmp_path, capsys):
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 not really a jpeg")
    out = tmp_path / "o"
    code, err = _run_reported(detect_cfg(ckpt=tiny_ckpt, source=broken, out_dir=out), capsys)
    assert code == 2 and "broken.jpg" in _error_line(err)
    code, err = _run_reported(
        detect_cfg(ckpt=tiny_ckpt, source=tmp_path / "nope", out_dir=out), capsys
    )
    assert code == 2 and "no such file or folder" in _error_line(err)
    code, err = _run_reported(detect_cfg(source=broken, out_dir=out), capsys)
    assert code == 2 and "ckpt is required" in _error_line(err)
    code, err = _run_reported(
        detect_cfg(ckpt=tiny_ckpt, source=broken, out_dir=out, conf_thres=1.5), capsys
    )
    assert code == 2 and "conf_thres must lie in [0, 1]" in _error_line(err)


def test_command_line(tiny_ckpt, cone_images, tmp_path):
    run_dir = tmp_path / "run"
    image = sorted(cone_images.glob("*.jpg"))[0]
    done = subprocess.run(
        ["yoloz-detect", f"ckpt={tiny_ckpt}", f"source={image}", f"hydra.run.dir={run_dir}"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "1 images" in done.stdout
    assert "detect: 100%" in done.stderr  # the progress bar
    for name in (image.name, f"labels/{image.stem}.txt", "detections.json"):
        assert (run_dir / name).is_file(), name
    done = subprocess.run(
        ["yoloz-detect", f"ckpt={tmp_path / 'missing.ckpt'}", f"source={image}"],
        capture_output=True,
        text=True,
        check=False,
        cwd=tmp_path,
    )
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "Traceback" not in done.stderr


def test_yolov5_options(tiny_ckpt, cone_images, tmp_path):
    from yoloz.data.formats.yolo import parse_label_file

    inputs = sorted(cone_images.glob("*.jpg"))
    common = {"ckpt": tiny_ckpt, "source": cone_images, "conf_thres": 0.001}
    plain = detect(detect_cfg(**common, out_dir=tmp_path / "plain"))
    # save_txt without save_conf: 5 columns, read back by our own label scanner.
    for path in inputs:
        label = tmp_path / "plain" / "labels" / f"{path.stem}.txt"
        parsed = parse_label_file(label, len(CONE_NAMES))
        assert parsed.problem is None and len(parsed.labels) > 0
        assert {len(line.split()) for line in label.read_text().splitlines()} == {5}
    records = json.loads((tmp_path / "plain" / "detections.json").read_text())["images"]
    keep = sorted({d["class_id"] for r in records for d in r["detections"]})[:1] + [3]
    out = tmp_path / "opts"
    cfg = detect_cfg(
        **common, out_dir=out, classes=keep, save_crop=True, hide_labels=True, line_width=1
    )
    summary = detect(cfg)
    document = json.loads((out / "detections.json").read_text())
    found = {d["class_id"] for r in document["images"] for d in r["detections"]}
    assert found and found <= set(keep) and 0 < summary.boxes <= plain.boxes
    assert document["classes"] == keep
    crops = sorted((out / "crops").rglob("*.jpg"))
    assert crops and {p.parent.name for p in crops} <= {CONE_NAMES[c] for c in keep}
    assert len(crops) == summary.boxes
    # hide_labels and line_width change the drawing.
    assert not np.array_equal(
        cv2.imread(str(out / inputs[0].name)), cv2.imread(str(tmp_path / "plain" / inputs[0].name))
    )


def test_webcam_urls_and_bad_classes_are_one_line_errors(tiny_ckpt, cone_images, tmp_path, capsys):
    out = tmp_path / "o"
    for source in ("0", "https://example.com/a.jpg", "rtsp://camera/stream"):
        code, err = _run_reported(detect_cfg(ckpt=tiny_ckpt, source=source, out_dir=out), capsys)
        assert code == 2 and "not supported" in _error_line(err), err
    code, err = _run_reported(
        detect_cfg(ckpt=tiny_ckpt, source=cone_images, out_dir=out, classes=[7]), capsys
    )
    assert code == 2 and "classes=[7] not in the model's 4 classes" in _error_line(err)
    code, err = _run_reported(
        detect_cfg(ckpt=tiny_ckpt, source=cone_images, out_dir=out, classes="[a]"), capsys
    )
    assert code == 2 and "classes must be class indices" in _error_line(err)
