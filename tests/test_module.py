import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from yoloz.checkpoint import read_anchors_yaml, write_anchors_yaml
from yoloz.errors import CheckpointError, ConfigError
from yoloz.models import model_config
from yoloz.module import NonFiniteLossError, YoloZModule
from yoloz.plain import to_plain
from yoloz.schema import complete_hyp

#: The default recipe (YOLOv5's hyp.scratch-low, checked in tests/data/test_datamodule.py).
HYP = complete_hyp({})


# ------------------------------------------------------------------------------ module basics


def test_hparams_are_plain_and_model_is_built(make_tiny_module):
    from omegaconf import OmegaConf

    module = make_tiny_module(hyp=OmegaConf.create(HYP))
    assert isinstance(module.hparams.hyp, dict)
    assert module.hparams.model["name"] == "yolov5_n"
    assert module.model.num_classes == 4
    assert module.ema is not None and module.eval_model is module.ema.module
    assert not any(p.requires_grad for p in module.ema.parameters())
    for value in module.hparams.values():
        assert not isinstance(value, torch.nn.Module)


def test_loss_gains_scaled_per_model(make_tiny_module):
    module = make_tiny_module(img_size=320)
    loss = module.build_loss()
    assert loss.box_gain == pytest.approx(0.05)
    assert loss.cls_gain == pytest.approx(0.5 * 4 / 80)
    assert loss.obj_gain == pytest.approx((320 / 640) ** 2)
    module4 = make_tiny_module(model={**model_config("yolov5_n"), "levels": [2, 3, 4, 5]})
    loss4 = module4.build_loss()
    assert loss4.box_gain == pytest.approx(0.05 * 3 / 4)


def test_ema_update_follows_the_ramp(make_tiny_module):
    module = make_tiny_module()
    name = next(n for n, v in module.model.state_dict().items() if v.dtype.is_floating_point)
    before = module.ema.module.state_dict()[name].clone()
    with torch.no_grad():
        module.model.state_dict()[name].add_(1.0)
    module.update_ema()
    decay = 0.9999 * (1 - math.exp(-1 / 2000))
    expected = before * decay + (before + 1.0) * (1 - decay)
    assert torch.allclose(module.ema.module.state_dict()[name], expected, atol=1e-6)
    assert int(module.ema.updates) == 1


def test_autoanchor_setting_is_validated(make_tiny_module):
    assert make_tiny_module(autoanchor="force").hparams.autoanchor == "force"
    with pytest.raises(ConfigError, match="autoanchor must be"):
        make_tiny_module(autoanchor="sometimes")


def test_set_anchors_updates_model_ema_and_loss(tmp_path, make_tiny_module):
    module = make_tiny_module()
    module._loss()
    anchors = module.model.head.anchors.detach().clone() * 1.5
    module.set_anchors(anchors)
    assert torch.equal(module.model.head.anchors, anchors)
    assert torch.equal(module.ema.module.head.anchors, anchors)
    assert module.loss_fn is None and torch.equal(module._loss().anchors, anchors)
    module.anchor_report = {"mode": "force", "bpr_after": 1.0}
    write_anchors_yaml(
        tmp_path / "anchors.yaml",
        module.model.head.anchors,
        levels=list(module.model.levels),
        strides=[int(s) for s in module.model.strides],
        report=module.anchor_report,
    )
    written = yaml.safe_load((tmp_path / "anchors.yaml").read_text())
    assert written["levels"] == ["P3", "P4", "P5"] and written["strides"] == [8, 16, 32]
    assert written["mode"] == "force" and written["bpr_after"] == 1.0
    np.testing.assert_allclose(read_anchors_yaml(tmp_path / "anchors.yaml"), anchors.numpy())


def test_module_declares_autoanchor_only_when_the_trainer_has_none(tmp_path, make_tiny_module):
    from yoloz.callbacks import AutoAnchor

    module = make_tiny_module()
    module.trainer = tiny_trainer(tmp_path)
    (declared,) = module.configure_callbacks()
    assert isinstance(declared, AutoAnchor) and declared.path is None
    module.trainer = tiny_trainer(tmp_path, [AutoAnchor(dirpath=tmp_path)])
    assert module.configure_callbacks() == []


# ------------------------------------------------------------------------------ checkpoints


def save_plain_checkpoint(module: YoloZModule, path: Path) -> None:
    torch.save(
        {"state_dict": module.state_dict(), "hyper_parameters": to_plain(dict(module.hparams))},
        path,
    )


