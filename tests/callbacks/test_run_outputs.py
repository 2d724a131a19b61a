"""results.csv / results.png, the resumable metrics CSV, the epoch bar and the interrupt checkpoint.

A toy LightningModule logs the keys `yoloz.module.YoloZModule` logs, so each test takes seconds.
"""

from __future__ import annotations

import csv
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from torch.utils.data import DataLoader, TensorDataset

from yoloz.callbacks import (
    CSVHistory,
    CSVLogger,
    EpochProgressBar,
    InterruptCheckpoint,
    ResultsCallback,
    plot_results,
    read_results,
)
from yoloz.callbacks.results import (
    VAL_COLUMNS,
    YOLOV5_COLUMNS,
    format_epoch_line,
    results_figure,
    with_yolov5_columns,
)
from yoloz.metrics import keys


class ToyModule(L.LightningModule):
    """Logs train/{box,obj,cls}_loss, lr/pg0 per step and val/* per epoch like YoloZModule."""

    def __init__(self, fail_at: int | None = None, error: type[BaseException] = KeyboardInterrupt):
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)
        self.fail_at = fail_at
        self.error = error

    def training_step(self, batch, batch_idx):
        if self.fail_at is not None and self.global_step == self.fail_at:
            raise self.error("stop")
        loss = self.layer(batch[0]).pow(2).mean()
        for j, name in enumerate(("box", "obj", "cls")):
            self.log(f"train/{name}_loss", float(self.global_step + j))
        self.log("train/loss", loss)
        return loss

    def validation_step(self, batch, batch_idx):
        loss = self.layer(batch[0]).pow(2).mean()
        for name in ("box", "obj", "cls"):
            self.log(f"val/{name}_loss", loss)
        epoch = float(self.current_epoch)
        self.log_dict({"val/map50": 0.1 * epoch, "val/map": 0.05 * epoch, "val/precision": 0.5})
        self.log_dict({"val/recall": 0.4, "val/map50_small": 0.2, "val/map50_medium": 0.3})
        self.log("val/map50_large", -1.0)

    def configure_optimizers(self):
        return torch.optim.SGD(self.layer.parameters(), lr=0.01)


def loader() -> DataLoader:
    return DataLoader(TensorDataset(torch.randn(8, 2)), batch_size=2)


def fit(tmp_path: Path, module: L.LightningModule, epochs: int, ckpt_path=None) -> L.Trainer:
    trainer = L.Trainer(
        max_epochs=epochs,
        accelerator="cpu",
        logger=CSVLogger(save_dir=tmp_path, name="", version=""),
        callbacks=[
            ResultsCallback(tmp_path),
            CSVHistory(),
            InterruptCheckpoint(tmp_path),
            ModelCheckpoint(dirpath=tmp_path, filename="last", enable_version_counter=False),
        ],
        log_every_n_steps=1,
        enable_progress_bar=False,
        enable_model_summary=False,
        num_sanity_val_steps=0,
    )
    trainer.fit(module, loader(), loader(), ckpt_path=ckpt_path)
    return trainer


def metric_rows(tmp_path: Path) -> list[dict[str, str]]:
    return list(csv.DictReader((tmp_path / "metrics.csv").open()))


def test_results_csv_png_and_resume_keep_every_row_once(tmp_path, capsys):
    fit(tmp_path, ToyModule(), epochs=2)
    rows = read_results(tmp_path / "results.csv")
    assert [r["epoch"] for r in rows] == ["0", "1"]
    assert float(rows[0]["train/box_loss"]) == pytest.approx(1.5)  # mean of steps 0..3
    assert float(rows[1]["train/cls_loss"]) == pytest.approx(7.5)  # mean of 6..9
    assert rows[1]["map50"] == "0.1" and rows[0]["map50_large"] == ""  # COCO's -1: empty
    assert rows[0]["lr/pg0"] == "0.01" and (tmp_path / "results.png").stat().st_size > 0
    assert rows[1]["metrics/mAP_0.5"] == "0.1" and rows[1]["metrics/mAP_0.5:0.95"] == "0.05"
    assert rows[0]["x/lr0"] == "0.01" and rows[0]["x/lr1"] == ""  # the toy has one group
    assert "Epoch 2/2: val mAP@0.5 0.1000" in capsys.readouterr().out
    before = metric_rows(tmp_path)

    fit(tmp_path, ToyModule(), epochs=3, ckpt_path=tmp_path / "last.ckpt")
    after = metric_rows(tmp_path)
    assert after[: len(before)] == before
    steps = [r["step"] for r in after if r.get("train/loss")]
    assert len(steps) == len(set(steps)) == 12
    assert [r["epoch"] for r in after if r.get("val/map50")] == ["0", "1", "2"]
    assert [r["epoch"] for r in read_results(tmp_path / "results.csv")] == ["0", "1", "2"]


