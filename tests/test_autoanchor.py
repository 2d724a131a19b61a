"""Auto-anchor: planted shapes are recovered, BPR is high, results are seeded."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import yaml

from yoloz.autoanchor import (
    anchor_metrics,
    check_and_fit_anchors,
    check_autoanchor,
    evolve_anchors,
    filter_small_boxes,
    kmean_anchors,
    sort_anchors,
)
from yoloz.checkpoint import read_anchors_yaml
from yoloz.errors import ConfigError

YOLOV5_ANCHORS = np.array(
    [
        [[10, 13], [16, 30], [33, 23]],
        [[30, 61], [62, 45], [59, 119]],
        [[116, 90], [156, 198], [373, 326]],
    ],
    dtype=np.float64,
)


def planted_shapes(num_anchors: int, smallest: float = 5.0, largest: float = 300.0) -> np.ndarray:
    """``[K, 2]`` shapes spread evenly in log area, alternately wide and tall, sorted by area."""
    side = np.exp(np.linspace(np.log(smallest), np.log(largest), num_anchors))
    aspect = np.where(np.arange(num_anchors) % 2 == 0, 0.65, 1.4)
    shapes = np.stack([side * aspect, side / aspect], axis=1)
    return shapes[np.argsort(shapes.prod(axis=1))]


def boxes_around(shapes: np.ndarray, per_shape: int, seed: int, sigma: float = 0.08) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = np.exp(rng.normal(0.0, sigma, (len(shapes), per_shape, 2)))
    return (shapes[:, None, :] * noise).reshape(-1, 2)


def nearest_log_error(found: np.ndarray, planted: np.ndarray) -> np.ndarray:
    """For each planted shape, the worst-side log ratio to the nearest found anchor."""
    planted, found = planted.reshape(-1, 2), found.reshape(-1, 2)
    diff = np.abs(np.log(planted[:, None, :] / found[None])).max(axis=2)
    return diff.min(axis=1)


@pytest.mark.parametrize(
    ("levels", "per_level", "planted"),
    [
        (3, 3, YOLOV5_ANCHORS.reshape(-1, 2)),
        (3, 5, planted_shapes(15)),
        (4, 3, planted_shapes(12, 3.0, 400.0)),
        (4, 5, planted_shapes(20, 3.0, 400.0)),
    ],
)
def test_recovers_planted_anchor_shapes(levels, per_level, planted):
    """The fittest start separates every planted cluster (YOLOv5's single whitened k-means can
    merge the small ones, which evolution does not split again)."""
    wh = boxes_around(planted, 150, seed=levels * 10 + per_level)
    anchors = kmean_anchors(wh, levels, per_level, progress=False, init="fittest")
    assert anchors.shape == (levels, per_level, 2)
    # every planted shape has an anchor within 5 % on both sides, and vice versa
    assert nearest_log_error(anchors, planted).max() < np.log(1.05)
    assert nearest_log_error(planted, anchors).max() < np.log(1.05)
    bpr, aat = anchor_metrics(wh, anchors)
    assert bpr > 0.98
    assert aat >= 1.0


def test_kmeans_start_recovers_yolov5_default_anchors():
    wh = boxes_around(YOLOV5_ANCHORS.reshape(-1, 2), 150, seed=33)
    anchors = kmean_anchors(wh, 3, 3, progress=False)
    assert nearest_log_error(anchors, YOLOV5_ANCHORS).max() < np.log(1.05)
    assert nearest_log_error(YOLOV5_ANCHORS, anchors).max() < np.log(1.05)


@pytest.mark.parametrize("seed", range(3))
def test_kmeans_start_spans_the_boxes_the_fittest_start_compresses(seed):
    """Many small cones (median ~6 px): YOLOv5's start keeps a large anchor for the rare large
    boxes; the fittest start, rewarded by the many small ones, moves its anchors down."""
    rng = np.random.default_rng(seed)
    side = np.exp(rng.normal(np.log(6.0), 0.6, 8000))
    wh = np.stack([side * 0.72, side / 0.72], 1) * np.exp(rng.normal(0, 0.1, (8000, 2)))
    yolov5 = kmean_anchors(wh, 3, 3, progress=False, seed=seed)
    fittest = kmean_anchors(wh, 3, 3, progress=False, seed=seed, init="fittest")
    assert yolov5[-1, -1].prod() > 1.1 * fittest[-1, -1].prod()
    assert anchor_metrics(wh, yolov5)[0] > 0.98 and anchor_metrics(wh, fittest)[0] > 0.98


def test_unknown_init_is_an_error():
    with pytest.raises(ConfigError, match="init"):
        kmean_anchors(np.ones((10, 2)) * 5, 1, 1, progress=False, init="random")


def test_sorted_by_area_small_to_large_levels():
    wh = boxes_around(planted_shapes(15), 80, seed=3)
    anchors = kmean_anchors(wh, 3, 5, generations=200, progress=False)
    areas = anchors.prod(axis=2).reshape(-1)
    assert np.all(np.diff(areas) >= 0)


def test_broad_box_distribution_reaches_bpr():
    rng = np.random.default_rng(7)
    wh = np.exp(rng.normal(np.log([14.0, 22.0]), 0.7, (4000, 2)))
    for per_level in (3, 5):
        anchors = kmean_anchors(wh, 3, per_level, progress=False)
        assert anchor_metrics(wh, anchors)[0] > 0.98


def test_seeded_determinism():
    wh = boxes_around(planted_shapes(9), 60, seed=1, sigma=0.3)
    first = kmean_anchors(wh, 3, 3, generations=300, seed=5, progress=False)
    again = kmean_anchors(wh, 3, 3, generations=300, seed=5, progress=False)
    other = kmean_anchors(wh, 3, 3, generations=300, seed=6, progress=False)
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)


def test_evolution_never_lowers_fitness_and_keeps_minimum_size():
    wh = boxes_around(planted_shapes(6, 2.0, 40.0), 50, seed=2, sigma=0.4)
    start = np.full((6, 2), 3.0)
    rng = np.random.default_rng(0)
    _, start_fit = evolve_anchors(wh, start, generations=0, rng=rng, progress=False)
    evolved, fit = evolve_anchors(wh, start, generations=300, rng=rng, progress=False)
    assert fit > start_fit
    assert (evolved >= 2.0).all()


def test_anchor_metrics_by_hand():
    wh = np.array([[10.0, 10.0], [40.0, 10.0], [100.0, 100.0]])
    anchors = np.array([[[10.0, 10.0], [20.0, 10.0]]])
    bpr, aat = anchor_metrics(wh, anchors, anchor_t=4.0)
    # box 1 fits both (1.0 and 0.5), box 2 fits the second (0.5) but not the first (exactly 1/4),
    # box 3 fits none (0.1)
    assert bpr == pytest.approx(2 / 3)
    assert aat == pytest.approx(3 / 3)
    assert anchor_metrics(np.zeros((0, 2)), anchors) == (0.0, 0.0)


def test_small_boxes_are_filtered():
    wh = np.array([[1.0, 1.5], [1.0, 2.0], [3.0, 3.0]])
    assert filter_small_boxes(wh).tolist() == [[1.0, 2.0], [3.0, 3.0]]
    with pytest.raises(ValueError, match="no boxes"):
        kmean_anchors(wh[:1], 1, 1, progress=False)


def test_few_boxes_fall_back_to_area_quantiles():
    wh = np.array([[5.0, 5.0], [5.0, 5.0], [50.0, 60.0]])
    anchors = kmean_anchors(wh, 1, 3, generations=10, progress=False)
    assert anchors.shape == (1, 3, 2)
    assert np.isfinite(anchors).all()


def test_sort_anchors_rejects_bad_split():
    with pytest.raises(ValueError, match="cannot be split"):
        sort_anchors(np.ones((5, 2)), 2)


class TestCheckAndFit:
    wh = boxes_around(planted_shapes(9, 3.0, 60.0), 100, seed=11)

    def test_check_keeps_good_anchors(self):
        good = kmean_anchors(self.wh, 3, 3, generations=100, progress=False)
        kept, report = check_and_fit_anchors(self.wh, good, mode="check", progress=False)
        assert kept is good
        assert report["replaced"] is False and report["recomputed"] is False
        assert report["bpr_before"] > 0.98

    def test_check_replaces_bad_anchors(self):
        bad = torch.full((3, 3, 2), 300.0)
        new, report = check_and_fit_anchors(self.wh, bad, mode="check", progress=False)
        assert isinstance(new, torch.Tensor) and new.dtype == torch.float32
        assert new.shape == (3, 3, 2)
        assert report["recomputed"] and report["replaced"]
        assert report["bpr_before"] < 0.5 < 0.98 < report["bpr_after"]
        assert report["bpr_after"] == pytest.approx(anchor_metrics(self.wh, new)[0])

    def test_force_and_auto_always_recompute(self):
        for mode in ("force", "auto"):
            new, report = check_and_fit_anchors(
                self.wh, YOLOV5_ANCHORS, mode=mode, generations=50, progress=False
            )
            assert report["recomputed"] and report["replaced"]
            assert isinstance(new, np.ndarray) and new.shape == (3, 3, 2)

    def test_off_only_measures(self):
        same, report = check_and_fit_anchors(self.wh, YOLOV5_ANCHORS, mode="off")
        assert same is YOLOV5_ANCHORS and not report["recomputed"]
        assert report["bpr_before"] == report["bpr_after"]

    def test_no_usable_boxes_keeps_anchors(self):
        same, report = check_and_fit_anchors(np.ones((4, 2)), YOLOV5_ANCHORS, mode="force")
        assert same is YOLOV5_ANCHORS and "no training box" in report["message"]

    def test_bad_mode(self):
        with pytest.raises(ConfigError, match="mode"):
            check_and_fit_anchors(self.wh, YOLOV5_ANCHORS, mode="sometimes")


def test_autoanchor_setting():
    for value in (True, False, "check", "force", "off"):
        assert check_autoanchor(value) == value
    with pytest.raises(ConfigError, match="autoanchor must be"):
        check_autoanchor("sometimes")


def _write_dataset(root, num_images=8):
    import cv2

    rng = np.random.default_rng(0)
    (root / "images" / "train").mkdir(parents=True)
    (root / "labels" / "train").mkdir(parents=True)
    for i in range(num_images):
        cv2.imwrite(str(root / "images" / "train" / f"{i}.jpg"), np.zeros((64, 96, 3), np.uint8))
        rows = [
            f"{rng.integers(0, 2)} {rng.uniform(0.2, 0.8):.4f} {rng.uniform(0.2, 0.8):.4f} "
            f"{rng.uniform(0.05, 0.3):.4f} {rng.uniform(0.05, 0.3):.4f}"
            for _ in range(3)
        ]
        (root / "labels" / "train" / f"{i}.txt").write_text("\n".join(rows) + "\n")
    data = root / "data.yaml"
    data.write_text("path: .\ntrain: images/train\nval: images/train\nnames: [a, b]\n")
    return data


def test_tool_writes_anchors_yaml(tmp_path, capsys, load_tool):
    tool = load_tool("autoanchor")
    data = _write_dataset(tmp_path / "ds")
    before = sorted(p for p in (tmp_path / "ds").rglob("*"))
    out = tmp_path / "out" / "anchors.yaml"
    argv = [str(data), "--img-size", "96", "--generations", "30", "--no-progress"]
    assert tool.main([*argv, "--output", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "24 training boxes" in printed and "current anchors: BPR" in printed
    anchors = read_anchors_yaml(out)
    assert anchors.shape == (3, 3, 2)
    # the layout of a training run's anchors.yaml (yoloz.checkpoint), the report at top level
    written = yaml.safe_load(out.read_text())
    assert written["levels"] == ["P3", "P4", "P5"] and written["strides"] == [8, 16, 32]
    assert written["mode"] == "force" and written["replaced"] and written["img_size"] == 96
    assert np.all(np.diff(anchors.prod(axis=2).reshape(-1)) >= 0)
    assert sorted(p for p in (tmp_path / "ds").rglob("*")) == before  # dataset untouched
    # five per level on four levels, starting from the file just written is refused (shape)
    with pytest.raises(SystemExit):
        tool.main([*argv, "--anchors", str(out), "--anchors-per-level", "5"])
    assert "3 levels x 3" in capsys.readouterr().err
    out5 = tmp_path / "out" / "a5.yaml"
    argv5 = [*argv, "--levels", "2", "3", "4", "5", "--anchors-per-level", "5"]
    assert tool.main([*argv5, "--output", str(out5)]) == 0
    assert read_anchors_yaml(out5).shape == (4, 5, 2)
    assert yaml.safe_load(out5.read_text())["strides"] == [4, 8, 16, 32]
