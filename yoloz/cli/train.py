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
prints its choice (`yoloz.tasks.api.quickstart_overrides`).

A run folder (``runs/train/<date>_<time>`` or, under ``--multirun``, one numbered folder per
job in ``runs/train/multirun/<date>_<time>``) holds ``config.yaml`` (the resolved config),
``anchors.yaml``, ``best.ckpt`` (best val mAP@0.5), ``last.ckpt``, ``metrics.csv`` and, after
fit, ``results.json`` with the test results of ``best.ckpt`` (`yoloz.tasks.train.train`).

Each job returns the metric named by ``optimized_metric`` (default ``val/map50``, the val
mAP@0.5 of ``best.ckpt``; ``test/<key>`` reads the test results), so Hydra's Optuna sweeper can
optimise it (``hparams_search=optuna_lr``). Under ``--multirun`` a failing job does not end the
sweep: its one-line error and overrides go to ``failed.json`` in the sweep folder (and its job
folder), and the job returns None, which the Optuna sweeper counts as a failed trial
(`yoloz.cli.common.record_failed_job`). A single run prints the
line and exits with status 2, as every command does.

The same composition, run and metric from Python: `yoloz.tasks.api` (`compose_config`,
`train_from_overrides`, `optimized_metric`; importable from here too, for older code).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from yoloz.cli.common import (
    check_command_line,
    fit_loader_workers_to_launcher,
    is_multirun,
    label_parallel_job_output,
    normalise_overrides,
    print_help,
    quiet_expected_warnings,
    record_failed_job,
    report_errors,
    wants_help,
)
from yoloz.config import cuda_available, hydra_job, run_hydra

if TYPE_CHECKING:
    from omegaconf import DictConfig

    from yoloz.tasks.api import compose_config, optimized_metric, train_from_overrides

__all__ = [
    "command_overrides",
    "compose_config",
    "main",
    "optimized_metric",
    "train_from_overrides",
]

#: The primary config of ``yoloz-train`` (`yoloz.tasks.api.CONFIG_NAME`).
CONFIG_NAME = "train"
#: Hydra groups this command supports beyond those of ``conf/train.yaml`` (sweep launchers).
HYDRA_GROUPS = ("hydra/launcher",)
#: The Python API, importable from here too (it imports PyTorch and Lightning on first use).
API = ("compose_config", "optimized_metric", "train_from_overrides")


def __getattr__(name: str) -> Any:
    """`API` names from `yoloz.tasks.api`, imported on first use (PEP 562)."""
    if name in API:
        from yoloz.tasks import api

        return getattr(api, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def command_overrides(arguments: Sequence[str]) -> tuple[list[str], str | None]:
    """The arguments a ``yoloz-train`` command line stands for, and the quickstart note.

    `yoloz.tasks.api.train_overrides` on this machine (a CUDA device or not).
    """
    from yoloz.tasks.api import train_overrides

    return train_overrides(arguments, cuda_available())


def _train_and_measure(cfg: DictConfig, overrides: Sequence[str]) -> float | None:
    from yoloz.quiet import one_line_per_lightning_message
    from yoloz.tasks.api import optimized_metric
    from yoloz.tasks.train import train

    one_line_per_lightning_message()  # Lightning is imported now

    result = train(cfg, overrides)
    return optimized_metric(cfg.get("optimized_metric"), result)


def _train_task(cfg: DictConfig) -> float | None:
    quiet_expected_warnings()  # a sweep's worker process runs this function, not main
    job = hydra_job()
    overrides = list(job.overrides.task) if job is not None else []
    label_parallel_job_output()
    fit_loader_workers_to_launcher()
    if is_multirun():
        return record_failed_job(_train_and_measure)(cfg, overrides)
    return report_errors(_train_and_measure)(cfg, overrides)


def main() -> None:
    """Console entry point of ``yoloz-train``."""
    arguments = sys.argv[1:]
    if wants_help(arguments):
        print_help("yoloz-train", CONFIG_NAME, __doc__, extra_groups=HYDRA_GROUPS, multirun=True)
    # Checked before PyTorch loads: the quickstart's choice asks it for a CUDA device.
    check_command_line(CONFIG_NAME, normalise_overrides(arguments))
    quiet_expected_warnings()
    arguments, note = command_overrides(arguments)
    if note:
        print(note, file=sys.stderr)
    run_hydra(CONFIG_NAME, _train_task, arguments)


if __name__ == "__main__":
    main()
