"""``yoloz-train``: train a detector with Hydra-composed configs (``conf/train.yaml``).

Usage::

    yoloz-train                                   # quickstart: synthetic cones, machine-sized
    yoloz-train model=yoloz_m data=path/to/data.yaml trainer=ddp trainer.devices=4 hyp.lr0=0.02
    yoloz-train experiment=study_deep scale=m     # a study overlay
    yoloz-train --multirun model=yolov5_s,yoloz_s seed=0,1
    yoloz-train resume=last                       # newest run under runs/train
    yoloz-train resume=runs/train/2026-01-01_12-00-00/last.ckpt

``data=<file>.yaml`` (any path to a YOLO ``data.yaml``) is turned into ``data=yolo
data.path=<file>``, so datasets outside the package need no config file of their own. Without
``experiment=`` (or a sweep, or ``resume=``) the command picks the quickstart for the machine and
prints its choice (`yoloz.cli.common.quickstart_overrides`).

A run folder (``runs/train/<date>_<time>`` or, under ``--multirun``, one numbered folder per
job in ``runs/train/multirun/<date>_<time>``) holds ``config.yaml`` (the resolved config),
``anchors.yaml``, ``best.ckpt`` (best val mAP@0.5), ``last.ckpt``, ``metrics.csv`` and, after
fit, ``results.json`` with the test results of ``best.ckpt`` (`yoloz.tasks.train.train`).
"""

from __future__ import annotations

import datetime
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, open_dict

from yoloz.cli.common import (
    normalise_overrides,
    quickstart_overrides,
    quiet_expected_warnings,
    report_errors,
)
from yoloz.config import compose, cuda_available, run_hydra
from yoloz.tasks.train import train

CONFIG_NAME = "train"


def command_overrides(arguments: Sequence[str]) -> tuple[list[str], str | None]:
    """The overrides a ``yoloz-train`` command line stands for, and the quickstart note."""
    overrides = normalise_overrides(list(arguments))
    extra, note = quickstart_overrides(
        [a for a in overrides if not a.startswith("-")], cuda_available()
    )
    return [*extra, *overrides], note


def compose_config(
    overrides: Sequence[str] = (), output_dir: str | Path | None = None
) -> DictConfig:
    """Composes the training config as ``yoloz-train`` does (no command line, no chdir).

    Args:
        overrides: Hydra overrides, as on the command line (``data=<file>.yaml`` allowed; the
            machine's quickstart applies as on the command line).
        output_dir: Run folder; default ``<paths.runs_dir>/<date>_<time>``.

    Returns:
        The composed config with ``paths.output_dir`` set.
    """
    cfg = compose(CONFIG_NAME, command_overrides(overrides)[0])
    with open_dict(cfg):
        if output_dir is None:
            stamp = datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
            output_dir = Path(cfg.paths.runs_dir) / stamp
        cfg.paths.output_dir = str(output_dir)
    return cfg


def train_from_overrides(
    overrides: Sequence[str] = (), output_dir: str | Path | None = None
) -> dict[str, Any]:
    """Python API: composes the config like ``yoloz-train`` and trains.

    Args:
        overrides: Hydra overrides, e.g. ``["model=yolov5_n", "trainer.max_epochs=3"]``.
        output_dir: Run folder (default: a new timestamped folder under ``runs/train``).

    Returns:
        See `yoloz.tasks.train.train`.
    """
    return train(compose_config(overrides, output_dir), normalise_overrides(list(overrides)))


@report_errors
def _train_task(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    train(cfg, overrides)


def main() -> None:
    """Console entry point of ``yoloz-train``."""
    quiet_expected_warnings()
    arguments, note = command_overrides(sys.argv[1:])
    if note:
        print(note, file=sys.stderr)
    run_hydra(CONFIG_NAME, _train_task, arguments)


if __name__ == "__main__":
    main()
