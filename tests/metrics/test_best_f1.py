"""Precision/recall at best F1: the per-(image, class) cap, COCO's greedy matcher, the pick."""

from __future__ import annotations

import numpy as np
import pytest

from yoloz.metrics import precision_recall_at_best_f1 as exported
from yoloz.metrics.best_f1 import (
    _chunks,
    per_class_at_best_f1,
    precision_recall_at_best_f1,
    top_per_image_and_class,
    true_positives_at_50,
)


def test_exported_from_the_package():
    assert exported is precision_recall_at_best_f1


# ------------------------------------------------------------------------------------ cap


def test_top_per_image_and_class_keeps_the_best_with_stable_ties():
    image = np.array([0, 0, 0, 0, 1, 1])
    labels = np.array([0, 0, 0, 1, 0, 0])
    scores = np.array([0.5, 0.9, 0.5, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(
        top_per_image_and_class(image, labels, scores, 2), [True, True, False, True, True, True]
    )
    np.testing.assert_array_equal(
        top_per_image_and_class(image, labels, scores, 1), [False, True, False, True, False, True]
    )
    assert top_per_image_and_class(image[:0], labels[:0], scores[:0], 5).shape == (0,)


# -------------------------------------------------------------------------------- matcher


def reference_true_positives(ious, image, labels, scores, max_det):
    """COCOeval's matching at IoU 0.5 as a plain loop over (image, class) pairs."""
    tp = np.zeros(scores.size, dtype=bool)
    for img, cls in sorted(set(zip(image.tolist(), labels.tolist(), strict=True))):
        mine = np.flatnonzero((image == img) & (labels == cls))
        mine = mine[np.argsort(-scores[mine], kind="stable")][:max_det]
        iou = ious.get((img + 1, cls + 1))
        if iou is None or not len(iou):
            continue
        iou = np.asarray(iou)
        taken = set()
        for rank, det in enumerate(mine):
            best, best_iou = -1, 0.5 - 1e-10  # a match needs IoU >= 0.5
            for g in range(iou.shape[1]):
                if g not in taken and iou[rank, g] >= best_iou:
                    best, best_iou = g, iou[rank, g]  # ">=": the last box on ties
            if best >= 0:
                taken.add(best)
                tp[det] = True
    return tp


def test_matcher_takes_the_best_free_box_the_last_on_ties():
    # one image, one class, three detections in score order against two boxes
    scores = np.array([0.9, 0.8, 0.7])
    image = np.zeros(3, dtype=int)
    labels = np.zeros(3, dtype=int)
    ious = {(1, 1): np.array([[0.6, 0.6], [0.7, 0.2], [0.5, 0.0]])}
    # det 0 takes box 1 (tie: the last); det 1 takes box 0; det 2 finds both taken
    np.testing.assert_array_equal(
        true_positives_at_50(ious, image, labels, scores, 100), [True, True, False]
    )
    # IoU exactly 0.5 counts; below does not
    ious = {(1, 1): np.array([[0.5], [0.49]])}
    np.testing.assert_array_equal(
        true_positives_at_50(ious, image[:2], labels[:2], scores[:2], 100), [True, False]
    )
    # only the best max_det detections are matched
    ious = {(1, 1): np.array([[0.9, 0.0], [0.0, 0.9]])}
    np.testing.assert_array_equal(
        true_positives_at_50(ious, image[:2], labels[:2], scores[:2], 1), [True, False]
    )
    # a pair without ground truth (no IoU matrix, or an empty one) has no true positive
    assert not true_positives_at_50({}, image, labels, scores, 100).any()
    assert not true_positives_at_50({(1, 1): []}, image, labels, scores, 100).any()
    assert true_positives_at_50({}, image[:0], labels[:0], scores[:0], 100).shape == (0,)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matcher_equals_the_reference_loop(seed):
    rng = np.random.default_rng(seed)
    n = 300
    image = rng.integers(0, 12, n)
    labels = rng.integers(0, 3, n)
    scores = rng.choice(np.linspace(0.05, 1.0, 40), n)  # repeated scores: stable ties
    ious = {}
    for img, cls in set(zip(image.tolist(), labels.tolist(), strict=True)):
        count = int(((image == img) & (labels == cls)).sum())
        num_gt = int(rng.integers(0, 5))
        if num_gt:
            iou = rng.choice([0.0, 0.3, 0.5, 0.6, 0.8], (min(count, 7), num_gt))
            ious[(img + 1, cls + 1)] = iou
    got = true_positives_at_50(ious, image, labels, scores, 7)
    np.testing.assert_array_equal(got, reference_true_positives(ious, image, labels, scores, 7))
    assert got.any() and not got.all()


def test_chunks_stay_within_the_budget_and_keep_every_pair():
    rng = np.random.default_rng(0)
    pairs = [(np.zeros((int(d), int(g))), np.arange(d)) for d, g in rng.integers(1, 9, (50, 2))]
    chunks = list(_chunks(pairs, budget=100))
    assert sum(len(c) for c in chunks) == len(pairs)
    assert [p for c in chunks for p in c] == pairs
    for chunk in chunks:
        d = max(iou.shape[0] for iou, _ in chunk)
        g = max(iou.shape[1] for iou, _ in chunk)
        assert len(chunk) == 1 or len(chunk) * d * g <= 100


# ----------------------------------------------------------------------------- best F1


def test_best_f1_on_a_hand_computed_case():
    # class 0: 2 boxes; detections 0.9 (hit), 0.8 (miss), 0.7 (hit)
    #   threshold 0.9: p 1, r 1/2, f1 2/3; 0.8: p 1/2, r 1/2, f1 1/2; 0.7: p 2/3, r 1, f1 0.8
    scores = np.array([0.9, 0.8, 0.7])
    tp = np.array([True, False, True])
    labels = np.zeros(3, dtype=int)
    out = precision_recall_at_best_f1(scores, tp, labels, np.array([2, 0]), np.arange(2))
    assert out == pytest.approx({"precision": 2 / 3, "recall": 1.0, "f1": 0.8, "conf_best_f1": 0.7})
    # class 1 has no ground truth: left out of the average whatever it detects
    more = precision_recall_at_best_f1(
        np.r_[scores, 0.95], np.r_[tp, False], np.r_[labels, 1], np.array([2, 0]), np.arange(2)
    )
    assert more == pytest.approx(out)


def test_best_f1_ties_pick_the_lowest_threshold_and_keys_take_the_suffix():
    # 2 boxes; hits at 0.9 and 0.6: F1 2/3 at both 0.9 (p 1, r 1/2) and 0.6 (p 1/2, r 1)
    scores = np.array([0.9, 0.8, 0.7, 0.6])
    tp = np.array([True, False, False, True])
    labels = np.zeros(4, dtype=int)
    out = precision_recall_at_best_f1(scores, tp, labels, np.array([2]), np.arange(1), "_subset")
    expected = {"precision": 0.5, "recall": 1.0, "f1": 2 / 3, "conf_best_f1": 0.6}
    assert out == pytest.approx({f"{k}_subset": v for k, v in expected.items()})


def test_best_f1_without_ground_truth_or_detections():
    scores, tp, labels = np.array([0.6, 0.4]), np.array([True, True]), np.array([0, 0])
    none = precision_recall_at_best_f1(scores, tp, labels, np.array([0]), np.arange(1))
    assert none == {"precision": -1.0, "recall": -1.0, "f1": -1.0, "conf_best_f1": -1.0}
    empty = precision_recall_at_best_f1(scores[:0], tp[:0], labels[:0], np.array([3]), np.arange(1))
    assert empty == {"precision": 0.0, "recall": 0.0, "f1": 0.0, "conf_best_f1": 0.0}


def test_best_f1_equals_a_brute_force_search():
    rng = np.random.default_rng(3)
    n, k = 200, 3
    scores = rng.random(n).round(2)
    labels = rng.integers(0, k, n)
    tp = rng.random(n) < 0.4
    gt = np.array([40, 25, 30])
    best = None
    for t in np.unique(scores):
        p, r = [], []
        for c in range(k):
            sel = (labels == c) & (scores >= t)
            hits = tp[sel].sum()
            p.append(hits / sel.sum() if sel.sum() else 0.0)
            r.append(hits / gt[c])
        f1 = np.mean([2 * a * b / (a + b) if a + b else 0.0 for a, b in zip(p, r, strict=True)])
        if best is None or f1 > best[2] + 1e-12:
            best = (np.mean(p), np.mean(r), f1, t)
    out = precision_recall_at_best_f1(scores, tp, labels, gt, np.arange(k))
    assert [out["precision"], out["recall"], out["f1"], out["conf_best_f1"]] == pytest.approx(
        list(best)
    )


def test_per_class_rows_are_at_the_all_class_threshold_and_average_to_it():
    rng = np.random.default_rng(5)
    n, k = 150, 4
    scores = rng.random(n).round(2)
    labels = rng.integers(0, k, n)
    tp = rng.random(n) < 0.5
    gt = np.array([30, 0, 20, 25])  # class 1: no ground truth
    precision, recall = per_class_at_best_f1(scores, tp, labels, gt)
    overall = precision_recall_at_best_f1(scores, tp, labels, gt, np.arange(k))
    assert precision[1] == recall[1] == -1.0
    with_gt = [0, 2, 3]
    assert precision[with_gt].mean() == pytest.approx(overall["precision"])
    assert recall[with_gt].mean() == pytest.approx(overall["recall"])
    t = overall["conf_best_f1"]
    for c in with_gt:  # each class's row is counted at that one threshold
        sel = (labels == c) & (scores >= t)
        assert precision[c] == pytest.approx(tp[sel].sum() / sel.sum())
        assert recall[c] == pytest.approx(tp[sel].sum() / gt[c])
    empty = per_class_at_best_f1(scores[:0], tp[:0], labels[:0], gt)
    assert empty[0].tolist() == [0.0, -1.0, 0.0, 0.0]
