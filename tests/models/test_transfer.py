"""``init_from=PATH``: a new run starts from a yoloz or YOLOv5 checkpoint's matching weights."""

from __future__ import annotations

import logging
from collections.abc import Callable
from types import SimpleNamespace

import pytest
import torch

import yoloz
from yoloz.errors import CheckpointError
from yoloz.models import init_from
from yoloz.module import YoloZModule
from yoloz.plain import to_plain
from yoloz.tasks.api import compose_config
from yoloz.tasks.build import build_module


@pytest.fixture(scope="module")
def built_module(tiny_overrides) -> Callable[..., YoloZModule]:
    """``built_module(num_classes, *overrides)``: `build_module` over the composed tiny config.

    The plain recipe (``experiment=none``) under ``tiny_overrides``; no data is read.
    """

    def build(num_classes: int, *overrides: str) -> YoloZModule:
        cfg = compose_config([*tiny_overrides, "experiment=none", *overrides], "/tmp/unused")
        names = [f"c{i}" for i in range(num_classes)]
        return build_module(cfg, SimpleNamespace(num_classes=num_classes, class_names=names))

    return build


@pytest.fixture(scope="module")
def source_ckpt(tmp_path_factory, built_module):
    """A yoloz checkpoint (3 classes) whose EMA weights differ from its raw weights."""
    module = built_module(3)
    with torch.no_grad():
        for param in module.ema.module.parameters():
            param.add_(0.5)
        module.model.set_anchors(module.model.anchors * 1.5)
        module.ema.module.set_anchors(module.model.anchors)
    path = tmp_path_factory.mktemp("src") / "last.ckpt"
    torch.save(
        {"state_dict": module.state_dict(), "hyper_parameters": to_plain(module.hparams)}, path
    )
    return path, module


def test_loads_ema_weights_that_fit_and_reports_the_rest(source_ckpt, caplog):
    path, source = source_ckpt
    model = yoloz.build_model("yolov5_n", num_classes=5)
    with caplog.at_level(logging.INFO, logger="yoloz"):
        report = init_from(model, path)
    assert report.kind == "yoloz, EMA weights" and report.anchors
    # The class-dependent head convolutions (3 weights + 3 biases) keep their initial values.
    assert sorted(report.skipped) == sorted(
        f"head.m.{i}.{p}" for i in range(3) for p in ["weight", "bias"]
    )
    assert report.loaded == report.total - 6
    ema = source.ema.module.state_dict()
    ours = model.state_dict()
    assert torch.equal(ours["backbone.stem.conv.weight"], ema["backbone.stem.conv.weight"])
    assert torch.equal(model.anchors, source.model.anchors)
    assert model.config["anchors"][0][0] == pytest.approx([15.0, 19.5])
    record = next(r for r in caplog.records if "init_from" in r.getMessage())
    line = record.getMessage()
    assert f"loaded {report.loaded}/{report.total}" in line and "6 skipped" in line
    assert "head.m.0.weight" in line and record.levelno == logging.INFO  # (nearly) all loaded


def test_a_mostly_skipped_transfer_warns_and_names_the_source_model(source_ckpt, caplog):
    path, _ = source_ckpt  # a yolov5_n run
    model = yoloz.build_model("yoloz_n", num_classes=3)
    with caplog.at_level(logging.INFO, logger="yoloz"):
        report = init_from(model, path)
    assert 0 < report.loaded < report.total / 2 and report.source_model == "yolov5_n"
    record = next(r for r in caplog.records if "init_from" in r.getMessage())
    line = record.getMessage()
    assert record.levelno == logging.WARNING
    assert f"loaded {report.loaded}/{report.total}" in line and report.skipped[0] in line
    assert "the checkpoint holds a yolov5_n (model=yolov5_n loads it all)" in line


def test_anchors_kept_when_the_layouts_differ(source_ckpt):
    path, _ = source_ckpt
    model = yoloz.build_model("yolov5_n", num_classes=3, anchors_per_level=4)
    before = model.anchors.clone()
    report = init_from(model, path)
    assert not report.anchors and "head.anchors" in report.skipped
    assert torch.equal(model.anchors, before)
    assert "anchors: the new model's" in report.line()


def test_build_module_init_from_sets_model_and_ema(source_ckpt, built_module):
    path, source = source_ckpt
    module = built_module(3, f"init_from={path}")
    expected = source.ema.module.state_dict()
    for part in (module.model, module.ema.module):
        state = part.state_dict()
        assert all(torch.equal(state[k], expected[k]) for k in expected if k != "head.stride")


def test_missing_or_foreign_files_are_clear_errors(tmp_path):
    model = yoloz.build_model("yolov5_n", num_classes=2)
    with pytest.raises(CheckpointError, match="not found"):
        init_from(model, tmp_path / "nope.ckpt")
    other = tmp_path / "plain.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a Lightning checkpoint"):
        init_from(model, other)
