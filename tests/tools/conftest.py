from types import ModuleType

import pytest


@pytest.fixture(scope="session")
def compare_detections(load_tool) -> ModuleType:
    return load_tool("compare_detections")


@pytest.fixture(scope="session")
def cpu_study(load_tool) -> ModuleType:
    load_tool("bench_latency")  # cpu_study imports these as sibling scripts
    load_tool("parity_yolov5")
    return load_tool("cpu_study")


@pytest.fixture(scope="session")
def bench_dataloader(load_tool) -> ModuleType:
    return load_tool("bench_dataloader")


@pytest.fixture(scope="session")
def bench_train_step(load_tool) -> ModuleType:
    return load_tool("bench_train_step")
