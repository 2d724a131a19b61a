import functools

import cv2
import numpy as np
import pytest
import torch

from yoloz.data.dataset import YoloDataset, collate, rect_batch_shapes
from yoloz.data.formats.yolo import load_data_config, scan_split
from yoloz.schema import complete_hyp

NO_COLOUR = {"hsv_h": 0.0, "hsv_s": 0.0, "hsv_v": 0.0}


@pytest.fixture()
def red_rect_dataset(make_dataset):
    """``red_rect_dataset(tmp_path, n=4)``: the scanned split of `_red_rect_dataset`."""
    return functools.partial(_red_rect_dataset, make_dataset)


def _red_rect_dataset(make_dataset, tmp_path, n=4):
    """n images of different sizes, each with one red rectangle labelled class i % 4."""
    labels = {}
    rng = np.random.default_rng(0)
    sizes = [(240, 320), (320, 240), (200, 200), (300, 400)]
    for i in range(n):
        labels[f"train/img{i}"] = ""
    data = make_dataset(tmp_path, labels)
    for i in range(n):
        h, w = sizes[i % len(sizes)]
        img = np.full((h, w, 3), 90, np.uint8)
        bw, bh = int(rng.integers(30, 60)), int(rng.integers(30, 60))
        x1, y1 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        img[y1 : y1 + bh, x1 : x1 + bw] = (0, 0, 255)
        cv2.imwrite(str(tmp_path / "images" / "train" / f"img{i}.png"), img)
        (tmp_path / "images" / "train" / f"img{i}.jpg").unlink()
        cx, cy = (x1 + bw / 2) / w, (y1 + bh / 2) / h
        (tmp_path / "labels" / "train" / f"img{i}.txt").write_text(
            f"{i % 4} {cx} {cy} {bw / w} {bh / h}\n"
        )
    return scan_split(load_data_config(data), "train", progress=False)


def red_components(image_chw: torch.Tensor) -> list[np.ndarray]:
    img = image_chw.permute(1, 2, 0).numpy()  # RGB
    mask = ((img[:, :, 0] > 150) & (img[:, :, 1] < 100) & (img[:, :, 2] < 100)).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    return [
        np.array([x, y, x + w, y + h], np.float32)
        for x, y, w, h, area in stats[1:n].tolist()
        if area >= 6
    ]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    return inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)


@pytest.mark.parametrize("mosaic", [1.0, 0.0])
def test_training_boxes_match_the_pixels(tmp_path, mosaic, red_rect_dataset):
    index = red_rect_dataset(tmp_path)
    hyp = {**NO_COLOUR, "mosaic": mosaic, "min_box_area_ratio": 0.0, "min_box_side": 3.0}
    ds = YoloDataset(index, img_size=256, augment=True, hyp=complete_hyp(hyp))
    torch.manual_seed(0)
    matched = 0
    for k in range(12):
        sample = ds[k % len(ds)]
        assert sample["image"].shape == (3, 256, 256) and sample["image"].dtype == torch.uint8
        components = red_components(sample["image"])
        boxes = sample["labels"][:, 1:5]
        for box in boxes:
            assert max((iou(box, c) for c in components), default=0) > 0.8, (box, components)
            matched += 1
        for comp in components:
            assert max((iou(comp, b) for b in boxes), default=0) > 0.8, (comp, boxes)
    assert matched >= 8
    counts = ds.filter_counts()
    assert counts.kept == matched


def test_eval_sample_meta_maps_back_to_original(tmp_path, red_rect_dataset):
    index = red_rect_dataset(tmp_path)
    ds = YoloDataset(index, img_size=256, augment=False, rect=True, batch_size=2)
    batch = collate([ds[0], ds[1]])
    images, targets = batch["images"], batch["targets"]
    _, _, H, W = images.shape
    assert H % 32 == 0 and W % 32 == 0 and targets.dtype == torch.float32
    for b, meta in enumerate(batch["meta"]):
        assert set(meta) >= {"path", "image_id", "orig_shape", "ratio", "pad", "boxes", "labels"}
        t = targets[targets[:, 0] == b]
        cx, cy, w, h = (t[:, 2] * W, t[:, 3] * H, t[:, 4] * W, t[:, 5] * H)
        x1 = (cx - w / 2 - meta["pad"][0]) / meta["ratio"][0]
        y1 = (cy - h / 2 - meta["pad"][1]) / meta["ratio"][1]
        x2 = (cx + w / 2 - meta["pad"][0]) / meta["ratio"][0]
        y2 = (cy + h / 2 - meta["pad"][1]) / meta["ratio"][1]
        back = torch.stack([x1, y1, x2, y2], 1)
        torch.testing.assert_close(back, meta["boxes"], atol=1e-3, rtol=0)
        assert meta["labels"].dtype == torch.int64
        assert torch.equal(meta["labels"], t[:, 1].long())
        # The boxes sit on the red pixels of the original image.
        original = cv2.imread(meta["path"])
        red = np.nonzero(original[:, :, 2] > 150)
        orig_box = [red[1].min(), red[0].min(), red[1].max() + 1, red[0].max() + 1]
        np.testing.assert_allclose(meta["boxes"][0].numpy(), orig_box, atol=1e-3)


