"""The end-to-end parity harness: its protocols compose, its report reads runs and judges them."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from yoloz.config import compose

CLASSES = ("yellow", "blue", "orange", "large_orange")


@pytest.fixture(scope="module")
def parity(load_tool):
    load_tool("parity_report")
    return load_tool("parity_yolov5")


@pytest.fixture(scope="module")
def parity_report(load_tool):
    return load_tool("parity_report")


@pytest.mark.parametrize("name", ["study", "scratch_low"])
def test_protocols_compose_to_the_yolov5_baseline(parity, name):
    protocol = parity.PROTOCOLS[name]
    cfg = compose("train", [*protocol.yoloz_overrides(), "seed=1"])
    assert cfg.model.name == "yolov5_n" and cfg.img_size == 256 and cfg.batch_size == 16
    assert cfg.nominal_batch_size == protocol.nominal_batch
    assert cfg.hyp.optimizer == protocol.optimizer and cfg.trainer.max_epochs == 20
    assert cfg.module.warmup_min_iters == 100  # YOLOv5's fixed minimum
    assert cfg.module.lr_lag and cfg.module.anchor_init == "kmeans"
    for option, overrides in parity.YOLOZ_OPTIONS.items():
        assert option in parity.IMPLS
        compose("train", [*protocol.yoloz_overrides(), *overrides])


def test_study_patch_is_the_nominal_batch_only(parity):
    (patch,) = parity.PROTOCOLS["study"].yolov5_patches
    assert patch == ("nbs = 64  # nominal batch size", "nbs = 16  # nominal batch size")
    assert parity.PROTOCOLS["scratch_low"].yolov5_patches == ()


def fake_run(root: Path, impl: str, seed: int, map50: float, large: float) -> None:
    folder = root / "runs" / f"{impl}-seed{seed}"
    folder.mkdir(parents=True)
    per_class = {c: {"ap50": map50, "ap": map50 / 2, "num_gt": 10} for c in CLASSES}
    per_class["large_orange"]["ap50"] = large
    metrics = {
        "map50": map50,
        "map": map50 / 2,
        "map50_subset": map50,
        "map50_small": map50 - 0.05,
        "map50_small_subset": map50 - 0.05,
        "box_loss": 0.1,
        "per_class": per_class,
    }
    anchors = [[[2.0, 3.0]] * 3, [[9.0, 13.0]] * 3, [[20.0, 30.0], [34.0, 45.0], [30.0, 40.0]]]
    evaluation = {w: {"metrics": metrics, "anchors": anchors} for w in ("best", "last")}
    (folder / "evaluation.json").write_text(json.dumps(evaluation))
    header = (
        "epoch,metrics/mAP_0.5,val/box_loss" if impl == "yolov5" else "epoch,map50,val/box_loss"
    )
    (folder / "results.csv").write_text(f"{header}\n0,0.1,0.2\n1,0.3,0.15\n")


def test_report_judges_the_difference_against_yolov5s_seed_sigma(parity_report, tmp_path):
    for seed, (m, large) in enumerate([(0.56, 0.40), (0.57, 0.42), (0.58, 0.44)]):
        fake_run(tmp_path, "yolov5", seed, m, large)
        fake_run(tmp_path, "yoloz", seed, m + 0.005, large - 0.2)  # large_orange far off
    fake_run(tmp_path, "yoloz_anchor_fittest", 0, 0.50, 0.30)
    lines = parity_report.write_report(tmp_path, "study")
    text = "\n".join(lines)
    row = next(line for line in lines if line.startswith("| mAP@0.5 |"))
    assert "0.570 ± 0.010 (n=3)" in row and "+0.005 (+0.5 σ)" in row and "| yes |" in row
    large = next(line for line in lines if line.startswith("| AP50 large_orange |"))
    assert "-0.200 (-10.0 σ)" in large and "**no**" in large
    assert "| yoloz_anchor_fittest [0] | 0.500 (-0.075)" in text
    with (tmp_path / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 14 and rows[0]["largest_anchor"] == "34.0x45.0"
    assert (tmp_path / "val_curves.png").stat().st_size > 10_000
    again = (tmp_path / "summary.md").read_bytes()
    parity_report.write_report(tmp_path, "study")
    assert (tmp_path / "summary.md").read_bytes() == again
