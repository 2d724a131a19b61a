#!/usr/bin/env python
"""End-to-end parity with YOLOv5: its own train.py against yoloz's yolov5_n, same data and recipe.

Both implementations train from scratch on the same synthetic cones (800 images, generator seed
0, split 65:15:20) with the same protocol and seeds; every finished run's ``best`` and ``last``
checkpoints are then tested by ONE evaluator, yoloz's (`yoloz.tasks.test.run_test`: val.py NMS,
COCO mAP, size bins, per-class AP), so the evaluators cannot differ. A YOLOv5 checkpoint is read
with `yoloz.models.import_yolov5` (its EMA weights, as YOLOv5 saves them).

The YOLOv5 side is the ``yolov5`` package from PyPI (v7.0 code), run in its own virtualenv (the
README's ``ref`` environment: ``python -m venv --system-site-packages ref && ref/bin/pip install
yolov5 "setuptools<80"``). Its ``train.py`` runs unmodified except for what a protocol lists in
``yolov5_patches`` (printed with every run): the study protocol trains without gradient
accumulation, which YOLOv5 hard-codes as ``nbs = 64``, so that line becomes ``nbs = 16``. Its
environment also gets what v7.0 code needs under today's libraries, none of which changes
training: ``np.trapz`` (removed in NumPy 2) points at ``np.trapezoid``, its plotting font is
a local copy of matplotlib's DejaVu Sans (it would download Arial.ttf), and
``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1`` lets it re-read its own checkpoints at the end.

Protocols:

- ``study``: the CPU study's recipe (256 px, 20 epochs, batch 16 without accumulation, AdamW,
  lr0 0.002, warm-up 1 epoch, which YOLOv5 stretches to its 100-iteration minimum; yoloz keeps
  that minimum too).
- ``scratch_low``: YOLOv5's default recipe (SGD, hyp.scratch-low, nominal batch 64) at 256 px
  for 20 epochs.

Usage::

    python tools/parity_yolov5.py run --protocol study --impl yolov5 --seeds 0 1 2
    python tools/parity_yolov5.py run --protocol study --impl yoloz --seeds 0 1 2
    python tools/parity_yolov5.py run --protocol study --impl yoloz_lr_nolag --seeds 0
    python tools/parity_yolov5.py report --protocol study      # reports/parity/study/

``yoloz_<option>`` trains yoloz with one of `YOLOZ_OPTIONS`, the deviations from YOLOv5 that
stay available as options (off by default), so their effect is measured the same way.

Run folders (checkpoints) go under ``runs/parity/<protocol>/<impl>-seed<S>``; the small files
(per-epoch results.csv, the evaluations, anchors) are copied to
``reports/parity/<protocol>/runs/``. A job whose evaluation exists there is skipped.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "runs" / "parity"
REPORTS = ROOT / "reports" / "parity"
REF_PYTHON = ROOT / "ref" / "bin" / "python"
NUM_IMAGES, DATA_SEED, IMG_SIZE, EPOCHS, BATCH = 800, 0, 256, 20, 16
#: yoloz with one deviation from YOLOv5 that stays an option (off by default), to measure it.
YOLOZ_OPTIONS = {
    "yoloz_lr_nolag": ["module.lr_lag=false"],
    "yoloz_anchor_fittest": ["module.anchor_init=fittest"],
    "yoloz_box_1px": ["hyp.min_box_side=1.0"],
}
IMPLS = ("yolov5", "yoloz", *YOLOZ_OPTIONS)
CHECKPOINTS = ("best", "last")
CLASS_NAMES = ("yellow", "blue", "orange", "large_orange")


@dataclass(frozen=True)
class Protocol:
    """One training recipe, spelled for both implementations.

    Attributes:
        name: Protocol key.
        optimizer: YOLOv5's ``--optimizer`` (and yoloz's ``hyp.optimizer``).
        hyp: Values that differ from hyp.scratch-low (both sides).
        nominal_batch: Batch the gradients are accumulated to.
        yolov5_patches: ``(old, new)`` source replacements applied to YOLOv5's train.py.
    """

    name: str
    optimizer: str
    hyp: dict[str, float] = field(default_factory=dict)
    nominal_batch: int = 64
    yolov5_patches: tuple[tuple[str, str], ...] = ()

    def yoloz_overrides(self) -> list[str]:
        """The ``yoloz-train`` command line of this protocol (without the seed)."""
        return [
            "experiment=study_yolov5",
            "scale=n",
            f"img_size={IMG_SIZE}",
            f"batch_size={BATCH}",
            f"nominal_batch_size={self.nominal_batch}",
            "workers=2",
            f"trainer.max_epochs={EPOCHS}",
            f"hyp.optimizer={self.optimizer}",
            *(f"hyp.{key}={value}" for key, value in self.hyp.items()),
            f"data.synthetic.num_images={NUM_IMAGES}",
            f"data.synthetic.seed={DATA_SEED}",
            "test_after_fit=false",
            "trainer.enable_model_summary=false",
        ]


PROTOCOLS = {
    "study": Protocol(
        "study",
        "AdamW",
        {"lr0": 0.002, "warmup_epochs": 1.0},
        nominal_batch=BATCH,
        yolov5_patches=(
            ("nbs = 64  # nominal batch size", f"nbs = {BATCH}  # nominal batch size"),
        ),
    ),
    "scratch_low": Protocol("scratch_low", "SGD"),
}


def job_name(impl: str, seed: int) -> str:
    """``<impl>-seed<S>``."""
    return f"{impl}-seed{seed}"


def report_dir(protocol: Protocol) -> Path:
    """``reports/parity/<protocol>``."""
    return REPORTS / protocol.name


# ------------------------------------------------------------------------------------- data


def yolov5_data_yaml() -> Path:
    """A private copy of the synthetic cones with a YOLOv5 ``data.yaml``.

    YOLOv5 writes label caches beside the labels, so it never sees yoloz's cached dataset itself.
    """
    import yaml

    from yoloz.data.synthetic import ensure_synthetic_dataset

    source = ensure_synthetic_dataset(num_images=NUM_IMAGES, seed=DATA_SEED).parent
    target = WORK / "data" / source.name
    if not target.is_dir():
        shutil.copytree(source, target.with_name(target.name + ".tmp"), dirs_exist_ok=True)
        os.rename(target.with_name(target.name + ".tmp"), target)
    data = {
        "path": str(target),
        "train": "images/train",
        "val": "images/val",
        "test": "images/test",
        "nc": len(CLASS_NAMES),
        "names": list(CLASS_NAMES),
    }
    path = WORK / "data" / "yolov5_data.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


# ---------------------------------------------------------------------------------- training


def yolov5_config_dir() -> Path:
    """YOLOv5's settings folder with its plotting font in place.

    YOLOv5 would download Arial.ttf before reading the dataset; matplotlib's DejaVu Sans stands
    in, so nothing is downloaded.
    """
    import matplotlib

    folder = WORK / "yolov5_config"
    folder.mkdir(parents=True, exist_ok=True)
    font = Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf"
    if not (folder / "Arial.ttf").is_file():
        shutil.copy2(font, folder / "Arial.ttf")
    return folder


def train_yolov5_here(protocol: Protocol, seed: int, run_dir: Path, data_yaml: Path) -> None:
    """Runs YOLOv5's train.py in this process (the ``ref`` python), patched as listed."""
    import numpy as np
    import yaml

    if not hasattr(np, "trapz"):  # YOLOv5 v7.0 integrates AP with np.trapz, gone in NumPy 2
        np.trapz = np.trapezoid
    import yolov5
    import yolov5.train as upstream

    package = Path(yolov5.__file__).parent
    source = Path(upstream.__file__).read_text()
    for old, new in protocol.yolov5_patches:
        if source.count(old) != 1:
            raise SystemExit(f"YOLOv5 train.py: patch target {old!r} not found exactly once")
        source = source.replace(old, new)
        print(f"YOLOv5 train.py patched: {old!r} -> {new!r}", flush=True)
    exec(compile(source, upstream.__file__, "exec"), upstream.__dict__)  # noqa: S102
    hyp = yaml.safe_load((package / "data" / "hyps" / "hyp.scratch-low.yaml").read_text())
    hyp.update(protocol.hyp)
    run_dir.mkdir(parents=True, exist_ok=True)
    hyp_path = run_dir.parent / f"{run_dir.name}_hyp.yaml"
    hyp_path.write_text(yaml.safe_dump(hyp, sort_keys=False))
    upstream.run(
        data=str(data_yaml),
        cfg=str(package / "models" / "yolov5n.yaml"),
        weights="",
        hyp=str(hyp_path),
        epochs=EPOCHS,
        batch_size=BATCH,
        imgsz=IMG_SIZE,
        optimizer=protocol.optimizer,
        seed=seed,
        workers=2,
        device="cpu",
        project=str(run_dir.parent),
        name=run_dir.name,
        exist_ok=True,
        noplots=True,
    )


