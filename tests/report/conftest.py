import json
from collections.abc import Callable
from pathlib import Path

import pytest

SCALE_MULT = {
    "n": (0.33, 0.25),
    "s": (0.33, 0.50),
    "m": (0.67, 0.75),
    "l": (1.0, 1.0),
    "x": (1.33, 1.25),
}


def _model_cfg(
    scale: str,
    name: str | None = None,
    backbone: str = "cspdarknet",
    neck: str = "pan",
    levels=(3, 4, 5),
    anchors: int = 3,
    anchor_mode="default",
    depth: float | None = None,
    width: float | None = None,
    unused_levels: str | None = None,
) -> dict:
    """A resolved model config as ``yoloz-train`` stores it under ``config.model``.

    ``unused_levels`` is left out (older files) unless given; layouts below P5 drop P5 by
    default, as the study's overlays do.
    """
    d, w = SCALE_MULT[scale]
    if unused_levels is None and max(levels) < 5:
        unused_levels = "drop"
    extra = {} if unused_levels is None else {"unused_levels": unused_levels}
    return {
        **extra,
        "backbone": {"name": backbone, "weights": None},
        "neck": {"name": neck},
        "head": {"name": "detect"},
        "name": name or f"yolov5_{scale}",
        "depth_multiple": d if depth is None else depth,
        "width_multiple": w if width is None else width,
        "levels": list(levels),
        "anchors_per_level": anchors,
        "anchors": anchor_mode,
    }


def _write_run(
    folder: Path,
    model: dict,
    map50: float,
    small: float,
    latency: float,
    subset: bool = True,
    tags=None,
    lr0: float = 0.01,
    seed: int = 0,
    epochs: int = 36,
    img_size: int = 256,
    small_input: float | None = None,
    total: float | None = None,
) -> Path:
    """Writes a ``results.json`` shaped like `yoloz.cli.common.run_test`'s.

    All-class mAP@0.5 and small mAP@0.5 are 0.01 below the given subset figures; the batch-1
    inference latency is ``latency`` and the total ``total`` (default ``latency + 5``).
    """
    folder.mkdir(parents=True, exist_ok=True)
    metrics = {
        "map": map50 / 2,
        "map50": map50 - 0.01,
        "map75": map50 / 3,
        "map50_small": small - 0.01,
        "map50_medium": map50,
        "map50_large": -1.0,  # COCO's "no objects in this bin"
        "ap50_per_class": [map50, map50, 0.0, 0.0],
    }
    if subset:
        metrics.update({"map50_subset": map50, "map50_small_subset": small})
    if small_input is not None:
        metrics.update({"map50_small_input": small_input, "map50_small_subset_input": small})
    config = {
        "task_name": "train",
        "seed": seed,
        "img_size": img_size,
        "model": model,
        "data": {"data": "synthetic", "img_size": img_size},
        "hyp": {"lr0": lr0, "lrf": 0.01, "optimizer": "AdamW"},
        "trainer": {"max_epochs": epochs, "accelerator": "cpu"},
    }
    if tags is not None:
        config["tags"] = tags
    total = latency + 5.0 if total is None else total
    results = {
        "model": model["name"],
        "params": 1_769_329,
        "gflops": 0.66,
        "img_size": img_size,
        "device": "cpu",
        "metrics": metrics,
        "latency": {"inference_ms": latency, "nms_ms": 4.0, "latency_ms": total},
        "latency_ms": total,
        "model_config": model,
        "config": config,
    }
    path = folder / "results.json"
    path.write_text(json.dumps(results, indent=2))
    return path


@pytest.fixture()
def model_cfg() -> Callable[..., dict]:
    return _model_cfg


@pytest.fixture()
def write_run() -> Callable[..., Path]:
    return _write_run


@pytest.fixture()
def multirun(tmp_path: Path) -> Path:
    """A multirun of 7 finished jobs at S and M and one crashed job."""
    root = tmp_path / "multirun" / "2026-01-01" / "10-00-00"
    _write_run(root / "0", _model_cfg("s"), 0.90, 0.80, 100.0, seed=0)
    _write_run(root / "1", _model_cfg("s"), 0.92, 0.84, 110.0, seed=1)  # baseline's 2nd seed
    _write_run(root / "2", _model_cfg("s", backbone="resnet50"), 0.93, 0.86, 150.0)
    _write_run(
        root / "3", _model_cfg("s", levels=(2, 3, 4), anchor_mode="auto"), 0.95, 0.924, 126.0
    )
    _write_run(root / "4", _model_cfg("s", depth=0.67), 0.91, 0.83, 120.0)
    _write_run(root / "5", _model_cfg("m"), 0.80, 0.70, 200.0)
    _write_run(root / "6", _model_cfg("m", width=1.0, anchors=5, neck="fpn"), 0.88, 0.77, 300.0)
    (root / "7").mkdir()  # a job that crashed before writing results
    return tmp_path / "multirun"
