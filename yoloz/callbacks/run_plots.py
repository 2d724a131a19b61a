"""Plots of the run's data: ``labels.png`` at fit start, ``train_batch*.jpg`` of the first batches.

``labels.png`` is `yoloz.data.stats.plot_labels` of the train split.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np

log = logging.getLogger(__name__)

LABELS_PNG = "labels.png"


class LabelsPlot(L.Callback):
    """Writes ``<dirpath>/labels.png`` of the train split at fit start (global rank 0).

    Needs a data module with ``split_index(split)`` and ``class_names``
    (`yoloz.data.datamodule.YoloDataModule`); others are skipped with a log line.

    Args:
        dirpath: The run folder.
        split: The split to describe.
    """

    def __init__(self, dirpath: str | Path, split: str = "train") -> None:
        self.dirpath = Path(dirpath)
        self.split = split

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Draws the figure unless it is there already (a resumed run keeps it)."""
        path = self.dirpath / LABELS_PNG
        datamodule = trainer.datamodule
        if not trainer.is_global_zero or path.is_file():
            return
        if datamodule is None or not hasattr(datamodule, "split_index"):
            log.info("labels.png: the data module has no split_index; skipped")
            return
        import matplotlib

        matplotlib.use("Agg", force=False)
        from yoloz.data.stats import plot_labels, split_stats

        stats = split_stats(datamodule.split_index(self.split))
        self.dirpath.mkdir(parents=True, exist_ok=True)
        plot_labels(stats, list(datamodule.class_names), path)


def batch_mosaic(
    images: Any,
    targets: Any,
    class_names: list[str],
    max_images: int = 16,
    max_side: int = 1280,
) -> np.ndarray:
    """Tiles a training batch into one RGB image with its boxes and class names drawn.

    Args:
        images: uint8 ``[B, 3, H, W]`` RGB.
        targets: float ``[N, 6]`` (image index, class, cx, cy, w, h), normalised by (W, H).
        class_names: Names by class index.
        max_images: At most this many images of the batch are tiled.
        max_side: The mosaic is scaled down so that its longer side is at most this.

    Returns:
        uint8 ``[h, w, 3]`` RGB.
    """
    import cv2

    from yoloz.viz import class_colors, draw_box

    batch = images[:max_images].detach().cpu().numpy().transpose(0, 2, 3, 1)
    rows = targets.detach().cpu().numpy() if targets is not None else np.zeros((0, 6))
    count, height, width = batch.shape[0], batch.shape[1], batch.shape[2]
    grid = math.ceil(math.sqrt(count))
    scale = min(1.0, max_side / (grid * max(height, width)))
    h, w = max(1, round(height * scale)), max(1, round(width * scale))
    mosaic = np.full((math.ceil(count / grid) * h, grid * w, 3), 114, np.uint8)
    colors = class_colors(class_names)
    for i in range(count):
        tile = np.ascontiguousarray(cv2.resize(batch[i], (w, h), interpolation=cv2.INTER_AREA))
        for _, cls, cx, cy, bw, bh in rows[rows[:, 0] == i]:
            k = int(cls)
            box = ((cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h)
            name = class_names[k] if 0 <= k < len(class_names) else str(k)
            draw_box(tile, box, colors[k % len(colors)], name if w >= 160 else None, 1)
        top, left = (i // grid) * h, (i % grid) * w
        mosaic[top : top + h, left : left + w] = tile
    return mosaic


class TrainBatchPlot(L.Callback):
    """Writes ``train_batch0..{num_batches-1}.jpg``: the first batches of a fit, with boxes.

    What the model is trained on after augmentation (mosaic, flips, HSV), as YOLOv5 shows it.
    Files already there (a resumed run) are kept. Global rank 0 only.

    Args:
        dirpath: The run folder.
        num_batches: How many of the first batches to draw.
        max_images: Images per mosaic.
    """

    def __init__(self, dirpath: str | Path, num_batches: int = 3, max_images: int = 16) -> None:
        self.dirpath = Path(dirpath)
        self.num_batches = num_batches
        self.max_images = max_images

    def on_train_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        """Draws the batch if it is one of the first ``num_batches`` of the run."""
        if batch_idx >= self.num_batches or not trainer.is_global_zero:
            return
        if not isinstance(batch, dict) or "images" not in batch:
            return
        path = self.dirpath / f"train_batch{batch_idx}.jpg"
        if path.is_file():
            return
        import cv2

        names = list(getattr(pl_module, "hparams", {}).get("class_names") or [])
        mosaic = batch_mosaic(batch["images"], batch.get("targets"), names, self.max_images)
        self.dirpath.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), cv2.cvtColor(mosaic, cv2.COLOR_RGB2BGR))
