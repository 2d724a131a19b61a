"""Precision, recall and F1 at the best-F1 confidence, from COCO's own matches at IoU 0.5.

The second metric of `yoloz.metrics.SizeBinnedMAP`'s results (``precision``, ``recall``,
``f1``, ``conf_best_f1``): detections are capped at the best ``max_det`` per image and class
(`top_per_image_and_class`), matched to ground truth greedily as COCOeval does at IoU 0.5 on
the evaluator's IoU matrices (`true_positives_at_50`), and the single confidence threshold
that maximises the class-averaged F1 is picked (`precision_recall_at_best_f1`). Everything is
numpy on flat per-detection arrays.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

from yoloz.metrics.keys import BEST_F1_KEYS

__all__ = [
    "confidence_curves",
    "precision_recall_at_best_f1",
    "top_per_image_and_class",
    "true_positives_at_50",
]


def top_per_image_and_class(
    image: np.ndarray, labels: np.ndarray, scores: np.ndarray, max_det: int
) -> np.ndarray:
    """Mask of the ``max_det`` highest-scoring detections of each (image, class).

    Args:
        image: ``[n]`` image index of each detection.
        labels: ``[n]`` class of each detection.
        scores: ``[n]`` confidence of each detection.
        max_det: Detections kept per (image, class), COCO's last ``maxDets``.

    Returns:
        ``[n]`` bool mask; among equal scores the earlier detection is kept (stable order).
    """
    if scores.size == 0:
        return np.zeros(0, dtype=bool)
    order = np.lexsort((-scores, labels, image))
    group = image[order] * (labels.max() + 1) + labels[order]
    starts = np.r_[0, np.flatnonzero(np.diff(group)) + 1]
    rank = np.arange(len(order)) - np.repeat(starts, np.diff(np.r_[starts, len(order)]))
    keep = np.zeros(len(order), dtype=bool)
    keep[order] = rank < max_det
    return keep


def true_positives_at_50(
    ious: Mapping[tuple[int, int], Any],
    image: np.ndarray,
    labels: np.ndarray,
    scores: np.ndarray,
    max_det: int,
) -> np.ndarray:
    """Flags ``[n]``: detections COCO matches to ground truth at IoU 0.5 (area "all").

    COCO's greedy rule per (image, class): detections in decreasing score order (stable),
    at most ``max_det``, each takes the unmatched ground truth box of highest IoU if that IoU
    is >= 0.5 (the last such box on ties). Run for all (image, class) pairs at once, one
    detection rank per step, on the evaluator's own IoU matrices.

    Args:
        ious: ``{(image_id, category_id): [D, G]}`` (both 1-based, as COCOeval's ``ious``):
            IoU of the pair's detections in decreasing score order (rows) with its ground
            truth boxes (columns); missing or empty where either side is empty.
        image: ``[n]`` 0-based image index of each detection.
        labels: ``[n]`` 0-based class of each detection.
        scores: ``[n]`` confidence of each detection.
        max_det: Detections matched per (image, class).

    Returns:
        ``[n]`` bool: True for detections matched to a ground truth box.
    """
    tp = np.zeros(scores.size, dtype=bool)
    if scores.size == 0:
        return tp
    order = np.lexsort((-scores, labels, image))  # pycocotools' stable per-pair score order
    group = image[order] * (int(labels.max()) + 1) + labels[order]
    starts = np.r_[0, np.flatnonzero(np.diff(group)) + 1]
    pairs = []
    for start in starts.tolist():
        det = int(order[start])
        iou = ious.get((int(image[det]) + 1, int(labels[det]) + 1))
        if iou is not None and len(iou):
            iou = np.asarray(iou, dtype=np.float64)[:max_det]
            pairs.append((iou, order[start : start + len(iou)]))
    pairs.sort(key=lambda item: item[0].shape[1])  # chunks of similar width pad little
    for chunk in _chunks(pairs, budget=4_000_000):
        _greedy_match(chunk, tp)
    return tp


def _chunks(
    pairs: list[tuple[np.ndarray, np.ndarray]], budget: int
) -> Iterator[list[tuple[np.ndarray, np.ndarray]]]:
    """Consecutive runs of pairs whose padded ``[P, D, G]`` stays within ``budget`` entries."""
    chunk: list[tuple[np.ndarray, np.ndarray]] = []
    d_max = g_max = 0
    for pair in pairs:
        d, g = pair[0].shape
        grown = (len(chunk) + 1) * max(d_max, d) * max(g_max, g)
        if chunk and grown > budget:
            yield chunk
            chunk, d_max, g_max = [], 0, 0
        chunk.append(pair)
        d_max, g_max = max(d_max, d), max(g_max, g)
    if chunk:
        yield chunk


def _greedy_match(pairs: list[tuple[np.ndarray, np.ndarray]], tp: np.ndarray) -> None:
    """Matches a chunk of (IoU ``[D, G]``, detection indices ``[D]``) pairs, flagging ``tp``."""
    d_max = max(iou.shape[0] for iou, _ in pairs)
    g_max = max(iou.shape[1] for iou, _ in pairs)
    padded = np.full((len(pairs), d_max, g_max), -1.0)
    index = np.full((len(pairs), d_max), -1, dtype=np.int64)
    for p, (iou, dets) in enumerate(pairs):
        padded[p, : iou.shape[0], : iou.shape[1]] = iou
        index[p, : len(dets)] = dets
    taken = np.zeros((len(pairs), g_max), dtype=bool)
    rows = np.arange(len(pairs))
    for rank in range(d_max):
        iou = np.where(taken, -1.0, padded[:, rank])
        last_best = g_max - 1 - np.argmax(iou[:, ::-1], axis=1)
        hit = iou[rows, last_best] >= 0.5
        taken[rows[hit], last_best[hit]] = True
        tp[index[hit, rank]] = True


def precision_recall_at_best_f1(
    scores: np.ndarray,
    tp: np.ndarray,
    labels: np.ndarray,
    gt_per_class: np.ndarray,
    classes: np.ndarray,
    suffix: str = "",
) -> dict[str, float]:
    """Precision, recall and F1 averaged over classes at the confidence maximising mean F1.

    Classes without ground truth are left out; -1 everywhere when no class has any, 0 when
    none of them has a detection. Candidate thresholds are the detection scores; among equal
    mean F1 the lowest threshold wins.

    Args:
        scores: ``[n]`` confidence of each detection.
        tp: ``[n]`` whether each detection is a true positive (`true_positives_at_50`).
        labels: ``[n]`` class of each detection.
        gt_per_class: ``[num_classes]`` ground truth boxes per class.
        classes: Class indices averaged over.
        suffix: Appended to every key (`yoloz.metrics.keys.SUBSET_SUFFIX`).

    Returns:
        ``{"precision", "recall", "f1", "conf_best_f1"}`` (with ``suffix``) as floats.
    """
    classes = classes[gt_per_class[classes] > 0]
    keys = BEST_F1_KEYS
    if classes.size == 0:
        return {f"{k}{suffix}": -1.0 for k in keys}
    in_set = np.isin(labels, classes)
    thresholds = np.unique(scores[in_set])
    if thresholds.size == 0:
        return {f"{k}{suffix}": 0.0 for k in keys}
    p, r, f1 = confidence_curves(scores, tp, labels, gt_per_class, classes, thresholds)
    sum_p, sum_r, sum_f1 = p.sum(0), r.sum(0), f1.sum(0)
    best = int(np.argmax(sum_f1))
    n = classes.size
    values = (sum_p[best] / n, sum_r[best] / n, sum_f1[best] / n, float(thresholds[best]))
    return {f"{k}{suffix}": float(v) for k, v in zip(keys, values, strict=True)}


def per_class_at_best_f1(
    scores: np.ndarray,
    tp: np.ndarray,
    labels: np.ndarray,
    gt_per_class: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Each class's precision and recall at the confidence maximising the all-class mean F1.

    The threshold is `precision_recall_at_best_f1`'s over all classes (as YOLOv5's per-class
    rows), so the mean of the classes with ground truth is that function's precision and recall.

    Args:
        scores: ``[n]`` confidence of each detection.
        tp: ``[n]`` whether each detection is a true positive (`true_positives_at_50`).
        labels: ``[n]`` class of each detection.
        gt_per_class: ``[num_classes]`` ground truth boxes per class.

    Returns:
        Precision and recall, each ``[num_classes]``; -1 for a class without ground truth.
    """
    num_classes = len(gt_per_class)
    precision, recall = np.full(num_classes, -1.0), np.full(num_classes, -1.0)
    classes = np.flatnonzero(gt_per_class > 0)
    if classes.size == 0:
        return precision, recall
    thresholds = np.unique(scores[np.isin(labels, classes)])
    if thresholds.size == 0:
        precision[classes], recall[classes] = 0.0, 0.0
        return precision, recall
    p, r, f1 = confidence_curves(scores, tp, labels, gt_per_class, classes, thresholds)
    best = int(np.argmax(f1.sum(0)))
    precision[classes], recall[classes] = p[:, best], r[:, best]
    return precision, recall


def confidence_curves(
    scores: np.ndarray,
    tp: np.ndarray,
    labels: np.ndarray,
    gt_per_class: np.ndarray,
    classes: np.ndarray,
    thresholds: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Precision, recall and F1 of each class when detections below each threshold are dropped.

    A detection counts at a threshold when its score is >= the threshold; precision is 0
    where no detection counts, recall is 0 for a class without ground truth.

    Args:
        scores: ``[n]`` confidence of each detection.
        tp: ``[n]`` whether each detection is a true positive (`true_positives_at_50`).
        labels: ``[n]`` class of each detection.
        gt_per_class: ``[num_classes]`` ground truth boxes per class.
        classes: ``[K]`` class indices, one row each.
        thresholds: ``[T]`` confidence thresholds.

    Returns:
        Precision, recall and F1, each ``[K, T]``.
    """
    shape = (len(classes), thresholds.size)
    precision, recall, f1 = np.zeros(shape), np.zeros(shape), np.zeros(shape)
    for row, k in enumerate(np.asarray(classes).tolist()):
        mine = labels == k
        order = np.argsort(-scores[mine], kind="stable")
        s_desc = scores[mine][order]
        cum_tp = np.r_[0, np.cumsum(tp[mine][order])]
        count = np.searchsorted(-s_desc, -thresholds, side="right")  # detections >= threshold
        hits = cum_tp[count]
        p = np.divide(hits, count, out=np.zeros(thresholds.size), where=count > 0)
        r = hits / gt_per_class[k] if gt_per_class[k] > 0 else np.zeros(thresholds.size)
        precision[row], recall[row] = p, r
        f1[row] = np.divide(2 * p * r, p + r, out=np.zeros(thresholds.size), where=(p + r) > 0)
    return precision, recall, f1
