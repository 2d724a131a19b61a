import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import yaml

from yoloz.errors import ConfigError
from yoloz.export import export, load_runtime
from yoloz.export.metadata import METADATA_FILE, read_metadata
from yoloz.settings import NMSSettings

onnxruntime = pytest.importorskip("onnxruntime")


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "yoloz.cli.export", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
    )


@pytest.fixture(scope="module")
def dynamic_onnx(tmp_path_factory):
    """An untrained yolov5_n exported to ONNX with dynamic batch and shape, at 128 px."""
    torch.manual_seed(0)
    out = tmp_path_factory.mktemp("exports") / "n_dynamic"
    return export(model="yolov5_n", img_size=128, dynamic=True, out=out)


def test_metadata_describes_the_export(dynamic_onnx):
    meta = yaml.safe_load((dynamic_onnx.folder / METADATA_FILE).read_text())
    assert meta["format"] == "onnx" and meta["model_file"] == "model.onnx"
    assert meta["class_names"] == ["yellow", "blue", "orange", "large_orange"]
    assert meta["strides"] == [8, 16, 32] and meta["size_divisibility"] == 32
    assert np.asarray(meta["anchors"]).shape == (3, 3, 2)
    assert meta["input_shape"] == [None, 3, None, None] and meta["dynamic"] is True
    assert meta["precision"] == "fp32" and meta["nms"] is False
    assert meta["params"] == 1_769_329  # yolov5_n, 4 classes, as results.json counts (unfused)
    assert meta["letterbox"]["fill"] == 114
    assert meta["thresholds"]["eval"]["iou_thres"] == 0.6
    assert meta["check"]["passed"] is True and meta["check"]["max_rel_diff"] <= 1e-4
    assert meta["source"] == {"checkpoint": None, "sha256": None, "preset": "yolov5_n"}


def test_dynamic_onnx_equals_pytorch_at_other_shapes(dynamic_onnx):
    from yoloz.export.exporter import _load_source  # noqa: PLC2701 - the reference model of the test

    runtime = load_runtime(dynamic_onnx.folder)
    assert runtime.fixed_hw is None and runtime.fixed_batch is None
    torch.manual_seed(0)
    reference = _load_source(None, "yolov5_n", None).model
    onnx_model = load_runtime(dynamic_onnx.model_file)
    x = torch.rand(3, 3, 96, 160)
    got = onnx_model(x)
    assert got.shape == (3, 3 * (12 * 20 + 6 * 10 + 3 * 5), 9)
    # the exported weights are those of the reference model built with the same seed
    with torch.no_grad():
        expected = reference(x)
    torch.testing.assert_close(got, expected, atol=1e-3, rtol=1e-4)


def test_fixed_export_pads_smaller_inputs_and_chunks_batches(tmp_path):
    result = export(
        model="yolov5_n", img_size=128, dynamic=False, out=tmp_path / "fixed", check=False
    )
    runtime = load_runtime(result.folder)
    assert runtime.fixed_hw == (128, 128) and runtime.fixed_batch == 1
    x = torch.rand(2, 3, 96, 128)
    out = runtime(x)
    assert out.shape == (2, 3 * (16 * 16 + 8 * 8 + 4 * 4), 9)
    padded = torch.nn.functional.pad(x, (0, 0, 0, 32), value=114 / 255)
    torch.testing.assert_close(out, torch.cat([runtime(p[None]) for p in padded]))
    with pytest.raises(ValueError, match="exported for 128x128"):
        runtime(torch.rand(1, 3, 160, 128))


def test_fixed_export_checks_the_input_size_it_is_run_at(tmp_path):
    fixed = export(model="yolov5_n", img_size=128, dynamic=False, out=tmp_path, check=False)
    runtime = load_runtime(fixed.folder)
    # letterboxed into the fixed shape (Predictor): only the exported side
    assert runtime.input_size(None, letterbox=True) == 128
    assert runtime.input_size(128, letterbox=True) == 128
    with pytest.raises(ConfigError, match="exported for 128x128 inputs; leave img_size unset"):
        runtime.input_size(96, letterbox=True)
    # rectangular test batches padded up to it: any multiple of 32 that fits
    assert runtime.input_size(96, letterbox=False) == 96
    with pytest.raises(ConfigError, match="img_size=160 exceeds the 128x128 input"):
        runtime.input_size(160, letterbox=False)
    with pytest.raises(ConfigError, match="multiple of 32, got 100"):
        runtime.input_size(100, letterbox=False)


