"""The training task: compose-independent training from a config, resume, run folder files.

`train` is what ``yoloz-train`` runs for each job (and `yoloz.cli.train.train_from_overrides` in
Python): it builds the trainer, data module and module (`yoloz.tasks.build`), fits, and tests the
best checkpoint (`yoloz.tasks.test.run_test`), so a run folder ends with ``results.json``.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import yaml
from lightning.pytorch.callbacks import Callback
from omegaconf import DictConfig, OmegaConf, open_dict

from yoloz.callbacks import AutoAnchor, LatencyCallback
from yoloz.checkpoint import load_checkpoint_file, to_plain
from yoloz.errors import CheckpointError, ConfigError
from yoloz.module import YoloZModule
from yoloz.tasks.build import (
    best_checkpoint,
    build_datamodule,
    build_module,
    build_trainer,
    instantiate_group,
    per_device_batch,
)
from yoloz.tasks.test import run_test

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


def train(cfg: DictConfig, cli_overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Trains with a composed config, then tests the best checkpoint.

    Args:
        cfg: The composed ``train`` config (``paths.output_dir`` resolvable).
        cli_overrides: The command line's overrides (used on ``resume``).

    Returns:
        ``{"run_dir", "best_ckpt", "last_ckpt", "global_step", "epoch", "results"}`` where
        ``results`` is the dict written to ``results.json`` (empty without a test).
    """
    if cfg.get("resume"):
        cfg = resolve_resume(cfg, cli_overrides)
    resolved = to_plain(cfg)
    out_dir = Path(resolved["paths"]["output_dir"])
    L.seed_everything(int(cfg.seed), workers=True)

    callbacks = instantiate_group(cfg.get("callbacks"))
    callbacks.append(RunFolderCallback(out_dir, resolved))
    callbacks.append(AutoAnchor(dirpath=out_dir))
    loggers = instantiate_group(cfg.get("logger"))
    trainer = build_trainer(cfg, callbacks, loggers)
    processes = int(trainer.num_devices) * int(trainer.num_nodes)
    datamodule = build_datamodule(cfg, per_device_batch(int(cfg.batch_size), processes))
    datamodule.prepare_data()
    datamodule.setup("fit")
    module = build_module(cfg, datamodule)

    ckpt_path = cfg.get("resume") or None
    trainer.fit(module, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)

    best = best_checkpoint(trainer)
    last = out_dir / "last.ckpt"
    results: dict[str, Any] = {}
    if cfg.get("test_after_fit", True) and not trainer.interrupted:
        test_module = YoloZModule.load_from_checkpoint(best) if best is not None else module
        if best is None:
            log.warning("no best.ckpt (no validation ran): testing the final weights")
        latency = LatencyCallback(
            num_images=int(cfg.get("latency_images", 100)),
            warmup=int(cfg.get("latency_warmup", 10)),
            channels_last=bool(cfg.get("latency_channels_last", False)),
        )
        results = run_test(
            test_module, datamodule, cfg.trainer, out_dir, config=resolved, callbacks=[latency]
        )
    return {
        "run_dir": str(out_dir),
        "best_ckpt": str(best) if best else None,
        "last_ckpt": str(last) if last.is_file() else None,
        "global_step": int(trainer.global_step),
        "epoch": int(trainer.current_epoch),
        "results": results,
    }
