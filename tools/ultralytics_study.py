#!/usr/bin/env python
"""Stage F of the convergence study: Ultralytics' current P2 model beside the pair.

``yolo26n-p2.yaml`` (YOLO26 N with the P2-P5 head) trains from scratch with Ultralytics' own
default recipe on the study's data at its input size and budgets (``reports/cpu_study/
convergence/PROTOCOL.md``, amendment 1): only ``imgsz``, ``epochs``, ``seed``, the device, the
loader workers and the output folder are given. Its ``best.pt`` (Ultralytics' own choice, on
validation) then predicts the test split at confidence 0.001 and at most 300 boxes, and
yoloz's evaluator (`yoloz.metrics.SizeBinnedMAP`, the same size bins and yellow+blue subset)
scores those boxes against the targets of yoloz's own test loader, so both arms and this model
are measured by one piece of code.

Ultralytics is not a dependency of yoloz: it installs in its own virtualenv, which sees yoloz
and torch through ``--system-site-packages``::

    python -m venv --system-site-packages ../venv-ultra
    ../venv-ultra/bin/pip install ultralytics==8.4.190
    ../venv-ultra/bin/python tools/ultralytics_study.py list
    ../venv-ultra/bin/python tools/ultralytics_study.py run --jobs 2

Each job is one process with one torch thread; an interrupted job resumes from its
``weights/last.pt``. A finished job writes ``results.json`` (yoloz's metric keys, the
Ultralytics version, the exact call) and keeps its small files in
``reports/cpu_study/convergence/runs/<job>/``; a job whose copy exists is skipped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from cpu_study import keep_small_files
from study_host import HOST_FILE, KERNELS, record_start

ROOT = Path(__file__).resolve().parents[1]
REPORT_RUNS = ROOT / "reports" / "cpu_study" / "convergence" / "runs"
WORK = ROOT / "runs" / "ultralytics"
MODEL_CONFIG = "yolo26n-p2.yaml"
MODEL_TAG = "yolo26n-p2"
IMG_SIZE = 256
BUDGETS = (20, 125)
SEEDS = (0, 1)
WORKERS = 2
#: The study's data: `yoloz.data.synthetic.ensure_synthetic_dataset` with these options.
SYNTHETIC = {"num_images": 800, "width": 640, "height": 384, "seed": 0}
#: Prediction settings of the test (yoloz's evaluation NMS: confidence 0.001, 300 boxes).
CONF = 0.001
MAX_DET = 300
SUBSET = ("yellow", "blue")
KEPT_FILES = ("results.json", "results.csv", "args.yaml", HOST_FILE)


@dataclass(frozen=True)
class UltraJob:
    """One Ultralytics training run of stage F."""

    epochs: int
    seed: int

    @property
    def name(self) -> str:
        """``ultra_yolo26n-p2-e<epochs>-seed<seed>``."""
        return f"ultra_{MODEL_TAG}-e{self.epochs}-seed{self.seed}"

    def train_arguments(self, data_yaml: Path, work: Path) -> dict[str, Any]:
        """The keyword arguments of ``YOLO(MODEL_CONFIG).train``: everything else default."""
        return {
            "data": str(data_yaml),
            "imgsz": IMG_SIZE,
            "epochs": self.epochs,
            "seed": self.seed,
            "device": "cpu",
            "workers": WORKERS,
            "project": str(work),
            "name": self.name,
            "exist_ok": True,
            "pretrained": False,
        }


def planned_jobs() -> list[UltraJob]:
    """The 20-epoch pair of seeds first, then the longest budget."""
    return [UltraJob(epochs, seed) for epochs in BUDGETS for seed in SEEDS]


def job_named(name: str) -> UltraJob:
    """The planned job called ``name``; SystemExit naming the planned ones otherwise."""
    for job in planned_jobs():
        if job.name == name:
            return job
    known = ", ".join(job.name for job in planned_jobs())
    raise SystemExit(f"ultralytics_study: no job {name!r}; planned: {known}")


# ------------------------------------------------------------------ data


def study_dataset(root: Path | None = None) -> Path:
    """The study's dataset folder (generated on first use), as yoloz's runs read it."""
    from yoloz.data.synthetic import ensure_synthetic_dataset

    return ensure_synthetic_dataset(**SYNTHETIC, root=root).parent


def ultralytics_data_yaml(dataset: Path, work: Path) -> Path:
    """A copy of ``dataset`` under ``work/data`` and its Ultralytics ``data.yaml``.

    Ultralytics writes label caches beside the labels and resolves a relative ``path`` against
    its own datasets folder, so it gets its own copy with an absolute ``path``; yoloz's dataset
    stays untouched.
    """
    copy = work / "data" / dataset.name
    if not (copy / "images").is_dir():
        staging = copy.with_name(copy.name + ".partial")
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(dataset, staging, ignore=shutil.ignore_patterns("*.cache"))
        staging.rename(copy)
    source = yaml.safe_load((dataset / "data.yaml").read_text())
    config = {
        "path": str(copy.resolve()),
        **{split: source[split] for split in ("train", "val", "test")},
        "names": dict(enumerate(source["names"])),
    }
    path = work / "data" / f"{dataset.name}.yaml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def split_targets(
    dataset: Path, split: str = "test"
) -> tuple[dict[str, dict[str, Any]], list[str]]:
    """A split's targets by image stem, and the class names, as yoloz reads them.

    Built by the loader yoloz's own test (``split="test"``) or validation (``"val"``) uses
    (letterboxed rect 256 px batches), so the boxes are exactly those both arms are scored
    against: original-image pixels.
    """
    from yoloz.data.datamodule import YoloDataModule
    from yoloz.ops import targets_from_meta

    module = YoloDataModule(
        data=dataset / "data.yaml",
        img_size=IMG_SIZE,
        batch_size=16,
        num_workers=0,
        persistent_workers=False,
        stride=32,
        progress=False,
    )
    module.setup("test" if split == "test" else "validate")
    loader = module.test_dataloader() if split == "test" else module.val_dataloader()
    targets: dict[str, dict[str, Any]] = {}
    for batch in loader:
        for meta, target in zip(batch["meta"], targets_from_meta(batch["meta"]), strict=True):
            targets[Path(meta["path"]).stem] = target
    return targets, list(module.class_names)


# ------------------------------------------------------------------ scoring


def score_predictions(
    predictions: Mapping[str, Mapping[str, Any]],
    targets: Mapping[str, Mapping[str, Any]],
    class_names: Sequence[str],
) -> dict[str, float]:
    """The size-binned mAP of ``predictions`` against ``targets``, both keyed by image stem.

    Args:
        predictions: Per image ``{"boxes": [n, 4] xyxy px, "scores": [n], "labels": [n]}``.
        targets: Per image ``{"boxes": [m, 4] xyxy px, "labels": [m]}``.
        class_names: The dataset's class names.

    Returns:
        `yoloz.metrics.SizeBinnedMAP`'s figures (``map50``, ``map50_subset``, ...) as floats,
        per-class ones (``ap50_per_class``) as lists.

    Raises:
        ValueError: If the predicted and the target images differ.
    """
    from yoloz.metrics import SizeBinnedMAP

    if set(predictions) != set(targets):
        missing = sorted(set(targets) - set(predictions))[:3]
        extra = sorted(set(predictions) - set(targets))[:3]
        raise ValueError(
            f"predictions and the split's images differ: missing {missing}, extra {extra}"
        )
    metric = SizeBinnedMAP(
        num_classes=len(class_names), class_names=class_names, class_subset=SUBSET
    )
    stems = sorted(targets)
    metric.update([predictions[s] for s in stems], [targets[s] for s in stems])
    figures = metric.compute()
    return {
        key: value.item() if value.numel() == 1 else value.tolist()
        for key, value in figures.items()
    }


def predict_images(weights: Path, images: Sequence[Path]) -> dict[str, dict[str, Any]]:
    """Ultralytics' predictions of ``images`` by ``weights``: xyxy original pixels, by stem.

    One image per call, at the study's input size (its letterbox, rect), confidence `CONF`
    and at most `MAX_DET` boxes.
    """
    import torch
    from ultralytics import YOLO

    model = YOLO(str(weights))
    out: dict[str, dict[str, Any]] = {}
    for path in images:
        (result,) = model.predict(
            str(path), imgsz=IMG_SIZE, conf=CONF, max_det=MAX_DET, device="cpu", verbose=False
        )
        boxes = result.boxes
        out[path.stem] = {
            "boxes": boxes.xyxy.to(torch.float32).cpu(),
            "scores": boxes.conf.cpu(),
            "labels": boxes.cls.to(torch.int64).cpu(),
        }
    return out


# ------------------------------------------------------------------ one job


def epochs_done(run_dir: Path) -> int:
    """Rows of Ultralytics' ``results.csv`` (one per finished epoch; 0 when absent)."""
    path = run_dir / "results.csv"
    if not path.is_file():
        return 0
    with path.open(newline="") as handle:
        return sum(1 for _ in csv.DictReader(handle))