def test_dynamic_export_runs_at_any_multiple_of_its_stride(dynamic_onnx):
    runtime = load_runtime(dynamic_onnx.folder)
    assert runtime.input_size(None, letterbox=True) == 128  # the side it was exported at
    assert runtime.input_size(320, letterbox=True) == 320
    assert runtime.input_size(320, letterbox=False) == 320


@pytest.mark.parametrize("fmt", ["torchscript", "openvino"])
def test_other_formats_pass_their_self_check(tmp_path, fmt):
    if fmt == "openvino":
        pytest.importorskip("openvino")
    result = export(
        model="yolov5_n", img_size=96, format=fmt, dynamic=fmt == "torchscript", out=tmp_path
    )
    assert result.check["passed"] and result.check["max_rel_diff"] <= 1e-4
    assert (
        result.model_file.name == {"torchscript": "model.torchscript", "openvino": "model.xml"}[fmt]
    )
    assert not (tmp_path / "model.onnx").exists()  # the intermediate ONNX is removed
    runtime = load_runtime(tmp_path)
    assert runtime.backend == fmt
    assert runtime(torch.rand(1, 3, 96, 96)).shape == (1, 3 * (144 + 36 + 9), 9)


def test_int8_export_is_quantised_and_checked(tmp_path):
    import onnx

    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    data = generate_dataset(tmp_path / "data", SyntheticConfig(num_images=8, seed=1), 1, False)
    result = export(
        model="yolov5_n", img_size=128, int8=True, calib=data, calib_images=4, out=tmp_path / "q"
    )
    ops = {node.op_type for node in onnx.load(str(result.model_file)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    meta = result.metadata
    assert meta["precision"] == "int8" and meta["calibration"]["images"] == 4
    assert result.check["measure"] == "mean_prob_diff" and result.check["passed"]


def test_openvino_int8_export_uses_nncf_and_is_checked(tmp_path):
    pytest.importorskip("openvino")
    pytest.importorskip("nncf")
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

    data = generate_dataset(tmp_path / "data", SyntheticConfig(num_images=8, seed=2), 1, False)
    result = export(
        model="yolov5_n",
        img_size=128,
        format="openvino",
        int8=True,
        calib=data,
        calib_images=4,
        out=tmp_path / "ov",
    )
    assert result.model_file.name == "model.xml" and not (tmp_path / "ov" / "model.onnx").exists()
    assert "FakeQuantize" in result.model_file.read_text()
    meta = result.metadata
    assert meta["precision"] == "int8" and meta["calibration"]["method"].startswith("nncf")
    assert result.check["passed"] and load_runtime(result.folder).backend == "openvino"


def test_nms_in_the_graph_equals_yoloz_nms(trained_run, tmp_path):
    from yoloz import Predictor
    from yoloz.export import check_images, nms_disagreement
    from yoloz.loading import load_for_inference
    from yoloz.ops import non_max_suppression

    result = export(
        ckpt=trained_run / "best.ckpt", nms=True, conf_thres=0.001, max_det=40, out=tmp_path / "n"
    )
    meta = result.metadata
    assert meta["nms"] is True and meta["nms_settings"]["max_det"] == 40
    assert result.check["passed"] and result.check["max_rel_diff"] <= 1e-4
    runtime = load_runtime(result.folder, allow_nms=True)
    _, model = load_for_inference(trained_run / "best.ckpt")
    found = 0
    for image in check_images(None, (64, 64), model, dynamic=False):
        rows = runtime(image)[0]
        with torch.no_grad():
            expected = non_max_suppression(model(image), NMSSettings(0.001, 0.45, 40, False))[0]
        count = len(expected)
        found += count
        padded = torch.nn.functional.pad(expected, (0, 0, 0, 40 - count))
        unmatched, worst = nms_disagreement(rows, padded)  # equal scores may swap places
        assert unmatched <= 0.02 and worst <= 1e-3
        assert rows.shape == (40, 6) and not rows[count:].any()
    assert found > 0
    with pytest.raises(ConfigError, match="exported with nms=true"):
        Predictor(result.folder)


def test_nms_disagreement_ignores_the_order_of_ties():
    from yoloz.export import nms_disagreement

    a = torch.tensor([[0, 0, 10, 10, 0.5, 1], [20, 20, 30, 30, 0.5, 2], [0, 0, 0, 0, 0, 0]])
    assert nms_disagreement(a[[1, 0, 2]], a) == (0.0, 0.0)
    moved = a.clone()
    moved[1, :4] += 5
    assert nms_disagreement(moved, a)[0] == 0.5
    other_class = a.clone()
    other_class[0, 5] = 3
    assert nms_disagreement(other_class, a)[0] == 0.5
    assert nms_disagreement(torch.zeros(3, 6), a)[0] == 1.0
    assert nms_disagreement(torch.zeros(3, 6), torch.zeros(3, 6)) == (0.0, 0.0)


def test_the_check_fails_loudly_when_the_runtime_differs(tmp_path, monkeypatch):
    from yoloz.export import runtime as runtime_module

    original = runtime_module.OnnxRuntimeModel.forward
    monkeypatch.setattr(
        runtime_module.OnnxRuntimeModel, "forward", lambda self, x: original(self, x) * 1.01
    )
    with pytest.raises(ConfigError, match="self-check failed, max_rel_diff"):
        export(model="yolov5_n", img_size=64, out=tmp_path)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"format": "tflite"}, "unknown format 'tflite'"),
        ({"img_size": 100}, "multiple of 32"),
        ({"int8": True}, "int8=true needs calib="),
        ({"int8": True, "format": "torchscript"}, "int8=true works for format=onnx"),
        ({"half": True}, "needs device=cuda"),
        ({"nms": True, "dynamic": True}, "nms=true needs a fixed batch"),
        ({"nms": True, "int8": True, "calib": "x"}, "choose nms=true or int8=true"),
        ({"model": None}, "give ckpt=PATH"),
        ({"model": "yolov9_q"}, "unknown model 'yolov9_q'"),
    ],
)
def test_bad_options_are_one_line_errors(tmp_path, kwargs, message):
    kwargs = {"model": "yolov5_n", "img_size": 64, "out": tmp_path / "x", **kwargs}
    with pytest.raises(ConfigError, match=message):
        export(**kwargs)


