"""BiFPN neck (EfficientDet): weighted bidirectional fusion with YOLOv5 C3 nodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from yoloz.errors import ConfigError
from yoloz.models.blocks import C3, Conv, Upsample2x, scale_depth
from yoloz.models.necks.base import Neck
from yoloz.registry import NECKS

C3_DEPTH = 3


class WeightedFusion(nn.Module):
    """Fast normalised fusion: ``sum_i(w_i * x_i) / (sum_i(w_i) + eps)`` with ``w = relu(p)``.

    Args:
        num_inputs: Number of maps fused (all of the same shape).
        eps: Keeps the division stable when every weight is zero.

    Shapes:
        ``num_inputs x [B, C, H, W] -> [B, C, H, W]``.
    """

    def __init__(self, num_inputs: int, eps: float = 1e-4) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(num_inputs))
        self.eps = eps

    def forward(self, inputs: Sequence[torch.Tensor]) -> torch.Tensor:
        """Returns the normalised weighted sum of ``inputs``."""
        weights = torch.relu(self.weight)
        weights = weights / (weights.sum() + self.eps)
        fused = inputs[0] * weights[0]
        for index in range(1, len(inputs)):
            fused = fused + inputs[index] * weights[index]
        return fused


class BiFPNLayer(nn.Module):
    """One BiFPN layer over the levels ``low .. top``.

    Top-down nodes ``T_l = C3(fuse(B_l, up(Conv1x1(T_{l+1}))))`` for ``l < top`` (``T_top =
    B_top``); bottom-up nodes ``O_l = C3(fuse(B_l, T_l, Conv3x3/2(O_{l-1})))`` for ``l > low``
    (no ``T_l`` term at ``top``; ``O_low = T_low``). The bottom-up path stops at ``last``.

    Args:
        channels: Channels by level, for ``low .. top``.
        last: Highest level whose output this layer builds.
        n: C3 repeats at each node.

    Shapes:
        ``{l: [B, C_l, H_l, W_l]} for low..top -> {l: [B, C_l, H_l, W_l]} for low..last``.
    """

    def __init__(self, channels: Mapping[int, int], last: int, n: int) -> None:
        super().__init__()
        self.low, self.top, self.last = min(channels), max(channels), last
        c = channels
        self.up = Upsample2x()
        self.up_conv = nn.ModuleDict()
        self.td_fuse = nn.ModuleDict()
        self.td_node = nn.ModuleDict()
        for level in range(self.top - 1, self.low - 1, -1):
            self.up_conv[f"p{level}"] = Conv(c[level + 1], c[level], 1, 1)
            self.td_fuse[f"p{level}"] = WeightedFusion(2)
            self.td_node[f"p{level}"] = C3(c[level], c[level], n, shortcut=False)
        self.down_conv = nn.ModuleDict()
        self.bu_fuse = nn.ModuleDict()
        self.bu_node = nn.ModuleDict()
        for level in range(self.low + 1, last + 1):
            self.down_conv[f"p{level}"] = Conv(c[level - 1], c[level], 3, 2)
            self.bu_fuse[f"p{level}"] = WeightedFusion(2 if level == self.top else 3)
            self.bu_node[f"p{level}"] = C3(c[level], c[level], n, shortcut=False)

    def forward(self, features: Mapping[int, torch.Tensor]) -> dict[int, torch.Tensor]:
        """Runs the top-down then the bottom-up path."""
        x = features[self.top]
        top_down = {self.top: x}
        for level in range(self.top - 1, self.low - 1, -1):
            x = self.up(self.up_conv[f"p{level}"](x))
            x = self.td_node[f"p{level}"](self.td_fuse[f"p{level}"]((features[level], x)))
            top_down[level] = x
        outputs = {self.low: x}
        for level in range(self.low + 1, self.last + 1):
            down = self.down_conv[f"p{level}"](x)
            inputs = (features[level], down)
            if level != self.top:
                inputs = (features[level], top_down[level], down)
            x = self.bu_node[f"p{level}"](self.bu_fuse[f"p{level}"](inputs))
            outputs[level] = x
        return outputs


@NECKS.register("bifpn")
class BiFPN(Neck):
    """BiFPN: repeated bidirectional layers with same-level skip edges and learned fusion.

    One layer for levels ``[3, 4, 5]`` (``w`` = fast normalised fusion, ``Bl`` = input of
    level l, ``Tl`` = top-down node)::

        B5 ----------------------------------------------------- w -> C3 ---> P5
          |  Conv1x1, up2x                                      ^
          v                                                     | Conv3x3/2
        B4 ---> w -> C3 = T4 -----------------------> w -> C3 --+---------> P4
          |            |  Conv1x1, up2x              ^  ^
          |            v                             |  | Conv3x3/2
          |     B3 --> w -> C3 = T3 -----------------|--+-----------------> P3
          |                                          |
          +------------- same-level skip B4 ---------+

    i.e. ``T4 = C3(w(B4, up(T5)))``, ``T3 = C3(w(B3, up(T4)))``, ``P3 = T3``,
    ``P4 = C3(w(B4, T4, down(P3)))``, ``P5 = C3(w(B5, down(P4)))`` with ``T5 = B5``.

    Every level keeps the backbone's channel count; the 1x1 and strided 3x3 convs on the
    resampling edges match channels between levels. Intermediate layers build every level up
    to the backbone's deepest map (the next layer needs it); the last layer stops at
    ``max(levels)``, so the exclusive layout ``[2, 3, 4]`` has no P5 output node and no unused
    parameter (and no P5 at all when the backbone drops it, ``unused_levels: drop``).

    Args:
        in_channels: Backbone channels by level.
        levels: Detection levels.
        depth_multiple: Scales the C3 repeats at the nodes.
        repeats: Number of stacked BiFPN layers (at least 1).

    Shapes:
        ``{level: [B, C_l, H_l, W_l]} -> {level: [B, C_l, H_l, W_l]}`` for ``levels``.
    """

    def __init__(
        self,
        in_channels: Mapping[int, int],
        levels: Sequence[int] = (3, 4, 5),
        depth_multiple: float = 1.0,
        repeats: int = 1,
    ) -> None:
        super().__init__(in_channels, levels)
        if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
            raise ConfigError(f"bifpn repeats must be an integer >= 1, got {repeats!r}")
        n = scale_depth(C3_DEPTH, depth_multiple)
        top, last = self.in_levels[-1], self.levels[-1]
        self.layers = nn.ModuleList(
            BiFPNLayer(self.in_channels, last if index == repeats - 1 else top, n)
            for index in range(repeats)
        )
        self.out_channels = {level: self.in_channels[level] for level in self.levels}

    def forward(self, features: Mapping[int, torch.Tensor]) -> dict[int, torch.Tensor]:
        """Runs the stacked layers and returns the detection levels."""
        x = {level: features[level] for level in self.in_levels}
        for layer in self.layers:
            x = layer(x)
        return {level: x[level] for level in self.levels}
