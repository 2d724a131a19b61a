#!/usr/bin/env python
"""Images per second of one full training step: forward, YOLOv5 loss, backward, optimiser step.

The step is the one `yoloz.module.YoloZModule` runs (three-group SGD of the YOLOv5 recipe,
gradient clipping, EMA update), on random images with a realistic number of targets, so the
figure measures the model and the loss rather than data loading.

Usage::

    python tools/bench_train_step.py                       # yolov5_s and yoloz_s, 640, batch 8
    python tools/bench_train_step.py --models yolov5_n --img-size 320 --steps 5 --device cuda

Prints one row per model (median over the timed steps) and, with ``--json``, writes them.
CPU figures depend heavily on other load on the machine: the CPU time per image is printed
too, which is less sensitive to sharing than the wall time.

With ``--reference`` (needs the ``yolov5`` package, see the README's Models -> CPU latency), every
``yolov5_<scale>`` model also gets the upstream YOLOv5 v7.0 training step beside it: the model
built from its own YAML, its ``ComputeLoss`` (gains rescaled as its train.py does), its
``smart_optimizer`` SGD, gradient clipping and ``ModelEMA``, on the same images and targets. The
two steps alternate (ours, theirs; theirs, ours; ...) and the row gives the median of the
per-round ratios of step time, so a change in the machine's load affects both alike::

    python tools/bench_train_step.py --models yolov5_s --img-size 320 --batch 8 --reference

Our step is the module's own, with its speed settings (`yoloz.acceleration`, ``auto``
unless ``--eager`` turns them off). ``--deterministic`` runs both sides with deterministic
algorithms, as both training commands do on the CPU (YOLOv5's train.py calls
``init_seeds(deterministic=True)``; ours also drops torch's NaN fill of new tensors).
``--versus-eager`` times our step against itself with the speed settings off::

    python tools/bench_train_step.py --models yolov5_n --img-size 256 --batch 16 \
        --versus-eager --deterministic --steps 10

``--deterministic-cost`` instead times our step with deterministic algorithms on (the CPU
training default) against the same step with them off, alternating in the same way::

    python tools/bench_train_step.py --models yolov5_n --img-size 256 --batch 16 \
        --deterministic-cost --steps 20
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from reference_yolov5 import model_yaml, quiet_upstream, require_yolov5

from yoloz.models import model_config
from yoloz.module import YoloZModule
from yoloz.ops import DEFAULT_IMG_SIZE

HYP = {
    "lr0": 0.01,
    "lrf": 0.01,
    "momentum": 0.937,
    "weight_decay": 0.0005,
    "box": 0.05,
    "cls": 0.5,
    "obj": 1.0,
    "anchor_t": 4.0,
}
NUM_CLASSES = 4


def random_targets(batch: int, per_image: int, generator: torch.Generator) -> torch.Tensor:
    """``[batch * per_image, 6]`` targets (image, class, cx, cy, w, h) with small, tall boxes."""
    n = batch * per_image
    image = torch.arange(batch).repeat_interleave(per_image).float()
    cls = torch.randint(0, NUM_CLASSES, (n,), generator=generator).float()
    centre = torch.rand(n, 2, generator=generator) * 0.8 + 0.1
    w = torch.rand(n, generator=generator) * 0.05 + 0.01
    h = w * 1.5
    return torch.stack([image, cls, centre[:, 0], centre[:, 1], w, h], 1)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def batch_data(batch: int, img_size: int, dev: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The same random uint8 images [B, 3, S, S] and targets [N, 6] for every model."""
    generator = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (batch, 3, img_size, img_size), generator=generator)
    return images.to(dev, torch.uint8), random_targets(batch, 20, generator).to(dev)


#: Our step as it ran before the speed settings: contiguous memory, torch's per-tensor loops.
EAGER = {"channels_last": False, "compile": False, "optimizer_impl": "for_loop"}


def our_step(
    name: str,
    img_size: int,
    batch: int,
    dev: torch.device,
    speed: Mapping[str, Any] | None = None,
) -> tuple[Callable, int]:
    """One yoloz training step of a preset as a callable, and the model's parameter count.

    The step is the module's own: `YoloZModule.prepare_training` (memory format, compilation),
    its batch conversion and training forward, its optimiser (kernels of ``optimizer_impl``)
    and EMA. ``speed`` overrides the module's speed settings (default: ``auto``).
    """
    module = YoloZModule(
        model_config(name),
        NUM_CLASSES,
        ["a", "b", "c", "d"],
        HYP,
        img_size,
        batch_size=batch,
        nominal_batch_size=batch,
        **dict(speed or {}),
    )
    module = module.to(dev).train()
    module.prepare_training(dev)
    model = module.model
    loss_fn = module.build_loss().to(dev)
    optimizer = module.configure_optimizers()
    images, targets = batch_data(batch, img_size, dev)

    def step() -> None:
        x = module.batch_images({"images": images})
        loss, _ = loss_fn(module.train_forward(x), targets)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm=10.0)
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        module.update_ema()

    return step, sum(p.numel() for p in model.parameters())