def test_load_from_checkpoint_round_trip(tmp_path, make_tiny_module):
    module = make_tiny_module()
    with torch.no_grad():
        module.ema.module.head.anchors.mul_(1.5)
    path = tmp_path / "m.ckpt"
    save_plain_checkpoint(module, path)
    loaded = YoloZModule.load_from_checkpoint(path)
    x = torch.rand(1, 3, 64, 64)
    module.eval()
    assert torch.allclose(loaded(x), module(x), atol=1e-5)
    assert torch.equal(loaded.ema.module.head.anchors, module.ema.module.head.anchors)


class _Payload:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def test_malicious_pickle_is_not_executed(tmp_path, make_tiny_module):
    marker = tmp_path / "marker.txt"
    module = make_tiny_module()
    path = tmp_path / "evil.ckpt"
    torch.save(
        {
            "state_dict": module.state_dict(),
            "hyper_parameters": to_plain(dict(module.hparams)),
            "payload": _Payload(marker),
        },
        path,
    )
    assert zipfile.is_zipfile(path)
    with pytest.raises(CheckpointError, match="refused"):
        YoloZModule.load_from_checkpoint(path)
    assert not marker.exists()
    # the unsafe loader would run it: proves the payload is live
    torch.load(path, weights_only=False)
    assert marker.read_text() == "pwned"


def test_nonfinite_losses_skip_then_stop(make_tiny_module):
    module = make_tiny_module(max_nonfinite_steps=3)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        module._skip_nonfinite(torch.tensor(float("nan")), None)
        module._skip_nonfinite(torch.tensor(float("inf")), None)
    with (
        pytest.raises(NonFiniteLossError, match="3 batches in a row"),
        pytest.warns(RuntimeWarning),
    ):
        module._skip_nonfinite(torch.tensor(float("nan")), None)


# ------------------------------------------------------------------ training through a Trainer


def tiny_datamodule(tmp_path, batch_size=4, **kwargs):
    from yoloz.data.datamodule import YoloDataModule

    return YoloDataModule(
        "synthetic",
        img_size=64,
        stride=32,
        batch_size=batch_size,
        num_workers=0,
        synthetic={"num_images": 40},
        progress=False,
        **kwargs,
    )


def tiny_trainer(tmp_path, callbacks=(), **kwargs):
    import lightning as L

    args = {
        "accelerator": "cpu",
        "devices": 1,
        "max_epochs": 1,
        "logger": False,
        "enable_checkpointing": False,
        "enable_progress_bar": False,
        "enable_model_summary": False,
        "num_sanity_val_steps": 0,
        "limit_val_batches": 0,
        "default_root_dir": str(tmp_path),
        "callbacks": list(callbacks),
    }
    args.update(kwargs)
    return L.Trainer(**args)


class RecordOptimiser:
    """Records lr, momentum, accumulate and the optimiser step count at every batch."""

    def __init__(self):
        import lightning as L

        records = self.records = []

        class _Recorder(L.Callback):
            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
                records.append({"step_before": trainer.global_step})

            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                groups = pl_module.optimizers().optimizer.param_groups
                records[-1].update(
                    lrs=[g["lr"] for g in groups],
                    momentum=groups[0]["momentum"],
                    step_after=trainer.global_step,
                )

        self.callback = _Recorder()


def test_optimizer_groups_warmup_and_accumulation_via_the_module(tmp_path, make_tiny_module):
    from yoloz.optim import hyp_lr_lambda, warmup_values

    module = make_tiny_module(batch_size=4, nominal_batch_size=8, warmup_min_iters=4, img_size=64)
    optimizer = module.configure_optimizers()
    assert [g["name"] for g in optimizer.param_groups] == ["bias", "weight", "norm"]
    decays = [g["weight_decay"] for g in optimizer.param_groups]
    assert decays == [0, pytest.approx(0.0005 * 4 * 2 / 8), 0]
    assert isinstance(optimizer, torch.optim.SGD) and optimizer.defaults["nesterov"]
    n_params = sum(len(g["params"]) for g in optimizer.param_groups)
    assert n_params == len([p for p in module.model.parameters() if p.requires_grad])

    recorder = RecordOptimiser()
    trainer = tiny_trainer(tmp_path, [recorder.callback], max_epochs=2, limit_train_batches=5)
    trainer.fit(module, datamodule=tiny_datamodule(tmp_path))
    records = recorder.records
    assert len(records) == 10
    hyp = complete_hyp(HYP)
    lf = hyp_lr_lambda(hyp, 2)
    nw = max(round(3.0 * 5), 4)  # warmup_epochs * batches per epoch
    last_step_iteration = -1
    for i, rec in enumerate(records):
        epoch = i // 5
        expected = warmup_values(i, epoch, nw, hyp, lf, batch_size=4, nominal_batch=8)
        assert rec["lrs"] == pytest.approx(expected.lrs), i
        assert rec["momentum"] == pytest.approx(expected.momentum), i
        stepped = rec["step_after"] - rec["step_before"]
        assert stepped == int(i - last_step_iteration >= expected.accumulate), i
        if stepped:
            last_step_iteration = i
    assert int(module.ema.updates) == trainer.global_step


