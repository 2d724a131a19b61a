"""``data.single_cls`` (YOLOv5's ``--single-cls``): every class trained and evaluated as one."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from yoloz.classes import (
    CONE_CLASSES,
    default_class_subset,
    resolve_class_subset,
    single_class_name,
)
from yoloz.config import compose
from yoloz.data.datamodule import YoloDataModule
from yoloz.errors import ConfigError
from yoloz.plain import to_plain
from yoloz.provenance import training_fingerprint

SYNTHETIC = {"num_images": 12, "width": 320, "height": 192, "seed": 3}


def datamodule(single_cls: bool) -> YoloDataModule:
    return YoloDataModule(
        "synthetic",
        img_size=64,
        stride=32,
        batch_size=4,
        num_workers=0,
        synthetic=SYNTHETIC,
        progress=False,
        single_cls=single_cls,
    )


def test_the_one_class_is_named_after_the_classes():
    assert single_class_name(CONE_CLASSES) == "cone"
    assert single_class_name(["yellow_cone", "blue_cone", "unknown cone"]) == "object"
    assert single_class_name(["Yellow-Cone", "Blue-Cone"]) == "cone"
    assert single_class_name(["person", "car"]) == "object"
    assert single_class_name(["pedestrian"]) == "pedestrian"  # one class keeps its name


def test_every_label_becomes_class_zero_and_the_boxes_stay():
    many, one = datamodule(False), datamodule(True)
    assert (many.num_classes, one.num_classes) == (4, 1)
    assert one.class_names == ["cone"]
    for split in ("train", "val", "test"):
        before, after = many.split_index(split), one.split_index(split)
        assert after.image_files == before.image_files
        for rows, ones in zip(before.labels, after.labels, strict=True):
            assert np.array_equal(ones[:, 1:], rows[:, 1:]) and not ones[:, 0].any()
        assert any(rows[:, 0].any() for rows in before.labels)  # the source had other ids
    one.setup("fit")
    batch = next(iter(one.train_dataloader()))
    assert len(batch["targets"]) and not batch["targets"][:, 1].any()


def test_a_single_class_has_no_subset():
    assert default_class_subset(["cone"]) is None
    assert resolve_class_subset("auto", ["cone"]) is None
    with pytest.raises(ConfigError, match="a single-class model has no subset: class_subset=null"):
        resolve_class_subset(["yellow", "blue"], ["cone"])


def train_config(*overrides: str) -> dict:
    return to_plain(compose("train", ["experiment=none", "paths.output_dir=/tmp/x", *overrides]))


@pytest.mark.parametrize("data", ["synthetic_cones", "yolo"])
def test_the_default_fingerprint_is_that_of_a_config_without_the_key(data):
    extra = ["data.path=/data/cones/data.yaml"] if data == "yolo" else []
    config = train_config(f"data={data}", *extra)
    assert config["data"]["single_cls"] is False
    without = {**config, "data": {k: v for k, v in config["data"].items() if k != "single_cls"}}
    assert training_fingerprint(config) == training_fingerprint(without)
    on = train_config(f"data={data}", *extra, "data.single_cls=true")
    assert training_fingerprint(on) != training_fingerprint(config)


def test_a_single_class_run_trains_and_tests_one_class(tmp_path, tiny_overrides):
    from yoloz.tasks.api import train_from_overrides
    from yoloz.tasks.test import prepare_test

    run = train_from_overrides(
        [
            *tiny_overrides,
            "data.single_cls=true",
            *(f"data.synthetic.{k}={v}" for k, v in SYNTHETIC.items()),
            "trainer.max_epochs=1",
            "trainer.limit_train_batches=2",
            "logger=none",
            "latency.num_images=2",
            "latency.warmup=1",
            "data.persistent_workers=false",
        ],
        output_dir=tmp_path / "run",
    )
    results = json.loads((Path(run["run_dir"]) / "results.json").read_text())
    assert results["class_names"] == ["cone"]
    assert list(results["metrics"]["per_class"]) == ["cone"]
    assert "map50_subset" not in results["metrics"]
    # yoloz-test rebuilds the run's one-class data from its config.yaml
    test_cfg = compose("test", [f"ckpt={run['best_ckpt']}", f"paths.output_dir={tmp_path}/t"])
    setup = prepare_test(test_cfg)
    assert setup.datamodule.class_names == ["cone"] and setup.subset is None
