import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import hydra
import lightning as L
import pytest
import yaml

from yoloz.callbacks import SizeBinnedMAPCallback
from yoloz.module import YoloZModule
from yoloz.tasks.api import compose_config

#: This file's additions to ``tiny_overrides``.
EXTRA = [
    # 33 images split 21:5:7: odd val and test splits, which a padded DistributedSampler over
    # 2 processes would round up to 6 and 8 by repeating an image.
    "data.synthetic.num_images=33",
    # The same eval batches in 1 and 2 processes (batch losses are batch means).
    "+data.val_batch_size=2",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "latency.num_images=2",
    "latency.warmup=0",
]


def last_val_row(path: Path) -> dict[str, float]:
    rows = [r for r in csv.DictReader(path.open()) if r.get("val/map50") not in (None, "")]
    return {k: float(v) for k, v in rows[-1].items() if k.startswith("val/") and v != ""}


def test_ddp_on_cpu_validates_like_one_process(tmp_path, tiny_overrides):
    """2 gloo processes evaluate every val/test image once: metrics equal one process's."""
    tiny = [*tiny_overrides, *EXTRA]
    run_dir = tmp_path / "ddp"
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    args = [*tiny, "trainer=ddp", "trainer.accelerator=cpu", "trainer.devices=2"]
    proc = subprocess.run(
        [sys.executable, "-m", "yoloz.cli.train", *args, f"hydra.run.dir={run_dir}"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    config = yaml.safe_load((run_dir / "config.yaml").read_text())
    assert config["trainer"]["devices"] == 2 and config["batch_size"] == 4
    ddp = last_val_row(run_dir / "metrics.csv")
    results = json.loads((run_dir / "results.json").read_text())  # test after fit, 2 processes
    assert "map50" in results["metrics"] and results["model"] == "yolov5_n"

    # the same weights, validated and tested in one process on the same data
    cfg = compose_config(tiny, tmp_path / "single")
    module = YoloZModule.load_from_checkpoint(run_dir / "best.ckpt")
    stride = module.eval_model.size_divisibility
    datamodule = hydra.utils.instantiate(cfg.data, batch_size=4, stride=stride)
    map_callback = SizeBinnedMAPCallback(print_table=False)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        callbacks=[map_callback],
    )
    single = {
        k: float(v) for k, v in trainer.validate(module, datamodule, verbose=False)[0].items()
    }
    assert len(datamodule.split_index("val").image_files) % 2 == 1
    for key in ("val/map50", "val/map", "val/map50_small", "val/loss", "val/box_loss"):
        assert single[key] == pytest.approx(ddp[key], rel=1e-5, abs=1e-6), key

    tested = trainer.test(module, datamodule, verbose=False)[0]
    assert len(datamodule.split_index("test").image_files) % 2 == 1
    expected = map_callback.plain_results("test")
    got = results["metrics"]
    assert got["confusion_matrix"] == expected["confusion_matrix"]  # counts: any repeat shows
    assert {c: v["num_gt"] for c, v in got["per_class"].items()} == {
        c: v["num_gt"] for c, v in expected["per_class"].items()
    }
    for key in ("map50", "map", "map50_small", "recall"):
        assert got[key] == pytest.approx(expected[key], rel=1e-5, abs=1e-6), key
    for key in ("loss", "box_loss", "obj_loss"):
        assert got[key] == pytest.approx(float(tested[f"test/{key}"]), rel=1e-5), key
