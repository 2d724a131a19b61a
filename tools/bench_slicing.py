r"""Small-object mAP and latency of a checkpoint with and without sliced inference.

Every setting runs through `yoloz.Predictor` on the test images at their full resolution, with
the evaluation NMS (the ``EVAL_*`` settings of `yoloz.ops`, multi-label) and the same
`yoloz.metrics.SizeBinnedMAP` as ``yoloz-test`` (size bins in original pixels). A setting is
``whole`` (the whole image letterboxed to the model's image size, what ``yoloz-test`` and
``yoloz-detect`` do without ``slice``), ``whole@N`` (the whole image at input size N), ``T``
(sliced: tiles of T original pixels plus the whole image, as ``slice=true slice.size=T``),
``T:tiles`` (tiles only) or ``T:keepcut`` (``slice.drop_cut=false``). Latency: batch 1, the
fused model, one decoded image in memory to merged detections (letterbox, forward passes, NMS,
merge), the settings timed round-robin image by image so that a change in the machine's load
hits them alike.

Example::

    python tools/bench_slicing.py runs/slicing/train/best.ckpt --settings whole 640 480 \\
        --overlap 0.2 --out reports/slicing/results.json
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf

from yoloz.classes import default_class_subset
from yoloz.data.dataset import normalised_to_pixels
from yoloz.errors import ConfigError, report_errors
from yoloz.inference import Predictor
from yoloz.metrics import SizeBinnedMAP
from yoloz.metrics.keys import (
    MAP,
    MAP50,
    MAP50_MEDIUM,
    MAP50_SMALL,
    MAP50_SMALL_SUBSET,
    MAP50_SUBSET,
)
from yoloz.settings import EVAL, SliceOptions
from yoloz.slicing import tile_windows
from yoloz.sources import read_image_bgr
from yoloz.tasks.test import build_test_datamodule, data_node

METRIC_KEYS = (MAP50, MAP50_SMALL, MAP50_MEDIUM, MAP50_SUBSET, MAP50_SMALL_SUBSET, MAP)


def parse_setting(text: str, overlap: float, default_size: int) -> dict[str, Any]:
    """``whole``, ``whole@N``, ``T``, ``T:tiles`` or ``T:keepcut`` as a setting dict."""
    if text.startswith("whole"):
        size = int(text.split("@", 1)[1]) if "@" in text else default_size
        return {"name": text, "img_size": size, "slice": None}
    tile, *modes = text.split(":")
    unknown = set(modes) - {"tiles", "keepcut"}
    if unknown or not tile.isdigit():
        raise ConfigError(f"setting {text!r}: whole, whole@N, T, T:tiles or T:keepcut")
    options = SliceOptions(
        size=int(tile), overlap=overlap, full="tiles" not in modes, drop_cut="keepcut" not in modes
    )
    return {"name": text, "img_size": default_size, "slice": options}


def split_images(ckpt: Path, img_size: int, stride: int) -> tuple[list[Path], list[np.ndarray]]:
    """The checkpoint's test images and their labels ``[n, 5]`` (class, x1, y1, x2, y2) px."""
    from yoloz.loading import load_module

    module = load_module(ckpt)
    node, _ = data_node(OmegaConf.create({"data": None}), ckpt, list(module.hparams.class_names))
    datamodule = build_test_datamodule(node, img_size, 1, 0, stride=stride)
    datamodule.prepare_data()
    split = "test" if "test" in datamodule.config.splits else "val"
    index = datamodule.split_index(split)
    labels = [
        normalised_to_pixels(rows, float(shape[1]), float(shape[0]))
        for rows, shape in zip(index.labels, index.shapes, strict=True)
    ]
    return list(index.image_files), labels


