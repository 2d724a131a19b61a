"""Per-epoch ``results.csv`` and ``results.png`` in the run folder, and one printed line an epoch.

`ResultsCallback` writes one row per validated epoch (YOLOv5's ``results.csv``, with our
size-binned mAP): the epoch's mean train losses, the val losses, precision and recall at the
best-F1 confidence, mAP@0.5, mAP@0.5:0.95, mAP@0.5 by object size and the learning rate of each
parameter group. The train sums travel in the checkpoint, so a run resumed mid-epoch still
averages over the whole epoch; a resumed run replaces the rows of the epochs it runs again, so
each epoch is in the file once. Empty cells: not computed (COCO's -1, e.g. no large boxes).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.trainer.states import TrainerFn

from yoloz.metrics.keys import (
    MAP,
    MAP50,
    MAP50_BY_SIZE,
    MAP50_LARGE,
    MAP50_MEDIUM,
    MAP50_SMALL,
    PRECISION,
    RECALL,
)

RESULTS_CSV = "results.csv"
RESULTS_PNG = "results.png"

TRAIN_LOSSES = ("box", "obj", "cls")
#: The size-binned mAP's figures of a row (`yoloz.metrics.keys`), in column order.
VAL_METRICS = (PRECISION, RECALL, MAP50, MAP, *MAP50_BY_SIZE)

#: (column, logged metric) of the val part of a row, after the train losses.
VAL_COLUMNS = (
    *((f"val/{name}_loss", f"val/{name}_loss") for name in TRAIN_LOSSES),
    *((key, f"val/{key}") for key in VAL_METRICS),
)


def read_results(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``results.csv`` (empty list when there is none)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def _number(text: Any) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def plot_results(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Draws every column of ``rows`` against the epoch, one panel each (matplotlib Agg).

    Args:
        rows: ``results.csv`` rows (``epoch`` and numeric columns).
        path: The PNG to write.

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    columns = [c for c in rows[0] if c != "epoch"] if rows else []
    cols = 5
    lines = max(1, math.ceil(len(columns) / cols))
    fig, axes = plt.subplots(lines, cols, figsize=(3.2 * cols, 2.6 * lines), squeeze=False)
    epochs = [int(_number(r["epoch"])) for r in rows]
    for ax, column in zip(axes.flat, columns, strict=False):
        values = [_number(r.get(column)) for r in rows]
        ax.plot(epochs, values, marker=".", linewidth=1.5)
        ax.set_title(column, fontsize=10)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(columns) :]:
        ax.axis("off")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def format_epoch_line(row: Mapping[str, Any], max_epochs: int | None) -> str:
    """One line of an epoch's val figures, e.g. ``Epoch 3/36: mAP@0.5 0.412, ...``."""
    total = f"/{max_epochs}" if max_epochs and max_epochs > 0 else ""

    def fmt(key: str) -> str:
        value = _number(row.get(key))
        return "-" if math.isnan(value) else f"{value:.4f}"

    return (
        f"Epoch {int(row['epoch']) + 1}{total}: val mAP@0.5 {fmt(MAP50)}, "
        f"mAP@0.5:0.95 {fmt(MAP)}, small/medium/large {fmt(MAP50_SMALL)}/"
        f"{fmt(MAP50_MEDIUM)}/{fmt(MAP50_LARGE)}, P {fmt(PRECISION)}, R {fmt(RECALL)}"
    )


class ResultsCallback(L.Callback):
    """Writes ``results.csv`` and ``results.png`` after each validation of a fit (global rank 0).

    Args:
        dirpath: The run folder.
        plot: Whether to redraw ``results.png`` after every epoch.
        verbose: Whether to print one line of val figures per epoch.
    """

    def __init__(self, dirpath: str | Path, plot: bool = True, verbose: bool = True) -> None:
        self.dirpath = Path(dirpath)
        self.plot = plot
        self.verbose = verbose
        self._epoch = -1
        self._sums = dict.fromkeys(TRAIN_LOSSES, 0.0)
        self._count = 0

    @property
    def csv_path(self) -> Path:
        """``<dirpath>/results.csv``."""
        return self.dirpath / RESULTS_CSV

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Starts the epoch's loss sums (kept when resuming inside the same epoch)."""
        if trainer.current_epoch != self._epoch:
            self._epoch = trainer.current_epoch
            self._sums = dict.fromkeys(TRAIN_LOSSES, 0.0)
            self._count = 0

    def on_train_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
    ) -> None:
        """Adds the batch's train losses (as logged by the module) to the epoch's sums."""
        metrics = trainer.callback_metrics
        if outputs is None or f"train/{TRAIN_LOSSES[0]}_loss" not in metrics:
            return  # a skipped (non-finite) batch
        for name in TRAIN_LOSSES:
            self._sums[name] += float(metrics[f"train/{name}_loss"])
        self._count += 1

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Appends the epoch's row (replacing an earlier row of the same epoch) and redraws."""
        if trainer.sanity_checking or trainer.state.fn != TrainerFn.FITTING:
            return
        if not trainer.is_global_zero:
            return
        row = self.epoch_row(trainer)
        rows = [r for r in read_results(self.csv_path) if int(_number(r["epoch"])) < row["epoch"]]
        rows.append({k: str(v) for k, v in row.items()})
        fields = list(dict.fromkeys(key for r in rows for key in r))
        self.dirpath.mkdir(parents=True, exist_ok=True)
        with self.csv_path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields, restval="")
            writer.writeheader()
            writer.writerows(rows)
        if self.plot:
            plot_results(rows, self.dirpath / RESULTS_PNG)
        if self.verbose:
            line = format_epoch_line(row, trainer.max_epochs)
            bar = trainer.progress_bar_callback
            if bar is not None and hasattr(bar, "print"):
                bar.print(line)
            else:
                print(line, flush=True)

    def epoch_row(self, trainer: L.Trainer) -> dict[str, Any]:
        """The row of the current epoch: ``epoch`` (from 0), losses, figures, ``lr/pg<j>``."""
        metrics = trainer.callback_metrics
        row: dict[str, Any] = {"epoch": int(trainer.current_epoch)}
        for name in TRAIN_LOSSES:
            mean = self._sums[name] / self._count if self._count else math.nan
            row[f"train/{name}_loss"] = round(mean, 6)
        for column, key in VAL_COLUMNS:
            value = float(metrics[key]) if key in metrics else -1.0
            row[column] = round(value, 6) if value >= 0 else ""  # COCO's -1: no ground truth
        for optimizer in trainer.optimizers:
            for j, group in enumerate(optimizer.param_groups):
                row[f"lr/pg{j}"] = f"{float(group['lr']):.6g}"
        return row

    def state_dict(self) -> dict[str, Any]:
        """The running epoch's loss sums (so a mid-epoch resume averages the whole epoch)."""
        return {"epoch": self._epoch, "sums": dict(self._sums), "count": self._count}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restores `state_dict`."""
        self._epoch = int(state_dict.get("epoch", -1))
        self._sums = {k: float(v) for k, v in state_dict.get("sums", {}).items()} or dict.fromkeys(
            TRAIN_LOSSES, 0.0
        )
        self._count = int(state_dict.get("count", 0))
