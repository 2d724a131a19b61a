import dataclasses
import json
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf
from torch import nn

from yoloz.classes import CONE_CLASSES
from yoloz.cli.common import normalise_overrides
from yoloz.config import register_resolvers
from yoloz.errors import ConfigError, report_errors
from yoloz.inference import Predictor
from yoloz.settings import NMSSettings, SliceOptions, slice_options
from yoloz.slicing import describe, merge_detections, predict_sliced, tile_windows

CONE_NAMES = list(CONE_CLASSES)


class BlobDetector(nn.Module):
    """Stands in for a detector: one box per bright blob at least ``min_side`` input px wide.

    The box is the blob's bounding box in input pixels, class 0, objectness growing with the
    blob's area (so scores are distinct), as a decoded ``[B, N, 5 + 2]`` output.
    """

    size_divisibility = 32
    num_classes = 2

    def __init__(self, min_side: int = 6) -> None:
        super().__init__()
        self.min_side = min_side

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        rows = []
        for img in x:
            mask = (img[0] > 0.6).cpu().numpy().astype(np.uint8)
            _, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
            found = [
                [x0 + w / 2, y0 + h / 2, w, h, min(0.5 + area / 1e4, 0.99), 1.0, 0.0]
                for x0, y0, w, h, area in stats[1:].tolist()
                if min(w, h) >= self.min_side
            ]
            rows.append(found)
        out = torch.zeros(len(rows), max(1, max(len(r) for r in rows)), 7)
        for i, found in enumerate(rows):
            if found:
                out[i, : len(found)] = torch.tensor(found)
        return out


def blank(height: int = 768, width: int = 1280) -> np.ndarray:
    return np.zeros((height, width, 3), np.uint8)


def square(img: np.ndarray, x: int, y: int, side: int) -> np.ndarray:
    img[y : y + side, x : x + side] = 255
    return img


# --------------------------------------------------------------------------- windows


@pytest.mark.parametrize(
    ("height", "width", "size", "overlap"),
    [(768, 1280, 640, 0.2), (768, 1280, 320, 0.25), (1080, 1920, 512, 0.0), (100, 900, 256, 0.5)],
)
def test_windows_cover_the_image_inside_it_with_the_overlap(height, width, size, overlap):
    windows = tile_windows(height, width, size, overlap)
    covered = np.zeros((height, width), bool)
    for x1, y1, x2, y2 in windows:
        assert 0 <= x1 < x2 <= width and 0 <= y1 < y2 <= height
        assert (x2 - x1, y2 - y1) == (min(size, width), min(size, height))
        covered[y1:y2, x1:x2] = True
    assert covered.all()
    for axis in (0, 1):  # neighbours along each axis share at least overlap * size pixels
        starts = sorted({w[axis] for w in windows})
        tile = windows[0][axis + 2] - windows[0][axis]
        for a, b in zip(starts, starts[1:], strict=False):
            assert a + tile - b >= overlap * size
        assert starts[0] == 0 and starts[-1] + tile == (width, height)[axis]  # edge tiles


def test_edge_tiles_are_shifted_inside_and_small_images_are_one_tile():
    assert tile_windows(768, 1280, 640, 0.2) == [
        (0, 0, 640, 640),
        (512, 0, 1152, 640),
        (640, 0, 1280, 640),
        (0, 128, 640, 768),
        (512, 128, 1152, 768),
        (640, 128, 1280, 768),
    ]
    assert tile_windows(300, 200, 640) == [(0, 0, 200, 300)]
    assert tile_windows(300, 1000, 640, 0.0) == [(0, 0, 640, 300), (360, 0, 1000, 300)]
    assert tile_windows(640, 640, 640) == [(0, 0, 640, 640)]


# --------------------------------------------------------------------------- detection


def test_a_tiny_object_is_found_only_in_the_tiles():
    img = square(blank(), 900, 500, 12)  # 3 px in the whole image at 320 px: below min_side
    plain = Predictor(BlobDetector(), class_names=["a", "b"], img_size=320)
    assert len(plain(img)) == 0
    sliced = Predictor(
        BlobDetector(), class_names=["a", "b"], img_size=320, slice={"size": 320, "overlap": 0.2}
    )
    det = sliced(img)
    assert len(det) == 1 and det.names == ["a"] and det.orig_shape == (768, 1280)
    assert det.boxes[0].tolist() == pytest.approx([900, 500, 912, 512], abs=1.0)