@pytest.mark.numerics
def test_tiny_training_run_lowers_the_loss(tmp_path, make_tiny_module):
    import lightning as L

    L.seed_everything(0)
    hyp = {**HYP, "warmup_epochs": 0.0, "lr0": 0.02}
    module = make_tiny_module(
        hyp=hyp, batch_size=4, nominal_batch_size=4, ema_decay=0.0, autoanchor=False
    )
    datamodule = tiny_datamodule(tmp_path)
    datamodule.setup("fit")
    batch = next(iter(datamodule.val_dataloader()))  # 4 images, no augmentation

    def loss_now() -> float:
        module.model.train()
        with torch.no_grad():
            raw = module.model(batch["images"].float() / 255)
            return float(module._loss()(raw, batch["targets"])[0])

    before = loss_now()
    trainer = tiny_trainer(tmp_path, max_epochs=1)
    same_batch = torch.utils.data.DataLoader([batch] * 30, batch_size=None, collate_fn=lambda b: b)
    trainer.fit(module, train_dataloaders=same_batch)
    assert trainer.global_step == 30
    # ~0.76x on AVX2 and AVX-512 CPUs alike: a margin far outside the CPUs' numerical spread
    assert loss_now() < 0.9 * before


def test_nonfinite_loss_stops_training_with_a_clear_error(tmp_path, make_tiny_module):
    module = make_tiny_module(batch_size=4, max_nonfinite_steps=2)

    class NanLoss(torch.nn.Module):
        anchors = module.model.head.anchors

        def forward(self, preds, targets):
            nan = sum(p.sum() for p in preds) * float("nan")
            return nan, torch.zeros(3)

    module._loss = lambda: NanLoss()
    trainer = tiny_trainer(tmp_path, max_epochs=1, limit_train_batches=4)
    with (
        pytest.warns(RuntimeWarning, match="non-finite"),
        pytest.raises(NonFiniteLossError, match="2 batches in a row"),
    ):
        trainer.fit(module, datamodule=tiny_datamodule(tmp_path))
    assert trainer.global_step == 0


# ------------------------------------------------------------------------------- slow: overfit


def four_image_dataset(root: Path) -> Path:
    """A data.yaml whose train, val and test splits are the same 4 synthetic images."""
    import shutil

    from yoloz.data.synthetic import ensure_synthetic_dataset

    source = ensure_synthetic_dataset(num_images=40, progress=False).parent
    images = sorted((source / "images" / "train").glob("*.jpg"))[:4]
    for sub in ("images", "labels"):
        (root / sub).mkdir(parents=True)
    for image in images:
        shutil.copy(image, root / "images" / image.name)
        label = source / "labels" / "train" / f"{image.stem}.txt"
        shutil.copy(label, root / "labels" / label.name)
    names = ["yellow", "blue", "orange", "large_orange"]
    data = {"path": str(root), "train": "images", "val": "images", "test": "images", "names": names}
    (root / "data.yaml").write_text(yaml.safe_dump(data))
    return root / "data.yaml"


@pytest.mark.slow
def test_overfitting_four_images_reaches_high_map(tmp_path):
    from yoloz.tasks.api import train_from_overrides

    data = four_image_dataset(tmp_path / "four")
    no_augmentation = [
        f"hyp.{k}=0" for k in ("mosaic", "fliplr", "hsv_h", "hsv_s", "hsv_v", "translate", "scale")
    ]
    result = train_from_overrides(
        [
            f"data={data}",
            "model=yoloz_n",
            "img_size=256",
            "batch_size=2",
            "nominal_batch_size=2",
            "workers=0",
            "data.rect_val=false",
            "++hyp.optimizer=AdamW",
            "hyp.lr0=0.002",
            "hyp.warmup_epochs=0",
            *no_augmentation,
            # BatchNorm running statistics lag the fast-moving weights of a 4-image run: the
            # eval-mode model only catches up once the learning rate has decayed.
            "trainer.max_epochs=200",
            "trainer.check_val_every_n_epoch=50",
            "trainer.enable_progress_bar=false",
            "latency.num_images=3",
        ],
        output_dir=tmp_path / "run",
    )
    assert result["results"]["metrics"]["map50"] > 0.9


