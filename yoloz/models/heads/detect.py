"""YOLOv5 detection head: a 1x1 conv per level and YOLOv5's box decoding."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import nn

from yoloz.errors import ConfigError
from yoloz.models.levels import check_levels, stride_of
from yoloz.registry import HEADS

# Bias priors: ~8 objects per 640x640 image, class probability ~0.6 / num_classes.
PRIOR_OBJECTS = 8
PRIOR_IMAGE_SIZE = 640
PRIOR_CLASS_PROB = 0.6


@HEADS.register("detect")
class Detect(nn.Module):
    """YOLOv5 ``Detect`` with anchors stored in input pixels.

    Each level's map goes through a 1x1 conv to ``A * (5 + num_classes)`` channels. Decoding
    (per anchor, with ``s`` the sigmoid of the raw output and ``g`` the cell index):
    ``xy = (2 s_xy - 0.5 + g) * stride``, ``wh = (2 s_wh)^2 * anchor``, objectness and class
    probabilities ``s_obj, s_cls``.

    Args:
        in_channels: Channels of the neck's map per level.
        levels: Detection levels.
        num_classes: Number of classes (at least 1).
        anchors: Anchors ``[L, A, 2]``, widths and heights in input pixels.

    Attributes:
        anchors: Buffer ``[L, A, 2]`` (pixels), saved with the model.
        stride: Buffer ``[L]`` (pixels), ``2**level``.
    """

    anchors: torch.Tensor
    stride: torch.Tensor

    def __init__(
        self,
        in_channels: Mapping[int, int],
        levels: Sequence[int],
        num_classes: int,
        anchors: torch.Tensor,
    ) -> None:
        super().__init__()
        self.levels = check_levels(levels)
        if int(num_classes) < 1:
            raise ConfigError(f"num_classes must be at least 1, got {num_classes}")
        anchors = torch.as_tensor(anchors, dtype=torch.float32)
        if anchors.ndim != 3 or anchors.shape[0] != len(self.levels) or anchors.shape[2] != 2:
            raise ConfigError(
                f"anchors must have shape [{len(self.levels)}, A, 2], got {list(anchors.shape)}"
            )
        missing = [level for level in self.levels if level not in in_channels]
        if missing:
            raise ConfigError(f"detect head: no input channels for levels {missing}")
        self.num_classes = int(num_classes)
        self.num_outputs = 5 + self.num_classes
        self.num_anchors = int(anchors.shape[1])
        self.register_buffer("anchors", anchors.clone())
        strides = [float(stride_of(level)) for level in self.levels]
        self.register_buffer("stride", torch.tensor(strides))
        self.m = nn.ModuleList(
            nn.Conv2d(in_channels[level], self.num_anchors * self.num_outputs, 1)
            for level in self.levels
        )
        self._grids: dict[tuple[int, int, int, torch.device, torch.dtype], torch.Tensor] = {}
        self.initialize_biases()

    @torch.no_grad()
    def initialize_biases(self) -> None:
        """Sets YOLOv5's objectness and class bias priors."""
        for conv, stride in zip(self.m, self.stride.tolist(), strict=True):
            bias = conv.bias.view(self.num_anchors, self.num_outputs)
            bias[:, 4] += math.log(PRIOR_OBJECTS / (PRIOR_IMAGE_SIZE / stride) ** 2)
            bias[:, 5:] += math.log(PRIOR_CLASS_PROB / (self.num_classes - 0.99))

    def forward(self, features: Mapping[int, torch.Tensor]) -> list[torch.Tensor]:
        """Returns the raw maps ``[B, A, H_l, W_l, 5 + num_classes]`` in level order."""
        outputs = []
        for conv, level in zip(self.m, self.levels, strict=True):
            y = conv(features[level])
            batch, _, height, width = y.shape
            y = y.view(batch, self.num_anchors, self.num_outputs, height, width)
            outputs.append(y.permute(0, 1, 3, 4, 2).contiguous())
        return outputs

    def decode(self, raw: Sequence[torch.Tensor]) -> torch.Tensor:
        """Decodes raw maps into ``[B, N, 5 + num_classes]`` (cx, cy, w, h px, obj, classes).

        ``N = sum_l A * H_l * W_l``, levels in order, anchors before rows before columns. The
        raw maps are not modified; without autograd the boxes are decoded in place in the
        sigmoid output, which saves a copy of every map (not while tracing for an export:
        exporters do not keep in-place writes into slices).
        """
        decoded = []
        for index, y in enumerate(raw):
            batch, _, height, width, _ = y.shape
            grid = self._grid(index, height, width, y.device, y.dtype)
            stride = self.stride[index].to(y.dtype)
            anchor = self.anchors[index].to(y.dtype).view(1, self.num_anchors, 1, 1, 2)
            y = y.sigmoid()
            if (torch.is_grad_enabled() and y.requires_grad) or torch.jit.is_tracing():
                xy = (y[..., :2] * 2.0 + grid) * stride
                wh = (y[..., 2:4] * 2.0) ** 2 * anchor
                y = torch.cat((xy, wh, y[..., 4:]), dim=-1)
            else:
                y[..., :2].mul_(2.0).add_(grid).mul_(stride)
                y[..., 2:4].mul_(2.0).square_().mul_(anchor)
            decoded.append(y.view(batch, -1, self.num_outputs))
        return torch.cat(decoded, dim=1)

    def _grid(
        self, index: int, height: int, width: int, device: torch.device, dtype: torch.dtype
    ) -> torch.Tensor:
        """Returns the cell offsets minus 0.5, ``[1, 1, H, W, 2]`` as (x, y), cached by shape."""
        key = (index, height, width, device, dtype)
        if key not in self._grids:
            ys, xs = torch.meshgrid(
                torch.arange(height, device=device, dtype=dtype),
                torch.arange(width, device=device, dtype=dtype),
                indexing="ij",
            )
            self._grids[key] = (torch.stack((xs, ys), dim=-1) - 0.5).view(1, 1, height, width, 2)
        return self._grids[key]

    @torch.no_grad()
    def set_anchors(self, anchors: torch.Tensor) -> None:
        """Replaces the anchors (pixels) in place; the shape ``[L, A, 2]`` must not change.

        Raises:
            ConfigError: If the shape differs from the current anchors.
        """
        anchors = torch.as_tensor(anchors, dtype=self.anchors.dtype, device=self.anchors.device)
        if anchors.shape != self.anchors.shape:
            raise ConfigError(
                f"new anchors have shape {list(anchors.shape)}, the head was built for "
                f"{list(self.anchors.shape)}; change anchors_per_level in the config instead"
            )
        self.anchors.copy_(anchors)
