"""``yoloz-train``: train a detector with Hydra-composed configs (``conf/train.yaml``).

Usage::

    yoloz-train                                   # quickstart: synthetic cones, machine-sized
    yoloz-train model=yoloz_m data=path/to/data.yaml trainer=ddp trainer.devices=4 hyp.lr0=0.02
    yoloz-train experiment=yoloz_s_640            # a study overlay
    yoloz-train --multirun model=yolov5_s,yoloz_s seed=0,1
    yoloz-train resume=last                       # newest run under runs/train
    yoloz-train resume=runs/train/2026-01-01_12-00-00/last.ckpt

``data=<file>.yaml`` (any path to a YOLO ``data.yaml``) is turned into ``data=yolo
data.path=<file>``, so datasets outside the package need no config file of their own.

A run folder (``runs/train/<date>_<time>`` or, under ``--multirun``, one numbered folder per
job in ``runs/train/multirun/<date>_<time>``) holds ``config.yaml`` (the resolved config),
``anchors.yaml``, ``best.ckpt`` (best val mAP@0.5), ``last.ckpt``, ``metrics.csv`` and, after
fit, ``results.json`` with the test results of ``best.ckpt``.
"""

from __future__ import annotations

import datetime
import logging
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import lightning as L
import yaml
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from omegaconf import DictConfig, OmegaConf, open_dict

from yoloz.callbacks import LatencyCallback
from yoloz.cli.common import register_resolvers, report_errors, run_test
from yoloz.errors import CheckpointError, ConfigError
from yoloz.module import YoloZModule, load_checkpoint_file, to_plain

log = logging.getLogger(__name__)

CONFIG_MODULE = "yoloz.conf"
CONFIG_NAME = "train"
#: Config groups: choosing one of them on the command line selects a file, not a value.
GROUPS = ("model", "data", "hyp", "trainer", "callbacks", "logger", "experiment", "hydra")
DATA_FILE_SUFFIXES = (".yaml", ".yml")
#: Data group option for an arbitrary YOLO ``data.yaml`` and its key holding the path.
DATA_FILE_OPTION = "yolo"
DATA_FILE_KEY = "path"
RESOLVED_CONFIG = "config.yaml"
ANCHORS_FILE = "anchors.yaml"


# ------------------------------------------------------------------------------ overrides


def normalise_overrides(overrides: Sequence[str]) -> list[str]:
    """Rewrites command-line conveniences into plain Hydra overrides.

    ``data=<path>.yaml`` (or any existing file) becomes ``data=yolo data.path=<absolute path>``;
    everything else passes through unchanged.

    Args:
        overrides: Command-line arguments after the program name.

    Returns:
        The overrides Hydra receives.
    """
    out: list[str] = []
    for arg in overrides:
        key, sep, value = arg.partition("=")
        if sep and key in ("data", "+data") and _looks_like_file(value):
            path = Path(value).expanduser()
            out.append(f"data={DATA_FILE_OPTION}")
            out.append(f"data.{DATA_FILE_KEY}={_quote(str(path.resolve()))}")
        else:
            out.append(arg)
    return out


def _looks_like_file(value: str) -> bool:
    return value.lower().endswith(DATA_FILE_SUFFIXES) or (
        ("/" in value or os.sep in value) and Path(value).expanduser().is_file()
    )


def _quote(value: str) -> str:
    """Quotes a value for Hydra's override grammar when it holds special characters."""
    if any(c in value for c in " ,=[]{}()'\"\\:$"):
        escaped = value.replace("\\", "\\\\").replace("'", "\\'")
        return f"'{escaped}'"
    return value


# --------------------------------------------------------------------------- composition


