"""The loader's speed paths: each gives the samples the plain path gives, or a bounded change."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch

import yoloz.data.dataset as dataset_module
from yoloz.data.augment import flip_horizontal, flip_vertical, perspective_matrix, source_window
from yoloz.data.cache import cache_mode
from yoloz.data.datamodule import YoloDataModule
from yoloz.data.dataset import YoloDataset, jpeg_reduction
from yoloz.data.errors import DatasetError
from yoloz.data.formats.yolo import load_data_config, scan_split
from yoloz.paths import cache_dir
from yoloz.schema import complete_hyp

SIZES = [(300, 500), (500, 300), (240, 320), (360, 640), (400, 400)]


def _smooth_image(h: int, w: int, seed: int) -> np.ndarray:
    """Gradients and a few flat rectangles: a photo-like image that JPEG keeps well."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([x / w * 200, y / h * 200, (x + y) / (w + h) * 255], 2)
    for _ in range(6):
        bw, bh = int(rng.integers(w // 10, w // 4)), int(rng.integers(h // 10, h // 4))
        x1, y1 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        img[y1 : y1 + bh, x1 : x1 + bw] = rng.integers(0, 255, 3)
    return img.astype(np.uint8)


def _jpeg_split(make_dataset, root, sizes=SIZES, n=10):
    """``n`` JPEGs of the given sizes with three boxes each; returns the scanned train split."""
    data = make_dataset(root, {f"train/img{i}": "" for i in range(n)})
    rng = np.random.default_rng(1)
    for i in range(n):
        h, w = sizes[i % len(sizes)]
        cv2.imwrite(str(root / "images" / "train" / f"img{i}.jpg"), _smooth_image(h, w, i))
        rows = []
        for k in range(3):
            cx, cy = rng.uniform(0.2, 0.8, 2)
            bw, bh = rng.uniform(0.05, 0.2, 2)
            rows.append(f"{k} {cx:.5f} {cy:.5f} {bw:.5f} {bh:.5f}")
        (root / "labels" / "train" / f"img{i}.txt").write_text("\n".join(rows) + "\n")
    return scan_split(load_data_config(data), "train", use_cache=False, progress=False)


def _samples(ds: YoloDataset, count: int = 24) -> list[dict]:
    torch.manual_seed(0)
    return [ds[k % len(ds)] for k in range(count)]


def _assert_same(a: list[dict], b: list[dict]) -> None:
    for x, y in zip(a, b, strict=True):
        assert torch.equal(x["image"], y["image"])
        np.testing.assert_array_equal(x["labels"], y["labels"])
        assert x["meta"] == y["meta"]


ZOOM = {"scale": 0.9, "degrees": 10.0, "shear": 2.0, "mixup": 0.5, "flipud": 0.5}


@pytest.mark.parametrize("hyp", [{}, ZOOM, {**ZOOM, "perspective": 0.0005}])
def test_unseen_mosaic_tiles_are_skipped_bit_identically(tmp_path, make_dataset, monkeypatch, hyp):
    index = _jpeg_split(make_dataset, tmp_path)
    fast = _samples(YoloDataset(index, 256, augment=True, hyp=complete_hyp(hyp), seed=2))
    reads = []
    original = YoloDataset.load_resized
    monkeypatch.setattr(
        YoloDataset, "load_resized", lambda self, i: reads.append(i) or original(self, i)
    )
    monkeypatch.setattr(dataset_module, "source_window", lambda *a, **k: None)
    plain_ds = YoloDataset(index, 256, augment=True, hyp=complete_hyp(hyp), seed=2)
    plain = _samples(plain_ds)
    _assert_same(fast, plain)
    assert len(reads) >= 4 * 24


def test_unseen_tiles_are_not_decoded(tmp_path, make_dataset, monkeypatch):
    index = _jpeg_split(make_dataset, tmp_path)
    reads = []
    original = YoloDataset.load_resized
    monkeypatch.setattr(
        YoloDataset, "load_resized", lambda self, i: reads.append(i) or original(self, i)
    )
    ds = YoloDataset(index, 256, augment=True, hyp=complete_hyp({"scale": 0.9}), seed=0)
    _samples(ds, 60)
    assert len(reads) < 4 * 60  # a zoomed-in warp leaves whole tiles unseen


def test_source_window_holds_every_pixel_the_warp_reads():
    rng = np.random.default_rng(0)
    for _ in range(20):
        matrix, _ = perspective_matrix((512, 512), (256, 256), rng, 10, 0.1, 0.5, 2, 0.0005)
        x1, y1, x2, y2 = source_window(matrix, (256, 256))
        img = np.zeros((512, 512), np.uint8)
        out_before = cv2.warpPerspective(img, matrix, (256, 256), borderValue=0)
        inside = np.zeros_like(img)
        xs, ys = np.meshgrid(np.arange(512), np.arange(512))
        outside = (xs < x1) | (xs >= x2) | (ys < y1) | (ys >= y2)
        inside[outside] = 255  # pixels claimed unseen: changing them must not change the output
        out_after = cv2.warpPerspective(inside, matrix, (256, 256), borderValue=0)
        np.testing.assert_array_equal(out_before, out_after)


def test_flip_views_equal_copies():
    img = np.random.default_rng(0).integers(0, 255, (7, 9, 3), dtype=np.uint8)
    labels = np.array([[1, 1, 2, 4, 5]], np.float32)
    for flip in (flip_horizontal, flip_vertical):
        a, la = flip(img, labels)
        b, lb = flip(img, labels, contiguous=False)
        assert a.flags.c_contiguous
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(la, lb)


@pytest.mark.parametrize(
    ("value", "mode"),
    [(False, None), (None, None), ("none", None), (True, "ram"), ("ram", "ram"), ("DISK", "disk")],
)
def test_cache_mode_values(value, mode):
    assert cache_mode(value) == mode


def test_cache_mode_rejects_other_values(tmp_path, make_dataset):
    with pytest.raises(DatasetError, match=r"cache_images='gpu': expected false, ram or disk"):
        cache_mode("gpu")
    index = _jpeg_split(make_dataset, tmp_path, n=2)
    with pytest.raises(DatasetError, match="cache_images"):
        YoloDataset(index, 256, augment=True, cache_images="memory")
    with pytest.raises(DatasetError, match="cache_images"):
        YoloDataModule(str(tmp_path / "data.yaml"), img_size=256, cache_images=3, stride=32)


def test_ram_and_disk_caches_give_the_same_samples(tmp_path, make_dataset, tree_digest):
    data_root = tmp_path / "data"
    index = _jpeg_split(make_dataset, data_root)
    before = tree_digest(data_root)
    plain = _samples(YoloDataset(index, 256, augment=True, seed=1))
    ram = _samples(YoloDataset(index, 256, augment=True, seed=1, cache_images="ram"))
    cache_root = tmp_path / "cache"
    disk_ds = YoloDataset(
        index, 256, augment=True, seed=1, cache_images="disk", cache_root=cache_root
    )
    disk = _samples(disk_ds)
    _assert_same(plain, ram)
    _assert_same(plain, disk)
    assert tree_digest(data_root) == before  # nothing written beside the dataset
    entries = sorted(cache_root.rglob("*.npy"))
    assert len(entries) == len(index)
    stamps = [p.stat().st_mtime_ns for p in entries]
    again = YoloDataset(
        index, 256, augment=True, seed=1, cache_images="disk", cache_root=cache_root
    )
    assert [p.stat().st_mtime_ns for p in entries] == stamps  # reused, not rewritten
    entries[0].write_bytes(b"not an array")  # a damaged entry is decoded again and rewritten
    _assert_same(plain, _samples(again))
    assert np.load(entries[0]).ndim == 3


def test_disk_cache_that_cannot_be_written_is_one_clear_error(tmp_path, make_dataset):
    index = _jpeg_split(make_dataset, tmp_path / "data", n=2)
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(DatasetError, match=r"cache_images=disk: cannot write to .*a_file"):
        YoloDataset(index, 256, augment=True, cache_images="disk", cache_root=blocker)


def test_ram_cache_too_large_is_one_clear_error(tmp_path, make_dataset, monkeypatch):
    index = _jpeg_split(make_dataset, tmp_path, n=2)
    monkeypatch.setattr("yoloz.data.cache._available_memory", lambda: 1000)
    with pytest.raises(DatasetError, match=r"cache_images=ram: train .* GiB available"):
        YoloDataset(index, 256, augment=True, cache_images="ram")


@pytest.mark.parametrize(
    ("shape", "target", "factor"),
    [
        ((1080, 1920), (360, 640), 2),
        ((384, 640), (384, 640), 1),
        ((3000, 4000), (480, 640), 4),
        ((6000, 8000), (480, 640), 8),
        ((1279, 1279), (640, 640), 2),  # ceil(1279 / 2) = 640 holds it
        ((1277, 1277), (640, 640), 1),  # ceil(1277 / 2) = 639 would not
        ((1280, 1280), (640, 640), 2),
    ],
)
def test_jpeg_reduction(shape, target, factor):
    assert jpeg_reduction(shape, target) == factor


def test_reduced_decode_keeps_boxes_and_bounds_the_pixel_change(tmp_path, make_dataset):
    sizes = [(1080, 1920), (600, 1000), (1024, 768)]
    index = _jpeg_split(make_dataset, tmp_path, sizes=sizes, n=6)
    full = YoloDataset(index, 256, augment=True, seed=4)
    fast = YoloDataset(index, 256, augment=True, seed=4, reduced_decode=True)
    for i in range(len(index)):
        a, b = full.decode_resized(i), fast.decode_resized(i)
        assert a.shape == b.shape
        assert np.abs(a.astype(int) - b.astype(int)).mean() < 3.0
    for x, y in zip(_samples(full, 12), _samples(fast, 12), strict=True):
        np.testing.assert_array_equal(x["labels"], y["labels"])
        assert x["meta"] == y["meta"]
        assert (x["image"].int() - y["image"].int()).abs().float().mean() < 3.0


def test_reduced_decode_leaves_small_and_non_jpeg_images_alone(tmp_path, make_dataset):
    index = _jpeg_split(make_dataset, tmp_path, sizes=[(240, 320)], n=3)
    _assert_same(
        _samples(YoloDataset(index, 256, augment=True, seed=4)),
        _samples(YoloDataset(index, 256, augment=True, seed=4, reduced_decode=True)),
    )


def test_data_module_caches_train_images_in_the_cache_dir(tmp_path, make_dataset, tree_digest):
    root = tmp_path / "data"
    _jpeg_split(make_dataset, root, n=4)
    (root / "labels" / "val").mkdir(parents=True, exist_ok=True)
    shutil.copy(root / "images" / "train" / "img0.jpg", root / "images" / "val" / "v.jpg")
    shutil.copy(root / "labels" / "train" / "img0.txt", root / "labels" / "val" / "v.txt")
    before = tree_digest(root)
    dm = YoloDataModule(
        str(root / "data.yaml"),
        img_size=256,
        batch_size=2,
        num_workers=0,
        cache_images="disk",
        reduced_decode=True,
        progress=False,
        stride=32,
    )
    dm.setup("fit")
    assert len(list((cache_dir() / "images" / "256-linear-reduced").glob("*.npy"))) == 4
    batch = next(iter(dm.train_dataloader()))
    assert batch["images"].shape == (2, 3, 256, 256)
    assert tree_digest(root) == before
