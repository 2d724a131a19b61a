"""Times SizeBinnedMAP against pycocotools on the same detections, and NMS per image.

Usage:
    python tools/bench_metrics.py [--images 600] [--dets 300] [--objects 30] [--threads 2]
        [--repeats 3]

Both evaluators get identical boxes (xyxy original pixels, area = w * h, maxDets
[1, 10, 100]); the script prints both times, their ratio, and checks that the summary numbers
agree. The NMS part times ``yoloz.ops.non_max_suppression`` with the evaluation settings on
decoded output of a 640x640 three-level head (25,200 anchors, 4 classes) with 1,000, 5,000 and
all anchors above the confidence threshold.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import time

import numpy as np
import torch

from yoloz.metrics import SizeBinnedMAP
from yoloz.ops import non_max_suppression
from yoloz.settings import EVAL


def synthetic_detections(
    num_images: int, dets_per_image: int, objects_per_image: int, num_classes: int, seed: int
) -> tuple[list[dict], list[dict]]:
    """Random ground truth and detections (60% near an object, the rest anywhere)."""
    rng = np.random.default_rng(seed)
    preds, target = [], []
    for _ in range(num_images):
        wh = np.exp(rng.uniform(np.log(4), np.log(200), (objects_per_image, 2)))
        xy = rng.uniform(0, 1700, (objects_per_image, 2))
        gt = np.concatenate((xy, xy + wh), 1)
        labels = rng.integers(0, num_classes, objects_per_image)
        near = rng.random(dets_per_image) < 0.6
        src = rng.integers(0, objects_per_image, dets_per_image)
        size = np.tile(gt[src, 2:] - gt[src, :2], 2)
        boxes = np.where(
            near[:, None],
            gt[src] + rng.normal(0, 0.1, (dets_per_image, 4)) * size,
            np.concatenate((xy := rng.uniform(0, 1700, (dets_per_image, 2)), xy + size[:, :2]), 1),
        )
        boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2] + 1)
        det_labels = np.where(
            near & (rng.random(dets_per_image) < 0.9),
            labels[src],
            rng.integers(0, num_classes, dets_per_image),
        )
        target.append({"boxes": torch.tensor(gt), "labels": torch.tensor(labels)})
        preds.append(
            {
                "boxes": torch.tensor(boxes),
                "scores": torch.tensor(rng.random(dets_per_image)),
                "labels": torch.tensor(det_labels),
            }
        )
    return preds, target


def time_ours(preds: list[dict], target: list[dict], num_classes: int) -> tuple[float, dict]:
    """Seconds for update + compute of SizeBinnedMAP, and its result."""
    start = time.perf_counter()
    metric = SizeBinnedMAP(num_classes=num_classes)
    for i in range(0, len(preds), 16):
        metric.update(preds[i : i + 16], target[i : i + 16])
    out = metric.compute()
    return time.perf_counter() - start, out


def time_pycocotools(preds: list[dict], target: list[dict], num_classes: int) -> tuple[float, list]:
    """Seconds for building the COCO objects and running pycocotools' COCOeval, and its stats."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    start = time.perf_counter()
    images, gt_anns, dt_anns = [], [], []
    for i, (p, t) in enumerate(zip(preds, target, strict=True)):
        images.append({"id": i + 1, "height": 2000, "width": 2000})
        for (x1, y1, x2, y2), label in zip(t["boxes"].tolist(), t["labels"].tolist(), strict=True):
            gt_anns.append(
                {
                    "id": len(gt_anns) + 1,
                    "image_id": i + 1,
                    "category_id": label + 1,
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "area": (x2 - x1) * (y2 - y1),
                    "iscrowd": 0,
                }
            )
        for (x1, y1, x2, y2), score, label in zip(
            p["boxes"].tolist(), p["scores"].tolist(), p["labels"].tolist(), strict=True
        ):
            dt_anns.append(
                {
                    "image_id": i + 1,
                    "category_id": label + 1,
                    "bbox": [x1, y1, x2 - x1, y2 - y1],
                    "score": score,
                }
            )
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {
            "images": images,
            "annotations": gt_anns,
            "categories": [{"id": k + 1, "name": str(k)} for k in range(num_classes)],
        }
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dt_anns), "bbox")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return time.perf_counter() - start, list(ev.stats)


def time_nms(candidates: int, runs: int, num_classes: int = 4, seed: int = 0) -> float:
    """Median ms per image of evaluation-setting NMS on a 640x640 three-level head's output.

    ``candidates`` of the 25,200 anchors get an objectness above the 0.001 threshold (a trained
    model leaves a few thousand); the rest get zero.
    """
    g = torch.Generator().manual_seed(seed)
    n = 3 * (80 * 80 + 40 * 40 + 20 * 20)
    xy = torch.rand(1, n, 2, generator=g) * 640
    wh = torch.rand(1, n, 2, generator=g) * 60 + 4
    obj = torch.zeros(1, n, 1)
    obj[0, torch.randperm(n, generator=g)[:candidates], 0] = torch.rand(candidates, generator=g)
    obj = obj.clamp(max=1.0) * 0.99 + 0.01 * (obj > 0)
    cls = torch.rand(1, n, num_classes, generator=g)
    pred = torch.cat((xy, wh, obj, cls), -1)
    non_max_suppression(pred, EVAL)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        non_max_suppression(pred, EVAL)
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=600)
    parser.add_argument("--dets", type=int, default=300)
    parser.add_argument("--objects", type=int, default=30)
    parser.add_argument("--classes", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--nms-runs", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    preds, target = synthetic_detections(args.images, args.dets, args.objects, args.classes, 0)
    # Alternate the two so that load from other processes on a shared CPU hits both alike;
    # the best of the repeats is the least disturbed run of each.
    ours_times, ref_times = [], []
    for _ in range(args.repeats):
        seconds, ours = time_ours(preds, target, args.classes)
        ours_times.append(seconds)
        seconds, stats = time_pycocotools(preds, target, args.classes)
        ref_times.append(seconds)
    keys = ["map", "map50", "map75", "map_small", "map_medium", "map_large"]
    worst = max(abs(float(ours[k]) - stats[i]) for i, k in enumerate(keys))
    print(
        f"data: {args.images} images x {args.dets} detections x {args.objects} objects, "
        f"{args.classes} classes; {args.repeats} alternating runs each (best, median)"
    )
    best_ours, best_ref = min(ours_times), min(ref_times)
    print(f"SizeBinnedMAP (faster-coco-eval): {best_ours:7.2f} s  {np.median(ours_times):7.2f} s")
    print(f"pycocotools COCOeval:             {best_ref:7.2f} s  {np.median(ref_times):7.2f} s")
    print(f"ratio ours / pycocotools (best):  {best_ours / best_ref:7.3f}  (target <= 0.25)")
    print(f"largest summary difference:       {worst:.2e}")
    for candidates in (1000, 5000, 25200):
        ms = time_nms(candidates, args.nms_runs)
        print(
            f"NMS (conf .001, IoU .6, max 300), {candidates:>6,} of 25,200 anchors above "
            f"threshold: {ms:7.2f} ms/image"
        )


if __name__ == "__main__":
    main()