def test_a_fresh_run_in_a_used_folder_starts_a_new_metrics_csv(tmp_path):
    (tmp_path / "metrics.csv").write_text("epoch,step,old\n0,0,1\n")
    fit(tmp_path, ToyModule(), epochs=1)
    rows = metric_rows(tmp_path)
    assert "old" not in rows[0] and len([r for r in rows if r.get("train/loss")]) == 4


def test_interrupt_saves_a_resumable_checkpoint_and_mid_epoch_sums_survive(tmp_path):
    with pytest.raises(SystemExit):  # Lightning exits after a KeyboardInterrupt
        fit(tmp_path, ToyModule(fail_at=2), epochs=2)
    ckpt = torch.load(tmp_path / "last.ckpt", weights_only=True)
    assert ckpt["global_step"] == 2 and ckpt["epoch"] == 0
    trainer = fit(tmp_path, ToyModule(), epochs=2, ckpt_path=tmp_path / "last.ckpt")
    assert trainer.global_step == 8
    rows = read_results(tmp_path / "results.csv")
    assert [r["epoch"] for r in rows] == ["0", "1"]
    assert float(rows[0]["train/box_loss"]) == pytest.approx(1.5)  # steps 0, 1 before the stop
    steps = [r["step"] for r in metric_rows(tmp_path) if r.get("train/loss")]
    assert len(steps) == len(set(steps)) == 8


def test_other_errors_save_no_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="stop"):
        fit(tmp_path, ToyModule(fail_at=2, error=ValueError), epochs=1)
    assert not (tmp_path / "last.ckpt").exists()


def test_epoch_bar_counts_from_one_out_of_max_epochs(tmp_path):
    bar = EpochProgressBar()
    trainer = L.Trainer(
        max_epochs=3,
        callbacks=[bar],
        logger=False,
        enable_checkpointing=False,
        default_root_dir=tmp_path,
        limit_train_batches=1,
        limit_val_batches=0,
    )
    trainer.fit(ToyModule(), loader())
    assert bar.train_progress_bar.desc.startswith("Epoch 3/3")


def test_plot_and_line_helpers(tmp_path):
    rows = [{"epoch": "0", "map50": "0.5", "map": ""}, {"epoch": "1", "map50": "0.6", "map": "0.3"}]
    assert plot_results(rows, tmp_path / "r.png").stat().st_size > 0
    line = format_epoch_line(rows[0], 10)
    assert line.startswith("Epoch 1/10: val mAP@0.5 0.5000, mAP@0.5:0.95 -")


def test_run_checkpoint_warns_only_about_earlier_checkpoints(tmp_path, recwarn):
    from yoloz.callbacks import RunCheckpoint

    (tmp_path / ".hydra").mkdir()
    (tmp_path / "config.yaml").write_text("a: 1\n")

    def run(ckpt_path=None):
        trainer = L.Trainer(
            max_epochs=1,
            default_root_dir=tmp_path,
            logger=False,
            callbacks=[RunCheckpoint(dirpath=tmp_path, filename="last")],
            limit_val_batches=0,
            enable_progress_bar=False,
        )
        trainer.fit(ToyModule(), loader(), ckpt_path=ckpt_path)

    def warned() -> list[str]:
        return [
            str(w.message)
            for w in recwarn
            if "exists and is not empty" in str(w.message) or "already holds" in str(w.message)
        ]

    run()
    assert not warned()
    assert RunCheckpoint(dirpath=tmp_path).state_key.startswith("ModelCheckpoint{")
    run(ckpt_path=tmp_path / "last.ckpt")  # a resume: no warning
    assert not warned()
    run()  # a fresh run over an earlier one's checkpoint
    assert any("already holds last.ckpt" in w for w in warned())


def test_labels_plot_stays_bounded_at_80_classes(tmp_path):
    import numpy as np
    from PIL import Image

    from yoloz.data.stats import SplitStats, plot_labels

    rng = np.random.default_rng(0)
    xywh = rng.uniform(0.05, 0.5, size=(500, 4)).astype(np.float32)
    stats = SplitStats("train", 20, rng.integers(0, 80, 500), xywh, xywh[:, 2:] * 640)
    path = plot_labels(stats, [f"class{i}" for i in range(80)], tmp_path / "labels.png")
    assert Image.open(path).size == (900, 700)


