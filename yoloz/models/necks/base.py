"""What every neck provides: fused maps for the detection levels and their channels."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from torch import nn

from yoloz.errors import ConfigError
from yoloz.models.levels import check_levels


class Neck(nn.Module):
    """Base class of necks.

    A neck maps backbone features ``{level: [B, C_l, H/2**l, W/2**l]}`` for the levels from
    ``min(levels)`` to the backbone's deepest map to one map per detection level,
    ``{level: [B, out_channels[level], H/2**l, W/2**l]}``, and declares ``out_channels``. Its
    top-down path starts at the deepest map the backbone provides: P5 when the backbone keeps
    the levels above the detection levels, the highest detection level when it drops them
    (`yoloz.models.levels.input_levels`).

    Args:
        in_channels: Backbone channels by level; must cover ``min(levels)`` .. ``max(levels)``
            and every level between them and the deepest one given.
        levels: Detection levels, e.g. ``[3, 4, 5]``, ``[2, 3, 4, 5]`` or ``[2, 3, 4]``.
    """

    def __init__(self, in_channels: Mapping[int, int], levels: Sequence[int]) -> None:
        super().__init__()
        self.levels: list[int] = check_levels(levels)
        channels = {int(level): int(c) for level, c in in_channels.items()}
        top = max([*channels, *self.levels])
        self.in_levels: list[int] = list(range(self.levels[0], top + 1))
        missing = [level for level in self.in_levels if level not in channels]
        if missing:
            raise ConfigError(
                f"{type(self).__name__} with levels {self.levels} needs backbone levels "
                f"{self.in_levels}, but the backbone provides {sorted(channels)}"
            )
        self.in_channels: dict[int, int] = {level: channels[level] for level in self.in_levels}
        self.out_channels: dict[int, int] = {}
