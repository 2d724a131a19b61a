"""Importing YOLOv5 checkpoints: inert unpickling, the layer mapping, outputs equal the source."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import yoloz
from yoloz.checkpoint import inert_load
from yoloz.errors import CheckpointError, ConfigError
from yoloz.inference import Predictor
from yoloz.loading import convert_yolov5, load_for_inference, load_module, main
from yoloz.models import import_yolov5, init_from, read_yolov5
from yoloz.models.yolov5_import import YOLOV5_LAYERS, class_names_of, is_yolov5_checkpoint

# A Python with the upstream `yolov5` package (e.g. the `ref/` environment of the README's latency
# section); default: this interpreter.
REFVENV_PYTHON = Path(os.environ.get("YOLOZ_REFERENCE_PYTHON", sys.executable)).absolute()
FIND_SPEC = "import importlib.util, sys; sys.exit(importlib.util.find_spec('yolov5') is None)"


def _randomize(model: nn.Module, seed: int = 0) -> None:
    """Random weights and BatchNorm statistics, so every tensor matters for the outputs."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.running_mean.copy_(torch.randn(module.num_features, generator=generator))
                module.running_var.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
                module.weight.copy_(torch.rand(module.num_features, generator=generator) + 0.5)
                module.bias.copy_(torch.randn(module.num_features, generator=generator) * 0.1)


def _yolov5_names(model: yoloz.models.Detector) -> dict[str, torch.Tensor]:
    """Our tensors under YOLOv5's names (``model.<layer>.<same suffix>``)."""
    state = {}
    for key, value in model.state_dict().items():
        if key in ("head.anchors", "head.stride"):
            continue
        for index, prefix in YOLOV5_LAYERS.items():
            if key.startswith(prefix + "."):
                state[f"model.{index}.{key[len(prefix) + 1 :]}"] = value.clone()
    return state


def _stand_in_modules() -> dict[str, types.ModuleType]:
    """Modules ``models.yolo`` and ``models.common`` with classes named as ultralytics' are."""
    common = types.ModuleType("models.common")
    yolo = types.ModuleType("models.yolo")
    package = types.ModuleType("models")
    for name in ("Conv", "C3", "Bottleneck", "SPPF", "Concat"):
        setattr(common, name, type(name, (nn.Module,), {"__module__": "models.common"}))
    for name in ("Detect", "DetectionModel"):
        setattr(yolo, name, type(name, (nn.Module,), {"__module__": "models.yolo"}))
    package.common, package.yolo = common, yolo
    return {"models": package, "models.common": common, "models.yolo": yolo}


def _module_tree(
    cls: type, state: dict[str, torch.Tensor], prefix: str, modules: dict[str, types.ModuleType]
) -> nn.Module:
    """An ``nn.Module`` of class ``cls`` holding the tensors under ``prefix``, nested as YOLOv5."""
    root = cls()
    for key, value in state.items():
        if not key.startswith(prefix):
            continue
        *path, leaf = key[len(prefix) :].split(".")
        node = root
        for depth, part in enumerate(path):
            if part not in node._modules:
                child_name = path[depth + 1] if depth + 1 < len(path) else leaf
                if part in ("conv", "cv1", "cv2", "cv3") and child_name in ("conv", "bn"):
                    child = modules["models.common"].Conv()
                elif part == "conv":
                    child = nn.Conv2d(1, 1, 1, bias=False)
                elif part == "bn":
                    child = nn.BatchNorm2d(1)
                elif part == "m":
                    child = nn.Sequential()
                elif part.isdigit() and path[depth - 1] == "m" and child_name == "cv1":
                    child = modules["models.common"].Bottleneck()
                else:
                    child = nn.Conv2d(1, 1, 1, bias=False)
                if isinstance(child, modules["models.common"].Conv):
                    child.act = nn.SiLU()
                node.add_module(part, child)
            node = node._modules[part]
        if isinstance(node, nn.BatchNorm2d) and leaf == "num_batches_tracked":
            node.num_batches_tracked = value
        elif leaf in ("weight", "bias"):
            node._parameters[leaf] = nn.Parameter(value, requires_grad=True)
        else:
            node._buffers[leaf] = value
    return root


