import csv
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch
import yaml
from hydra import compose, initialize_config_module

from yoloz.callbacks.map_callback import results_rows
from yoloz.classes import CONE_CLASSES
from yoloz.config import register_resolvers
from yoloz.errors import report_errors
from yoloz.outputs import coco_predictions, metrics_rows
from yoloz.tasks.test import evaluate

CONE_NAMES = list(CONE_CLASSES)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_cfg(*overrides, **values):
    register_resolvers()
    overrides = [*overrides, *(f"{k}={v}" for k, v in values.items())]
    with initialize_config_module("yoloz.conf", version_base=None):
        return compose(config_name="test", overrides=overrides)


FAST = {"latency.num_images": 3, "latency.warmup": 1, "workers": 0}


def test_coco_predictions_format():
    records = [
        {
            "image_id": 1,
            "boxes": torch.tensor([[0.0, 0.0, 10.0, 20.0], [5.0, 5.0, 6.0, 7.0]]),
            "scores": torch.tensor([0.2, 0.9]),
            "labels": torch.tensor([3, 1]),
        },
        {
            "image_id": 0,
            "boxes": torch.zeros(0, 4),
            "scores": torch.zeros(0),
            "labels": torch.zeros(0),
        },
        {  # the same image again (DDP pads the last batch with repeats)
            "image_id": 1,
            "boxes": torch.tensor([[0.0, 0.0, 1.0, 1.0]]),
            "scores": torch.tensor([0.5]),
            "labels": torch.tensor([0]),
        },
    ]
    assert coco_predictions(records) == [
        {"image_id": 1, "category_id": 1, "bbox": [5.0, 5.0, 1.0, 2.0], "score": 0.9},
        {"image_id": 1, "category_id": 3, "bbox": [0.0, 0.0, 10.0, 20.0], "score": 0.2},
    ]
    # The image's path rides along as "file_name" when the record knows it.
    records[0]["file_name"] = "images/b.jpg"
    assert [r.get("file_name") for r in coco_predictions(records)] == ["images/b.jpg"] * 2


def test_metrics_rows_from_metric_output():
    from yoloz.metrics import SizeBinnedMAP

    metric = SizeBinnedMAP(
        3, class_names=["yellow", "blue", "red"], class_subset=["yellow", "blue"]
    )
    gt = {
        "boxes": torch.tensor([[0.0, 0, 10, 10], [50, 50, 200, 200]]),
        "labels": torch.tensor([0, 1]),
    }
    pred = {
        "boxes": torch.tensor([[0.0, 0, 10, 10], [0, 0, 5, 5]]),
        "scores": torch.tensor([0.9, 0.8]),
        "labels": torch.tensor([0, 1]),
    }
    metric.update([pred], [gt])
    results = metric.compute()
    rows = metrics_rows(results_rows(results, metric.details))
    assert [r["class"] for r in rows] == ["all", "subset", "yellow", "blue", "red"]
    by_class = {r["class"]: r for r in rows}
    assert by_class["yellow"]["map50"] == 1.0 and by_class["yellow"]["map50_small"] == 1.0
    assert by_class["yellow"]["map50_large"] == ""  # no large yellow object: COCO's -1
    assert by_class["blue"]["map50"] == 0.0 and by_class["blue"]["map50_large"] == 0.0
    assert by_class["red"]["map50"] == "" and by_class["red"]["labels"] == 0
    assert by_class["all"]["map50"] == pytest.approx(float(results["map50"]))
    assert by_class["subset"]["labels"] == 2
    assert by_class["subset"]["map50"] == pytest.approx(0.5)


