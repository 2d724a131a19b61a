#!/usr/bin/env python
"""Runs the CPU study (YOLO-Z against YOLOv5 at the N scale, the pair at S) job by job, resumably.

The protocol is fixed here so that every variant gets exactly the same data, recipe and
budget; see ``reports/cpu_study/README.md``. Each job is one ``yoloz-train`` process
(``experiment=study_<variant> scale=n`` plus the protocol overrides) writing its run folder
under ``--work`` (checkpoints stay there, out of the repository). When a job has finished, its
small files (``results.json``, ``config.yaml``, ``anchors.yaml``, ``metrics.csv`` and the
per-epoch ``results.csv``) are copied to ``reports/cpu_study/runs/<job>/``; a job whose copy
exists is skipped, and a job interrupted mid-run resumes from its ``last.ckpt``.
``--max-minutes`` stops starting new jobs after that long, so a chunk of work ends within a
session.

``latency`` re-times every finished run's model in ONE round-robin run (fused, fp32, batch 1, the
runs' test input shape, 2 threads; one forward pass of each model per round), so the machine's
load hits every variant alike, and writes ``latency.json`` beside each run's ``results.json``
with the CPU model, threads and the host's load while timing (`yoloz.host.HostLoad`: a shape
timed while other processes used the cores is marked ``under_load`` and flagged by the report);
`yoloz-report` takes the inference figure from there when present.

Usage::

    python tools/cpu_study.py list
    python tools/cpu_study.py run --max-minutes 120
    python tools/cpu_study.py run --only study_yolov5-seed0
    python tools/cpu_study.py latency --rounds 100
    python tools/cpu_study.py adopt --only study_yolov5-seed3 --source runs/parity/study/yoloz-seed3

``adopt`` tests a training run made elsewhere (e.g. by the parity tool) as a job's, after checking
that it has the job's training fingerprint and seed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from parity_yolov5 import BATCH, DATA_SEED, EPOCHS, NUM_IMAGES, PROTOCOLS
from parity_yolov5 import IMG_SIZE as PARITY_IMG_SIZE
from study_host import HOST_FILE, KERNELS, record_start

ROOT = Path(__file__).resolve().parents[1]
REPORT_RUNS = ROOT / "reports" / "cpu_study" / "runs"
WORK = ROOT / "runs" / "cpu_study"
SCALE = "n"
KEPT_FILES = ("results.json", "config.yaml", "anchors.yaml", "metrics.csv", "results.csv")

# The recipe is the parity tool's ``study`` protocol (tools/parity_yolov5.py), the one whose
# baseline was checked against YOLOv5's own train.py on five seeds a side: the same data, image
# size, epochs, batch, optimiser, lr0 and warm-up (YOLOv5's at least 100 warm-up iterations).
# The lr variants keep the study's ratios (x2, x0.5) to this lr0. ``cache_images=ram`` gives
# the same samples as decoding each time (not part of the training fingerprint) and leaves the
# two cores to the training step.
STUDY = PROTOCOLS["study"]
#: Twice the parity recipe's lr0 (0.002), chosen on the validation split by the rule of
#: reports/cpu_study/README.md: seed 0 at 0.004 reached best val mAP@0.5 0.674 against
#: 0.612 ± 0.014 over the five seeds at 0.002, more than two σ above.
LR0 = 2 * STUDY.hyp["lr0"]
IMG_SIZE = PARITY_IMG_SIZE
PROTOCOL = (
    f"batch_size={BATCH}",
    f"nominal_batch_size={STUDY.nominal_batch}",
    "workers=2",
    "data.cache_images=ram",
    f"trainer.max_epochs={EPOCHS}",
    f"++hyp.optimizer={STUDY.optimizer}",
    *(f"hyp.{key}={value}" for key, value in STUDY.hyp.items() if key != "lr0"),
    f"data.synthetic.num_images={NUM_IMAGES}",
    f"data.synthetic.seed={DATA_SEED}",
    "latency.num_images=50",
    "latency.warmup=5",
    "trainer.enable_model_summary=false",
)
LR_FACTORS = {"lr02": 2.0, "lr005": 0.5}
VARIANTS = (
    "yolov5",
    "yoloz",
    "resnet50",
    "densenet",
    "fpn",
    "bifpn",
    "xs_inclusive",
    "xs_exclusive",
    "xs_exclusive_keep",
    "yoloz_keep",
    "anchors3",
    "anchors5",
    "deep",
    "wide",
    "lr02",
    "lr005",
)
HEADLINE = ("yolov5", "yoloz")
SEEDS = (0, 1, 2)
#: Input sizes of the headline pair's dose-response curve, and the seeds at each (640 px's
#: seeds 1 and 2 are stage E of reports/cpu_study/convergence/PROTOCOL.md).
CURVE = {256: SEEDS, 416: SEEDS, 640: SEEDS}
#: The headline pair again at S (same protocol, 256 px).
SECOND_SCALE = "s"
#: The ablation runs at 256 px unless the headline pair's gain at this size shows 256 px to be
#: the unfair one (`ablation_img_size`, the rule of reports/cpu_study/README.md).
ALTERNATIVE_ABLATION_SIZE = 416
#: The metric of that rule: the paper's (yellow+blue mAP@0.5).
RULE_METRIC = "map50_subset"


@dataclass(frozen=True)
class Job:
    """One training run of the study."""

    variant: str
    seed: int
    scale: str = SCALE
    img_size: int = IMG_SIZE

    @property
    def name(self) -> str:
        """The run folder's name, e.g. ``study_yolov5-seed0`` (``_s`` at S, ``-416`` at 416)."""
        suffix = "" if self.scale == SCALE else f"_{self.scale}"
        size = "" if self.img_size == IMG_SIZE else f"-{self.img_size}"
        return f"study_{self.variant}{suffix}{size}-seed{self.seed}"

    def overrides(self) -> list[str]:
        """The ``yoloz-train`` overrides of this job."""
        lr0 = LR0 * LR_FACTORS.get(self.variant, 1.0)
        return [
            f"experiment=study_{self.variant}",
            f"scale={self.scale}",
            f"img_size={self.img_size}",
            *PROTOCOL,
            f"hyp.lr0={lr0:g}",
            f"seed={self.seed}",
        ]


