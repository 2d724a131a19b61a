"""Building blocks shared by every component: YOLOv5 v6 Conv, Bottleneck, C3 and SPPF.

Every BatchNorm in the package lives inside a :class:`Conv`, so folding BatchNorm into the
convolutions for inference (:func:`fuse_conv_bn`) covers the whole model.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from yoloz.errors import ConfigError

BN_EPS = 1e-3
BN_MOMENTUM = 0.03
ACTIVATIONS: dict[str, type[nn.Module]] = {"silu": nn.SiLU, "relu": nn.ReLU, "none": nn.Identity}


def make_divisible(value: float, divisor: int = 8) -> int:
    """Rounds ``value`` up to the nearest multiple of ``divisor`` (YOLOv5 channel scaling)."""
    return int(math.ceil(value / divisor) * divisor)


def scale_width(channels: int, width_multiple: float) -> int:
    """Scales a channel count by the width multiple, rounded up to a multiple of 8."""
    return make_divisible(channels * width_multiple, 8)


def scale_depth(repeats: int, depth_multiple: float) -> int:
    """Scales a repeat count by the depth multiple; at least one (YOLOv5 ``max(round(n*d), 1)``)."""
    return max(round(repeats * depth_multiple), 1) if repeats > 1 else repeats


def activation(name: str) -> nn.Module:
    """Returns a fresh activation module by name (``silu``, ``relu`` or ``none``).

    Raises:
        ConfigError: If ``name`` is not a known activation.
    """
    if name not in ACTIVATIONS:
        raise ConfigError(f"unknown activation {name!r}; valid: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name](inplace=True) if name != "none" else nn.Identity()


class Conv(nn.Module):
    """Convolution without bias, BatchNorm (eps 1e-3, momentum 0.03) and an activation.

    Args:
        c1: Input channels.
        c2: Output channels.
        k: Kernel size.
        s: Stride.
        p: Padding; ``None`` pads ``k // 2`` ("same" for odd kernels at stride 1).
        g: Groups.
        act: Activation name (``silu``, ``relu`` or ``none``).

    Shapes:
        ``[B, c1, H, W] -> [B, c2, H / s, W / s]``.
    """

    def __init__(
        self,
        c1: int,
        c2: int,
        k: int = 1,
        s: int = 1,
        p: int | None = None,
        g: int = 1,
        act: str = "silu",
    ) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2 if p is None else p, groups=g, bias=False)
        self.bn: nn.Module = nn.BatchNorm2d(c2, eps=BN_EPS, momentum=BN_MOMENTUM)
        self.act = activation(act)
        self.fused = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Applies conv, BatchNorm (skipped once fused into the conv) and the activation."""
        if self.fused:
            return self.act(self.conv(x))
        return self.act(self.bn(self.conv(x)))

    def fuse(self) -> None:
        """Folds the BatchNorm into the convolution in place (for inference)."""
        if not self.fused:
            self.conv = fuse_conv_bn(self.conv, self.bn)
            self.bn = nn.Identity()
            self.fused = True


@torch.no_grad()
def fuse_conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    """Returns a convolution with bias equal to ``bn(conv(x))`` using BN's running statistics."""
    fused = nn.Conv2d(
        conv.in_channels,
        conv.out_channels,
        conv.kernel_size,
        conv.stride,
        conv.padding,
        conv.dilation,
        conv.groups,
        bias=True,
        padding_mode=conv.padding_mode,
    ).to(device=conv.weight.device, dtype=conv.weight.dtype)
    # Compute in float64 so the fused model matches the unfused one to float32 precision.
    scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
    weight = conv.weight.double() * scale.view(-1, 1, 1, 1)
    bias = conv.bias.double() if conv.bias is not None else torch.zeros_like(scale)
    bias = (bias - bn.running_mean.double()) * scale + bn.bias.double()
    fused.weight.copy_(weight.to(conv.weight.dtype))
    fused.bias.copy_(bias.to(conv.weight.dtype))
    fused.requires_grad_(conv.weight.requires_grad)
    return fused


class Bottleneck(nn.Module):
    """YOLOv5 bottleneck: 1x1 conv, 3x3 conv, residual add when shapes allow and enabled.

    Shapes:
        ``[B, c1, H, W] -> [B, c2, H, W]``.
    """

    def __init__(self, c1: int, c2: int, shortcut: bool = True, g: int = 1, e: float = 0.5) -> None:
        super().__init__()
        hidden = int(c2 * e)
        self.cv1 = Conv(c1, hidden, 1, 1)
        self.cv2 = Conv(hidden, c2, 3, 1, g=g)
        self.add = shortcut and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Returns ``x + cv2(cv1(x))`` (or without the residual)."""
        y = self.cv2(self.cv1(x))
        return x + y if self.add else y


class C3(nn.Module):
    """CSP bottleneck with three convolutions (YOLOv5 v6 ``C3``).

    Two 1x1 branches of ``c2 * e`` channels; one runs through ``n`` bottlenecks, then both are
    concatenated and mixed by a third 1x1 conv.

    Shapes:
        ``[B, c1, H, W] -> [B, c2, H, W]``.
    """

    def __init__(
        self, c1: int, c2: int, n: int = 1, shortcut: bool = True, g: int = 1, e: float = 0.5
    ) -> None:
        super().__init__()
        hidden = int(c2 * e)
        self.cv1 = Conv(c1, hidden, 1, 1)
        self.cv2 = Conv(c1, hidden, 1, 1)
        self.cv3 = Conv(2 * hidden, c2, 1)
        self.m = nn.Sequential(*(Bottleneck(hidden, hidden, shortcut, g, e=1.0) for _ in range(n)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Returns ``cv3(cat(m(cv1(x)), cv2(x)))``."""
        return self.cv3(torch.cat((self.m(self.cv1(x)), self.cv2(x)), dim=1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained ``k x k`` max-pools, concatenated.

    Equivalent to SPP with kernels 5, 9, 13 for ``k = 5``, at a third of the pooling cost.

    Shapes:
        ``[B, c1, H, W] -> [B, c2, H, W]``.
    """

    def __init__(self, c1: int, c2: int, k: int = 5) -> None:
        super().__init__()
        hidden = c1 // 2
        self.cv1 = Conv(c1, hidden, 1, 1)
        self.cv2 = Conv(hidden * 4, c2, 1, 1)
        self.m = nn.MaxPool2d(kernel_size=k, stride=1, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Pools three times and mixes the four maps with a 1x1 conv."""
        x = self.cv1(x)
        y1 = self.m(x)
        y2 = self.m(y1)
        return self.cv2(torch.cat((x, y1, y2, self.m(y2)), dim=1))


class Upsample2x(nn.Module):
    """Nearest-neighbour 2x upsampling. Shapes: ``[B, C, H, W] -> [B, C, 2H, 2W]``."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Repeats every pixel 2x2."""
        return nn.functional.interpolate(x, scale_factor=2.0, mode="nearest")