def write_yolov5_file(
    path: Path, model: yoloz.models.Detector, monkeypatch, class_names: object = None
) -> None:
    """Saves ``model``'s weights as YOLOv5 saves a checkpoint: ``{'model': Model, ...}``.

    ``class_names`` is the model's ``names`` (default ``["class0", ...]``).
    """
    state = _yolov5_names(model)
    modules = _stand_in_modules()
    common, yolo = modules["models.common"], modules["models.yolo"]
    layers = nn.Sequential()
    for index in range(25):
        prefix = f"model.{index}."
        if index == 24:
            detect = _module_tree(yolo.Detect, state, prefix, modules)
            strides = torch.tensor([8.0, 16.0, 32.0])
            detect.register_buffer("anchors", model.anchors.detach() / strides.view(-1, 1, 1))
            detect.stride, detect.nc, detect.na, detect.nl = strides, model.num_classes, 3, 3
            detect.grid, detect.anchor_grid = [torch.empty(0)] * 3, [torch.empty(0)] * 3
            layers.add_module(str(index), detect)
        elif index in YOLOV5_LAYERS:
            names = {key[len(prefix) :].split(".")[0] for key in state if key.startswith(prefix)}
            cls = common.C3 if "cv3" in names else common.SPPF if index == 9 else common.Conv
            layer = _module_tree(cls, state, prefix, modules)
            if cls is common.SPPF:
                layer.m = nn.MaxPool2d(5, 1, 2)
            if cls is common.Conv:
                layer.act = nn.SiLU()
            layers.add_module(str(index), layer)
        elif index in (11, 15):
            layers.add_module(str(index), nn.Upsample(scale_factor=2.0, mode="nearest"))
        else:
            layers.add_module(str(index), common.Concat())
    source = yolo.DetectionModel()
    source.model = layers
    default = [f"class{i}" for i in range(model.num_classes)]
    source.names = default if class_names is None else class_names
    source.stride = torch.tensor([8.0, 16.0, 32.0])
    source.yaml = {"nc": model.num_classes, "depth_multiple": 0.33}
    with monkeypatch.context() as patch:
        for name, module in modules.items():
            patch.setitem(sys.modules, name, module)
        ckpt = {
            "epoch": 12,
            "best_fitness": np.float64(0.5),  # unstripped YOLOv5 runs keep these
            "model": source,
            "ema": source,
            "updates": 100,
            "optimizer": None,
            "opt": {
                "weights": "yolov5n.pt",
                "save_dir": Path("runs/train/exp"),
                "epochs": 3,
                "imgsz": 96,
            },
        }
        torch.save(ckpt, path)


@pytest.fixture(scope="module")
def source_model() -> yoloz.models.Detector:
    model = yoloz.build_model("yolov5_n", num_classes=3)
    _randomize(model)
    model.set_anchors(model.anchors * 1.25)
    return model.eval()


def test_synthetic_yolov5_file_imports_with_equal_outputs(tmp_path, monkeypatch, source_model):
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source_model, monkeypatch)
    info = read_yolov5(path)
    assert (info.preset, info.num_classes, info.epoch) == ("yolov5_n", 3, 12)
    assert info.names == ["class0", "class1", "class2"] and info.img_size == 96
    imported = import_yolov5(path)
    assert imported.config["name"] == "yolov5_n"
    assert imported.class_names == ["class0", "class1", "class2"]
    assert Predictor(imported, img_size=96).class_names == ["class0", "class1", "class2"]
    assert torch.allclose(imported.anchors, source_model.anchors)
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.allclose(imported(images), source_model(images), atol=1e-5)


def test_reading_never_imports_the_pickled_modules(tmp_path, monkeypatch, source_model):
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source_model, monkeypatch)
    ckpt = inert_load(path, ("models", "numpy", "pathlib"))
    model = ckpt["model"]
    assert type(model).__module__ == "models.yolo" and not isinstance(model, nn.Module)
    assert "models.yolo" not in sys.modules


def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "ran"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    path = tmp_path / "evil.pt"
    torch.save({"model": Exploit(), "epoch": -1}, path)
    with pytest.raises(CheckpointError, match="refused"):
        import_yolov5(path)
    with pytest.raises(CheckpointError, match="refused"):
        init_from(yoloz.build_model("yolov5_n", num_classes=3), path)
    assert not marker.exists()


def test_not_a_yolov5_model_is_a_clear_error(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"model": nn.Sequential(nn.Conv2d(3, 8, 3))}, path)
    with pytest.raises(CheckpointError, match="not a YOLOv5 checkpoint"):
        import_yolov5(path)


REFERENCE_SCRIPT = """
import pathlib, sys, torch, yolov5
from yolov5.models.yolo import Model
torch.manual_seed(0)
model = Model(str(pathlib.Path(yolov5.__file__).parent / "models" / "yolov5n.yaml"), nc=3)
model.names = {0: "car", 1: "person", 2: "bike"}  # as YOLOv5 v7 stores them
for m in model.modules():
    if isinstance(m, torch.nn.BatchNorm2d):
        m.running_mean.normal_(); m.running_var.uniform_(0.5, 1.5)
model.eval()
x = torch.rand(1, 3, 64, 64)
with torch.no_grad():
    y = model(x)[0]
out = pathlib.Path(sys.argv[1])
torch.save({"model": model, "epoch": -1, "ema": None}, out / "yolov5n.pt")
torch.save({"x": x, "y": y}, out / "io.pt")
"""


