import importlib.util
import os
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import pytest
import torch

TOOLS = Path(__file__).resolve().parents[1] / "tools"

torch.set_num_threads(max(1, min(2, os.cpu_count() or 1)))


@pytest.fixture(autouse=True)
def _isolated_cache(tmp_path_factory, monkeypatch):
    """Keeps every test's caches out of the user's home directory."""
    monkeypatch.setenv("YOLOZ_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "yoloz-cache"))


def _load_tool(name: str) -> ModuleType:
    """Imports ``tools/<name>.py`` as the module ``name`` (the tools folder is not a package)."""
    if name in sys.modules:
        return sys.modules[name]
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
    from yoloz.cli.train import train_from_overrides
    from yoloz.data.synthetic import SyntheticConfig, generate_dataset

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
                "model=yolov5_n",
                f"data={data_yaml}",
                "img_size=64",
                "batch_size=4",
                "workers=0",
                "trainer.max_epochs=1",
                "module.anchor_generations=20",
                "logger=none",
                "test_after_fit=false",
                "data.persistent_workers=false",
            ],
            output_dir=root / "test_cmd_run",
        )
    run_dir = Path(result["run_dir"])
    assert (run_dir / "best.ckpt").is_file() and (run_dir / "config.yaml").is_file()
    return run_dir
