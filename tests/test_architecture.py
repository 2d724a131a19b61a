"""The layout's rules, checked on the source and its import graph (every import counts)."""

import ast
import dataclasses
import re
from pathlib import Path

import pytest

from yoloz.config import compose, read_option
from yoloz.tasks.api import quickstart_overrides

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "yoloz"


def python_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*.py") if "__pycache__" not in p.parts)


def test_hydra_is_composed_in_one_module():
    for path in python_files(PACKAGE):
        text = path.read_text()
        if path.name == "config.py":
            continue
        for marker in ("initialize_config_module", "GlobalHydra", "register_new_resolver"):
            assert marker not in text, (path, marker)
        assert "pkg://yoloz.conf" not in text, path


def test_warning_filters_live_in_the_entry_points():
    """Only `yoloz.quiet` sets filters; process-wide only from a command, the API scoped."""
    for path in python_files(PACKAGE):
        relative = path.relative_to(PACKAGE)
        if relative.parts[0] == "cli" or relative == Path("quiet.py"):
            continue
        text = path.read_text()
        assert "filterwarnings" not in text and "quiet_expected_warnings(" not in text, path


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
    # a chosen model keeps the quickstart's recipe, without the banner
    assert quickstart_overrides(["model=yolov5_n"], on_gpu) == (
        [f"experiment=quickstart_{machine}"],
        None,
    )
    for chosen in ("experiment=none", "hparams_search=study_ablation", "resume=last"):
        assert quickstart_overrides([chosen], on_gpu) == ([], None)


def test_packaged_option_files_are_read_through_the_config_module():
    hyp = read_option("hyp", "scratch_low")
    assert hyp["lr0"] == 0.01 and hyp["mosaic"] == 1.0


# ------------------------------------------------------------------------ the import graph


def module_name(path: Path) -> str:
    """``yoloz/export/runtime.py`` -> ``yoloz.export.runtime``; a package's ``__init__`` is it."""
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


PACKAGE_FILES = {module_name(p): p for p in python_files(PACKAGE)}


def imported_files(path: Path) -> set[str]:
    """The package files one file imports: every import, in functions and TYPE_CHECKING too.

    ``from yoloz.export import runtime`` names the file ``yoloz.export.runtime``; ``from
    yoloz.export import export`` names the package's face ``yoloz.export``.
    """
    package = module_name(path) if path.name == "__init__.py" else module_name(path.parent)
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolved against the importing file's package
                parent = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*parent, base] if base else parent)
            for alias in node.names:
                child = f"{base}.{alias.name}"
                found.add(child if child in PACKAGE_FILES else base)
    return {_owning_file(name) for name in found if name.split(".")[0] == "yoloz"} - {
        module_name(path)
    }


def _owning_file(name: str) -> str:
    """The package file an imported dotted name lives in (``yoloz.ops.nms`` -> ``yoloz.ops``)."""
    while name not in PACKAGE_FILES and "." in name:
        name = name.rsplit(".", 1)[0]
    return name


IMPORTS = {name: imported_files(path) for name, path in PACKAGE_FILES.items()}


def reachable(start: str) -> set[str]:
    """Every package file ``start`` imports, directly or through others."""
    seen: set[str] = set()
    todo = [start]
    while todo:
        for name in IMPORTS.get(todo.pop(), set()):
            if name not in seen:
                seen.add(name)
                todo.append(name)
    return seen


def test_the_graph_sees_function_local_and_type_checking_imports():
    assert "yoloz.module" in IMPORTS["yoloz.loading"]
    assert "yoloz.inference" in IMPORTS["yoloz"]  # under TYPE_CHECKING only
    assert {"yoloz.export.exporter", "yoloz.export.runtime"} <= IMPORTS["yoloz.export"]


def test_no_two_files_of_the_package_import_each_other():
    loops = sorted(
        (name, other)
        for name in IMPORTS
        for other in reachable(name)
        if other != name and name in reachable(other) and name < other
    )
    assert not loops, f"import loops (a function-local import is one too): {loops}"


@pytest.mark.parametrize("name", sorted(n for n in PACKAGE_FILES if n.startswith("yoloz.cli.")))
def test_a_command_imports_the_package_and_common_only(name):
    commands = {m for m in IMPORTS[name] if m.startswith("yoloz.cli")}
    assert commands <= {"yoloz.cli.common"}, commands


def test_nothing_outside_the_commands_imports_them():
    outside = [p for n, p in PACKAGE_FILES.items() if not n.startswith("yoloz.cli")]
    for path in [*outside, *python_files(ROOT / "tools")]:
        assert not any(m.startswith("yoloz.cli") for m in imported_files(path)), path


def test_the_training_module_never_reaches_prediction_or_export_code():
    above = ("yoloz.inference", "yoloz.sources", "yoloz.slicing", "yoloz.export", "yoloz.tasks")
    reached = sorted(m for m in reachable("yoloz.module") if m.startswith(above))
    assert not reached, reached


def test_callbacks_and_low_floors_never_import_what_runs_them():
    for name in PACKAGE_FILES:
        if name.startswith("yoloz.callbacks"):
            assert "yoloz.module" not in reachable(name), name
    for floor in ("yoloz.detections", "yoloz.ops", "yoloz.outputs", "yoloz.export.formats"):
        above = {"yoloz.module", "yoloz.inference", "yoloz.loading", "yoloz.tasks"}
        assert not reachable(floor) & above, floor


