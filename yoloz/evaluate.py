"""Loading checkpoints for inference and running a model on a dataset split.

`load_for_inference` turns a training checkpoint into a fused evaluation model (the EMA
weights when the checkpoint has them), always through ``torch.load(weights_only=True)``
(`yoloz.checkpoint.load_checkpoint_file`).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torch import nn

from yoloz.classes import STUDY_SUBSET, normalise_class_name
from yoloz.errors import ConfigError

if TYPE_CHECKING:
    from yoloz.module import YoloZModule


def resolve_device(name: str | torch.device | None) -> torch.device:
    """Parses a device name: ``auto``, ``cpu``, ``cuda[:i]`` or ``gpu[:i]``.

    ``auto`` is the first CUDA device when one is present, else the CPU.

    Raises:
        ConfigError: If the name is unknown or CUDA is requested but not available.
    """
    if isinstance(name, torch.device):
        return name
    text = str(name or "auto").strip().lower()
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    text = text.replace("gpu", "cuda")
    try:
        device = torch.device(text)
    except RuntimeError:
        raise ConfigError(f"unknown device {name!r}; use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"device {name!r} requested but CUDA is not available here")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(
                f"device {name!r} requested but only {torch.cuda.device_count()} GPU(s) exist"
            )
    elif device.type != "cpu":
        raise ConfigError(f"unsupported device {name!r}; use auto, cpu, cuda or cuda:N")
    return device


def load_module(ckpt: str | Path) -> YoloZModule:
    """Loads a training checkpoint as a `YoloZModule` on the CPU (``weights_only=True``).

    Raises:
        CheckpointError: If the file is missing, unsafe, or not a yoloz checkpoint.
    """
    from yoloz.module import YoloZModule

    return YoloZModule.load_from_checkpoint(Path(ckpt).expanduser(), map_location="cpu")


def load_for_inference(
    ckpt: str | Path, device: torch.device | str = "cpu", fuse: bool = True
) -> tuple[YoloZModule, nn.Module]:
    """Loads a checkpoint and returns ``(module, model)`` with ``model`` ready for inference.

    ``model`` is a copy of the module's evaluation model (the EMA when there is one), in eval
    mode, BatchNorm folded into the convolutions when ``fuse``, on ``device``.

    Raises:
        CheckpointError: If the file is missing, unsafe, or not a yoloz checkpoint.
    """
    module = load_module(ckpt)
    model = copy.deepcopy(module.eval_model).eval()
    if fuse:
        model = model.fuse()
    return module, model.to(resolve_device(device))


def default_class_subset(class_names: Sequence[str]) -> list[str] | None:
    """The study's class subset for a dataset: its yellow and blue classes, if it has both.

    The subset is `yoloz.classes.STUDY_SUBSET`; names match after
    `~yoloz.classes.normalise_class_name` (FSOCO's ``yellow_cone`` counts as yellow).

    Returns:
        The dataset's own spelling of the two names, or None when either is missing.
    """
    by_key = {normalise_class_name(n): str(n) for n in class_names}
    if all(key in by_key for key in STUDY_SUBSET):
        return [by_key[key] for key in STUDY_SUBSET]
    return None


def resolve_class_subset(
    request: str | Sequence[str] | None, class_names: Sequence[str]
) -> list[str] | None:
    """Turns a ``class_subset`` config value into class names.

    Args:
        request: ``"auto"`` (see `default_class_subset`), None (no subset) or class names.
        class_names: The dataset's classes.

    Raises:
        ConfigError: If a requested name is not a class of the dataset.
    """
    if request is None or (isinstance(request, str) and request.lower() in ("", "none", "null")):
        return None
    if isinstance(request, str) and request.lower() == "auto":
        return default_class_subset(class_names)
    names = [request] if isinstance(request, str) else [str(n) for n in request]
    unknown = [n for n in names if n not in class_names]
    if unknown:
        raise ConfigError(
            f"class_subset names {unknown} are not classes of the dataset ({list(class_names)})"
        )
    return names or None
