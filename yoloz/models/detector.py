"""The detector: backbone -> neck -> head as one module, built from a plain config."""

from __future__ import annotations

import copy
from collections.abc import Iterable
from typing import Any

import torch
from torch import nn

from yoloz.models.blocks import Conv
from yoloz.models.levels import stride_of


def size_divisibility_of(map_levels: Iterable[int]) -> int:
    """The multiple input height and width must be for a network computing maps at these levels.

    The stride of the deepest map: an input of another size gives maps whose upsampled and
    downsampled sizes differ by one, and a neck's concatenations fail. The one formula behind
    `Detector.size_divisibility` (over the maps a built detector computes) and
    `yoloz.models.size_divisibility` (over the maps a model config will build).

    Args:
        map_levels: Levels of every feature map the network computes (backbone and detection).

    Returns:
        ``2**max(map_levels)``, e.g. 32 when the deepest map is P5.
    """
    return stride_of(max(map_levels))


class Detector(nn.Module):
    """A YOLO detector assembled from registered components.

    Args:
        backbone: Maps ``[B, 3, H, W]`` to ``{level: map}``.
        neck: Maps backbone maps to ``{level: map}`` for the detection levels.
        head: The detection head (``forward`` gives raw maps, ``decode`` the predictions).
        config: The plain model config the detector was built from (kept JSON/YAML-able).

    Attributes:
        levels: Detection levels, e.g. ``[3, 4, 5]``.
        strides: Their strides in pixels, ``2**level``.
        num_classes: Number of classes.
        size_divisibility: The multiple input height and width must be (see the property).
    """

    def __init__(
        self, backbone: nn.Module, neck: nn.Module, head: nn.Module, config: dict[str, Any]
    ) -> None:
        super().__init__()
        self.backbone = backbone
        self.neck = neck
        self.head = head
        self.levels: list[int] = list(head.levels)
        self.strides: list[int] = [stride_of(level) for level in self.levels]
        self.num_classes: int = int(head.num_classes)
        self.config: dict[str, Any] = copy.deepcopy(config)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor] | torch.Tensor:
        """Runs the model.

        Args:
            x: Images ``[B, 3, H, W]``, float in 0..1, H and W multiples of
                :attr:`size_divisibility`.

        Returns:
            In training mode the raw maps ``[B, A, H/s, W/s, 5 + nc]`` per level (level order);
            in eval mode the decoded predictions ``[B, N, 5 + nc]``.
        """
        raw = self.forward_raw(x)
        return raw if self.training else self.head.decode(raw)

    def forward_raw(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Returns the raw maps ``[B, A, H/s, W/s, 5 + nc]`` per level, in any mode.

        Raises:
            ValueError: If the input is not ``[B, 3, H, W]`` with H and W multiples of
                :attr:`size_divisibility`.
        """
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"expected images [B, 3, H, W], got shape {list(x.shape)}")
        multiple = self.size_divisibility
        if x.shape[-2] % multiple or x.shape[-1] % multiple:
            raise ValueError(
                f"image height and width must be multiples of {multiple}, "
                f"got {x.shape[-2]}x{x.shape[-1]}"
            )
        return self.head(self.neck(self.backbone(x)))

    def set_anchors(self, anchors: torch.Tensor) -> None:
        """Replaces the head's anchors ``[L, A, 2]`` (pixels) and records them in ``config``."""
        anchors = torch.as_tensor(anchors, dtype=torch.float32)
        self.head.set_anchors(anchors)
        self.config["anchors"] = [
            [[float(value) for value in anchor] for anchor in level]
            for level in self.head.anchors.detach().cpu().tolist()
        ]

    def fuse(self) -> Detector:
        """Folds every BatchNorm into its convolution (inference only) and returns ``self``."""
        for module in self.modules():
            if isinstance(module, Conv):
                module.fuse()
        return self

    @property
    def size_divisibility(self) -> int:
        """The multiple that input height and width must be: the stride of the deepest map.

        Not the largest detection stride: the backbone always computes its maps up to the
        deepest one it declares (P5, stride 32, with SPPF on it), and the neck's top-down path
        starts there, even when no head sits on it (``levels=[2, 3, 4]``): see
        `size_divisibility_of`. Data modules letterbox to this multiple and commands check their
        ``img_size`` against it; before a model exists, `yoloz.models.size_divisibility` gives
        the same number from the model config.
        """
        return size_divisibility_of([*self.backbone.out_channels, *self.levels])

    @property
    def anchors(self) -> torch.Tensor:
        """The head's anchors ``[L, A, 2]`` in pixels."""
        return self.head.anchors

    def extra_repr(self) -> str:
        """Shows the preset name, levels and class count in ``print(model)``."""
        return (
            f"name={self.config.get('name')!r}, levels={self.levels}, "
            f"num_classes={self.num_classes}"
        )
