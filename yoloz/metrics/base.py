"""The metric protocol: what a registered metric is, and the checks on what it publishes.

A metric is one class registered in `yoloz.registry.METRICS`, with its keys beside it::

    from yoloz.metrics.keys import MetricKey
    from yoloz.registry import METRICS


    @METRICS.register("boxes_per_image")
    class BoxesPerImage:
        keys = (MetricKey("boxes_per_image", "predictions scoring >= 0.25 per image", "box/img"),)

        def __init__(self, num_classes: int, class_names: Sequence[str]) -> None:
            self.reset()

        def reset(self) -> None: ...
        def update(self, preds, target) -> None: ...
        def compute(self) -> dict[str, float]:
            return {"boxes_per_image": ...}

`yoloz.callbacks.SizeBinnedMAPCallback` builds the metrics a config names (``metrics:
[boxes_per_image]``) beside its size-binned mAP, feeds them the same per-image ``preds`` and
``target`` dicts, and merges what they compute into its results: logged as ``val/<key>`` /
``test/<key>``, written to ``results.json`` (with the keys themselves under
`yoloz.metrics.keys.METRIC_KEYS`), printed in the test table and in ``metrics.csv`` (the
``all`` row) and read by ``results.csv`` and the study report. Nothing else names the metric.

A metric that subclasses ``torchmetrics.Metric`` (states added with ``dist_reduce_fx``) is
exact over several processes; a plain class sees each process's share of the images.
This module imports nothing of PyTorch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

from yoloz.errors import ConfigError
from yoloz.metrics.keys import MetricKey
from yoloz.registry import METRICS

if TYPE_CHECKING:
    from torch import Tensor

__all__ = [
    "STAGES",
    "Metric",
    "MetricError",
    "build_metric",
    "checked_figures",
    "metric_names",
    "metric_stages",
    "published_keys",
]

#: The evaluation stages a metric runs in unless it names fewer (its ``stages`` attribute).
STAGES: tuple[str, ...] = ("val", "test")


class MetricError(ConfigError):
    """A registered metric publishes no keys, or computes figures other than those it publishes."""


class Metric(Protocol):
    """What `METRICS` holds: a class built with the dataset's classes, fed per-image detections.

    Attributes:
        keys: The figures it computes (`MetricKey`), published beside the class.
        stages: Optional; the stages it runs in (default `STAGES`: validation and test).
    """

    keys: ClassVar[tuple[MetricKey, ...]]

    def __init__(self, num_classes: int, class_names: Sequence[str]) -> None: ...

    def reset(self) -> None:
        """Forgets every image (called at the start of each validation and test)."""

    def update(
        self, preds: Sequence[Mapping[str, Tensor]], target: Sequence[Mapping[str, Tensor]]
    ) -> None:
        """Adds one batch.

        Args:
            preds: Per image ``{"boxes": [n, 4] xyxy original-image px, "scores": [n],
                "labels": [n] int64}``.
            target: Per image ``{"boxes": [m, 4] xyxy original-image px, "labels": [m]}``.
        """

    def compute(self) -> Mapping[str, Any]:
        """The figures of every image added since `reset`: ``{key name: number or tensor}``."""


def metric_names(names: Sequence[str] | str | None) -> tuple[str, ...]:
    """The metric names of a config's ``metrics:`` list, each checked against `METRICS`.

    Args:
        names: Registered names (``["boxes_per_image"]``), one name, or None for none.

    Returns:
        The names, in order.

    Raises:
        RegistryError: For an unknown name (with the close matches and every registered name).
        MetricError: For a name listed twice, or a metric whose keys clash with another's.
    """
    if names is None:
        return ()
    listed = (names,) if isinstance(names, str) else tuple(str(name) for name in names)
    repeated = sorted({name for name in listed if listed.count(name) > 1})
    if repeated:
        raise MetricError(f"metrics: {', '.join(repeated)} listed more than once")
    publisher: dict[str, str] = {}
    for name in listed:
        for key in published_keys(name):
            if key.name in publisher:
                raise MetricError(
                    f"metric {name!r} ({METRICS.owner(name)}) publishes the key {key.name!r} "
                    f"of metric {publisher[key.name]!r} ({METRICS.owner(publisher[key.name])})"
                )
            publisher[key.name] = name
    return listed


def published_keys(name: str) -> tuple[MetricKey, ...]:
    """The keys a registered metric publishes (its class's ``keys``).

    Raises:
        RegistryError: If ``name`` is not registered.
        MetricError: If the metric publishes no `MetricKey` entries.
    """
    keys = getattr(METRICS.get(name), "keys", None)
    if not keys or not all(isinstance(key, MetricKey) for key in keys):
        raise MetricError(
            f"metric {name!r} ({METRICS.owner(name)}) publishes no keys: give its class "
            "keys = (MetricKey(...), ...) (yoloz.metrics.keys.MetricKey)"
        )
    return tuple(keys)


def metric_stages(name: str) -> tuple[str, ...]:
    """The stages a registered metric runs in (its class's ``stages``, default `STAGES`)."""
    stages = tuple(getattr(METRICS.get(name), "stages", STAGES))
    unknown = [stage for stage in stages if stage not in STAGES]
    if unknown:
        raise MetricError(f"metric {name!r}: unknown stages {unknown}; choose from {STAGES}")
    return stages


def build_metric(name: str, num_classes: int, class_names: Sequence[str]) -> Metric:
    """Builds the metric registered under ``name`` for a dataset's classes."""
    return METRICS.build(name, num_classes=int(num_classes), class_names=list(class_names))


def checked_figures(name: str, figures: Mapping[str, Any]) -> dict[str, Any]:
    """A metric's computed figures, checked against the keys it publishes.

    Raises:
        MetricError: If it computes a key it does not publish, or misses one it does.
    """
    if not isinstance(figures, Mapping):
        raise MetricError(
            f"metric {name!r} ({METRICS.owner(name)}): compute() must return a mapping of its "
            f"keys to figures, got {type(figures).__name__}"
        )
    published = [key.name for key in published_keys(name)]
    unpublished = sorted(set(figures) - set(published))
    missing = [key for key in published if key not in figures]
    if unpublished or missing:
        parts = [f"unpublished keys {unpublished}"] if unpublished else []
        parts += [f"no value for {missing}"] if missing else []
        raise MetricError(
            f"metric {name!r} ({METRICS.owner(name)}) computed {'; '.join(parts)} "
            f"(it publishes {published})"
        )
    return {key: figures[key] for key in published}
