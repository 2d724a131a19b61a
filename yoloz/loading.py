"""Loading checkpoints for inference, and the device names every command accepts.

`load_for_inference` turns a training checkpoint into a fused evaluation model (the EMA
weights when the checkpoint has them), always through ``torch.load(weights_only=True)``
(`yoloz.checkpoint.load_checkpoint_file`).
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch
from torch import nn

from yoloz.errors import ConfigError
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
