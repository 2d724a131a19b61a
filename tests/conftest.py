import contextlib
import dataclasses
import importlib.util
import logging
import os
import subprocess
import sys
import textwrap
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
TOOLS = ROOT / "tools"

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))

#: A tiny training run: yolov5_n at 64 px, batches of 4 (nominal 4), no loader workers, 20
#: anchor-fit generations, 2 warm-up iterations, quiet output. Tests add their data size and
#: budget (epochs, batches, latency images) through ``tiny_overrides``.
TINY_OVERRIDES = (
    "model=yolov5_n",
    "img_size=64",
    "batch_size=4",
    "nominal_batch_size=4",
    "workers=0",
    "+data.progress=false",
    "module.anchor_generations=20",
    "module.warmup_min_iters=2",
    "trainer.enable_progress_bar=false",
    "trainer.enable_model_summary=false",
)


@pytest.fixture(scope="session")
def tiny_overrides() -> tuple[str, ...]:
    """`TINY_OVERRIDES`: ``train_from_overrides([*tiny_overrides, "trainer.max_epochs=1"])``."""
    return TINY_OVERRIDES


@pytest.fixture(autouse=True, scope="session")
def _isolated_cache(tmp_path_factory) -> Iterator[None]:
    """Keeps every test's caches out of the user's home directory.

    Session-scoped, so it is in place before the session fixtures (a trained run, a generated
    dataset) build anything; subprocesses inherit it.
    """
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("YOLOZ_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "yoloz-cache"))
        yield


def _load_tool(name: str) -> ModuleType:
    """Imports ``tools/<name>.py`` as the module ``name`` (the tools folder is not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    if str(TOOLS) not in sys.path:  # a tool imports its sibling helpers (reference_yolov5)
        sys.path.append(str(TOOLS))
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while it executes
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def load_tool() -> Callable[[str], ModuleType]:
    """``load_tool("bench_latency")``: a script of ``tools/`` imported as a module."""
    return _load_tool


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory) -> Path:
    """A one-epoch yolov5_n run at 64 px on 12 synthetic images: best.ckpt and config.yaml."""
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset
    from yoloz.tasks.api import train_from_overrides

    root = tmp_path_factory.getbasetemp()
    data_yaml = generate_dataset(
        root / "test_cmd_data",
        SyntheticConfig(num_images=12, width=320, height=192, seed=5),
        1,
        False,
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("YOLOZ_CACHE_DIR", str(root / "yoloz-cache"))
        result = train_from_overrides(
            [
                *TINY_OVERRIDES,
                f"data={data_yaml}",
                "trainer.max_epochs=1",
                "logger=none",
                "test_after_fit=false",
                "data.persistent_workers=false",
            ],
            output_dir=root / "test_cmd_run",
        )
    run_dir = Path(result["run_dir"])
    assert (run_dir / "best.ckpt").is_file() and (run_dir / "config.yaml").is_file()
    return run_dir


def _untrained_checkpoint(root: Path, img_size: int = 128) -> Path:
    """A yoloz checkpoint of a fresh yolov5_n (4 cone classes) saved by a Trainer.

    Cached on disk under ``root`` (``tiny.ckpt``) so the test modules of one run share it.
    """
    path = root / "tiny.ckpt"
    if path.exists():
        return path
    import lightning as L

    from yoloz.classes import CONE_CLASSES
    from yoloz.models import model_config
    from yoloz.module import YoloZModule

    root.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    module = YoloZModule(
        model=model_config("yolov5_n"),
        num_classes=4,
        class_names=list(CONE_CLASSES),
        hyp={"lr0": 0.01, "lrf": 0.01},
        img_size=img_size,
    )
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    trainer.strategy.connect(module)
    trainer.save_checkpoint(root / "tmp.ckpt")
    (root / "tmp.ckpt").rename(path)
    return path


@pytest.fixture(scope="session")
def untrained_checkpoint() -> Callable[..., Path]:
    """``untrained_checkpoint(folder, img_size=128)``: a fresh yolov5_n checkpoint file."""
    return _untrained_checkpoint


def _quiet_trainer(callbacks: Sequence[Any], tmp_path: Path) -> Any:
    """A CPU Trainer without loggers, checkpoints, bars or summary, running ``callbacks``."""
    import lightning as L

    return L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=list(callbacks),
        default_root_dir=tmp_path,
    )


@pytest.fixture
def quiet_trainer() -> Callable[[Sequence[Any], Path], Any]:
    """`_quiet_trainer`: ``quiet_trainer([callback], tmp_path).test(module, loader)``."""
    return _quiet_trainer


@pytest.fixture
def run_command(monkeypatch, capsys, tmp_path) -> Callable[..., tuple[int, str, str]]:
    """Runs a command's ``main`` in this process, from ``tmp_path``: (status, stdout, stderr).

    The console script calls the same ``main``; in-process the imports are paid once per test
    session instead of once per call.
    """
    import importlib
    import sys

    def run(command: str, *args: str) -> tuple[int, str, str]:
        module = importlib.import_module(f"yoloz.cli.{command.removeprefix('yoloz-')}")
        monkeypatch.chdir(tmp_path)
        monkeypatch.setattr(sys, "argv", [command, *args])
        status = 0
        with _logging_restored():  # a Hydra job configures logging onto the captured streams
            try:
                module.main()
            except SystemExit as stop:
                code = stop.code
                status = code if isinstance(code, int) else (0 if code is None else 1)
        out, err = capsys.readouterr()
        return status, out, err

    return run


@contextlib.contextmanager
def _logging_restored() -> Iterator[None]:
    """Puts back every logger's handlers, level and disabled flag as they were before."""
    loggers = [logging.getLogger(), *map(logging.getLogger, list(logging.root.manager.loggerDict))]
    saved = [(lg, lg.handlers[:], lg.level, lg.disabled, lg.propagate) for lg in loggers]
    # a handler's stream too: a progress bar may wrap the stream of a console handler
    streams = [
        (handler, handler.stream)
        for lg in loggers
        for handler in lg.handlers
        if type(handler) is logging.StreamHandler
    ]
    # Hydra's job logging (``logging.config.dictConfig``) closes every handler in the process;
    # in a process of its own a command would find none of the handlers earlier tests left
    # (absl's closes a stream it was given, such as a capture of an earlier test).
    earlier_handlers = logging._handlerList[:]
    del logging._handlerList[:]
    try:
        yield
    finally:
        logging._handlerList[:0] = earlier_handlers
        for handler, stream in streams:
            if handler.stream is not stream:
                handler.setStream(stream)
        for lg, handlers, level, disabled, propagate in saved:
            lg.handlers[:] = handlers
            lg.setLevel(level)
            lg.disabled, lg.propagate = disabled, propagate
        known = {id(entry[0]) for entry in saved}
        for name in list(logging.root.manager.loggerDict):
            lg = logging.getLogger(name)
            if id(lg) not in known:  # made during the run
                lg.handlers.clear()


@pytest.fixture
def make_tiny_module() -> Callable[..., Any]:
    """A factory of small `YoloZModule`s: yolov5_n, the four cone classes, 64 px, batch 16;
    keywords replace the defaults (``hyp`` holds the YOLOv5 SGD recipe's values, which are
    scratch_low's: the module fills the other keys from there)."""
    from yoloz.models import model_config
    from yoloz.module import YoloZModule

    def make(**kwargs: Any) -> YoloZModule:
        args = {
            "model": model_config("yolov5_n"),
            "num_classes": 4,
            "class_names": ["yellow", "blue", "orange", "large_orange"],
            "hyp": {"lr0": 0.01, "lrf": 0.01, "momentum": 0.937, "weight_decay": 0.0005},
            "img_size": 64,
            "batch_size": 16,
        }
        return YoloZModule(**{**args, **kwargs})

    return make


# ------------------------------------------------------------------------ plugins

#: The metric plugin's score threshold: the one-epoch test checkpoint (`trained_run`) scores its
#: boxes between about 0.002 and 0.004, so the threshold splits its predictions.
METRIC_THRESHOLD = 0.003

FORMAT_PLUGIN = '''
"""TorchScript without extras: the export format and backend ``tsplain``."""

import warnings

import torch

from yoloz.export.formats import Backend, Format, register_backend, register_format
from yoloz.export.runtime import RuntimeModel


def write_tsplain(request):
    """Traces the model on the example input and saves it at the request's path."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the tracer's notes on shape checks
        traced = torch.jit.trace(request.model, request.example, check_trace=False)
    traced.save(str(request.path))


class PlainTorchScript(RuntimeModel):
    """Runs a ``model.tsplain`` file with torch.jit."""

    backend = "tsplain"

    def _open(self):
        self.module = torch.jit.load(str(self.path), map_location=self.device).eval()

    def forward(self, x):
        with torch.no_grad():
            return self.module(x.to(self.device))


register_format(
    Format("tsplain", "model.tsplain", "tsplain", writer=f"{__name__}:write_tsplain",
           packages=("torch",))
)
register_backend(Backend("tsplain", ("tsplain",), "torch", "", runtime=PlainTorchScript))
'''

METRIC_PLUGIN = f'''
"""Mean number of predictions per image scoring at least {METRIC_THRESHOLD}."""

from yoloz.metrics.keys import MetricKey
from yoloz.registry import METRICS

THRESHOLD = {METRIC_THRESHOLD}


@METRICS.register("boxes_per_image")
class BoxesPerImage:
    keys = (
        MetricKey(
            "boxes_per_image",
            "mean number of predictions scoring at least {METRIC_THRESHOLD} per image",
            header="boxes/img",
            digits=4,
        ),
    )

    def __init__(self, num_classes, class_names):
        self.reset()

    def reset(self):
        self.boxes = 0
        self.images = 0

    def update(self, preds, target):
        for pred in preds:
            self.boxes += int((pred["scores"] >= THRESHOLD).sum())
            self.images += 1

    def compute(self):
        return {{"boxes_per_image": self.boxes / max(self.images, 1)}}
'''


@dataclasses.dataclass(frozen=True)
class PluginSources:
    """The plugin modules the plugin tests write into throw-away packages.

    Attributes:
        export_format: Registers the export format and runtime backend ``tsplain`` (a plain
            ``torch.jit.trace`` saved as ``model.tsplain``, run by a `RuntimeModel` subclass);
            its writer is named by the module's own name, so any module name works.
        metric: Registers the metric ``boxes_per_image`` (key ``boxes_per_image``, header
            ``boxes/img``, 4 digits): predictions scoring at least ``metric_threshold`` per image.
        metric_threshold: The metric's score threshold.
    """

    export_format: str = FORMAT_PLUGIN
    metric: str = METRIC_PLUGIN
    metric_threshold: float = METRIC_THRESHOLD


@pytest.fixture(scope="session")
def plugin_sources() -> PluginSources:
    """`PluginSources`: the sources of the export format and metric plugin modules."""
    return PluginSources()


def _write_module(root: Path, dotted: str, source: str) -> Path:
    """Writes module ``dotted`` (its packages' ``__init__.py`` too) under ``root``; its file."""
    *packages, name = dotted.split(".")
    folder = root.joinpath(*packages)
    folder.mkdir(parents=True, exist_ok=True)
    for depth in range(1, len(packages) + 1):
        root.joinpath(*packages[:depth], "__init__.py").touch()
    path = folder / f"{name}.py"
    path.write_text(textwrap.dedent(source))
    return path


@pytest.fixture
def plugin_folder(tmp_path, monkeypatch) -> Iterator[Callable[..., Path]]:
    """``plugin_folder("tplab", NECKS, ...)``: ``tmp_path`` on ``sys.path`` for plugin modules.

    The registries' entries (filled first) are restored after the test, and the modules whose
    names start with the prefix are forgotten.
    """
    prefixes: list[str] = []
    before = set(sys.modules)

    def isolate(prefix: str, *registries: Any) -> Path:
        for registry in registries:
            registry.names()  # filled before the snapshot
            monkeypatch.setattr(registry, "_items", dict(registry._items))
            monkeypatch.setattr(registry, "_owners", dict(registry._owners))
        monkeypatch.syspath_prepend(str(tmp_path))
        prefixes.append(prefix)
        return tmp_path

    yield isolate
    for name in set(sys.modules) - before:
        if name.startswith(tuple(prefixes)):
            del sys.modules[name]


@pytest.fixture(scope="session")
def write_module() -> Callable[[Path, str, str], Path]:
    """``write_module(root, "mylab.fmt", source)``: a plugin module (and its packages) on disk."""
    return _write_module


def _console(
    command: str,
    args: Sequence[str],
    cwd: Path,
    path: Path | None = None,
    timeout: int = 300,
    importtime: bool = False,
) -> subprocess.CompletedProcess:
    """Runs ``yoloz-<command>`` (its module) in a fresh process, as the console script does.

    The process sees ``path`` (a plugin's folder, if any) and then the yoloz under test on its
    ``PYTHONPATH``, no other entry of this one; with ``importtime`` its stderr holds Python's
    ``-X importtime`` lines (``| torch`` once torch is imported).
    """
    env = {k: v for k, v in os.environ.items() if k not in ("YOLOZ_TRACEBACK", "PYTHONPATH")}
    env.update(PYTHONWARNINGS="ignore", OMP_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(str(p) for p in (path, ROOT) if p is not None)
    flags = ["-X", "importtime"] if importtime else []
    return subprocess.run(
        [sys.executable, *flags, "-m", f"yoloz.cli.{command}", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="session")
def console() -> Callable[..., subprocess.CompletedProcess]:
    """``console("train", args, cwd, path)``: a console script's run (`_console`)."""
    return _console


def _last_line(done: subprocess.CompletedProcess) -> str:
    """The last line a command wrote to stderr (its one-line error)."""
    return done.stderr.strip().splitlines()[-1]


@pytest.fixture(scope="session")
def last_line() -> Callable[[subprocess.CompletedProcess], str]:
    """``last_line(done)``: the last line of a finished command's stderr."""
    return _last_line
