"""Training-pipeline speed: loader throughput, data wait in a training step, ratio to YOLOv5's.

    python tools/bench_dataloader.py                         # 0 and 2 workers, a yolov5_n step
    python tools/bench_dataloader.py --cache none ram disk   # the same for each image cache
    python tools/bench_dataloader.py --reference             # ratio to YOLOv5, 640x384 images
    python tools/bench_dataloader.py --reference --width 1920 --height 1080 --reduced-decode
    python tools/bench_dataloader.py --feed --images 800 --img-size 256 --cache none ram \
        --workers 1 2                                        # steps fed by each loader, in turn

Throughput (default): full training batches of `YoloDataModule` (mosaic, perspective, HSV, flips,
collate) after one warm-up batch, for each worker count and image cache. With ``--model`` (default
yolov5_n, ``--model none`` to skip) it then runs ``--steps`` training steps (forward, loss,
backward, SGD) fed by the 2-worker loader and prints the share of the step time spent waiting
for the next batch.

``--feed`` times the whole training step (waiting for the batch, forward, loss, backward, SGD)
fed by each (cache, workers) loader in turn, A B A B in one process, so that the loader's CPU
time, which on a machine with as many cores as threads plus workers competes with the step's
threads, shows in the step time. Each turn first takes ``prefetch`` untimed steps (the batches
the loader's workers queued while the other loaders ran) and then times ``--steps`` steps in the
steady state; the result is each loader's median step time and its ratio to the first loader's,
the median of the per-round ratios.

``--reference`` (needs the ``yolov5`` package; see the README's Models -> CPU latency for the
venv) times ``YoloDataset`` against YOLOv5's ``LoadImagesAndLabels`` in one process, one thread,
no workers, on the same images (a link farm of the train split in a temporary folder, so YOLOv5's
label cache is written there and never beside the dataset) with the same hyperparameters
(``conf/hyp/scratch_low.yaml``; YOLOv5's 2 px box filter on both sides). The two sides alternate
(A B, B A, ...) and the result is the median of the per-round ratios of time per image. With
``--reduced-decode`` it also checks the reduced-size JPEG decode against YOLOv5's full decode:
same resized shapes (hence the same boxes) and the pixel difference.
"""

from __future__ import annotations

import argparse
import itertools
import logging
import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from reference_yolov5 import quiet_upstream, require_yolov5

from yoloz.data.datamodule import YoloDataModule
from yoloz.data.dataset import YoloDataset
from yoloz.data.formats.yolo import SplitIndex, load_data_config, scan_split
from yoloz.data.synthetic import ensure_synthetic_dataset
from yoloz.data.tools import run_tool
from yoloz.models import model_config, size_divisibility
from yoloz.ops import DEFAULT_IMG_SIZE
from yoloz.schema import complete_hyp

#: hyp keys YOLOv5's dataset reads; copy_paste (not in yoloz) is off.
REFERENCE_HYP_KEYS = (
    "hsv_h",
    "hsv_s",
    "hsv_v",
    "degrees",
    "translate",
    "scale",
    "shear",
    "perspective",
    "flipud",
    "fliplr",
    "mosaic",
    "mixup",
)


def machine_line() -> str:
    """CPU count and load average, printed with every result."""
    return f"CPU: {os.cpu_count()} logical cores; load average {os.getloadavg()[0]:.2f}"


# --------------------------------------------------------------------------- throughput


def loader_rate(dm: YoloDataModule, batches: int) -> float:
    """Images per second over ``batches`` batches, after a warm-up batch."""
    iterator = iter(dm.train_dataloader())
    next(iterator)
    start = time.perf_counter()
    images = sum(len(b["meta"]) for b in itertools.islice(iterator, batches))
    return images / (time.perf_counter() - start)


