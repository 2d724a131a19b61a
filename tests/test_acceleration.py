import copy
from collections.abc import Callable
from typing import Any

import pytest
import torch

from yoloz import acceleration
from yoloz.acceleration import (
    check_optimizer_impl,
    check_switch,
    optimizer_kwargs,
    use_channels_last,
    use_compile,
)
from yoloz.errors import ConfigError
from yoloz.module import YoloZModule
from yoloz.optim import ModelEMA

#: Floating-point results: `.ci/run` repeats these under a second CPU instruction set.
pytestmark = pytest.mark.numerics

CPU = torch.device("cpu")
CUDA = torch.device("cuda")
HYP = {"lr0": 0.01, "warmup_epochs": 1.0, "optimizer": "AdamW"}


#: The settings these tests train with (``make_tiny_module`` keywords).
SMALL = {
    "hyp": HYP,
    "batch_size": 4,
    "nominal_batch_size": 4,
    "autoanchor": False,
    "warmup_min_iters": 2,
}


# ------------------------------------------------------------------------------ the switches


@pytest.mark.parametrize(
    ("value", "expected"),
    [(True, True), (False, False), ("auto", "auto"), ("true", True), ("off", False)],
)
def test_switches_take_true_false_or_auto(value, expected):
    assert check_switch("compile", value) == expected


def test_bad_switch_values_name_the_key(make_tiny_module):
    with pytest.raises(ConfigError, match="module.compile must be true, false or auto"):
        check_switch("compile", "sometimes")
    with pytest.raises(ConfigError, match="module.optimizer_impl must be one of auto, fused"):
        check_optimizer_impl("turbo")
    with pytest.raises(ConfigError, match="module.channels_last"):
        make_tiny_module(**SMALL, channels_last="maybe")


def test_auto_choices_follow_the_device(monkeypatch):
    assert use_channels_last("auto", CPU) and use_channels_last("auto", CUDA)
    assert not use_channels_last(False, CPU)
    assert not use_compile("auto", CPU)  # measured: minutes of compilation, no gain
    monkeypatch.setattr(acceleration.importlib.util, "find_spec", lambda name: object())
    assert use_compile("auto", CUDA)
    monkeypatch.setattr(acceleration.importlib.util, "find_spec", lambda name: None)
    assert not use_compile("auto", CUDA)
    with pytest.raises(ConfigError, match="needs Triton"):
        use_compile(True, CUDA)
    monkeypatch.setattr(acceleration.shutil, "which", lambda name: None)
    with pytest.raises(ConfigError, match="needs a C\\+\\+ compiler"):
        use_compile(True, CPU)


def test_optimizer_kernels():
    assert optimizer_kwargs("auto", "AdamW") == {"fused": True}
    assert optimizer_kwargs("auto", "SGD", grad_scaler=True) == {"foreach": True}
    assert optimizer_kwargs("foreach", "SGD") == {"foreach": True}
    assert optimizer_kwargs("for_loop", "Adam") == {"foreach": False}
    with pytest.raises(ConfigError, match="cannot clip unscaled gradients"):
        optimizer_kwargs("fused", "SGD", grad_scaler=True)


# ------------------------------------------------------------------------------ same results


def test_ema_update_equals_the_per_tensor_formula_bit_for_bit(make_tiny_module):
    torch.manual_seed(0)
    model = make_tiny_module(**SMALL).model
    ema = ModelEMA(model, decay=0.9999, tau=3.0)
    ema.module.to(memory_format=torch.channels_last)  # mixed formats, as in a channels-last fit
    expected = copy.deepcopy(ema.module).state_dict()
    with torch.no_grad():
        for _ in range(3):
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.01)
            for name, buf in model.named_buffers():
                if buf.dtype.is_floating_point and "anchors" not in name:
                    buf.mul_(1.01)
            d = ema.update(model)
            source = model.state_dict()
            for name, value in expected.items():
                if not value.dtype.is_floating_point:
                    continue
                if name.rsplit(".", 1)[-1] in ema.copy_names:
                    value.copy_(source[name])
                else:
                    value.mul_(d).add_(source[name], alpha=1.0 - d)
    got = ema.module.state_dict()
    assert all(torch.equal(got[k], expected[k]) for k in expected)