def train(protocol: Protocol, impl: str, seed: int, ref_python: Path, threads: int) -> Path:
    """Trains one job in a child process with ``threads`` torch threads; returns its folder."""
    run_dir = WORK / protocol.name / job_name(impl, seed)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    if impl == "yolov5":
        data_yaml = yolov5_data_yaml()
        command = [str(ref_python), __file__, "_yolov5-job", protocol.name, str(seed)]
        command += [str(run_dir), str(data_yaml)]
        env["YOLOV5_CONFIG_DIR"] = str(yolov5_config_dir())
        # YOLOv5 v7.0 re-reads its own checkpoints with torch.load's pre-2.6 default
        env["TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"] = "1"
    else:
        resume = run_dir / "last.ckpt"
        command = [sys.executable, "-m", "yoloz.cli.train"]
        if resume.is_file():
            command += [f"resume={resume}"]
        else:
            command += [*protocol.yoloz_overrides(), *YOLOZ_OPTIONS.get(impl, [])]
            command += [f"seed={seed}", f"hydra.run.dir={run_dir}"]
    print(" ".join(command), flush=True)
    subprocess.run(command, check=True, cwd=ROOT, env=env)
    return run_dir


# -------------------------------------------------------------------------------- evaluation


def checkpoint_path(impl: str, run_dir: Path, which: str) -> Path:
    """The ``best``/``last`` checkpoint of a run folder."""
    return run_dir / "weights" / f"{which}.pt" if impl == "yolov5" else run_dir / f"{which}.ckpt"


