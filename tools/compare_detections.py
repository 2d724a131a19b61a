#!/usr/bin/env python
"""The study's visual comparison of two detectors on the same images.

Usage::

    python tools/compare_detections.py yolov5_s.ckpt yoloz_s.ckpt data/images/test/*.jpg
    python tools/compare_detections.py A.ckpt B.ckpt data/images/test --out compare/ --conf 0.3

For every image (labels found the YOLO way: ``/images/`` -> ``/labels/``, suffix -> ``.txt``)
it writes ``<out>/<name>.jpg``: three panels side by side, the ground truth, the detections of
A and the detections of B, boxes in class colours. In each model's panel the objects missed by
both models carry a red box, and the objects this model missed but the other found carry a red
circle (in A's panel: missed by A, found by B). An object counts as found when a detection of
its class with confidence >= ``--conf`` overlaps it with IoU >= ``--match-iou``, each detection
matching at most one object (highest confidence first, as in mAP@0.5).
``<out>/summary.json`` and the printed table give the counts per image and in total.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torchvision.ops import box_iou

from yoloz.errors import CheckpointError, report_errors
from yoloz.inference import Predictor
from yoloz.settings import DETECT
from yoloz.sources import SourceError, list_sources, read_image_bgr
from yoloz.viz import MISS_COLOR, class_colors, draw_box, draw_detections, line_width_for, to_bgr

TITLE_HEIGHT_FRACTION = 0.06


@dataclass
class ImageCounts:
    """Ground-truth objects of one image and how the two models did on them."""

    image: str
    objects: int
    found_a: int
    found_b: int
    missed_both: int
    missed_a_found_b: int
    missed_b_found_a: int


def read_ground_truth(image: Path, shape: Sequence[int], num_classes: int) -> torch.Tensor:
    """Reads the YOLO label file of ``image`` as ``[m, 5]`` (class, x1, y1, x2, y2) pixels.

    A missing label file is a background image (no objects).

    Raises:
        SourceError: If the label file is malformed or names a class the models lack.
    """
    from yoloz.data.formats.yolo import label_path_for, parse_label_file

    path = label_path_for(image)
    parsed = parse_label_file(path, num_classes)
    if parsed.problem:
        raise SourceError(f"{path}: {parsed.problem}")
    if parsed.bad_class is not None:
        line, cls = parsed.bad_class
        raise SourceError(f"{path}: line {line}: class {cls} but the models have {num_classes}")
    labels = torch.from_numpy(parsed.labels).reshape(-1, 5)
    h, w = float(shape[0]), float(shape[1])
    out = torch.empty_like(labels)
    out[:, 0] = labels[:, 0]
    out[:, 1] = (labels[:, 1] - labels[:, 3] / 2) * w
    out[:, 2] = (labels[:, 2] - labels[:, 4] / 2) * h
    out[:, 3] = (labels[:, 1] + labels[:, 3] / 2) * w
    out[:, 4] = (labels[:, 2] + labels[:, 4] / 2) * h
    return out


def match_objects(
    truth: torch.Tensor, detections: torch.Tensor, iou_thres: float = 0.5
) -> torch.Tensor:
    """Which ground-truth objects a model found.

    Detections are taken by decreasing confidence; each matches the unmatched object of its
    class with the highest IoU, if that IoU is at least ``iou_thres``.

    Args:
        truth: ``[m, 5]`` (class, x1, y1, x2, y2).
        detections: ``[n, 6]`` (x1, y1, x2, y2, confidence, class), same pixels.
        iou_thres: Lowest IoU of a match.

    Returns:
        bool ``[m]``: True where the object was found.
    """
    found = torch.zeros(len(truth), dtype=torch.bool)
    if not len(truth) or not len(detections):
        return found
    iou = box_iou(detections[:, :4].float(), truth[:, 1:].float())  # [n, m]
    same_class = detections[:, 5:6].long() == truth[:, 0].long()[None]
    iou = torch.where(same_class, iou, torch.full_like(iou, -1.0))
    for d in detections[:, 4].argsort(descending=True, stable=True).tolist():
        candidates = torch.where(found, torch.full_like(iou[d], -1.0), iou[d])
        best = int(candidates.argmax())
        if candidates[best] >= iou_thres:
            found[best] = True
    return found


def _draw_circle(img: np.ndarray, box: Sequence[float], lw: int) -> None:
    x1, y1, x2, y2 = (float(v) for v in box)
    centre = (round((x1 + x2) / 2), round((y1 + y2) / 2))
    radius = round(max(x2 - x1, y2 - y1) * 0.6 + 3 * lw)
    cv2.circle(img, centre, radius, to_bgr(MISS_COLOR), lw + 1, cv2.LINE_AA)


def _draw_miss_box(img: np.ndarray, box: Sequence[float], lw: int) -> None:
    margin = 2 * lw
    x1, y1, x2, y2 = (float(v) for v in box)
    grown = (x1 - margin, y1 - margin, x2 + margin, y2 + margin)
    draw_box(img, grown, MISS_COLOR, None, lw + 1, bgr=True)


def _titled(panel: np.ndarray, title: str) -> np.ndarray:
    """Adds a white title bar above a panel."""
    height = max(18, round(panel.shape[0] * TITLE_HEIGHT_FRACTION))
    bar = np.full((height, panel.shape[1], 3), 255, np.uint8)
    scale = height / 32
    thickness = max(1, round(scale * 1.5))
    (width, _), _ = cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    scale *= min(1.0, (panel.shape[1] - 8) / max(width, 1))  # shrink long titles to fit
    cv2.putText(
        bar,
        title,
        (4, round(height * 0.72)),
        cv2.FONT_HERSHEY_SIMPLEX,
        scale,
        (0, 0, 0),
        thickness,
        cv2.LINE_AA,
    )
    return np.concatenate([bar, panel], axis=0)


def compose_comparison(
    img: np.ndarray,
    truth: torch.Tensor,
    det_a: torch.Tensor,
    det_b: torch.Tensor,
    class_names: Sequence[str],
    names: tuple[str, str] = ("A", "B"),
    iou_thres: float = 0.5,
    show_labels: bool = False,
) -> tuple[np.ndarray, dict[str, int]]:
    """Draws the three panels (ground truth, A, B) side by side.

    Args:
        img: uint8 [h, w, 3] BGR.
        truth: ``[m, 5]`` (class, x1, y1, x2, y2) pixels.
        det_a: ``[n, 6]`` detections of A (x1, y1, x2, y2, confidence, class).
        det_b: ``[k, 6]`` detections of B.
        class_names: Names by class index.
        names: Panel titles of the two models.
        iou_thres: Lowest IoU for an object to count as found.
        show_labels: Write class and confidence next to detections.

    Returns:
        ``(canvas uint8 [h + title, 3 w, 3] BGR, counts)`` with counts ``objects``, ``found_a``,
        ``found_b``, ``missed_both``, ``missed_a_found_b``, ``missed_b_found_a``.
    """
    colors = class_colors(class_names)
    lw = line_width_for(img.shape)
    found_a = match_objects(truth, det_a, iou_thres)
    found_b = match_objects(truth, det_b, iou_thres)
    missed_both = ~found_a & ~found_b
    a_only_missed = ~found_a & found_b
    b_only_missed = found_a & ~found_b

    as_dets = torch.cat([truth[:, 1:], torch.ones(len(truth), 1), truth[:, :1]], 1)
    gt_panel = draw_detections(
        img, as_dets, class_names, colors, show_labels=show_labels, show_conf=False, bgr=True
    )
    panels = [_titled(gt_panel, f"ground truth: {len(truth)} objects")]
    for name, det, found, other_only in (
        (names[0], det_a, found_a, a_only_missed),
        (names[1], det_b, found_b, b_only_missed),
    ):
        panel = draw_detections(img, det, class_names, colors, show_labels=show_labels, bgr=True)
        for box in truth[missed_both, 1:]:
            _draw_miss_box(panel, box, lw)
        for box in truth[other_only, 1:]:
            _draw_circle(panel, box, lw)
        title = f"{name}: found {int(found.sum())}/{len(truth)}, {len(det)} detections"
        panels.append(_titled(panel, title))
    gap = np.full((panels[0].shape[0], max(2, lw * 2), 3), 255, np.uint8)
    canvas = np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
    counts = {
        "objects": len(truth),
        "found_a": int(found_a.sum()),
        "found_b": int(found_b.sum()),
        "missed_both": int(missed_both.sum()),
        "missed_a_found_b": int(a_only_missed.sum()),
        "missed_b_found_a": int(b_only_missed.sum()),
    }
    return canvas, counts


def _predictor(ckpt: Path, args: argparse.Namespace) -> Predictor:
    return Predictor.from_checkpoint(
        ckpt,
        device=args.device,
        img_size=args.img_size,
        conf_thres=args.conf,
        iou_thres=args.iou,
        max_det=args.max_det,
    )


def compare(args: argparse.Namespace) -> list[ImageCounts]:
    """Runs both checkpoints over the images and writes the comparison images and summary.

    Raises:
        CheckpointError: If a checkpoint is missing, unsafe, not a yoloz checkpoint, or the two
            disagree on the classes.
        SourceError: If an image or its label file cannot be read.
    """
    predict_a = _predictor(args.ckpt_a, args)
    predict_b = _predictor(args.ckpt_b, args)
    class_names = predict_a.class_names
    if predict_b.class_names != class_names:
        raise CheckpointError(
            f"{args.ckpt_a} and {args.ckpt_b} were trained on different classes "
            f"({class_names} vs {predict_b.class_names})"
        )
    names = (args.name_a or predict_a.model_name or "A",)
    names += (args.name_b or predict_b.model_name or "B",)
    if names[0] == names[1]:
        names = (f"A ({names[0]})", f"B ({names[1]})")
    items = [item for source in args.images for item in list_sources(source)]
    if any(item.is_video for item in items):
        raise SourceError("compare_detections takes images with labels, not videos")
    args.out.mkdir(parents=True, exist_ok=True)
    results: list[ImageCounts] = []
    for item in items:
        img = read_image_bgr(item.path)
        truth = read_ground_truth(item.path, img.shape, len(class_names))
        canvas, counts = compose_comparison(
            img,
            truth,
            predict_a(img, bgr=True).to_tensor(),
            predict_b(img, bgr=True).to_tensor(),
            class_names,
            names,
            args.match_iou,
            args.labels,
        )
        target = args.out / f"{item.stem}.jpg"
        if not cv2.imwrite(str(target), canvas):
            raise SourceError(f"{target}: cannot be written")
        results.append(ImageCounts(image=str(item.path), **counts))
    summary = {
        "a": {"checkpoint": str(args.ckpt_a), "name": names[0]},
        "b": {"checkpoint": str(args.ckpt_b), "name": names[1]},
        "conf_thres": args.conf,
        "match_iou": args.match_iou,
        "total": _totals(results),
        "images": [asdict(r) for r in results],
    }
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1))
    return results


def _totals(results: Sequence[ImageCounts]) -> dict[str, int]:
    keys = ("objects", "found_a", "found_b", "missed_both", "missed_a_found_b", "missed_b_found_a")
    return {k: sum(getattr(r, k) for r in results) for k in keys}


def format_table(results: Sequence[ImageCounts]) -> str:
    """One line per image and a total: objects, found by A / B, missed by both / one."""
    header = (
        f"{'image':<32} {'objects':>7} {'A':>5} {'B':>5} {'both':>5} {'A only':>6} {'B only':>6}"
    )
    lines = [header + "   (missed: by both, by A only, by B only)"]
    rows = [(Path(r.image).name, asdict(r)) for r in results]
    rows.append(("total", _totals(results)))
    for name, c in rows:
        lines.append(
            f"{name[-32:]:<32} {c['objects']:>7} {c['found_a']:>5} {c['found_b']:>5} "
            f"{c['missed_both']:>5} {c['missed_a_found_b']:>6} {c['missed_b_found_a']:>6}"
        )
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ckpt_a", type=Path, help="checkpoint of model A (e.g. the baseline)")
    parser.add_argument("ckpt_b", type=Path, help="checkpoint of model B")
    parser.add_argument("images", nargs="+", help="images, folders of images or glob patterns")
    parser.add_argument("--out", type=Path, default=Path("compare"), help="output folder")
    parser.add_argument("--conf", type=float, default=DETECT.conf_thres, help="score threshold")
    parser.add_argument("--iou", type=float, default=DETECT.iou_thres, help="NMS IoU threshold")
    parser.add_argument("--max-det", type=int, default=DETECT.max_det, help="most boxes per image")
    parser.add_argument("--match-iou", type=float, default=0.5, help="IoU that counts as found")
    parser.add_argument("--img-size", type=int, default=None, help="network input long side")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--name-a", default=None, help="panel title of A (default: model name)")
    parser.add_argument("--name-b", default=None, help="panel title of B (default: model name)")
    parser.add_argument("--labels", action="store_true", help="write class and confidence")
    args = parser.parse_args(argv)
    for name in ("conf", "iou", "match_iou"):
        if not 0.0 <= getattr(args, name) <= 1.0:
            parser.error(f"--{name.replace('_', '-')} must lie in [0, 1]")
    return args


@report_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    results = compare(args)
    print(format_table(results))
    print(f"wrote {len(results)} comparison images and summary.json to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
