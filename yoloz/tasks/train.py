"""The training task: compose-independent training from a config, resume, run folder files.

`train` is what ``yoloz-train`` runs for each job (and `yoloz.tasks.api.train_from_overrides` in
Python): it builds the trainer, data module and module (`yoloz.tasks.build`), fits, and tests the
best checkpoint (`yoloz.tasks.test.run_test`), so a run folder ends with ``results.json``.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import signal
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import yaml
from lightning.fabric.utilities.rank_zero import rank_zero_only
from lightning.pytorch.callbacks import Callback, ModelSummary
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf, open_dict

from yoloz.callbacks import AutoAnchor, LatencyCallback, RunCheckpoint
from yoloz.callbacks.csv_history import CSVHistory
from yoloz.callbacks.interrupt import InterruptCheckpoint
from yoloz.callbacks.progress import add_default_progress_bar
from yoloz.callbacks.summary import DetectorSummary
from yoloz.checkpoint import load_checkpoint_file
from yoloz.config import hydra_job
from yoloz.errors import CheckpointError, ConfigError
from yoloz.module import YoloZModule
from yoloz.plain import to_plain
from yoloz.plugins import CONFIG_KEY as PLUGINS_KEY
from yoloz.plugins import import_plugins
from yoloz.registry import CALLBACKS
from yoloz.settings import LatencySettings, latency_settings
from yoloz.tasks.build import (
    best_checkpoint,
    build_datamodule,
    build_module,
    build_trainer,
    instantiate_group,
    per_device_batch,
)
from yoloz.tasks.test import default_test_callbacks, run_test

log = logging.getLogger(__name__)

GROUPS = (
    "model",
    "data",
    "scale",
    "hyp",
    "trainer",
    "callbacks",
    "logger",
    "experiment",
    "hydra",
)

RESOLVED_CONFIG = "config.yaml"


def find_last_checkpoint(runs_dir: str | Path) -> Path:
    """Returns the newest ``last.ckpt`` below ``runs_dir``.

    Raises:
        CheckpointError: If there is none.
    """
    root = Path(runs_dir)
    candidates = sorted(root.rglob("last.ckpt"), key=lambda p: p.stat().st_mtime)
    if not candidates:
        raise CheckpointError(f"resume=last: no last.ckpt found under {root}")
    return candidates[-1]


def resolve_resume(cfg: DictConfig, cli_overrides: Sequence[str] = ()) -> DictConfig:
    """Turns ``resume=PATH|last`` into the config of the run being resumed.

    The checkpoint is validated (``weights_only`` load); the run's saved ``config.yaml`` becomes
    the config, with the command line's plain value overrides (e.g. ``trainer.max_epochs=200``)
    applied on top and ``paths.output_dir`` kept as the original run folder.

    Args:
        cfg: The composed config (its ``resume`` set).
        cli_overrides: The command line's overrides.

    Returns:
        The config to train with; ``resume`` holds the checkpoint's absolute path.

    Raises:
        CheckpointError: If the checkpoint is missing or unsafe.
        ConfigError: If a config group is changed on resume.
    """
    request = str(cfg.resume)
    ckpt = find_last_checkpoint(cfg.paths.runs_dir) if request == "last" else Path(request)
    load_checkpoint_file(ckpt)
    ckpt = ckpt.resolve()
    saved = ckpt.parent / RESOLVED_CONFIG
    if saved.is_file():
        base = OmegaConf.create(yaml.safe_load(saved.read_text()))
        for arg in cli_overrides:
            key, sep, value = arg.lstrip("+~").partition("=")
            if not sep or key == "resume" or key.startswith("hydra"):
                continue
            if key in GROUPS:
                raise ConfigError(
                    f"resume: cannot change the config group {key!r} of the run in {ckpt.parent}"
                )
            OmegaConf.update(base, key, yaml.safe_load(value), force_add=True)
        cfg = base
    log.info("resuming from %s", ckpt)
    with open_dict(cfg):
        cfg.resume = str(ckpt)
        cfg.paths.output_dir = str(ckpt.parent)
    return cfg


class RunFolderCallback(Callback):
    """Writes the resolved config into the run folder at fit start.

    ``anchors.yaml`` is written by `yoloz.callbacks.AutoAnchor`.
    """

    def __init__(self, out_dir: str | Path, config: Mapping[str, Any]) -> None:
        self.out_dir = Path(out_dir)
        self.config = dict(config)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Writes ``config.yaml`` (global rank 0)."""
        if trainer.is_global_zero:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            path = self.out_dir / RESOLVED_CONFIG
            path.write_text(yaml.safe_dump(self.config, sort_keys=False))


