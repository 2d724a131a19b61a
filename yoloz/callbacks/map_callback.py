"""Size-binned mAP during validation and testing, with a printed table and test plots.

Beside its own size-binned mAP the callback runs the registered metrics a config names
(``metrics: [boxes_per_image]``, `yoloz.metrics.base`) on the same predictions; their figures
join its results, the printed table and ``metrics.csv`` under the keys they publish.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from torch import Tensor

from yoloz.checkpoint import to_plain
from yoloz.classes import resolve_class_subset
from yoloz.metrics import DetectionConfusionMatrix, SizeBinnedMAP
from yoloz.metrics.base import (
    MetricError,
    build_metric,
    checked_figures,
    metric_names,
    metric_stages,
    published_keys,
)
from yoloz.metrics.keys import (
    AP50_PER_CLASS,
    AP_PER_CLASS,
    AREA_EDGES,
    FRAMES,
    INPUT_FRAME,
    MAP,
    MAP50,
    METRIC_KEYS,
    ORIGINAL_FRAME,
    PRECISION,
    RECALL,
    SUBSET_SUFFIX,
    MetricKey,
    result_key,
)
from yoloz.metrics.size_binned_map import COCO_MAX_DETECTIONS
from yoloz.ops import boxes_to_input
from yoloz.registry import CALLBACKS
from yoloz.settings import DETECT, NMSSettings


@CALLBACKS.register("size_binned_map")
class SizeBinnedMAPCallback(L.Callback):
    """Feeds the module's val/test predictions to :class:`~yoloz.metrics.SizeBinnedMAP`.

    Contract with the LightningModule: ``validation_step`` and ``test_step`` return

    .. code-block:: python

        {
            "preds": [  # one dict per image of the batch
                {"boxes": Tensor[n, 4] xyxy original-image px,
                 "scores": Tensor[n], "labels": Tensor[n] int64},
            ],
            "target": [
                {"boxes": Tensor[m, 4] xyxy original-image px, "labels": Tensor[m] int64},
            ],
        }

    (``yoloz.ops.detections_to_original`` and ``yoloz.ops.targets_from_meta`` build these from
    NMS output and the batch's ``meta``). With ``frame="input"`` the callback maps both to
    network-input pixels with each image's ``meta["ratio"]`` and ``meta["pad"]`` before
    binning by area. With ``both_frames`` (default) the test results also hold every size-bin
    key binned in the other frame, with its name as a suffix: ``map50_small_input``,
    ``map_medium_subset_input``, ... for the default original frame (IoU does not depend on
    the frame, so only the binning differs; the study defines "small" in the input image,
    COCO in the original).

    At the end of each validation/test epoch every scalar of the metric is logged as
    ``val/<key>`` / ``test/<key>`` (``val/map50``, ``val/map50_small``, ... and the ``_subset``
    keys), plus ``<stage>/ap50_<class name>`` per class. After testing a table is printed
    and, with ``plot_dir``, the PR curves, the mAP@0.5-by-size chart and the confusion matrix
    are written there. :attr:`results` keeps the last computed dict per stage, and
    :meth:`plain_results` gives it JSON-ready.

    ``metrics`` names registered metrics (`yoloz.registry.METRICS`) run beside the size-binned
    mAP in the stages each takes (validation and test unless it says otherwise), on the
    predictions of the ``frame``: their figures join :attr:`results` under the keys they
    publish (:attr:`metric_keys`), so they are logged, kept in ``results.json``, and their
    scalars printed in the table's ``all`` row (keys with a ``header``).

    Args:
        class_subset: class names or indices averaged again into the ``*_subset`` keys, or
            ``"auto"``: the study's yellow and blue when the module's classes have both
            (`yoloz.classes.default_class_subset`, resolved when a stage starts).
        max_detections: last entry of COCO's maxDets.
        area_edges: size-bin edges in squared pixels (default `yoloz.metrics.keys.AREA_EDGES`).
        bin_names: names of the bins (default small/medium/large).
        frame: "original" (default, COCO convention) or "input" pixels for the size bins
            (`yoloz.metrics.keys.FRAMES`).
        both_frames: also bin the test results in the other frame (keys ``*_<frame>``).
        plot_dir: folder for the test plots; None writes none.
        confusion: the confusion matrix's score and match thresholds (``conf_thres``,
            ``iou_thres``; default detection's, `yoloz.settings.DETECT`), as settings or
            as a mapping of those keys (a config node) replacing `~yoloz.settings.DETECT`'s.
        print_table: print the results table after testing.
        log_per_class: also log AP@0.5 of each class.
        metrics: names of registered metrics to run beside the size-binned mAP (default none).

    Raises:
        RegistryError: For an unknown metric name (with the close matches).
        MetricError: For a metric listed twice or publishing another one's key.
    """

    def __init__(
        self,
        class_subset: str | Sequence[str | int] | None = None,
        max_detections: int = COCO_MAX_DETECTIONS,
        area_edges: Sequence[float] = AREA_EDGES,
        bin_names: Sequence[str] | None = None,
        frame: str = ORIGINAL_FRAME,
        both_frames: bool = True,
        plot_dir: str | Path | None = None,
        confusion: NMSSettings | Mapping[str, Any] = DETECT,
        print_table: bool = True,
        log_per_class: bool = True,
        metrics: Sequence[str] | None = None,
    ) -> None:
        super().__init__()
        if frame not in FRAMES:
            raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
        #: A ``class_subset`` to resolve against the module's classes (``"auto"``), or None.
        self.subset_request = class_subset if isinstance(class_subset, str) else None
        self.class_subset = list(class_subset) if class_subset and not self.subset_request else None
        self.max_detections = int(max_detections)
        self.area_edges = tuple(float(e) for e in area_edges)
        self.bin_names = tuple(bin_names) if bin_names else None
        self.frame = frame
        self.other_frame = next(f for f in FRAMES if f != frame) if both_frames else None
        self.plot_dir = Path(plot_dir) if plot_dir is not None else None
        self.confusion_settings = (
            confusion
            if isinstance(confusion, NMSSettings)
            else NMSSettings.from_mapping(to_plain(confusion), DETECT, "confusion")
        )
        self.print_table = print_table
        self.log_per_class = log_per_class
        self.metric_names = metric_names(metrics)
        self.results: dict[str, dict[str, Tensor]] = {}
        self.details: dict[str, dict[str, Any]] = {}
        self.confusion: dict[str, Tensor] = {}
        self.plot_paths: dict[str, Path] = {}
        self._metrics: dict[str, SizeBinnedMAP] = {}
        self._confusions: dict[str, DetectionConfusionMatrix] = {}
        self._extra: dict[str, dict[str, Any]] = {}

    @property
    def metric_keys(self) -> tuple[MetricKey, ...]:
        """The keys the configured metrics publish, in the order of ``metrics``."""
        return tuple(key for name in self.metric_names for key in published_keys(name))

    def published_keys(self) -> dict[str, dict[str, Any]]:
        """`metric_keys` as ``results.json`` keeps them: ``{name: {meaning, header, digits}}``."""
        return {key.name: key.plain() for key in self.metric_keys}

    @property
    def last_results(self) -> dict[str, Tensor]:
        """The test results if testing ran, else the last validation results (or empty)."""
        return self.results.get("test", self.results.get("val", {}))

    # ------------------------------------------------------------------ metric life cycle

    def _other_frame_key(self, stage: str) -> str | None:
        """Key of the stage's second metric (binned in the other frame), if it has one."""
        return f"{stage}_{self.other_frame}" if stage == "test" and self.other_frame else None

    def _start(self, stage: str, pl_module: L.LightningModule) -> None:
        num_classes, class_names = _classes_of(pl_module)
        metric = self._metrics.get(stage)
        subset = self.class_subset
        if self.subset_request is not None:
            names = class_names or [str(k) for k in range(num_classes)]
            self.class_subset = resolve_class_subset(self.subset_request, names)
        if metric is None or metric.num_classes != num_classes or self.class_subset != subset:
            self._metrics[stage] = self._new_metric(num_classes, class_names)
            self._confusions[stage] = DetectionConfusionMatrix(num_classes, self.confusion_settings)
            other = self._other_frame_key(stage)
            if other is not None:
                self._metrics[other] = self._new_metric(num_classes, class_names)
            self._extra[stage] = self._new_extra_metrics(stage, num_classes, class_names)
        # On the module's device so that DDP gathers work with any backend (NCCL included).
        other = self._other_frame_key(stage)
        running = [self._metrics[stage], self._confusions[stage]]
        for m in running + ([self._metrics[other]] if other else []):
            m.reset()
            m.to(pl_module.device)
        for m in self._extra[stage].values():
            m.reset()
            if callable(getattr(m, "to", None)):
                m.to(pl_module.device)

    def _new_extra_metrics(
        self, stage: str, num_classes: int, class_names: list[str] | None
    ) -> dict[str, Any]:
        """The configured metrics that run in ``stage``, by name."""
        names = class_names or [str(k) for k in range(num_classes)]
        return {
            name: build_metric(name, num_classes, names)
            for name in self.metric_names
            if stage in metric_stages(name)
        }

    def _new_metric(self, num_classes: int, class_names: list[str] | None) -> SizeBinnedMAP:
        return SizeBinnedMAP(
            num_classes,
            class_names=class_names,
            class_subset=self.class_subset,
            max_detections=self.max_detections,
            area_edges=self.area_edges,
            bin_names=self.bin_names,
        )

    def _update(self, stage: str, outputs: Any, batch: Any) -> None:
        preds, target = _check_outputs(outputs, stage)
        framed = {ORIGINAL_FRAME: (preds, target)}
        if self.frame == INPUT_FRAME or self._other_frame_key(stage):
            metas = batch["meta"]
            framed[INPUT_FRAME] = (
                [_to_input_frame(p, m) for p, m in zip(preds, metas, strict=True)],
                [_to_input_frame(t, m) for t, m in zip(target, metas, strict=True)],
            )
        preds, target = framed[self.frame]
        self._metrics[stage].update(preds, target)
        other = self._other_frame_key(stage)
        if other is not None:
            self._metrics[other].update(*framed[self.other_frame])
        if stage == "test":
            self._confusions[stage].update(preds, target)
        for extra in self._extra[stage].values():
            extra.update(preds, target)

    def _finish(self, stage: str, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        metric = self._metrics[stage]
        results = {k: v.detach().cpu() for k, v in metric.compute().items()}
        other = self._other_frame_key(stage)
        if other is not None:
            bins = set(metric.bin_names)
            for key, value in self._metrics[other].compute().items():
                if bins & set(key.split("_")):
                    results[result_key(key, frame=self.other_frame)] = value.detach().cpu()
        results.update(self._extra_figures(stage, results))
        self.results[stage] = results
        keys = tuple(k for name in self._extra[stage] for k in published_keys(name))
        self.details[stage] = {**metric.details, METRIC_KEYS: keys}
        scalars = {f"{stage}/{k}": float(v) for k, v in results.items() if v.numel() == 1}
        scalars = {k: v for k, v in scalars.items() if not k.startswith(f"{stage}/ap")}
        if self.log_per_class:
            ap50 = results[AP50_PER_CLASS].reshape(-1).tolist()
            for name, value in zip(metric.class_names, ap50, strict=True):
                scalars[f"{stage}/ap50_{name}"] = float(value)
        # Values are already gathered across processes by the metric.
        pl_module.log_dict(scalars, sync_dist=False, add_dataloader_idx=False)
        if stage == "test":
            self.confusion[stage] = self._confusions[stage].compute().cpu()

    def _extra_figures(self, stage: str, results: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """What the stage's configured metrics compute, as CPU tensors by key.

        Raises:
            MetricError: If a metric computes other keys than it publishes, or one of the
                size-binned mAP's own keys.
        """
        figures: dict[str, Tensor] = {}
        for name, extra in self._extra[stage].items():
            for key, value in checked_figures(name, extra.compute()).items():
                if key in results:
                    raise MetricError(
                        f"metric {name!r} publishes {key!r}, a key of the size-binned mAP"
                    )
                figures[key] = _as_tensor(value)
        return figures

    # --------------------------------------------------------------------------- hooks

    def on_validation_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Resets the validation metric."""
        self._start("val", pl_module)

    def on_validation_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Adds one batch of validation predictions."""
        self._update("val", outputs, batch)

    def on_validation_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Computes and logs ``val/*``."""
        self._finish("val", trainer, pl_module)

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Resets the test metric and confusion matrix."""
        self._start("test", pl_module)

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Adds one batch of test predictions."""
        self._update("test", outputs, batch)

    def on_test_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Computes and logs ``test/*``, prints the table and writes the plots."""
        self._finish("test", trainer, pl_module)
        if not trainer.is_global_zero:
            return
        if self.print_table:
            print(format_results_table(self.results["test"], self.details["test"]))
        if self.plot_dir is not None:
            from yoloz.callbacks.plots import save_test_plots

            self.plot_paths = save_test_plots(
                self.results["test"], self.details["test"], self.confusion["test"], self.plot_dir
            )

    def plain_results(self, stage: str = "test") -> dict[str, Any]:
        """The stage's results as JSON-ready numbers and lists, per-class values also by name.

        Tensors convert through `yoloz.checkpoint.to_plain`.
        """
        results = self.results.get(stage, {})
        out: dict[str, Any] = to_plain(results)
        details = self.details.get(stage, {})
        names = details.get("class_names", [])
        if AP50_PER_CLASS in results and names:
            ap50 = results[AP50_PER_CLASS].reshape(-1).tolist()
            ap = results[AP_PER_CLASS].reshape(-1).tolist()
            out["per_class"] = {
                n: {"ap50": a50, "ap": a, "num_gt": int(g)}
                for n, a50, a, g in zip(names, ap50, ap, details["num_gt_per_class"], strict=True)
            }
        if stage in self.confusion:
            out["confusion_matrix"] = to_plain(self.confusion[stage])
        return out


def _as_tensor(value: Any) -> Tensor:
    """A metric's figure as a CPU tensor (Python numbers in float64, so they print exactly)."""
    if isinstance(value, Tensor):
        return value.detach().cpu()
    return torch.as_tensor(value, dtype=torch.float64)


def _classes_of(pl_module: L.LightningModule) -> tuple[int, list[str] | None]:
    """Number of classes and names from the module's hyperparameters or attributes."""
    hp = getattr(pl_module, "hparams", {}) or {}
    num_classes = hp.get("num_classes", getattr(pl_module, "num_classes", None))
    if num_classes is None:
        raise AttributeError(
            f"{type(pl_module).__name__} has no num_classes (hparams or attribute); "
            "SizeBinnedMAPCallback needs it"
        )
    names = hp.get("class_names", getattr(pl_module, "class_names", None))
    return int(num_classes), list(names) if names is not None else None


def _check_outputs(outputs: Any, stage: str) -> tuple[list, list]:
    """The ``preds`` and ``target`` lists of a step's output, or a clear error."""
    if not isinstance(outputs, Mapping) or "preds" not in outputs or "target" not in outputs:
        step = "validation_step" if stage == "val" else "test_step"
        got = sorted(outputs) if isinstance(outputs, Mapping) else type(outputs).__name__
        raise TypeError(
            f"SizeBinnedMAPCallback needs {step} to return a dict with 'preds' and 'target' "
            f"(lists of per-image dicts of boxes/scores/labels), got {got}"
        )
    return list(outputs["preds"]), list(outputs["target"])


def _to_input_frame(item: Mapping[str, Tensor], meta: Mapping[str, Any]) -> dict[str, Tensor]:
    """A prediction or target dict with its boxes mapped to network-input pixels."""
    out = dict(item)
    out["boxes"] = boxes_to_input(
        torch.as_tensor(item["boxes"]).reshape(-1, 4), meta["ratio"], meta["pad"]
    )
    return out


def results_rows(results: Mapping[str, Any], details: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The rows of the test table: ``all``, ``subset`` (if the metric has one), one per class.

    The printed table (`format_results_table`) and ``metrics.csv``
    (`yoloz.tasks.test.metrics_rows`) format these rows.

    Args:
        results: :meth:`SizeBinnedMAP.compute` output.
        details: :attr:`SizeBinnedMAP.details` after that compute.

    Returns:
        Rows with the keys ``class``, ``labels`` (ground-truth boxes), ``precision`` and
        ``recall`` (at the best-F1 confidence), ``map50``, ``map50_<bin>`` per size bin and
        ``map`` (IoU .50:.95), in that order, then the scalar keys of the configured metrics
        (``details["metric_keys"]``, `MetricKey` entries with a ``header``): their value in
        the ``all`` row, None in the others. Values are floats as computed (COCO's -1: no
        ground truth); a class's precision and recall are at the all-class best-F1
        confidence, as YOLOv5's (None in details computed without them).
    """
    bins = list(details["bin_names"])
    names = list(details["class_names"])
    counts = [int(c) for c in torch.as_tensor(details["num_gt_per_class"]).tolist()]

    columns = (PRECISION, RECALL, MAP50, *[result_key(MAP50, b) for b in bins], MAP)

    def summary(label: str, suffix: str, labels: int) -> dict[str, Any]:
        row: dict[str, Any] = {"class": label, "labels": labels}
        for key in columns:
            row[key] = float(results[f"{key}{suffix}"])
        return row

    rows = [summary("all", "", sum(counts))]
    subset = list(details.get("subset_indices", []))
    if subset:
        rows.append(summary("subset", SUBSET_SUFFIX, sum(counts[i] for i in subset)))
    ap50 = torch.as_tensor(results[AP50_PER_CLASS]).reshape(-1).tolist()
    ap = torch.as_tensor(results[AP_PER_CLASS]).reshape(-1).tolist()
    per_bin = torch.as_tensor(details["ap50_per_class_bin"]).tolist()
    missing = [None] * len(names)
    class_p = _listed(details.get("precision_per_class"), missing)
    class_r = _listed(details.get("recall_per_class"), missing)
    for k, name in enumerate(names):
        row = {"class": name, "labels": counts[k], PRECISION: class_p[k], RECALL: class_r[k]}
        row[MAP50] = ap50[k]
        for b, bin_name in enumerate(bins):
            row[result_key(MAP50, bin_name)] = per_bin[k][b]
        row[MAP] = ap[k]
        rows.append(row)
    return _with_metric_columns(rows, results, tabled_keys(results, details))


def tabled_keys(results: Mapping[str, Any], details: Mapping[str, Any]) -> tuple[MetricKey, ...]:
    """The configured metrics' keys the table prints: those with a header and a scalar value."""
    keys = details.get(METRIC_KEYS, ())
    return tuple(
        key
        for key in keys
        if key.header is not None
        and key.name in results
        and torch.as_tensor(results[key.name]).numel() == 1
    )


def _with_metric_columns(
    rows: list[dict[str, Any]], results: Mapping[str, Any], keys: Sequence[MetricKey]
) -> list[dict[str, Any]]:
    """The rows with one column per key: the figure in the ``all`` row, None in the others."""
    for index, row in enumerate(rows):
        for key in keys:
            row[key.name] = float(torch.as_tensor(results[key.name])) if index == 0 else None
    return rows


def _listed(values: Any, default: list[Any]) -> list[Any]:
    """A tensor or sequence as a list of floats, ``default`` when absent."""
    return default if values is None else [float(v) for v in torch.as_tensor(values).tolist()]


def _fmt(value: float | None) -> str:
    """Three decimals, "-" for COCO's -1 (no ground truth), blank for a value not computed."""
    if value is None:
        return ""
    return "-" if value < 0 else f"{value:.3f}"


def format_results_table(results: Mapping[str, Tensor], details: Mapping[str, Any]) -> str:
    """The test table: mAP@0.5 overall and by size, mAP@.5:.95, per class and for the subset.

    Short headers keep it within 80 columns for the cone classes: the size columns are named by
    their bin (``small``, ``medium``, ``large``: mAP@0.5 of each size bin, as the title says).

    Args:
        results: :meth:`SizeBinnedMAP.compute` output.
        details: :attr:`SizeBinnedMAP.details` after that compute.

    Returns:
        The rows of `results_rows` as a multi-line string; "-" marks values without ground
        truth. A configured metric's key with a ``header`` is a column after ``mAP50-95``,
        its value in the ``all`` row printed with the key's ``digits``.
    """
    bins = list(details["bin_names"])
    names = list(details["class_names"])
    extra = {key.name: key for key in tabled_keys(results, details)}
    header = ["class", "labels", "P", "R", "mAP50", *bins, "mAP50-95"]
    header += [str(key.header) for key in extra.values()]
    subset = list(details.get("subset_indices", []))
    subset_label = "subset: " + "+".join(names[i] for i in subset)
    table = [header]
    for index, row in enumerate(results_rows(results, details)):
        # The subset's row (second, when there is one) is labelled with its classes.
        label = subset_label if index == 1 and subset else str(row["class"])
        cells = [
            extra[key].format(value) if key in extra else _fmt(value)
            for key, value in row.items()
            if key not in ("class", "labels")
        ]
        table.append([label, str(row["labels"]), *cells])
    widths = [max(len(r[c]) for r in table) for c in range(len(header))]
    lines = [
        "  ".join(
            cell.ljust(w) if c == 0 else cell.rjust(w)
            for c, (cell, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in table
    ]
    title = (
        f"Test results ({details['num_images']} images; P, R at best F1; "
        f"{'/'.join(bins)}: mAP50 by size)"
    )
    return "\n".join([title, *lines])