def test_merging_removes_the_duplicates_of_overlapping_tiles():
    # In the overlap of the first two tiles (x 256..320) and large enough for the whole image.
    img = square(blank(), 270, 100, 40)
    options = SliceOptions(size=320, overlap=0.2)
    predictor = Predictor(BlobDetector(), class_names=["a", "b"], img_size=320, slice=options)
    windows = tile_windows(768, 1280, 320, 0.2)
    holding = [w for w in windows if w[0] <= 270 < 310 <= w[2] and w[1] <= 100 < 140 <= w[3]]
    assert len(holding) >= 2  # the object is whole in several tiles
    crops = [img[y1:y2, x1:x2] for x1, y1, x2, y2 in holding] + [img]
    candidates = sum(len(d) for d in predictor.predict_unsliced(crops, bgr=True))
    assert candidates == len(holding) + 1
    det = predictor(img)
    assert len(det) == 1
    assert det.boxes[0].tolist() == pytest.approx([270, 100, 310, 140], abs=1.5)
    # Two objects far apart stay two; a class-agnostic merge keeps them too.
    square(img, 1000, 600, 40)
    assert len(predictor(img)) == 2
    agnostic = SliceOptions(size=320, overlap=0.2, agnostic=True)
    assert len(predict_sliced(predictor, img[:, :, ::-1].copy(), agnostic)) == 2


def test_boxes_cut_by_a_tile_edge_are_dropped_when_the_whole_image_runs():
    # x 310..350 crosses the right edge (320) of the first tile and lies whole in the second
    # (256..576); the first tile's cut box (310..320) overlaps the whole box by IoU 0.25.
    img = square(blank(), 310, 100, 40)
    kwargs = {"class_names": ["a", "b"], "img_size": 320}
    options = {"size": 320, "overlap": 0.2}
    det = Predictor(BlobDetector(), slice=options, **kwargs)(img)
    assert len(det) == 1
    assert det.boxes[0].tolist() == pytest.approx([310, 100, 350, 140], abs=1.5)
    kept = Predictor(BlobDetector(), slice={**options, "drop_cut": False}, **kwargs)(img)
    assert len(kept) == 2 and [310, 100, 320, 140] in kept.boxes.round().tolist()
    # Tiles only: the cut box stays (it may be all there is of a large object).
    tiles = Predictor(BlobDetector(), slice={**options, "full": False}, **kwargs)(img)
    assert len(tiles) == 2
    # Boxes on the image's own edges are not cut.
    edge = square(blank(), 0, 0, 40)
    assert len(Predictor(BlobDetector(), slice=options, **kwargs)(edge)) == 1


def test_merge_detections_is_class_aware_and_capped():
    boxes = torch.tensor([[0.0, 0, 10, 10], [1, 1, 10, 10], [0, 0, 10, 10], [50, 50, 60, 60]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    labels = torch.tensor([0, 0, 1, 0])
    merge = NMSSettings(0.0, 0.5, 100, False)
    assert merge_detections(boxes, scores, labels, merge).tolist() == [0, 2, 3]
    agnostic = dataclasses.replace(merge, agnostic=True)
    assert merge_detections(boxes, scores, labels, agnostic).tolist() == [0, 3]
    two = dataclasses.replace(merge, max_det=2)
    assert merge_detections(boxes, scores, labels, two).tolist() == [0, 2]
    nine = dataclasses.replace(merge, max_det=9)
    empty = merge_detections(torch.zeros(0, 4), torch.zeros(0), torch.zeros(0).long(), nine)
    assert empty.shape == (0,)


@pytest.fixture(scope="module")
def random_detector() -> nn.Module:
    import yoloz

    torch.manual_seed(0)
    return yoloz.build_model("yolov5_n", num_classes=4).eval()


def test_the_whole_image_alone_equals_the_unsliced_predictor_exactly(random_detector):
    img = (np.random.default_rng(0).random((192, 320, 3)) * 255).astype(np.uint8)
    kwargs = {"class_names": CONE_NAMES, "img_size": 128, "conf_thres": 0.001}
    plain = Predictor(random_detector, **kwargs)(img)
    assert len(plain) > 10
    for options in ({"size": 320}, {"size": 1000, "full": False}, {"enabled": False}, False):
        det = Predictor(random_detector, slice=options, **kwargs)(img)
        assert torch.equal(det.boxes, plain.boxes) and torch.equal(det.scores, plain.scores)
        assert torch.equal(det.labels, plain.labels) and det.names == plain.names


def test_sliced_batches_and_paths(random_detector, tmp_path):
    img = (np.random.default_rng(1).random((192, 320, 3)) * 255).astype(np.uint8)
    path = tmp_path / "a.png"
    cv2.imwrite(str(path), img[:, :, ::-1])
    predictor = Predictor(
        random_detector,
        class_names=CONE_NAMES,
        img_size=64,
        conf_thres=0.001,
        max_det=50,
        slice={"size": 128, "overlap": 0.25},
    )
    one = predictor(img)
    assert 0 < len(one) <= 50
    assert (one.scores[:-1] >= one.scores[1:]).all()
    assert (one.boxes[:, 2] <= 320).all() and (one.boxes[:, 3] <= 192).all()
    from_path, from_list = predictor(path), predictor([img, img])
    assert from_path.path == str(path) and len(from_list) == 2
    for det in (from_path, *from_list):
        assert torch.equal(det.boxes, one.boxes) and torch.equal(det.scores, one.scores)


# --------------------------------------------------------------------------- options


def test_slice_options_from_values():
    assert slice_options(None) is None and slice_options(False) is None
    assert slice_options(True) == SliceOptions()
    assert slice_options({"size": 320}) == SliceOptions(size=320)
    node = OmegaConf.create({"enabled": True, "size": 320, "overlap": 0.1, "merge_iou": None})
    assert slice_options(node) == SliceOptions(size=320, overlap=0.1)
    assert slice_options(OmegaConf.create({"enabled": False, "size": 320})) is None
    assert SliceOptions(size=320).to_dict()["size"] == 320
    assert "320 px tiles" in describe(SliceOptions(size=320)) and describe(None) == "no slicing"
    assert normalise_overrides(["slice=true", "slice.size=320", "slice=False"]) == [
        "slice.enabled=true",
        "slice.size=320",
        "slice.enabled=false",
    ]


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ({"size": 0}, "slice.size must be at least 1 pixel"),
        ({"size": 320.5}, "slice.size must be a whole number of pixels"),
        ({"overlap": 1.0}, r"slice.overlap must lie in \[0, 1\)"),
        ({"overlap": -0.1}, r"slice.overlap must lie in \[0, 1\)"),
        ({"merge_iou": 2}, r"slice.merge_iou must lie in \[0, 1\]"),
        ({"full": "yes"}, "slice.full must be true or false"),
        ({"drop_cut": 1}, "slice.drop_cut must be true or false"),
        ({"sise": 320}, "unknown key slice.sise; did you mean slice.size"),
        ({"enabled": "maybe"}, "slice.enabled must be true or false"),
        ("yes", "slice must be true, false or a mapping"),
    ],
)
def test_bad_options_are_one_line_config_errors(value, message):
    with pytest.raises(ConfigError, match=message) as info:
        slice_options(value)
    assert "\n" not in str(info.value)