def test_an_existing_export_is_kept(tmp_path, dynamic_onnx):
    with pytest.raises(ConfigError, match="holds an export already"):
        export(model="yolov5_n", img_size=64, out=dynamic_onnx.folder)
    assert read_metadata(dynamic_onnx.folder)[0]["input_shape"] == [None, 3, None, None]


def test_runtime_errors_name_the_problem(tmp_path, dynamic_onnx):
    with pytest.raises(ConfigError, match="no metadata.yaml beside it"):
        (tmp_path / "m.onnx").write_bytes(b"x")
        load_runtime(tmp_path / "m.onnx")
    with pytest.raises(ConfigError, match="is a onnx model; backend=torchscript runs torchscript"):
        load_runtime(dynamic_onnx.folder, backend="torchscript")
    with pytest.raises(ConfigError, match="unknown backend 'tvm'"):
        load_runtime(dynamic_onnx.folder, backend="tvm")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / METADATA_FILE).write_text("format: onnx\n")
    with pytest.raises(ConfigError, match="missing model_file"):
        load_runtime(broken)


def test_missing_runtime_package_names_the_extra(monkeypatch, dynamic_onnx):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    with pytest.raises(
        ConfigError, match=r'backend onnxruntime needs .*pip install "yoloz\[onnx\]"'
    ):
        load_runtime(dynamic_onnx.folder)
    monkeypatch.setitem(sys.modules, "openvino", None)
    with pytest.raises(ConfigError, match=r'pip install "yoloz\[openvino\]"'):
        load_runtime(dynamic_onnx.folder, backend="openvino")


