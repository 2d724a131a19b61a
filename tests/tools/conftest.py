import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def load_tool(name: str) -> ModuleType:
    """Imports ``tools/<name>.py`` as a module (the tools folder is not a package)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def compare_detections() -> ModuleType:
    return load_tool("compare_detections")


@pytest.fixture(scope="session")
def cpu_study() -> ModuleType:
    load_tool("bench_latency")  # the study's latency round-robin reuses its timer
    return load_tool("cpu_study")
