"""``save_period`` (YOLOv5's ``--save-period``): ``epoch<E>.ckpt`` every N epochs, all kept."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from yoloz.config import compose
from yoloz.loading import load_module
from yoloz.plain import to_plain
from yoloz.provenance import training_fingerprint
from yoloz.tasks.train import period_checkpoint


@pytest.mark.parametrize("period", [-1, 0])
def test_off_adds_no_checkpoint(tmp_path, period):
    assert period_checkpoint(tmp_path, period) is None


def test_the_checkpoint_keeps_every_file_of_its_period(tmp_path):
    callback = period_checkpoint(tmp_path, 3)
    assert callback.dirpath == str(tmp_path) and callback.filename == "epoch{epoch}"
    assert callback.save_top_k == -1 and callback.monitor is None
    assert callback._every_n_epochs == 3


def test_the_period_is_not_part_of_the_fingerprint():
    def config(*overrides: str) -> dict:
        return to_plain(compose("train", ["experiment=none", "paths.output_dir=/x", *overrides]))

    assert config()["save_period"] == -1
    assert training_fingerprint(config("save_period=5")) == training_fingerprint(config())


def test_a_two_epoch_run_leaves_epoch0_and_epoch1(tmp_path, tiny_overrides):
    from yoloz.tasks.api import train_from_overrides

    run = train_from_overrides(
        [
            *tiny_overrides,
            "save_period=1",
            "data.synthetic.num_images=12",
            "data.synthetic.width=320",
            "data.synthetic.height=192",
            "trainer.max_epochs=2",
            "trainer.limit_train_batches=2",
            "logger=none",
            "test_after_fit=false",
            "data.persistent_workers=false",
        ],
        output_dir=tmp_path,
    )
    run_dir = Path(run["run_dir"])
    assert sorted(p.name for p in run_dir.glob("epoch*.ckpt")) == ["epoch0.ckpt", "epoch1.ckpt"]
    steps = []
    for epoch in (0, 1):
        path = run_dir / f"epoch{epoch}.ckpt"
        module = load_module(path)
        assert module.hparams.model["name"] == "yolov5_n"
        stored = torch.load(path, weights_only=True)
        assert stored["epoch"] == epoch
        steps.append(stored["global_step"])
    assert steps == [2, 4]  # each file holds the weights after its epoch
    assert (run_dir / "best.ckpt").is_file() and (run_dir / "last.ckpt").is_file()
