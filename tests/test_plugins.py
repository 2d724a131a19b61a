"""Plugins: a throw-away package's own backbone, neck and preset, through the console scripts.

`write_plugin` writes the package ``mylab`` (``mylab.components`` registers the backbone
``mybone`` and the neck ``mynet``; ``mylab.conf`` holds the preset ``model=mylab_n``) into a
folder that a subprocess gets on its ``PYTHONPATH``; with entry points, a ``mylab-0.1.dist-info``
beside it declares them (``yoloz.plugins`` and ``yoloz.searchpath``), as an installed package
would. The in-process tests use packages of other names, and undo their registrations.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator, Sequence
from importlib import metadata
from pathlib import Path

import pytest
import torch

from yoloz import plugins
from yoloz.config import check_overrides, given_searchpath, group_options
from yoloz.errors import ConfigError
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

ENTRY_POINTS = """\
[yoloz.plugins]
mylab = mylab.components

[yoloz.searchpath]
mylab = mylab.conf
"""

#: The plugin's module, as the entry point, the ``plugins`` key and the checkpoint name it.
PLUGIN = "mylab.components"

#: Two training steps on a few 64-pixel images (with ``tiny_overrides``).
STEPS = (
    "experiment=none",
    "data.synthetic.num_images=16",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=1",
    "logger=none",
)


def write_plugin(root: Path, entry_points: bool) -> Path:
    """Writes the package ``mylab`` under ``root`` (and its dist-info); returns ``root``."""
    package = root / "mylab"
    (package / "conf" / "model").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    (package / "components.py").write_text(COMPONENTS)
    (package / "conf" / "__init__.py").write_text("")
    (package / "conf" / "model" / "mylab_n.yaml").write_text(PRESET)
    if entry_points:
        info = root / "mylab-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: mylab\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(ENTRY_POINTS)
    return root


def yoloz(
    command: str, args: Sequence[str], cwd: Path, path: Path | None, timeout: int = 300
) -> subprocess.CompletedProcess:
    """Runs ``yoloz-<command>`` (its module) with ``path`` on ``PYTHONPATH``."""
    env = {k: v for k, v in os.environ.items() if k not in ("YOLOZ_TRACEBACK", "PYTHONPATH")}
    env.update(PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    if path is not None:
        env["PYTHONPATH"] = str(path)
    return subprocess.run(
        [sys.executable, "-m", f"yoloz.cli.{command}", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def last_line(done: subprocess.CompletedProcess) -> str:
    return done.stderr.strip().splitlines()[-1]


def without_model(overrides: Sequence[str]) -> list[str]:
    return [a for a in overrides if not a.startswith("model=")]


# ------------------------------------------------------------------------ console scripts


def test_an_installed_plugin_trains_from_its_preset_and_its_checkpoint_names_it(
    tmp_path, tiny_overrides
):
    site = write_plugin(tmp_path / "site", entry_points=True)
    run = tmp_path / "run"
    args = [
        *without_model(tiny_overrides),
        *STEPS,
        "model=mylab_n",
        "test_after_fit=false",
        f"hydra.run.dir={run}",
    ]
    done = yoloz("train", args, tmp_path, site)
    assert done.returncode == 0, done.stderr[-3000:]
    ckpt = torch.load(run / "best.ckpt", weights_only=True, map_location="cpu")
    assert ckpt["hyper_parameters"]["model"]["neck"]["name"] == "mynet"
    assert ckpt["hyper_parameters"]["plugins"] == {"backbone": PLUGIN, "neck": PLUGIN}

    missing = yoloz("test", [f"ckpt={run / 'best.ckpt'}"], tmp_path, None)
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
    tmp_path, tiny_overrides
):
    site = write_plugin(tmp_path / "site", entry_points=False)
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
    done = yoloz("train", args, tmp_path, site, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    necks = {}
    for job in ("0", "1"):
        ckpt = torch.load(sweep / job / "best.ckpt", weights_only=True, map_location="cpu")
        necks[ckpt["hyper_parameters"]["model"]["neck"]["name"]] = ckpt["hyper_parameters"]
    assert set(necks) == {"mynet", "fpn"}
    assert necks["mynet"]["plugins"] == {"neck": PLUGIN}
    assert necks["fpn"]["plugins"] == {}


def test_a_plugin_that_fails_to_import_is_one_line_and_leaves_no_run_folder(tmp_path):
    done = yoloz("train", ["plugins=[nolab.necks]", "experiment=none"], tmp_path, None, 120)
    assert done.returncode == 2, done.stderr[-3000:]
    assert last_line(done) == (
        "error: plugin nolab.necks (plugins:) failed to import: "
        "ModuleNotFoundError: No module named 'nolab'"
    )
    assert not [path for path in tmp_path.rglob("*") if path.is_file()]


def test_help_and_checks_see_the_plugin_presets_without_torch(tmp_path):
    site = write_plugin(tmp_path / "site", entry_points=True)
    env = {**os.environ, "PYTHONPATH": str(site)}
    code = "from yoloz.cli.train import main; main()"

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-X", "importtime", "-c", code, *args],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )

    helped = run("--help")
    assert helped.returncode == 0 and "mylab_n" in helped.stdout, helped.stderr[-2000:]
    typo = run("model=mylab_m")
    assert typo.returncode == 2
    assert "unknown option model=mylab_m; did you mean mylab_n?" in typo.stderr
    for done in (helped, typo):
        assert "| torch\n" not in done.stderr and "| lightning\n" not in done.stderr


# ------------------------------------------------------------------------ in-process doors


@pytest.fixture
def plugin_path(tmp_path, monkeypatch) -> Iterator[Path]:
    """A folder on ``sys.path``; the registrations and modules of its plugins are undone."""
    for registry in (BACKBONES, NECKS):
        registry.names()  # filled before the snapshot
        monkeypatch.setattr(registry, "_items", dict(registry._items))
        monkeypatch.setattr(registry, "_owners", dict(registry._owners))
    monkeypatch.syspath_prepend(str(tmp_path))
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        if name.startswith("tplab"):
            del sys.modules[name]


def write_module(root: Path, dotted: str, source: str) -> None:
    """Writes module ``dotted`` (its packages too) under ``root``."""
    *packages, name = dotted.split(".")
    folder = root.joinpath(*packages)
    folder.mkdir(parents=True, exist_ok=True)
    for depth in range(1, len(packages) + 1):
        root.joinpath(*packages[:depth], "__init__.py").touch()
    (folder / f"{name}.py").write_text(textwrap.dedent(source))


def test_a_module_that_fails_is_one_line_naming_it_and_the_cause(plugin_path):
    write_module(plugin_path, "tplab.broken", "raise RuntimeError('needs\\nCUDA 13')\n")
    with pytest.raises(PluginError) as caught:
        import_plugins(["tplab.broken"])
    assert str(caught.value) == (
        "plugin tplab.broken (plugins:) failed to import: RuntimeError: needs CUDA 13"
    )
    with pytest.raises(PluginError, match="plugin tplab.gone .* No module named 'tplab.gone'"):
        import_plugins("tplab.gone")
    assert import_plugins(None) == []


def test_a_name_registered_twice_names_both_owners(plugin_path):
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


def test_what_a_plugin_registers_is_owned_by_the_plugin_module(plugin_path):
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


def test_a_checkpoint_records_the_plugin_and_imports_it_or_names_it(plugin_path, monkeypatch):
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
