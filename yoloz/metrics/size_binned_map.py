"""COCO-exact mean average precision, binned by object size, as a torchmetrics Metric."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from faster_coco_eval import COCO, COCOeval_faster
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities.data import dim_zero_cat

from yoloz.metrics.best_f1 import (
    confidence_curves,
    per_class_at_best_f1,
    precision_recall_at_best_f1,
    top_per_image_and_class,
    true_positives_at_50,
)
from yoloz.metrics.keys import (
    AP50_PER_CLASS,
    AP_PER_CLASS,
    AREA_EDGES,
    MAP,
    MAP50,
    MAP75,
    MAR,
    SIZE_BINS,
    SUBSET_SUFFIX,
    result_key,
)

# COCO's "all" area range; its upper end also closes the last size bin.
AREA_MAX = 1e5**2
#: The default bins: COCO's edges and names (`yoloz.metrics.keys`).
DEFAULT_AREA_EDGES = AREA_EDGES
DEFAULT_BIN_NAMES = SIZE_BINS
#: COCO's last ``maxDets``: detections per image and class that the evaluation counts.
COCO_MAX_DETECTIONS = 100

# Every state is a list of flat 1-D tensors; boxes are stored as n*4 values.
_STATE_DTYPES = {
    "det_boxes": torch.float64,
    "det_scores": torch.float64,
    "det_labels": torch.int64,
    "det_counts": torch.int64,
    "gt_boxes": torch.float64,
    "gt_labels": torch.int64,
    "gt_counts": torch.int64,
}


def _silent(*_args: Any, **_kwargs: Any) -> None:
    """Swallows the evaluator's progress messages."""


