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
