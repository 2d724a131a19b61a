#!/usr/bin/env python
"""What int8 costs a trained model: mAP@0.5 and small-object mAP@0.5 of fp32 and int8 exports.

For each checkpoint: the eager model, its fp32 ONNX export and its static int8 ONNX export
(ONNX Runtime's quantiser; calibrated on ``--calib-images`` training images of ``--calib``),
and with ``--openvino`` the fp32 ONNX file under OpenVINO and an int8 OpenVINO export (NNCF),
each tested by the same ``yoloz-test`` evaluation on the checkpoint's own test split::

    python tools/int8_accuracy.py runs/train/run/best.ckpt --calib path/to/data.yaml
    python tools/int8_accuracy.py a.ckpt b.ckpt --calib data.yaml --openvino --json out.json

Prints one Markdown row per (checkpoint, backend, precision) with the drop from the eager
model in points (1 point = 0.01 mAP).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from yoloz.config import compose
from yoloz.errors import report_errors
from yoloz.export import export
from yoloz.metrics.keys import MAP, MAP50, MAP50_SMALL
from yoloz.tasks.test import evaluate

KEYS = (MAP50, MAP50_SMALL, MAP)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="yoloz-train checkpoints")
    parser.add_argument("--calib", required=True, help="data.yaml, image folder or synthetic")
    parser.add_argument("--calib-images", type=int, default=100)
    parser.add_argument("--openvino", action="store_true", help="also test with OpenVINO")
    parser.add_argument("--latency-images", type=int, default=30)
    parser.add_argument("--json", dest="json_path", help="also write the rows here")
    return parser.parse_args(argv)


def test_one(out: Path, latency_images: int, **values: Any) -> dict[str, Any]:
    """Runs the yoloz-test evaluation with these config values; returns its results."""
    overrides = [f"{k}={v}" for k, v in values.items()] + [
        f"paths.output_dir={out}",
        f"latency.num_images={latency_images}",
        "latency.warmup=3",
        "plots=false",
        "workers=0",
    ]
    return evaluate(compose("test", overrides))


def rows_of(ckpt: Path, args: argparse.Namespace, tmp: Path) -> list[dict[str, Any]]:
    """The eager, fp32 and int8 rows of one checkpoint."""
    fp32 = export(ckpt=ckpt, dynamic=True, out=tmp / "fp32")
    int8 = export(
        ckpt=ckpt,
        dynamic=True,
        int8=True,
        calib=args.calib,
        calib_images=args.calib_images,
        out=tmp / "int8",
    )
    runs = [("torch", "fp32", {"ckpt": ckpt})]
    runs += [("onnxruntime", "fp32", {"backend": "onnxruntime", "model_file": fp32.folder})]
    runs += [("onnxruntime", "int8", {"backend": "onnxruntime", "model_file": int8.folder})]
    if args.openvino:
        ov_int8 = export(
            ckpt=ckpt,
            format="openvino",
            dynamic=True,
            int8=True,
            calib=args.calib,
            calib_images=args.calib_images,
            out=tmp / "openvino_int8",
        )
        runs += [("openvino", "fp32", {"backend": "openvino", "model_file": fp32.folder})]
        runs += [("openvino", "int8", {"backend": "openvino", "model_file": ov_int8.folder})]
    rows = []
    for index, (backend, precision, values) in enumerate(runs):
        results = test_one(tmp / f"test{index}", args.latency_images, **values)
        metrics = results["metrics"]
        rows.append(
            {
                "checkpoint": str(ckpt),
                "model": results["model"],
                "backend": backend,
                "precision": precision,
                **{key: float(metrics[key]) for key in KEYS},
                "latency_ms": float(results["latency"]["inference_ms"]),
            }
        )
    eager = rows[0]
    for row in rows:
        for key in KEYS:
            row[drop(key)] = 100 * (eager[key] - row[key])
    return rows


def drop(key: str) -> str:
    """The row key of a figure's drop from the eager model, in points (``map50_drop_points``)."""
    return f"{key}_drop_points"


def format_rows(rows: Sequence[dict[str, Any]]) -> str:
    """A Markdown table of the rows."""
    lines = [
        "| model | backend | precision | mAP@0.5 | small mAP@0.5 | mAP | drop mAP@0.5 (points) "
        "| drop small (points) | inference ms |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for row in rows:
        lines.append(
            f"| {row['model']} | {row['backend']} | {row['precision']} | {row[MAP50]:.4f} | "
            f"{row[MAP50_SMALL]:.4f} | {row[MAP]:.4f} | {row[drop(MAP50)]:+.2f} | "
            f"{row[drop(MAP50_SMALL)]:+.2f} | {row['latency_ms']:.1f} |"
        )
    return "\n".join(lines)


@report_errors
def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for index, ckpt in enumerate(args.checkpoints):
            rows += rows_of(ckpt, args, Path(tmp) / str(index))
    print(format_rows(rows))
    if args.json_path:
        Path(args.json_path).write_text(
            json.dumps({"args": vars(args), "rows": rows}, indent=2, default=str)
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