class SizeBinnedMAP(Metric):
    """Mean average precision exactly as pycocotools' COCOeval computes it, by size bin.

    The evaluation runs through faster-coco-eval's ``COCOeval_faster`` (same algorithm as
    pycocotools in C++): IoU thresholds .50:.05:.95, 101-point interpolated precision,
    ``maxDets = [1, 10, max_detections]`` applied per image and class, crowd-free ground truth,
    and the area of a box (ground truth and detection alike) is its ``w * h``. A size bin or a
    class without ground truth yields -1, as in COCO.

    Size bins: by default COCO's convention ``small < 32**2 <= medium < 96**2 <= large``
    (`yoloz.metrics.keys.AREA_EDGES` and ``SIZE_BINS``) with the bounds included on both sides
    of an edge (a box of area exactly 32**2 counts in both bins, as COCO does). Areas are
    measured in the pixels of the boxes passed to :meth:`update`: the original image by default
    (what :class:`yoloz.callbacks.SizeBinnedMAPCallback` passes), or the network input when the
    caller maps boxes there (the callback's ``frame="input"``); IoU is the same in both frames,
    only the binning changes.

    Precision, recall and F1 are taken at the single confidence threshold that maximises the
    F1 averaged over classes with ground truth, from COCO's matches at IoU 0.5 (area "all",
    the ``max_detections`` best per image and class): see `yoloz.metrics.best_f1`. The same
    matches give :attr:`details`' confidence curves: ``confidence_grid [101]`` (0..1) and
    ``precision_conf``, ``recall_conf``, ``f1_conf`` ``[num_classes, 101]``, each class's
    figure when detections below the confidence are dropped (F1_curve.png and the like).

    States are flat lists of tensors with ``dist_reduce_fx="cat"`` plus per-image counts, so
    they gather across DDP processes (in rank order) and :meth:`compute` rebuilds the images.

    Args:
        num_classes: number of classes; labels are 0..num_classes-1.
        class_names: one name per class (default "0", "1", ...).
        class_subset: names or indices of classes averaged again into the ``*_subset`` keys
            (the study averages yellow and blue cones).
        max_detections: last entry of COCO's maxDets (`COCO_MAX_DETECTIONS`).
        area_edges: increasing bin edges in squared pixels.
        bin_names: one name per bin (``len(area_edges) + 1``); defaults to small/medium/large
            for two edges.
        **kwargs: passed to ``torchmetrics.Metric``.

    Example:
        >>> metric = SizeBinnedMAP(num_classes=2)
        >>> metric.update(
        ...     [{"boxes": torch.tensor([[0.0, 0, 10, 10]]), "scores": torch.tensor([0.9]),
        ...       "labels": torch.tensor([1])}],
        ...     [{"boxes": torch.tensor([[0.0, 0, 10, 10]]), "labels": torch.tensor([1])}],
        ... )
        >>> float(metric.compute()["map50_small"])
        1.0
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(
        self,
        num_classes: int,
        class_names: Sequence[str] | None = None,
        class_subset: Sequence[str | int] | None = None,
        max_detections: int = COCO_MAX_DETECTIONS,
        area_edges: Sequence[float] = DEFAULT_AREA_EDGES,
        bin_names: Sequence[str] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        if num_classes < 1:
            raise ValueError(f"num_classes must be >= 1, got {num_classes}")
        self.num_classes = int(num_classes)
        self.class_names = _check_class_names(class_names, self.num_classes)
        self.subset_indices = _resolve_subset(class_subset, self.class_names)
        if max_detections < 1:
            raise ValueError(f"max_detections must be >= 1, got {max_detections}")
        self.max_detections = int(max_detections)
        self.area_edges = tuple(float(e) for e in area_edges)
        self.bin_names = _check_bins(self.area_edges, bin_names)
        self.details: dict[str, Any] = {}
        for name in _STATE_DTYPES:
            self.add_state(name, default=[], dist_reduce_fx="cat")

    @property
    def max_dets(self) -> list[int]:
        """COCO's maxDets, sorted: [1, 10, max_detections] without duplicates."""
        return sorted({1, 10, self.max_detections})

    @property
    def area_ranges(self) -> list[list[float]]:
        """COCO area ranges: "all" first, then one [low, high] per size bin."""
        bounds = [0.0, *self.area_edges, AREA_MAX]
        return [[0.0, AREA_MAX]] + [[bounds[i], bounds[i + 1]] for i in range(len(bounds) - 1)]

    def update(
        self, preds: Sequence[Mapping[str, Tensor]], target: Sequence[Mapping[str, Tensor]]
    ) -> None:
        """Adds a batch of images.

        Args:
            preds: per image ``{"boxes": [n, 4] xyxy px, "scores": [n], "labels": [n] int}``.
            target: per image ``{"boxes": [m, 4] xyxy px, "labels": [m] int}``.
        """
        if len(preds) != len(target):
            raise ValueError(f"got {len(preds)} predictions for {len(target)} targets")
        for pred, gt in zip(preds, target, strict=True):
            boxes = self._boxes(pred, "preds")
            scores = torch.as_tensor(pred["scores"]).detach().reshape(-1)
            labels = self._labels(pred, "preds")
            if not len(boxes) == len(scores) == len(labels):
                raise ValueError(
                    f"preds: boxes, scores and labels differ in length "
                    f"({len(boxes)}, {len(scores)}, {len(labels)})"
                )
            gt_boxes = self._boxes(gt, "target")
            gt_labels = self._labels(gt, "target")
            if len(gt_boxes) != len(gt_labels):
                raise ValueError(f"target: {len(gt_boxes)} boxes but {len(gt_labels)} labels")
            self.det_boxes.append(boxes.reshape(-1))
            self.det_scores.append(scores.to(self.device, torch.float64))
            self.det_labels.append(labels)
            self.det_counts.append(torch.tensor([len(boxes)], device=self.device))
            self.gt_boxes.append(gt_boxes.reshape(-1))
            self.gt_labels.append(gt_labels)
            self.gt_counts.append(torch.tensor([len(gt_boxes)], device=self.device))

    def _boxes(self, item: Mapping[str, Tensor], where: str) -> Tensor:
        """Validated ``[n, 4]`` float64 boxes of one image on the metric's device."""
        if "boxes" not in item:
            raise ValueError(f"{where}: each image's dict needs a 'boxes' entry")
        boxes = torch.as_tensor(item["boxes"]).detach().to(self.device, torch.float64)
        if boxes.numel() == 0:
            return boxes.reshape(0, 4)
        if boxes.ndim != 2 or boxes.shape[1] != 4:
            raise ValueError(f"{where}: boxes must be [n, 4] xyxy, got {tuple(boxes.shape)}")
        return boxes

    def _labels(self, item: Mapping[str, Tensor], where: str) -> Tensor:
        """Validated ``[n]`` int64 labels of one image on the metric's device."""
        if "labels" not in item:
            raise ValueError(f"{where}: each image's dict needs a 'labels' entry")
        labels = torch.as_tensor(item["labels"]).detach().to(self.device).reshape(-1).long()
        if labels.numel() and (labels.min() < 0 or labels.max() >= self.num_classes):
            raise ValueError(
                f"{where}: labels must lie in [0, {self.num_classes}), "
                f"got {labels.min().item()}..{labels.max().item()}"
            )
        return labels

    def _state(self, name: str) -> np.ndarray:
        """One state as a flat numpy array, whether or not it was gathered across processes."""
        value = getattr(self, name)
        if isinstance(value, list) and not value:
            return torch.zeros(0, dtype=_STATE_DTYPES[name]).numpy()
        # A process without data contributes an empty float tensor, so cast back.
        return dim_zero_cat(value).detach().cpu().to(_STATE_DTYPES[name]).numpy()

    def compute(self) -> dict[str, Tensor]:
        """Evaluates everything seen so far.

        Returns:
            A flat dict of float tensors, named as `yoloz.metrics.keys` builds them: ``map``
            (IoU .50:.95), ``map50``, ``map75``, ``map_<bin>`` and ``map50_<bin>`` per size bin,
            ``mar_<k>`` for each maxDets value, ``mar_<bin>``, ``precision``, ``recall``, ``f1``
            and ``conf_best_f1`` at the best-F1 confidence, and ``ap50_per_class`` /
            ``ap_per_class`` tensors ``[num_classes]``.
            With a class subset the same keys again with the suffix ``_subset``
            (per-class tensors then have one entry per subset class; torchmetrics squeezes a
            one-entry tensor to 0-d, so read them with ``.reshape(-1)``). Also fills
            :attr:`details` with curves for plotting.
        """
        det_counts = self._state("det_counts")
        gt_counts = self._state("gt_counts")
        num_images = len(gt_counts)
        det_img = np.repeat(np.arange(num_images), det_counts)
        gt_img = np.repeat(np.arange(num_images), gt_counts)
        det_boxes = self._state("det_boxes").reshape(-1, 4)
        gt_boxes = self._state("gt_boxes").reshape(-1, 4)
        det_scores = self._state("det_scores")
        det_labels = self._state("det_labels")
        gt_labels = self._state("gt_labels")

        coco_gt, coco_dt = self._to_coco(
            num_images, gt_img, gt_boxes, gt_labels, det_img, det_boxes, det_scores, det_labels
        )
        precision, recall, scores, ious = self._coco_arrays(coco_gt, coco_dt)
        kept = top_per_image_and_class(det_img, det_labels, det_scores, self.max_detections)
        tp = true_positives_at_50(ious, det_img, det_labels, det_scores, self.max_detections)
        gt_per_class = np.bincount(gt_labels, minlength=self.num_classes)

        all_classes = np.arange(self.num_classes)
        matched = (det_scores[kept], tp[kept], det_labels[kept], gt_per_class)
        out = self._summaries(precision, recall, all_classes, "")
        out.update(precision_recall_at_best_f1(*matched, all_classes))
        if self.subset_indices:
            subset = np.asarray(self.subset_indices)
            out.update(self._summaries(precision, recall, subset, SUBSET_SUFFIX))
            out.update(precision_recall_at_best_f1(*matched, subset, SUBSET_SUFFIX))
        self.details = self._details(precision, scores, gt_per_class, num_images)
        for key, values in zip(
            ("precision_per_class", "recall_per_class"),
            per_class_at_best_f1(*matched),
            strict=True,
        ):
            self.details[key] = torch.from_numpy(values)
        grid = np.linspace(0.0, 1.0, 101)
        curves = confidence_curves(
            det_scores[kept], tp[kept], det_labels[kept], gt_per_class, all_classes, grid
        )
        self.details["confidence_grid"] = torch.from_numpy(grid)
        for key, curve in zip(("precision_conf", "recall_conf", "f1_conf"), curves, strict=True):
            self.details[key] = torch.from_numpy(curve)
        return {
            k: torch.as_tensor(v, dtype=torch.float32) if not isinstance(v, Tensor) else v
            for k, v in out.items()
        }

    def _to_coco(
        self,
        num_images: int,
        gt_img: np.ndarray,
        gt_boxes: np.ndarray,
        gt_labels: np.ndarray,
        det_img: np.ndarray,
        det_boxes: np.ndarray,
        det_scores: np.ndarray,
        det_labels: np.ndarray,
    ) -> tuple[COCO, COCO]:
        """Builds COCO ground-truth and detection objects (ids 1-based, area = w * h)."""
        images = [{"id": i + 1, "height": 1, "width": 1} for i in range(num_images)]
        categories = [{"id": k + 1, "name": n} for k, n in enumerate(self.class_names)]
        gt_xywh = _xyxy_to_xywh(gt_boxes)
        gt_anns = [
            {
                "id": i + 1,
                "image_id": img,
                "category_id": cat,
                "bbox": box,
                "area": box[2] * box[3],
                "iscrowd": 0,
            }
            for i, (img, cat, box) in enumerate(
                zip((gt_img + 1).tolist(), (gt_labels + 1).tolist(), gt_xywh.tolist(), strict=True)
            )
        ]
        dt_xywh = _xyxy_to_xywh(det_boxes)
        dt_anns = [
            {
                "id": i + 1,
                "image_id": img,
                "category_id": cat,
                "bbox": box,
                "area": box[2] * box[3],
                "score": score,
                "iscrowd": 0,
            }
            for i, (img, cat, box, score) in enumerate(
                zip(
                    (det_img + 1).tolist(),
                    (det_labels + 1).tolist(),
                    dt_xywh.tolist(),
                    det_scores.tolist(),
                    strict=True,
                )
            )
        ]
        coco_gt = COCO(print_function=_silent)
        coco_gt.dataset = {"images": images, "annotations": gt_anns, "categories": categories}
        coco_gt.createIndex()
        coco_dt = COCO(print_function=_silent)
        coco_dt.dataset = {"images": images, "annotations": dt_anns, "categories": categories}
        coco_dt.createIndex()
        return coco_gt, coco_dt

    def _evaluator(self, coco_gt: COCO, coco_dt: COCO) -> COCOeval_faster:
        """A bbox evaluator with this metric's area ranges, maxDets and every class."""
        ev = COCOeval_faster(coco_gt, coco_dt, "bbox", print_function=_silent)
        ev.params.catIds = list(range(1, self.num_classes + 1))
        ev.params.imgIds = sorted(coco_gt.getImgIds())
        ev.params.areaRng = self.area_ranges
        ev.params.areaRngLbl = ["all", *self.bin_names]
        ev.params.maxDets = self.max_dets
        return ev

    def _coco_arrays(
        self, coco_gt: COCO, coco_dt: COCO
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """COCO's accumulated arrays and its IoU matrices.

        Returns:
            precision and scores ``[T, R, K, A, M]``, recall ``[T, K, A, M]`` (all -1 without
            images), and the evaluator's ``ious``: ``{(image_id, category_id): [D, G]}`` for
            the top ``maxDets[-1]`` detections by score (rows) against the ground truth
            (columns), empty where either side is.
        """
        t, r, k, a, m = 10, 101, self.num_classes, len(self.area_ranges), len(self.max_dets)
        if not coco_gt.imgs:
            return (
                -np.ones((t, r, k, a, m)),
                -np.ones((t, k, a, m)),
                -np.ones((t, r, k, a, m)),
                {},
            )
        ev = self._evaluator(coco_gt, coco_dt)
        ev.evaluate()
        ev.accumulate()
        return ev.eval["precision"], ev.eval["recall"], ev.eval["scores"], ev.ious

    def _summaries(
        self, precision: np.ndarray, recall: np.ndarray, classes: np.ndarray, suffix: str
    ) -> dict[str, Any]:
        """COCO's summary numbers over a set of classes, keys ending in ``suffix``."""
        m = self.max_dets.index(self.max_detections)
        t50, t75 = 0, 5  # iouThrs = .50, .55, ..., .95
        p = precision[:, :, classes]
        r = recall[:, classes]
        out: dict[str, Any] = {
            MAP: _mean_valid(p[:, :, :, 0, m]),
            MAP50: _mean_valid(p[t50, :, :, 0, m]),
            MAP75: _mean_valid(p[t75, :, :, 0, m]),
        }
        for b, name in enumerate(self.bin_names, start=1):
            out[result_key(MAP, name)] = _mean_valid(p[:, :, :, b, m])
            out[result_key(MAP50, name)] = _mean_valid(p[t50, :, :, b, m])
        for j, max_det in enumerate(self.max_dets):
            out[result_key(MAR, str(max_det))] = _mean_valid(r[:, :, 0, j])
        for b, name in enumerate(self.bin_names, start=1):
            out[result_key(MAR, name)] = _mean_valid(r[:, :, b, m])
        out[AP50_PER_CLASS] = torch.tensor(
            [_mean_valid(p[t50, :, i, 0, m]) for i in range(len(classes))], dtype=torch.float32
        )
        out[AP_PER_CLASS] = torch.tensor(
            [_mean_valid(p[:, :, i, 0, m]) for i in range(len(classes))], dtype=torch.float32
        )
        return {f"{k}{suffix}": v for k, v in out.items()}

    def _details(
        self, precision: np.ndarray, scores: np.ndarray, gt_per_class: np.ndarray, num_images: int
    ) -> dict[str, Any]:
        """Curves and per-bin tables for plots and printed reports."""
        m = self.max_dets.index(self.max_detections)
        per_bin = np.array(
            [
                [_mean_valid(precision[0, :, k, b, m]) for b in range(1, len(self.area_ranges))]
                for k in range(self.num_classes)
            ]
        ).reshape(self.num_classes, len(self.bin_names))
        return {
            "recall_thresholds": torch.linspace(0, 1, 101),
            "precision50": torch.from_numpy(np.ascontiguousarray(precision[0, :, :, 0, m].T)),
            "scores50": torch.from_numpy(np.ascontiguousarray(scores[0, :, :, 0, m].T)),
            "ap50_per_class_bin": torch.from_numpy(per_bin),
            "bin_names": list(self.bin_names),
            "class_names": list(self.class_names),
            "subset_indices": list(self.subset_indices),
            "num_gt_per_class": torch.from_numpy(gt_per_class.astype(np.int64)),
            "num_images": num_images,
        }


def _xyxy_to_xywh(boxes: np.ndarray) -> np.ndarray:
    """``[n, 4]`` xyxy -> COCO's ``[n, 4]`` (x, y, w, h), float64."""
    out = boxes.astype(np.float64, copy=True)
    out[:, 2:] -= out[:, :2]
    return out


def _mean_valid(values: np.ndarray) -> float:
    """Mean of entries > -1 (COCO's summarize rule); -1 when there are none."""
    valid = values[values > -1]
    return float(valid.mean()) if valid.size else -1.0


def _check_class_names(names: Sequence[str] | None, num_classes: int) -> list[str]:
    """Default or validated class names."""
    if names is None:
        return [str(i) for i in range(num_classes)]
    names = [str(n) for n in names]
    if len(names) != num_classes:
        raise ValueError(f"got {len(names)} class names for {num_classes} classes")
    return names


def _resolve_subset(subset: Sequence[str | int] | None, names: list[str]) -> list[int]:
    """Class indices of a subset given by names or indices."""
    if not subset:
        return []
    out = []
    for item in subset:
        if isinstance(item, str) and item in names:
            out.append(names.index(item))
        elif isinstance(item, int) and 0 <= item < len(names):
            out.append(item)
        else:
            raise ValueError(f"class_subset entry {item!r} is not one of the classes {names}")
    return sorted(set(out))


def _check_bins(edges: tuple[float, ...], names: Sequence[str] | None) -> tuple[str, ...]:
    """Validated bin names for increasing area edges."""
    if not edges or any(b <= a for a, b in zip(edges, edges[1:], strict=False)) or edges[0] <= 0:
        raise ValueError(f"area_edges must be positive and increasing, got {edges}")
    if names is None:
        if len(edges) != 2:
            raise ValueError(f"bin_names are needed for {len(edges) + 1} bins (edges {edges})")
        return DEFAULT_BIN_NAMES
    names = tuple(str(n) for n in names)
    if len(names) != len(edges) + 1 or len(set(names)) != len(names) or "all" in names:
        raise ValueError(f"need {len(edges) + 1} distinct bin names other than 'all', got {names}")
    return names