def module_of(impl: str, path: Path) -> Any:
    """A `YoloZModule` evaluating the checkpoint's (EMA) weights."""
    from yoloz.loading import load_module
    from yoloz.models import import_yolov5, model_config
    from yoloz.module import YoloZModule

    if impl != "yolov5":
        return load_module(path)
    detector = import_yolov5(path)
    module = YoloZModule(
        model_config("yolov5_n"),
        len(CLASS_NAMES),
        list(CLASS_NAMES),
        {},
        img_size=IMG_SIZE,
        ema_decay=0.0,
    )
    module.model.load_state_dict(detector.state_dict())
    return module.eval()


def evaluate(impl: str, run_dir: Path, which: str, out_dir: Path) -> dict[str, Any]:
    """Tests one checkpoint on the test split with yoloz's evaluator; returns the metrics."""
    from yoloz.callbacks import LatencyCallback, SizeBinnedMAPCallback
    from yoloz.data.datamodule import YoloDataModule
    from yoloz.tasks.test import run_test

    module = module_of(impl, checkpoint_path(impl, run_dir, which))
    datamodule = YoloDataModule(
        "synthetic",
        img_size=IMG_SIZE,
        stride=module.eval_model.size_divisibility,
        batch_size=BATCH,
        num_workers=2,
        synthetic={"num_images": NUM_IMAGES, "seed": DATA_SEED},
        progress=False,
    )
    callbacks = [
        SizeBinnedMAPCallback(class_subset=["yellow", "blue"]),
        LatencyCallback(num_images=1, warmup=0),
    ]
    trainer = {"accelerator": "cpu", "devices": 1, "enable_progress_bar": False}
    results = run_test(module, datamodule, trainer, out_dir / f"eval_{which}", callbacks=callbacks)
    anchors = module.eval_model.head.anchors.detach().cpu().tolist()
    return {"metrics": results["metrics"], "anchors": anchors}


