"""A plugin's export format and backend: registered by one module, used by every command.

The module is `plugin_sources`' ``export_format``: it registers the format ``tsplain`` (a plain
``torch.jit.trace`` saved as ``model.tsplain``) and the backend ``tsplain`` (a `RuntimeModel`
subclass that loads it). Its export and detection through the console scripts are part of the
plugin package's chain (``tests/test_plugins.py``); the console-script test here puts it on a
subprocess's ``PYTHONPATH`` as ``myfmt_plugin`` and tests an export with ``backend=tsplain``. The
in-process tests register rows of other names and undo them.
"""

from __future__ import annotations

import json
import sys
from importlib import metadata
from pathlib import Path

import pytest
import yaml

from yoloz import plugins
from yoloz.data.synthetic import SyntheticConfig, generate_dataset
from yoloz.errors import ConfigError
from yoloz.export import export, load_runtime
from yoloz.export.formats import (
    BACKENDS,
    FORMATS,
    Backend,
    Format,
    all_backends,
    model_suffixes,
    register_backend,
    register_format,
    resolve,
)
from yoloz.export.metadata import METADATA_FILE
from yoloz.export.runtime import runtime_class
from yoloz.plugins import import_plugin
from yoloz.registry import RegistryError

PLUGIN = "myfmt_plugin"
PLUGINS = f"plugins=[{PLUGIN}]"


# ------------------------------------------------------------------------ console scripts


@pytest.fixture(scope="module")
def plugin_export(tmp_path_factory, plugin_sources, write_module, console) -> tuple[Path, ...]:
    """``yoloz-export`` of an untrained yolov5_n in the plugin's format, at 64 px.

    Returns:
        ``(plugin folder, export folder, data.yaml of six synthetic images)``.
    """
    root = tmp_path_factory.mktemp("format_plugin")
    site = root / "site"
    write_module(site, PLUGIN, plugin_sources.export_format)
    folder = root / "tsp"
    args = ["model=yolov5_n", "format=tsplain", "img_size=64", f"out={folder}", PLUGINS]
    done = console("export", args, root, site)
    assert done.returncode == 0, done.stderr[-3000:]
    meta = yaml.safe_load((folder / METADATA_FILE).read_text())
    assert meta["plugin"] == PLUGIN and meta["input_shape"] == [None, 3, None, None]
    assert meta["check"]["max_rel_diff"] <= 1e-4 and set(meta["versions"]) == {"yoloz", "torch"}
    config = SyntheticConfig(num_images=6, width=128, height=96, seed=3)
    return site, folder, generate_dataset(root / "data", config, 1, False)


@pytest.mark.slow  # three commands, each a fresh process importing torch
def test_a_plugin_backend_tests_an_export_and_a_missing_plugin_is_named(
    plugin_export, console, last_line, tmp_path
):
    site, folder, data_yaml = plugin_export
    out = tmp_path / "test"
    args = [
        "backend=tsplain",
        f"model_file={folder}",
        f"data={data_yaml}",
        "workers=0",
        "plots=false",
        "latency.num_images=2",
        "latency.warmup=1",
        f"paths.output_dir={out}",
        PLUGINS,
    ]
    done = console("test", args, tmp_path, site)
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    assert results["backend"] == "tsplain" and results["latency"]["backend"] == "tsplain"

    images = data_yaml.parent / "images" / "train"
    args = [f"ckpt={folder}", f"source={images}", f"hydra.run.dir={tmp_path / 'h'}"]
    missing = console("detect", args, tmp_path, site)  # the plugin is not named
    line = last_line(missing)
    assert missing.returncode == 2 and line.startswith("error: "), missing.stderr[-3000:]
    assert "unknown format 'tsplain'" in line
    assert f"registered by the plugin {PLUGIN}: import it with plugins=[{PLUGIN}]" in line


# ------------------------------------------------------------------------ in process


@pytest.fixture
def plugin_path(plugin_folder) -> Path:
    """A folder on ``sys.path``; the rows and modules its plugins register are undone."""
    return plugin_folder("tfmt", FORMATS.registry, BACKENDS.registry)


def test_a_plugin_row_counts_everywhere_the_tables_are_read(
    plugin_path, plugin_sources, write_module
):
    write_module(plugin_path, "tfmt_plain", plugin_sources.export_format)
    import_plugin("tfmt_plain")
    assert FORMATS.owner("tsplain") == BACKENDS.owner("tsplain") == "tfmt_plain"
    assert ".tsplain" in model_suffixes() and all_backends()[-1] == "tsplain"
    assert runtime_class("tsplain").__module__ == "tfmt_plain"
    result = export(model="yolov5_n", format="tsplain", img_size=64, out=plugin_path / "e")
    assert result.check["passed"] and result.metadata["plugin"] == "tfmt_plain"
    model = load_runtime(result.folder)
    assert model.backend == "tsplain" and model.precision == "fp32"
    with pytest.raises(ConfigError, match="half=true works for format=onnx or torchscript"):
        export(model="yolov5_n", format="tsplain", half=True, out=plugin_path / "h")
    with pytest.raises(ConfigError, match="int8=true works for format=onnx or openvino, not"):
        export(model="yolov5_n", format="tsplain", int8=True, calib="x", out=plugin_path / "q")