def plan() -> list[Job]:
    """The jobs in the order they run.

    First the choice of lr0 (the baseline at the parity recipe's 0.002, ``lr005`` now, and at
    0.004, seed 0 each, compared on the validation split), then the headline pair's input-size
    curve (all seeds at 256, then 416, then 640), every ablation variant with three seeds (at
    `ablation_img_size`, 256 px until the 416 px pair has decided), the pair at S. A variant
    whose composed training equals a headline or S-pair job (``deep`` and ``wide`` at N) is not
    planned: see `duplicates`. A variant whose seed-0 run trained what the baseline's did (the
    fitted ``anchors3`` when the baseline's auto-anchor check fires) is run at seed 0 only: its
    other seeds would repeat the baseline's (`trains_the_baseline`).
    """
    jobs = [Job("lr005", 0), Job("yolov5", 0)]
    for size, seeds in CURVE.items():
        jobs += [Job(v, s, img_size=size) for s in seeds for v in HEADLINE]
    size = ablation_img_size() or IMG_SIZE
    ablation = [v for v in VARIANTS if v not in HEADLINE]
    repeats = {v for v in ablation if trains_the_baseline(v, size)}
    jobs += [
        Job(v, s, img_size=size) for s in SEEDS for v in ablation if s == 0 or v not in repeats
    ]
    jobs += [Job(v, s, SECOND_SCALE) for s in SEEDS for v in HEADLINE]
    skipped = set(duplicates(jobs))
    unique: list[Job] = []
    for job in jobs:
        if job not in unique and job.variant not in skipped:
            unique.append(job)
    return unique


#: Variants that compose the same training as a pair job at N, by construction of the scales
#: (checked by tests/tools/test_cpu_study.py on the fingerprints): ``deep`` at N is N's width
#: with S's depth, and N and S share depth 0.33, so it is the baseline; ``wide`` at N is N's
#: depth with S's width, which is YOLOv5 S.
SAME_AS_AT_N = {"deep": "yolov5", "wide": "yolov5_s"}