def step_wait_share(dm: YoloDataModule, preset: str, steps: int) -> tuple[float, float, float]:
    """Runs ``steps`` training steps fed by the data module's loader, timing the waits.

    The step is forward, the YOLOv5 loss, backward and an SGD step of ``preset`` at the data
    module's image and batch size; the wait is the time ``next()`` on the loader blocks.

    Returns:
        (seconds waiting for data, seconds computing, share of the step spent waiting), summed
        over the timed steps (the first batch and step are a warm-up).
    """
    from yoloz.module import YoloZModule  # noqa: PLC0415

    names = dm.class_names
    module = YoloZModule(model_config(preset), len(names), names, dict(dm.hyp), dm.img_size)
    module.train()
    loss_fn = module.build_loss()
    optimizer = torch.optim.SGD(module.model.parameters(), lr=0.001, momentum=0.9)
    iterator = iter(dm.train_dataloader())
    wait = compute = 0.0
    for step in range(steps + 1):
        start = time.perf_counter()
        batch = next(iterator)
        got = time.perf_counter()
        loss, _ = loss_fn(module.model(batch["images"].float() / 255.0), batch["targets"])
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        done = time.perf_counter()
        if step:  # the first batch includes the workers' start-up
            wait += got - start
            compute += done - got
    return wait, compute, wait / max(wait + compute, 1e-12)


def data_module(
    args: argparse.Namespace, data: Path, stride: int, cache: str, workers: int
) -> YoloDataModule:
    """The benchmark's data module: ``--img-size``, ``--batch-size``, the cache and workers."""
    return YoloDataModule(
        str(data),
        img_size=args.img_size,
        stride=stride,
        batch_size=args.batch_size,
        num_workers=workers,
        cache_images=None if cache == "none" else cache,
        reduced_decode=args.reduced_decode,
        progress=False,
    )


def endless_batches(dm: YoloDataModule) -> Iterator[dict[str, Any]]:
    """The data module's training batches, epoch after epoch (its workers persist)."""
    while True:
        yield from dm.train_dataloader()


def make_step(preset: str, dm: YoloDataModule) -> Callable[[dict[str, Any]], None]:
    """One training step of ``preset`` (forward, YOLOv5 loss, backward, SGD) on a batch."""
    from yoloz.module import YoloZModule  # noqa: PLC0415

    names = dm.class_names
    module = YoloZModule(model_config(preset), len(names), names, dict(dm.hyp), dm.img_size)
    module.train()
    loss_fn = module.build_loss()
    optimizer = torch.optim.SGD(module.model.parameters(), lr=0.001, momentum=0.9)

    def step(batch: dict[str, Any]) -> None:
        loss, _ = loss_fn(module.model(batch["images"].float() / 255.0), batch["targets"])
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    return step


def fed_step_times(args: argparse.Namespace, data: Path) -> None:
    """Prints the step time fed by each (cache, workers) loader, alternating, and the ratios."""
    torch.set_num_threads(args.threads)
    preset = "yolov5_n" if args.model.lower() == "none" else args.model
    stride = size_divisibility(model_config(preset))
    feeds: dict[str, Iterator[dict[str, Any]]] = {}
    prefetch: dict[str, int] = {}
    step: Callable[[dict[str, Any]], None] | None = None
    for cache in args.cache:
        for workers in args.workers:
            dm = data_module(args, data, stride, cache, workers)
            dm.setup("fit")
            step = step or make_step(preset, dm)
            name = f"cache {cache}, {workers} workers"
            feeds[name] = endless_batches(dm)
            prefetch[name] = 1 + 2 * workers  # the queue a DataLoader worker pool keeps full
    assert step is not None
    times: dict[str, list[float]] = {name: [] for name in feeds}
    for _ in range(args.rounds):
        for name, feed in feeds.items():
            for _ in range(prefetch[name]):
                step(next(feed))
            start = time.perf_counter()
            for _ in range(args.steps):
                step(next(feed))
            times[name].append((time.perf_counter() - start) / args.steps)
    first = next(iter(times.values()))
    print(
        f"fed step: {preset} at {args.img_size}, batch {args.batch_size}, {args.threads} torch "
        f"threads, {args.rounds} rounds of {args.steps} timed steps per loader"
    )
    for name, values in times.items():
        ratios = [value / base for value, base in zip(values, first, strict=True)]
        print(
            f"  {name:24s} {statistics.median(values):.3f} s per step, "
            f"x {statistics.median(ratios):.3f} of the first (quartiles "
            f"{np.percentile(ratios, 25):.3f}-{np.percentile(ratios, 75):.3f})"
        )
    print(f"        {machine_line()}")


