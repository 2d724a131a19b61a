"""The layout's rules, checked on the source: commands are leaves, Hydra lives in one module."""

import ast
from pathlib import Path

import pytest

from yoloz.cli.common import quickstart_overrides
from yoloz.config import compose, read_option

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "yoloz"


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def python_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*.py") if "__pycache__" not in p.parts)


@pytest.mark.parametrize("path", python_files(PACKAGE / "cli"), ids=lambda p: p.name)
def test_a_command_imports_the_package_and_common_only(path):
    cli_imports = {m for m in imported_modules(path) if m.startswith("yoloz.cli")}
    assert cli_imports <= {"yoloz.cli.common"}, cli_imports


def test_nothing_outside_the_commands_imports_them():
    outside = [p for p in python_files(PACKAGE) if "cli" not in p.relative_to(PACKAGE).parts]
    outside += python_files(ROOT / "tools")
    for path in outside:
        assert not any(m.startswith("yoloz.cli") for m in imported_modules(path)), path


def test_hydra_is_composed_in_one_module():
    for path in python_files(PACKAGE):
        text = path.read_text()
        if path.name == "config.py":
            continue
        for marker in ("initialize_config_module", "GlobalHydra", "register_new_resolver"):
            assert marker not in text, (path, marker)
        assert "pkg://yoloz.conf" not in text, path


def test_warning_filters_live_in_the_entry_points():
    for path in python_files(PACKAGE):
        if path.relative_to(PACKAGE).parts[0] != "cli":
            assert "filterwarnings" not in path.read_text(), path


def test_the_train_config_composes_the_same_on_every_machine():
    cfg = compose("train")
    assert cfg.model.name == "yoloz_s" and cfg.img_size == 640 and list(cfg.tags) == []
    defaults = (ROOT / "conf" / "train.yaml").read_text().split("defaults:")[1].split("\n\n")[0]
    assert "${" not in defaults


@pytest.mark.parametrize("on_gpu", [True, False])
def test_the_command_picks_and_names_the_quickstart(on_gpu):
    extra, note = quickstart_overrides(["trainer.max_epochs=3"], on_gpu)
    machine, model = ("gpu", "yoloz_s") if on_gpu else ("cpu", "yoloz_n")
    assert extra == [f"experiment=quickstart_{machine}", f"model={model}"]
    assert f"experiment=quickstart_{machine}" in note
    expected = "about 9 minutes on a 2-core CPU" if machine == "cpu" else "not yet measured"
    assert f"expected duration {expected}" in note
    assert quickstart_overrides(["model=yolov5_n"], on_gpu)[0] == [
        f"experiment=quickstart_{machine}"
    ]
    for chosen in ("experiment=none", "hparams_search=study_ablation", "resume=last"):
        assert quickstart_overrides([chosen], on_gpu) == ([], None)


def test_packaged_option_files_are_read_through_the_config_module():
    hyp = read_option("hyp", "scratch_low")
    assert hyp["lr0"] == 0.01 and hyp["mosaic"] == 1.0
