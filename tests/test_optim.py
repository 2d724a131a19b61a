"""Optimiser groups, LR schedule, warm-up values step by step, and the EMA."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from yoloz.errors import ConfigError
from yoloz.optim import (
    ModelEMA,
    accumulate_steps,
    apply_warmup,
    build_optimizer,
    build_scheduler,
    hyp_lr_lambda,
    lr_lambda,
    num_warmup_iters,
    optimizer_warmup_values,
    parameter_groups,
    scaled_weight_decay,
    warmup_values,
)
from yoloz.schema import complete_hyp

#: Floating-point results: `.ci/run` repeats these under a second CPU instruction set.
pytestmark = pytest.mark.numerics

#: The default recipe (YOLOv5's hyp.scratch-low, checked in tests/data/test_datamodule.py).
HYP = complete_hyp({})


class Tiny(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, bias=False)
        self.bn = nn.BatchNorm2d(4)
        self.gn = nn.GroupNorm(2, 4)
        self.head = nn.Conv2d(4, 2, 1)
        self.fuse_weight = nn.Parameter(torch.ones(2))
        self.frozen = nn.Linear(2, 2)
        self.frozen.requires_grad_(False)
        self.register_buffer("anchors", torch.ones(1, 2, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.gn(self.bn(self.conv(x)))) * self.fuse_weight[0]


def test_parameter_groups():
    model = Tiny()
    groups = parameter_groups(model)
    ids = {name: {id(p) for p in params} for name, params in groups.items()}
    assert ids["bias"] == {id(model.bn.bias), id(model.gn.bias), id(model.head.bias)}
    assert ids["norm"] == {id(model.bn.weight), id(model.gn.weight)}
    assert ids["weight"] == {id(model.conv.weight), id(model.head.weight), id(model.fuse_weight)}


def test_accumulate_and_decay_scaling():
    assert [accumulate_steps(b) for b in (1, 8, 16, 24, 48, 64, 128)] == [64, 8, 4, 3, 1, 1, 1]
    assert scaled_weight_decay(5e-4, 16) == pytest.approx(5e-4)
    assert scaled_weight_decay(5e-4, 24) == pytest.approx(5e-4 * 72 / 64)
    assert scaled_weight_decay(5e-4, 48) == pytest.approx(5e-4 * 48 / 64)
    assert scaled_weight_decay(5e-4, 128) == pytest.approx(1e-3)
    assert scaled_weight_decay(5e-4, 10, nominal_batch=32) == pytest.approx(5e-4 * 30 / 32)


def test_build_sgd_optimizer():
    optimizer = build_optimizer(Tiny(), HYP, batch_size=24)
    assert isinstance(optimizer, torch.optim.SGD)
    names = [g["name"] for g in optimizer.param_groups]
    assert names == ["bias", "weight", "norm"]
    decays = [g["weight_decay"] for g in optimizer.param_groups]
    assert decays == pytest.approx([0.0, 5e-4 * 72 / 64, 0.0])
    for group in optimizer.param_groups:
        assert group["lr"] == group["initial_lr"] == 0.01
        assert group["momentum"] == 0.937 and group["nesterov"] is True
    assert sum(len(g["params"]) for g in optimizer.param_groups) == 8


@pytest.mark.parametrize("name", ["Adam", "AdamW"])
def test_build_adam_optimizers(name):
    optimizer = build_optimizer(Tiny(), {**HYP, "optimizer": name}, batch_size=64)
    assert type(optimizer).__name__ == name
    assert optimizer.param_groups[0]["betas"] == (0.937, 0.999)
    assert [g["weight_decay"] for g in optimizer.param_groups] == pytest.approx([0, 5e-4, 0])


def test_bad_optimizer_and_schedule():
    with pytest.raises(ConfigError, match="optimizer"):
        build_optimizer(Tiny(), {**HYP, "optimizer": "Lion"}, batch_size=16)
    with pytest.raises(ConfigError, match="lr_schedule"):
        lr_lambda(10, 0.01, "step")


def test_detector_groups_match_yolov5_counts():
    from yoloz import build_model

    model = build_model("yolov5_s", num_classes=80)
    groups = parameter_groups(model)
    # YOLOv5s v6: 57 BatchNorm weights, 60 conv weights, 60 biases
    assert {k: len(v) for k, v in groups.items()} == {"bias": 60, "weight": 60, "norm": 57}


def test_lr_lambda_values():
    linear = lr_lambda(100, 0.01)
    assert linear(0) == 1.0
    assert linear(50) == pytest.approx(0.505)
    assert linear(100) == pytest.approx(0.01)
    cosine = lr_lambda(100, 0.01, "cosine")
    assert cosine(0) == pytest.approx(1.0)
    assert cosine(50) == pytest.approx(0.505)
    assert cosine(25) == pytest.approx((1 - math.cos(math.pi / 4)) / 2 * (0.01 - 1) + 1)
    assert cosine(100) == pytest.approx(0.01)
    assert hyp_lr_lambda({**HYP, "lr_schedule": "cosine"}, 100)(25) == cosine(25)


def v5_one_cycle(y1: float, y2: float, steps: int):
    """YOLOv5 v5.0's ``one_cycle``, written as its train.py uses it (``one_cycle(1, lrf, E)``)."""
    return lambda x: ((1 - math.cos(x * math.pi / steps)) / 2) * (y2 - y1) + y1