def throughput(args: argparse.Namespace, data: Path) -> None:
    """Prints loader images/s per (cache, workers) and, with a model, the data wait share."""
    torch.set_num_threads(args.threads)
    preset = "yolov5_n" if args.model.lower() == "none" else args.model
    stride = size_divisibility(model_config(preset))
    last: YoloDataModule | None = None
    for cache in args.cache:
        for workers in args.workers:
            dm = data_module(args, data, stride, cache, workers)
            start = time.perf_counter()
            dm.setup("fit")
            setup_s = time.perf_counter() - start
            rate = loader_rate(dm, args.batches)
            print(
                f"loader: {rate:7.1f} images/s  (cache {cache}, {workers} workers, img_size "
                f"{args.img_size}, batch {args.batch_size}, {args.batches} batches; setup "
                f"{setup_s:.1f} s)",
                flush=True,
            )
            last = dm
    print(f"        {machine_line()}")
    if args.model.lower() != "none" and last is not None:
        dm = data_module(args, data, stride, args.cache[-1], 2)
        dm.setup("fit")
        wait, compute, share = step_wait_share(dm, args.model, args.steps)
        print(
            f"step:   {args.model} at {args.img_size}, batch {args.batch_size}, "
            f"{args.threads} torch threads, 2 workers (cache {args.cache[-1]}): "
            f"{compute / args.steps:.2f} s computing, {wait / args.steps:.3f} s waiting for data "
            f"per step: {100 * share:.1f} % of the step waits for data"
        )


# --------------------------------------------------------------------------- reference


def link_farm(index: SplitIndex, root: Path) -> Path:
    """Links the split's images into ``root/images/train`` and copies its labels beside them.

    Returns:
        The images folder (YOLOv5's dataset finds ``labels/train`` from it).
    """
    images, labels = root / "images" / "train", root / "labels" / "train"
    images.mkdir(parents=True)
    labels.mkdir(parents=True)
    for k, src in enumerate(index.image_files):
        name = f"{k:06d}{src.suffix.lower()}"
        (images / name).symlink_to(src.resolve())
        rows = [f"{int(r[0])} {r[1]:.6f} {r[2]:.6f} {r[3]:.6f} {r[4]:.6f}" for r in index.labels[k]]
        (labels / name).with_suffix(".txt").write_text("\n".join(rows) + "\n" if rows else "")
    return images


def reference_dataset(
    images: Path, img_size: int, hyp: dict[str, Any], cache: str | None = None
) -> Any:
    """YOLOv5's training dataset over ``images`` (``cache``: its ``cache_images``).

    Raises:
        SystemExit: when the ``yolov5`` package is not installed.
    """
    (dataloaders,) = require_yolov5("utils.dataloaders")
    ref_hyp = {key: float(hyp[key]) for key in REFERENCE_HYP_KEYS}
    ref_hyp["copy_paste"] = 0.0
    with quiet_upstream(logging.WARNING):
        return dataloaders.LoadImagesAndLabels(
            str(images),
            img_size,
            batch_size=16,
            augment=True,
            hyp=ref_hyp,
            cache_images=cache or False,
            workers=0,
        )