def _reference_available() -> bool:
    if not REFVENV_PYTHON.is_file():
        return False
    probe = [str(REFVENV_PYTHON), "-c", FIND_SPEC]
    try:
        return subprocess.run(probe, capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def test_reference_yolov5_checkpoint_imports_with_equal_outputs(tmp_path):
    if not _reference_available():
        pytest.skip(f"no yolov5 package for {REFVENV_PYTHON} (set YOLOZ_REFERENCE_PYTHON)")
    script = tmp_path / "make_reference.py"
    script.write_text(REFERENCE_SCRIPT)
    subprocess.run(
        [str(REFVENV_PYTHON), str(script), str(tmp_path)],
        check=True,
        capture_output=True,
        timeout=120,
        cwd=tmp_path,
    )
    reference = torch.load(tmp_path / "io.pt", weights_only=True)
    source = tmp_path / "yolov5n.pt"
    assert is_yolov5_checkpoint(source)
    model = import_yolov5(source)
    assert (model.config["name"], model.num_classes) == ("yolov5_n", 3)
    assert model.class_names == ["car", "person", "bike"]
    with torch.no_grad():
        assert torch.allclose(model(reference["x"]), reference["y"], atol=1e-4)
    with pytest.raises(CheckpointError, match="a YOLOv5 checkpoint, not a yoloz one"):
        load_module(source)
    module, converted = load_for_inference(convert_yolov5(source), fuse=False)
    assert module.hparams.class_names == ["car", "person", "bike"]
    with torch.no_grad():
        assert torch.allclose(converted(reference["x"]), reference["y"], atol=1e-4)


def test_init_from_a_yolov5_file(tmp_path, monkeypatch):
    source = yoloz.build_model("yolov5_n", num_classes=80).eval()
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source, monkeypatch)
    model = yoloz.build_model("yolov5_n", num_classes=2)
    report = init_from(model, path)
    assert report.kind == "YOLOv5 yolov5_n" and report.anchors and len(report.skipped) == 6
    key = "neck.bottom_up.p5.cv3.conv.weight"
    assert torch.equal(model.state_dict()[key], source.state_dict()[key])


def test_init_from_a_yolov5_file_into_another_architecture_warns(
    tmp_path, monkeypatch, source_model, caplog
):
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source_model, monkeypatch)
    with caplog.at_level(logging.INFO, logger="yoloz"):
        report = init_from(yoloz.build_model("yoloz_n", num_classes=3), path)
    record = next(r for r in caplog.records if "init_from" in r.getMessage())
    assert record.levelno == logging.WARNING and report.loaded < report.total / 2
    assert "model=yolov5_n loads it all" in record.getMessage()


def test_class_names_of_lists_and_index_dicts():
    assert class_names_of(["a", "b"], 2) == ["a", "b"]
    assert class_names_of({1: "b", 0: "a"}, 2) == ["a", "b"]
    assert class_names_of({"0": "a", "1": "b"}, 2) == ["a", "b"]
    assert class_names_of(["a"], 2) == [] and class_names_of({0: "a", 2: "c"}, 2) == []
    assert class_names_of(None, 2) == [] and class_names_of("ab", 2) == []


def test_dict_names_are_kept_and_missing_names_become_indices(tmp_path, monkeypatch, source_model):
    path = tmp_path / "dict.pt"
    write_yolov5_file(path, source_model, monkeypatch, class_names={2: "c", 0: "a", 1: "b"})
    assert import_yolov5(path).class_names == ["a", "b", "c"]
    write_yolov5_file(path, source_model, monkeypatch, class_names=[])
    assert import_yolov5(path).class_names == ["0", "1", "2"]


def test_yolov5_files_are_told_apart_without_unpickling(
    tmp_path, monkeypatch, source_model, untrained_checkpoint
):
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source_model, monkeypatch)
    assert is_yolov5_checkpoint(path)
    assert not is_yolov5_checkpoint(untrained_checkpoint(tmp_path / "yoloz"))
    plain = tmp_path / "plain.pt"
    torch.save({"model": nn.Sequential(nn.Conv2d(3, 8, 3))}, plain)
    random_bytes = tmp_path / "random.pt"
    random_bytes.write_bytes(np.random.default_rng(0).bytes(1024))
    for other in (plain, random_bytes, tmp_path / "missing.pt", tmp_path):
        assert not is_yolov5_checkpoint(other), other
    marker = tmp_path / "ran"

    class Exploit:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pt"
    torch.save({"model": Exploit()}, evil)
    assert not is_yolov5_checkpoint(evil) and not marker.exists()