def train_job(job: UltraJob, data_yaml: Path, work: Path) -> Path:
    """Trains (or resumes) ``job``; returns its run folder with ``weights/best.pt``."""
    from ultralytics import YOLO

    run_dir = work / job.name
    last = run_dir / "weights" / "last.pt"
    done = epochs_done(run_dir)
    if done >= job.epochs and (run_dir / "weights" / "best.pt").is_file():
        return run_dir
    if last.is_file() and done > 0:
        YOLO(str(last)).train(resume=True)
    else:
        YOLO(MODEL_CONFIG).train(**job.train_arguments(data_yaml, work))
    return run_dir


def model_parameters(weights: Path) -> int:
    from ultralytics import YOLO

    return sum(p.numel() for p in YOLO(str(weights)).model.parameters())


def _shown(path: Path) -> Path:
    """``path`` relative to the checkout when inside it (a report names no home folders)."""
    path = path.resolve()
    return path.relative_to(ROOT) if path.is_relative_to(ROOT) else path


def job_results(
    job: UltraJob, run_dir: Path, data_yaml: Path, metrics: Mapping[str, Any], params: int
) -> dict:
    """The ``results.json`` of a finished job: yoloz's metric keys and how it was made."""
    import ultralytics

    from yoloz.provenance import code_version, library_versions

    arguments = job.train_arguments(_shown(data_yaml), _shown(run_dir.parent))
    call = ", ".join(f"{key}={value!r}" for key, value in arguments.items())
    return {
        "model": MODEL_TAG,
        "params": params,
        "img_size": IMG_SIZE,
        "device": "cpu",
        "class_subset": list(SUBSET),
        "metrics": dict(metrics),
        "evaluation": {"conf": CONF, "max_det": MAX_DET, "weights": "weights/best.pt"},
        "provenance": {
            "code": dict(code_version()),
            "libraries": {**library_versions(), "ultralytics": ultralytics.__version__},
            "command": f"YOLO({MODEL_CONFIG!r}).train({call})",
            "epochs_trained": epochs_done(run_dir),
            "seed": job.seed,
        },
    }


