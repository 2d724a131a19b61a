import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch import nn

import yoloz
from yoloz.classes import CONE_CLASSES
from yoloz.data.augment import letterbox
from yoloz.detections import Detections
from yoloz.errors import ConfigError
from yoloz.inference import Predictor
from yoloz.models import model_config, size_divisibility
from yoloz.module import YoloZModule
from yoloz.ops import (
    boxes_to_original,
    non_max_suppression,
)
from yoloz.settings import DETECT
from yoloz.sources import SourceError
from yoloz.tasks.detect import yolo_label_lines

CONE_NAMES = list(CONE_CLASSES)
IMG_SIZE = 64


def tiny_module(confident: bool = False) -> YoloZModule:
    """A fresh yolov5_n with 4 cone classes at 64 px (as tests/test_module.py's)."""
    torch.manual_seed(0)
    module = YoloZModule(
        model=model_config("yolov5_n"),
        num_classes=4,
        class_names=CONE_NAMES,
        hyp={"lr0": 0.01, "lrf": 0.01},
        img_size=IMG_SIZE,
    )
    if confident:  # scores up, so the detection thresholds keep boxes of an untrained model
        with torch.no_grad():
            for conv in module.eval_model.head.m:
                conv.bias.view(module.eval_model.head.num_anchors, -1)[:, 4:] += 4.0
    return module.eval()


def scene(height: int, width: int, seed: int = 0) -> np.ndarray:
    """uint8 [h, w, 3] BGR: noise with a few filled rectangles."""
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 255, (height, width, 3), dtype=np.uint8)
    for _ in range(6):
        x, y = int(rng.integers(0, width - 10)), int(rng.integers(0, height - 10))
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.rectangle(img, (x, y), (x + 8, y + 12), colour, -1)
    return img


def same(a: Detections, b: Detections) -> bool:
    return (
        torch.equal(a.boxes, b.boxes)
        and torch.equal(a.scores, b.scores)
        and torch.equal(a.labels, b.labels)
        and a.names == b.names
        and a.orig_shape == b.orig_shape
    )


@pytest.fixture(scope="module")
def module() -> YoloZModule:
    return tiny_module()


