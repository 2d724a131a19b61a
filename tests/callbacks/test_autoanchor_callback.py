"""AutoAnchor: the fit at fit start on a real YoloZModule and the synthetic-cones data module."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
import yaml
from lightning.pytorch.loggers import Logger

from yoloz.autoanchor import check_and_fit_anchors
from yoloz.callbacks import AutoAnchor
from yoloz.callbacks.autoanchor import anchor_mode
from yoloz.checkpoint import read_anchors_yaml
from yoloz.errors import ConfigError
from yoloz.models import model_config
from yoloz.module import YoloZModule

#: This file's keywords for ``make_tiny_module`` (its defaults: yolov5_n, the cone classes, 64 px,
#: scratch_low's hyp).
SMALL = {"batch_size": 4, "nominal_batch_size": 4, "anchor_generations": 30}


@pytest.fixture
def tiny_module(make_tiny_module) -> Callable[..., YoloZModule]:
    """``make_tiny_module`` with `SMALL`; keywords replace them."""
    return functools.partial(make_tiny_module, **SMALL)


def tiny_datamodule() -> L.LightningDataModule:
    from yoloz.data.datamodule import YoloDataModule

    return YoloDataModule(
        "synthetic",
        img_size=64,
        stride=32,
        batch_size=4,
        num_workers=0,
        synthetic={"num_images": 40},
        progress=False,
    )


class RecordingLogger(Logger):
    """Keeps every ``log_metrics`` call."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: list[tuple[dict[str, float], int | None]] = []

    @property
    def name(self) -> str:
        return "recording"

    @property
    def version(self) -> int:
        return 0

    def log_hyperparams(self, params: Any, *args: Any, **kwargs: Any) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        self.calls.append((dict(metrics), step))

    def anchor_calls(self) -> list[tuple[dict[str, float], int | None]]:
        return [(m, s) for m, s in self.calls if any(k.startswith("anchors/") for k in m)]


def fit(module: YoloZModule, tmp_path, callbacks=(), **kwargs: Any) -> L.Trainer:
    args = {
        "accelerator": "cpu",
        "devices": 1,
        "max_epochs": 1,
        "limit_train_batches": 1,
        "limit_val_batches": 0,
        "num_sanity_val_steps": 0,
        "logger": False,
        "enable_checkpointing": False,
        "enable_progress_bar": False,
        "enable_model_summary": False,
        "default_root_dir": str(tmp_path),
        "callbacks": list(callbacks),
    }
    args.update(kwargs)
    ckpt_path = args.pop("ckpt_path", None)
    trainer = L.Trainer(**args)
    trainer.fit(module, datamodule=tiny_datamodule(), ckpt_path=ckpt_path, weights_only=True)
    return trainer


# ----------------------------------------------------------------------------- settings


def test_anchor_mode_follows_the_request():
    default = model_config("yolov5_n")
    assert anchor_mode(True, default) == "check"
    assert anchor_mode("check", default) == "check"
    assert anchor_mode(False, default) == "off"
    assert anchor_mode("off", default) == "off"
    assert anchor_mode("force", default) == "force"
    assert anchor_mode(True, {**default, "anchors": "auto"}) == "auto"
    assert anchor_mode(False, {**default, "anchors": "auto"}) == "auto"  # placeholders
    assert anchor_mode(True, {**default, "anchors_per_level": 5}) == "auto"
    assert anchor_mode(True, {**default, "levels": [2, 3, 4]}) == "auto"
    explicit = {**default, "levels": [2, 3, 4], "anchors": [[[1, 2]] * 3] * 3}
    assert anchor_mode(True, explicit) == "check"
    with pytest.raises(ConfigError, match="autoanchor must be"):
        anchor_mode("sometimes", default)
    with pytest.raises(ConfigError, match="autoanchor must be"):
        AutoAnchor(autoanchor="sometimes")


def test_settings_come_from_the_module_unless_given(tiny_module):
    module = tiny_module(autoanchor="force", anchor_generations=7, seed=3, anchor_init="fittest")
    assert AutoAnchor().settings(module) == {
        "mode": "force",
        "init": "fittest",
        "generations": 7,
        "seed": 3,
        "anchor_t": 4.0,
    }
    own = AutoAnchor(autoanchor=False, generations=2, seed=1).settings(module)
    assert own == {"mode": "off", "init": "fittest", "generations": 2, "seed": 1, "anchor_t": 4.0}
    assert AutoAnchor().settings(tiny_module())["init"] == "kmeans"


