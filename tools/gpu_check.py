#!/usr/bin/env python
"""The GPU check: the ``pytest -m gpu`` tier, a short GPU quickstart and the fp16 latency.

Run on a CUDA machine (about 5 minutes on one recent GPU)::

    python tools/gpu_check.py                    # everything, figures printed at the end
    python tools/gpu_check.py --epochs 5 --json gpu_check.json

Prints the GPU, the versions, the tier's outcome, the quickstart's epoch time, mAP@0.5 and
small-object mAP@0.5 (yoloz_s, synthetic cones, 640 px, mixed precision, ``--epochs``
epochs), the training step of yolov5_s at 640, batch 16, in each speed mode against the
eager step (`tools/bench_train_step.py`: channels-last, compiled, as ``auto`` picks), and
batch-1 fp16 latency of yolov5_s and yoloz_s at 640 (eager; TensorRT when installed). Exits 1
when CUDA is missing or a step fails.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--epochs", type=int, default=3, help="quickstart epochs")
    parser.add_argument("--images", type=int, default=400, help="synthetic images")
    parser.add_argument("--skip-tests", action="store_true", help="skip the pytest tier")
    parser.add_argument("--json", dest="json_path", help="also write the figures here")
    return parser.parse_args(argv)


def run_tier() -> dict[str, Any]:
    """Runs ``pytest -m gpu tests/gpu`` and returns its exit code and last line."""
    start = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-m", "gpu", "tests/gpu", "-q", "-p", "no:cacheprovider"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    last = (done.stdout.strip().splitlines() or [""])[-1]
    return {"exit_code": done.returncode, "summary": last, "seconds": time.monotonic() - start}


def run_quickstart(epochs: int, images: int, folder: Path) -> dict[str, Any]:
    """The GPU quickstart, shortened to ``epochs``; returns its test figures and time."""
    start = time.monotonic()
    command = [
        sys.executable,
        "-m",
        "yoloz.cli.train",
        "experiment=quickstart_gpu",
        "model=yoloz_s",
        f"trainer.max_epochs={epochs}",
        f"data.synthetic.num_images={images}",
        "logger=none",
        f"hydra.run.dir={folder}",
    ]
    subprocess.run(command, cwd=ROOT, check=True)
    seconds = time.monotonic() - start
    results = json.loads((folder / "results.json").read_text())
    metrics = results["metrics"]
    return {
        "epochs": epochs,
        "seconds": seconds,
        "map50": metrics["map50"],
        "map50_small": metrics.get("map50_small"),
        "latency_ms": results.get("latency_ms"),
        "latency_precision": results.get("latency", {}).get("precision"),
    }


def fp16_latency(folder: Path) -> dict[str, Any]:
    """Batch-1 fp16 latency of yolov5_s and yoloz_s at 640 (eager; TensorRT if installed)."""
    from yoloz import build_model
    from yoloz.callbacks import LatencyCallback

    def images():
        while True:
            yield torch.randint(0, 255, (3, 640, 640), dtype=torch.uint8)

    out: dict[str, Any] = {}
    for name in ("yolov5_s", "yoloz_s"):
        timer = LatencyCallback(num_images=100, warmup=20, log=False)
        out[f"{name} eager fp16 ms"] = timer.measure(build_model(name, 4), images(), "cuda")[
            "inference_ms"
        ]
        try:
            import tensorrt  # noqa: F401
        except ImportError:
            continue
        from yoloz.export import export, load_runtime

        export(
            model=name,
            format="tensorrt",
            half=True,
            dynamic=False,
            device="cuda",
            out=folder / name,
        )
        runtime = load_runtime(folder / name, device="cuda")
        out[f"{name} tensorrt fp16 ms"] = timer.measure(runtime, images(), "cuda")["inference_ms"]
    return out


def train_step_figures() -> dict[str, Any]:
    """Step time of yolov5_s at 640, batch 16, per speed mode, and its ratio to eager fp32."""
    sys.path.insert(0, str(ROOT / "tools"))
    import bench_train_step

    modes = {
        "channels_last": {"channels_last": True, "compile": False},
        "auto": {},
        "compiled": {"channels_last": True, "compile": True},
    }
    out: dict[str, Any] = {}
    for label, speed in modes.items():
        try:
            row = bench_train_step.bench(
                "yolov5_s", 640, 16, 10, 3, "cuda", versus_eager=True, speed=speed
            )
        except Exception as exc:  # noqa: BLE001 - a figure missing, not the whole check
            out[label] = f"failed: {type(exc).__name__}: {exc}"
            continue
        out[label] = {"step_s": row["step_s"], "ratio_to_eager": row["reference_ratio"]}
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; nothing to check", file=sys.stderr)
        return 1
    figures: dict[str, Any] = {
        "gpu": torch.cuda.get_device_name(0),
        "gpus": torch.cuda.device_count(),
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
    }
    if not args.skip_tests:
        figures["tier"] = run_tier()
    with tempfile.TemporaryDirectory() as tmp:
        figures["quickstart"] = run_quickstart(args.epochs, args.images, Path(tmp) / "run")
        figures["train_step"] = train_step_figures()
        figures["latency"] = fp16_latency(Path(tmp) / "exports")
    print(json.dumps(figures, indent=2, default=str))
    if args.json_path:
        Path(args.json_path).write_text(json.dumps(figures, indent=2, default=str))
    tier = figures.get("tier")
    return 1 if tier is not None and tier["exit_code"] != 0 else 0


if __name__ == "__main__":
    sys.exit(main())
