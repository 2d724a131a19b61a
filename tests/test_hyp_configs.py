"""The hyp recipes: `hyp=scratch_v5` (YOLOv5 v5.0, the paper's release) against scratch_low."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import lightning as L
import pytest
import torch
import yaml

from yoloz.optim import lr_lambda
from yoloz.schema import keys
from yoloz.tasks.api import compose_config
from yoloz.tasks.build import build_module

HYP_DIR = Path(__file__).resolve().parents[1] / "conf" / "hyp"
#: Values scratch_v5 changes on purpose: v5.0's schedule and box_candidates.
V5_CHANGED = {"lrf": 0.2, "lr_schedule": "cosine", "max_box_aspect": 20.0}
#: v5.0 data/hyp.scratch.yaml values our code reads.
V5_HYP = {
    "lr0": 0.01,
    "lrf": 0.2,
    "momentum": 0.937,
    "weight_decay": 0.0005,
    "warmup_epochs": 3.0,
    "warmup_momentum": 0.8,
    "warmup_bias_lr": 0.1,
    "box": 0.05,
    "cls": 0.5,
    "obj": 1.0,
    "anchor_t": 4.0,
    "hsv_h": 0.015,
    "hsv_s": 0.7,
    "hsv_v": 0.4,
    "degrees": 0.0,
    "translate": 0.1,
    "scale": 0.5,
    "shear": 0.0,
    "perspective": 0.0,
    "flipud": 0.0,
    "fliplr": 0.5,
    "mosaic": 1.0,
    "mixup": 0.0,
}
TINY = ["model=yolov5_n", "img_size=64", "batch_size=4", "nominal_batch_size=4"]


def compose(*overrides: str):
    # experiment=none: the CPU quickstart overlay (the default without a GPU) would reset
    # optimizer, lr0, warmup_epochs and warmup_min_iters; the GPU one touches none of them.
    return compose_config(["experiment=none", *overrides], "/tmp/unused")


def tiny_module(*overrides: str):
    cfg = compose(*TINY, *overrides)
    data = SimpleNamespace(num_classes=4, class_names=["a", "b", "c", "d"])
    return build_module(cfg, data)


def test_scratch_v5_composes_the_v5_recipe():
    cfg = compose("hyp=scratch_v5")
    assert cfg.hyp.lrf == 0.2 and cfg.hyp.lr_schedule == "cosine" and cfg.hyp.optimizer == "SGD"
    assert cfg.module.warmup_min_iters == 1000
    assert not cfg.module.clip_grad_norm
    assert {k: cfg.hyp[k] for k in V5_HYP} == V5_HYP
    # The data module reads the same node.
    assert cfg.data.hyp.min_box_side == 2.0 and cfg.data.hyp.lrf == 0.2
    # The rest of train.yaml's module node is untouched.
    base = compose()
    assert cfg.module.ema_decay == base.module.ema_decay
    assert cfg.module.eval_cfg == base.module.eval_cfg
    assert base.module.warmup_min_iters == 100 and base.module.clip_grad_norm == 10.0


def test_scratch_v5_has_the_keys_of_scratch_low():
    """The schema gives both every hyp key; the keys v5 omits keep scratch_low's values."""
    v5, low = compose("hyp=scratch_v5").hyp, compose("hyp=scratch_low").hyp
    assert list(v5) == list(low) == keys("hyp")
    assert "balance" not in yaml.safe_load((HYP_DIR / "scratch_v5.yaml").read_text())["hyp"]
    changed = {k: v5[k] for k in low if v5[k] != low[k]}
    assert changed == V5_CHANGED


def test_scratch_v5_file_is_global_with_hyp_and_module_nodes():
    text = (HYP_DIR / "scratch_v5.yaml").read_text()
    assert text.startswith("# @package _global_\n")
    assert "v5.0" in text.splitlines()[1]
    assert set(yaml.safe_load(text)) == {"hyp", "module"}


EXPERIMENTS = sorted(p.stem for p in (HYP_DIR.parent / "experiment").glob("*.yaml"))


@pytest.mark.parametrize("experiment", [e for e in EXPERIMENTS if e != "quickstart_cpu"])
def test_scratch_v5_survives_every_overlay_but_the_cpu_quickstart(experiment):
    """The overlays come after hyp in train.yaml's defaults; none but the CPU one resets it."""
    cfg = compose_config([f"experiment={experiment}", "hyp=scratch_v5"], "/tmp/unused")
    assert cfg.module.warmup_min_iters == 1000 and cfg.module.clip_grad_norm is None
    assert cfg.hyp.lrf == 0.2 and cfg.hyp.lr_schedule == "cosine"


def test_overrides_still_win_over_scratch_v5():
    cfg = compose("hyp=scratch_v5", "module.clip_grad_norm=5", "hyp.lrf=0.1")
    assert cfg.module.clip_grad_norm == 5 and cfg.hyp.lrf == 0.1


def optimised(optimizer) -> list[torch.nn.Parameter]:
    return [p for group in optimizer.param_groups for p in group["params"]]


def grad_norm(params: list[torch.nn.Parameter]) -> float:
    return float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params])))


@pytest.mark.parametrize(("hyp", "clipped_to"), [("scratch_v5", None), ("scratch_low", 10.0)])
def test_module_clipping(hyp, clipped_to):
    module = tiny_module(f"hyp={hyp}")
    module.trainer = L.Trainer(
        accelerator="cpu", devices=1, logger=False, enable_progress_bar=False
    )
    optimizer = module.configure_optimizers()
    params = optimised(optimizer)
    for param in params:
        param.grad = torch.full_like(param, 3.0)
    before = grad_norm(params)
    assert before > 100
    module.on_before_optimizer_step(optimizer)
    expected = before if clipped_to is None else clipped_to
    assert grad_norm(params) == pytest.approx(expected, rel=1e-4)


def test_module_warmup_is_at_least_1000_iterations():
    module = tiny_module("hyp=scratch_v5")
    module.trainer = SimpleNamespace(
        num_training_batches=50, max_epochs=300, current_epoch=0, world_size=1
    )
    assert module.num_warmup_iters() == 1000  # 3 epochs x 50 batches = 150 < 1000
    optimizer = module.configure_optimizers()
    names = [g["name"] for g in optimizer.param_groups]
    bias, weight = names.index("bias"), names.index("weight")
    target = 0.01 * lr_lambda(300, 0.2, "cosine")(0)
    module.apply_schedule(optimizer, 500)  # half-way through the warm-up
    assert optimizer.param_groups[weight]["lr"] == pytest.approx(target / 2)
    assert optimizer.param_groups[bias]["lr"] == pytest.approx((0.1 + target) / 2)
    assert optimizer.param_groups[weight]["momentum"] == pytest.approx((0.8 + 0.937) / 2)
    module.apply_schedule(optimizer, 1001)
    assert optimizer.param_groups[weight]["lr"] == pytest.approx(target)
    # Longer epochs: 3 x 500 batches beat the floor.
    module.trainer.num_training_batches = 500
    assert module.num_warmup_iters() == 1500
    low = tiny_module("hyp=scratch_low")
    low.trainer = SimpleNamespace(num_training_batches=50)
    assert low.num_warmup_iters() == 150