@pytest.mark.parametrize(("epochs", "lrf"), [(300, 0.2), (100, 0.01), (7, 0.5)])
def test_cosine_is_yolov5_v5_one_cycle(epochs, lrf):
    ours, reference = lr_lambda(epochs, lrf, "cosine"), v5_one_cycle(1.0, lrf, epochs)
    for epoch in (0, 1, epochs / 4, epochs / 3, epochs / 2, epochs - 1, epochs):
        assert ours(epoch) == pytest.approx(reference(epoch), rel=1e-12, abs=1e-12)
    assert ours(0) == pytest.approx(1.0)
    assert ours(epochs / 3) == pytest.approx(1 - (1 - lrf) / 4)  # cos(pi/3) = 1/2
    assert ours(epochs / 2) == pytest.approx((1 + lrf) / 2)
    assert ours(epochs) == pytest.approx(lrf)


def test_scratch_v5_schedule_values():
    """lrf 0.2 over 300 epochs: 1 -> 0.6 at mid-training -> 0.2; v5.0 warm-up is >= 1000 its."""
    lf = hyp_lr_lambda({**HYP, "lrf": 0.2, "lr_schedule": "cosine"}, 300)
    assert [round(lf(e), 12) for e in (0, 100, 150, 300)] == [1.0, 0.8, 0.6, 0.2]
    assert num_warmup_iters(3.0, 50, min_iters=1000) == 1000
    assert num_warmup_iters(3.0, 500, min_iters=1000) == 1500


def test_scheduler_steps_per_epoch():
    optimizer = build_optimizer(Tiny(), HYP, batch_size=16)
    scheduler = build_scheduler(optimizer, HYP, epochs=10)
    for epoch in range(1, 4):
        optimizer.step()
        scheduler.step()
        expected = 0.01 * ((1 - epoch / 10) * 0.99 + 0.01)
        assert [g["lr"] for g in optimizer.param_groups] == pytest.approx([expected] * 3)


def test_num_warmup_iters():
    assert num_warmup_iters(3.0, 10) == 100
    assert num_warmup_iters(3.0, 50) == 150
    assert num_warmup_iters(0.5, 333) == 166  # round(166.5) -> 166 (banker's rounding)
    assert num_warmup_iters(3.0, 10, min_iters=0) == 30
    assert num_warmup_iters(0.0, 1000) == 0


def test_warmup_values_step_by_step():
    lf = lr_lambda(10, 0.01)
    num_warmup = 100
    target = 0.01 * lf(0)
    for iteration in (0, 1, 25, 50, 99, 100):
        frac = iteration / num_warmup
        values = warmup_values(iteration, 0, num_warmup, HYP, lf, batch_size=8)
        assert values.lrs[0] == pytest.approx(0.1 + (target - 0.1) * frac)  # bias
        assert values.lrs[1] == pytest.approx(target * frac)
        assert values.lrs[2] == pytest.approx(target * frac)
        assert values.momentum == pytest.approx(0.8 + (0.937 - 0.8) * frac)
        assert values.accumulate == max(1, round(1 + (8 - 1) * frac))
    after = warmup_values(101, 0, num_warmup, HYP, lf, batch_size=8)
    assert after.lrs == pytest.approx([target] * 3)
    assert after.momentum is None and after.accumulate == 8
    # warm-up spanning epochs targets the current epoch's lr
    later = warmup_values(50, 2, num_warmup, HYP, lf, batch_size=8)
    assert later.lrs[1] == pytest.approx(0.01 * lf(2) * 0.5)
    # no warm-up
    none = warmup_values(0, 3, 0, HYP, lf, batch_size=16)
    assert none.lrs == pytest.approx([0.01 * lf(3)] * 3) and none.accumulate == 4


def test_apply_warmup_to_optimizers():
    lf = lr_lambda(10, 0.01)
    optimizer = build_optimizer(Tiny(), HYP, batch_size=16)
    values = optimizer_warmup_values(optimizer, 30, 0, 120, HYP, lf, batch_size=16)
    apply_warmup(optimizer, values)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(0.1 + (0.01 - 0.1) * 0.25)
    assert optimizer.param_groups[1]["lr"] == pytest.approx(0.01 * 0.25)
    assert all(g["momentum"] == pytest.approx(0.8 + 0.137 * 0.25) for g in optimizer.param_groups)
    adam = build_optimizer(Tiny(), {**HYP, "optimizer": "Adam"}, batch_size=16)
    apply_warmup(adam, optimizer_warmup_values(adam, 0, 0, 120, HYP, lf, batch_size=16))
    # YOLOv5 warms only a "momentum" key: Adam's beta1 stays at hyp.momentum
    assert adam.param_groups[2]["betas"] == (HYP["momentum"], 0.999)
    assert adam.param_groups[2]["lr"] == 0.0 and adam.param_groups[0]["lr"] == 0.1