def pair_gain(img_size: int, runs: Path = REPORT_RUNS) -> tuple[float, float] | None:
    """YOLO-Z's mean gain in `RULE_METRIC` over the baseline at N and ``img_size``, with its error.

    The error is the standard error of the difference (Welch's denominator, the seed stds of
    both sides).

    Returns:
        None until every seed of both sides at that size has its results.
    """
    import json
    import statistics

    from yoloz.report.table import welch_error

    sides = []
    for variant in HEADLINE:
        files = [runs / Job(variant, s, img_size=img_size).name / "results.json" for s in SEEDS]
        if not all(f.is_file() for f in files):
            return None
        sides.append([json.loads(f.read_text())["metrics"][RULE_METRIC] for f in files])
    base, yoloz = sides
    error = welch_error(statistics.stdev(base), len(base), statistics.stdev(yoloz), len(yoloz))
    return statistics.fmean(yoloz) - statistics.fmean(base), error


def ablation_img_size(runs: Path = REPORT_RUNS) -> int | None:
    """The ablation's input size by the rule fixed before the 416 px pair ran.

    256 px is the unfair size (and the ablation runs at `ALTERNATIVE_ABLATION_SIZE`) when
    YOLO-Z's gain there is smaller than at 256 px by more than two standard errors of the
    difference of the two gains; otherwise 256 px.

    Returns:
        None while either pair is incomplete.
    """
    small, large = pair_gain(IMG_SIZE, runs), pair_gain(ALTERNATIVE_ABLATION_SIZE, runs)
    if small is None or large is None:
        return None
    (gain_small, se_small), (gain_large, se_large) = small, large
    z = (gain_small - gain_large) / (se_small**2 + se_large**2) ** 0.5
    return ALTERNATIVE_ABLATION_SIZE if z > 2 else IMG_SIZE


def trains_the_baseline(variant: str, img_size: int, runs: Path = REPORT_RUNS) -> bool:
    """Whether the variant's finished seed-0 run trained what the baseline's seed 0 did.

    Both runs' pool keys (`yoloz.report.collect.pool_key`: the training fingerprint with the
    anchors each trained with) must be equal; False while either run is missing.
    """
    import yaml

    from yoloz.report.collect import ANCHORS_FILE, pool_key

    keys = set()
    for name in (variant, HEADLINE[0]):
        folder = runs / Job(name, 0, img_size=img_size).name
        if not (folder / "results.json").is_file() or not (folder / "config.yaml").is_file():
            return False
        config = yaml.safe_load((folder / "config.yaml").read_text())
        keys.add(pool_key(config, folder / ANCHORS_FILE))
    return len(keys) == 1 and "" not in keys


def duplicates(jobs: Sequence[Job]) -> dict[str, str]:
    """The variants of ``jobs`` left out of the plan, each with the pair job it equals."""
    variants = {job.variant for job in jobs if job.scale == SCALE}
    return {v: same for v, same in SAME_AS_AT_N.items() if v in variants}


def parse_job(name: str) -> Job:
    """The job of a run folder name (``study_yolov5-seed3``, ``study_yoloz_s-416-seed0``).

    Raises:
        SystemExit: If the name is not a job name.
    """
    import re

    match = re.fullmatch(
        r"study_(?P<v>[a-z0-9_]+?)(_(?P<s>[smlx]))?(-(?P<i>\d+))?-seed(?P<d>\d+)", name
    )
    if match is None or match["v"] not in VARIANTS:
        raise SystemExit(
            f"{name}: not a study job name (study_<variant>[_<scale>][-<size>]-seed<N>)"
        )
    return Job(match["v"], int(match["d"]), match["s"] or SCALE, int(match["i"] or IMG_SIZE))


def is_done(job: Job) -> bool:
    return (REPORT_RUNS / job.name / "results.json").is_file()


