"""Per-epoch ``results.csv`` and ``results.png`` in the run folder, and one printed line an epoch.

`ResultsCallback` writes one row per validated epoch: the epoch's mean train losses, the val
losses, precision and recall at the best-F1 confidence, mAP@0.5, mAP@0.5:0.95, mAP@0.5 by
object size and the learning rate of each parameter group. The train sums travel in the
checkpoint, so a run resumed mid-epoch still averages over the whole epoch; a resumed run
replaces the rows of the epochs it runs again, so each epoch is in the file once. Empty cells:
not computed (COCO's -1, e.g. no large boxes).

The first columns are YOLOv5's, with its names and in its order (`YOLOV5_COLUMNS`), so scripts
written for YOLOv5's ``results.csv`` read ours::

    epoch, train/box_loss, train/obj_loss, train/cls_loss, metrics/precision, metrics/recall,
    metrics/mAP_0.5, metrics/mAP_0.5:0.95, val/box_loss, val/obj_loss, val/cls_loss,
    x/lr0, x/lr1, x/lr2

(``x/lr<j>``: parameter group j, bias / weight / norm as in YOLOv5; empty for a group the
optimiser lacks.) Ours follow: ``precision``, ``recall``, ``map50``, ``map`` (the same figures
under their metric keys, `yoloz.metrics.keys`), ``map50_small``, ``map50_medium``,
``map50_large`` and ``lr/pg<j>`` for every group, then one column per key of the registered
metrics validation ran (``metrics: [...]``; the keys the mAP callback's metrics publish,
`yoloz.metrics.keys.MetricKey`). `plot_results` draws each figure once.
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
    MetricKey,
)
from yoloz.registry import CALLBACKS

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
#: How many parameter groups have a YOLOv5 column (``x/lr0..2``: bias, weight, norm).
YOLOV5_LR_GROUPS = 3
#: YOLOv5's ``results.csv`` columns after ``epoch``, in its order, each with our column of the
#: same figure (the losses have one name in both).
YOLOV5_COLUMNS: dict[str, str] = {
    **{f"train/{name}_loss": f"train/{name}_loss" for name in TRAIN_LOSSES},
    "metrics/precision": PRECISION,
    "metrics/recall": RECALL,
    "metrics/mAP_0.5": MAP50,
    "metrics/mAP_0.5:0.95": MAP,
    **{f"val/{name}_loss": f"val/{name}_loss" for name in TRAIN_LOSSES},
    **{f"x/lr{j}": f"lr/pg{j}" for j in range(YOLOV5_LR_GROUPS)},
}
#: Our columns that repeat a YOLOv5 column under another name (drawn once, as YOLOv5's).
ALIASES = {ours: theirs for theirs, ours in YOLOV5_COLUMNS.items() if ours != theirs}
#: Columns whose figure is that of one object-size bin.
SIZE_BIN_COLUMNS = frozenset(MAP50_BY_SIZE)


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


def with_yolov5_columns(row: Mapping[str, Any]) -> dict[str, Any]:
    """A row with YOLOv5's columns first (`YOLOV5_COLUMNS`), then the rest in its order.

    A YOLOv5 column the row lacks takes our column of the same figure (rows written before
    the YOLOv5 names existed), else stays empty.
    """
    first: dict[str, Any] = {"epoch": row.get("epoch", "")}
    for theirs, ours in YOLOV5_COLUMNS.items():
        value = row.get(theirs, "")
        first[theirs] = row.get(ours, "") if value in ("", None) else value
    return {**first, **{key: value for key, value in row.items() if key not in first}}


def plotted_columns(columns: Sequence[str]) -> list[str]:
    """The columns `plot_results` draws: all but ``epoch`` and the aliases of shown columns."""
    shown = set(columns)
    return [c for c in columns if c != "epoch" and ALIASES.get(c) not in shown]


def results_figure(rows: Sequence[Mapping[str, Any]]) -> Any:
    """The figure of `plot_results`: one panel per plotted column against the epoch.

    A column without any value (a size bin without objects in the val split: COCO's -1 in
    every epoch) gets a panel that says so instead of an empty plot.

    Args:
        rows: ``results.csv`` rows (``epoch`` and numeric columns).

    Returns:
        A matplotlib ``Figure`` (the Agg backend's; close it after use).
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    columns = plotted_columns(list(rows[0])) if rows else []
    cols = 5
    lines = max(1, math.ceil(len(columns) / cols))
    fig, axes = plt.subplots(lines, cols, figsize=(3.2 * cols, 2.6 * lines), squeeze=False)
    epochs = [int(_number(r["epoch"])) for r in rows]
    for ax, column in zip(axes.flat, columns, strict=False):
        values = [_number(r.get(column)) for r in rows]
        ax.set_title(column, fontsize=10)
        if all(math.isnan(v) for v in values):
            _no_values(ax, column)
            continue
        ax.plot(epochs, values, marker=".", linewidth=1.5)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(columns) :]:
        ax.axis("off")
    fig.tight_layout()
    return fig