def passes(shape: tuple[int, int], options: SliceOptions | None) -> int:
    """Forward passes per image of a setting."""
    if options is None:
        return 1
    height, width = shape
    windows = tile_windows(height, width, options.size, options.overlap)
    return 1 if windows == [(0, 0, width, height)] else len(windows) + int(options.full)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("ckpt", type=Path)
    parser.add_argument("--settings", nargs="+", default=["whole", "640", "480"])
    parser.add_argument("--overlap", type=float, default=0.2)
    parser.add_argument("--latency-images", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--max-images", type=int, default=None, help="first N test images")
    parser.add_argument("--out", type=Path, default=None, help="results JSON")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    base = Predictor(args.ckpt, device="cpu")
    settings = [parse_setting(s, args.overlap, base.img_size) for s in args.settings]
    files, labels = split_images(args.ckpt, base.img_size, base.stride)
    files, labels = files[: args.max_images], labels[: args.max_images]
    names = base.class_names
    predictors = [
        Predictor(
            args.ckpt,
            device="cpu",
            img_size=s["img_size"],
            nms=EVAL,
            slice=s["slice"],
        )
        for s in settings
    ]
    images = [read_image_bgr(p) for p in files]
    shape = images[0].shape[:2]
    print(
        f"{len(images)} test images of {shape[1]}x{shape[0]}; model {base.model_name} at "
        f"{base.img_size} px",
        file=sys.stderr,
    )

    rows = []
    for setting, predictor in zip(settings, predictors, strict=True):
        metric = SizeBinnedMAP(
            len(names), class_names=names, class_subset=default_class_subset(names)
        )
        for img, gt in zip(images, labels, strict=True):
            det = predictor(img, bgr=True)
            metric.update(
                [{"boxes": det.boxes, "scores": det.scores, "labels": det.labels}],
                [
                    {
                        "boxes": torch.from_numpy(gt[:, 1:5].astype(np.float32)),
                        "labels": torch.from_numpy(gt[:, 0].astype(np.int64)),
                    }
                ],
            )
        values = metric.compute()
        row = {"setting": setting["name"], "img_size": setting["img_size"]}
        row["slice"] = setting["slice"].to_dict() if setting["slice"] else None
        row["passes_per_image"] = statistics.mean(
            passes(img.shape[:2], setting["slice"]) for img in images
        )
        row.update({k: round(float(values[k]), 4) for k in METRIC_KEYS if k in values})
        rows.append(row)
        print(
            f"{setting['name']}: " + ", ".join(f"{k} {row[k]}" for k in METRIC_KEYS if k in row),
            file=sys.stderr,
        )

    timings: list[list[float]] = [[] for _ in settings]
    with torch.inference_mode():
        for i in range(args.warmup + args.latency_images):
            img = images[i % len(images)]
            for k, predictor in enumerate(predictors):
                start = time.perf_counter()
                predictor(img, bgr=True)
                if i >= args.warmup:
                    timings[k].append((time.perf_counter() - start) * 1e3)
    for row, values in zip(rows, timings, strict=True):
        row["latency_ms"] = round(statistics.median(values), 1)
        row["latency_ms_p90"] = round(float(np.percentile(values, 90)), 1)

    header = f"{'setting':<12}{'passes':>7}{'mAP50':>8}{'small':>8}{'subset':>8}{'ms':>8}"
    print(header)
    for row in rows:
        print(
            f"{row['setting']:<12}{row['passes_per_image']:>7.1f}{row[MAP50]:>8.3f}"
            f"{row[MAP50_SMALL]:>8.3f}{row.get(MAP50_SUBSET, float('nan')):>8.3f}"
            f"{row['latency_ms']:>8.1f}"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        document = {
            "checkpoint": str(args.ckpt),
            "model": base.model_name,
            "img_size": base.img_size,
            "test_images": len(images),
            "image_shape": list(shape),
            "nms": EVAL.thresholds(),
            "latency": {
                "images": args.latency_images,
                "warmup": args.warmup,
                "threads": torch.get_num_threads(),
                "cpu": platform.processor() or platform.machine(),
                "protocol": "batch 1, fused, decoded image to merged detections, round-robin",
            },
            "rows": rows,
        }
        args.out.write_text(json.dumps(document, indent=2) + "\n")
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(report_errors(main)())