def test_cli_exports_a_checkpoint_beside_it(trained_run, tmp_path):
    ckpt = tmp_path / "best.ckpt"
    ckpt.write_bytes((trained_run / "best.ckpt").read_bytes())
    done = _cli(f"ckpt={ckpt}", "hydra.run.dir=" + str(tmp_path / "hydra"), cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    folder = tmp_path / "best_onnx"
    assert f"-> {folder / 'model.onnx'}" in done.stdout and "(passed)" in done.stdout
    meta, model_file = read_metadata(folder)
    assert model_file == folder / "model.onnx"
    assert meta["img_size"] == 64 and meta["input_shape"] == [None, 3, None, None]  # dynamic
    assert meta["model"] == "yolov5_n" and meta["source"]["checkpoint"] == str(ckpt)
    import hashlib

    assert meta["source"]["sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest()
    again = _cli(f"ckpt={ckpt}", "hydra.run.dir=" + str(tmp_path / "hydra"), cwd=tmp_path)
    assert again.returncode == 2 and again.stderr.strip().splitlines()[-1].startswith("error:")
    assert "holds an export already" in again.stderr


def test_cli_bad_input_is_one_line(tmp_path):
    not_ckpt = tmp_path / "x.ckpt"
    not_ckpt.write_text("hello")
    # The other option errors go through the same report_errors face
    # (test_bad_options_are_one_line_errors); the console script is run once.
    for args, message in [((f"ckpt={not_ckpt}",), "not a readable checkpoint")]:
        done = _cli(*args, "hydra.run.dir=" + str(tmp_path / "h"), cwd=tmp_path)
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and message in lines[0], done.stderr
    assert json  # the module's imports are used above


def test_import_yoloz_reaches_the_export_function(tmp_path):
    import yoloz

    result = yoloz.export.export(model="yolov5_n", img_size=64, out=tmp_path / "e", check=False)
    assert result.model_file.is_file() and yoloz.export.export is export
    assert not callable(yoloz.export)  # the subpackage, not a function in disguise


def test_one_table_names_every_format_and_backend():
    from yoloz.export.formats import BACKENDS, FORMATS, all_backends, model_suffixes
    from yoloz.export.runtime import RuntimeModel, runtime_class

    assert ("torch", *BACKENDS) == all_backends()
    for name, backend in BACKENDS.items():
        cls = runtime_class(name)
        assert issubclass(cls, RuntimeModel) and cls.backend == name
        assert all(f in FORMATS for f in backend.formats)
    for name, fmt in FORMATS.items():
        assert fmt.name == name and name in BACKENDS[fmt.backend].formats
        assert callable(fmt.write) and FORMATS.owner(name) == "yoloz.export.formats"
    assert len({f.model_file for f in FORMATS.values()}) == len(FORMATS)
    assert {".onnx", ".torchscript", ".xml", ".engine"} == model_suffixes()
    assert [n for n, f in FORMATS.items() if f.int8] == ["onnx", "openvino"]
    assert [n for n, f in FORMATS.items() if f.via_onnx] == ["openvino", "tensorrt"]
    assert {n: f.half for n, f in FORMATS.items()} == {
        "onnx": "cuda",
        "torchscript": "cuda",
        "openvino": "weights",
        "tensorrt": "cuda",
    }
    assert {n: f.extra for n, f in FORMATS.items()} == {
        "onnx": "onnx",
        "torchscript": "",
        "openvino": "openvino",
        "tensorrt": "",
    }


def test_the_exporter_has_no_per_format_branch():
    from pathlib import Path

    import yoloz.export.exporter as exporter

    source = Path(exporter.__file__).read_text()
    for name in ("onnx", "torchscript", "openvino", "tensorrt"):
        assert f'== "{name}"' not in source and f'!= "{name}"' not in source, name


def test_the_default_export_is_dynamic_and_in_graph_nms_fixes_the_shape(tmp_path):
    plain = export(model="yolov5_n", img_size=64, out=tmp_path / "d", check=False)
    assert plain.metadata["dynamic"] is True
    assert plain.metadata["input_shape"] == [None, 3, None, None]
    graph = export(model="yolov5_n", img_size=64, nms=True, out=tmp_path / "n", check=False)
    assert graph.metadata["dynamic"] is False and graph.metadata["input_shape"] == [1, 3, 64, 64]


def test_int8_without_calib_fails_before_the_checkpoint_is_read(tmp_path):
    missing = tmp_path / "nowhere.ckpt"  # would be a checkpoint error if it were read first
    with pytest.raises(ConfigError, match="int8=true needs calib="):
        export(ckpt=missing, int8=True, out=tmp_path / "q")
