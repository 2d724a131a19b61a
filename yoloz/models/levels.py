"""Feature-map levels: level ``l`` has stride ``2**l`` (P2 = 4 ... P5 = 32)."""

from __future__ import annotations

from collections.abc import Sequence

from yoloz.errors import ConfigError

MIN_LEVEL = 2
MAX_LEVEL = 5
BACKBONE_LEVELS: tuple[int, ...] = tuple(range(MIN_LEVEL, MAX_LEVEL + 1))
EXAMPLES = "[3, 4, 5] (default), [2, 3, 4, 5] (extra-small inclusive), [2, 3, 4] (exclusive)"


def check_levels(levels: Sequence[int]) -> list[int]:
    """Validates detection levels and returns them as a plain list.

    Levels must be a contiguous ascending run of at least two levels within 2..5.

    Raises:
        ConfigError: If ``levels`` is not such a run; the message names valid choices.
    """
    try:
        values = [int(level) for level in levels]
    except (TypeError, ValueError):
        raise ConfigError(
            f"levels must be a list of integers, e.g. {EXAMPLES}; got {levels!r}"
        ) from None
    problem = ""
    if len(values) < 2:
        problem = "at least two levels are needed"
    elif any(level < MIN_LEVEL or level > MAX_LEVEL for level in values):
        problem = f"levels must lie within {MIN_LEVEL}..{MAX_LEVEL} (strides 4..32)"
    elif values != list(range(values[0], values[0] + len(values))):
        problem = "levels must be contiguous and ascending"
    if problem:
        raise ConfigError(f"invalid levels {list(levels)!r}: {problem}; valid examples: {EXAMPLES}")
    return values


#: What becomes of the backbone levels above the highest detection level (P5 in the exclusive
#: layout ``[2, 3, 4]``): ``keep`` computes them and starts the neck's top-down path there
#: (YOLOv5's wiring, no head on them); ``drop`` computes them nowhere, so backbone and neck stop
#: at the highest detection level (the paper's "getting rid of the original lower-resolution
#: feature map reduces the amount of processing needed").
UNUSED_LEVELS = ("keep", "drop")


def check_unused_levels(value: object) -> str:
    """Validates a model config's ``unused_levels`` value.

    Raises:
        ConfigError: If it is not ``keep`` or ``drop``.
    """
    if value not in UNUSED_LEVELS:
        raise ConfigError(
            f"unused_levels must be one of {', '.join(UNUSED_LEVELS)} (the backbone levels above "
            f"the highest detection level: computed, or not at all); got {value!r}"
        )
    return str(value)


def input_levels(levels: Sequence[int], unused_levels: str = "keep") -> list[int]:
    """Backbone levels a neck consumes: from the lowest detection level up to its deepest map.

    With ``keep`` the deepest map is P5 even when no head sits on P5 (the extra-small exclusive
    layout ``[2, 3, 4]``); with ``drop`` it is the highest detection level.
    """
    top = MAX_LEVEL if check_unused_levels(unused_levels) == "keep" else max(levels)
    return list(range(min(levels), top + 1))


def stride_of(level: int) -> int:
    """Returns the stride in input pixels of a level (``2**level``)."""
    return 2**level
