"""Plugins: one throw-away package's own components, format, metric and preset, end to end.

`write_plugin` writes the package ``mylab`` into a folder that a subprocess gets on its
``PYTHONPATH``: ``mylab.components`` registers the backbone ``mybone`` and the neck ``mynet``,
``mylab.fmt`` the export format and runtime backend ``tsplain``, ``mylab.metrics`` the metric
``boxes_per_image`` (the last two are `plugin_sources`'), and ``mylab.conf`` holds the preset
``model=mylab_n``. With entry points, a ``mylab-0.1.dist-info`` beside it declares them
(``yoloz.plugins`` and ``yoloz.searchpath``), as an installed package would. The console scripts
run through `console`; the in-process tests use packages of other names, and undo their
registrations.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml

from yoloz import plugins
from yoloz.config import check_overrides, given_searchpath, group_options
from yoloz.data.synthetic import SyntheticConfig, generate_dataset
from yoloz.errors import ConfigError
from yoloz.export.metadata import METADATA_FILE
from yoloz.metrics.keys import METRIC_KEYS
from yoloz.models import component_plugins, require_plugins
from yoloz.plugins import (
    ENTRY_POINT_GROUP,
    SEARCHPATH_GROUP,
    PluginError,
    import_plugin,
    import_plugins,
)
from yoloz.registry import BACKBONES, NECKS, Registry, RegistryError

COMPONENTS = '''
"""A tiny backbone and neck of a team's own."""

from torch import nn

from yoloz.registry import BACKBONES, NECKS


@BACKBONES.register("mybone")
class MyBone(nn.Module):
    """Stride-2 convolutions; 8 channels at every level."""

    def __init__(self, depth_multiple=1.0, width_multiple=1.0, out_levels=(3, 4, 5)):
        super().__init__()
        self.out_levels = sorted(out_levels)
        self.stem = nn.Conv2d(3, 8, 3, 2, 1)
        self.downs = nn.ModuleList(nn.Conv2d(8, 8, 3, 2, 1) for _ in range(max(out_levels) - 1))
        self.out_channels = {level: 8 for level in self.out_levels}

    def forward(self, x):
        x, maps = self.stem(x), {}
        for level, down in enumerate(self.downs, start=2):
            x = down(x)
            if level in self.out_levels:
                maps[level] = x
        return maps


@NECKS.register("mynet")
class MyNet(nn.Module):
    """One 1x1 convolution per detection level."""

    def __init__(self, in_channels, levels=(3, 4, 5), depth_multiple=1.0):
        super().__init__()
        self.levels = list(levels)
        self.convs = nn.ModuleDict({str(k): nn.Conv2d(in_channels[k], 16, 1) for k in levels})
        self.out_channels = {level: 16 for level in self.levels}

    def forward(self, features):
        return {level: self.convs[str(level)](features[level]) for level in self.levels}
