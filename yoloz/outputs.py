"""The files a test writes and their writers: results.json, predictions.json, metrics.csv.

``predictions.json`` is a COCO results list (what ``COCO.loadRes`` reads), ``metrics.csv`` the
rows of the printed test table (`yoloz.callbacks.map_callback.results_rows`), ``results.json``
the run's figures as plain JSON. `yoloz.callbacks.test_outputs.TestOutputsCallback` and the
test task (`yoloz.tasks.test`) write them; the report (`yoloz.report`) reads ``results.json``.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from yoloz.plain import to_plain


def to_plain_json(value: Any) -> Any:
    """A value as JSON-ready plain data (`yoloz.plain.to_plain`; other objects as text)."""
    return to_plain(value, default=str)


PREDICTIONS_FILE = "predictions.json"


METRICS_FILE = "metrics.csv"


RESULTS_FILE = "results.json"


def coco_predictions(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Detections in COCO results format, ordered by image id then decreasing score.

    The file stays a COCO results list (what ``COCO.loadRes`` reads); each record also carries
    ``"file_name"``, the image's path, when the record knows it: pycocotools ignores the extra
    key, and a reader without the data set's index can still tell which image a box is on.

    Args:
        records: Per image ``{"image_id", "boxes" [n, 4] xyxy, "scores" [n], "labels" [n]}``
            and optionally ``"file_name"`` (the image's path).

    Returns:
        ``[{"image_id", "category_id", "bbox": [x, y, w, h], "score"[, "file_name"]}, ...]``;
        duplicate image ids (DDP padding repeats images) are kept once.
    """
    out: list[dict[str, Any]] = []
    seen: set[int] = set()
    for record in sorted(records, key=lambda r: r["image_id"]):
        image_id = int(record["image_id"])
        if image_id in seen:
            continue
        seen.add(image_id)
        boxes = torch.as_tensor(record["boxes"]).reshape(-1, 4).tolist()
        scores = torch.as_tensor(record["scores"]).reshape(-1).tolist()
        labels = torch.as_tensor(record["labels"]).reshape(-1).tolist()
        file_name = record.get("file_name")
        for (x1, y1, x2, y2), score, label in sorted(
            zip(boxes, scores, labels, strict=True), key=lambda t: -t[1]
        ):
            row = {
                "image_id": image_id,
                "category_id": int(label),
                "bbox": [round(x1, 3), round(y1, 3), round(x2 - x1, 3), round(y2 - y1, 3)],
                "score": round(float(score), 5),
            }
            if file_name:
                row["file_name"] = str(file_name)
            out.append(row)
    return out


def write_coco_predictions(records: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Writes `coco_predictions` of ``records`` to ``path`` (JSON list)."""
    path.write_text(json.dumps(coco_predictions(records)))
    return path


def metrics_rows(table: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows of the printed test table as CSV cells.

    Args:
        table: `yoloz.callbacks.map_callback.results_rows`: columns ``class``, ``labels``
            (ground-truth boxes), ``precision`` and ``recall`` (at the best-F1 confidence;
            summary rows only), ``map50``, ``map50_<bin>`` per size bin and ``map`` (IoU
            .50:.95).

    Returns:
        The rows with values rounded to 6 decimals; COCO's -1 (no ground truth) and values not
        computed become empty cells.
    """

    def cell(value: Any) -> Any:
        if value is None or isinstance(value, str):
            return "" if value is None else value
        return "" if value < 0 else round(value, 6)

    return [{key: cell(value) for key, value in row.items()} for row in table]


def write_metrics_csv(table: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Writes `metrics_rows` of the test table as CSV."""
    rows = metrics_rows(table)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path