def reference_step(name: str, img_size: int, batch: int, dev: torch.device) -> tuple[Callable, int]:
    """The upstream YOLOv5 v7.0 training step of a ``yolov5_<scale>`` preset (see --reference).

    Raises:
        SystemExit: when the ``yolov5`` package is not installed.
    """
    yolo, loss, torch_utils = require_yolov5("models.yolo", "utils.loss", "utils.torch_utils")
    config = model_yaml(name)
    with quiet_upstream():
        model = yolo.Model(str(config), ch=3, nc=NUM_CLASSES).to(dev).train()
        levels = model.model[-1].nl
        model.hyp = {
            **HYP,
            "box": HYP["box"] * 3 / levels,
            "cls": HYP["cls"] * NUM_CLASSES / 80 * 3 / levels,
            "obj": HYP["obj"] * (img_size / 640) ** 2 * 3 / levels,
            "cls_pw": 1.0,
            "obj_pw": 1.0,
            "fl_gamma": 0.0,
            "label_smoothing": 0.0,
        }
        loss_fn = loss.ComputeLoss(model)
        optimizer = torch_utils.smart_optimizer(
            model, "SGD", HYP["lr0"], HYP["momentum"], HYP["weight_decay"]
        )
        ema = torch_utils.ModelEMA(model)
    images, targets = batch_data(batch, img_size, dev)

    def step() -> None:
        x = images.float() / 255.0
        loss, _ = loss_fn(model(x), targets)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), max_norm=10.0)
        optimizer.step()
        optimizer.zero_grad()
        ema.update(model)

    return step, sum(p.numel() for p in model.parameters())


def with_determinism(step: Callable[[], None], enabled: bool, fill: bool = True) -> Callable:
    """``step`` run with ``torch.use_deterministic_algorithms(enabled)``, restored after.

    ``fill``: torch's NaN fill of new tensors in deterministic mode (on by default in torch;
    yoloz's training turns it off, `yoloz.acceleration.fast_deterministic_mode`).
    """

    def run() -> None:
        before = torch.are_deterministic_algorithms_enabled()
        filled = torch.utils.deterministic.fill_uninitialized_memory
        torch.use_deterministic_algorithms(enabled)
        torch.utils.deterministic.fill_uninitialized_memory = fill
        try:
            step()
        finally:
            torch.use_deterministic_algorithms(before)
            torch.utils.deterministic.fill_uninitialized_memory = filled

    return run


def _quartiles(values: list[float]) -> tuple[float, float]:
    if len(values) < 2:
        return values[0], values[0]
    q = statistics.quantiles(values, n=4)
    return q[0], q[2]


def timed(step: Callable[[], None], dev: torch.device) -> tuple[float, float]:
    """Wall and CPU seconds of one call of ``step``."""
    sync(dev)
    wall, cpu = time.perf_counter(), time.process_time()
    step()
    sync(dev)
    return time.perf_counter() - wall, time.process_time() - cpu