'''

PRESET = """\
# @package model
name: mylab_n
depth_multiple: 0.33
width_multiple: 0.25
levels: [3, 4, 5]
anchors_per_level: 3
anchors: default
backbone: {name: mybone}
neck: {name: mynet}
head: {name: detect}
"""

#: A global overlay of the plugin's: a key of its own at the top and one below ``trainer``.
EXPERIMENT = """\
# @package _global_
mylab_gain: 2
trainer:
  mylab_flag: true
"""

ENTRY_POINTS = """\
[yoloz.plugins]
mylab = mylab.components
mylab_fmt = mylab.fmt
mylab_metrics = mylab.metrics

[yoloz.searchpath]
mylab = mylab.conf
"""

#: The plugin's module, as the entry point, the ``plugins`` key and the checkpoint name it.
PLUGIN = "mylab.components"
#: The plugin's module of the export format ``tsplain``, which an export records.
FORMAT_PLUGIN = "mylab.fmt"
#: predictions.json rounds scores to 5 decimals: a true score lies within this of the file's.
ROUNDING = 5e-6

#: Two training steps on a few 64-pixel images (with ``tiny_overrides``).
STEPS = (
    "experiment=none",
    "data.synthetic.num_images=16",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "logger=none",
)
#: A short test: no plots, two latency images.
SHORT_TEST = ("workers=0", "plots=false", "latency.num_images=2", "latency.warmup=1")


WriteModule = Callable[[Path, str, str], Path]


def write_plugin(root: Path, entry_points: bool, sources: Any, write_module: WriteModule) -> Path:
    """Writes the package ``mylab`` under ``root`` (and its dist-info); returns ``root``.

    Args:
        root: The folder to hold the package (created).
        entry_points: Whether to write the dist-info declaring the entry points.
        sources: The `plugin_sources` fixture (the format and metric modules).
        write_module: The `write_module` fixture.
    """
    write_module(root, PLUGIN, COMPONENTS)
    write_module(root, FORMAT_PLUGIN, sources.export_format)
    write_module(root, "mylab.metrics", sources.metric)
    (root / "mylab" / "conf" / "model").mkdir(parents=True)
    (root / "mylab" / "conf" / "__init__.py").write_text("")
    (root / "mylab" / "conf" / "model" / "mylab_n.yaml").write_text(PRESET)
    (root / "mylab" / "conf" / "experiment").mkdir()
    (root / "mylab" / "conf" / "experiment" / "mylab_exp.yaml").write_text(EXPERIMENT)
    if entry_points:
        info = root / "mylab-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mylab\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(ENTRY_POINTS)
    return root


def without_model(overrides: Sequence[str]) -> list[str]:
    return [a for a in overrides if not a.startswith("model=")]


def boxes_per_image_bounds(
    predictions: list[dict], num_images: int, threshold: float
) -> tuple[float, float]:
    """The metric plugin's figure recomputed from ``predictions.json``: its least and most.

    A rounded score within `ROUNDING` of the threshold may lie on either side of it.
    """
    surely = sum(p["score"] - ROUNDING >= threshold for p in predictions)
    maybe = sum(p["score"] + ROUNDING >= threshold for p in predictions)
    return surely / num_images, maybe / num_images


# ------------------------------------------------------------------------ console scripts


@pytest.fixture(scope="module")
def installed_plugin(tmp_path_factory, plugin_sources, write_module) -> Path:
    """The package ``mylab`` with its dist-info: the folder to put on ``PYTHONPATH``."""
    root = tmp_path_factory.mktemp("mylab_site")
    return write_plugin(root, True, plugin_sources, write_module)


@pytest.fixture(scope="module")
def plugin_run(tmp_path_factory, installed_plugin, tiny_overrides, console) -> Path:
    """``yoloz-train model=mylab_n``, two steps: the run folder (``best.ckpt``)."""
    root = tmp_path_factory.mktemp("mylab_run")
    run = root / "run"
    args = [
        *without_model(tiny_overrides),
        *STEPS,
        "model=mylab_n",
        "test_after_fit=false",
        f"hydra.run.dir={run}",
    ]
    done = console("train", args, root, installed_plugin)
    assert done.returncode == 0, done.stderr[-3000:]
    return run


def check_metric_results(done: subprocess.CompletedProcess, out: Path, threshold: float) -> None:
    """The metric's figure in the printed table, results.json and metrics.csv, recomputed."""
    results = json.loads((out / "results.json").read_text())
    predictions = json.loads((out / "predictions.json").read_text())
    assert predictions, "the test predicted boxes for the metric to count"
    least, most = boxes_per_image_bounds(predictions, results["num_images"], threshold)
    assert least > 0 and most < len(predictions) / results["num_images"]  # the threshold counts
    value = results["metrics"]["boxes_per_image"]
    assert least <= value <= most
    assert results[METRIC_KEYS]["boxes_per_image"]["header"] == "boxes/img"
    lines = [line.split() for line in done.stdout.splitlines()]
    header = next(line for line in lines if "mAP50-95" in line)
    first = next(line for line in lines if line[:1] == ["all"])
    assert header[-1] == "boxes/img" and first[-1] == f"{value:.4f}"
    csv_header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    assert csv_header[-1] == "boxes_per_image"


@pytest.mark.slow  # four commands, each a fresh process importing torch
def test_one_plugin_package_trains_tests_exports_and_detects_through_the_commands(
    plugin_run, installed_plugin, plugin_sources, console, tmp_path
):
    site, ckpt = installed_plugin, plugin_run / "best.ckpt"
    hparams = torch.load(ckpt, weights_only=True, map_location="cpu")["hyper_parameters"]
    assert hparams["model"]["name"] == "mylab_n" and hparams["model"]["neck"]["name"] == "mynet"
    assert hparams["plugins"] == {"backbone": PLUGIN, "neck": PLUGIN}

    out = tmp_path / "test"
    args = [f"ckpt={ckpt}", "metrics=[boxes_per_image]", f"hydra.run.dir={out}", *SHORT_TEST]
    tested = console("test", args, tmp_path, site)
    assert tested.returncode == 0, tested.stdout[-3000:] + tested.stderr[-3000:]
    check_metric_results(tested, out, plugin_sources.metric_threshold)

    folder = tmp_path / "tsp"
    exported = console(
        "export", [f"ckpt={ckpt}", "format=tsplain", f"out={folder}"], tmp_path, site
    )
    assert exported.returncode == 0, exported.stderr[-3000:]
    assert f"-> {folder / 'model.tsplain'}" in exported.stdout and "(passed)" in exported.stdout
    assert "yoloz-test backend=tsplain" in exported.stdout  # the hint reads the plugin's row
    meta = yaml.safe_load((folder / METADATA_FILE).read_text())
    assert meta["format"] == "tsplain" and meta["model_file"] == "model.tsplain"
    assert meta["plugin"] == FORMAT_PLUGIN and meta["check"]["passed"] is True

    data_yaml = generate_dataset(tmp_path / "data", SyntheticConfig(num_images=3, seed=3), 1, False)
    images = data_yaml.parent / "images" / "train"
    det = tmp_path / "det"
    args = [f"ckpt={folder}", f"source={images}", f"out_dir={det}", "device=cpu"]
    args += ["conf_thres=0.001", f"hydra.run.dir={tmp_path / 'h'}"]  # two steps score low
    detected = console("detect", args, tmp_path, site)
    assert detected.returncode == 0, detected.stderr[-3000:]
    records = json.loads((det / "detections.json").read_text())
    assert records["checkpoint"] == str(folder)
    assert len(records["images"]) == len(list(images.glob("*.jpg"))) >= 2
    assert all(image["detections"] for image in records["images"])


@pytest.mark.slow  # a command importing torch, after the run
def test_a_checkpoint_names_its_plugin_where_the_package_is_missing(
    plugin_run, console, last_line, tmp_path
):
    missing = console("test", [f"ckpt={plugin_run / 'best.ckpt'}"], tmp_path)
    assert missing.returncode == 2, missing.stderr[-3000:]
    line = last_line(missing)
    assert line.startswith("error: ") and "Traceback" not in missing.stderr
    assert f"backbone 'mybone' is registered by the plugin {PLUGIN}" in line
    assert "install its package" in line


@pytest.mark.skipif(
    importlib.util.find_spec("hydra_plugins.hydra_joblib_launcher") is None,
    reason="hydra-joblib-launcher missing: pip install -e '.[sweeps]'",
)
@pytest.mark.slow  # a two-job joblib sweep: each worker process imports torch and trains
def test_a_sweep_over_a_plugin_neck_and_a_built_in_one_imports_it_in_each_worker(
    tmp_path, tiny_overrides, plugin_sources, write_module, console
):
    site = write_plugin(tmp_path / "site", False, plugin_sources, write_module)
    sweep = tmp_path / "sweep"
    args = [
        "-m",
        *tiny_overrides,
        *STEPS,
        "test_after_fit=false",
        f"plugins=[{PLUGIN}]",
        "model.neck.name=mynet,fpn",
        "hydra/launcher=parallel",  # joblib: each job runs in a worker process
        f"hydra.sweep.dir={sweep}",
    ]
    done = console("train", args, tmp_path, site, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    necks = {}
    for job in ("0", "1"):
        ckpt = torch.load(sweep / job / "best.ckpt", weights_only=True, map_location="cpu")
        necks[ckpt["hyper_parameters"]["model"]["neck"]["name"]] = ckpt["hyper_parameters"]
    assert set(necks) == {"mynet", "fpn"}
    assert necks["mynet"]["plugins"] == {"neck": PLUGIN}
    assert necks["fpn"]["plugins"] == {}


def test_a_plugin_that_fails_to_import_is_one_line_and_leaves_no_run_folder(
    tmp_path, console, last_line
):
    done = console("train", ["plugins=[nolab.necks]", "experiment=none"], tmp_path, timeout=120)
    assert done.returncode == 2, done.stderr[-3000:]
    assert last_line(done) == (
        "error: plugin nolab.necks (plugins:) failed to import: "
        "ModuleNotFoundError: No module named 'nolab'"
    )
    assert not [path for path in tmp_path.rglob("*") if path.is_file()]


def test_help_and_checks_see_the_plugin_presets_without_torch(tmp_path, installed_plugin, console):
    def run(*args: str) -> subprocess.CompletedProcess:
        return console("train", args, tmp_path, installed_plugin, timeout=120, importtime=True)

    helped = run("--help")
    assert helped.returncode == 0 and "mylab_n" in helped.stdout, helped.stderr[-2000:]
    assert "mylab_exp" in helped.stdout
    typo = run("model=mylab_m")
    assert typo.returncode == 2
    assert "unknown option model=mylab_m; did you mean mylab_n?" in typo.stderr
    key_typo = run("experiment=mylab_exp", "mylab_gian=3")
    assert key_typo.returncode == 2
    assert "unknown key mylab_gian; did you mean mylab_gain?" in key_typo.stderr
    shown = run("experiment=mylab_exp", "mylab_gain=3", "trainer.mylab_flag=false", "--cfg", "job")
    assert shown.returncode == 0, shown.stderr[-2000:]
    assert "mylab_gain: 3" in shown.stdout and "mylab_flag: false" in shown.stdout
    for done in (helped, typo, key_typo, shown):
        assert "| torch\n" not in done.stderr and "| lightning\n" not in done.stderr


# ------------------------------------------------------------------------ in-process doors


@pytest.fixture
def plugin_path(plugin_folder) -> Path:
    """A folder on ``sys.path``; the registrations and modules of its plugins are undone."""
    return plugin_folder("tplab", BACKBONES, NECKS)


def test_a_module_that_fails_is_one_line_naming_it_and_the_cause(plugin_path, write_module):
    write_module(plugin_path, "tplab.broken", "raise RuntimeError('needs\\nCUDA 13')\n")
    with pytest.raises(PluginError) as caught:
        import_plugins(["tplab.broken"])
    assert str(caught.value) == (
        "plugin tplab.broken (plugins:) failed to import: RuntimeError: needs CUDA 13"
    )
    with pytest.raises(PluginError, match="plugin tplab.gone .* No module named 'tplab.gone'"):
        import_plugins("tplab.gone")
    assert import_plugins(None) == []


def test_a_name_registered_twice_names_both_owners(plugin_path, write_module):
    write_module(
        plugin_path,
        "tplab.clash",
        """
        from yoloz.registry import NECKS

        @NECKS.register("fpn")
        class FPN:
            pass
        """,
    )
    with pytest.raises(RegistryError) as caught:
        import_plugin("tplab.clash")
    assert str(caught.value) == (
        "neck 'fpn' is already registered by yoloz.models.necks.fpn.FPN; "
        "tplab.clash.FPN registers it again"
    )


def test_what_a_plugin_registers_is_owned_by_the_plugin_module(plugin_path, write_module):
    write_module(plugin_path, "tplab.widgets.impl", "class Widget:\n    pass\n")
    write_module(
        plugin_path,
        "tplab.widgets.door",
        """
        from tplab.widgets.impl import Widget
        from yoloz.registry import NECKS

        NECKS.register("tpwidget")(Widget)
        """,
    )
    import_plugin("tplab.widgets.door")
    assert NECKS.owner("tpwidget") == "tplab.widgets.door"
    assert NECKS.owner("pan") == "yoloz.models.necks.pan"
    widget = sys.modules["tplab.widgets.impl"].Widget
    with pytest.raises(RegistryError) as caught:
        NECKS.register("tpwidget")(widget)  # outside a plugin's import: the object's module
    assert str(caught.value) == (
        "neck 'tpwidget' is already registered by tplab.widgets.door "
        "(tplab.widgets.impl.Widget); tplab.widgets.impl.Widget registers it again"
    )
    with pytest.raises(RegistryError, match="unknown widget 'w'"):
        Registry("widget").owner("w")


def forget_parts() -> None:
    """Undoes the import of ``tplab.parts`` (its registrations and modules)."""
    del BACKBONES._items["tpbone"], NECKS._items["tpnet"]
    del sys.modules["tplab.parts"], sys.modules["tplab"]


def test_a_checkpoint_records_the_plugin_and_imports_it_or_names_it(
    plugin_path, write_module, monkeypatch
):
    write_module(plugin_path, "tplab.parts", COMPONENTS.replace('"my', '"tp'))
    import_plugins(["tplab.parts"])
    model = {"backbone": {"name": "tpbone"}, "neck": {"name": "pan"}, "head": {"name": "detect"}}
    recorded = component_plugins(model)
    assert recorded == {"backbone": "tplab.parts"}
    forget_parts()  # another process: the recorded module is importable, not yet imported
    require_plugins(model, recorded)
    assert BACKBONES.owner("tpbone") == "tplab.parts"
    forget_parts()  # ... and one where it is not installed
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p != str(plugin_path)])
    with pytest.raises(PluginError) as caught:
        require_plugins(model, recorded)
    assert str(caught.value) == (
        "backbone 'tpbone' is registered by the plugin tplab.parts, which cannot be imported "
        "here (No module named 'tplab'): install its package, or put it on the path and "
        "name it in plugins: [tplab.parts]"
    )


def test_the_checks_accept_the_options_of_a_given_search_path(tmp_path):
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "tplab_n.yaml").write_text(PRESET.replace("mylab_n", "tplab_n"))
    searchpath = f"hydra.searchpath=[file://{tmp_path}]"
    assert given_searchpath(["img_size=64", searchpath]) == [f"file://{tmp_path}"]
    check_overrides("train", [searchpath, "model=tplab_n"])
    assert "tplab_n" in group_options("model", [f"file://{tmp_path}"])
    with pytest.raises(ConfigError, match="unknown option model=tplab_n"):
        check_overrides("train", ["model=tplab_n"])


def searchpath_of(folder: Path, *options: str) -> str:
    """``hydra.searchpath=[file://folder]`` for a new folder holding the options (``model/x``)."""
    for option in options:
        (folder / option).parent.mkdir(parents=True, exist_ok=True)
        (folder / f"{option}.yaml").write_text("name: x\n")
    return f"hydra.searchpath=[file://{folder}]"


def test_a_plugin_option_with_the_name_of_a_built_in_one_is_an_error_naming_both(tmp_path):
    searchpath = searchpath_of(tmp_path / "top", "model/yolov5_n", "model/neck/tplab_net")
    with pytest.raises(ConfigError) as caught:
        check_overrides("train", [searchpath, "img_size=64"])
    assert str(caught.value) == (
        f"the plugin config package file://{tmp_path / 'top'} has model/yolov5_n.yaml, the name "
        "of yoloz's option model=yolov5_n (yoloz's comes first on the search path, so the "
        "plugin's is never used): rename the plugin's file"
    )
    below = searchpath_of(tmp_path / "below", "model/neck/tplab_net", "model/neck/pan")
    with pytest.raises(ConfigError, match=r"has model/neck/pan\.yaml, .* option model/neck=pan "):
        check_overrides("train", [below])
    check_overrides("train", [searchpath_of(tmp_path / "own", "model/neck/tplab_net")])


def test_the_key_checks_accept_the_keys_of_a_plugin_overlay(tmp_path):
    (tmp_path / "experiment").mkdir()
    (tmp_path / "experiment" / "tplab_exp.yaml").write_text(EXPERIMENT.replace("mylab", "tplab"))
    searchpath = f"hydra.searchpath=[file://{tmp_path}]"
    chosen = [searchpath, "experiment=tplab_exp"]
    check_overrides("train", [*chosen, "tplab_gain=3", "trainer.tplab_flag=false"])
    with pytest.raises(ConfigError, match="unknown key tplab_gian; did you mean tplab_gain?"):
        check_overrides("train", [*chosen, "tplab_gian=3"])
    with pytest.raises(ConfigError, match="unknown key trainer.tplab_flg; did you mean trainer"):
        check_overrides("train", [*chosen, "trainer.tplab_flg=false"])
    with pytest.raises(ConfigError, match="unknown key tplab_gain"):
        check_overrides("train", ["tplab_gain=3"])  # without the plugin's search path


def test_an_entry_point_that_fails_names_itself_on_every_use(monkeypatch):
    found = {
        ENTRY_POINT_GROUP: [metadata.EntryPoint("bad", "tplab.nothing", ENTRY_POINT_GROUP)],
        SEARCHPATH_GROUP: [metadata.EntryPoint("bad", "tplab.conf", SEARCHPATH_GROUP)],
    }
    monkeypatch.setattr(plugins, "_entry_points", found.__getitem__)
    monkeypatch.setattr(plugins, "_entry_points_loaded", False)
    monkeypatch.setattr(plugins, "_entry_point_error", None)
    message = (
        "plugin tplab.nothing (entry point bad) failed to import: "
        "ModuleNotFoundError: No module named 'tplab'"
    )
    for _ in range(2):
        with pytest.raises(PluginError) as caught:
            plugins.load_entry_points()
        assert str(caught.value) == message
    assert plugins.searchpath() == ["pkg://tplab.conf"]