def test_fit_anchors_recomputes_for_auto(tiny_module):
    rng = np.random.default_rng(0)
    wh = np.concatenate([rng.normal(c, 0.1 * c, (200, 2)) for c in (4.0, 12.0, 30.0)])
    module = tiny_module(model={**model_config("yolov5_n"), "anchors": "auto"})
    anchors, report = AutoAnchor(generations=50).fit_anchors(module, np.abs(wh) + 1)
    assert anchors is not None and anchors.shape == (3, 3, 2) and anchors.dtype == np.float32
    assert report["replaced"] and report["bpr_after"] > 0.98 and report["mode"] == "auto"
    kept, report = AutoAnchor(autoanchor="off").fit_anchors(tiny_module(), np.abs(wh) + 1)
    assert kept is None and not report["replaced"] and report["mode"] == "off"


# ------------------------------------------------------------------------ through a Trainer


def test_fit_start_sets_anchors_logs_the_report_and_writes_the_file(tmp_path, tiny_module):
    module = tiny_module(model={**model_config("yolov5_n"), "anchors": "auto"})
    initial = module.model.head.anchors.detach().cpu().numpy()
    # what the fit must give: the same call on the same boxes and settings
    datamodule = tiny_datamodule()
    datamodule.setup("fit")
    expected, expected_report = check_and_fit_anchors(
        datamodule.train_box_sizes().astype(np.float64),
        initial,
        anchor_t=4.0,
        mode="auto",
        generations=30,
        seed=0,
        progress=False,
    )
    logger = RecordingLogger()
    callback = AutoAnchor(dirpath=tmp_path / "run")
    trainer = fit(module, tmp_path, [callback], logger=logger)

    assert [cb for cb in trainer.callbacks if isinstance(cb, AutoAnchor)] == [callback]
    got = module.model.head.anchors.detach().cpu()
    torch.testing.assert_close(got, torch.as_tensor(expected, dtype=torch.float32))
    assert torch.equal(module.ema.module.head.anchors, module.model.head.anchors)
    assert module.model.config["anchors"] == got.tolist()
    assert module.anchor_report == expected_report and expected_report["replaced"]
    ((metrics, step),) = logger.anchor_calls()
    assert step == 0 and metrics["anchors/bpr_after"] == expected_report["bpr_after"]
    assert metrics["anchors/replaced"] == 1.0 and "anchors/message" not in metrics

    written = yaml.safe_load((tmp_path / "run" / "anchors.yaml").read_text())
    assert written["levels"] == ["P3", "P4", "P5"] and written["strides"] == [8, 16, 32]
    assert {k: written[k] for k in expected_report} == expected_report
    np.testing.assert_allclose(read_anchors_yaml(tmp_path / "run" / "anchors.yaml"), got.numpy())

    # resumed: the checkpoint's anchors and report stay, nothing is logged, the file is rewritten
    ckpt = tmp_path / "m.ckpt"
    trainer.save_checkpoint(ckpt)
    (tmp_path / "run" / "anchors.yaml").unlink()
    resumed = tiny_module(model={**model_config("yolov5_n"), "anchors": "auto"})
    logger = RecordingLogger()
    callbacks = [AutoAnchor(dirpath=tmp_path / "run")]
    fit(resumed, tmp_path, callbacks, logger=logger, max_epochs=2, ckpt_path=ckpt)
    assert torch.equal(resumed.model.head.anchors.cpu(), got)
    assert resumed.anchor_report == expected_report and logger.anchor_calls() == []
    assert yaml.safe_load((tmp_path / "run" / "anchors.yaml").read_text()) == written


def test_a_plain_trainer_gets_the_module_autoanchor_without_a_file(tmp_path, tiny_module):
    module = tiny_module(anchor_generations=20)
    before = module.model.head.anchors.clone()
    trainer = fit(module, tmp_path)
    (declared,) = [cb for cb in trainer.callbacks if isinstance(cb, AutoAnchor)]
    assert declared.path is None and not list(tmp_path.rglob("anchors.yaml"))
    report = module.anchor_report
    assert report["mode"] == "check" and report["num_boxes"] > 0
    assert torch.equal(module.model.head.anchors, before) != report["replaced"]


def test_without_box_sizes_the_fit_is_skipped(tmp_path, tiny_module):
    module = tiny_module(model={**model_config("yolov5_n"), "anchors": "auto"})
    before = module.model.head.anchors.clone()
    datamodule = tiny_datamodule()
    datamodule.setup("fit")
    batch = next(iter(datamodule.val_dataloader()))
    batches = torch.utils.data.DataLoader([batch], batch_size=None, collate_fn=lambda b: b)
    trainer = L.Trainer(
        accelerator="cpu",
        max_epochs=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[AutoAnchor(dirpath=tmp_path)],
    )
    trainer.fit(module, train_dataloaders=batches)
    assert torch.equal(module.model.head.anchors, before) and module.anchor_report is None
    written = yaml.safe_load((tmp_path / "anchors.yaml").read_text())
    assert set(written) == {"anchors", "levels", "strides"}
