#!/usr/bin/env python
"""Fits anchors to a dataset's training boxes and writes them to ``anchors.yaml``.

Usage::

    python tools/autoanchor.py path/to/data.yaml --img-size 640
    python tools/autoanchor.py path/to/data.yaml --levels 2 3 4 5 --anchors-per-level 5
    python tools/autoanchor.py synthetic --img-size 320 --output runs/anchors/anchors.yaml
    python tools/autoanchor.py data.yaml --anchors runs/train/x/anchors.yaml --mode check

The training boxes are read through `yoloz.data.datamodule.YoloDataModule` (the same scan and
validation as training; the scan cache goes to the yoloz cache folder, never next to the
data) and scaled to the training size the way training loads images (long side =
``--img-size``). The current anchors (``--anchors`` file, else the model's initial set for the
levels and anchor count: YOLOv5's defaults for P3-P5 with 3 per level) are measured, new ones
are fitted (k-means then 1,000 generations of evolution, see `yoloz.autoanchor`), and BPR and
anchors-above-threshold are printed before and after. The anchors written are the ones
`yoloz.autoanchor.check_and_fit_anchors` picks for ``--mode`` (default ``force``: the fitted
set), in the layout of a training run's ``anchors.yaml`` (`yoloz.checkpoint.write_anchors_yaml`:
anchors, levels, strides, then the report with ``img_size`` and ``data``). A model uses them
with ``model.anchors=[[...]]`` or by loading the file.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from yoloz.autoanchor import MODES, anchor_metrics, check_and_fit_anchors
from yoloz.checkpoint import read_anchors_yaml, write_anchors_yaml
from yoloz.errors import ConfigError, report_errors
from yoloz.models import size_divisibility
from yoloz.models.levels import stride_of
from yoloz.ops import DEFAULT_IMG_SIZE


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description="Fit anchors to a dataset (k-means + genetic evolution, as YOLOv5).",
    )
    parser.add_argument("data", help='path of a data.yaml, or "synthetic" for the cones')
    parser.add_argument(
        "--img-size", type=int, default=DEFAULT_IMG_SIZE, help="training image size"
    )
    parser.add_argument("--levels", type=int, nargs="+", default=[3, 4, 5], help="e.g. 2 3 4 5")
    parser.add_argument("--anchors-per-level", type=int, default=3)
    parser.add_argument("--anchors", type=Path, help="anchors.yaml of the current anchors")
    parser.add_argument("--anchor-t", type=float, default=4.0, help="hyp.anchor_t")
    parser.add_argument("--generations", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--mode", choices=MODES, default="force")
    parser.add_argument("--output", type=Path, default=Path("anchors.yaml"))
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    return parser.parse_args(argv)


def training_box_sizes(data: str, img_size: int, stride: int, progress: bool) -> np.ndarray:
    """``[N, 2]`` training box sizes in pixels at the training size."""
    from yoloz.data.datamodule import YoloDataModule

    datamodule = YoloDataModule(
        data=data, img_size=img_size, stride=stride, num_workers=0, progress=progress
    )
    return np.asarray(datamodule.train_box_sizes(), dtype=np.float64)


def current_anchors(args: argparse.Namespace) -> np.ndarray:
    """The anchors to compare against: ``--anchors`` or the model's initial set."""
    if args.anchors is not None:
        anchors = read_anchors_yaml(args.anchors)
        if anchors.shape[:2] != (len(args.levels), args.anchors_per_level):
            raise ConfigError(
                f"{args.anchors}: anchors are {anchors.shape[0]} levels x {anchors.shape[1]}, "
                f"but --levels/--anchors-per-level ask for {len(args.levels)} x "
                f"{args.anchors_per_level}"
            )
        return anchors
    from yoloz.models.anchors import initial_anchors

    return initial_anchors(args.levels, args.anchors_per_level).astype(np.float64)


def format_anchors(anchors: np.ndarray, levels: Sequence[int]) -> str:
    """One line per level: ``P3: 10x13 16x30 33x23``."""
    lines = []
    for level, row in zip(levels, anchors, strict=True):
        lines.append(f"  P{level}: " + " ".join(f"{w:.1f}x{h:.1f}" for w, h in row))
    return "\n".join(lines)


@report_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.img_size <= 0 or args.anchors_per_level < 1 or args.generations < 0:
        raise ConfigError("--img-size and --anchors-per-level must be positive, --generations >= 0")
    stride = size_divisibility({"levels": list(args.levels)})
    wh = training_box_sizes(args.data, args.img_size, stride, progress=not args.no_progress)
    before = current_anchors(args)
    bpr, aat = anchor_metrics(wh, before, args.anchor_t)
    print(f"{len(wh)} training boxes at image size {args.img_size}, anchor_t {args.anchor_t}")
    print(f"current anchors: BPR {bpr:.4f}, anchors above threshold {aat:.2f}")
    print(format_anchors(before, args.levels))
    anchors, report = check_and_fit_anchors(
        wh,
        before,
        anchor_t=args.anchor_t,
        mode=args.mode,
        generations=args.generations,
        seed=args.seed,
        progress=not args.no_progress,
    )
    if report["replaced"]:
        print(
            f"fitted anchors: BPR {report['bpr_after']:.4f}, "
            f"anchors above threshold {report['aat_after']:.2f}"
        )
    print(report["message"])
    print(format_anchors(np.asarray(anchors), args.levels))
    report = {**report, "img_size": args.img_size, "data": args.data}
    strides = [stride_of(level) for level in args.levels]
    path = write_anchors_yaml(args.output, anchors, args.levels, strides, report)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