def test_rect_batch_shapes():
    shapes = np.array([[384, 640], [640, 384], [480, 640], [400, 400]])
    order, batch = rect_batch_shapes(shapes, 2, 640, 32)
    # Sorted by h/w: 0.6, 0.75, 1.0, 1.67
    assert order.tolist() == [0, 2, 3, 1]
    assert batch.tolist() == [[480, 640], [480, 640], [640, 640], [640, 640]]
    _, portrait = rect_batch_shapes(shapes[[1]], 2, 640, 32)
    assert portrait.tolist() == [[640, 384]]


def test_collate_pads_and_normalises_to_the_batch_size():
    a = {
        "image": torch.zeros(3, 64, 96, dtype=torch.uint8),
        "labels": np.array([[1, 0, 0, 48, 32]], np.float32),
        "meta": {},
    }
    b = {
        "image": torch.zeros(3, 96, 64, dtype=torch.uint8),
        "labels": np.zeros((0, 5), np.float32),
        "meta": {},
    }
    batch = collate([a, b])
    assert batch["images"].shape == (2, 3, 96, 96)
    assert batch["images"][1, :, :, 64:].eq(114).all()
    torch.testing.assert_close(batch["targets"], torch.tensor([[0, 1, 0.25, 1 / 6, 0.5, 1 / 3]]))


def test_augmentation_is_a_function_of_seed_epoch_and_image(tmp_path, red_rect_dataset):
    """Not of the torch seed, the process, the call order or the worker that draws it."""
    index = red_rect_dataset(tmp_path)

    def draw(seed: int, keys: list) -> list[dict]:
        torch.manual_seed(len(keys) * 7 + seed)  # any global state: it must not matter
        ds = YoloDataset(index, img_size=128, augment=True, hyp=complete_hyp({}), seed=seed)
        return [ds[k] for k in keys]

    forward = draw(5, [(0, 0), (0, 1), (1, 0)])
    backward = draw(5, [(1, 0), (0, 1), (0, 0)])[::-1]
    for s1, s2 in zip(forward, backward, strict=True):
        assert torch.equal(s1["image"], s2["image"])
        np.testing.assert_array_equal(s1["labels"], s2["labels"])
    assert not torch.equal(forward[0]["image"], forward[2]["image"])  # epoch 1 differs
    assert not torch.equal(draw(6, [(0, 0)])[0]["image"], forward[0]["image"])  # seed differs
    ds = YoloDataset(index, img_size=128, augment=True, hyp=complete_hyp({}), seed=5)
    ds.set_epoch(1)
    assert torch.equal(ds[0]["image"], forward[2]["image"])  # an integer key uses set_epoch's


def test_mosaic_switch(tmp_path, red_rect_dataset):
    index = red_rect_dataset(tmp_path)
    ds = YoloDataset(index, img_size=128, augment=True, hyp=complete_hyp({"mosaic": 1.0}))
    assert ds[0]["meta"]["mosaic"] is True
    ds.set_mosaic(False)
    assert ds[0]["meta"]["mosaic"] is False


def test_mixup_sample_carries_boxes_of_two_mosaics(tmp_path, red_rect_dataset):
    index = red_rect_dataset(tmp_path)
    plain = YoloDataset(index, img_size=128, augment=True, hyp=complete_hyp({"mixup": 0.0}), seed=1)
    mixed = YoloDataset(index, img_size=128, augment=True, hyp=complete_hyp({"mixup": 1.0}), seed=1)
    torch.manual_seed(0)
    n_plain = sum(len(plain[i % 4]["labels"]) for i in range(8))
    torch.manual_seed(0)
    n_mixed = sum(len(mixed[i % 4]["labels"]) for i in range(8))
    assert n_mixed > n_plain
