"""The optional upstream YOLOv5 package, for the benchmarks' ``--reference`` runs.

Not a script: ``bench_latency.py``, ``bench_train_step.py`` and ``bench_dataloader.py`` import
it from this folder. yoloz itself never imports ``yolov5``; install it beside yoloz as the
README says (Models -> CPU latency) to time the reference.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import logging
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType


def require_yolov5(*modules: str) -> list[ModuleType]:
    """Imports ``yolov5`` submodules (``"models.yolo"``, ...); returns them in order.

    Raises:
        SystemExit: when the ``yolov5`` package is not installed (one line naming the fix).
    """
    try:
        return [importlib.import_module(f"yolov5.{name}" if name else "yolov5") for name in modules]
    except ImportError as error:
        raise SystemExit(
            f"--reference needs the upstream implementation: pip install yolov5 ({error})"
        ) from error


def model_yaml(preset: str) -> Path:
    """The upstream model YAML of a ``yolov5_<scale>`` preset (``yolov5s.yaml``)."""
    (package,) = require_yolov5("")
    scale = preset.rsplit("_", 1)[-1]
    return Path(package.__file__).parent / "models" / f"yolov5{scale}.yaml"


@contextlib.contextmanager
def quiet_upstream(level: int = logging.INFO) -> Iterator[None]:
    """Hides the upstream package's logging (up to ``level``), progress bars and prints."""
    logging.disable(level)
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        logging.disable(logging.NOTSET)
