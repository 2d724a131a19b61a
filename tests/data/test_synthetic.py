import json

import numpy as np
import pytest

from yoloz.classes import CONE_CLASSES
from yoloz.data.formats.yolo import load_data_config, scan_split
from yoloz.data.synthetic import (
    ensure_synthetic_dataset,
    render_scene,
    split_assignment,
)

FSOCO_SHARES = np.array([0.43, 0.40, 0.12, 0.04])  # yellow, blue, orange, large orange


def render_many(n: int, seed: int = 0) -> tuple[list[np.ndarray], np.ndarray]:
    labels = [render_scene(np.random.default_rng([seed, i]))[1] for i in range(n)]
    return labels, np.concatenate(labels)


def check_statistics(per_image: list[np.ndarray], boxes: np.ndarray, share_tol: float) -> None:
    w, h = boxes[:, 3] - boxes[:, 1], boxes[:, 4] - boxes[:, 2]
    area = w * h
    small, medium, large = (
        (area < 32**2).mean(),
        ((area >= 32**2) & (area < 96**2)).mean(),
        (area >= 96**2).mean(),
    )
    assert small >= 0.6
    assert medium > large and medium >= 0.05
    shares = np.bincount(boxes[:, 0].astype(int), minlength=4) / len(boxes)
    np.testing.assert_allclose(shares, FSOCO_SHARES, atol=share_tol)
    counts = np.array([len(lab) for lab in per_image])
    assert 10 <= counts.mean() <= 25 and ((counts >= 10) & (counts <= 25)).mean() >= 0.9
    assert (h > w).mean() >= 0.9 and np.median(h / w) > 1.2
    assert (boxes[:, 1:] >= 0).all() and (boxes[:, [3]] <= 640).all() and (boxes[:, 4] <= 384).all()


def test_statistics_quick():
    per_image, boxes = render_many(250)
    check_statistics(per_image, boxes, share_tol=0.04)


@pytest.mark.slow
def test_statistics_on_a_few_hundred_images():
    per_image, boxes = render_many(500, seed=1)
    check_statistics(per_image, boxes, share_tol=0.03)


def test_deterministic_per_seed():
    a_img, a_lab = render_scene(np.random.default_rng([7, 3]))
    b_img, b_lab = render_scene(np.random.default_rng([7, 3]))
    c_img, _ = render_scene(np.random.default_rng([8, 3]))
    assert a_img.shape == (384, 640, 3) and a_img.dtype == np.uint8
    np.testing.assert_array_equal(a_img, b_img)
    np.testing.assert_array_equal(a_lab, b_lab)
    assert not np.array_equal(a_img, c_img)


def test_split_is_65_15_20_and_seeded():
    names = split_assignment(200, 0)
    assert [names.count(s) for s in ("train", "val", "test")] == [130, 30, 40]
    assert names == split_assignment(200, 0) and names != split_assignment(200, 1)


def test_ensure_generates_once_and_keys_on_parameters(tmp_path):
    data = ensure_synthetic_dataset(num_images=20, width=320, height=192, root=tmp_path)
    info = json.loads((data.parent / "generator.json").read_text())
    assert info["num_images"] == 20 and sum(info["boxes_per_class"].values()) > 0
    config = load_data_config(data)
    assert config.names == list(CONE_CLASSES)
    sizes = {s: scan_split(config, s, progress=False).summary.images for s in config.splits}
    assert sizes == {"train": 13, "val": 3, "test": 4}
    mtime = data.stat().st_mtime_ns
    assert ensure_synthetic_dataset(num_images=20, width=320, height=192, root=tmp_path) == data
    assert data.stat().st_mtime_ns == mtime
    other = ensure_synthetic_dataset(num_images=20, width=320, height=192, seed=1, root=tmp_path)
    assert other != data and other.is_file()
    assert not list((tmp_path / "synthetic_cones").glob(".*tmp"))


@pytest.mark.slow
def test_speed_at_least_50_images_per_second_on_one_core():
    import time

    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        render_scene(np.random.default_rng(0))
        start = time.process_time()
        for i in range(100):
            img, _ = render_scene(np.random.default_rng([0, i]))
            cv2.imencode(".jpg", img)
        rate = 100 / (time.process_time() - start)
    finally:
        cv2.setNumThreads(threads)
    assert rate >= 50, f"{rate:.1f} images/s"
