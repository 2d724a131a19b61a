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

Each job returns the metric named by ``optimized_metric`` (default ``val/map50``, the val
mAP@0.5 of ``best.ckpt``; ``test/<key>`` reads the test results), so Hydra's Optuna sweeper can
optimise it (``hparams_search=optuna_lr``). Under ``--multirun`` a failing job does not end the
sweep: its one-line error and overrides go to ``failed.json`` in the sweep folder (and its job
folder), and the job returns None, which the Optuna sweeper counts as a failed trial
(`yoloz.cli.common.record_failed_job`). A single run prints the
line and exits with status 2, as every command does.
"""

from __future__ import annotations

import datetime
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, open_dict

from yoloz.cli.common import (
    fit_loader_workers_to_launcher,
    is_multirun,
    normalise_overrides,
    quickstart_overrides,
    quiet_expected_warnings,
    record_failed_job,
    report_errors,
)
from yoloz.config import compose, cuda_available, run_hydra
from yoloz.errors import ConfigError
from yoloz.tasks.train import train

log = logging.getLogger(__name__)

CONFIG_NAME = "train"

#: Prefix of ``optimized_metric`` values read from the test results of ``best.ckpt``.
TEST_PREFIX = "test/"


def command_overrides(arguments: Sequence[str]) -> tuple[list[str], str | None]:
    """The arguments a ``yoloz-train`` command line stands for, and the quickstart note.

    The quickstart's overrides go right before the user's first override (after flags such as
    ``-m``), or at the end: Hydra's parser takes the overrides as one run of positionals, so
    overrides on both sides of a flag are an error ("unrecognized arguments").
    """
    overrides = normalise_overrides(list(arguments))
    extra, note = quickstart_overrides(
        [a for a in overrides if not a.startswith("-")], cuda_available()
    )
    first = next(
        (i for i, a in enumerate(overrides) if "=" in a and not a.startswith("-")), len(overrides)
    )
    return [*overrides[:first], *extra, *overrides[first:]], note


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


def optimized_metric(name: str | None, result: dict[str, Any]) -> float | None:
    """The value of the metric a sweep optimises, from what `yoloz.tasks.train.train` returned.

    Args:
        name: ``optimized_metric`` of the config: the monitored metric of ``best.ckpt``
            (``val/map50`` by default: its best value, stored in the checkpoint by
            ``ModelCheckpoint``), ``test/<key>`` for a key of the test results of ``best.ckpt``
            (``test/map50``, ``test/map50_small``, ...), or None for no metric.
        result: The dict `yoloz.tasks.train.train` returned.

    Returns:
        The value as a float, or None when ``name`` is None or the run has no validated
        checkpoint or no test (the Optuna sweeper counts None as a failed trial; NaN would
        stop it).

    Raises:
        ConfigError: When ``name`` is neither the checkpoint's monitor nor a test result key.
    """
    if not name:
        return None
    name = str(name)
    if name.startswith(TEST_PREFIX):
        metrics = (result.get("results") or {}).get("metrics") or {}
        if not metrics:
            log.warning("optimized_metric=%s: no test results (test_after_fit=false?)", name)
            return None
        key = name[len(TEST_PREFIX) :]
        value = metrics.get(key)
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            numeric = sorted(k for k, v in metrics.items() if isinstance(v, (int, float)))
            raise ConfigError(
                f"optimized_metric={name}: no such test metric; the test results have "
                + ", ".join(f"{TEST_PREFIX}{k}" for k in numeric)
            )
        return float(value)
    best = result.get("best_ckpt")
    if not best:
        log.warning("optimized_metric=%s: no best.ckpt (no validation ran)", name)
        return None
    from yoloz.checkpoint import load_checkpoint_file

    states = load_checkpoint_file(best).get("callbacks") or {}
    monitors = []
    for state in states.values():
        if isinstance(state, dict) and state.get("monitor"):
            monitors.append(str(state["monitor"]))
            if state["monitor"] == name and state.get("best_model_score") is not None:
                return float(state["best_model_score"])
    raise ConfigError(
        f"optimized_metric={name}: best.ckpt is chosen by {', '.join(monitors) or 'no metric'}; "
        f"name that, or a test metric ({TEST_PREFIX}map50, {TEST_PREFIX}map50_small, ...)"
    )


def _train_and_measure(cfg: DictConfig, overrides: Sequence[str]) -> float | None:
    result = train(cfg, overrides)
    return optimized_metric(cfg.get("optimized_metric"), result)


def _train_task(cfg: DictConfig) -> float | None:
    from hydra.core.hydra_config import HydraConfig

    initialized = HydraConfig.initialized()
    overrides = list(HydraConfig.get().overrides.task) if initialized else []
    fit_loader_workers_to_launcher()
    if initialized and is_multirun():
        return record_failed_job(_train_and_measure)(cfg, overrides)
    return report_errors(_train_and_measure)(cfg, overrides)


def main() -> None:
    """Console entry point of ``yoloz-train``."""
    quiet_expected_warnings()
    arguments, note = command_overrides(sys.argv[1:])
    if note:
        print(note, file=sys.stderr)
    run_hydra(CONFIG_NAME, _train_task, arguments)


if __name__ == "__main__":
    main()
