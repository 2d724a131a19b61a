"""Exported models in yoloz-test, yoloz-detect and the Predictor give the eager model's results."""

import json
import subprocess
import sys

import numpy as np
import pytest
from hydra import compose, initialize_config_module

from yoloz.config import register_resolvers
from yoloz.errors import ConfigError
from yoloz.export import export
from yoloz.tasks.test import evaluate

pytest.importorskip("onnxruntime")

FAST = {"latency.num_images": 3, "latency.warmup": 1, "workers": 0, "plots": "false"}


def _test_cfg(**values):
    register_resolvers()
    overrides = [f"{k}={v}" for k, v in values.items()]
    with initialize_config_module("yoloz.conf", version_base=None):
        return compose(config_name="test", overrides=overrides)


@pytest.fixture(scope="module")
def exported(trained_run, tmp_path_factory):
    """The trained run's best.ckpt as a dynamic-shape ONNX export."""
    out = tmp_path_factory.mktemp("runtime_eval") / "best_onnx"
    return export(ckpt=trained_run / "best.ckpt", dynamic=True, out=out)


def _predictions(folder):
    records = json.loads((folder / "predictions.json").read_text())
    return sorted(records, key=lambda r: (r["image_id"], -r["score"], r["bbox"]))


def test_onnxruntime_test_equals_torch(trained_run, exported, tmp_path):
    torch_out, onnx_out = tmp_path / "torch", tmp_path / "onnx"
    eager = evaluate(
        _test_cfg(ckpt=trained_run / "best.ckpt", **{"paths.output_dir": torch_out}, **FAST)
    )
    runtime = evaluate(
        _test_cfg(
            backend="onnxruntime",
            model_file=exported.folder,
            **{"paths.output_dir": onnx_out},
            **FAST,
        )
    )
    assert runtime["backend"] == "onnxruntime" and runtime["precision"] == "fp32"
    assert runtime["model"] == "yolov5_n" and runtime["params"] == eager["params"]
    assert runtime["latency"]["backend"] == "onnxruntime"
    assert runtime["config"]["data"] == eager["config"]["data"]  # the run's own dataset
    for key in ("map", "map50", "map50_small", "map50_subset", "map50_small_input"):
        assert runtime["metrics"][key] == pytest.approx(eager["metrics"][key], abs=1e-4), key
    ours, theirs = _predictions(onnx_out), _predictions(torch_out)
    assert len(ours) == len(theirs) > 0
    for a, b in zip(ours, theirs, strict=True):
        assert a["image_id"] == b["image_id"] and a["category_id"] == b["category_id"]
        np.testing.assert_allclose(a["bbox"], b["bbox"], atol=2e-3)  # rounded to 1e-3 px
        assert abs(a["score"] - b["score"]) <= 1e-4


def test_runtime_test_errors(exported, trained_run, tmp_path):
    out = {"paths.output_dir": tmp_path}
    with pytest.raises(ConfigError, match="pass model_file=PATH"):
        evaluate(_test_cfg(backend="onnxruntime", ckpt=trained_run / "best.ckpt", **out, **FAST))
    with pytest.raises(ConfigError, match="backend=torchscript runs torchscript"):
        evaluate(_test_cfg(backend="torchscript", model_file=exported.folder, **out, **FAST))
    with pytest.raises(ConfigError, match="name its runtime"):
        evaluate(_test_cfg(model_file=exported.folder, **out, **FAST))


def test_predictor_and_detect_with_a_runtime(trained_run, exported, tmp_path):
    from yoloz import Predictor

    images = sorted((trained_run.parent / "test_cmd_data" / "images" / "test").glob("*.jpg"))
    eager = Predictor(trained_run / "best.ckpt", device="cpu", conf_thres=0.01)
    onnx = Predictor(exported.folder, conf_thres=0.01)
    assert onnx.class_names == eager.class_names and onnx.img_size == eager.img_size == 64
    for a, b in zip(onnx([str(p) for p in images]), eager([str(p) for p in images]), strict=True):
        assert a.labels.tolist() == b.labels.tolist()
        np.testing.assert_allclose(a.boxes.numpy(), b.boxes.numpy(), atol=1e-3)
        np.testing.assert_allclose(a.scores.numpy(), b.scores.numpy(), atol=1e-4)
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "yoloz.cli.detect",
            f"ckpt={exported.folder}",
            f"source={images[0]}",
            f"out_dir={tmp_path / 'det'}",
            "conf_thres=0.01",
            f"hydra.run.dir={tmp_path / 'h'}",
        ],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    records = json.loads((tmp_path / "det" / "detections.json").read_text())
    assert records["checkpoint"] == str(exported.folder)
