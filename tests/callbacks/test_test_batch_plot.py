from types import SimpleNamespace

import cv2
import lightning as L
import pytest
import torch

from yoloz.callbacks import TestBatchPlot
from yoloz.callbacks.run_plots import prediction_rows


def test_predictions_above_conf_become_rows_in_the_input_frame():
    meta = [{"ratio": (0.5, 0.5), "pad": (0.0, 8.0)}, {"ratio": (1.0, 1.0), "pad": (0.0, 0.0)}]
    preds = [
        {  # one box in original pixels (0, 0, 64, 32) -> input (0, 8, 32, 24)
            "boxes": torch.tensor([[0.0, 0.0, 64.0, 32.0], [0.0, 0.0, 2.0, 2.0]]),
            "scores": torch.tensor([0.9, 0.2]),
            "labels": torch.tensor([1, 0]),
        },
        {"boxes": torch.zeros(0, 4), "scores": torch.zeros(0), "labels": torch.zeros(0)},
    ]
    rows = prediction_rows(preds, meta, width=32, height=32, conf=0.25)
    assert rows.shape == (1, 7)
    assert rows[0].tolist() == pytest.approx([0, 1, 0.5, 0.5, 1.0, 0.5, 0.9])


def test_first_three_test_batches_are_drawn(tmp_path, tiny_module_class, tiny_loader):
    plot = TestBatchPlot(tmp_path, max_images=16)
    trainer = L.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[plot],
    )
    trainer.test(tiny_module_class(), tiny_loader(16), verbose=False)  # 4 batches of 4
    names = sorted(p.name for p in plot.paths)
    assert names == sorted(
        f"val_batch{i}_{kind}.jpg" for i in range(3) for kind in ("labels", "pred")
    )
    image = cv2.imread(str(tmp_path / "val_batch0_pred.jpg"))
    assert image.shape == (128, 128, 3)  # 4 images of 64 px in a 2 x 2 mosaic


def test_mosaic_is_bounded(tmp_path):
    plot = TestBatchPlot(tmp_path, num_batches=1)
    images = torch.zeros(32, 3, 640, 640, dtype=torch.uint8)
    meta = [{"ratio": (1.0, 1.0), "pad": (0.0, 0.0)}] * 32
    preds = [{"boxes": torch.zeros(0, 4), "scores": torch.zeros(0), "labels": torch.zeros(0)}]
    batch = {"images": images, "targets": torch.zeros(0, 6), "meta": meta}
    trainer = SimpleNamespace(is_global_zero=True)
    module = SimpleNamespace(hparams={"class_names": ["a"]})
    plot.on_test_batch_end(trainer, module, {"preds": preds * 32}, batch, 0)
    for path in plot.paths:
        assert max(cv2.imread(str(path)).shape[:2]) <= 1280