def test_yoloz_test_writes_every_file(trained_run, tmp_path, capsys):
    out = tmp_path / "test_out"
    cfg = make_cfg(ckpt=trained_run / "best.ckpt", **{"paths.output_dir": out}, **FAST)
    results = evaluate(cfg)
    printed = capsys.readouterr()
    assert "yolov5_n: mAP@0.5" in printed.out

    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["model"] == "yolov5_n" and on_disk["img_size"] == 64
    assert on_disk["params"] > 1_000_000 and on_disk["gflops"] > 0
    assert on_disk["device"] == "cpu"
    assert on_disk["class_subset"] == ["yellow", "blue"]
    metrics = on_disk["metrics"]
    for key in ("map", "map50", "map75", "map50_small", "map50_medium", "map50_large"):
        assert key in metrics and f"{key}_subset" in metrics
    assert set(metrics["per_class"]) == set(CONE_NAMES)
    assert on_disk["latency"]["latency_ms"] > 0
    assert on_disk["latency"]["num_images"] == 3
    assert on_disk["latency_ms"] == on_disk["latency"]["latency_ms"]
    assert on_disk["config"]["data"]["path"].endswith("data.yaml")  # from the run's config.yaml
    assert on_disk["config"]["ckpt"] == str(trained_run / "best.ckpt")
    assert on_disk["metrics"]["map50"] == results["metrics"]["map50"]
    # provenance: the training run's fingerprint (from its config.yaml) and the code version
    from yoloz.provenance import training_fingerprint

    train_config = yaml.safe_load((trained_run / "config.yaml").read_text())
    origin = on_disk["provenance"]
    assert origin["fingerprint"] == training_fingerprint(train_config) is not None
    assert origin["seed"] == train_config["seed"]
    assert origin["libraries"]["torch"].split("+")[0] == torch.__version__.split("+")[0]
    assert set(origin["code"]) == {"yoloz", "commit", "dirty"}

    predictions = json.loads((out / "predictions.json").read_text())
    num_images = on_disk["num_images"]
    assert num_images >= 1 and len(predictions) > 0
    assert {p["image_id"] for p in predictions} <= set(range(num_images))
    for p in predictions[:50]:
        assert set(p) == {"image_id", "category_id", "bbox", "score", "file_name"}
        assert 0 <= p["category_id"] < 4 and len(p["bbox"]) == 4 and p["bbox"][2] >= 0
    per_image = np.bincount([p["image_id"] for p in predictions])
    assert per_image.max() <= 300  # max_det of the evaluation NMS

    with (out / "metrics.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [r["class"] for r in rows] == ["all", "subset", *CONE_NAMES]
    assert float(rows[0]["map50"]) == pytest.approx(metrics["map50"], abs=1e-6)
    assert int(rows[0]["labels"]) == sum(v["num_gt"] for v in metrics["per_class"].values())

    for name in ("pr_curves.png", "map50_by_size.png", "confusion_matrix.png", "F1_curve.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    n_batches = min(3, len(list(out.glob("val_batch*_labels.jpg"))))
    assert n_batches >= 1 and (out / "val_batch0_pred.jpg").is_file()
    assert set(on_disk["files"]) == {
        "results.json",
        "predictions.json",
        "metrics.csv",
        "pr_curves.png",
        "map50_by_size.png",
        "confusion_matrix.png",
        "F1_curve.png",
        "P_curve.png",
        "R_curve.png",
        *(f"val_batch{i}_{kind}.jpg" for i in range(n_batches) for kind in ("labels", "pred")),
    }


def test_command_line_with_data_file(trained_run, tmp_path):
    run_dir = tmp_path / "cli"
    data_yaml = trained_run.parent / "test_cmd_data" / "data.yaml"
    args = [f"{k}={v}" for k, v in FAST.items()]
    done = subprocess.run(
        [
            "yoloz-test",
            f"ckpt={trained_run / 'best.ckpt'}",
            f"data={data_yaml}",
            "class_subset=[orange]",
            "latency.channels_last=true",
            f"hydra.run.dir={run_dir}",
            *args,
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    output = done.stdout + done.stderr
    assert done.returncode == 0, output
    assert "Test results" in output and "subset: orange" in output and "Latency" in output
    for name in ("results.json", "predictions.json", "metrics.csv", "pr_curves.png"):
        assert (run_dir / name).is_file(), name
    results = json.loads((run_dir / "results.json").read_text())
    assert results["class_subset"] == ["orange"]
    assert json.dumps(results).count('"memory_format": "channels_last"') == 1


def _reported(cfg, capsys) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exit_info:
        report_errors(evaluate)(cfg)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error")]
    assert len(lines) == 1 and "Traceback" not in err, err
    return exit_info.value.code, lines[0]


def test_user_errors_are_one_line(trained_run, tmp_path, capsys):
    out = {"paths.output_dir": tmp_path / "o"}
    code, line = _reported(make_cfg(ckpt=tmp_path / "missing.ckpt", **out), capsys)
    assert code == 2 and "missing.ckpt: checkpoint file not found" in line
    plain = tmp_path / "weights.pt"
    torch.save({"conv.weight": torch.zeros(2, 2)}, plain)
    code, line = _reported(make_cfg(ckpt=plain, **out), capsys)
    assert code == 2 and "not a Lightning checkpoint" in line
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"\x00" * 100)
    code, line = _reported(make_cfg(ckpt=junk, **out), capsys)
    assert code == 2 and "not a PyTorch zip archive" in line
    code, line = _reported(make_cfg(**out), capsys)
    assert code == 2 and "ckpt is required" in line

    other = tmp_path / "other"
    shutil.copytree(trained_run.parent / "test_cmd_data" / "images", other / "images")
    shutil.copytree(trained_run.parent / "test_cmd_data" / "labels", other / "labels")
    (other / "data.yaml").write_text(
        f"path: {other}\ntrain: images/train\nval: images/val\ntest: images/test\n"
        "names: [car, person, bike, bus]\n"
    )
    code, line = _reported(
        make_cfg(
            ckpt=trained_run / "best.ckpt", data="yolo", **{"data.path": other / "data.yaml"}, **out
        ),
        capsys,
    )
    assert code == 2 and "differ from the checkpoint's" in line and "car" in line

    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "best.ckpt").write_bytes((trained_run / "best.ckpt").read_bytes())
    code, line = _reported(
        make_cfg(ckpt=moved / "best.ckpt", class_subset="[white]", **out), capsys
    )
    # Without config.yaml the checkpoint's cone classes select the synthetic set; the bad
    # subset name is reported before anything runs.
    assert code == 2 and "class_subset names ['white']" in line


def test_predictions_match_pycocotools(trained_run, tmp_path, monkeypatch):
    """predictions.json holds what was evaluated: pycocotools on it gives the reported mAP.

    The model's test step is replaced by a near-perfect detector (each ground-truth box
    shifted by one pixel, plus a low-scoring false alarm) so the numbers are not all zero.
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    from yoloz.data.datamodule import YoloDataModule
    from yoloz.module import YoloZModule

    original_step = YoloZModule.test_step

    def near_perfect_step(self, batch, batch_idx):
        out = original_step(self, batch, batch_idx)
        preds = []
        for target in out["target"]:
            n = len(target["boxes"])
            boxes = torch.cat([target["boxes"] + 1.0, torch.tensor([[0.0, 0.0, 30.0, 30.0]])])
            scores = torch.cat([torch.linspace(0.9, 0.5, n), torch.tensor([0.2])])
            labels = torch.cat([target["labels"], torch.tensor([0])])
            preds.append({"boxes": boxes, "scores": scores, "labels": labels})
        return {"preds": preds, "target": out["target"]}

    monkeypatch.setattr(YoloZModule, "test_step", near_perfect_step)
    out = tmp_path / "coco"
    results = evaluate(
        make_cfg(ckpt=trained_run / "best.ckpt", **{"paths.output_dir": out}, **FAST)
    )
    data_yaml = trained_run.parent / "test_cmd_data" / "data.yaml"
    index = YoloDataModule(data=data_yaml, img_size=64, stride=32, progress=False).split_index(
        "test"
    )
    images, annotations = [], []
    for image_id, ((h, w), labels) in enumerate(zip(index.shapes, index.labels, strict=True)):
        images.append({"id": image_id, "height": int(h), "width": int(w)})
        for cls, cx, cy, bw, bh in labels.tolist():
            box = [(cx - bw / 2) * w, (cy - bh / 2) * h, bw * w, bh * h]
            annotations.append(
                {
                    "id": len(annotations) + 1,
                    "image_id": image_id,
                    "category_id": int(cls),
                    "bbox": box,
                    "area": box[2] * box[3],
                    "iscrowd": 0,
                }
            )
    gt = COCO()
    gt.dataset = {
        "images": images,
        "annotations": annotations,
        "categories": [{"id": i, "name": n} for i, n in enumerate(CONE_NAMES)],
    }
    gt.createIndex()
    records = json.loads((out / "predictions.json").read_text())
    paths = {str(p) for p in index.image_files}
    assert records and all(r["file_name"] in paths for r in records)
    dt = gt.loadRes(str(out / "predictions.json"))
    evaluator = COCOeval(gt, dt, "bbox")
    evaluator.evaluate()
    evaluator.accumulate()
    evaluator.summarize()
    metrics = results["metrics"]
    assert evaluator.stats[0] == pytest.approx(metrics["map"], abs=1e-3)
    assert evaluator.stats[1] == pytest.approx(metrics["map50"], abs=1e-3)
    assert evaluator.stats[8] == pytest.approx(metrics["mar_100"], abs=1e-3)
    assert results["num_images"] == len(images)
    # One-pixel shifts cost the tiniest boxes their match; most still count.
    assert metrics["map50"] > 0.5 and 0.1 < metrics["map"] < metrics["map50"]


def test_testing_leaves_the_trained_hyperparameters_alone(trained_run):
    from yoloz.tasks.test import tested_module

    ckpt = trained_run / "best.ckpt"
    stored = torch.load(ckpt, map_location="cpu", weights_only=True)["hyper_parameters"]
    cfg = make_cfg(ckpt=ckpt, img_size=96, **FAST)
    module, _ = tested_module(cfg, {"conf_thres": 0.2, "max_det": 7})
    assert module.hparams.img_size == stored["img_size"] != 96
    assert dict(module.hparams.eval_cfg) == dict(stored["eval_cfg"])
    assert module.eval_img_size == 96
    assert module.eval_settings.conf_thres == 0.2 and module.eval_settings.max_det == 7
    assert module.eval_settings.iou_thres == stored["eval_cfg"]["iou_thres"]


def test_the_plain_test_refuses_slicing_and_names_the_sliced_one(trained_run):
    from yoloz.errors import ConfigError

    cfg = make_cfg(ckpt=trained_run / "best.ckpt", **{"slice.enabled": True}, **FAST)
    with pytest.raises(ConfigError, match="evaluate_sliced"):
        evaluate(cfg)


def test_a_standalone_test_shows_the_trainings_kind_of_bar(trained_run, tmp_path, monkeypatch):
    import lightning as L

    from yoloz.callbacks import EpochProgressBar
    from yoloz.tasks import test as test_task

    bars = []

    class RecordingTrainer(L.Trainer):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            bars.append(self.progress_bar_callback)

    monkeypatch.setattr(test_task.L, "Trainer", RecordingTrainer)
    cfg = make_cfg(ckpt=trained_run / "best.ckpt", **{"paths.output_dir": tmp_path}, **FAST)
    evaluate(cfg)
    assert len(bars) == 1 and type(bars[0]) is EpochProgressBar  # not Lightning's rich default
    cfg = make_cfg(
        ckpt=trained_run / "best.ckpt",
        **{"paths.output_dir": tmp_path / "quiet", "trainer.enable_progress_bar": False},
        **FAST,
    )
    evaluate(cfg)
    assert bars[1] is None


def test_the_tests_callbacks_come_from_its_config():
    from yoloz.callbacks import (
        LatencyCallback,
        SizeBinnedMAPCallback,
        TestBatchPlot,
        TestOutputsCallback,
    )
    from yoloz.registry import CALLBACKS
    from yoloz.tasks.build import instantiate_group

    cfg = make_cfg(
        **{"paths.output_dir": "/tmp/out", "latency.warmup": 4, "class_subset": "[blue]"}
    )
    built = instantiate_group(cfg.callbacks, CALLBACKS)
    assert [type(c) for c in built] == [
        SizeBinnedMAPCallback,
        LatencyCallback,
        TestOutputsCallback,
        TestBatchPlot,
    ]
    map_cb, latency, outputs, mosaics = built
    assert map_cb.class_subset == ["blue"] and map_cb.area_edges == (1024.0, 9216.0)
    assert str(map_cb.plot_dir) == "/tmp/out" and map_cb.confusion_settings.conf_thres == 0.25
    assert (latency.warmup, latency.num_images, latency.nms) == (4, 100, None)
    assert str(outputs.out_dir) == str(mosaics.dirpath) == "/tmp/out"
    assert mosaics.num_batches == 3
    quiet = make_cfg(**{"paths.output_dir": "/tmp/out", "plots": False})
    map_cb, *_, mosaics = instantiate_group(quiet.callbacks, CALLBACKS)
    assert map_cb.plot_dir is None and mosaics.num_batches == 0
    from yoloz.errors import ConfigError

    unclear = make_cfg(**{"paths.output_dir": "/tmp/out", "plots": "maybe"})
    with pytest.raises(ConfigError, match="'size_binned_map'.*true or false first, got 'maybe'"):
        instantiate_group(unclear.callbacks, CALLBACKS)


def test_a_test_callback_is_dropped_or_added_from_the_command_line(
    trained_run, tmp_path, monkeypatch
):
    import lightning as L
    from lightning.pytorch.callbacks import Timer

    from yoloz.callbacks import LatencyCallback, TestBatchPlot
    from yoloz.tasks import test as test_task

    seen = []

    class RecordingTrainer(L.Trainer):
        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            seen.extend(type(c) for c in self.callbacks)

    monkeypatch.setattr(test_task.L, "Trainer", RecordingTrainer)
    out = tmp_path / "out"
    cfg = make_cfg(
        "~callbacks.latency",
        "~callbacks.test_batch_plot",
        "+callbacks.timer._target_=lightning.pytorch.callbacks.Timer",
        ckpt=trained_run / "best.ckpt",
        **{"paths.output_dir": out, "workers": 0},
    )
    results = evaluate(cfg)
    assert Timer in seen and LatencyCallback not in seen and TestBatchPlot not in seen
    assert results["latency"] == {} and results["latency_ms"] is None
    assert not list(out.glob("val_batch*"))
    assert {"results.json", "predictions.json", "metrics.csv"} <= set(results["files"])
    assert "pr_curves.png" in results["files"]


def test_a_test_without_its_map_callback_is_a_one_line_error(trained_run, tmp_path, capsys):
    cfg = make_cfg(
        "~callbacks.size_binned_map",
        ckpt=trained_run / "best.ckpt",
        **{"paths.output_dir": tmp_path / "o"},
    )
    code, line = _reported(cfg, capsys)
    assert code == 2 and "callbacks.size_binned_map" in line


def test_the_callbacks_group_is_named_with_its_node(run_command):
    from yoloz.config import compose as compose_command
    from yoloz.errors import ConfigError

    common = ["ckpt=x", "paths.output_dir=/tmp/out"]
    cfg = compose_command("test", [*common, "test_callbacks@callbacks=default"])
    assert list(cfg.callbacks) == ["size_binned_map", "latency", "test_outputs", "test_batch_plot"]
    with pytest.raises(ConfigError, match=re.escape("choose it as test_callbacks@callbacks=")):
        compose_command("test", [*common, "test_callbacks=default"])
    status, _, err = run_command("yoloz-test", "ckpt=x", "callbacks.latency.num_imags=3")
    assert status == 2 and "did you mean callbacks.latency.num_images?" in err