def finish(protocol: Protocol, impl: str, seed: int, run_dir: Path) -> None:
    """Evaluates both checkpoints and copies the small files to the report folder."""
    kept = report_dir(protocol) / "runs" / job_name(impl, seed)
    kept.mkdir(parents=True, exist_ok=True)
    evaluations = {which: evaluate(impl, run_dir, which, run_dir) for which in CHECKPOINTS}
    for name in ("results.csv", "anchors.yaml", "hyp.yaml", "opt.yaml", "config.yaml"):
        if (run_dir / name).is_file():
            shutil.copy2(run_dir / name, kept / name)
    (kept / "evaluation.json").write_text(json.dumps(evaluations, indent=2) + "\n")


def run_jobs(
    protocol: Protocol, impl: str, seeds: Sequence[int], ref_python: Path, threads: int
) -> None:
    """Trains and evaluates every job not yet in the report folder."""
    for seed in seeds:
        if (report_dir(protocol) / "runs" / job_name(impl, seed) / "evaluation.json").is_file():
            print(f"{job_name(impl, seed)}: done, skipped", flush=True)
            continue
        run_dir = train(protocol, impl, seed, ref_python, threads)
        finish(protocol, impl, seed, run_dir)


# ------------------------------------------------------------------------------------- command


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Command-line arguments."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate jobs")
    run.add_argument("--protocol", choices=sorted(PROTOCOLS), default="study")
    run.add_argument("--impl", choices=IMPLS, required=True)
    run.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    run.add_argument("--ref-python", type=Path, default=REF_PYTHON)
    run.add_argument(
        "--threads",
        type=int,
        default=2,
        help="torch threads of the training (1 when two jobs share a 2-core machine)",
    )
    evaluate_only = sub.add_parser("evaluate", help="re-evaluate finished jobs")
    evaluate_only.add_argument("--protocol", choices=sorted(PROTOCOLS), default="study")
    evaluate_only.add_argument("--impl", choices=IMPLS, required=True)
    evaluate_only.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    report = sub.add_parser("report", help="write reports/parity/<protocol>")
    report.add_argument("--protocol", choices=sorted(PROTOCOLS), default="study")
    job = sub.add_parser("_yolov5-job", help=argparse.SUPPRESS)
    job.add_argument("protocol")
    job.add_argument("seed", type=int)
    job.add_argument("run_dir", type=Path)
    job.add_argument("data_yaml", type=Path)
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point."""
    args = parse_args(argv)
    if args.command == "_yolov5-job":
        train_yolov5_here(PROTOCOLS[args.protocol], args.seed, args.run_dir, args.data_yaml)
        return 0
    protocol = PROTOCOLS[args.protocol]
    if args.command == "run":
        if args.impl == "yolov5" and not args.ref_python.is_file():
            raise SystemExit(
                f"{args.ref_python}: no YOLOv5 environment (see this file's docstring)"
            )
        run_jobs(protocol, args.impl, args.seeds, args.ref_python, args.threads)
    elif args.command == "evaluate":
        for seed in args.seeds:
            finish(protocol, args.impl, seed, WORK / protocol.name / job_name(args.impl, seed))
    if args.command in ("run", "report"):
        from parity_report import write_report

        write_report(report_dir(protocol), protocol.name)
    return 0


if __name__ == "__main__":
    sys.exit(main())