def train_steps(make: Callable[..., YoloZModule], steps: int, **kwargs: Any) -> list[torch.Tensor]:
    """Parameters after ``steps`` optimiser steps on fixed random batches (no trainer)."""
    torch.manual_seed(0)
    module = make(**{**SMALL, **kwargs})
    module.prepare_training(CPU)
    optimizer = module.configure_optimizers()
    loss_fn = module.build_loss()
    generator = torch.Generator().manual_seed(1)
    for _ in range(steps):
        images = torch.randint(0, 256, (4, 3, 64, 64), generator=generator, dtype=torch.uint8)
        targets = torch.tensor([[i, i % 4, 0.5, 0.5, 0.2, 0.3] for i in range(4)])
        loss, _ = loss_fn(module.train_forward(module.batch_images({"images": images})), targets)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        module.update_ema()
    return [p.detach().clone() for p in module.model.parameters()]


def test_no_nan_fill_of_new_tensors_changes_nothing(make_tiny_module):
    """Deterministic mode without torch's fill of uninitialised memory: the same bits."""
    before = torch.are_deterministic_algorithms_enabled()
    fill = torch.utils.deterministic.fill_uninitialized_memory
    try:
        torch.use_deterministic_algorithms(True)
        filled = train_steps(make_tiny_module, 3)
        acceleration.fast_deterministic_mode()
        assert not torch.utils.deterministic.fill_uninitialized_memory
        unfilled = train_steps(make_tiny_module, 3)
    finally:
        torch.use_deterministic_algorithms(before)
        torch.utils.deterministic.fill_uninitialized_memory = fill
    assert all(torch.equal(a, b) for a, b in zip(filled, unfilled, strict=True))


@pytest.mark.parametrize("optimizer", ["SGD", "AdamW"])
def test_foreach_equals_the_loop_and_fast_mode_stays_within_float_tolerance(
    optimizer, make_tiny_module
):
    """foreach: the same bits. Channels-last and fused kernels: float rounding only.

    With SGD the weights stay within 0.5 % of the eager loop's largest weight change after four
    steps: the kernels sum in another order, and batch norm on four images carries the rounding
    to 0.03-0.06 % of it, more with one thread than with two and more with AVX-512 than AVX2,
    so the bound is relative to the update; a wrong kernel would differ by the update. Adam's first
    steps move every weight by about ``lr * sign(gradient)``, so a gradient within rounding of
    zero that changes sign moves its weight by ``2 * lr``: there only a few weights may differ
    after the first step, and whole runs are compared by their metrics (README).
    """
    hyp = {**HYP, "optimizer": optimizer}
    loop = train_steps(make_tiny_module, 4, hyp=hyp, channels_last=False, optimizer_impl="for_loop")
    foreach = train_steps(
        make_tiny_module, 4, hyp=hyp, channels_last=False, optimizer_impl="foreach"
    )
    assert all(torch.equal(a, b) for a, b in zip(loop, foreach, strict=True))
    steps = 4 if optimizer == "SGD" else 1
    loop = train_steps(
        make_tiny_module, steps, hyp=hyp, channels_last=False, optimizer_impl="for_loop"
    )
    fast = train_steps(
        make_tiny_module, steps, hyp=hyp
    )  # the defaults: channels-last, fused kernels
    diffs = torch.cat([(a - b).abs().flatten() for a, b in zip(loop, fast, strict=True)])
    if optimizer == "SGD":
        start = train_steps(make_tiny_module, 0, hyp=hyp, channels_last=False)
        update = torch.cat([(a - b).abs().flatten() for a, b in zip(loop, start, strict=True)])
        assert float(diffs.max()) < 5e-3 * float(update.max())
    else:
        moved = diffs > 0.1 * HYP["lr0"]
        assert int(moved.sum()) < 1e-3 * diffs.numel()  # sign flips of near-zero gradients
        assert float(diffs.max()) <= 2 * HYP["lr0"] * 1.01


def test_channels_last_reaches_the_model_the_ema_and_the_batches(make_tiny_module):
    module = make_tiny_module(**SMALL)
    module.prepare_training(CPU)
    convs = [m.weight for m in module.model.modules() if isinstance(m, torch.nn.Conv2d)]
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in convs)
    ema_convs = [m.weight for m in module.ema.module.modules() if isinstance(m, torch.nn.Conv2d)]
    assert all(w.is_contiguous(memory_format=torch.channels_last) for w in ema_convs)
    images = module.batch_images({"images": torch.zeros(2, 3, 64, 64, dtype=torch.uint8)})
    assert images.is_contiguous(memory_format=torch.channels_last) and images.dtype == torch.float32
    plain = make_tiny_module(**SMALL, channels_last=False)
    plain.prepare_training(CPU)
    assert all(
        m.weight.is_contiguous() for m in plain.model.modules() if isinstance(m, torch.nn.Conv2d)
    )