def run_job(job: Job, work: Path) -> int:
    """Trains (or resumes) one job and copies its small files into the report folder.

    Every start trains with `KERNELS` and appends its machine to the run's `HOST_FILE`
    (the convergence protocol's amendment 2, which stage E's runs follow).
    """
    run_dir = work / job.name
    last = run_dir / "last.ckpt"
    if last.is_file():
        command = ["-m", "yoloz.cli.train", f"resume={last}", f"hydra.run.dir={run_dir}"]
    else:
        command = ["-m", "yoloz.cli.train", *job.overrides(), f"hydra.run.dir={run_dir}"]
    run_dir.mkdir(parents=True, exist_ok=True)
    record_start(run_dir)
    env = {**os.environ, **KERNELS}
    # the command's console; Hydra's own train.log beside it already holds the log records
    with (run_dir / "console.log").open("a") as log:
        log.write(f"\n$ python {' '.join(command)}\n")
        log.flush()
        code = subprocess.call(
            [sys.executable, *command], stdout=log, stderr=log, cwd=ROOT, env=env
        )
    if code == 0 and (run_dir / "results.json").is_file():
        keep_small_files(run_dir, job, names=(*KEPT_FILES, HOST_FILE))
    return code


def keep_small_files(
    run_dir: Path, job: Job, runs: Path = REPORT_RUNS, names: Sequence[str] = KEPT_FILES
) -> Path:
    """Copies a finished run's small files (``names``) into ``runs/<job>``; returns that folder.

    ``job`` is any study's job with a ``name`` (the convergence study's and stage F's too).
    """
    target = runs / job.name
    target.mkdir(parents=True, exist_ok=True)
    for name in names:
        if (run_dir / name).is_file():
            shutil.copy2(run_dir / name, target / name)
    return target


def adopt_run(job: Job, source: Path, work: Path, tmp: Path) -> Path:
    """Tests a finished training run whose training equals the job's, as ``yoloz-train`` would.

    The run folder (``best.ckpt`` and the ``config.yaml`` it was trained with, e.g. a parity
    run of ``tools/parity_yolov5.py``) must have the job's training fingerprint and seed; its
    best checkpoint is then tested exactly as the train command's test after fit does (the
    same data module, evaluation and latency settings), ``results.json`` is written into
    ``work/<job>`` with the run's small files, and those are copied to the report folder.

    Raises:
        SystemExit: If the run is incomplete or trained something else.
    """
    import yaml
    from omegaconf import OmegaConf

    from yoloz.loading import load_module
    from yoloz.provenance import training_fingerprint
    from yoloz.tasks.api import compose_config
    from yoloz.tasks.build import build_datamodule
    from yoloz.tasks.train import test_after_fit

    best, saved = source / "best.ckpt", source / "config.yaml"
    if not best.is_file() or not saved.is_file():
        raise SystemExit(f"{source}: needs best.ckpt and config.yaml")
    trained = yaml.safe_load(saved.read_text())
    wanted = OmegaConf.to_container(compose_config(job.overrides(), tmp), resolve=True)
    if training_fingerprint(trained) != training_fingerprint(wanted) or int(trained["seed"]) != int(
        job.seed
    ):
        raise SystemExit(f"{source}: trained something else than {job.name} (fingerprint/seed)")
    run_dir = work / job.name
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in ("config.yaml", "anchors.yaml", "metrics.csv", "results.csv"):
        if (source / name).is_file():
            shutil.copy2(source / name, run_dir / name)
    cfg = OmegaConf.create(trained)
    cfg["latency"] = wanted["latency"]  # the job's test settings
    module = load_module(best)
    datamodule = build_datamodule(cfg, int(cfg.batch_size), module.model.size_divisibility)
    datamodule.prepare_data()
    datamodule.setup("fit")
    test_after_fit(cfg, module, datamodule, run_dir)
    target = keep_small_files(run_dir, job)
    (target / "adopted_from.txt").write_text(f"{source.resolve()}\n")
    return target