def compose_config(
    overrides: Sequence[str] = (), output_dir: str | Path | None = None
) -> DictConfig:
    """Composes the training config with Hydra's compose API (no command line, no chdir).

    Args:
        overrides: Hydra overrides, as on the command line (``data=<file>.yaml`` allowed).
        output_dir: Run folder; default ``<paths.runs_dir>/<date>_<time>``.

    Returns:
        The composed config with ``paths.output_dir`` set.
    """
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    register_resolvers()
    overrides = normalise_overrides(list(overrides))
    if GlobalHydra.instance().is_initialized():
        cfg = compose(config_name=CONFIG_NAME, overrides=overrides)
    else:
        with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
            cfg = compose(config_name=CONFIG_NAME, overrides=overrides)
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
        See `train`.
    """
    return train(compose_config(overrides, output_dir), normalise_overrides(list(overrides)))


# ------------------------------------------------------------------------------- resume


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


# ----------------------------------------------------------------------------- building


class RunFolderCallback(Callback):
    """Writes the resolved config at fit start and ``anchors.yaml`` once anchors are final."""

    def __init__(self, out_dir: str | Path, config: Mapping[str, Any]) -> None:
        self.out_dir = Path(out_dir)
        self.config = dict(config)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Writes ``config.yaml`` (global rank 0)."""
        if trainer.is_global_zero:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            path = self.out_dir / RESOLVED_CONFIG
            path.write_text(yaml.safe_dump(self.config, sort_keys=False))

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Writes ``anchors.yaml`` after auto-anchor (global rank 0)."""
        if trainer.is_global_zero and isinstance(pl_module, YoloZModule):
            pl_module.write_anchors(self.out_dir / ANCHORS_FILE)


def instantiate_group(node: Any) -> list[Any]:
    """Instantiates every ``_target_`` entry of a callbacks/logger group node."""
    if node is None:
        return []
    objects = []
    for name, entry in node.items():
        if isinstance(entry, Mapping | DictConfig) and "_target_" in entry:
            try:
                objects.append(hydra.utils.instantiate(entry))
            except hydra.errors.InstantiationException as exc:
                raise ConfigError(
                    f"cannot build {name!r} ({entry['_target_']}): {_cause(exc)}"
                ) from None
    return objects


def runs_on_cpu(trainer_cfg: Mapping[str, Any]) -> bool:
    """Whether the trainer config selects the CPU (explicitly, or ``auto`` without CUDA)."""
    import torch

    accelerator = str(trainer_cfg.get("accelerator", "auto"))
    return accelerator == "cpu" or (accelerator == "auto" and not torch.cuda.is_available())


def build_trainer(cfg: DictConfig, callbacks: list[Any], loggers: list[Any]) -> L.Trainer:
    """Builds the Trainer of ``cfg.trainer`` with the run's callbacks and loggers.

    ``sync_batchnorm`` is switched off on the CPU: torch's DistributedDataParallel accepts
    SyncBatchNorm only on GPUs (CPU DDP over gloo uses per-process BatchNorm statistics).
    """
    if cfg.trainer.get("sync_batchnorm") and runs_on_cpu(cfg.trainer):
        log.warning("sync_batchnorm needs GPUs; using per-process BatchNorm on the CPU")
        with open_dict(cfg):
            cfg.trainer.sync_batchnorm = False
    try:
        return hydra.utils.instantiate(
            cfg.trainer,
            callbacks=callbacks,
            logger=loggers or False,
            default_root_dir=cfg.paths.output_dir,
        )
    except hydra.errors.InstantiationException as exc:
        raise ConfigError(f"cannot build the trainer: {_cause(exc)}") from None


def per_device_batch(batch_size: int, world_size: int) -> int:
    """Splits the global batch over the processes.

    Raises:
        ConfigError: If it does not divide evenly.
    """
    if batch_size < 1 or batch_size % world_size:
        raise ConfigError(
            f"batch_size={batch_size} cannot be split evenly over {world_size} processes"
        )
    return batch_size // world_size


def build_datamodule(cfg: DictConfig, batch_size: int) -> L.LightningDataModule:
    """Instantiates ``cfg.data`` with the run's image size, per-device batch, workers and hyp."""
    try:
        return hydra.utils.instantiate(
            cfg.data,
            img_size=cfg.img_size,
            batch_size=batch_size,
            num_workers=cfg.workers,
            hyp=OmegaConf.to_container(cfg.hyp, resolve=True),
            _convert_="all",
        )
    except hydra.errors.InstantiationException as exc:
        cause = exc.__cause__
        if cause is not None and _is_user_error(cause):
            raise cause from None
        raise ConfigError(f"cannot build the data module: {_cause(exc)}") from None


def _cause(exc: BaseException) -> str:
    """The underlying error of a Hydra instantiation failure, on one line."""
    cause = exc.__cause__ or exc
    text = " ".join(str(cause).split())
    return f"{type(cause).__name__}: {text}" if text else type(cause).__name__


def _is_user_error(exc: BaseException) -> bool:
    from yoloz.cli.common import USER_ERRORS, _is_data_error

    return isinstance(exc, USER_ERRORS) or _is_data_error(exc)


def build_module(cfg: DictConfig, datamodule: Any) -> YoloZModule:
    """Builds the `YoloZModule` from the config and the data's classes."""
    return YoloZModule(
        model=to_plain(cfg.model),
        num_classes=int(datamodule.num_classes),
        class_names=list(datamodule.class_names),
        hyp=to_plain(cfg.hyp),
        img_size=int(cfg.img_size),
        batch_size=int(cfg.batch_size),
        nominal_batch_size=int(cfg.nominal_batch_size),
        seed=int(cfg.seed),
        **to_plain(cfg.module),
    )


def best_checkpoint(trainer: L.Trainer) -> Path | None:
    """The path of the monitored (best) checkpoint of the fit, if one was written."""
    for callback in trainer.checkpoint_callbacks:
        if isinstance(callback, ModelCheckpoint) and callback.monitor and callback.best_model_path:
            path = Path(callback.best_model_path)
            if path.is_file():
                return path
    return None


# -------------------------------------------------------------------------------- train


def train(cfg: DictConfig, cli_overrides: Sequence[str] = ()) -> dict[str, Any]:
    """Trains with a composed config, then tests the best checkpoint.

    Args:
        cfg: The composed ``train`` config (``paths.output_dir`` resolvable).
        cli_overrides: The command line's overrides (used on ``resume``).

    Returns:
        ``{"run_dir", "best_ckpt", "last_ckpt", "global_step", "epoch", "results"}`` where
        ``results`` is the dict written to ``results.json`` (empty without a test).
    """
    register_resolvers()
    if cfg.get("resume"):
        cfg = resolve_resume(cfg, cli_overrides)
    resolved = to_plain(OmegaConf.to_container(cfg, resolve=True))
    out_dir = Path(resolved["paths"]["output_dir"])
    L.seed_everything(int(cfg.seed), workers=True)

    callbacks = instantiate_group(cfg.get("callbacks"))
    callbacks.append(RunFolderCallback(out_dir, resolved))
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


@report_errors
def _train_task(cfg: DictConfig) -> None:
    from hydra.core.hydra_config import HydraConfig

    overrides = list(HydraConfig.get().overrides.task) if HydraConfig.initialized() else []
    train(cfg, overrides)


@hydra.main(version_base="1.3", config_path="pkg://yoloz.conf", config_name=CONFIG_NAME)
def _hydra_main(cfg: DictConfig) -> None:
    _train_task(cfg)


def main() -> None:
    """Console entry point of ``yoloz-train``."""
    register_resolvers()
    sys.argv = [sys.argv[0], *normalise_overrides(sys.argv[1:])]
    _hydra_main()


if __name__ == "__main__":
    main()
