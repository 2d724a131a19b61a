"""Settings shared by several commands, each one validated type with its named instances.

`NMSSettings` is what every use of non-maximum suppression takes: the evaluation of a
validation or test (`EVAL`, YOLOv5's ``val.py``), detection (`DETECT`, YOLOv5's
``detect.py``) and the NMS inside an exported graph (`GRAPH`). The detections of a model, the
`~yoloz.Predictor`, the latency callback, the sliced test, the confusion matrix and the export
read these instances or a validated copy of them (`NMSSettings.from_mapping` for a config node,
`dataclasses.replace` for a change), and the NMS nodes of ``conf/{train,test,detect,export}.yaml``
hold the same values (``tests/test_settings.py`` checks them).

The batch-1 latency protocol of a test (after fit in ``yoloz-train``, and ``yoloz-test``) is
`LatencySettings`, read from the one node ``latency`` of ``conf/train.yaml`` and
``conf/test.yaml`` (`latency_settings`). Sliced inference's options are `SliceOptions`
(`slice_options` reads the ``slice`` node of ``conf/test.yaml`` and ``conf/detect.yaml``). The
nodes hold the dataclasses' defaults; ``tests/test_settings.py`` checks them.

This module imports nothing of PyTorch, so the command-line checks validate a threshold before
any model loads.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

from yoloz.errors import ConfigError, unknown_key_error
from yoloz.plain import to_plain

__all__ = [
    "DETECT",
    "EVAL",
    "GRAPH",
    "NMS_KEYS",
    "NMSSettings",
    "LATENCY",
    "LatencySettings",
    "SliceOptions",
    "latency_settings",
    "slice_options",
    "unit_interval",
]


def unit_interval(name: str, value: Any) -> float:
    """``value`` as a float in [0, 1], else a `ConfigError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{name} must be a number in [0, 1], got {value!r}")
    if not 0.0 <= float(value) <= 1.0:
        raise ConfigError(f"{name} must lie in [0, 1], got {value}")
    return float(value)


def _switch(name: str, value: Any) -> bool:
    """``value`` as a bool (true/false only), else a `ConfigError` naming ``name``."""
    if not isinstance(value, bool):
        raise ConfigError(f"{name} must be true or false, got {value!r}")
    return value


def _positive_count(name: str, value: Any) -> int:
    """``value`` as an int >= 1, else a `ConfigError` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{name} must be a whole number >= 1, got {value!r}")
    return int(value)


def _class_indices(value: Any) -> tuple[int, ...] | None:
    """Class indices as a tuple of ints >= 0, or None for every class."""
    if value is None:
        return None
    values = [value] if isinstance(value, int) and not isinstance(value, bool) else value
    wrong = not isinstance(values, Sequence) or isinstance(values, str) or not values
    if not wrong:
        wrong = any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in values)
    if wrong:
        raise ConfigError(f"classes must be class indices, e.g. [0, 2], or null; got {value!r}")
    return tuple(int(index) for index in values)


@dataclass(frozen=True)
class NMSSettings:
    """One use of NMS: its thresholds, its cap and how it treats classes.

    Attributes:
        conf_thres: Score threshold (``objectness * class probability``), in [0, 1]; a
            candidate must score strictly above it.
        iou_thres: A box whose IoU with a higher-scoring kept box exceeds it is dropped, in
            [0, 1].
        max_det: Most detections kept per image.
        multi_label: Every class above ``conf_thres`` makes its own candidate (evaluation);
            False: each box keeps its best class only (detection).
        agnostic: Suppress across classes instead of per class.
        classes: Keep only these class indices; None keeps all.

    Raises:
        ConfigError: For a value out of its range or of the wrong type.
    """

    conf_thres: float
    iou_thres: float
    max_det: int
    multi_label: bool
    agnostic: bool = False
    classes: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "conf_thres", unit_interval("conf_thres", self.conf_thres))
        object.__setattr__(self, "iou_thres", unit_interval("iou_thres", self.iou_thres))
        object.__setattr__(self, "max_det", _positive_count("max_det", self.max_det))
        object.__setattr__(self, "multi_label", _switch("multi_label", self.multi_label))
        object.__setattr__(self, "agnostic", _switch("agnostic", self.agnostic))
        object.__setattr__(self, "classes", _class_indices(self.classes))

    @classmethod
    def from_mapping(
        cls, values: Mapping[str, Any] | None, base: NMSSettings, path: str = ""
    ) -> NMSSettings:
        """``base`` with the keys of ``values`` replaced, validated.

        Args:
            values: Some of the fields by name (a config node or a checkpoint's stored
                ``eval_cfg``); None: ``base`` itself.
            base: The settings the missing keys come from (`EVAL`, `DETECT`, ...).
            path: The config node the values are (``module.eval_cfg``; empty: a command's
                top-level keys), for the error of an unknown key.

        Returns:
            The settings.

        Raises:
            ConfigError: For an unknown key (naming the close match) or a bad value.
        """
        given = dict(values or {})
        if not given:
            return base
        unknown = [key for key in given if key not in NMS_KEYS]
        if unknown:
            raise unknown_key_error(path, unknown[0], NMS_KEYS)
        return dataclasses.replace(base, **given)

    def as_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (``classes`` a list), as checkpoints and metadata store."""
        values = dataclasses.asdict(self)
        values["classes"] = None if self.classes is None else list(self.classes)
        return values

    def thresholds(self) -> dict[str, Any]:
        """The four values a config node or an export's metadata records (no class choice)."""
        return {key: getattr(self, key) for key in NMS_KEYS[:4]}


#: The field names, in order.
NMS_KEYS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(NMSSettings))

#: Evaluation (validation, ``yoloz-test``): YOLOv5's ``val.py``, every class a candidate.
EVAL = NMSSettings(conf_thres=0.001, iou_thres=0.6, max_det=300, multi_label=True)
#: Detection (``yoloz-detect``, the `~yoloz.Predictor`): YOLOv5's ``detect.py``, best class.
DETECT = NMSSettings(conf_thres=0.25, iou_thres=0.45, max_det=1000, multi_label=False)
#: NMS inside an exported graph (``yoloz-export nms=true``): detection's thresholds with a
#: fixed output of 300 rows per image.
GRAPH = dataclasses.replace(DETECT, max_det=300)


def _node_values(node: Mapping[str, Any], allowed: Sequence[str], prefix: str) -> dict[str, Any]:
    """A config node's values as plain ones, every key checked against ``allowed``.

    Raises:
        ConfigError: For an unknown key (`yoloz.errors.unknown_key_error`: its close matches,
            else the keys there are).
    """
    values = {str(k): to_plain(v) for k, v in node.items()}
    for key in values:
        if key not in allowed:
            raise unknown_key_error(prefix, key, allowed)
    return values


# ------------------------------------------------------------------------------ slicing

#: The switch of the config node (``slice.enabled``); not a field of `SliceOptions`.
ENABLED_KEY = "enabled"


@dataclass(frozen=True)
class SliceOptions:
    """How an image is cut into tiles and how their detections are merged.

    Attributes:
        size: Tile side in pixels of the original image (tiles are ``size`` x ``size``, cut
            to the image where it is smaller). Each tile is letterboxed to the predictor's
            ``img_size``, so the magnification against the whole image is
            ``max(h, w) / size``.
        overlap: Fraction of ``size`` that neighbouring tiles share at least, in [0, 1);
            an object smaller than ``overlap * size`` lies whole in some tile.
        full: Also run the whole image (for objects larger than a tile's overlap).
        merge_iou: IoU above which the merge discards the lower-scoring of two boxes of one
            class; None: the predictor's NMS IoU (``iou_thres``).
        agnostic: Merge across classes (one box per object whatever its class).
        drop_cut: With ``full``, drop a tile's boxes that touch one of the tile's edges inside
            the image (within `yoloz.slicing.CUT_MARGIN` pixels): they are objects the tile
            cuts, whose whole box the merge would keep beside the cut one (their IoU is low).
            An object smaller than the overlap lies whole in a neighbouring tile; a larger one
            is the whole image's. Without ``full`` the cut boxes are kept (they may be all
            there is).
    """

    size: int = 640
    overlap: float = 0.2
    full: bool = True
    merge_iou: float | None = None
    agnostic: bool = False
    drop_cut: bool = True

    def __post_init__(self) -> None:
        """Checks the values.

        Raises:
            ConfigError: For a size that is not a positive integer, an overlap outside [0, 1),
                a merge IoU outside [0, 1] or a switch that is not a boolean.
        """
        if isinstance(self.size, bool) or not isinstance(self.size, numbers.Integral):
            raise ConfigError(f"slice.size must be a whole number of pixels, got {self.size!r}")
        if self.size < 1:
            raise ConfigError(f"slice.size must be at least 1 pixel, got {self.size}")
        if not _is_number(self.overlap) or not 0.0 <= float(self.overlap) < 1.0:
            raise ConfigError(f"slice.overlap must lie in [0, 1), got {self.overlap!r}")
        if self.merge_iou is not None and (
            not _is_number(self.merge_iou) or not 0.0 <= float(self.merge_iou) <= 1.0
        ):
            raise ConfigError(
                f"slice.merge_iou must lie in [0, 1] or be null, got {self.merge_iou!r}"
            )
        for key in ("full", "agnostic", "drop_cut"):
            if not isinstance(getattr(self, key), bool):
                raise ConfigError(f"slice.{key} must be true or false, got {getattr(self, key)!r}")
        object.__setattr__(self, "size", int(self.size))
        object.__setattr__(self, "overlap", float(self.overlap))
        if self.merge_iou is not None:
            object.__setattr__(self, "merge_iou", float(self.merge_iou))

    def to_dict(self) -> dict[str, Any]:
        """The options as plain values (what ``results.json`` and ``detections.json`` record)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}


def _is_number(value: Any) -> bool:
    """A real number (NumPy's too, which register as `numbers.Real`), not a boolean."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def slice_options(value: SliceOptions | Mapping[str, Any] | bool | None) -> SliceOptions | None:
    """The slicing a user asked for, or None for none.

    Args:
        value: None or False (no slicing); True (the defaults of `SliceOptions`); a
            `SliceOptions`; or a mapping of its fields, optionally with ``enabled`` (the
            config node of ``yoloz-detect`` / ``yoloz-test``: ``enabled: false`` turns slicing
            off whatever the other keys say; a mapping without it slices).

    Returns:
        The options, or None when slicing is off.

    Raises:
        ConfigError: For an unknown key (naming the close match), a bad value or a value of
            another type.
    """
    if value is None or value is False:
        return None
    if value is True:
        return SliceOptions()
    if isinstance(value, SliceOptions):
        return value
    if not isinstance(value, Mapping) and not _is_dict_config(value):
        raise ConfigError(
            f"slice must be true, false or a mapping of {_field_names()}, got {value!r}"
        )
    items = _node_values(value, [*_field_names(), ENABLED_KEY], "slice")
    enabled = items.pop(ENABLED_KEY, True)
    if not isinstance(enabled, bool):
        raise ConfigError(f"slice.enabled must be true or false, got {enabled!r}")
    return SliceOptions(**items) if enabled else None


def _field_names() -> list[str]:
    return [f.name for f in fields(SliceOptions)]


def _is_dict_config(value: Any) -> bool:
    return type(value).__name__ == "DictConfig" and hasattr(value, "items")


# ------------------------------------------------------------------------------ latency


@dataclass(frozen=True)
class LatencySettings:
    """The batch-1 latency protocol: a fused copy of the model, warm-up, then timed images.

    Attributes:
        num_images: Timed test images (cycled when the split has fewer), at least 1.
        warmup: Untimed images before them, at least 0.
        half: fp16 on a CUDA device (ignored on the CPU).
        channels_last: Model and input in the channels-last memory format.

    Raises:
        ConfigError: For a count out of its range or a switch that is not a boolean.
    """

    num_images: int = 100
    warmup: int = 10
    half: bool = True
    channels_last: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "num_images", _positive_count("latency.num_images", self.num_images)
        )
        warmup = self.warmup
        if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
            raise ConfigError(f"latency.warmup must be a whole number >= 0, got {warmup!r}")
        for key in ("half", "channels_last"):
            _switch(f"latency.{key}", getattr(self, key))


#: The protocol's defaults (the ``latency`` nodes hold the same values).
LATENCY = LatencySettings()


def latency_settings(node: LatencySettings | Mapping[str, Any] | None) -> LatencySettings:
    """The ``latency`` node of a command as `LatencySettings` (missing keys: `LATENCY`'s).

    Raises:
        ConfigError: For an unknown key (naming the close match) or a bad value.
    """
    if isinstance(node, LatencySettings):
        return node
    values = _node_values(node or {}, [f.name for f in fields(LatencySettings)], "latency")
    return dataclasses.replace(LATENCY, **values)
