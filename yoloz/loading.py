"""Loading checkpoints for inference, converting YOLOv5 ones, and the device names commands take.

`load_for_inference` turns a training checkpoint into a fused evaluation model (the EMA
weights when the checkpoint has them), always through ``torch.load(weights_only=True)``
(`yoloz.checkpoint.load_checkpoint_file`). Every command and the `~yoloz.inference.Predictor`
load through `load_module`: given an official YOLOv5 ``.pt`` instead (told apart without
unpickling it, `yoloz.models.yolov5_import.is_yolov5_checkpoint`), its one-line error says so
and gives the ways in (`yolov5_hint`): fine-tuning (``yoloz-train init_from=...``) or
`convert_yolov5`, which writes the YOLOv5 model as a yoloz checkpoint::

    python -m yoloz.loading yolov5s.pt              # -> yolov5s.ckpt beside it
    python -m yoloz.loading yolov5s.pt out.ckpt --overwrite
"""

from __future__ import annotations

import argparse
import copy
import sys
from collections.abc import Sequence
from pathlib import Path

import lightning as L
import torch
from torch import nn

from yoloz.errors import CheckpointError, ConfigError, report_errors
from yoloz.models.yolov5_import import is_yolov5_checkpoint, read_yolov5, yolov5_detector
from yoloz.module import YoloZModule
from yoloz.ops import DEFAULT_IMG_SIZE
from yoloz.plain import to_plain

#: The command that converts a YOLOv5 checkpoint (`main`), as the hints print it.
CONVERT_COMMAND = "python -m yoloz.loading"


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
        CheckpointError: If the file is missing, unsafe, or not a yoloz checkpoint; for a
            YOLOv5 checkpoint, the message is `yolov5_hint`'s.
    """
    path = Path(ckpt).expanduser()
    try:
        return YoloZModule.load_from_checkpoint(path, map_location="cpu")
    except CheckpointError:
        if is_yolov5_checkpoint(path):
            raise CheckpointError(yolov5_hint(path)) from None
        raise


def yolov5_hint(path: str | Path) -> str:
    """The one-line error for a YOLOv5 checkpoint given where a yoloz one is expected.

    It names the file as YOLOv5's and gives both ways in: fine-tuning from it with the matching
    preset, or converting it (`convert_yolov5`). A YOLOv5 model yoloz cannot import (a P6 or
    segmentation model, ...) gets the reason instead.
    """
    path = Path(path)
    try:
        preset = read_yolov5(path).preset
    except CheckpointError as exc:
        reason = str(exc).removeprefix(f"{path}: ")
        return f"{path}: a YOLOv5 checkpoint, not a yoloz one, and not one yoloz imports ({reason})"
    return (
        f"{path}: a YOLOv5 checkpoint, not a yoloz one; convert it with "
        f"`{CONVERT_COMMAND} {path}` (writes {default_converted_path(path)}), or fine-tune "
        f"from it with `yoloz-train model={preset} init_from={path} data=...`"
    )


def default_converted_path(source: str | Path) -> Path:
    """Where `convert_yolov5` writes by default: ``<source stem>.ckpt`` beside the source."""
    return Path(source).with_suffix(".ckpt")


def convert_yolov5(
    source: str | Path, out: str | Path | None = None, overwrite: bool = False
) -> Path:
    """Writes an official YOLOv5 v6/v7 checkpoint as a yoloz checkpoint.

    The model is `yoloz.models.import_yolov5`'s (the file's EMA weights when it has them, its
    anchors and class names; ``"0"``, ``"1"``, ... when it has no names) in a
    `YoloZModule` without EMA, the image size the file's ``opt['imgsz']`` (else 640). The
    result loads like any training checkpoint (``weights_only=True``): ``yoloz-detect``,
    ``yoloz-test``, ``yoloz-export``, `yoloz.Predictor` and ``init_from=``. The checkpoint
    records the source under ``converted_from``.

    Args:
        source: The YOLOv5 ``.pt`` file (read without running its code).
        out: The checkpoint to write (default `default_converted_path`).
        overwrite: Replace an existing ``out``.

    Returns:
        The path written.

    Raises:
        CheckpointError: If ``source`` is no YOLOv5 checkpoint yoloz imports
            (`yoloz.models.read_yolov5`).
        ConfigError: If ``out`` exists (without ``overwrite``) or is ``source`` itself.
    """
    source = Path(source).expanduser()
    target = default_converted_path(source) if out is None else Path(out).expanduser()
    if target.resolve() == source.resolve():
        raise ConfigError(f"{target}: the converted checkpoint would replace its source")
    if target.exists() and not overwrite:
        raise ConfigError(f"{target}: exists already; pass overwrite (--overwrite) or another out")
    module = yolov5_module(source)
    info = {"path": str(source), "format": "YOLOv5", "preset": module.eval_model.config["name"]}
    target.parent.mkdir(parents=True, exist_ok=True)
    torch.save(module_checkpoint(module, {"converted_from": info}), target)
    return target


def yolov5_module(source: str | Path) -> YoloZModule:
    """The `YoloZModule` of a YOLOv5 checkpoint (see `convert_yolov5`), in eval mode.

    Raises:
        CheckpointError: If the file is no YOLOv5 checkpoint yoloz imports.
    """
    info = read_yolov5(source)
    detector = yolov5_detector(info, source)
    module = YoloZModule(
        model=detector.config,
        num_classes=info.num_classes,
        class_names=detector.class_names,
        hyp={},
        img_size=info.img_size or DEFAULT_IMG_SIZE,
        ema_decay=0.0,
    )
    module.model.load_state_dict(detector.state_dict())
    return module.eval()


def module_checkpoint(module: YoloZModule, extra: dict | None = None) -> dict:
    """A checkpoint of ``module`` in the layout `YoloZModule.load_from_checkpoint` reads.

    Plain containers and tensors only (``weights_only=True``), as a Trainer would write for an
    untrained module: weights, hyperparameters, the module's counters, epoch and step 0.
    """
    checkpoint = {
        "epoch": 0,
        "global_step": 0,
        "pytorch-lightning_version": L.__version__,
        "state_dict": module.state_dict(),
        "hyper_parameters": dict(module.hparams),
        **to_plain(dict(extra or {})),
    }
    module.on_save_checkpoint(checkpoint)
    return checkpoint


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


@report_errors
def main(argv: Sequence[str] | None = None) -> Path:
    """``python -m yoloz.loading SOURCE.pt [OUT.ckpt] [--overwrite]``: `convert_yolov5`.

    Prints where it wrote and how to use the result; errors are one line (exit status 2).
    """
    parser = argparse.ArgumentParser(
        prog=CONVERT_COMMAND,
        description="Convert an official YOLOv5 v6/v7 checkpoint into a yoloz checkpoint.",
    )
    parser.add_argument("source", type=Path, help="the YOLOv5 .pt file")
    parser.add_argument("out", type=Path, nargs="?", help="the .ckpt to write (<source>.ckpt)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing out")
    args = parser.parse_args(list(sys.argv[1:] if argv is None else argv))
    path = convert_yolov5(args.source, args.out, overwrite=args.overwrite)
    print(f"converted {args.source} -> {path}")
    print(f"use it: yoloz-detect ckpt={path} source=... | yoloz-test ckpt={path} data=...")
    return path


if __name__ == "__main__":
    main()
