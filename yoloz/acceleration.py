"""How the training step runs fast: memory format, compilation, optimiser kernels.

Each choice is a ``module`` value (``conf/train.yaml``) that is ``true``, ``false`` or ``auto``;
``auto`` picks what was measured to help on the device at hand (README, Training speed):

- ``channels_last``: model and batches in the channels-last memory format. ``auto``: on (on the
  CPU 0.90x the step time of yolov5_n at 256 px, batch 16; on a GPU the format cuDNN prefers).
- ``compile``: ``torch.compile`` of the model's training forward (and so its backward).
  ``auto``: on for CUDA when Triton is installed; off on the CPU, where the first step took
  4-7 minutes of compilation on a 2-core CPU for no gain over channels-last alone.
- ``optimizer_impl``: ``fused`` (one kernel for all parameters), ``foreach`` (one call per
  group, bit-identical to the loop) or ``for_loop`` (torch's per-tensor loop). ``auto``:
  fused, which torch has for SGD, Adam and AdamW on the CPU and CUDA; foreach under fp16 mixed
  precision, where Lightning could not unscale a fused optimiser's gradients before clipping.

None of them changes what is learnt beyond float rounding: the loss and the recipe are the
same, and with deterministic algorithms (the CPU default) two runs stay bit-identical.
"""

from __future__ import annotations

import importlib.util
import shutil
from typing import Any

import torch

from yoloz.errors import ConfigError

AUTO = "auto"
OPTIMIZER_IMPLS = ("fused", "foreach", "for_loop")


def check_switch(name: str, value: Any) -> bool | str:
    """Validates a ``true``/``false``/``auto`` module value (ConfigError otherwise).

    OmegaConf has no bool | str type, so the strings are accepted too.
    """
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "on", "1"):
        return True
    if text in ("false", "off", "0", "none", "null"):
        return False
    if text == AUTO:
        return AUTO
    raise ConfigError(f"module.{name} must be true, false or auto, got {value!r}")


def check_optimizer_impl(value: Any) -> str:
    """Validates ``module.optimizer_impl`` (``auto`` or one of `OPTIMIZER_IMPLS`)."""
    text = str(value).strip().lower()
    if text != AUTO and text not in OPTIMIZER_IMPLS:
        choices = ", ".join((AUTO, *OPTIMIZER_IMPLS))
        raise ConfigError(f"module.optimizer_impl must be one of {choices}, got {value!r}")
    return text


def use_channels_last(value: Any, device: torch.device) -> bool:
    """Whether training runs in the channels-last memory format on ``device``."""
    choice = check_switch("channels_last", value)
    return bool(device.type in ("cpu", "cuda")) if choice == AUTO else bool(choice)


def compiler_available(device: torch.device) -> bool:
    """Whether ``torch.compile`` can generate kernels here (Triton on CUDA, a C++ compiler)."""
    if device.type == "cuda":
        return importlib.util.find_spec("triton") is not None
    return any(shutil.which(cc) is not None for cc in ("g++", "clang++", "c++"))


def use_compile(value: Any, device: torch.device) -> bool:
    """Whether the training forward is compiled on ``device``.

    Raises:
        ConfigError: ``true`` where no compiler is available.
    """
    choice = check_switch("compile", value)
    if choice == AUTO:
        return device.type == "cuda" and compiler_available(device)
    if choice and not compiler_available(device):
        need = "Triton (pip install triton)" if device.type == "cuda" else "a C++ compiler"
        raise ConfigError(f"module.compile=true needs {need} on {device.type}")
    return bool(choice)


def optimizer_kwargs(value: Any, name: str, grad_scaler: bool = False) -> dict[str, bool]:
    """The ``fused``/``foreach`` keywords of torch optimiser ``name`` for ``optimizer_impl``.

    Under fp16 mixed precision (a ``GradScaler``) Lightning leaves the unscaling of a fused
    optimiser to its step, after gradient clipping has seen the scaled gradients; ``auto``
    therefore takes ``foreach`` there.

    Raises:
        ConfigError: ``fused`` with a ``GradScaler``.
    """
    impl = check_optimizer_impl(value)
    if impl == AUTO:
        impl = "fused" if name in ("SGD", "Adam", "AdamW") and not grad_scaler else "foreach"
    if impl == "fused" and grad_scaler:
        raise ConfigError(
            "module.optimizer_impl=fused cannot clip unscaled gradients under fp16 mixed "
            "precision (GradScaler); use foreach or auto"
        )
    if impl == "fused":
        return {"fused": True}
    return {"foreach": impl == "foreach"}


def fast_deterministic_mode() -> None:
    """Keeps deterministic algorithms but stops torch filling every new tensor with NaN.

    ``torch.use_deterministic_algorithms(True)`` (what ``trainer.deterministic`` sets) also
    turns on ``torch.utils.deterministic.fill_uninitialized_memory``, a debugging aid that
    writes every freshly allocated tensor; no yoloz operation reads memory before writing it, so
    the results do not change, and the fill costs about 10 % of a CPU training step.
    """
    if torch.are_deterministic_algorithms_enabled():
        torch.utils.deterministic.fill_uninitialized_memory = False  # type: ignore[attr-defined]
