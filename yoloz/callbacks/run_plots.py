"""Plots of the run's data: ``labels.png``, ``train_batch*.jpg``, ``val_batch*_{labels,pred}.jpg``.

``labels.png`` (at fit start) is `yoloz.data.stats.plot_labels` of the train split;
``train_batch*.jpg`` are the first training batches, ``val_batch*_labels.jpg`` /
``val_batch*_pred.jpg`` the first test batches with ground truth / predictions; the mosaics
are `batch_mosaic` (at most 16 images, at most 1280 px).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np

from yoloz.ops import boxes_to_input
from yoloz.registry import CALLBACKS
from yoloz.settings import DETECT

log = logging.getLogger(__name__)

LABELS_PNG = "labels.png"


@CALLBACKS.register("labels_plot")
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
        targets: float ``[N, 6]`` (image index, class, cx, cy, w, h), normalised by (W, H), or
            ``[N, 7]`` with a confidence last (predictions: drawn after the class name).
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
    if rows.shape[1] == 6:
        rows = np.concatenate([rows, np.full((len(rows), 1), np.nan)], 1)
    count, height, width = batch.shape[0], batch.shape[1], batch.shape[2]
    grid = math.ceil(math.sqrt(count))
    scale = min(1.0, max_side / (grid * max(height, width)))
    h, w = max(1, round(height * scale)), max(1, round(width * scale))
    mosaic = np.full((math.ceil(count / grid) * h, grid * w, 3), 114, np.uint8)
    colors = class_colors(class_names)
    for i in range(count):
        tile = np.ascontiguousarray(cv2.resize(batch[i], (w, h), interpolation=cv2.INTER_AREA))
        for _, cls, cx, cy, bw, bh, conf in rows[rows[:, 0] == i]:
            k = int(cls)
            box = ((cx - bw / 2) * w, (cy - bh / 2) * h, (cx + bw / 2) * w, (cy + bh / 2) * h)
            name = class_names[k] if 0 <= k < len(class_names) else str(k)
            if conf == conf:  # not NaN: a prediction
                name = f"{name} {conf:.1f}"
            draw_box(tile, box, colors[k % len(colors)], name if w >= 160 else None, 1)
        top, left = (i // grid) * h, (i % grid) * w
        mosaic[top : top + h, left : left + w] = tile
    return mosaic


@CALLBACKS.register("train_batch_plot")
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


def prediction_rows(preds: Any, meta: Any, width: int, height: int, conf: float) -> Any:
    """A test batch's predictions as `batch_mosaic` rows ``[N, 7]``, above ``conf`` only.

    Args:
        preds: Per image ``{"boxes" [n, 4] xyxy in original pixels, "scores", "labels"}``.
        meta: Per image the batch's meta (``ratio``, ``pad``: the letterbox).
        width: Batch image width (W), for normalising.
        height: Batch image height (H).
        conf: Confidence threshold (strictly above is drawn).

    Returns:
        float ``[N, 7]``: (image index, class, cx, cy, w, h normalised by (W, H), confidence).
    """
    import torch

    rows = []
    for i, (pred, info) in enumerate(zip(preds, meta, strict=True)):
        scores = torch.as_tensor(pred["scores"]).detach().cpu().float().reshape(-1)
        keep = scores > conf
        boxes = torch.as_tensor(pred["boxes"]).detach().cpu().float().reshape(-1, 4)[keep]
        boxes = boxes_to_input(boxes, info["ratio"], info["pad"])
        labels = torch.as_tensor(pred["labels"]).detach().cpu().float().reshape(-1)[keep]
        cx = (boxes[:, 0] + boxes[:, 2]) / 2 / width
        cy = (boxes[:, 1] + boxes[:, 3]) / 2 / height
        bw = (boxes[:, 2] - boxes[:, 0]) / width
        bh = (boxes[:, 3] - boxes[:, 1]) / height
        index = torch.full_like(cx, float(i))
        rows.append(torch.stack([index, labels, cx, cy, bw, bh, scores[keep]], 1))
    return torch.cat(rows) if rows else torch.zeros(0, 7)


@CALLBACKS.register("test_batch_plot")
class TestBatchPlot(L.Callback):
    """Writes ``val_batch{i}_labels.jpg`` and ``val_batch{i}_pred.jpg`` of the first test batches.

    YOLOv5's names: ground-truth boxes, and predicted boxes above ``conf`` with their
    confidence, on the letterboxed test images. Global rank 0 only; files are overwritten
    (each test writes its own).

    Args:
        dirpath: The output folder.
        num_batches: How many of the first test batches to draw.
        max_images: Images per mosaic.
        conf: Predictions drawn are those scoring above this (default: detection's threshold,
            `yoloz.settings.DETECT`'s ``conf_thres``).
    """

    __test__ = False  # not a pytest class

    def __init__(
        self,
        dirpath: str | Path,
        num_batches: int = 3,
        max_images: int = 16,
        conf: float = DETECT.conf_thres,
    ) -> None:
        self.dirpath = Path(dirpath)
        self.num_batches = num_batches
        self.max_images = max_images
        self.conf = conf
        #: The files written by the last test.
        self.paths: list[Path] = []

    def on_test_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Forgets the files of an earlier test."""
        self.paths = []

    def on_test_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        """Draws the batch's two mosaics if it is one of the first ``num_batches``."""
        if batch_idx >= self.num_batches or not trainer.is_global_zero:
            return
        if not isinstance(batch, dict) or "images" not in batch or "meta" not in batch:
            return
        if not isinstance(outputs, dict) or "preds" not in outputs:
            return
        import cv2

        images = batch["images"]
        height, width = int(images.shape[-2]), int(images.shape[-1])
        names = list(getattr(pl_module, "hparams", {}).get("class_names") or [])
        n = min(len(batch["meta"]), self.max_images)
        preds = prediction_rows(outputs["preds"][:n], batch["meta"][:n], width, height, self.conf)
        self.dirpath.mkdir(parents=True, exist_ok=True)
        for suffix, rows in (("labels", batch.get("targets")), ("pred", preds)):
            mosaic = batch_mosaic(images, rows, names, self.max_images)
            path = self.dirpath / f"val_batch{batch_idx}_{suffix}.jpg"
            cv2.imwrite(str(path), cv2.cvtColor(mosaic, cv2.COLOR_RGB2BGR))
            self.paths.append(path)
