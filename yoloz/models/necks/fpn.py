"""FPN neck: the top-down half of PANet (the study's simplification)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from yoloz.models.blocks import C3, Conv, Upsample2x, scale_depth
from yoloz.models.necks.base import Neck
from yoloz.registry import NECKS

C3_DEPTH = 3


@NECKS.register("fpn")
class FPN(Neck):
    """Top-down feature pyramid with C3 nodes, no bottom-up path.

    Wiring for levels ``[3, 4, 5]`` (``C_l`` = backbone channels of level l)::

        B5 -> C3 ------------------------------------------> P5
               |
               up2x
        B4 -> cat -> Conv1x1(C4) -> C3 ----------------------> P4
                                     |
                                     up2x
        B3 ---------------------->  cat -> Conv1x1(C3) -> C3 -> P3

    ``[2, 3, 4, 5]`` adds one more top-down step to B2; ``[2, 3, 4]`` does too but returns no
    P5 (its C3 node still feeds the path below), unless the backbone drops P5 (model config
    ``unused_levels: drop``): then the path starts at B4 and no P5 node exists.

    Args:
        in_channels: Backbone channels by level.
        levels: Detection levels.
        depth_multiple: Scales the C3 repeats.

    Shapes:
        ``{level: [B, C_l, H_l, W_l]} -> {level: [B, C_l, H_l, W_l]}`` for ``levels``.
    """

    def __init__(
        self,
        in_channels: Mapping[int, int],
        levels: Sequence[int] = (3, 4, 5),
        depth_multiple: float = 1.0,
    ) -> None:
        super().__init__(in_channels, levels)
        c = self.in_channels
        n = scale_depth(C3_DEPTH, depth_multiple)
        top = self.in_levels[-1]
        self.up = Upsample2x()
        self.top = C3(c[top], c[top], n, shortcut=False)
        self.reduce = nn.ModuleDict()
        self.nodes = nn.ModuleDict()
        for level in range(top - 1, self.levels[0] - 1, -1):
            self.reduce[f"p{level}"] = Conv(c[level + 1] + c[level], c[level], 1, 1)
            self.nodes[f"p{level}"] = C3(c[level], c[level], n, shortcut=False)
        self.out_channels = {level: c[level] for level in self.levels}

    def forward(self, features: Mapping[int, torch.Tensor]) -> dict[int, torch.Tensor]:
        """Fuses the backbone maps top-down only."""
        top = self.in_levels[-1]
        x = self.top(features[top])
        nodes = {top: x}
        for level in range(top - 1, self.levels[0] - 1, -1):
            x = self.reduce[f"p{level}"](torch.cat((self.up(x), features[level]), dim=1))
            x = self.nodes[f"p{level}"](x)
            nodes[level] = x
        return {level: nodes[level] for level in self.levels}