@pytest.fixture(scope="module")
def png(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("inference") / "street.png"  # lossless: same pixels for all
    cv2.imwrite(str(path), scene(100, 250))
    return path


def test_path_array_pil_and_batch_agree(module, png):
    from PIL import Image

    predictor = Predictor(module, conf_thres=0.001)
    bgr = cv2.imread(str(png))
    rgb = np.ascontiguousarray(bgr[:, :, ::-1])
    by_path = predictor(str(png))
    assert isinstance(by_path, Detections) and len(by_path) > 0
    assert by_path.path == str(png) and by_path.orig_shape == (100, 250)
    with Image.open(png) as pil:
        others = [predictor(png), predictor(rgb), predictor(pil), predictor.predict(bgr, bgr=True)]
        batch = predictor([png, rgb, pil])
    for det in others:
        assert same(det, by_path)
    assert isinstance(batch, list) and len(batch) == 3
    for det in batch:
        assert same(det, by_path)
    stacked = predictor(np.stack([rgb, rgb]))  # a [B, h, w, 3] array is a batch too
    assert len(stacked) == 2 and all(same(d, by_path) for d in stacked)
    assert [d.path for d in batch] == [str(png), None, None]
    grey = predictor(rgb[:, :, 0])
    assert grey.orig_shape == (100, 250)


def test_equals_the_detect_path_by_hand(module, png):
    """Letterbox, eval model, detection NMS and letterbox inverse, as yoloz-detect did."""
    predictor = Predictor(module, conf_thres=0.001)
    assert predictor.img_size == IMG_SIZE and predictor.class_names == CONE_NAMES
    bgr = cv2.imread(str(png))
    padded, ratio, pad = letterbox(bgr, IMG_SIZE, auto=True, stride=32)
    x = torch.from_numpy(np.ascontiguousarray(padded[:, :, ::-1].transpose(2, 0, 1)))[None]
    with torch.inference_mode():
        pred = module.eval_model.eval()(x.float() / 255.0)
    (det,) = non_max_suppression(pred, dataclasses.replace(DETECT, conf_thres=0.001))
    det[:, :4] = boxes_to_original(det[:, :4], ratio, pad, bgr.shape[:2])
    out = predictor(bgr, bgr=True)
    assert len(det) > 0
    assert torch.equal(out.to_tensor(), det)
    assert out.names == [CONE_NAMES[int(c)] for c in det[:, 5]]


class FixedBox(nn.Module):
    """A 'detector' that sees one object at a fixed place of its input (cx, cy, w, h px)."""

    strides = [8, 16, 32]
    num_classes = 2

    def __init__(self, box: tuple[float, float, float, float]) -> None:
        super().__init__()
        self.box = torch.tensor(box)
        self.calls: list[tuple[int, ...]] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls.append(tuple(x.shape))
        row = torch.cat([self.box, torch.tensor([0.9, 0.1, 0.8])])
        return row.expand(x.shape[0], 1, 7).clone()


def test_boxes_come_back_in_original_pixels_of_a_non_square_image():
    model = FixedBox((32.0, 16.0, 16.0, 8.0))  # xyxy (24, 12, 40, 20) in input pixels
    predictor = Predictor(model, class_names=["a", "b"], img_size=IMG_SIZE)
    img = np.zeros((100, 250, 3), np.uint8)  # h 100, w 250: letterboxed to 64 x 32 (26 + pad)
    det = predictor(img)
    assert model.calls == [(1, 3, 32, 64)]
    gain_w, gain_h, left, top = 64 / 250, 26 / 100, 0, 3
    x1, y1, x2, y2 = 24, 12, 40, 20
    expected = [(x1 - left) / gain_w, (y1 - top) / gain_h]
    expected += [(x2 - left) / gain_w, (y2 - top) / gain_h]
    assert det.boxes.tolist() == [pytest.approx(expected, abs=1e-4)]
    assert det.scores.tolist() == [pytest.approx(0.72)]
    assert det.labels.tolist() == [1] and det.names == ["b"] and det.orig_shape == (100, 250)
    assert det.to_dict() == {
        "path": None,
        "width": 250,
        "height": 100,
        "detections": [
            {
                "class_id": 1,
                "class_name": "b",
                "confidence": 0.72,
                "box_xyxy": [round(v, 2) for v in expected],
            }
        ],
    }
    cx = (expected[0] + expected[2]) / 2 / 250
    assert yolo_label_lines(det, det.orig_shape)[0].startswith(f"1 {cx:.6f} ")
    assert predictor.predict(img).to_tensor().shape == (1, 6)


def test_batches_group_images_by_shape_and_keep_the_order():
    model = FixedBox((32.0, 16.0, 16.0, 8.0))
    predictor = Predictor(model, class_names=["a", "b"], img_size=IMG_SIZE, batch_size=2)
    wide, tall = np.zeros((100, 250, 3), np.uint8), np.zeros((250, 100, 3), np.uint8)
    out = predictor([wide, tall, wide, wide])
    assert [d.orig_shape for d in out] == [(100, 250), (250, 100), (100, 250), (100, 250)]
    assert sorted(model.calls) == [(1, 3, 32, 64), (1, 3, 64, 32), (2, 3, 32, 64)]
    assert same(out[0], out[2]) and same(out[0], out[3])
    assert predictor([]) == []


def test_letterbox_multiple_is_the_models_size_divisibility(module):
    assert Predictor(module).stride == module.eval_model.size_divisibility == 32
    # A runtime that does not say gets the multiple of the default model config.
    stand_in = Predictor(FixedBox((0.0, 0.0, 1.0, 1.0)), class_names=["a", "b"])
    assert stand_in.stride == size_divisibility()


def test_thresholds_default_to_detection_settings(module):
    predictor = Predictor(module)
    assert predictor.nms == DETECT
    assert yoloz.Predictor is Predictor


def test_bad_inputs(module, tmp_path):
    predictor = Predictor(module)
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"not an image")
    with pytest.raises(SourceError, match="broken.jpg: cannot be read as an image"):
        predictor(broken)
    with pytest.raises(ValueError, match="uint8"):
        predictor(np.zeros((8, 8, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[h, w, 3\]"):
        predictor(np.zeros((8, 8, 4), np.uint8))
    with pytest.raises(ConfigError, match="multiple of 32"):
        Predictor(module, img_size=50)
    with pytest.raises(ConfigError, match="conf_thres"):
        Predictor(module, conf_thres=2.0)


def test_from_checkpoint(tmp_path, png):
    import lightning as L

    module = tiny_module()
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    trainer.strategy.connect(module)
    ckpt = tmp_path / "tiny.ckpt"
    trainer.save_checkpoint(ckpt)
    predictor = Predictor.from_checkpoint(ckpt, device="cpu", conf_thres=0.001)
    assert predictor.class_names == CONE_NAMES and predictor.img_size == IMG_SIZE
    assert predictor.model_name == "yolov5_n" and predictor.checkpoint == ckpt
    assert predictor.device == torch.device("cpu") and not predictor.half
    fused = predictor(png)
    assert same(fused, Predictor(str(ckpt), device="cpu", conf_thres=0.001)(png))
    unfused = Predictor(module, conf_thres=0.001)(png)  # fusing BatchNorm only rounds
    assert len(fused) == len(unfused) > 0
    assert torch.allclose(fused.boxes, unfused.boxes, atol=1e-2)
    assert torch.equal(fused.labels, unfused.labels)


def test_trainer_predict_equals_the_predictor(tmp_path):
    import lightning as L

    from yoloz.data.datamodule import YoloDataModule

    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(3):
        cv2.imwrite(str(folder / f"{i}.png"), scene(100, 250, seed=i))
    module = tiny_module(confident=True)
    datamodule = YoloDataModule(
        img_size=IMG_SIZE,
        stride=module.eval_model.size_divisibility,
        batch_size=2,
        num_workers=0,
        predict_source=folder,
        pin_memory=False,
        progress=False,
    )
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    batches = trainer.predict(module, datamodule=datamodule)
    assert [len(b) for b in batches] == [2, 1]
    predicted = [det for batch in batches for det in batch]
    expected = Predictor(module)(sorted(folder.glob("*.png")))
    assert [d.path for d in predicted] == [d.path for d in expected]
    for got, want in zip(predicted, expected, strict=True):
        assert isinstance(got, Detections) and len(got) > 0
        assert got.orig_shape == (100, 250) and got.names == want.names
        assert torch.equal(got.labels, want.labels)
        assert torch.allclose(got.boxes, want.boxes, atol=1e-4)
        assert torch.allclose(got.scores, want.scores, atol=1e-5)
        assert got.boxes[:, 2].max() <= 250 and got.boxes[:, 3].max() <= 100


def test_label_rows_without_confidence_and_unsupported_sources():
    det = torch.tensor([[10.0, 20.0, 30.0, 60.0, 0.9, 2.0]])
    assert yolo_label_lines(det, (100, 200), conf=False) == [
        "2 0.100000 0.400000 0.100000 0.400000"
    ]
    from yoloz.sources import list_sources

    for source in ("0", "1", "http://host/video.mp4", "RTSP://cam/1"):
        with pytest.raises(SourceError, match="not supported"):
            list_sources(source)