# --------------------------------------------------------------------------- commands


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, untrained_checkpoint) -> dict[str, Path]:
    """A fresh yolov5_n checkpoint (4 cone classes, 64 px) and 12 synthetic 320x192 images."""
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    root = tmp_path_factory.mktemp("slicing")
    untrained_checkpoint(root, img_size=64)
    data = generate_dataset(
        root / "cones", SyntheticConfig(num_images=12, width=320, height=192, seed=3), 1, False
    )
    return {"ckpt": root / "tiny.ckpt", "data": data, "images": data.parent / "images" / "test"}


@pytest.mark.slow
def test_yoloz_detect_slices(tiny_run, tmp_path):
    out = tmp_path / "out"
    done = subprocess.run(
        [
            "yoloz-detect",
            f"ckpt={tiny_run['ckpt']}",
            f"source={tiny_run['images']}",
            "conf_thres=0.001",
            "slice=true",
            "slice.size=128",
            "slice.overlap=0.25",
            f"out_dir={out}",
            f"hydra.run.dir={tmp_path / 'hydra'}",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "sliced: 128 px tiles, overlap 0.25, plus the whole image" in done.stdout
    document = json.loads((out / "detections.json").read_text())
    assert document["slice"] == SliceOptions(size=128, overlap=0.25).to_dict()
    assert sum(len(r["detections"]) for r in document["images"]) > 0

    bad = subprocess.run(
        ["yoloz-detect", f"ckpt={tiny_run['ckpt']}", f"source={tiny_run['images']}"]
        + ["slice=true", "slice.overlap=1.5", f"hydra.run.dir={tmp_path / 'bad'}"],
        capture_output=True,
        text=True,
        check=False,
    )
    errors = [line for line in bad.stderr.splitlines() if line.startswith("error")]
    assert bad.returncode == 2 and "Traceback" not in bad.stderr, bad.stderr
    assert len(errors) == 1 and "slice.overlap must lie in [0, 1)" in errors[0]


def test_command_config_nodes_compose():
    register_resolvers()
    overrides = normalise_overrides(["slice=true", "slice.size=320"])
    for name in ("detect", "test"):
        with initialize_config_module("yoloz.conf", version_base=None):
            cfg = compose(config_name=name, overrides=overrides)
        assert slice_options(cfg.slice) == SliceOptions(size=320)
        with initialize_config_module("yoloz.conf", version_base=None):
            assert slice_options(compose(config_name=name).slice) is None


def make_test_cfg(**values):
    register_resolvers()
    overrides = [f"{k}={v}" for k, v in values.items()]
    with initialize_config_module("yoloz.conf", version_base=None):
        return compose(config_name="test", overrides=overrides)


FAST = {"latency.num_images": 2, "latency.warmup": 1, "workers": 0, "plots": False}


def test_yoloz_test_sliced_has_the_keys_of_the_plain_test(tiny_run, tmp_path):
    from yoloz.tasks.test import evaluate

    common = {"ckpt": tiny_run["ckpt"], "data": "yolo", "data.path": tiny_run["data"], **FAST}
    plain = evaluate(make_test_cfg(**common, **{"paths.output_dir": tmp_path / "plain"}))
    out = tmp_path / "sliced"
    done = subprocess.run(
        [
            "yoloz-test",
            f"ckpt={tiny_run['ckpt']}",
            f"data={tiny_run['data']}",
            "slice=true",
            "slice.size=128",
            f"hydra.run.dir={out}",
            *(f"{k}={v}" for k, v in FAST.items()),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "yoloz-test: sliced: 128 px tiles" in done.stdout and "Latency (sliced" in done.stdout
    assert "Test results" in done.stdout
    on_disk = json.loads((out / "results.json").read_text())
    losses = {"loss", "box_loss", "obj_loss", "cls_loss"}  # the plain test's, of the batches
    assert set(on_disk["metrics"]) == set(plain["metrics"]) - losses
    assert on_disk["slice"]["size"] == 128 and plain.get("slice") is None
    assert on_disk["latency"]["passes_per_image"] == 7  # 6 tiles of 320x192 and the image
    assert on_disk["latency_ms"] > 0 and on_disk["num_images"] == plain["num_images"]
    assert on_disk["model"] == plain["model"] and on_disk["img_size"] == plain["img_size"]
    assert (out / "predictions.json").is_file() and (out / "metrics.csv").is_file()


def test_yoloz_test_sliced_runs_an_export(tiny_run, tmp_path):
    pytest.importorskip("onnxruntime")
    from yoloz.export import export
    from yoloz.tasks.sliced_test import evaluate_sliced as evaluate

    exported = export(ckpt=tiny_run["ckpt"], format="onnx", out=tmp_path / "onnx", check=False)
    common = {"data": "yolo", "data.path": tiny_run["data"], **FAST, "slice.enabled": True}
    common["slice.size"] = 128
    out = {"paths.output_dir": tmp_path / "e"}
    eager = evaluate(make_test_cfg(ckpt=tiny_run["ckpt"], **common, **out))
    runtime = evaluate(
        make_test_cfg(
            backend="onnxruntime",
            model_file=exported.model_file,
            **common,
            **{"paths.output_dir": tmp_path / "r"},
        )
    )
    assert runtime["latency"]["backend"] == "onnxruntime"
    assert runtime["latency"]["passes_per_image"] == 7
    for key in ("map50", "map50_small", "map"):
        assert runtime["metrics"][key] == pytest.approx(eager["metrics"][key], abs=1e-4)


def test_yoloz_test_sliced_errors_are_one_line(tiny_run, tmp_path, capsys):
    from yoloz.tasks.sliced_test import evaluate_sliced as evaluate

    cfg = make_test_cfg(
        ckpt=tiny_run["ckpt"],
        **{"slice.enabled": True, "slice.size": -3, "paths.output_dir": tmp_path / "o"},
    )
    with pytest.raises(SystemExit) as exit_info:
        report_errors(evaluate)(cfg)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error")]
    assert exit_info.value.code == 2 and len(lines) == 1 and "Traceback" not in err
    assert "slice.size must be at least 1 pixel" in lines[0]


def test_the_sliced_test_times_the_configs_latency_protocol_sliced():

    from yoloz.callbacks import LatencyCallback, TestBatchPlot
    from yoloz.settings import EVAL
    from yoloz.tasks.sliced_test import SlicedLatencyCallback, sliced_latency

    options = slice_options({"enabled": True, "size": 128})
    nms = dataclasses.replace(EVAL, max_det=9)
    plain = LatencyCallback(num_images=7, warmup=2, when="start", channels_last=True, nms=nms)
    sliced = sliced_latency(plain, options)
    assert type(sliced) is SlicedLatencyCallback and sliced.options == options
    assert (sliced.num_images, sliced.warmup, sliced.when) == (7, 2, "start")
    assert sliced.settings == plain.settings and sliced.nms is nms
    assert sliced_latency(sliced, options) is sliced
    mosaics = TestBatchPlot("unused")
    assert sliced_latency(mosaics, options) is mosaics