def paired_ratios(
    ours: Callable[[int], Any],
    theirs: Callable[[int], Any],
    positions: Sequence[int],
    rounds: int,
) -> tuple[list[float], list[float], list[float]]:
    """Times both sides on the same positions, alternating the order every round.

    Returns:
        Per round: the ratio ours / theirs of the (wall) time per image, each side's seconds per
        image, and the ratio of process CPU time per image (less sensitive to other load).
    """
    ratios, ours_s, theirs_s, cpu_ratios = [], [], [], []
    for r in range(rounds):
        order = [("ours", ours), ("theirs", theirs)]
        if r % 2:
            order.reverse()
        seconds, cpu = {}, {}
        for name, fn in order:
            start, start_cpu = time.perf_counter(), time.process_time()
            for p in positions:
                fn(p)
            seconds[name] = (time.perf_counter() - start) / len(positions)
            cpu[name] = (time.process_time() - start_cpu) / len(positions)
        ratios.append(seconds["ours"] / seconds["theirs"])
        ours_s.append(seconds["ours"])
        theirs_s.append(seconds["theirs"])
        cpu_ratios.append(cpu["ours"] / max(cpu["theirs"], 1e-12))
    return ratios, ours_s, theirs_s, cpu_ratios


def decode_difference(ours: YoloDataset, ref: Any, count: int) -> dict[str, float]:
    """Our (reduced-decode) resized images against YOLOv5's ``load_image`` of the same files.

    Returns:
        ``same_shape`` (fraction of images whose resized shape, hence every box, is the same),
        ``mean_abs`` and ``max_abs`` pixel difference (0..255) and ``psnr`` (dB).
    """
    same, mad, worst, sq = 0, [], 0, []
    for i in range(min(count, len(ours))):
        a = ours.load_resized(i).astype(np.int16)
        with quiet_upstream(logging.WARNING):
            b = ref.load_image(i)[0].astype(np.int16)
        if a.shape != b.shape:
            continue
        same += 1
        diff = np.abs(a - b)
        mad.append(float(diff.mean()))
        worst = max(worst, int(diff.max()))
        sq.append(float((diff.astype(np.float64) ** 2).mean()))
    mse = statistics.fmean(sq) if sq else float("nan")
    return {
        "same_shape": same / max(min(count, len(ours)), 1),
        "mean_abs": statistics.fmean(mad) if mad else float("nan"),
        "max_abs": float(worst),
        "psnr": 10 * math.log10(255**2 / mse) if mse > 0 else float("inf"),
    }


def augmented_difference(index: SplitIndex, img_size: int, hyp: dict, count: int) -> str:
    """Full training samples with and without reduced decode, same seed: boxes and pixels."""
    full = YoloDataset(index, img_size, augment=True, hyp=hyp, seed=1)
    fast = YoloDataset(index, img_size, augment=True, hyp=hyp, seed=1, reduced_decode=True)
    same_boxes, mad = 0, []
    for i in range(min(count, len(index))):
        a, b = full[i], fast[i]
        same_boxes += int(np.array_equal(a["labels"], b["labels"]))
        mad.append(float((a["image"].int() - b["image"].int()).abs().float().mean()))
    n = min(count, len(index))
    return (
        f"augmented samples (same seed, full vs reduced decode): identical boxes in "
        f"{same_boxes}/{n}, mean |pixel difference| {statistics.fmean(mad):.2f} / 255"
    )