def yolov5_epoch_lrs(epochs: int, lrf: float, lr0: float) -> list[float]:
    """The lr YOLOv5's train.py holds in each epoch after warm-up: a LambdaLR whose
    last_epoch is reset to start_epoch - 1 = -1 after construction, stepped after every epoch."""
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([param], lr=lr0)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda=lr_lambda(epochs, lrf))
    scheduler.last_epoch = -1
    lrs = []
    for _ in range(epochs):
        lrs.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return lrs


@pytest.mark.parametrize(("epochs", "lrf"), [(20, 0.01), (7, 0.2), (3, 0.5)])
def test_lr_lag_equals_yolov5_scheduler(epochs, lrf):
    lf = lr_lambda(epochs, lrf)
    expected = yolov5_epoch_lrs(epochs, lrf, HYP["lr0"])
    lagged = [
        warmup_values(10_000, e, 5, HYP, lf, batch_size=16, lr_lag=True).lrs[1]
        for e in range(epochs)
    ]
    assert lagged == pytest.approx(expected, rel=1e-12)
    plain = [warmup_values(10_000, e, 5, HYP, lf, batch_size=16).lrs[1] for e in range(epochs)]
    assert plain[1:] != pytest.approx(expected[1:]) and plain[0] == pytest.approx(expected[0])
    # warm-up aims at f(epoch) with or without the lag, as YOLOv5's does
    inside = warmup_values(3, 2, 100, HYP, lf, batch_size=16, lr_lag=True)
    assert inside.lrs[1] == pytest.approx(HYP["lr0"] * lf(2) * 3 / 100)


def test_lr_lag_keeps_warmup_value_in_the_epoch_warmup_ends():
    """YOLOv5 with 33 batches per epoch warms up 100 iterations (to i=1 of epoch 3): the rest of
    epoch 3 keeps warm-up's last lr, lr0 * f(3); epoch 4 trains at the scheduler's f(3)."""
    lf = lr_lambda(20, 0.01)
    nb, nw = 33, 100

    def lr(iteration: int) -> float:
        epoch = iteration // nb
        values = warmup_values(
            iteration, epoch, nw, HYP, lf, 16, lr_lag=True, epoch_start=epoch * nb
        )
        return values.lrs[1]

    assert lr(100) == pytest.approx(HYP["lr0"] * lf(3))
    assert lr(101) == pytest.approx(HYP["lr0"] * lf(3)) == lr(131)
    assert lr(132) == pytest.approx(HYP["lr0"] * lf(3))
    assert lr(165) == pytest.approx(HYP["lr0"] * lf(4))


def _perturb(model: nn.Module, seed: int) -> None:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=generator))
        model.bn.running_mean.add_(1.0)


def test_ema_decay_ramp():
    ema = ModelEMA(Tiny())
    assert ema.decay_at(1) == pytest.approx(0.9999 * (1 - math.exp(-1 / 2000)))
    assert ema.decay_at(2000) == pytest.approx(0.9999 * (1 - math.exp(-1)))
    assert ema.decay_at(100_000) == pytest.approx(0.9999, rel=1e-12)


def test_ema_update_math():
    model = Tiny()
    ema = ModelEMA(model, decay=0.9, tau=10.0)
    start = {k: v.clone() for k, v in ema.state_dict().items()}
    _perturb(model, 0)
    model.bn.num_batches_tracked.fill_(7)
    model.anchors.fill_(3.0)
    d = ema.update(model)
    assert d == pytest.approx(0.9 * (1 - math.exp(-0.1)))
    assert int(ema.updates) == 1
    state = ema.state_dict()
    model_state = model.state_dict()
    for key in (
        "conv.weight",
        "bn.weight",
        "bn.bias",
        "bn.running_mean",
        "bn.running_var",
        "head.bias",
        "fuse_weight",
    ):
        expected = d * start[f"module.{key}"] + (1 - d) * model_state[key]
        torch.testing.assert_close(state[f"module.{key}"], expected)
    assert state["module.bn.num_batches_tracked"].item() == 0
    assert state["module.anchors"].eq(3.0).all()  # constants are copied, not averaged


def test_ema_is_eval_model_without_grads():
    model = Tiny()
    ema = ModelEMA(model)
    ema.train()
    assert not ema.training and not ema.module.training and not ema.module.bn.training
    assert all(not p.requires_grad for p in ema.parameters())
    x = torch.rand(2, 3, 8, 8)
    model.eval()
    torch.testing.assert_close(ema(x), model(x))


def test_ema_state_dict_round_trip_and_wrapper():
    model = Tiny()
    ema = ModelEMA(model)
    for seed in range(3):
        _perturb(model, seed)
        ema.update(nn.DataParallel(model))
    restored = ModelEMA(Tiny())
    restored.load_state_dict(ema.state_dict())
    assert int(restored.updates) == 3
    for key, value in ema.state_dict().items():
        torch.testing.assert_close(restored.state_dict()[key], value)
    # continues identically after the restore
    _perturb(model, 9)
    assert ema.update(model) == restored.update(model)
    for key, value in ema.state_dict().items():
        torch.testing.assert_close(restored.state_dict()[key], value)
