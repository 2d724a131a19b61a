"""The names the metrics publish: size bins, pixel frames and result keys, in one table.

`yoloz.metrics.SizeBinnedMAP` and `yoloz.metrics.best_f1` build their result keys here, and
every reader of those results (``results.json``, ``metrics.csv``, ``results.csv``, the study
report, dataset statistics, tools) takes the names from here instead of spelling them again.

A key is ``<figure>[_<size bin>][_subset][_<frame>]``:

- ``map50``, ``map`` (IoU .50:.95), ``map75``, ``mar_<max_det>``, ``precision``, ``recall``,
  ``f1``, ``conf_best_f1``, ``ap50_per_class``, ``ap_per_class``;
- ``_small`` / ``_medium`` / ``_large``: objects of one size bin only (COCO's
  ``small < 32² <= medium < 96² <= large``, areas in squared pixels);
- ``_subset``: averaged over the class subset only (the study's yellow and blue cones);
- ``_input``: binned by size in network-input pixels, where the default frame is the
  original image's (``yoloz.callbacks.SizeBinnedMAPCallback(both_frames=True)``).

Besides those built-in keys, a registered metric (`yoloz.metrics.base`) publishes its own as
`MetricKey` entries (name, meaning, how the test table prints it); ``results.json`` carries them
under `METRIC_KEYS`, so readers take a plugin metric's keys from the file without importing it.

This module imports nothing of yoloz or PyTorch, so light readers (the report, dataset
statistics) use it without loading the evaluator.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

#: Side lengths in pixels of the size-bin edges (COCO): small < 32², medium < 96² <= large.
SIZE_EDGES: tuple[int, ...] = (32, 96)
#: The same edges as areas in squared pixels, as `SizeBinnedMAP` takes them.
AREA_EDGES: tuple[int, ...] = tuple(side**2 for side in SIZE_EDGES)
#: Names of the size bins, smallest first (one more than the edges).
SIZE_BINS: tuple[str, ...] = ("small", "medium", "large")
SMALL, MEDIUM, LARGE = SIZE_BINS

#: The pixel frames a box's area can be measured in: the original image (COCO's convention,
#: the default) and the letterboxed network input (the study's "small").
FRAMES: tuple[str, ...] = ("original", "input")
ORIGINAL_FRAME, INPUT_FRAME = FRAMES
#: The part of a key that marks the class subset's average, and the same as a key's ending.
SUBSET = "subset"
SUBSET_SUFFIX = f"_{SUBSET}"

#: mAP over IoU .50:.95, at IoU 0.5 and at IoU 0.75.
MAP = "map"
MAP50 = "map50"
MAP75 = "map75"
#: Mean average recall (``mar_<max_det>``, ``mar_<size bin>``).
MAR = "mar"
#: Per-class AP@0.5 and AP@.50:.95 tensors.
AP50_PER_CLASS = "ap50_per_class"
AP_PER_CLASS = "ap_per_class"
#: Precision, recall and F1 at the confidence that maximises F1, and that confidence.
PRECISION = "precision"
RECALL = "recall"
F1 = "f1"
CONF_BEST_F1 = "conf_best_f1"
BEST_F1_KEYS: tuple[str, ...] = (PRECISION, RECALL, F1, CONF_BEST_F1)


def result_key(
    figure: str, size: str | None = None, *, subset: bool = False, frame: str | None = None
) -> str:
    """The result key of a figure, optionally for one size bin, the class subset or a frame.

    Args:
        figure: The figure (``map50``, ``map``, ``mar``, ... or a key built here already).
        size: A size-bin name (``small``) or None for every size.
        subset: Whether the key is the class subset's average.
        frame: A frame suffix (``input``) for figures binned in the non-default frame.

    Returns:
        E.g. ``map50``, ``map50_small``, ``map50_small_subset``, ``map_medium_subset_input``.
    """
    parts = [figure, size, SUBSET if subset else None, frame]
    return "_".join(part for part in parts if part)


#: mAP@0.5 of each size bin: ``map50_small``, ``map50_medium``, ``map50_large``.
MAP50_BY_SIZE: tuple[str, ...] = tuple(result_key(MAP50, size) for size in SIZE_BINS)
#: The same, binned in network-input pixels: ``map50_small_input``, ...
MAP50_BY_SIZE_INPUT: tuple[str, ...] = tuple(
    result_key(MAP50, size, frame=INPUT_FRAME) for size in SIZE_BINS
)
MAP50_SMALL, MAP50_MEDIUM, MAP50_LARGE = MAP50_BY_SIZE
MAP50_SMALL_INPUT = MAP50_BY_SIZE_INPUT[0]
#: The study's two figures over the class subset (yellow and blue cones).
MAP50_SUBSET = result_key(MAP50, subset=True)
MAP50_SMALL_SUBSET = result_key(MAP50, SMALL, subset=True)


def size_bins_text(
    edges: Sequence[float] = SIZE_EDGES, names: Sequence[str] = SIZE_BINS, square: str = "²"
) -> str:
    """The size bins in words, e.g. ``small < 32² <= medium < 96² <= large``.

    Args:
        edges: Edge side lengths in pixels (``len(names) - 1`` of them).
        names: Bin names, smallest first.
        square: How a squared side is written (``"²"`` or ``"^2"``).

    Raises:
        ValueError: If there is not one name more than edges.
    """
    if len(names) != len(edges) + 1:
        raise ValueError(f"need {len(edges) + 1} bin names for edges {tuple(edges)}, got {names}")
    text = str(names[0])
    for edge, name in zip(edges, names[1:], strict=True):
        text += f" < {edge}{square} <= {name}"
    return text


#: The ``results.json`` entry holding the keys of the registered metrics that ran (by key name).
METRIC_KEYS = "metric_keys"


@dataclass(frozen=True)
class MetricKey:
    """A figure a registered metric publishes: its key, its meaning, how the test table prints it.

    Attributes:
        name: The result key (``boxes_per_image``), logged as ``val/<name>`` / ``test/<name>``.
        meaning: One line saying what the figure is.
        header: The column heading of the printed test table (and of the report's tables);
            None keeps the figure out of the tables (it is still in ``results.json``).
        digits: Decimals the tables print.
    """

    name: str
    meaning: str
    header: str | None = None
    digits: int = 3

    def plain(self) -> dict[str, Any]:
        """The key as JSON-ready values (``results.json`` under `METRIC_KEYS`), name excluded."""
        return {"meaning": self.meaning, "header": self.header, "digits": self.digits}

    def format(self, value: float | None) -> str:
        """A value as the tables print it: `digits` decimals, blank when not computed."""
        return "" if value is None else f"{value:.{self.digits}f}"


def metric_keys_from_plain(entries: Mapping[str, Any] | None) -> tuple[MetricKey, ...]:
    """The `MetricKey` entries of a ``results.json``'s `METRIC_KEYS` mapping, in its order.

    Args:
        entries: ``{name: {"meaning", "header", "digits"}}`` as `MetricKey.plain` writes it;
            None or a non-mapping for none (a file written before metrics published keys).
    """
    if not isinstance(entries, Mapping):
        return ()
    keys = []
    for name, entry in entries.items():
        entry = entry if isinstance(entry, Mapping) else {}
        header = entry.get("header")
        keys.append(
            MetricKey(
                name=str(name),
                meaning=str(entry.get("meaning", "")),
                header=None if header is None else str(header),
                digits=int(entry.get("digits", 3)),
            )
        )
    return tuple(keys)
