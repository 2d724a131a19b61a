import json

import pytest
import torch

from yoloz.callbacks import SizeBinnedMAPCallback, format_results_table
from yoloz.callbacks.run_plots import TestBatchPlot
from yoloz.metrics import SizeBinnedMAP, keys
from yoloz.metrics.size_binned_map import COCO_MAX_DETECTIONS
from yoloz.ops import boxes_to_input
from yoloz.settings import DETECT


@pytest.fixture()
def expected(tiny_loader, fake_predictions):
    """``expected(n_images, **metric_options)``: the metric of the tiny module's predictions."""

    def compute(n_images: int, **kwargs) -> dict:
        metric = SizeBinnedMAP(2, class_names=["yellow", "blue"], **kwargs)
        data = tiny_loader(n_images)
        for batch in data:
            metric.update(
                [fake_predictions(m) for m in batch["meta"]],
                [{"boxes": m["boxes"], "labels": m["labels"]} for m in batch["meta"]],
            )
        return metric.compute()

    return compute


def test_validate_logs_val_keys(tmp_path, tiny_module_class, tiny_loader, expected, quiet_trainer):
    cb = SizeBinnedMAPCallback(class_subset=["blue"])
    module = tiny_module_class()
    logged = quiet_trainer([cb], tmp_path).validate(module, tiny_loader(12), verbose=False)[0]
    ref = expected(12, class_subset=["blue"])
    assert logged["val/map50"] == pytest.approx(float(ref["map50"]), abs=1e-6)
    assert logged["val/map50_small"] == pytest.approx(float(ref["map50_small"]), abs=1e-6)
    assert logged["val/map50_subset"] == pytest.approx(float(ref["map50_subset"]), abs=1e-6)
    assert logged["val/ap50_blue"] == pytest.approx(float(ref["ap50_per_class"][1]), abs=1e-6)
    assert {"val/map", "val/map_medium", "val/precision", "val/recall"} <= set(logged)
    assert 0 < logged["val/map50"] <= 1
    assert torch.equal(cb.last_results["ap50_per_class"], ref["ap50_per_class"])


def test_test_prints_table_writes_plots_and_plain_results(
    tmp_path, capsys, tiny_module_class, tiny_loader, quiet_trainer
):
    cb = SizeBinnedMAPCallback(class_subset=["yellow", "blue"], plot_dir=tmp_path / "plots")
    fit = quiet_trainer([cb], tmp_path)
    logged = fit.test(tiny_module_class(), tiny_loader(8), verbose=False)[0]
    assert "test/map50" in logged and "test/map50_large" in logged
    out = capsys.readouterr()
    assert "small/medium/large: mAP50 by size" in out.out + out.err
    assert "subset: yellow+blue" in out.out + out.err
    table = format_results_table(cb.results["test"], cb.details["test"])
    assert table in out.out and max(len(line) for line in table.splitlines()) <= 80
    for name in ("pr_curves", "map50_by_size", "confusion_matrix"):
        path = cb.plot_paths[name]
        assert path.exists() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plain = cb.plain_results("test")
    text = json.dumps(plain)
    assert json.loads(text)["map50"] == pytest.approx(logged["test/map50"], abs=1e-6)
    assert set(plain["per_class"]) == {"yellow", "blue"}
    assert len(plain["confusion_matrix"]) == 3


def test_input_frame_changes_only_binning(
    tmp_path, tiny_module_class, tiny_loader, fake_predictions, expected, quiet_trainer
):
    cb = SizeBinnedMAPCallback(frame="input")
    module = tiny_module_class()
    logged = quiet_trainer([cb], tmp_path).validate(module, tiny_loader(12), verbose=False)[0]
    # The same detections evaluated by hand in input pixels.
    metric = SizeBinnedMAP(2, class_names=["yellow", "blue"])
    for batch in tiny_loader(12):
        metas = batch["meta"]
        preds = [fake_predictions(m) for m in metas]
        for p, m in zip(preds, metas, strict=True):
            p["boxes"] = boxes_to_input(p["boxes"], m["ratio"], m["pad"])
        target = [
            {"boxes": boxes_to_input(m["boxes"], m["ratio"], m["pad"]), "labels": m["labels"]}
            for m in metas
        ]
        metric.update(preds, target)
    ref = metric.compute()
    assert logged["val/map50_small"] == pytest.approx(float(ref["map50_small"]), abs=1e-6)
    assert logged["val/map50"] == pytest.approx(float(expected(12)["map50"]), abs=1e-4)