@rank_zero_only
def say(line: str) -> None:
    """Prints one line of the run's own output (global rank 0 only)."""
    print(line, flush=True)


def remove_stray_run_folder(run_dir: Path) -> None:
    """Removes the folder Hydra made for a resumed run, which continues in ``run_dir``.

    Only a folder that holds nothing but Hydra's own files (``.hydra/``, ``*.log``) is removed.
    """
    job = hydra_job()
    if job is None:
        return
    stray = Path(str(job.runtime.output_dir)).resolve()
    if stray == run_dir.resolve() or not stray.is_dir():
        return
    if all(p.name == ".hydra" or p.suffix == ".log" for p in stray.iterdir()):
        shutil.rmtree(stray, ignore_errors=True)


def describe_data(data: Mapping[str, Any]) -> str:
    """The dataset of a ``data`` config node, in a few words."""
    if data.get("data") == "synthetic":
        images = (data.get("synthetic") or {}).get("num_images")
        return f"synthetic cones ({images} images)" if images else "synthetic cones"
    return str(data.get("path") or data.get("data") or data.get("_target_"))


def describe_run(cfg: DictConfig, trainer: L.Trainer, out_dir: Path) -> list[str]:
    """The first lines of a run: model, image size, epochs, device, dataset, output folder."""
    epochs = trainer.max_epochs if not trainer.fast_dev_run else "fast_dev_run"
    processes = int(trainer.num_devices) * int(trainer.num_nodes)
    device = str(trainer.strategy.root_device)
    if processes > 1:
        device += f" ({processes} processes)"
    return [
        f"model: {cfg.model.get('name')}, image size {cfg.img_size}, batch {cfg.batch_size}, "
        f"epochs {epochs}",
        f"device: {device}, precision {trainer.precision}",
        f"data: {describe_data(to_plain(cfg.data))}",
        f"run folder: {out_dir}",
    ]


def resume_command(ckpt: Path) -> str:
    """The command that continues a run from ``ckpt``."""
    return f"yoloz-train resume={ckpt}"


def period_checkpoint(out_dir: Path, save_period: int) -> RunCheckpoint | None:
    """``epoch<E>.ckpt`` after every ``save_period``-th epoch, all kept (YOLOv5's --save-period).

    ``E`` is the 0-based index of the epoch just trained, as in YOLOv5's ``epoch{epoch}.pt``;
    the files are written after epochs ``save_period - 1``, ``2 * save_period - 1``, ...
    (Lightning's ``every_n_epochs``; YOLOv5 saves after epochs 0, ``save_period``, ...).

    Returns:
        The checkpoint callback, or None when ``save_period < 1`` (off).
    """
    if save_period < 1:
        return None
    return RunCheckpoint(
        dirpath=out_dir,
        filename="epoch{epoch}",
        monitor=None,
        save_top_k=-1,
        every_n_epochs=save_period,
        auto_insert_metric_name=False,
        enable_version_counter=False,
    )


def run_callbacks(cfg: DictConfig, out_dir: Path, resolved: Mapping[str, Any]) -> list[Any]:
    """The configured callbacks plus the run's own.

    The run's own: the ``save_period`` checkpoints (`period_checkpoint`), config and anchors
    files, the CSV history, the interrupt checkpoint and, with the progress bar enabled and none
    configured, `~yoloz.callbacks.EpochProgressBar` (`add_default_progress_bar`); with the model
    summary enabled and none configured, `DetectorSummary` (Lightning rejects a summary
    callback under ``trainer.enable_model_summary=false``).
    """
    callbacks = instantiate_group(cfg.get("callbacks"), CALLBACKS)
    periodic = period_checkpoint(out_dir, int(cfg.get("save_period", -1)))
    callbacks += [periodic] if periodic is not None else []
    callbacks.append(RunFolderCallback(out_dir, resolved))
    callbacks.append(AutoAnchor(dirpath=out_dir))
    callbacks.append(CSVHistory())
    callbacks.append(InterruptCheckpoint(dirpath=out_dir))
    add_default_progress_bar(callbacks, bool(cfg.trainer.get("enable_progress_bar", True)))
    wants_summary = bool(cfg.trainer.get("enable_model_summary", True))
    if wants_summary and not any(isinstance(c, ModelSummary) for c in callbacks):
        callbacks.append(DetectorSummary())
    return callbacks