def bench(
    name: str,
    img_size: int,
    batch: int,
    steps: int,
    warmup: int,
    device: str,
    reference: bool = False,
    deterministic_cost: bool = False,
    deterministic: bool = False,
    eager: bool = False,
    versus_eager: bool = False,
    speed: Mapping[str, Any] | None = None,
) -> dict:
    """Times ``steps`` training steps of one preset after ``warmup`` untimed ones.

    With ``reference`` (``yolov5_*`` presets) the upstream step runs alternately with ours and
    the row adds ``reference_step_s`` and ``reference_ratio`` (median of per-round ratios).
    With ``deterministic_cost`` the "reference" is our own step (a second model) with
    deterministic algorithms off, ours has them on. ``deterministic`` runs both sides with
    deterministic algorithms, as both training commands do on the CPU (ours without torch's NaN
    fill of new tensors). ``eager`` times our step with the speed settings off (`EAGER`);
    ``versus_eager`` puts that eager step on the other side instead of YOLOv5's. ``speed``
    overrides our step's speed settings (default ``auto``).
    """
    dev = torch.device(device)
    ours, params = our_step(name, img_size, batch, dev, EAGER if eager else speed)
    theirs = None
    if deterministic_cost:
        ours = with_determinism(ours, True, fill=False)
        theirs = with_determinism(our_step(name, img_size, batch, dev)[0], False)
    elif versus_eager:
        theirs, _ = our_step(name, img_size, batch, dev, EAGER)
    elif reference and name.startswith("yolov5_"):
        theirs, _ = reference_step(name, img_size, batch, dev)
    if deterministic and not deterministic_cost:
        ours = with_determinism(ours, True, fill=False)  # as yoloz trains on the CPU
        if theirs is not None:  # YOLOv5's train.py: init_seeds(deterministic=True)
            theirs = with_determinism(theirs, True, fill=not versus_eager)
    walls, cpus, ref_walls, ratios, cpu_ratios = [], [], [], [], []
    for i in range(warmup + steps):
        if theirs is not None and i % 2:
            ref_wall, ref_cpu = timed(theirs, dev)
            wall, cpu = timed(ours, dev)
        else:
            wall, cpu = timed(ours, dev)
            ref_wall, ref_cpu = timed(theirs, dev) if theirs is not None else (math.nan, math.nan)
        if i >= warmup:
            walls.append(wall)
            cpus.append(cpu)
            ref_walls.append(ref_wall)
            ratios.append(wall / ref_wall)
            cpu_ratios.append(cpu / ref_cpu)
    step_s = statistics.median(walls)
    row = {
        "model": name,
        "img_size": img_size,
        "batch": batch,
        "device": str(dev),
        "threads": torch.get_num_threads(),
        "params": params,
        "step_s": step_s,
        "images_per_s": batch / step_s,
        "cpu_s_per_image": statistics.median(cpus) / batch,
        "steps": steps,
    }
    if theirs is not None:
        row["reference_step_s"] = statistics.median(ref_walls)
        row["reference_ratio"] = statistics.median(ratios)
        row["reference_ratio_quartiles"] = _quartiles(ratios)
        row["reference_cpu_ratio"] = statistics.median(cpu_ratios)
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["yolov5_s", "yoloz_s"])
    parser.add_argument("--img-size", type=int, default=DEFAULT_IMG_SIZE)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per model")
    parser.add_argument("--warmup", type=int, default=1, help="untimed steps first")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--json", type=Path, default=None, help="write the rows here")
    parser.add_argument(
        "--reference",
        action="store_true",
        help="time the upstream YOLOv5 step beside every yolov5_* model (alternating)",
    )
    parser.add_argument(
        "--deterministic",
        action="store_true",
        help="both steps with deterministic algorithms, as both train.py commands run on the CPU",
    )
    parser.add_argument("--eager", action="store_true", help="our step with the speed settings off")
    parser.add_argument(
        "--versus-eager",
        action="store_true",
        help="time our step against itself with the speed settings off (alternating)",
    )
    parser.add_argument(
        "--deterministic-cost",
        action="store_true",
        help="time our step with deterministic algorithms on against off (alternating)",
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = []
    header = f"{'model':10} {'img':>5} {'batch':>5} {'step s':>8} {'img/s':>7} {'cpu s/img':>9}"
    versus = args.reference or args.deterministic_cost or args.versus_eager
    other = "non-det." if args.deterministic_cost else "eager" if args.versus_eager else "YOLOv5"
    if versus:
        header += f" {other + ' step s':>13} {'ratio to ' + other + ' (quartiles)':>27}"
        header += f" {'CPU ratio':>9}"
    print(header)
    for name in args.models:
        row = bench(
            name,
            args.img_size,
            args.batch,
            args.steps,
            args.warmup,
            args.device,
            args.reference,
            args.deterministic_cost,
            args.deterministic,
            args.eager,
            args.versus_eager,
        )
        rows.append(row)
        line = (
            f"{row['model']:10} {row['img_size']:>5} {row['batch']:>5} {row['step_s']:>8.2f} "
            f"{row['images_per_s']:>7.2f} {row['cpu_s_per_image']:>9.2f}"
        )
        if "reference_ratio" in row:
            q1, q3 = row["reference_ratio_quartiles"]
            quartiles = f"{row['reference_ratio']:.3f} ({q1:.3f}-{q3:.3f})"
            line += (
                f" {row['reference_step_s']:>13.2f} {quartiles:>27}"
                f" {row['reference_cpu_ratio']:>9.3f}"
            )
        print(line, flush=True)
    if versus:
        print(
            f"ratio: median over the timed steps of (our step time / {other} step time), the two "
            "steps alternating in one process; CPU ratio: the same with process CPU time, less "
            "sensitive to other load on the machine"
        )
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