def _no_values(ax: Any, column: str) -> None:
    """Writes in an empty panel why it is empty."""
    text = "no objects in this bin" if column in SIZE_BIN_COLUMNS else "no values"
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_results(rows: Sequence[Mapping[str, Any]], path: str | Path) -> Path:
    """Draws ``rows`` as `results_figure` into a PNG (matplotlib Agg).

    Args:
        rows: ``results.csv`` rows (``epoch`` and numeric columns).
        path: The PNG to write.

    Returns:
        ``path``.
    """
    import matplotlib.pyplot as plt

    fig = results_figure(rows)
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def validated_metric_keys(trainer: L.Trainer) -> tuple[MetricKey, ...]:
    """The keys of the registered metrics whose ``val/<key>`` the trainer's callbacks logged.

    The keys come from the callbacks that run metrics (their ``metric_keys``: the size-binned
    mAP callback's), so a metric's column needs no entry here.
    """
    logged = trainer.callback_metrics
    keys = (key for c in trainer.callbacks for key in getattr(c, "metric_keys", ()))
    found = {key.name: key for key in keys if f"val/{key.name}" in logged}
    return tuple(found.values())


def format_epoch_line(
    row: Mapping[str, Any], max_epochs: int | None, keys: Sequence[MetricKey] = ()
) -> str:
    """One line of an epoch's val figures, e.g. ``Epoch 3/36: mAP@0.5 0.412, ...``.

    ``keys``: the registered metrics' keys of the row; those with a header follow the rest.
    """
    total = f"/{max_epochs}" if max_epochs and max_epochs > 0 else ""

    def fmt(key: str) -> str:
        value = _number(row.get(key))
        return "-" if math.isnan(value) else f"{value:.4f}"

    extra = "".join(f", {key.header} {fmt(key.name)}" for key in keys if key.header is not None)
    return (
        f"Epoch {int(row['epoch']) + 1}{total}: val mAP@0.5 {fmt(MAP50)}, "
        f"mAP@0.5:0.95 {fmt(MAP)}, small/medium/large {fmt(MAP50_SMALL)}/"
        f"{fmt(MAP50_MEDIUM)}/{fmt(MAP50_LARGE)}, P {fmt(PRECISION)}, R {fmt(RECALL)}{extra}"
    )


@CALLBACKS.register("results")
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
        rows = [with_yolov5_columns(r) for r in rows]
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
            line = format_epoch_line(row, trainer.max_epochs, validated_metric_keys(trainer))
            bar = trainer.progress_bar_callback
            if bar is not None and hasattr(bar, "print"):
                bar.print(line)
            else:
                print(line, flush=True)

    def epoch_row(self, trainer: L.Trainer) -> dict[str, Any]:
        """The row of the current epoch, YOLOv5's columns first (`with_yolov5_columns`).

        ``epoch`` (from 0), losses, figures, ``lr/pg<j>``, the registered metrics' figures
        (`validated_metric_keys`).
        """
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
        for key in validated_metric_keys(trainer):  # logged, so scalar
            row[key.name] = round(float(metrics[f"val/{key.name}"]), 6)
        return with_yolov5_columns(row)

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