def score_split(weights: Path, dataset: Path, copy: Path, split: str) -> dict[str, Any]:
    """The evaluator's figures for ``weights``' predictions of one split (images in ``copy``)."""
    targets, names = split_targets(dataset, split)
    images = sorted((copy / "images" / split).iterdir())
    return score_predictions(predict_images(weights, images), targets, names)


def run_one(job: UltraJob, work: Path, runs: Path = REPORT_RUNS) -> Path:
    """Trains (unless done), tests and keeps one job; returns its report folder.

    ``results.json`` holds the test split's figures (the outcome) and, as a check of the
    evaluation against Ultralytics' own validation printed at the end of training, the
    validation split's (``val_metrics``).
    """
    dataset = study_dataset()
    data_yaml = ultralytics_data_yaml(dataset, work)
    run_dir = train_job(job, data_yaml, work)
    weights = run_dir / "weights" / "best.pt"
    copy = data_yaml.with_suffix("")
    metrics = score_split(weights, dataset, copy, "test")
    results = job_results(job, run_dir, data_yaml, metrics, model_parameters(weights))
    results["val_metrics"] = score_split(weights, dataset, copy, "val")
    (run_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return keep_small_files(run_dir, job, runs, KEPT_FILES)


# ------------------------------------------------------------------ driver


def finished(job: UltraJob, runs: Path = REPORT_RUNS) -> bool:
    return (runs / job.name / "results.json").is_file()


def require_ultralytics() -> None:
    """SystemExit with the install line when this interpreter lacks Ultralytics."""
    try:
        import ultralytics  # noqa: F401
    except ImportError:
        raise SystemExit(
            f"ultralytics_study: {sys.executable} has no ultralytics; run this tool with the "
            "interpreter of its virtualenv (see the docstring: python -m venv "
            "--system-site-packages ../venv-ultra && ../venv-ultra/bin/pip install ultralytics)"
        ) from None


def start_job(job: UltraJob, work: Path) -> subprocess.Popen:
    """One job as a child process with one torch thread; its console goes to a log."""
    (work / job.name).mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **KERNELS}
    record_start(work / job.name)
    log = (work / f"{job.name}.console.log").open("a")
    command = [sys.executable, str(Path(__file__).resolve()), "one", job.name, "--work", str(work)]
    log.write(f"\n$ {' '.join(command)}\n")
    log.flush()
    return subprocess.Popen(command, stdout=log, stderr=log, cwd=ROOT, env=env)