def test_gradients_are_clipped_before_each_optimizer_step(tmp_path):
    norms = []

    class Recording(YoloZModule):
        def on_before_optimizer_step(self, optimizer):
            super().on_before_optimizer_step(optimizer)
            grads = [p.grad for p in self.model.parameters() if p.grad is not None]
            norms.append(float(torch.linalg.vector_norm(torch.stack([g.norm() for g in grads]))))

    module = Recording(
        model=model_config("yolov5_n"),
        num_classes=4,
        class_names=["yellow", "blue", "orange", "large_orange"],
        hyp=HYP,
        img_size=64,
        batch_size=4,
        nominal_batch_size=4,
        clip_grad_norm=1e-3,
    )
    trainer = tiny_trainer(tmp_path, max_epochs=1, limit_train_batches=2)
    trainer.fit(module, datamodule=tiny_datamodule(tmp_path))
    assert len(norms) == 2 and all(n <= 1e-3 * 1.0001 for n in norms)


def test_mixed_precision_clips_unscaled_gradients(tmp_path):
    """16-mixed (fp16 autocast + GradScaler, as on a GPU): clipping sees true-scale gradients.

    Lightning turns ``precision="16-mixed"`` into bf16 on the CPU, so the fp16 plugin is given
    explicitly with torch's CPU GradScaler: the same manual-optimisation and unscaling path.
    """
    import lightning as L
    from lightning.pytorch.plugins import MixedPrecision

    def run(precision: str, clip: float | None) -> tuple[list[float], list[float], YoloZModule]:
        before, after = [], []

        class Recording(YoloZModule):
            def on_before_optimizer_step(self, optimizer):
                before.append(self._grad_norm())
                super().on_before_optimizer_step(optimizer)
                after.append(self._grad_norm())

            def _grad_norm(self) -> float:
                grads = [
                    p.grad.float().norm() for p in self.model.parameters() if p.grad is not None
                ]
                return float(torch.linalg.vector_norm(torch.stack(grads)))

        L.seed_everything(0)
        module = Recording(
            model=model_config("yolov5_n"),
            num_classes=4,
            class_names=["yellow", "blue", "orange", "large_orange"],
            hyp=HYP,
            img_size=64,
            batch_size=4,
            nominal_batch_size=4,
            clip_grad_norm=clip,
            autoanchor=False,
        )
        if precision == "16-mixed":
            scaler = torch.amp.GradScaler("cpu")
            extra = {"plugins": [MixedPrecision("16-mixed", "cpu", scaler=scaler)]}
        else:
            extra = {"precision": precision}
        trainer = tiny_trainer(tmp_path, max_epochs=1, limit_train_batches=3, **extra)
        trainer.fit(module, datamodule=tiny_datamodule(tmp_path))
        if precision == "16-mixed":
            assert trainer.precision_plugin.scaler is scaler and scaler.get_scale() > 1
        assert trainer.global_step == 3
        return before, after, module

    full, _, _ = run("32-true", None)
    mixed, _, _ = run("16-mixed", None)
    finite = [(f, m) for f, m in zip(full, mixed, strict=True) if math.isfinite(m)]
    assert finite, "every mixed-precision step overflowed"
    # Scaled gradients would be ~65536 times larger; unscaled ones match fp32 closely.
    assert all(0.5 < m / f < 2.0 for f, m in finite)
    _, clipped, module = run("16-mixed", 1e-3)
    assert all(n <= 1e-3 * 1.01 for n in clipped if math.isfinite(n))
    assert all(torch.isfinite(p).all() for p in module.model.parameters())


# ------------------------------------------------------------------ evaluation NMS settings


def test_validation_nms_follows_yolov5_val(monkeypatch, make_tiny_module):
    from hydra import compose, initialize_config_module

    import yoloz.ops
    from yoloz.tasks.api import compose_config

    expected = {"conf_thres": 0.001, "iou_thres": 0.6, "max_det": 300, "multi_label": True}
    module = make_tiny_module()
    assert module.hparams.eval_cfg == expected
    assert dict(compose_config([]).module.eval_cfg) == expected
    with initialize_config_module("yoloz.conf", version_base="1.3"):
        test_cfg = compose(config_name="test", overrides=["ckpt=x"])
    assert {k: test_cfg[k] for k in expected} == expected
    seen = {}

    def spy(pred, settings):
        seen.update(settings.thresholds())
        return [pred.new_zeros((0, 6)) for _ in pred]

    monkeypatch.setattr(yoloz.ops, "non_max_suppression", spy)
    batch = {"images": torch.zeros(1, 3, 64, 64, dtype=torch.uint8), "meta": [_meta()]}
    module._eval_step(batch, "val")
    assert seen == expected


def _meta() -> dict:
    return {
        "path": "a.png",
        "image_id": 0,
        "orig_shape": (64, 64),
        "ratio": (1.0, 1.0),
        "pad": (0.0, 0.0),
        "boxes": torch.zeros(0, 4),
        "labels": torch.zeros(0, dtype=torch.int64),
    }
