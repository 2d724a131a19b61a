"""YOLOv5 v6 PANet neck: top-down FPN path followed by a bottom-up path."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from yoloz.models.blocks import C3, Conv, Upsample2x, scale_depth
from yoloz.models.necks.base import Neck
from yoloz.registry import NECKS

C3_DEPTH = 3


@NECKS.register("pan")
class PAN(Neck):
    """YOLOv5 v6 PANet, for any contiguous run of detection levels.

    Wiring for levels ``[3, 4, 5]`` (``Bl`` = backbone map of level l, with ``C_l`` channels)::

        top-down:
          B5 -> Conv1x1(C4) = L5 -> up2x --+
          B4 ----------------------------- cat -> C3(C4) -> Conv1x1(C3) = L4 -> up2x --+
          B3 ------------------------------------------------------------------------ cat
                                                                                      |
                                                                              C3(C3) = P3
        bottom-up:
          P3 -> Conv3x3/2 -> cat(L4) -> C3(C4) = P4 -> Conv3x3/2 -> cat(L5) -> C3(C5) = P5

    ``[2, 3, 4, 5]`` extends the top-down path one level to B2 and the bottom-up path starts
    there; ``[2, 3, 4]`` does the same but stops the bottom-up path at P4, so no P5 output is
    built (the top-down path still starts from B5, unless the backbone drops P5 with the model
    config's ``unused_levels: drop``: then it starts from B4).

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
        low, high, top = self.levels[0], self.levels[-1], self.in_levels[-1]
        self.up = Upsample2x()
        self.lateral = nn.ModuleDict()
        self.top_down = nn.ModuleDict()
        channels = c[top]
        for level in range(top - 1, low - 1, -1):
            self.lateral[f"p{level + 1}"] = Conv(channels, c[level], 1, 1)
            self.top_down[f"p{level}"] = C3(2 * c[level], c[level], n, shortcut=False)
            channels = c[level]
        self.down = nn.ModuleDict()
        self.bottom_up = nn.ModuleDict()
        for level in range(low + 1, high + 1):
            self.down[f"p{level}"] = Conv(c[level - 1], c[level - 1], 3, 2)
            self.bottom_up[f"p{level}"] = C3(2 * c[level - 1], c[level], n, shortcut=False)
        self.out_channels = {level: c[level] for level in self.levels}

    def forward(self, features: Mapping[int, torch.Tensor]) -> dict[int, torch.Tensor]:
        """Fuses the backbone maps top-down, then bottom-up."""
        low, high, top = self.levels[0], self.levels[-1], self.in_levels[-1]
        x = features[top]
        laterals: dict[int, torch.Tensor] = {}
        for level in range(top - 1, low - 1, -1):
            x = self.lateral[f"p{level + 1}"](x)
            laterals[level + 1] = x
            x = self.top_down[f"p{level}"](torch.cat((self.up(x), features[level]), dim=1))
        outputs = {low: x}
        for level in range(low + 1, high + 1):
            x = torch.cat((self.down[f"p{level}"](x), laterals[level]), dim=1)
            x = self.bottom_up[f"p{level}"](x)
            outputs[level] = x
        return outputs