def reference(args: argparse.Namespace, data: Path) -> None:
    """Prints the paired ratio of our time per image to YOLOv5's (see the module docstring)."""
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    config = load_data_config(data)
    source = scan_split(config, "train", use_cache=False, progress=False)
    hyp = complete_hyp({"min_box_side": 2.0})
    with tempfile.TemporaryDirectory(prefix="yoloz-bench-") as tmp:
        images = link_farm(source, Path(tmp))
        yaml = Path(tmp) / "data.yaml"
        yaml.write_text(f"path: {tmp}\ntrain: images/train\nnames: {list(config.names)}\n")
        index = scan_split(load_data_config(yaml), "train", use_cache=False, progress=False)
        cache = None if args.cache[0] == "none" else args.cache[0]
        ref = reference_dataset(images, args.img_size, hyp, cache)
        cv2.setNumThreads(1)  # the upstream import sets 0 (no threads); one thread either way
        options = {"cache_images": cache} if cache else {}
        if args.reduced_decode:
            options["reduced_decode"] = True
        ours = YoloDataset(index, args.img_size, augment=True, hyp=hyp, **options)
        rng = np.random.default_rng(0)
        positions = rng.integers(0, len(index), args.per_round).tolist()
        np.random.seed(0)
        for p in positions[:4]:  # warm-up
            ours[p]
            ref[p]
        ratios, ours_s, theirs_s, cpu_ratios = paired_ratios(
            ours.__getitem__, ref.__getitem__, positions, args.rounds
        )
        q = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else [ratios[0]] * 3
        median = statistics.median(ratios)
        print(
            f"pipeline ratio yoloz / YOLOv5 (time per image): median {median:.3f}"
            f" (quartiles {q[0]:.3f}-{q[2]:.3f}) over {args.rounds} alternating rounds of "
            f"{args.per_round} images; CPU-time ratio {statistics.median(cpu_ratios):.3f}"
        )
        print(
            f"        images {source.shapes[0][1]}x{source.shapes[0][0]} ({len(index)} train), "
            f"img_size {args.img_size}, mosaic {hyp['mosaic']}, one thread, no workers, "
            f"reduced decode {args.reduced_decode}, cache {args.cache[0]}; median ms per image "
            f"yoloz {1000 * statistics.median(ours_s):.1f}, YOLOv5 "
            f"{1000 * statistics.median(theirs_s):.1f} (same process, not comparable across runs)"
        )
        if args.reduced_decode:
            d = decode_difference(ours, ref, args.compare)
            print(
                f"        reduced decode vs YOLOv5's load_image: same resized shape (same boxes) "
                f"for {100 * d['same_shape']:.0f} % of images; mean |pixel difference| "
                f"{d['mean_abs']:.2f} / 255, max {d['max_abs']:.0f}, PSNR {d['psnr']:.1f} dB"
            )
            print(f"        {augmented_difference(index, args.img_size, hyp, args.compare)}")
        print(f"        {machine_line()}")


# --------------------------------------------------------------------------- main


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=None, help="a data.yaml (default: synthetic)")
    parser.add_argument("--images", type=int, default=200, help="synthetic dataset size")
    parser.add_argument("--width", type=int, default=640, help="synthetic image width")
    parser.add_argument("--height", type=int, default=384, help="synthetic image height")
    parser.add_argument("--img-size", type=int, default=DEFAULT_IMG_SIZE)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    parser.add_argument("--batches", type=int, default=10)
    parser.add_argument(
        "--cache", nargs="+", default=["none"], choices=["none", "ram", "disk"], help="image cache"
    )
    parser.add_argument("--reduced-decode", action="store_true", help="reduced-size JPEG decode")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (model step)")
    parser.add_argument("--model", default="yolov5_n", help="training step to feed; none: skip")
    parser.add_argument("--steps", type=int, default=4, help="timed training steps")
    parser.add_argument(
        "--feed", action="store_true", help="steps fed by each loader in turn, A B A B"
    )
    parser.add_argument("--reference", action="store_true", help="paired ratio to YOLOv5")
    parser.add_argument("--rounds", type=int, default=10, help="--reference: alternating rounds")
    parser.add_argument("--per-round", type=int, default=20, help="--reference: images per round")
    parser.add_argument(
        "--compare", type=int, default=40, help="--reference --reduced-decode: images compared"
    )
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    data = args.data or ensure_synthetic_dataset(
        args.images, args.width, args.height, progress=False
    )
    if args.reference:
        reference(args, data)
    elif args.feed:
        fed_step_times(args, data)
    else:
        throughput(args, data)
    return 0


if __name__ == "__main__":
    run_tool(main)