def test_test_results_carry_the_bins_of_both_frames(
    tmp_path, tiny_module_class, tiny_loader, expected, quiet_trainer
):
    edges = {"class_subset": ["blue"], "area_edges": (64.0, 256.0)}  # boxes are 3-23 px
    both = SizeBinnedMAPCallback(**edges, print_table=False)
    quiet_trainer([both], tmp_path).test(tiny_module_class(), tiny_loader(12), verbose=False)
    inp = SizeBinnedMAPCallback(**edges, frame="input", print_table=False)
    quiet_trainer([inp], tmp_path).test(tiny_module_class(), tiny_loader(12), verbose=False)
    got, ref_input = both.plain_results("test"), inp.plain_results("test")
    ref_original = expected(12, **edges)
    bin_keys = [k for k in ref_original if {"small", "medium", "large"} & set(k.split("_"))]
    assert {"map50_small", "map_large", "mar_medium", "map50_small_subset"} <= set(bin_keys)
    for key in bin_keys:
        assert got[key] == pytest.approx(float(ref_original[key]), abs=1e-6), key
        assert got[f"{key}_input"] == pytest.approx(ref_input[key], abs=1e-6), key
        assert ref_input[f"{key}_original"] == pytest.approx(got[key], abs=1e-6), key
    # the 48x96 images shrink by 2/3 into the 64 px input, so binning there differs
    assert any(got[k] != got[f"{k}_input"] for k in bin_keys)
    assert "map50_input" not in got  # only size-bin keys depend on the frame
    assert not any(k.endswith("_input") for k in both.plain_results("val"))


def test_missing_outputs_raise_clear_error(tmp_path, tiny_module_class, tiny_loader, quiet_trainer):
    class Silent(tiny_module_class):
        def validation_step(self, batch, batch_idx):
            return None

    with pytest.raises(TypeError, match="validation_step to return a dict with 'preds'"):
        quiet_trainer([SizeBinnedMAPCallback()], tmp_path).validate(
            Silent(), tiny_loader(4), verbose=False
        )


def test_table_marks_missing_bins():
    metric = SizeBinnedMAP(2, class_names=["yellow", "blue"])
    box = torch.tensor([[0.0, 0.0, 10.0, 10.0]])
    metric.update(
        [{"boxes": box, "scores": torch.tensor([0.9]), "labels": torch.tensor([0])}],
        [{"boxes": box, "labels": torch.tensor([0])}],
    )
    table = format_results_table(metric.compute(), metric.details)
    lines = table.splitlines()
    assert lines[1].split()[:2] == ["class", "labels"]
    blue = next(line for line in lines if line.startswith("blue"))
    assert blue.split()[1:] == ["0", *["-"] * 7]  # P, R, mAP50, 3 sizes, mAP50-95
    yellow = next(line for line in lines if line.startswith("yellow"))
    assert yellow.split()[1:4] == ["1", "1.000", "1.000"]  # one hit: P and R of the class


def test_rejects_unknown_frame():
    with pytest.raises(ValueError, match="frame"):
        SizeBinnedMAPCallback(frame="screen")


def test_defaults_are_read_from_their_tables():
    callback = SizeBinnedMAPCallback()
    assert callback.area_edges == keys.AREA_EDGES and callback.frame == keys.ORIGINAL_FRAME
    assert callback.other_frame == keys.INPUT_FRAME and callback.max_detections == 100
    assert COCO_MAX_DETECTIONS == SizeBinnedMAP(1).max_detections == 100
    assert callback.confusion_settings is DETECT
    assert TestBatchPlot("unused").conf == DETECT.conf_thres == 0.25


def test_an_auto_subset_is_resolved_against_the_modules_classes(
    tmp_path, tiny_module_class, tiny_loader, expected, quiet_trainer
):
    cb = SizeBinnedMAPCallback(class_subset="auto")
    assert cb.class_subset is None and cb.subset_request == "auto"
    trainer = quiet_trainer([cb], tmp_path)
    logged = trainer.validate(tiny_module_class(), tiny_loader(8), verbose=False)[0]
    assert cb.class_subset == ["yellow", "blue"]
    ref = expected(8, class_subset=["yellow", "blue"])
    assert logged["val/map50_subset"] == pytest.approx(float(ref["map50_subset"]), abs=1e-6)
    # the same callback on a module without both study classes: no subset keys
    logged = trainer.validate(
        tiny_module_class(class_names=("cone", "sign")), tiny_loader(8), verbose=False
    )[0]
    assert cb.class_subset is None and "val/map50_subset" not in logged


def test_the_confusion_thresholds_may_come_as_a_config_node():
    from omegaconf import OmegaConf

    from yoloz.errors import ConfigError

    node = OmegaConf.create({"conf_thres": 0.4, "iou_thres": 0.5})
    settings = SizeBinnedMAPCallback(confusion=node).confusion_settings
    assert (settings.conf_thres, settings.iou_thres) == (0.4, 0.5)
    assert (settings.max_det, settings.multi_label) == (DETECT.max_det, DETECT.multi_label)
    with pytest.raises(
        ConfigError, match="unknown key confusion.iou; did you mean confusion.iou_thres?"
    ):
        SizeBinnedMAPCallback(confusion={"iou": 0.5})
    with pytest.raises(ConfigError, match="conf_thres"):
        SizeBinnedMAPCallback(confusion={"conf_thres": 1.5})