def run_jobs(jobs: Sequence[UltraJob], work: Path, slots: int) -> int:
    """Runs the unfinished ``jobs`` ``slots`` at a time; 1 if any failed."""
    ultralytics_data_yaml(study_dataset(), work)  # once, before the jobs share it
    todo = [job for job in jobs if not finished(job, REPORT_RUNS)]
    running: dict[UltraJob, subprocess.Popen] = {}
    failed = False
    while todo or running:
        for job, proc in list(running.items()):
            if proc.poll() is not None:
                del running[job]
                failed |= proc.returncode != 0
                print(f"{time.strftime('%H:%M:%S')} end {job.name} (exit {proc.returncode})")
        while todo and len(running) < slots:
            job = todo.pop(0)
            print(f"{time.strftime('%H:%M:%S')} start {job.name}", flush=True)
            running[job] = start_job(job, work)
        time.sleep(5)
    return 1 if failed else 0


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("command", choices=("list", "run", "one"))
    parser.add_argument("job", nargs="?", help="the job of `one`")
    parser.add_argument("--only", nargs="*", default=None, help="job names to run")
    parser.add_argument("--jobs", type=int, default=2, help="jobs side by side")
    parser.add_argument("--work", type=Path, default=WORK, help="folder of the run folders")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.command == "list":
        for job in planned_jobs():
            print(f"{'done' if finished(job, REPORT_RUNS) else 'todo'}  {job.name}")
        return 0
    require_ultralytics()
    if args.command == "one":
        if not args.job:
            raise SystemExit("ultralytics_study: `one` needs a job name")
        print(run_one(job_named(args.job), args.work.resolve()))
        return 0
    jobs = [j for j in planned_jobs() if args.only is None or j.name in args.only]
    return run_jobs(jobs, args.work.resolve(), args.jobs)


if __name__ == "__main__":
    sys.exit(main())
