"""Batch-1 inference latency of model presets, fused, on the CPU (or a given device).

Each preset is built, BatchNorm is folded into the convolutions, and the model runs in eval
mode (decoding included, no NMS) under ``torch.inference_mode``. After the warm-up runs, the
models are timed round-robin (one run of each model per round), so a change in the machine's
load during the benchmark affects every model alike. Every model is compared with the YOLOv5
baseline of its scale (``yoloz_s`` with ``yolov5_s``), which is added to the run when it was
not asked for.

With ``--reference``, the upstream YOLOv5 v7.0 implementation (the ``yolov5`` package from
PyPI, which yoloz does not depend on; its v7.0 detection models are the v6 architecture) is built
from its own model YAML for every ``yolov5_<scale>`` in the run, fused with its own ``fuse()``,
and timed in the same rounds, so the ``yolov5_<scale>`` rows also show their ratio to the
reference measured on the same machine at the same moment.

With ``--ultralytics yolo26n-p2.yaml`` (run by an interpreter that has the ``ultralytics``
package, e.g. the virtualenv of ``tools/ultralytics_study.py``), Ultralytics' model of that
config is built with ``--num-classes`` classes, fused with its own ``fuse()`` and timed in the
same rounds; its row gives the median of the paired ratios to ``yolov5_<--scale>``. Its eval
forward is its whole inference (YOLO26's end-to-end head selects its boxes inside it), while
yoloz's rows stop before NMS.

With ``--backend onnxruntime openvino`` (and ``torchscript``) each model is also exported by
`yoloz.export.export` (the same fused weights, fixed 1x3xSxS input, self-checked) and timed
through `yoloz.export.runtime` in the same rounds; ``--int8`` adds the static int8 export of
each ONNX Runtime / OpenVINO model (calibrated on ``--calib-images`` images of ``--calib``).
Their rows give the median of the per-round ratios to the eager model (and int8 to its fp32
export).

Example::

    python tools/bench_latency.py yolov5_n yolov5_s yoloz_n yoloz_s --img-size 640 --threads 2
    python tools/bench_latency.py yolov5_s --reference --runs 100
    python tools/bench_latency.py study --runs 30   # every study_* variant against yolov5_s
    python tools/bench_latency.py study --scale n --img-size 256   # the variants at N
    python tools/bench_latency.py yolov5_s --backend onnxruntime openvino --int8 --runs 30
    ../venv-ultra/bin/python tools/bench_latency.py yolov5_n yoloz_n --scale n --img-size 256 \
        --threads 1 --num-classes 4 --ultralytics yolo26n-p2.yaml --runs 60
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from reference_yolov5 import model_yaml, quiet_upstream, require_yolov5
from torch import nn

import yoloz
from yoloz.config import compose, config_options
from yoloz.export.formats import BACKENDS, FORMATS
from yoloz.host import HostLoad
from yoloz.models import model_config, size_divisibility
from yoloz.models.builder import build_model_from_config
from yoloz.models.summary import count_gflops, count_parameters
from yoloz.ops import DEFAULT_IMG_SIZE


@dataclass
class LatencyRow:
    """One model's measurements."""

    model: str
    params: int
    gflops: float
    median_ms: float
    p90_ms: float
    min_ms: float
    baseline: str
    ratio: float
    reference_ratio: float = float("nan")
    backend: str = "torch"
    torch_ratio: float = float("nan")
    fp32_ratio: float = float("nan")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "presets",
        nargs="+",
        help=f"presets ({', '.join(yoloz.list_models())}), experiment overlays (study_fpn, ...) "
        "or `study` for every study_* experiment",
    )
    parser.add_argument(
        "--img-size", type=int, default=DEFAULT_IMG_SIZE, help="square input size (pixels)"
    )
    parser.add_argument(
        "--scale",
        default="s",
        choices=config_options("scale"),
        help="scale of the experiment overlays (their `scale=`)",
    )
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--warmup", type=int, default=3, help="untimed runs per model")
    parser.add_argument("--runs", type=int, default=20, help="timed runs per model")
    parser.add_argument("--num-classes", type=int, default=80, help="classes of the head")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument(
        "--channels-last",
        action="store_true",
        help="run models and input in channels-last memory format (faster convolutions on CPU)",
    )
    parser.add_argument(
        "--reference",
        action="store_true",
        help="also time the upstream YOLOv5 v7.0 models (needs `pip install yolov5`) for every "
        "yolov5_<scale> in the run",
    )
    parser.add_argument(
        "--ultralytics",
        nargs="+",
        default=[],
        metavar="CONFIG",
        help="also time Ultralytics' model of these configs (e.g. yolo26n-p2.yaml; needs "
        "`pip install ultralytics`) against yolov5_<--scale>",
    )
    parser.add_argument(
        "--backend",
        nargs="+",
        default=["torch"],
        choices=["torch", *RUNTIME_BACKENDS],
        help="runtimes to time beside eager torch (exports of the same weights)",
    )
    parser.add_argument(
        "--int8", action="store_true", help="also the static int8 export of onnxruntime/openvino"
    )
    parser.add_argument("--calib", default="synthetic", help="int8 calibration data (data.yaml)")
    parser.add_argument("--calib-images", type=int, default=32, help="int8 calibration images")
    parser.add_argument("--json", dest="json_path", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    multiple = input_multiple(with_baselines(expand_study(args.presets), args.scale), args.scale)
    if args.img_size % multiple or args.img_size <= 0:
        parser.error(
            f"--img-size must be a positive multiple of {multiple} (the models' "
            f"size_divisibility), got {args.img_size}"
        )
    if args.runs < 1 or args.warmup < 0 or args.threads < 1:
        parser.error("--runs and --threads must be >= 1 and --warmup >= 0")
    return args


STUDY = "study"


@functools.cache
def experiment_names() -> list[str]:
    """Returns the experiment overlays in ``conf/experiment/`` (e.g. ``study_fpn``)."""
    return config_options("experiment")


def expand_study(names: Sequence[str]) -> list[str]:
    """Replaces the word ``study`` by every ``study_*`` experiment, in the README's order."""
    expanded: list[str] = []
    for name in names:
        expanded += (
            [e for e in experiment_names() if e.startswith("study_")] if name == STUDY else [name]
        )
    return expanded


@functools.cache
def experiment_model_config(experiment: str, scale: str = "s") -> dict:
    """Composes ``experiment=<name> scale=<scale>``; returns its model config."""
    cfg = compose("train", [f"experiment={experiment}", f"scale={scale}"])
    return OmegaConf.to_container(cfg.model, resolve=True)


def baseline_of(name: str, scale: str = "s") -> str:
    """Returns the YOLOv5 preset of the same scale (``yoloz_s`` -> ``yolov5_s``).

    An experiment's baseline is the YOLOv5 preset of the scale of the model it overrides at
    the overlays' ``scale`` (``study_fpn`` -> ``yolov5_s``; at scale n ``yolov5_n``).
    """
    if name in experiment_names():
        name = str(experiment_model_config(name, scale)["name"])
    return f"yolov5_{name.rsplit('_', 1)[-1]}"


def with_baselines(names: Sequence[str], scale: str = "s") -> list[str]:
    """Returns the names plus any missing same-scale baselines, baselines first."""
    known = yoloz.list_models()
    ordered: list[str] = []
    for name in names:
        baseline = baseline_of(name, scale)
        # An unknown preset is kept: build_model then fails with the list of presets.
        for item in (baseline, name) if baseline in known else (name,):
            if item not in ordered:
                ordered.append(item)
    return ordered


def model_config_of(name: str, scale: str = "s") -> dict | None:
    """The model config of a preset or an experiment overlay; None for an unknown name."""
    if name in experiment_names():
        return experiment_model_config(name, scale)
    if name in yoloz.list_models():
        return model_config(name)
    return None


def input_multiple(names: Sequence[str], scale: str = "s") -> int:
    """The input multiple every named model accepts (their configs' ``size_divisibility``).

    Asked of the configs, before any model is built, so a bad ``--img-size`` fails at once;
    an unknown name is left to `build`, which lists the presets.
    """
    configs = [model_config_of(name, scale) for name in names]
    return math.lcm(*(size_divisibility(config) for config in configs if config))


def build(name: str, num_classes: int, scale: str = "s") -> nn.Module:
    """Builds a preset (``yoloz_s``) or the model of an experiment overlay (``study_fpn``)."""
    if name in experiment_names():
        return build_model_from_config(experiment_model_config(name, scale), num_classes)
    return yoloz.build_model(name, num_classes=num_classes)


def prepare(
    name: str,
    num_classes: int,
    device: torch.device,
    memory_format: torch.memory_format,
    scale: str = "s",
) -> tuple[nn.Module, int]:
    """Builds a model; returns it fused in eval mode, and its (unfused) parameter count."""
    model = build(name, num_classes, scale)
    params = count_parameters(model)
    return model.to(device).eval().fuse().to(memory_format=memory_format), params


REFERENCE_PREFIX = "reference "
#: Runtimes ``--backend`` offers besides eager torch (those that run on the CPU), and the
#: export format each runs (its own); int8 where that format offers it.
RUNTIME_BACKENDS = {
    name: backend.formats[0] for name, backend in BACKENDS.items() if name != "tensorrt"
}
INT8_BACKENDS = tuple(name for name, fmt in RUNTIME_BACKENDS.items() if FORMATS[fmt].int8)


def backend_row(name: str, backend: str, int8: bool = False) -> str:
    """Row name of a model run by a runtime: ``yolov5_s [onnxruntime int8]``."""
    return f"{name} [{backend}{' int8' if int8 else ''}]"


def prepare_runtimes(
    name: str, model: nn.Module, args: argparse.Namespace, folder: Path
) -> dict[str, tuple[object, str, bool]]:
    """Exports a fused model for every ``--backend`` (and int8); returns row -> runtime."""
    from yoloz.export import export, load_runtime

    runtimes: dict[str, tuple[object, str, bool]] = {}
    for backend in [b for b in args.backend if b != "torch"]:
        variants = [False, True] if args.int8 and backend in INT8_BACKENDS else [False]
        for int8 in variants:
            out = folder / f"{name}_{backend}{'_int8' if int8 else ''}"
            export(
                model=model,
                format=RUNTIME_BACKENDS[backend],
                img_size=args.img_size,
                dynamic=False,
                out=out,
                int8=int8,
                calib=args.calib if int8 else None,
                calib_images=args.calib_images,
                overwrite=True,
            )
            runtimes[backend_row(name, backend, int8)] = (
                load_runtime(out, backend=backend),
                backend,
                int8,
            )
    return runtimes


def paired_ratio(times: dict[str, list[float]], name: str, other: str) -> float:
    """Median over rounds of ``times[name][i] / times[other][i]`` (nan without ``other``)."""
    if other not in times:
        return float("nan")
    return statistics.median(a / b for a, b in zip(times[name], times[other], strict=True))


def reference_name(preset: str) -> str:
    """Returns the row name of the upstream model timed beside ``preset``."""
    return REFERENCE_PREFIX + preset


def prepare_reference(
    preset: str, num_classes: int, device: torch.device, memory_format: torch.memory_format
) -> tuple[nn.Module, int]:
    """Builds the upstream YOLOv5 model of a ``yolov5_<scale>`` preset, fused, in eval mode.

    Raises:
        SystemExit: when the ``yolov5`` package is not installed.
    """
    (yolo,) = require_yolov5("models.yolo")
    config = model_yaml(preset)
    with quiet_upstream():
        model = yolo.Model(str(config), ch=3, nc=num_classes)
        params = count_parameters(model)
        model = model.to(device).eval().fuse().to(memory_format=memory_format)
    return model, params


ULTRALYTICS_PREFIX = "ultralytics "


def ultralytics_row(config: str) -> str:
    """Row name of an Ultralytics model: ``ultralytics yolo26n-p2``."""
    return ULTRALYTICS_PREFIX + Path(config).stem


def prepare_ultralytics(
    config: str, num_classes: int, device: torch.device, memory_format: torch.memory_format
) -> tuple[nn.Module, int]:
    """Builds Ultralytics' detection model of ``config``, fused, in eval mode.

    Raises:
        SystemExit: When the ``ultralytics`` package is not installed.
    """
    try:
        from ultralytics.nn.tasks import DetectionModel
    except ImportError:
        raise SystemExit(
            f"bench_latency: --ultralytics needs the ultralytics package, which {sys.executable} "
            "lacks (pip install ultralytics, in a virtualenv of its own)"
        ) from None
    model = DetectionModel(config, ch=3, nc=num_classes, verbose=False)
    params = count_parameters(model)
    model = model.to(device).eval().fuse(verbose=False).to(memory_format=memory_format)
    return model, params


@torch.inference_mode()
def time_round_robin(
    models: dict[str, nn.Module], image: torch.Tensor, warmup: int, runs: int
) -> dict[str, list[float]]:
    """Times each model ``runs`` times, one run of each per round; returns milliseconds."""
    for model in models.values():
        for _ in range(warmup):
            model(image)
    times: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(runs):
        for name, model in models.items():
            _synchronize(image.device)
            start = time.perf_counter()
            model(image)
            _synchronize(image.device)
            times[name].append((time.perf_counter() - start) * 1000.0)
    return times


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@torch.inference_mode()
def matmul_gflops(device: torch.device, size: int = 2048, repeats: int = 3) -> float:
    """Measures fp32 matmul throughput (best of ``repeats``), a gauge of the machine's load."""
    a = torch.rand(size, size, device=device)
    b = torch.rand(size, size, device=device)
    best = float("inf")
    for _ in range(repeats):
        _synchronize(device)
        start = time.perf_counter()
        torch.mm(a, b)
        _synchronize(device)
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


def benchmark(args: argparse.Namespace) -> list[LatencyRow]:
    """Runs the benchmark described by the parsed arguments."""
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    names = with_baselines(expand_study(args.presets), args.scale)
    memory_format = torch.channels_last if args.channels_last else torch.contiguous_format
    models: dict[str, nn.Module] = {}
    params: dict[str, int] = {}
    gflops: dict[str, float] = {}
    for name in names:
        models[name], params[name] = prepare(
            name, args.num_classes, device, memory_format, args.scale
        )
        gflops[name] = count_gflops(models[name], args.img_size)
    if args.reference:
        for name in [name for name in names if name.startswith("yolov5_")]:
            ref = reference_name(name)
            models[ref], params[ref] = prepare_reference(
                name, args.num_classes, device, memory_format
            )
            gflops[ref] = count_gflops(models[ref], args.img_size)
    for config in args.ultralytics:
        row = ultralytics_row(config)
        models[row], params[row] = prepare_ultralytics(
            config, args.num_classes, device, memory_format
        )
        gflops[row] = count_gflops(models[row], args.img_size)
    runtime_of: dict[str, tuple[str, str, bool]] = {}  # row -> (model name, backend, int8)
    with tempfile.TemporaryDirectory() as tmp:  # the exports live while they are timed
        for name in names:
            exported = prepare_runtimes(name, models[name], args, Path(tmp))
            for row, (runtime, backend, int8) in exported.items():
                models[row] = runtime  # type: ignore[assignment]
                params[row], gflops[row] = params[name], gflops[name]
                runtime_of[row] = (name, backend, int8)
        return _timed_rows(models, params, gflops, runtime_of, args, device, memory_format)


def _timed_rows(
    models: dict[str, nn.Module],
    params: dict[str, int],
    gflops: dict[str, float],
    runtime_of: dict[str, tuple[str, str, bool]],
    args: argparse.Namespace,
    device: torch.device,
    memory_format: torch.memory_format,
) -> list[LatencyRow]:
    """Times every model round-robin and turns the times into rows."""
    image = torch.rand(1, 3, args.img_size, args.img_size, device=device)
    image = image.contiguous(memory_format=memory_format)
    args.matmul_gflops = matmul_gflops(device)
    times = time_round_robin(models, image, args.warmup, args.runs)
    medians = {name: statistics.median(values) for name, values in times.items()}
    rows = []
    for row in _torch_rows(models, params, gflops, times, medians, args):
        if row.model in runtime_of:
            name, backend, int8 = runtime_of[row.model]
            row.baseline, row.ratio = baseline_of(name, args.scale), float("nan")
            row.backend = backend + (" int8" if int8 else "")
            row.torch_ratio = paired_ratio(times, row.model, name)
            if int8:
                row.fp32_ratio = paired_ratio(times, row.model, backend_row(name, backend))
        if row.model.startswith(ULTRALYTICS_PREFIX):
            row.baseline = f"yolov5_{args.scale}"
            row.ratio = paired_ratio(times, row.model, row.baseline)
        rows.append(row)
    return rows


def _torch_rows(
    models: dict[str, nn.Module],
    params: dict[str, int],
    gflops: dict[str, float],
    times: dict[str, list[float]],
    medians: dict[str, float],
    args: argparse.Namespace,
) -> list[LatencyRow]:
    """One row per timed model, with its ratios to the baseline and the reference.

    The ratios are medians over rounds of the paired ratios (`paired_ratio`), so a change of
    the machine's load between rounds cancels.
    """
    return [
        LatencyRow(
            model=name,
            params=params[name],
            gflops=gflops[name],
            median_ms=medians[name],
            p90_ms=float(np.percentile(times[name], 90)),
            min_ms=min(times[name]),
            baseline=baseline_of(name, args.scale),
            ratio=paired_ratio(times, name, baseline_of(name, args.scale)),
            reference_ratio=paired_ratio(times, name, reference_name(name)),
        )
        for name in models
    ]


def format_table(rows: Sequence[LatencyRow], args: argparse.Namespace) -> str:
    """Formats the rows as a Markdown table with a one-line description of the setup."""
    header = (
        f"batch 1, {args.img_size}x{args.img_size}, fused, "
        f"{'channels-last' if args.channels_last else 'contiguous'}, {args.threads} thread(s), "
        f"device {args.device}, {args.warmup} warm-up + {args.runs} timed runs per model, "
        f"torch {torch.__version__}; 2048^3 fp32 matmul {args.matmul_gflops:.0f} GFLOP/s"
    )
    columns = "| model | params | GFLOPs | median ms | p90 ms | min ms | paired ratio to baseline |"
    rule = "|---|---:|---:|---:|---:|---:|---|"
    if args.reference:
        columns += " paired ratio to reference |"
        rule += "---:|"
    runtimes = any(row.backend != "torch" for row in rows)
    if runtimes:
        columns += " backend | paired ratio to torch | int8: paired ratio to fp32 |"
        rule += "---|---:|---:|"
    lines = [header, "", columns, rule]
    for row in rows:
        line = (
            f"| {row.model} | {row.params:,} | {row.gflops:.1f} | {row.median_ms:.1f} | "
            f"{row.p90_ms:.1f} | {row.min_ms:.1f} | {row.ratio:.2f} x {row.baseline} |"
        )
        if args.reference:
            line += " |" if math.isnan(row.reference_ratio) else f" {row.reference_ratio:.3f} |"
        if runtimes:
            line = line.replace(" | nan x ", " | - ") if math.isnan(row.ratio) else line
            line += f" {row.backend} |"
            for value in (row.torch_ratio, row.fp32_ratio):
                line += " |" if math.isnan(value) else f" {value:.3f} |"
        lines.append(line)
    return "\n".join(lines)


def host_record(load: HostLoad, threads: int) -> dict:
    """The machine beside a timing: CPU model, cores, load and torch's CPU instruction set."""
    return {**load.describe(threads), "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    with HostLoad() as load:
        rows = benchmark(args)
    host = host_record(load, args.threads)
    print(format_table(rows, args))
    print(
        f"\n{host['cpu_model']} ({host['cpu_count']} cores, torch {host['cpu_capability']}); "
        f"other processes used {host['host_other_share']} of the cores while timing"
    )
    if args.json_path:
        record = {"setup": vars(args), "host": host, "rows": [asdict(row) for row in rows]}
        with open(args.json_path, "w", encoding="utf-8") as file:
            json.dump(record, file, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