def after_fit_test_settings(cfg: DictConfig) -> tuple[Any, LatencySettings]:
    """The trainer config and the latency protocol (``latency``) of the test after fit.

    ``trainer.fast_dev_run`` shrinks the test as it shrinks the fit: as many test batches as
    fit batches (1 for ``true``), 2 timed latency images after 1 warm-up image.
    """
    trainer_cfg = cfg.trainer
    latency = latency_settings(cfg.get("latency"))
    fast = trainer_cfg.get("fast_dev_run")
    if fast:
        batches = 1 if fast is True else int(fast)
        trainer_cfg = OmegaConf.merge(trainer_cfg, {"limit_test_batches": batches})
        latency = dataclasses.replace(
            latency, num_images=min(latency.num_images, 2), warmup=min(latency.warmup, 1)
        )
    return trainer_cfg, latency


def test_after_fit(
    cfg: DictConfig, module: YoloZModule, datamodule: Any, out_dir: Path
) -> dict[str, Any]:
    """Tests a trained module as the train command does after fit; writes ``results.json``.

    The test split of ``datamodule``, the run's trainer and latency settings
    (`after_fit_test_settings`), the registered metrics of ``metrics:``, the run's config as
    both the results' config and the training config of their provenance.

    Returns:
        The results written to ``out_dir/results.json`` (`yoloz.tasks.test.run_test`).
    """
    resolved = to_plain(cfg)
    test_trainer, settings = after_fit_test_settings(cfg)
    latency = LatencyCallback.from_settings(settings)
    callbacks = default_test_callbacks(module, out_dir, cfg.get("metrics"), latency)
    return run_test(
        module,
        datamodule,
        test_trainer,
        out_dir,
        config=resolved,
        callbacks=callbacks,
        training_config=resolved,
    )


def train(cfg: DictConfig, cli_overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Trains with a composed config, then tests the best checkpoint.

    A run stopped by Ctrl-C or SIGTERM saves ``last.ckpt`` (`InterruptCheckpoint`) and prints
    the ``yoloz-train resume=...`` command before it exits.

    Args:
        cfg: The composed ``train`` config (``paths.output_dir`` resolvable).
        cli_overrides: The command line's overrides (used on ``resume``).

    Returns:
        ``{"run_dir", "best_ckpt", "last_ckpt", "global_step", "epoch", "results"}`` where
        ``results`` is the dict written to ``results.json`` (empty without a test).
    """
    if cfg.get("resume"):
        cfg = resolve_resume(cfg, cli_overrides)
        import_plugins(cfg.get(PLUGINS_KEY))  # the resumed run's own, before its model is built
    resolved = to_plain(cfg)
    out_dir = Path(resolved["paths"]["output_dir"])
    if cfg.get("resume"):
        remove_stray_run_folder(out_dir)
    L.seed_everything(int(cfg.seed), workers=True, verbose=False)

    callbacks = run_callbacks(cfg, out_dir, resolved)
    loggers = instantiate_group(cfg.get("logger"))
    trainer = build_trainer(cfg, callbacks, loggers)
    for line in describe_run(cfg, trainer, out_dir):
        say(line)
    processes = int(trainer.num_devices) * int(trainer.num_nodes)
    datamodule = build_datamodule(cfg, per_device_batch(int(cfg.batch_size), processes))
    datamodule.prepare_data()
    datamodule.setup("fit")
    module = build_module(cfg, datamodule)

    ckpt_path = cfg.get("resume") or None
    interrupt = next(c for c in callbacks if isinstance(c, InterruptCheckpoint))
    try:
        trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
    except (SystemExit, KeyboardInterrupt) as stop:
        if interrupt.saved_path is not None:
            say(f"interrupted: saved {interrupt.saved_path}; continue with:")
            say(f"  {resume_command(interrupt.saved_path)}")
        if isinstance(stop, SIGTERMException):  # exit as a signal ends a process: 128 + signal
            code = 128 + (signal.SIGINT if interrupt.stop_requested else signal.SIGTERM)
            raise SystemExit(code) from None
        raise

    best = best_checkpoint(trainer)
    last = out_dir / "last.ckpt"
    results: dict[str, Any] = {}
    if interrupt.stop_requested:  # Ctrl-C in the last batch: the fit had nothing left to do
        say("interrupted in the last training batch: training is complete; test skipped")
    elif cfg.get("test_after_fit", True) and not trainer.interrupted:
        test_module = YoloZModule.load_from_checkpoint(best) if best is not None else module
        if best is None:
            log.warning("no best.ckpt (no validation ran): testing the final weights")
        results = test_after_fit(cfg, test_module, datamodule, out_dir)
    say(f"Results saved to {out_dir}")
    return {
        "run_dir": str(out_dir),
        "best_ckpt": str(best) if best else None,
        "last_ckpt": str(last) if last.is_file() else None,
        "global_step": int(trainer.global_step),
        "epoch": int(trainer.current_epoch),
        "results": results,
    }
