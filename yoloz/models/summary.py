"""Model summary: layer and parameter counts and GFLOPs from torch's own FLOP counter.

``torch.utils.flop_counter.FlopCounterMode`` counts two FLOPs per multiply-accumulate of
convolutions and matrix products and nothing for element-wise ops (BatchNorm, activations,
pooling, upsampling, decoding). YOLOv5 reports GFLOPs as twice the multiply-accumulates
(``thop`` MACs x 2), dominated by the same convolutions, so the two agree to well under 1 %
(yolov5_s at 640: 16.4 here, 16.5 published;
yolov5_n: 4.5 and 4.5).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from yoloz.ops import DEFAULT_IMG_SIZE


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Returns the number of parameters (buffers such as anchors excluded)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


@torch.no_grad()
def count_gflops(model: nn.Module, img_size: int | tuple[int, int] = DEFAULT_IMG_SIZE) -> float:
    """Returns the GFLOPs of one eval-mode forward pass on a ``[1, 3, H, W]`` input.

    Args:
        model: The model; its train/eval mode is restored afterwards.
        img_size: Square size, or ``(height, width)``.
    """
    height, width = (img_size, img_size) if isinstance(img_size, int) else img_size
    reference = next(iter(model.parameters()), None)
    device = reference.device if reference is not None else torch.device("cpu")
    dtype = reference.dtype if reference is not None else torch.float32
    was_training = model.training
    model.eval()
    try:
        counter = FlopCounterMode(display=False)
        with counter:
            model(torch.zeros(1, 3, height, width, device=device, dtype=dtype))
    finally:
        model.train(was_training)
    return counter.get_total_flops() / 1e9


def model_summary(
    model: nn.Module, img_size: int | tuple[int, int] = DEFAULT_IMG_SIZE
) -> dict[str, Any]:
    """Summarises a model.

    Args:
        model: The model (e.g. a :class:`~yoloz.models.detector.Detector`).
        img_size: Input size for the FLOP count, square or ``(height, width)``.

    Returns:
        ``{"layers": number of modules, "components": parameters of the backbone, neck and
        head (where the model has them), "params": parameters, "trainable_params": those
        with gradients, "gflops": GFLOPs at img_size, "img_size": img_size}``.
    """
    parts = ("backbone", "neck", "head")
    components = {
        part: count_parameters(getattr(model, part)) for part in parts if hasattr(model, part)
    }
    return {
        "layers": sum(1 for _ in model.modules()),
        "components": components,
        "params": count_parameters(model),
        "trainable_params": count_parameters(model, trainable_only=True),
        "gflops": count_gflops(model, img_size),
        "img_size": img_size,
    }
