"""Collects a test run's predictions and writes ``predictions.json`` and ``metrics.csv``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import lightning as L
import torch

from yoloz.callbacks.map_callback import SizeBinnedMAPCallback, results_rows
from yoloz.outputs import (
    METRICS_FILE,
    PREDICTIONS_FILE,
    write_coco_predictions,
    write_metrics_csv,
)


class TestOutputsCallback(L.Callback):
    """Collects the test predictions with their image ids and writes the test files.

    ``predictions.json`` comes from the predictions collected here; ``metrics.csv`` from the
    results of the run's size-binned mAP callback (one metric computation serves the printed
    table, the logged metrics, the plots and the CSV).

    Args:
        dirpath: Folder receiving ``predictions.json`` and ``metrics.csv``.
        map_callback: The `yoloz.callbacks.SizeBinnedMAPCallback` of the same test run; None:
            the Trainer's (the first of its callbacks; without one, no ``metrics.csv``).
    """

    def __init__(self, dirpath: str | Path, map_callback: Any = None) -> None:
        super().__init__()
        self.out_dir = Path(dirpath)
        self.map_callback = map_callback
        self.records: list[dict[str, Any]] = []

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Finds the Trainer's size-binned mAP callback when none was given."""
        if self.map_callback is None:
            self.map_callback = next(
                (c for c in trainer.callbacks if isinstance(c, SizeBinnedMAPCallback)), None
            )

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Forgets predictions of an earlier test run."""
        self.records = []

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Keeps each image's detections (original pixels) with its id."""
        for pred, meta in zip(outputs["preds"], batch["meta"], strict=True):
            self.records.append(
                {
                    "image_id": int(meta["image_id"]),
                    "file_name": str(meta.get("path", "")),
                    "boxes": pred["boxes"].detach().cpu().double(),
                    "scores": pred["scores"].detach().cpu().double(),
                    "labels": pred["labels"].detach().cpu().long(),
                }
            )

    def on_test_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Gathers the predictions of every process and writes the files on rank zero."""
        records = self.records
        if trainer.world_size > 1 and torch.distributed.is_initialized():
            gathered: list[Any] = [None] * trainer.world_size
            torch.distributed.all_gather_object(gathered, records)
            records = [r for part in gathered for r in part]
        if not trainer.is_global_zero:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        write_coco_predictions(records, self.out_dir / PREDICTIONS_FILE)
        callback = self.map_callback
        if callback is not None and "test" in callback.results:
            table = results_rows(callback.results["test"], callback.details["test"])
            write_metrics_csv(table, self.out_dir / METRICS_FILE)