def test_an_entry_point_plugin_joins_the_tables_on_their_first_read(
    plugin_path, plugin_sources, write_module, monkeypatch
):
    write_module(plugin_path, "tfmt_entry", plugin_sources.export_format)
    entry = metadata.EntryPoint("tfmt", "tfmt_entry", plugins.ENTRY_POINT_GROUP)
    monkeypatch.setattr(plugins, "_entry_points", {plugins.ENTRY_POINT_GROUP: [entry]}.get)
    monkeypatch.setattr(plugins, "_entry_points_loaded", False)
    monkeypatch.setattr(plugins, "_entry_point_error", None)
    for table in (FORMATS, BACKENDS):  # as in a fresh process: not read yet
        monkeypatch.setattr(table.registry, "_filled", False)
    assert "tfmt_entry" not in sys.modules
    assert "tsplain" in FORMATS and FORMATS.owner("tsplain") == "tfmt_entry"
    assert BACKENDS["tsplain"].formats == ("tsplain",)


def test_a_name_registered_twice_names_both_owners(plugin_path, plugin_sources, write_module):
    write_module(plugin_path, "tfmt_first", plugin_sources.export_format)
    write_module(plugin_path, "tfmt_second", plugin_sources.export_format)
    import_plugin("tfmt_first")
    with pytest.raises(RegistryError) as caught:
        import_plugin("tfmt_second")
    assert str(caught.value) == (
        "export format 'tsplain' is already registered by tfmt_first; "
        "tfmt_second registers it again"
    )
    with pytest.raises(RegistryError) as caught:
        register_backend(Backend("onnxruntime", ("onnx",), "x", "", runtime="tfmt_x:Runtime"))
    assert str(caught.value) == (
        "runtime backend 'onnxruntime' is already registered by yoloz.export.formats; "
        "tfmt_x registers it again"
    )
    with pytest.raises(RegistryError, match=r"writes model.xml; \*.xml is format 'openvino'"):
        register_format(Format("tsxml", "model.xml", "openvino", writer="tfmt_x:write"))
    with pytest.raises(RegistryError, match="the name is eager PyTorch's"):
        register_backend(Backend("torch", ("onnx",), "torch", "", runtime="tfmt_x:Runtime"))


def test_an_unknown_format_lists_the_plugins_formats(plugin_path, plugin_sources, write_module):
    write_module(plugin_path, "tfmt_listed", plugin_sources.export_format)
    import_plugin("tfmt_listed")
    with pytest.raises(ConfigError) as caught:
        export(model="yolov5_n", format="tflite", out=plugin_path / "x")
    assert str(caught.value) == (
        "unknown format 'tflite'; one of onnx, torchscript, openvino, tensorrt, tsplain"
    )


def test_a_reference_that_does_not_resolve_is_one_line_naming_it(plugin_path):
    register_format(Format("tsgone", "model.tsgone", "tsgone", writer="tfmt_gone:write"))
    register_backend(Backend("tsgone", ("tsgone",), "torch", "", runtime="yoloz.export:Nope"))
    with pytest.raises(ConfigError) as caught:
        export(model="yolov5_n", format="tsgone", img_size=64, out=plugin_path / "g")
    assert str(caught.value) == (
        "writer of format 'tsgone' 'tfmt_gone:write' does not resolve: "
        "ModuleNotFoundError: No module named 'tfmt_gone'"
    )
    with pytest.raises(ConfigError) as caught:
        runtime_class("tsgone")
    assert str(caught.value) == (
        "runtime of backend 'tsgone' 'yoloz.export:Nope' does not resolve: "
        "yoloz.export has no attribute 'Nope'"
    )
    with pytest.raises(ConfigError, match="not a 'module:attribute' reference"):
        resolve("tfmt_gone.write", "writer of format 'tsgone'")
    register_backend(Backend("tsdict", ("tsgone",), "torch", "", runtime="builtins:dict"))
    with pytest.raises(ConfigError, match="not a yoloz.export.runtime.RuntimeModel subclass"):
        runtime_class("tsdict")


def test_metadata_naming_an_unregistered_format_imports_nothing(plugin_path):
    folder = plugin_path / "planted"
    folder.mkdir()
    (folder / "model.bin").write_bytes(b"x")
    meta = {"format": "tfmt_planted", "model_file": "model.bin", "class_names": ["a"]}
    meta.update(strides=[8], size_divisibility=8, img_size=64, input_shape=[1, 3, 64, 64])
    meta.update(precision="fp32", nms=False, plugin="tfmt_planted")
    (folder / METADATA_FILE).write_text(yaml.safe_dump(meta))
    (plugin_path / "tfmt_planted.py").write_text("raise SystemExit('imported')\n")
    with pytest.raises(ConfigError, match="unknown format 'tfmt_planted'.*plugins=\\[tfmt_planted"):
        load_runtime(folder)
    assert "tfmt_planted" not in sys.modules
