"""Model-test fixtures: an N-scale model config, gradient and BatchNorm helpers."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest
import torch
from torch import nn

N_SCALE = {"depth_multiple": 0.33, "width_multiple": 0.25}


def _n_config(
    backbone: str = "cspdarknet",
    neck: str = "pan",
    levels: list[int] | None = None,
    anchors_per_level: int = 3,
    **extra: Any,
) -> dict[str, Any]:
    """A plain model config at the N scale (no Hydra needed)."""
    return {
        "name": "test",
        **N_SCALE,
        "levels": levels or [3, 4, 5],
        "anchors_per_level": anchors_per_level,
        "anchors": "auto",
        "backbone": {"name": backbone},
        "neck": {"name": neck},
        "head": {"name": "detect"},
        **extra,
    }


def _parameters_without_grad(model: nn.Module) -> list[str]:
    """Names of parameters that received no gradient."""
    return [name for name, p in model.named_parameters() if p.requires_grad and p.grad is None]


@torch.no_grad()
def _randomize_batchnorm(model: nn.Module, seed: int = 0) -> None:
    """Gives every BatchNorm non-trivial statistics and affine parameters."""
    generator = torch.Generator().manual_seed(seed)
    for module in model.modules():
        if isinstance(module, nn.BatchNorm2d):
            size = module.num_features
            module.running_mean.copy_(torch.rand(size, generator=generator) - 0.5)
            module.running_var.copy_(torch.rand(size, generator=generator) + 0.5)
            module.weight.copy_(torch.rand(size, generator=generator) + 0.5)
            module.bias.copy_(torch.rand(size, generator=generator) * 0.4 - 0.2)


@pytest.fixture()
def n_config() -> Callable[..., dict[str, Any]]:
    """``n_config(backbone, neck, levels, anchors_per_level, **extra)``: a plain N-scale config."""
    return _n_config


@pytest.fixture()
def parameters_without_grad() -> Callable[[nn.Module], list[str]]:
    """``parameters_without_grad(model)``: names of trainable parameters that got no gradient."""
    return _parameters_without_grad


@pytest.fixture()
def randomize_batchnorm() -> Callable[..., None]:
    """``randomize_batchnorm(model, seed=0)``: non-trivial BatchNorm statistics and weights."""
    return _randomize_batchnorm