def test_confusion_matrix_stays_bounded_and_quick_at_80_classes(tmp_path):
    import time

    import numpy as np
    from PIL import Image

    from yoloz.callbacks import plot_confusion_matrix

    counts = np.random.default_rng(0).integers(0, 50, size=(81, 81))
    start = time.perf_counter()
    path = plot_confusion_matrix(counts, [f"class{i}" for i in range(80)], tmp_path / "cm.png")
    assert time.perf_counter() - start < 15
    width, height = Image.open(path).size
    assert width <= 14 * 120 and height <= 12 * 120


def test_batch_mosaic_tiles_the_batch_and_draws_its_boxes():
    import numpy as np

    from yoloz.callbacks import batch_mosaic

    images = torch.zeros(5, 3, 64, 96, dtype=torch.uint8)
    targets = torch.tensor([[0, 1, 0.5, 0.5, 0.5, 0.5], [4, 0, 0.25, 0.25, 0.2, 0.2]])
    mosaic = batch_mosaic(images, targets, ["a", "b"])
    assert mosaic.shape == (2 * 64, 3 * 96, 3) and mosaic.dtype == np.uint8
    assert mosaic[:64, :96].any() and mosaic[64:, 96:].any()  # boxes in tiles 0 and 4
    assert not mosaic[:64, 96:192].any()  # tile 1 has no box
    big = batch_mosaic(torch.zeros(16, 3, 640, 640, dtype=torch.uint8), None, ["a"])
    assert max(big.shape) <= 1280


YOLOV5_HEADER = (
    "epoch,train/box_loss,train/obj_loss,train/cls_loss,metrics/precision,metrics/recall,"
    "metrics/mAP_0.5,metrics/mAP_0.5:0.95,val/box_loss,val/obj_loss,val/cls_loss,x/lr0,x/lr1,x/lr2"
)  # YOLOv5's train.py / utils/loggers: its keys after "epoch", in its order


def test_results_csv_starts_with_yolov5_columns_then_ours(tmp_path):
    fit(tmp_path, ToyModule(), epochs=1)
    header = (tmp_path / "results.csv").read_text().splitlines()[0].split(",")
    assert ",".join(header[:14]) == YOLOV5_HEADER
    assert header[14:] == [
        "precision", "recall", "map50", "map", "map50_small", "map50_medium", "map50_large",
        "lr/pg0",
    ]  # fmt: skip
    row = read_results(tmp_path / "results.csv")[0]
    for theirs, ours in YOLOV5_COLUMNS.items():
        assert row[theirs] == row.get(ours, ""), theirs


def test_rows_of_the_earlier_layout_get_yolov5_columns():
    old = {"epoch": "3", "train/box_loss": "0.5", "precision": "0.7", "map50": "0.4", "lr/pg2": "1"}
    row = with_yolov5_columns(old)
    assert ",".join(row)[: len(YOLOV5_HEADER)] == YOLOV5_HEADER
    assert row["metrics/precision"] == "0.7" and row["metrics/mAP_0.5"] == "0.4"
    assert row["x/lr2"] == "1" and row["x/lr0"] == "" and row["map50"] == "0.4"
    assert with_yolov5_columns(row) == row


def _panels(figure) -> dict[str, object]:
    return {ax.get_title(): ax for ax in figure.axes if ax.get_title()}


def test_results_png_says_when_a_size_bin_has_no_objects():
    rows = [
        with_yolov5_columns(
            {"epoch": str(e), "map50": str(0.1 * e), "map50_small": "0.2", "map50_large": ""}
        )
        for e in range(3)
    ]
    figure = results_figure(rows)
    try:
        panels = _panels(figure)
        large, small = panels["map50_large"], panels["map50_small"]
        assert not large.lines and [t.get_text() for t in large.texts] == ["no objects in this bin"]
        assert len(small.lines) == 1 and not small.texts
        assert [t.get_text() for t in panels["x/lr0"].texts] == ["no values"]
        assert len(panels["metrics/mAP_0.5"].lines) == 1
        assert "map50" not in panels and "lr/pg0" not in panels  # aliases drawn once
    finally:
        import matplotlib.pyplot as plt

        plt.close(figure)


def test_results_csv_columns_are_the_logged_metric_keys():
    assert [column for column, _ in VAL_COLUMNS] == [
        "val/box_loss", "val/obj_loss", "val/cls_loss", "precision", "recall", "map50", "map",
        "map50_small", "map50_medium", "map50_large",
    ]  # fmt: skip
    metrics = [(column, logged) for column, logged in VAL_COLUMNS if "loss" not in column]
    published = {keys.PRECISION, keys.RECALL, keys.MAP50, keys.MAP, *keys.MAP50_BY_SIZE}
    assert {column for column, _ in metrics} == published
    assert all(logged == f"val/{column}" for column, logged in metrics)