def test_loading_a_yolov5_file_says_what_it_is_and_the_ways_in(tmp_path, monkeypatch, source_model):
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source_model, monkeypatch)
    with pytest.raises(CheckpointError) as error:
        load_module(path)
    message = str(error.value)
    assert "\n" not in message and message.startswith(f"{path}: a YOLOv5 checkpoint")
    assert (
        f"python -m yoloz.loading {path}" in message and str(tmp_path / "yolov5n.ckpt") in message
    )
    assert f"yoloz-train model=yolov5_n init_from={path}" in message
    with pytest.raises(CheckpointError, match="a YOLOv5 checkpoint, not a yoloz one"):
        yoloz.Predictor(path)


def test_a_yolov5_model_yoloz_cannot_import_is_named_too(tmp_path, monkeypatch):
    modules = _stand_in_modules()
    source = modules["models.yolo"].DetectionModel()
    source.model = nn.Sequential(modules["models.common"].Conv())
    path = tmp_path / "yolov5s6.pt"
    with monkeypatch.context() as patch:
        for name, module in modules.items():
            patch.setitem(sys.modules, name, module)
        torch.save({"model": source, "epoch": -1}, path)
    with pytest.raises(CheckpointError) as error:
        load_module(path)
    message = str(error.value)
    assert message.startswith(f"{path}: a YOLOv5 checkpoint, not a yoloz one, and not one yoloz")
    assert "1 layers; only the P3-P5 detection models" in message


def test_commands_name_a_yolov5_file_in_one_line(tmp_path, monkeypatch, source_model):
    import shutil
    import subprocess

    import cv2

    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(path, source_model, monkeypatch)
    image = tmp_path / "image.jpg"
    cv2.imwrite(str(image), np.zeros((64, 64, 3), np.uint8))
    for command, args in (
        ("yoloz-detect", [f"ckpt={path}", f"source={image}"]),
        ("yoloz-test", [f"ckpt={path}"]),
        ("yoloz-export", [f"ckpt={path}"]),
    ):
        # through the console script, in its own process: what a user runs
        script = shutil.which(command)
        assert script is not None, command
        done = subprocess.run(
            [script, *args], cwd=tmp_path, capture_output=True, text=True, timeout=300
        )
        status, err = done.returncode, done.stderr
        lines = err.strip().splitlines()
        assert status == 2 and lines[-1].startswith(f"error: {path}: a YOLOv5 checkpoint"), err
        assert "init_from=" in lines[-1] and "python -m yoloz.loading" in lines[-1]


def test_a_converted_checkpoint_predicts_with_the_file_s_names_and_outputs(
    tmp_path, monkeypatch, source_model, capsys
):
    path = tmp_path / "yolov5n.pt"
    write_yolov5_file(
        path, source_model, monkeypatch, class_names={0: "car", 1: "person", 2: "bike"}
    )
    assert main([str(path)]) == tmp_path / "yolov5n.ckpt"
    assert f"converted {path} -> {tmp_path / 'yolov5n.ckpt'}" in capsys.readouterr().out
    ckpt = torch.load(tmp_path / "yolov5n.ckpt", weights_only=True)
    assert ckpt["converted_from"] == {"path": str(path), "format": "YOLOv5", "preset": "yolov5_n"}
    module = load_module(tmp_path / "yolov5n.ckpt")
    assert module.hparams.img_size == 96 and module.hparams.num_classes == 3
    images = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        assert torch.allclose(module.eval_model(images), source_model(images), atol=1e-5)
    predictor = yoloz.Predictor(tmp_path / "yolov5n.ckpt", device="cpu", conf_thres=0.0)
    assert predictor.class_names == ["car", "person", "bike"] and predictor.img_size == 96
    detections = predictor(np.full((64, 96, 3), 127, np.uint8))
    assert len(detections.names) and set(detections.names) <= {"car", "person", "bike"}
    with pytest.raises(ConfigError, match="exists already"):
        convert_yolov5(path)
    other = convert_yolov5(path, tmp_path / "out" / "v5.ckpt")
    assert other.is_file() and convert_yolov5(path, other, overwrite=True) == other
    with pytest.raises(ConfigError, match="would replace its source"):
        convert_yolov5(path, path)
