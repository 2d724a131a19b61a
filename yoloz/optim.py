"""YOLOv5's optimisation recipe: parameter groups, warm-up, LR decay, accumulation and EMA.

Everything the training loop needs per step is a pure function of the iteration, the epoch
and the hyperparameters, so the loop can call it every batch and tests can check it value by
value:

- `build_optimizer`: SGD (Nesterov) or Adam/AdamW over three parameter groups, in the order
  YOLOv5 v6.2+ creates them: ``0 "bias"`` (no weight decay, warm-up from
  ``warmup_bias_lr``), ``1 "weight"`` (weight decay scaled to the nominal batch) and
  ``2 "norm"`` (normalisation-layer weights, no weight decay). Each group carries its
  ``"name"``.
- `lr_lambda`: per-epoch factor, linear ``(1 - e / E)(1 - lrf) + lrf`` or a cosine from 1 to
  ``lrf``; `build_scheduler` wraps it in a `torch.optim.lr_scheduler.LambdaLR`.
- `num_warmup_iters`, `warmup_values`, `apply_warmup`: per-iteration warm-up of the learning
  rates, the momentum and the gradient accumulation.
- `ModelEMA`: exponential moving average of the weights with YOLOv5's ramp.
- `freeze_prefixes`, `freeze_parameters`: YOLOv5's ``--freeze``, parameters kept at their
  initial values (``requires_grad=False``, so `parameter_groups` leaves them out of the
  optimiser).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from yoloz.errors import ConfigError
from yoloz.schema import module_defaults

#: Batch size the gradients are accumulated to and the weight decay is scaled to.
NOMINAL_BATCH = 64
#: Parameter group names, in optimiser order.
GROUP_NAMES = ("bias", "weight", "norm")
#: Fewest warm-up iterations when warm-up is on (YOLOv5: 100; ``module.warmup_min_iters``).
MIN_WARMUP_ITERS: int = module_defaults()["warmup_min_iters"]
OPTIMIZERS = ("SGD", "Adam", "AdamW")
#: The detector's parts, in forward order: what ``module.freeze`` names and ``+`` joins.
MODEL_PARTS = ("backbone", "neck", "head")
LR_SCHEDULES = ("linear", "cosine")

_NORM_TYPES = tuple(
    cls
    for name, cls in vars(nn).items()
    if isinstance(cls, type) and issubclass(cls, nn.Module) and "Norm" in name
)


def accumulate_steps(batch_size: int, nominal_batch: int = NOMINAL_BATCH) -> int:
    """Batches per optimiser step: ``max(round(nominal_batch / batch_size), 1)``."""
    return max(round(nominal_batch / batch_size), 1)


def scaled_weight_decay(
    weight_decay: float, batch_size: int, nominal_batch: int = NOMINAL_BATCH
) -> float:
    """Weight decay scaled to the batch of one optimiser step.

    ``weight_decay * batch_size * accumulate / nominal_batch``.
    """
    return (
        float(weight_decay)
        * batch_size
        * accumulate_steps(batch_size, nominal_batch)
        / (nominal_batch)
    )


def parameter_groups(model: nn.Module) -> dict[str, list[nn.Parameter]]:
    """Splits trainable parameters into biases, decayed weights and normalisation weights.

    A parameter named ``bias`` goes to ``"bias"``; the ``weight`` of a normalisation layer
    (any ``torch.nn`` class with "Norm" in its name: BatchNorm, SyncBatchNorm, GroupNorm,
    LayerNorm, InstanceNorm...) goes to ``"norm"``; every other parameter (conv and linear
    weights, learned fusion weights...) goes to ``"weight"``. Shared parameters appear once.

    Args:
        model: The model.

    Returns:
        ``{"bias": [...], "weight": [...], "norm": [...]}``.
    """
    groups: dict[str, list[nn.Parameter]] = {name: [] for name in GROUP_NAMES}
    seen: set[int] = set()
    for module in model.modules():
        for name, param in module.named_parameters(recurse=False):
            if not param.requires_grad or id(param) in seen:
                continue
            seen.add(id(param))
            if name == "bias":
                groups["bias"].append(param)
            elif name == "weight" and isinstance(module, _NORM_TYPES):
                groups["norm"].append(param)
            else:
                groups["weight"].append(param)
    return groups


def build_optimizer(
    model: nn.Module,
    hyp: Mapping[str, Any],
    batch_size: int,
    nominal_batch: int = NOMINAL_BATCH,
    impl: Mapping[str, bool] | None = None,
) -> torch.optim.Optimizer:
    """Builds YOLOv5's optimiser.

    Args:
        model: The model whose trainable parameters are optimised.
        hyp: ``optimizer`` (``"SGD"``, ``"Adam"``, ``"AdamW"``), ``lr0``, ``momentum``,
            ``weight_decay`` and ``nesterov`` (SGD only), of a complete hyp
            (`yoloz.schema.complete_hyp`). Adam's beta1 is ``momentum``, beta2 0.999.
        batch_size: Batch size per optimiser micro-step (the global batch under DDP).
        nominal_batch: Batch the gradients are accumulated to.
        impl: torch's kernel choice, ``{"fused": True}`` or ``{"foreach": bool}``
            (`yoloz.acceleration.optimizer_kwargs`); None: torch's default.

    Returns:
        The optimiser with groups ``bias`` (decay 0), ``weight`` (scaled decay), ``norm``
        (decay 0), each holding ``name``, ``lr`` = ``initial_lr`` = ``lr0``.
    """
    name = str(hyp["optimizer"])
    lr0, momentum = float(hyp["lr0"]), float(hyp["momentum"])
    decay = scaled_weight_decay(float(hyp["weight_decay"]), batch_size, nominal_batch)
    params = parameter_groups(model)
    groups = [
        {"params": params[group], "name": group, "weight_decay": decay if group == "weight" else 0}
        for group in GROUP_NAMES
    ]
    kernels = dict(impl or {})
    if name == "SGD":
        nesterov = bool(hyp["nesterov"])
        optimizer = torch.optim.SGD(groups, lr=lr0, momentum=momentum, nesterov=nesterov, **kernels)
    elif name == "Adam":
        optimizer = torch.optim.Adam(groups, lr=lr0, betas=(momentum, 0.999), **kernels)
    elif name == "AdamW":
        optimizer = torch.optim.AdamW(groups, lr=lr0, betas=(momentum, 0.999), **kernels)
    else:
        raise ConfigError(f"hyp.optimizer must be one of {OPTIMIZERS}, got {name!r}")
    for group in optimizer.param_groups:
        group["initial_lr"] = lr0
    return optimizer


def lr_lambda(epochs: int, lrf: float, schedule: str = "linear") -> Callable[[float], float]:
    """Per-epoch learning-rate factor from 1 at epoch 0 to ``lrf`` at epoch ``epochs``.

    Args:
        epochs: Number of training epochs ``E``.
        lrf: Final factor.
        schedule: ``"linear"``: ``(1 - e / E) * (1 - lrf) + lrf``; ``"cosine"``:
            ``(1 - cos(pi e / E)) / 2 * (lrf - 1) + 1`` (YOLOv5's one-cycle).

    Returns:
        ``f(epoch) -> factor``.
    """
    if epochs <= 0:
        raise ConfigError(f"epochs must be positive, got {epochs}")
    if schedule == "linear":
        return lambda e: (1.0 - e / epochs) * (1.0 - lrf) + lrf
    if schedule == "cosine":
        return lambda e: (1.0 - math.cos(e * math.pi / epochs)) / 2.0 * (lrf - 1.0) + 1.0
    raise ConfigError(f"hyp.lr_schedule must be one of {LR_SCHEDULES}, got {schedule!r}")


def hyp_lr_lambda(hyp: Mapping[str, Any], epochs: int) -> Callable[[float], float]:
    """`lr_lambda` from ``hyp["lrf"]`` and ``hyp["lr_schedule"]`` of a complete hyp."""
    return lr_lambda(epochs, float(hyp["lrf"]), str(hyp["lr_schedule"]))


def build_scheduler(
    optimizer: torch.optim.Optimizer, hyp: Mapping[str, Any], epochs: int
) -> torch.optim.lr_scheduler.LambdaLR:
    """`torch.optim.lr_scheduler.LambdaLR` over `hyp_lr_lambda`, stepped once per epoch."""
    return torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambda=hyp_lr_lambda(hyp, epochs))


def num_warmup_iters(
    warmup_epochs: float, batches_per_epoch: int, min_iters: int = MIN_WARMUP_ITERS
) -> int:
    """Warm-up length in batches: ``max(round(warmup_epochs * batches), min_iters)``.

    ``warmup_epochs <= 0`` switches warm-up off (0 iterations).
    """
    if warmup_epochs <= 0:
        return 0
    return max(round(warmup_epochs * batches_per_epoch), min_iters)


@dataclass(frozen=True)
class WarmupValues:
    """Optimiser settings for one iteration.

    Attributes:
        lrs: Learning rate per parameter group, in optimiser order.
        momentum: SGD momentum (Adam beta1), or None outside warm-up (left as it is).
        accumulate: Batches per optimiser step.
    """

    lrs: list[float]
    momentum: float | None
    accumulate: int


def warmup_values(
    iteration: int,
    epoch: int,
    num_warmup: int,
    hyp: Mapping[str, Any],
    lr_factor: Callable[[float], float],
    batch_size: int,
    nominal_batch: int = NOMINAL_BATCH,
    group_names: Sequence[str] = GROUP_NAMES,
    initial_lrs: Sequence[float] | None = None,
    lr_lag: bool = False,
    epoch_start: int | None = None,
) -> WarmupValues:
    """YOLOv5's warm-up values at one iteration (batches since the start of training).

    While ``iteration <= num_warmup``, with ``xi = [0, num_warmup]``:

    - the ``bias`` group's lr goes linearly from ``warmup_bias_lr`` to
      ``initial_lr * lr_factor(epoch)``, every other group's from 0 to that value;
    - momentum goes from ``warmup_momentum`` to ``momentum``;
    - accumulation goes from 1 to ``nominal_batch / batch_size``, rounded, at least 1.

    Afterwards the lrs are ``initial_lr * lr_factor(epoch)`` (what the per-epoch scheduler
    sets; ``lr_factor(max(epoch - 1, 0))`` with ``lr_lag``, the value YOLOv5's scheduler holds
    in epoch ``epoch`` because its train.py starts it at ``last_epoch = -1``; in the epoch where
    warm-up ends YOLOv5 keeps warm-up's last value, ``lr_factor(epoch)``), momentum is None
    and accumulation is `accumulate_steps`. Warm-up itself aims at ``lr_factor(epoch)`` in
    both cases, as YOLOv5's does.

    Args:
        iteration: Batches seen since the start of training (0-based).
        epoch: Current epoch (0-based).
        num_warmup: Warm-up length from `num_warmup_iters` (0: no warm-up).
        hyp: ``lr0``, ``momentum``, ``warmup_momentum``, ``warmup_bias_lr`` of a complete
            hyp (`yoloz.schema.complete_hyp`).
        lr_factor: Per-epoch factor from `lr_lambda`.
        batch_size: Batch size per micro-step.
        nominal_batch: Batch the gradients are accumulated to.
        group_names: Names of the optimiser's groups, in order.
        initial_lrs: Initial lr per group; ``hyp["lr0"]`` for every group when None.
        lr_lag: YOLOv5's one-epoch lag of the schedule after warm-up.
        epoch_start: Iteration of the epoch's first batch (``epoch * batches``), to tell the
            epoch where warm-up ends; None: warm-up ended in an earlier epoch.

    Returns:
        The values of this iteration.
    """
    if initial_lrs is None:
        initial_lrs = [float(hyp["lr0"])] * len(group_names)
    targets = [float(lr) * lr_factor(epoch) for lr in initial_lrs]
    if num_warmup <= 0 or iteration > num_warmup:
        ended_earlier = epoch_start is None or num_warmup < epoch_start
        if lr_lag and ended_earlier:
            targets = [float(lr) * lr_factor(max(epoch - 1, 0)) for lr in initial_lrs]
        return WarmupValues(targets, None, accumulate_steps(batch_size, nominal_batch))
    xi = [0.0, float(num_warmup)]
    bias_start = float(hyp["warmup_bias_lr"])
    lrs = [
        float(np.interp(iteration, xi, [bias_start if name == "bias" else 0.0, target]))
        for name, target in zip(group_names, targets, strict=True)
    ]
    momentum = float(
        np.interp(iteration, xi, [float(hyp["warmup_momentum"]), float(hyp["momentum"])])
    )
    accumulate = max(1, int(np.interp(iteration, xi, [1.0, nominal_batch / batch_size]).round()))
    return WarmupValues(lrs, momentum, accumulate)


def apply_warmup(optimizer: torch.optim.Optimizer, values: WarmupValues) -> None:
    """Writes `warmup_values` into the optimiser's groups.

    Sets every group's ``lr``; during warm-up also ``momentum`` where a group has one (SGD).
    Adam's beta1 stays at ``hyp.momentum`` throughout, as in YOLOv5, whose warm-up sets only a
    ``momentum`` key.
    """
    for group, lr in zip(optimizer.param_groups, values.lrs, strict=True):
        group["lr"] = lr
        if values.momentum is not None and "momentum" in group:
            group["momentum"] = values.momentum


def optimizer_warmup_values(
    optimizer: torch.optim.Optimizer,
    iteration: int,
    epoch: int,
    num_warmup: int,
    hyp: Mapping[str, Any],
    lr_factor: Callable[[float], float],
    batch_size: int,
    nominal_batch: int = NOMINAL_BATCH,
    lr_lag: bool = False,
    epoch_start: int | None = None,
) -> WarmupValues:
    """`warmup_values` for an optimiser from `build_optimizer` (names and initial lrs)."""
    return warmup_values(
        iteration,
        epoch,
        num_warmup,
        hyp,
        lr_factor,
        batch_size,
        nominal_batch,
        group_names=[str(g.get("name", "")) for g in optimizer.param_groups],
        initial_lrs=[float(g.get("initial_lr", g["lr"])) for g in optimizer.param_groups],
        lr_lag=lr_lag,
        epoch_start=epoch_start,
    )


def unwrap_model(model: nn.Module) -> nn.Module:
    """The module inside DataParallel / DistributedDataParallel wrappers."""
    wrappers = (nn.DataParallel, nn.parallel.DistributedDataParallel)
    while isinstance(model, wrappers):
        model = model.module
    return model


class ModelEMA(nn.Module):
    """Exponential moving average of a model's weights (YOLOv5's ModelEMA).

    After each optimiser step `update` sets, for every floating-point parameter and buffer,
    ``ema = d * ema + (1 - d) * model`` with ``d = decay * (1 - exp(-updates / tau))``, so early
    averages follow the model closely. Entries named in ``copy_names`` (by their last name
    component; the anchors and strides by default) are constants of the model and are copied
    instead, so anchors set after the EMA was made reach it exactly; so are the entries named
    in ``frozen`` (the parameters of `freeze_parameters`, which thereby stay bit-identical in
    the EMA; YOLOv5 averages them, which keeps them up to float rounding). Integer buffers
    such as BatchNorm's ``num_batches_tracked`` keep their copied values.

    The averaged model lives in ``self.module``, stays in eval mode (``train()`` does not
    change it), has no gradients and is what ``forward`` runs. ``state_dict`` holds
    ``module.*`` and the ``updates`` counter, so the EMA travels in checkpoints.

    Args:
        model: Model to average (wrappers are looked through); it is deep-copied.
        decay: Asymptotic decay.
        tau: Ramp constant in updates.
        updates: Updates already done (when resuming without a state dict).
        copy_names: Entry names copied instead of averaged.
        frozen: Full entry names (``backbone.stem.conv.weight``) copied instead of averaged.
    """

    updates: Tensor

    def __init__(
        self,
        model: nn.Module,
        decay: float = 0.9999,
        tau: float = 2000.0,
        updates: int = 0,
        copy_names: Sequence[str] = ("anchors", "stride", "strides"),
        frozen: Collection[str] = (),
    ) -> None:
        super().__init__()
        self.module = copy.deepcopy(unwrap_model(model))
        for param in self.module.parameters():
            param.requires_grad_(False)
        self.decay = float(decay)
        self.tau = float(tau)
        self.copy_names = frozenset(copy_names)
        self.frozen = frozenset(frozen)
        self.register_buffer("updates", torch.tensor(int(updates), dtype=torch.int64))
        self.train(False)

    def decay_at(self, updates: int) -> float:
        """``decay * (1 - exp(-updates / tau))``."""
        return self.decay * (1.0 - math.exp(-updates / self.tau))

    @torch.no_grad()
    def update(self, model: nn.Module) -> float:
        """Moves the average towards ``model``'s current state.

        Args:
            model: The trained model (same architecture; wrappers are looked through).

        Returns:
            The decay ``d`` used for this update.
        """
        self.updates += 1
        d = self.decay_at(int(self.updates))
        source = unwrap_model(model).state_dict()
        state = self.module.state_dict()
        averaged, copied = self._entry_names(state)
        for name in copied:
            state[name].copy_(source[name])
        ema = [state[name] for name in averaged]
        incoming = [source[name].detach() for name in averaged]
        if all(
            a.device == b.device and a.dtype == b.dtype for a, b in zip(ema, incoming, strict=True)
        ):
            # Two multi-tensor kernels instead of two per tensor; the same arithmetic.
            torch._foreach_mul_(ema, d)
            torch._foreach_add_(ema, incoming, alpha=1.0 - d)
        else:
            for value, new in zip(ema, incoming, strict=True):
                value.mul_(d).add_(new.to(device=value.device, dtype=value.dtype), alpha=1.0 - d)
        return d

    def _entry_names(self, state: Mapping[str, Tensor]) -> tuple[list[str], list[str]]:
        """Names of the floating-point entries averaged and of those copied (cached)."""
        key = tuple(state)
        if getattr(self, "_names_key", None) != key:
            floats = [name for name, value in state.items() if value.dtype.is_floating_point]
            copy = [n.rsplit(".", 1)[-1] in self.copy_names or n in self.frozen for n in floats]
            averaged = [n for n, c in zip(floats, copy, strict=True) if not c]
            self._names = (averaged, [n for n, c in zip(floats, copy, strict=True) if c])
            self._names_key = key
        return self._names

    def forward(self, *args: Any, **kwargs: Any) -> Any:
        """Runs the averaged model."""
        return self.module(*args, **kwargs)

    def train(self, mode: bool = True) -> ModelEMA:
        """Keeps the averaged model in eval mode whatever ``mode`` is."""
        del mode
        return super().train(False)


# ------------------------------------------------------------------------------- freezing


def _has_parameters(module: nn.Module) -> bool:
    return next(module.parameters(), None) is not None


def part_units(model: nn.Module, part: str) -> list[str]:
    """The units of a part of the detector: its children, a container's entries each one.

    A ``ModuleDict``/``ModuleList`` child (CSPDarknet's ``stages``, DenseNet's ``blocks``) is
    split into its entries; children without parameters are left out. Registration order.

    Args:
        model: The detector.
        part: ``"backbone"``, ``"neck"`` or ``"head"``.

    Returns:
        Module paths, e.g. ``["backbone.stem", "backbone.stages.p2", ...]``.
    """
    units = []
    for name, child in model.get_submodule(part).named_children():
        entries = (
            [(f"{name}.{k}", c) for k, c in child.named_children()]
            if isinstance(child, nn.ModuleDict | nn.ModuleList)
            else [(name, child)]
        )
        units += [f"{part}.{k}" for k, c in entries if _has_parameters(c)]
    return units


@torch.no_grad()
def backbone_units(model: nn.Module) -> list[str]:
    """The backbone's units (`part_units`) in the order its forward runs them.

    The order is that of one forward of a zero image (eval mode, so BatchNorm statistics do
    not move; every module's mode is restored): CSPDarknet's ``stem, stages.p2, ..., p5``,
    DenseNet's ``stem, blocks.0, transitions.0, blocks.1, ...``.
    """
    backbone = model.get_submodule("backbone")
    units = part_units(model, "backbone")
    seen: list[str] = []
    hooks = [model.get_submodule(u).register_forward_pre_hook(_recorder(seen, u)) for u in units]
    modes = {m: m.training for m in backbone.modules()}
    side = 2 * int(getattr(model, "size_divisibility", 32))
    param = next(backbone.parameters())
    try:
        backbone.eval()
        backbone(torch.zeros(1, 3, side, side, dtype=param.dtype, device=param.device))
    finally:
        for hook in hooks:
            hook.remove()
        for module, mode in modes.items():
            module.training = mode
    return seen + [u for u in units if u not in seen]


def _recorder(seen: list[str], unit: str) -> Callable[..., None]:
    """A forward pre-hook that appends ``unit`` to ``seen`` on its first call."""

    def hook(*_: Any) -> None:
        if unit not in seen:
            seen.append(unit)

    return hook


def freeze_prefixes(model: nn.Module, spec: Any) -> list[str]:
    """The module prefixes that ``module.freeze`` names (YOLOv5's ``--freeze``).

    Args:
        model: The detector (``backbone``, ``neck``, ``head``).
        spec: None, False or 0: nothing. An int ``N``: the backbone's first ``N`` units in
            forward order (`backbone_units`; YOLOv5's ``--freeze 10``, its backbone, is
            CSPDarknet's 5 units). A string: parts or module paths joined by ``+``
            (``"backbone"``, ``"backbone+neck"``). A list: module paths
            (``["backbone.stem", "backbone.stages.p2"]``).

    Returns:
        Module paths, each of a module holding parameters.

    Raises:
        ConfigError: One line for a spec of another kind, a count beyond the backbone's units,
            or a path that names no module with parameters (it lists the valid prefixes).
    """
    if spec is None or spec is False or (isinstance(spec, int) and spec == 0):
        return []
    if isinstance(spec, bool) or (isinstance(spec, int) and spec < 0):
        raise ConfigError(
            f"module.freeze={spec}: give a number of backbone units, backbone, backbone+neck "
            "or a list of module prefixes (null: nothing)"
        )
    if isinstance(spec, int):
        units = backbone_units(model)
        if spec > len(units):
            raise ConfigError(
                f"module.freeze={spec}: the backbone has {len(units)} units ({', '.join(units)})"
            )
        return units[:spec]
    if isinstance(spec, str):
        prefixes = [p.strip() for p in spec.split("+")]
    elif isinstance(spec, Sequence):
        prefixes = [str(p).strip() for p in spec]
    else:
        raise ConfigError(f"module.freeze={spec!r}: expected null, a number, a string or a list")
    for prefix in prefixes:
        _check_prefix(model, prefix)
    return prefixes


def _check_prefix(model: nn.Module, prefix: str) -> None:
    """Raises a one-line `ConfigError` unless ``prefix`` names a module holding parameters."""
    modules = dict(model.named_modules())
    if prefix and prefix in modules and _has_parameters(modules[prefix]):
        return
    valid = [u for part in MODEL_PARTS for u in (part, *part_units(model, part))]
    raise ConfigError(
        f"module.freeze: {prefix!r} names no module with parameters; valid prefixes: "
        f"{', '.join(valid)} (or a module inside them)"
    )


def freeze_parameters(model: nn.Module, prefixes: Sequence[str]) -> list[str]:
    """Sets ``requires_grad=False`` on every parameter under ``prefixes`` (YOLOv5's freeze).

    Frozen parameters get no gradient, so `parameter_groups` leaves them out of the optimiser
    (no weight decay, no momentum moves them). BatchNorm layers among them stay in train
    mode: their running statistics still update, as in YOLOv5.

    Args:
        model: The detector.
        prefixes: Module paths from `freeze_prefixes`.

    Returns:
        The names of the frozen parameters (``model.named_parameters`` order).

    Raises:
        ConfigError: If nothing would be left to train.
    """
    params = dict(model.named_parameters())
    frozen = [n for n in params if any(n.startswith(f"{prefix}.") for prefix in prefixes)]
    if frozen and len(frozen) == len(params):
        raise ConfigError(f"module.freeze={'+'.join(prefixes)} freezes every parameter")
    for name in frozen:
        params[name].requires_grad_(False)
    return frozen