def time_finished_runs(rounds: int, warmup: int, threads: int) -> dict[str, dict[str, float]]:
    """Times the models of every finished run round-robin; writes their ``latency.json``.

    Runs tested at the same input shape are timed together in one round-robin run (one
    forward pass of each model per round), one shape after the other.
    """
    import json
    import statistics

    import numpy as np
    import torch
    import yaml
    from bench_latency import time_round_robin

    from yoloz.host import HostLoad
    from yoloz.models.builder import build_model_from_config

    torch.set_num_threads(threads)
    by_shape: dict[tuple[int, int], dict[str, torch.nn.Module]] = {}
    for folder in sorted(p.parent for p in REPORT_RUNS.glob("*/results.json")):
        config = yaml.safe_load((folder / "config.yaml").read_text())
        results = json.loads((folder / "results.json").read_text())
        model = build_model_from_config(config["model"], len(results["class_names"]))
        shape = tuple(results["latency"]["img_size"])
        by_shape.setdefault(shape, {})[folder.name] = model.eval().fuse()
    out: dict[str, dict[str, float]] = {}
    for (height, width), models in sorted(by_shape.items()):
        image = torch.rand(1, 3, height, width)
        with torch.inference_mode(), HostLoad() as load:
            times = time_round_robin(models, image, warmup, rounds)
        if load.under_load:
            print(
                f"warning: {height}x{width}: other processes used "
                f"{100 * (load.other_share or 0.0):.0f} % of the cores while timing; these "
                "figures are marked under load",
                file=sys.stderr,
            )
        for name, values in times.items():
            out[name] = {
                "inference_ms": statistics.median(values),
                "inference_ms_p90": float(np.percentile(values, 90)),
                "rounds": rounds,
                "warmup": warmup,
                "img_size": [height, width],
                "models_in_round": len(models),
                **load.describe(threads),
            }
            text = json.dumps(out[name], indent=2) + "\n"
            (REPORT_RUNS / name / "latency.json").write_text(text)
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("list", "run", "latency", "adopt"))
    parser.add_argument(
        "--source", type=Path, default=None, help="adopt: the finished run folder to test"
    )
    parser.add_argument("--only", nargs="*", default=None, help="job names to run")
    parser.add_argument("--max-minutes", type=float, default=None, help="start no job after")
    parser.add_argument("--work", type=Path, default=WORK, help="folder of the run folders")
    parser.add_argument("--rounds", type=int, default=100, help="latency: timed rounds")
    parser.add_argument("--warmup", type=int, default=10, help="latency: untimed runs per model")
    parser.add_argument("--threads", type=int, default=2, help="latency: torch threads")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    wanted = (lambda j: True) if args.only is None else (lambda j: j.name in args.only)
    if args.action == "latency":
        for name, row in time_finished_runs(args.rounds, args.warmup, args.threads).items():
            print(f"{name:32s} {row['inference_ms']:8.2f} ms (p90 {row['inference_ms_p90']:.2f})")
        return 0
    if args.action == "adopt":
        if args.source is None or not args.only or len(args.only) != 1:
            raise SystemExit("adopt needs --source RUN_DIR and --only JOB")
        job = next((j for j in plan() if j.name == args.only[0]), None)
        job = job or parse_job(args.only[0])
        print(adopt_run(job, args.source, args.work, args.work / "compose"))
        return 0
    if args.action == "list":
        for job in filter(wanted, plan()):
            state = "done" if is_done(job) else "todo"
            print(f"{state}  {job.name}  {' '.join(job.overrides())}")
        return 0
    start = time.monotonic()
    # planned again after each job: the ablation's input size is decided by finished runs
    while job := next((j for j in plan() if not is_done(j) and wanted(j)), None):
        minutes = (time.monotonic() - start) / 60
        if args.max_minutes is not None and minutes > args.max_minutes:
            print(f"stopping after {minutes:.0f} min; the rest stays to do", flush=True)
            break
        print(f"{time.strftime('%H:%M:%S')} start {job.name}", flush=True)
        code = run_job(job, args.work)
        print(f"{time.strftime('%H:%M:%S')} end {job.name} (exit {code})", flush=True)
        if code != 0:
            return code
    return 0


if __name__ == "__main__":
    sys.exit(main())