def test_hydra_is_imported_by_config_and_the_task_builder_only():
    allowed = {"yoloz.config", "yoloz.tasks.build"}  # build: hydra.utils.instantiate
    for name, path in PACKAGE_FILES.items():
        tree = ast.parse(path.read_text())
        modules = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        modules |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        if any(m == "hydra" or m.startswith("hydra.") for m in modules):
            assert name in allowed, name


# ------------------------------------------------------------------------ the layout table

ARCHITECTURE = ROOT / "docs" / "architecture.md"
CONFTEST = ROOT / "tests" / "conftest.py"
#: The config tree, installed as ``yoloz.conf``: the ``conf/`` row of the table names it.
CONFIG_PACKAGE = "yoloz.conf"
CODE = re.compile(r"`([^`]+)`")


@dataclasses.dataclass(frozen=True)
class LayoutRow:
    """One row of the "Package layout" table: the paths it names and what it says of them."""

    paths: tuple[str, ...]
    text: str

    @property
    def code(self) -> set[str]:
        """The words the row's text puts in backticks (``formats``, ``backbones/``, ...)."""
        return set(CODE.findall(self.text))


def layout_rows() -> list[LayoutRow]:
    """The rows of the table below ``## Package layout`` in ``docs/architecture.md``."""
    section = ARCHITECTURE.read_text().split("\n## Package layout\n", 1)[1].split("\n## ", 1)[0]
    lines = [line for line in section.splitlines() if line.startswith("|")]
    rows = []
    for line in lines[2:]:  # after the header and the separator
        cells = line.strip().strip("|").split(" | ")
        assert len(cells) == 2, line
        rows.append(LayoutRow(tuple(CODE.findall(cells[0])), cells[1]))
    return rows


def named_modules(row: LayoutRow) -> list[str]:
    """The package modules a row names (see `test_the_layout_table_names_every_module_once`)."""
    named = []
    for path in row.paths:
        target = ROOT / path
        if path.endswith(".py"):
            named.append(module_name(target))
        elif path.startswith("yoloz/") and path.endswith("/"):
            named.append(module_name(target / "__init__.py"))
            for file in sorted(target.glob("*.py")):
                if file.stem != "__init__" and (file.stem in row.code or file.name in row.code):
                    named.append(module_name(file))
            for folder in sorted(p for p in target.iterdir() if (p / "__init__.py").is_file()):
                if f"{folder.name}/" in row.code:
                    named.extend(module_name(file) for file in python_files(folder))
    return named


LAYOUT = layout_rows()


def test_the_layout_table_names_every_module_once():
    """Every ``.py`` file under ``yoloz/`` is named by exactly one row of the layout table.

    A row names a module by its path (``yoloz/export/formats.py``), or names a folder
    (``yoloz/export/``): then the folder's ``__init__.py``, each module of the folder whose stem
    (or file name) the row's text puts in backticks (`` `formats` ``, `` `common.py` ``), and every
    module below a subfolder it puts in backticks with a slash (`` `backbones/` ``). The config
    tree (``yoloz.conf``) is the ``conf/`` row's.
    """
    named = [module for row in LAYOUT for module in named_modules(row)]
    twice = sorted({module for module in named if named.count(module) > 1})
    assert not twice, f"named by more than one row: {twice}"
    missing = sorted(set(PACKAGE_FILES) - set(named) - {CONFIG_PACKAGE})
    assert not missing, f"modules the layout table does not name: {missing}"


def test_every_path_and_folder_the_layout_table_names_exists():
    for row in LAYOUT:
        for path in row.paths:
            assert (ROOT / path).exists(), path
            if path.startswith("yoloz/") and path.endswith("/"):
                subfolders = [
                    word for word in row.code if word.endswith("/") and word.count("/") == 1
                ]
                for folder in subfolders:
                    assert (ROOT / path / folder / "__init__.py").is_file(), (path, folder)
    assert any("conf/" in row.paths for row in LAYOUT)


def test_the_fixtures_the_layout_table_names_are_the_conftests():
    """The names in backticks of the ``tests/`` row are fixtures of ``tests/conftest.py``."""
    fixtures = {
        node.name
        for node in ast.parse(CONFTEST.read_text()).body
        if isinstance(node, ast.FunctionDef)
        and any("fixture" in ast.unparse(decorator) for decorator in node.decorator_list)
    }
    (tests_row,) = [row for row in LAYOUT if "tests/" in row.paths]
    named = {word for word in tests_row.code if word.isidentifier()}
    assert named and named <= fixtures, named - fixtures


def test_the_layout_table_is_in_floor_order():
    """A row's modules import nothing named by a row below it (the floors go up the table)."""
    floor = {module: index for index, row in enumerate(LAYOUT) for module in named_modules(row)}
    upward = sorted(
        (module, imported)
        for module, index in floor.items()
        for imported in IMPORTS[module]
        if floor.get(imported, -1) > index
    )
    assert not upward, f"modules importing a row below theirs: {upward}"
