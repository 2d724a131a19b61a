"""Building a run's Lightning objects from a composed config (shared by the train and test tasks).

Hydra's ``_target_`` instantiation is reserved for Lightning-level objects (trainer, data module,
callbacks, loggers); a failure becomes one `ConfigError` line naming the object, or the user error
that caused it. A callback may also be named by ``name:`` in `yoloz.registry.CALLBACKS` (a
plugin's ``@CALLBACKS.register("mine")``), its other keys the arguments.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from omegaconf import DictConfig, open_dict
from omegaconf.errors import InterpolationResolutionError

from yoloz.errors import USER_ERRORS, ConfigError
from yoloz.models import init_from, size_divisibility
from yoloz.module import YoloZModule
from yoloz.plain import to_plain
from yoloz.registry import Registry

log = logging.getLogger(__name__)


def instantiate_group(node: Any, registry: Registry | None = None) -> list[Any]:
    """Instantiates every entry of a callbacks/logger group node, in its order.

    Args:
        node: ``{entry: {_target_: ..., **arguments}}``; with ``registry``, an entry may name a
            registered class instead (``{name: mine, **arguments}``). Other entries (comments,
            values) are skipped.
        registry: The registry of ``name:`` entries (`yoloz.registry.CALLBACKS`); None: only
            ``_target_`` entries.

    Raises:
        ConfigError: If an entry cannot be built (naming it and the cause).
        RegistryError: For an unknown ``name:`` (with the close matches).
    """
    if node is None:
        return []
    objects = []
    for name, entry in node.items():
        if not isinstance(entry, Mapping | DictConfig):
            continue
        if "_target_" in entry:
            try:
                objects.append(hydra.utils.instantiate(entry))
            except hydra.errors.InstantiationException as exc:
                raise ConfigError(
                    f"cannot build {name!r} ({entry['_target_']}): {_cause(exc)}"
                ) from None
            except InterpolationResolutionError as exc:
                cause = exc.__cause__ or exc
                raise ConfigError(f"cannot build {name!r} ({entry['_target_']}): {cause}") from None
        elif registry is not None and "name" in entry:
            objects.append(_build_registered(registry, str(name), to_plain(entry)))
    return objects


def _build_registered(registry: Registry, entry: str, arguments: dict[str, Any]) -> Any:
    """Builds ``arguments["name"]`` of ``registry`` with the other arguments."""
    name = str(arguments.pop("name"))
    component = registry.get(name)
    try:
        return component(**arguments)
    except TypeError as exc:
        raise ConfigError(
            f"cannot build {entry!r} ({registry.kind} {name}, {registry.owner(name)}): "
            f"{_cause(exc)}"
        ) from None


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


def build_datamodule(
    cfg: DictConfig, batch_size: int, stride: int | None = None
) -> L.LightningDataModule:
    """Instantiates ``cfg.data`` with the run's image size, per-device batch, workers and hyp.

    The data module takes the stride from its caller (it never asks a model): here the model's
    input multiple.

    Args:
        cfg: A config with ``data``, ``img_size``, ``workers``, ``hyp`` and, unless ``stride``
            is given, ``model``.
        batch_size: The per-device batch.
        stride: The model's input multiple (`Detector.size_divisibility`); default: that of
            ``cfg.model`` (`yoloz.models.size_divisibility`), as the model is not built yet.
    """
    if stride is None:
        stride = size_divisibility(cfg.model)
    try:
        return hydra.utils.instantiate(
            cfg.data,
            img_size=cfg.img_size,
            batch_size=batch_size,
            num_workers=cfg.workers,
            hyp=to_plain(cfg.hyp),
            stride=stride,
            _convert_="all",
        )
    except hydra.errors.InstantiationException as exc:
        cause = exc.__cause__
        if cause is not None and isinstance(cause, USER_ERRORS):
            raise cause from None
        raise ConfigError(f"cannot build the data module: {_cause(exc)}") from None


def _cause(exc: BaseException) -> str:
    """The underlying error of a Hydra instantiation failure, on one line."""
    cause = exc.__cause__ or exc
    text = " ".join(str(cause).split())
    return f"{type(cause).__name__}: {text}" if text else type(cause).__name__


def build_module(cfg: DictConfig, datamodule: Any) -> YoloZModule:
    """Builds the `YoloZModule` from the config and the data's classes.

    With ``cfg.init_from`` (a yoloz ``.ckpt`` or an official YOLOv5 ``.pt``), the new model
    starts from that file's weights (`yoloz.models.init_from`: tensors whose name and shape
    match, anchors when the layouts match); the EMA starts from the same weights.
    """
    module = YoloZModule(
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
    source = cfg.get("init_from")
    if source:
        init_module_from(module, Path(str(source)).expanduser())
    return module


def init_module_from(module: YoloZModule, path: Path) -> None:
    """Loads ``path``'s matching weights into the module's model and copies them to its EMA."""
    init_from(module.model, path)  # logs what was loaded and skipped
    if module.ema is not None:
        module.ema.module.load_state_dict(module.model.state_dict())
        module.ema.module.set_anchors(module.model.anchors.detach().clone())


def best_checkpoint(trainer: L.Trainer) -> Path | None:
    """The path of the monitored (best) checkpoint of the fit, if one was written."""
    for callback in trainer.checkpoint_callbacks:
        if isinstance(callback, ModelCheckpoint) and callback.monitor and callback.best_model_path:
            path = Path(callback.best_model_path)
            if path.is_file():
                return path
    return None


def trainer_kwargs(trainer_cfg: Any) -> dict[str, Any]:
    """Plain keyword arguments of a ``trainer`` config node (``_target_`` dropped).

    A ``strategy`` node with a ``_target_`` is instantiated.
    """
    import hydra
    from omegaconf import DictConfig, OmegaConf

    node = OmegaConf.create(trainer_cfg) if not isinstance(trainer_cfg, DictConfig) else trainer_cfg
    kwargs = OmegaConf.to_container(node, resolve=True)
    kwargs.pop("_target_", None)
    strategy = kwargs.get("strategy")
    if isinstance(strategy, dict) and "_target_" in strategy:
        kwargs["strategy"] = hydra.utils.instantiate(strategy)
    return kwargs
