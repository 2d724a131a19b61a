#!/usr/bin/env python
"""Runs the convergence study of ``reports/cpu_study/convergence/PROTOCOL.md``, resumably.

Stages A (each arm's lr0 at 50 epochs, seed 0, on validation), B (the pair at 20, 50 and 125
epochs, three seeds, extended while the validation gain still changes) and D (``xs_exclusive``
at the longest budget) are planned here from the finished runs, by the protocol's rules; every
choice reads validation keys only (`validation_curve` refuses any other). Each job is one
``yoloz-train`` process with one torch thread, run from ``--code`` (a git worktree at the
protocol's commit, so edits of this checkout do not reach a running job); ``--jobs 2`` runs two
side by side. A finished job's small files go to ``reports/cpu_study/convergence/runs/<job>/``;
a job whose copy exists is skipped, and an interrupted one resumes from its ``last.ckpt``.

Usage::

    git worktree add ../yoloz-protocol HEAD      # the code the runs train with
    python tools/convergence_study.py list
    python tools/convergence_study.py run --code ../yoloz-protocol --jobs 2 --max-minutes 100
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml
from cpu_study import IMG_SIZE, KEPT_FILES, PROTOCOL, SCALE, keep_small_files
from parity_yolov5 import BATCH, NUM_IMAGES
from study_host import HOST_FILE, KERNELS, record_start

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "reports" / "cpu_study" / "convergence"
REPORT_RUNS = REPORT / "runs"
WORK = ROOT / "runs" / "convergence"
#: The arms and their study overlays.
ARMS = {"yolov5": "study_yolov5", "yoloz": "study_yoloz", "xs_exclusive": "study_xs_exclusive"}
PAIR = ("yolov5", "yoloz")
LR_GRID = (0.002, 0.004, 0.008)
MAX_WIDENINGS = 2
GRID_BUDGET = 50
GRID_SEED = 0
BUDGETS = (20, 50, 125)
#: A budget beyond the longest is this many times longer (the extension rule).
BUDGET_STEP = 2.5
SEEDS = (0, 1, 2)
#: The selection metric: the mean of these validation keys, best epoch.
SELECTION_KEYS = ("val/ap50_yellow", "val/ap50_blue")
#: An arm has plateaued when its seed-mean plateau gain is below this.
PLATEAU_THRESHOLD = 0.01
PLATEAU_SHARE = 0.2
#: Stage G (amendment 3): the data size, its seeds.
DATA_SIZE_IMAGES = 4000
DATA_SIZE_SEEDS = (0, 1)


@dataclass(frozen=True)
class Job:
    """One training run of the convergence study."""

    arm: str
    epochs: int
    lr0: float
    seed: int
    images: int = NUM_IMAGES

    @property
    def name(self) -> str:
        """``conv_<arm>-e<epochs>-lr<lr0>[-i<images>]-seed<seed>``.

        E.g. ``conv_yoloz-e50-lr0.004-seed0``; ``-i4000`` names stage G's data size.
        """
        images = "" if self.images == NUM_IMAGES else f"-i{self.images}"
        return f"conv_{self.arm}-e{self.epochs}-lr{self.lr0:g}{images}-seed{self.seed}"

    def overrides(self) -> list[str]:
        """The ``yoloz-train`` overrides: the 20-epoch study's protocol, this budget and lr0."""
        protocol = [
            f"data.synthetic.num_images={self.images}"
            if o.startswith("data.synthetic.num_images=")
            else o
            for o in PROTOCOL
            if not o.startswith("trainer.max_epochs=")
        ]
        return [
            f"experiment={ARMS[self.arm]}",
            f"scale={SCALE}",
            f"img_size={IMG_SIZE}",
            *protocol,
            f"trainer.max_epochs={self.epochs}",
            f"hyp.lr0={self.lr0:g}",
            f"seed={self.seed}",
        ]


# ------------------------------------------------------------------ reading runs (validation)


def validation_curve(run: Path, keys: Sequence[str] = SELECTION_KEYS) -> list[float]:
    """Per-epoch mean of validation ``keys`` from a run's ``metrics.csv`` (epoch order).

    Raises:
        ValueError: A key that is not a validation key (the protocol: no choice reads the test
            split).
    """
    refused = [k for k in keys if not k.startswith("val/")]
    if refused:
        raise ValueError(f"choices read validation keys only, not {', '.join(refused)}")
    by_epoch: dict[int, float] = {}
    with (run / "metrics.csv").open() as handle:
        for row in csv.DictReader(handle):
            if all(row.get(k) not in (None, "") for k in keys):
                by_epoch[int(row["epoch"])] = sum(float(row[k]) for k in keys) / len(keys)
    return [by_epoch[e] for e in sorted(by_epoch)]


def selection_metric(run: Path) -> float:
    """The best epoch's validation yellow+blue mAP@0.5 of a finished run."""
    return max(validation_curve(run))


def plateau_gain(run: Path, share: float = PLATEAU_SHARE) -> float:
    """Best of the last ``share`` of the epochs minus the best before them (validation)."""
    curve = validation_curve(run)
    cut = len(curve) - max(1, round(share * len(curve)))
    return max(curve[cut:]) - max(curve[:cut])


def finished(job: Job, runs: Path = REPORT_RUNS) -> Path | None:
    run = runs / job.name
    return run if (run / "results.json").is_file() else None


# ------------------------------------------------------------------ the protocol's rules


def lr_candidates(arm: str, runs: Path = REPORT_RUNS) -> list[float]:
    """The grid of stage A for ``arm`` so far: `LR_GRID`, widened beyond a winning edge."""
    grid = list(LR_GRID)
    for _ in range(MAX_WIDENINGS):
        best = chosen_from(arm, grid, runs)
        if best is None or (best != min(grid) and best != max(grid)):
            break
        grid.append(min(grid) / 2 if best == min(grid) else max(grid) * 2)
        grid.sort()
    return grid


def chosen_from(arm: str, grid: Sequence[float], runs: Path = REPORT_RUNS) -> float | None:
    """The grid value with the best selection metric (ties: the lower); None until all ran."""
    scores = {}
    for lr0 in grid:
        run = finished(Job(arm, GRID_BUDGET, lr0, GRID_SEED), runs)
        if run is None:
            return None
        scores[lr0] = selection_metric(run)
    return max(sorted(scores), key=lambda lr0: scores[lr0])


def chosen_lr0(arm: str, runs: Path = REPORT_RUNS) -> float | None:
    """An arm's lr0 by stage A's rule, once its (widened) grid has run; None before."""
    grid = lr_candidates(arm, runs)
    best = chosen_from(arm, grid, runs)
    if best is None:
        return None
    at_edge = best in (min(grid), max(grid))
    widened_fully = len(grid) == len(LR_GRID) + MAX_WIDENINGS
    return best if not at_edge or widened_fully else None


def gain_and_se(budget: int, lrs: dict[str, float], runs: Path = REPORT_RUNS):
    """(seed-mean validation gain yoloz − yolov5, its standard error), or None if incomplete."""
    values = {}
    for arm in PAIR:
        done = [finished(Job(arm, budget, lrs[arm], s), runs) for s in SEEDS]
        if any(d is None for d in done):
            return None
        values[arm] = [selection_metric(d) for d in done]
    mean = {a: sum(v) / len(v) for a, v in values.items()}
    var = {a: sum((x - mean[a]) ** 2 for x in v) / (len(v) - 1) for a, v in values.items()}
    return mean["yoloz"] - mean["yolov5"], math.sqrt(sum(var[a] / len(SEEDS) for a in PAIR))


def budgets(lrs: dict[str, float], runs: Path = REPORT_RUNS) -> list[int]:
    """Stage B's budgets so far: `BUDGETS`, extended while the gain still changes."""
    out = list(BUDGETS)
    while True:
        last, before = gain_and_se(out[-1], lrs, runs), gain_and_se(out[-2], lrs, runs)
        if last is None or before is None:
            return out
        if abs(last[0] - before[0]) <= math.hypot(last[1], before[1]):
            return out
        out.append(round(out[-1] * BUDGET_STEP))


def plan(runs: Path = REPORT_RUNS) -> list[Job]:
    """Every job the protocol calls for, given the runs finished so far, in running order."""
    middle_first = sorted(LR_GRID, key=lambda lr0: abs(math.log(lr0 / LR_GRID[1])))
    jobs = [Job(arm, GRID_BUDGET, lr0, GRID_SEED) for lr0 in middle_first for arm in PAIR]
    for arm in PAIR:
        jobs += [Job(arm, GRID_BUDGET, lr0, GRID_SEED) for lr0 in lr_candidates(arm, runs)]
    lrs = {arm: chosen_lr0(arm, runs) for arm in PAIR}
    if None not in lrs.values():
        order = [BUDGETS[0], GRID_BUDGET, *budgets(lrs, runs)[2:]]
        for budget in dict.fromkeys(order):
            jobs += [Job(arm, budget, lrs[arm], s) for s in SEEDS for arm in PAIR]
        longest = budgets(lrs, runs)[-1]
        jobs += [Job("xs_exclusive", longest, lrs["yolov5"], s) for s in SEEDS]
        jobs += data_size_jobs(longest, lrs)
    return list(dict.fromkeys(jobs))


def steps_per_epoch(images: int) -> int:
    """Optimiser steps per epoch on the synthetic set of ``images`` (its train split, `BATCH`)."""
    from yoloz.data.synthetic import split_assignment

    return math.ceil(split_assignment(images, 0).count("train") / BATCH)


def data_size_epochs(longest: int, images: int = DATA_SIZE_IMAGES) -> int:
    """Stage G's epochs: stage B's longest budget in optimiser steps, in whole epochs."""
    return round(longest * steps_per_epoch(NUM_IMAGES) / steps_per_epoch(images))


def data_size_jobs(longest: int, lrs: dict[str, float]) -> list[Job]:
    """Stage G (amendment 3): the pair on `DATA_SIZE_IMAGES` at stage B's longest step count."""
    epochs = data_size_epochs(longest)
    return [
        Job(arm, epochs, lrs[arm], s, DATA_SIZE_IMAGES) for s in DATA_SIZE_SEEDS for arm in PAIR
    ]


# ------------------------------------------------------------------ the report (outcome: test)

#: The outcome metrics of the report, from ``results.json`` (test split, ``best.ckpt``).
OUTCOMES = {
    "map50_subset": "yellow+blue mAP@0.5",
    "map50_small_subset": "yellow+blue small mAP@0.5",
    "map50": "all-class mAP@0.5",
    "map": "all-class mAP@.5:.95",
}
#: The paper's gain (yellow+blue mAP@0.5, YOLO-Z S against YOLOv5 S, its Table 2).
PAPER_GAIN = 0.029
#: The paper's baseline (YOLOv5 S, yellow+blue mAP@0.5), for the share of its miss removed.
PAPER_BASELINE = 0.926
SETTLED_P = 0.05
MIN_SEEDS = 3


@dataclass(frozen=True)
class Comparison:
    """Welch's comparison of two sets of seeds: b − a."""

    n_a: int
    n_b: int
    diff: float
    se: float
    t: float
    df: float
    p: float

    @property
    def verdict(self) -> str:
        """``settled`` (both sides ``MIN_SEEDS`` or more, p below ``SETTLED_P``) or not."""
        enough = min(self.n_a, self.n_b) >= MIN_SEEDS
        return "settled" if enough and self.p < SETTLED_P else "not settled"


def welch(a: Sequence[float], b: Sequence[float]) -> Comparison | None:
    """Welch's t of mean(b) − mean(a), Welch–Satterthwaite df, two-sided p (None below 2+2)."""
    from scipy import stats

    if len(a) < 2 or len(b) < 2:
        return None
    var_a, var_b = (sum((x - sum(v) / len(v)) ** 2 for x in v) / (len(v) - 1) for v in (a, b))
    share_a, share_b = var_a / len(a), var_b / len(b)
    se = math.sqrt(share_a + share_b)
    diff = sum(b) / len(b) - sum(a) / len(a)
    if se == 0:
        return Comparison(len(a), len(b), diff, 0.0, math.nan, math.nan, math.nan)
    df = (share_a + share_b) ** 2 / (share_a**2 / (len(a) - 1) + share_b**2 / (len(b) - 1))
    t = diff / se
    return Comparison(len(a), len(b), diff, se, t, df, float(2 * stats.t.sf(abs(t), df)))


def outcome(run: Path, key: str) -> float:
    """A test-split figure of a finished run (``results.json``): reported, never chosen on."""
    return float(json.loads((run / "results.json").read_text())["metrics"][key])


def provenance_commit(run: Path) -> str:
    data = json.loads((run / "results.json").read_text())
    code = data.get("provenance", {}).get("code", {})
    return f"{code.get('commit') or '?'}{' (dirty)' if code.get('dirty') else ''}"


AMENDMENTS = "\n## Amendments\n"


def protocol_text(report: Path = REPORT) -> str | None:
    path = report / "PROTOCOL.md"
    return path.read_text() if path.is_file() else None


def protocol_body(text: str | None) -> str | None:
    """The protocol before its ``## Amendments`` section (amendments only add to it)."""
    return None if text is None else text.split(AMENDMENTS, 1)[0]


def same_protocol(ran_with: str | None, current: str | None) -> bool:
    """Whether a run made under ``ran_with`` stands under ``current``.

    The body must be the same, and ``current``'s amendments must start with those ``ran_with``
    had (amendments are appended, never edited); a ``None yet.`` placeholder counts as none.
    """
    if ran_with is None or current is None or protocol_body(ran_with) != protocol_body(current):
        return False
    before = ran_with.partition(AMENDMENTS)[2].replace("None yet.", "").strip()
    return current.partition(AMENDMENTS)[2].strip().startswith(before)


def protocol_at(commit: str, report: Path = REPORT) -> str | None:
    """``PROTOCOL.md`` as committed at ``commit`` (None when absent or not a commit)."""
    relative = (report / "PROTOCOL.md").resolve().relative_to(ROOT)
    done = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{commit}:{relative.as_posix()}"],
        capture_output=True,
        text=True,
    )
    return done.stdout if done.returncode == 0 else None


def _mean_sd(values: Sequence[float]) -> str:
    if not values:
        return "-"
    mean = sum(values) / len(values)
    if len(values) < 2:
        return f"{mean:.3f} (1 seed)"
    sd = math.sqrt(sum((x - mean) ** 2 for x in values) / (len(values) - 1))
    return f"{mean:.3f} ± {sd:.3f}"


def _comparison_cells(found: Comparison | None) -> str:
    if found is None:
        return "- | - | - | - | not settled (under 2 seeds a side)"
    return (
        f"{found.diff:+.3f} ± {found.se:.3f} | {found.t:.2f} | {found.df:.1f} | "
        f"{found.p:.3g} | {found.verdict}"
    )


def stage_a_lines(runs: Path) -> list[str]:
    lines = [
        "| arm | lr0 | best val y+b mAP@0.5 | at epoch | chosen |",
        "|---|---:|---:|---:|---|",
    ]
    for arm in PAIR:
        chosen = chosen_lr0(arm, runs)
        for lr0 in lr_candidates(arm, runs):
            run = finished(Job(arm, GRID_BUDGET, lr0, GRID_SEED), runs)
            if run is None:
                lines.append(f"| {arm} | {lr0:g} | (to run) | | |")
                continue
            curve = validation_curve(run)
            mark = "**chosen**" if chosen == lr0 else ""
            best = max(curve)
            lines.append(f"| {arm} | {lr0:g} | {best:.3f} | {curve.index(best) + 1} | {mark} |")
    return lines


def budget_rows(runs: Path) -> list[dict[str, object]]:
    """Per budget: each arm's seeds (validation, test, plateau) and the comparisons."""
    lrs = {arm: chosen_lr0(arm, runs) for arm in PAIR}
    if None in lrs.values():
        return []
    rows = []
    for budget in budgets(lrs, runs):
        done = {
            arm: [r for s in SEEDS if (r := finished(Job(arm, budget, lrs[arm], s), runs))]
            for arm in PAIR
        }
        rows.append({"budget": budget, "lrs": lrs, "runs": done})
    return rows


def extension_lines(rows: Sequence[dict[str, object]], runs: Path = REPORT_RUNS) -> list[str]:
    """The extension rule on the two longest budgets (validation), as `budgets` applied it."""
    if len(rows) < 2:
        return []
    lrs = rows[-1]["lrs"]
    last, before = (gain_and_se(row["budget"], lrs, runs) for row in rows[-2:][::-1])
    if last is None or before is None:
        return [f"Extension rule: waits for the seeds of {rows[-1]['budget']} epochs."]
    change, threshold = last[0] - before[0], math.hypot(last[1], before[1])
    verdict = "a longer budget follows" if abs(change) > threshold else "no longer budget"
    return [
        f"Extension rule (validation): g({rows[-1]['budget']}) − g({rows[-2]['budget']}) = "
        f"{change:+.4f} against sqrt(se² + se²) = {threshold:.4f}: {verdict}."
    ]


def stage_b_lines(rows: Sequence[dict[str, object]], runs: Path) -> list[str]:
    """Stage B's tables from ``budget_rows(runs)``."""
    if not rows:
        return ["Waits for stage A: each arm's lr0 is chosen first."]
    lines = [
        "Gain = yoloz − yolov5 (seed means ± Welch standard error); share = gain / (1 − "
        "baseline). Plateau gain: best validation y+b mAP@0.5 of the last 20 % of the epochs "
        f"minus the best before them (seed mean; plateaued below {PLATEAU_THRESHOLD}).",
        "",
        "| budget | figure | yolov5 | yoloz | gain | t | df | p | verdict | share |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for row in rows:
        done = row["runs"]
        figures = {"val y+b mAP@0.5 (best epoch)": selection_metric}
        figures |= {f"test {label}": _reader(key) for key, label in OUTCOMES.items()}
        for label, read in figures.items():
            lines.append(f"| {row['budget']} | {label} | {pair_cells(done, read)[0]} |")
    lines += ["", *extension_lines(rows, runs), "", *PLATEAU_HEADER]
    for row in rows:
        lines += plateau_lines(str(row["budget"]), row["runs"], row["lrs"])
    return lines


def pair_cells(
    done: dict[str, list[Path]], read: Callable[[Path], float]
) -> tuple[str, Comparison | None]:
    """One figure of the pair: its table cells (arms, Welch, share of the miss) and Welch."""
    values = {arm: [read(r) for r in done[arm]] for arm in PAIR}
    found = welch(values["yolov5"], values["yoloz"])
    base = values["yolov5"]
    share = f"{found.diff / (1 - sum(base) / len(base)):+.2f}" if found and base else "-"
    cells = (
        f"{_mean_sd(values['yolov5'])} | {_mean_sd(values['yoloz'])} | "
        f"{_comparison_cells(found)} | {share}"
    )
    return cells, found


PLATEAU_HEADER = [
    "| budget | arm | lr0 | seeds | plateau gain | state |",
    "|---:|---|---:|---:|---:|---|",
]


def plateau_lines(budget: str, done: dict[str, list[Path]], lrs: dict[str, float]) -> list[str]:
    """Each arm's seed-mean plateau gain at one budget, and whether it has plateaued."""
    lines = []
    for arm in PAIR:
        gains = [plateau_gain(r) for r in done[arm]]
        if not gains:
            lines.append(f"| {budget} | {arm} | {lrs[arm]:g} | 0 | - | - |")
            continue
        mean = sum(gains) / len(gains)
        state = "plateaued" if mean < PLATEAU_THRESHOLD else "still learning"
        lines.append(f"| {budget} | {arm} | {lrs[arm]:g} | {len(gains)} | {mean:+.3f} | {state} |")
    return lines


def stage_g_lines(rows: Sequence[dict[str, object]], runs: Path) -> list[str]:
    """Stage G (amendment 3): the pair on 4,000 images at stage B's longest step count."""
    if not rows:
        return ["Waits for stage B."]
    longest = rows[-1]
    lrs = longest["lrs"]
    jobs = data_size_jobs(longest["budget"], lrs)
    epochs = jobs[0].epochs
    done = {arm: [r for j in jobs if j.arm == arm and (r := finished(j, runs))] for arm in PAIR}
    if not any(done.values()):
        return [f"The pair on {DATA_SIZE_IMAGES:,} images, {epochs} epochs: to run."]
    sets = [(NUM_IMAGES, longest["budget"], longest["runs"]), (DATA_SIZE_IMAGES, epochs, done)]
    lines = [
        f"The pair on {DATA_SIZE_IMAGES:,} images (its own val and test splits) at stage B's "
        f"longest step count, beside stage B's longest budget on {NUM_IMAGES:,} images; each "
        "on its own test split.",
        "",
        "| data | steps | figure | yolov5 | yoloz | gain | t | df | p | verdict | share |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    gains = []
    for images, budget, arm_runs in sets:
        steps = budget * steps_per_epoch(images)
        for key, label in OUTCOMES.items():
            cells, found = pair_cells(arm_runs, _reader(key))
            lines.append(
                f"| {images:,} images, {budget} epochs | {steps:,} | test {label} | {cells} |"
            )
            if key == "map50_subset":
                gains.append(found)
    small, large = gains
    if small is not None and large is not None:
        diff, se = large.diff - small.diff, math.hypot(large.se, small.se)
        lines += [
            "",
            f"Gain on {DATA_SIZE_IMAGES:,} images − gain on {NUM_IMAGES:,} (test yellow+blue "
            f"mAP@0.5): {diff:+.3f} ± {se:.3f} (not settled: two seeds a side on "
            f"{DATA_SIZE_IMAGES:,} images).",
        ]
    lines += [
        "",
        *PLATEAU_HEADER,
        *plateau_lines(f"{epochs} ({DATA_SIZE_IMAGES:,} images)", done, lrs),
    ]
    return lines


def _reader(key: str) -> Callable[[Path], float]:
    return lambda run: outcome(run, key)


#: Stage F's runs: ``ultra_<model>-e<epochs>-seed<seed>`` (``tools/ultralytics_study.py``).
STAGE_F_PREFIX = "ultra_"
#: Stage F's latency runs (``tools/bench_latency.py --json``), beside ``report.md``.
LATENCY_FOLDER = "latency"


def stage_f_runs(runs: Path, budget: int) -> dict[str, list[Path]]:
    """Stage F's finished runs at ``budget``, by model (``yolo26n-p2``)."""
    found: dict[str, list[Path]] = {}
    for run in sorted(runs.glob(f"{STAGE_F_PREFIX}*-e{budget}-seed*")):
        if (run / "results.json").is_file():
            model = run.name[len(STAGE_F_PREFIX) :].rsplit(f"-e{budget}-seed", 1)[0]
            found.setdefault(model, []).append(run)
    return found


def beside_the_pair_lines(
    others: dict[str, list[Path]], row: dict[str, object], figures: dict[str, str] = OUTCOMES
) -> list[str]:
    """Rows comparing other models' seeds with each arm of the pair at one budget (test)."""
    lines = []
    for model, model_runs in others.items():
        for key, label in figures.items():
            values = [outcome(r, key) for r in model_runs]
            cells = []
            for arm in PAIR:
                arm_values = [outcome(r, key) for r in row["runs"][arm]]
                cells.append(_comparison_cells(welch(arm_values, values)))
            lines.append(
                f"| {row['budget']} | {model} | test {label} | {_mean_sd(values)} | "
                + " | ".join(cells)
                + " |"
            )
    return lines


BESIDE_HEADER = [
    "| budget | model | figure | value | − yolov5 | t | df | p | verdict "
    "| − yoloz | t | df | p | verdict |",
    "|---:|---|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|---|",
]


def stage_d_lines(rows: Sequence[dict[str, object]], runs: Path) -> list[str]:
    """Stage D's table from ``budget_rows(runs)``."""
    if not rows:
        return ["Waits for stage B."]
    longest = rows[-1]
    lr0 = longest["lrs"]["yolov5"]
    done = [
        r for s in SEEDS if (r := finished(Job("xs_exclusive", longest["budget"], lr0, s), runs))
    ]
    if not done:
        return [f"`xs_exclusive` at {longest['budget']} epochs, lr0 {lr0:g}: to run."]
    return [
        f"`study_xs_exclusive` (YOLOv5's backbone and neck, P2-P4) at the longest budget, the "
        f"baseline's lr0 {lr0:g}; model − arm, Welch over seeds.",
        "",
        *BESIDE_HEADER,
        *beside_the_pair_lines({"xs_exclusive": done}, longest),
    ]


def latency_lines(folder: Path) -> list[str]:
    """Each stage-F latency run: its rows' paired ratios to their baseline and the machine."""
    lines = []
    for path in sorted(folder.glob("*.json")):
        record = json.loads(path.read_text())
        host = record.get("host", {})
        cells = ", ".join(
            f"{row['model']} x{row['ratio']:.2f} {row['baseline']}"
            for row in record["rows"]
            if row["model"] != row["baseline"]
        )
        machine = host.get("cpu_model", "CPU not recorded")
        if host:
            machine += f", {host['cpu_count']} cores, {host['cpu_capability']}"
            if host.get("host_other_share") is not None:
                machine += f", other processes using {host['host_other_share']:.0%} of the cores"
        setup = record["setup"]
        lines.append(
            f"- `{path.name}`: {cells} (batch 1, {setup['img_size']} px, {setup['threads']} "
            f"thread(s), {setup['runs']} rounds; {machine})"
        )
    return lines


def stage_f_command_lines(runs: Path) -> list[str]:
    """Exactly what each finished stage-F run trained and how it was tested (``results.json``)."""
    lines = [
        "What was run (each run's `results.json`; Ultralytics' `train` in its own virtualenv):",
        "",
    ]
    for run in sorted(runs.glob(f"{STAGE_F_PREFIX}*")):
        if not (run / "results.json").is_file():
            continue
        record = json.loads((run / "results.json").read_text())
        evaluation = record["evaluation"]
        lines.append(
            f"- `{run.name}`: `{record['provenance']['command']}`; tested: "
            f"`{evaluation['weights']}` predicts at conf {evaluation['conf']:g}, at most "
            f"{evaluation['max_det']} boxes, scored by `yoloz.metrics.SizeBinnedMAP`"
        )
    return lines


def stage_f_lines(rows: Sequence[dict[str, object]], runs: Path, report: Path) -> list[str]:
    """Stage F's table (from ``budget_rows(runs)``) and its latency runs."""
    lines = [
        "Ultralytics' model trained by its own recipe (amendment 1), its `best.pt` scored by "
        "yoloz's evaluator; model − arm, Welch over seeds (two seeds: not settled by the rule).",
        "",
        *BESIDE_HEADER,
    ]
    found = False
    for row in rows:
        others = stage_f_runs(runs, row["budget"])
        found |= bool(others)
        lines += beside_the_pair_lines(others, row)
    if not found:
        lines = ["No stage-F run has finished yet."]
    else:
        lines += ["", *stage_f_command_lines(runs)]
    latency = latency_lines(report / LATENCY_FOLDER)
    if latency:
        lines += ["", "Latency (median over rounds of the paired ratio):", "", *latency]
    return lines


def plot_budget_curve(rows: Sequence[dict[str, object]], path: Path) -> bool:
    """Plots the test gain (y+b mAP@0.5) and the share of the miss removed against the budget.

    Welch error bars, the paper's figures beside them; False without data.
    """
    points = []
    for row in rows:
        values = {arm: [outcome(r, "map50_subset") for r in row["runs"][arm]] for arm in PAIR}
        found = welch(values["yolov5"], values["yoloz"])
        if found is not None:
            miss = 1 - sum(values["yolov5"]) / len(values["yolov5"])
            points.append((row["budget"], found.diff, found.se, miss))
    if not points:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (gain_ax, share_ax) = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    xs, gains, errs, misses = zip(*points, strict=True)
    label = "yoloz − yolov5 (N, 256 px)"
    gain_ax.errorbar(xs, gains, yerr=errs, marker="o", capsize=4, label=label)
    gain_ax.axhline(PAPER_GAIN, color="grey", linestyle="--", label=f"paper (S): +{PAPER_GAIN}")
    gain_ax.set_ylabel("test yellow+blue mAP@0.5 gain")
    shares = [g / m for g, m in zip(gains, misses, strict=True)]
    share_errs = [e / m for e, m in zip(errs, misses, strict=True)]
    share_ax.errorbar(xs, shares, yerr=share_errs, marker="o", capsize=4, label=label)
    paper_share = PAPER_GAIN / (1 - PAPER_BASELINE)
    share_ax.axhline(
        paper_share, color="grey", linestyle="--", label=f"paper (S): {paper_share:.2f}"
    )
    share_ax.set_ylabel("share of the baseline's miss removed")
    for ax in (gain_ax, share_ax):
        ax.axhline(0, color="black", linewidth=0.5)
        ax.set_xscale("log")
        ax.minorticks_off()
        ax.set_xticks(list(xs), [str(x) for x in xs])
        ax.set_xlabel("training budget (epochs)")
        ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)
    return True


def host_cell(run: Path) -> str:
    """The CPU a run trained on (``host.json``): ``AMD EPYC, AVX-512, AVX2 kernels``."""
    path = run / HOST_FILE
    if not path.is_file():
        return "not recorded"
    kinds = dict.fromkeys(_host_kind(start) for start in json.loads(path.read_text()))
    return " then ".join(kinds)


def _host_kind(start: dict) -> str:
    cpu = f"{start['cpu_model']}, {'AVX-512' if start['avx512f'] else 'no AVX-512'}"
    pinned = start.get("job_kernels", {}).get("ATEN_CPU_CAPABILITY")
    return f"{cpu}, {pinned.upper()} kernels" if pinned else cpu


def write_report(runs: Path = REPORT_RUNS, out: Path = REPORT) -> Path:
    """Writes ``report.md`` (and ``budget_curve.png``) from the finished runs; returns it."""
    rows = budget_rows(runs)
    lines = [
        "# Convergence study: the report",
        "",
        "Generated by `python tools/convergence_study.py report` from `runs/` under the "
        "pre-registered protocol (`PROTOCOL.md`). Choices read validation only; the test "
        "split's figures are the outcome.",
        "",
        "## Stage A: each arm's lr0 (50 epochs, seed 0, validation)",
        "",
        *stage_a_lines(runs),
        "",
        "## Stage B: the pair against the budget",
        "",
        *stage_b_lines(rows, runs),
    ]
    if plot_budget_curve(rows, out / "budget_curve.png"):
        lines += ["", "![gain against budget](budget_curve.png)"]
    lines += [
        "",
        "## Stage D: the P2 map alone at the longest budget",
        "",
        *stage_d_lines(rows, runs),
    ]
    lines += ["", "## Stage F: Ultralytics' P2 model beside the pair", ""]
    lines += stage_f_lines(rows, runs, out)
    lines += ["", "## Stage G: the data size", "", *stage_g_lines(rows, runs)]
    lines += [
        "",
        "## Runs and their code",
        "",
        "Each run's provenance commit, and whether `PROTOCOL.md` at that commit is the one here "
        "(the same text before its amendments, which are only appended), and the CPU it "
        "trained on (training repeats bit for bit on one instruction set, not across them; "
        "the column shows whether both arms of a seed trained on the same kind).",
        "",
        "| run | commit | protocol unchanged | CPU |",
        "|---|---|---|---|",
    ]
    for run in sorted(p for p in runs.iterdir() if (p / "results.json").is_file()):
        commit = provenance_commit(run)
        same = (
            "yes" if same_protocol(protocol_at(commit.split()[0]), protocol_text(out)) else "**no**"
        )
        lines.append(f"| {run.name} | {commit} | {same} | {host_cell(run)} |")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


# ------------------------------------------------------------------ running


#: Overrides whose key was renamed since the protocol's commit: new prefix -> the old one.
RENAMED_KEYS = {"latency.num_images=": "latency_images=", "latency.warmup=": "latency_warmup="}


def overrides_for(overrides: Sequence[str], code: Path) -> list[str]:
    """``overrides`` in the key names of ``code``'s config tree.

    The protocol's commit predates the ``latency`` node of ``conf/train.yaml`` (its keys were
    ``latency_images`` and ``latency_warmup``); a job run from such a checkout gets those.
    """
    train = yaml.safe_load((code / "conf" / "train.yaml").read_text()) or {}
    if "latency" in train:
        return list(overrides)
    renamed = []
    for override in overrides:
        for new, old in RENAMED_KEYS.items():
            if override.startswith(new):
                override = old + override[len(new) :]
        renamed.append(override)
    return renamed


def job_command(job: Job, work: Path, code: Path) -> list[str]:
    """The ``python`` arguments of a job: resume from its ``last.ckpt``, else its overrides."""
    run_dir = work / job.name
    last = run_dir / "last.ckpt"
    if last.is_file():
        return ["-m", "yoloz.cli.train", f"resume={last}", f"hydra.run.dir={run_dir}"]
    overrides = overrides_for(job.overrides(), code)
    return ["-m", "yoloz.cli.train", *overrides, f"hydra.run.dir={run_dir}"]


def pin_config_tree(code: Path) -> None:
    """Makes a run from ``code`` read the config tree of ``code``, not the installed checkout's.

    The editable install maps the package ``yoloz.conf`` to its own checkout's ``conf/``; a link
    ``yoloz/conf -> ../conf`` inside ``code`` (untracked, so the run's provenance stays clean)
    is found first on the path.
    """
    link = code / "yoloz" / "conf"
    if code.resolve() != ROOT.resolve() and not link.exists():
        link.symlink_to(Path("..") / "conf", target_is_directory=True)


def start_job(job: Job, work: Path, code: Path) -> subprocess.Popen:
    """Starts one job (one torch thread) with the code of ``code``; its console goes to a log."""
    run_dir = work / job.name
    run_dir.mkdir(parents=True, exist_ok=True)
    record_start(run_dir)
    pin_config_tree(code)
    command = job_command(job, work, code)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", **KERNELS}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(code), env.get("PYTHONPATH")]))
    log = (run_dir / "console.log").open("a")
    log.write(f"\n$ (cd {code} && python {' '.join(command)})\n")
    log.flush()
    return subprocess.Popen([sys.executable, *command], stdout=log, stderr=log, cwd=code, env=env)


def run_jobs(
    wanted: Callable[[Job], bool],
    work: Path,
    code: Path,
    slots: int,
    max_minutes: float | None,
    runs: Path = REPORT_RUNS,
) -> int:
    """Runs the planned jobs ``slots`` at a time, replanning as each finishes.

    A job that fails is not started again by this call (its console.log says why).
    """
    start = time.monotonic()
    running: dict[Job, subprocess.Popen] = {}
    failed: set[Job] = set()
    while True:
        for job, proc in list(running.items()):
            if proc.poll() is None:
                continue
            del running[job]
            run_dir = work / job.name
            ok = proc.returncode == 0 and (run_dir / "results.json").is_file()
            if ok:
                keep_small_files(run_dir, job, runs, (*KEPT_FILES, HOST_FILE))
            else:
                failed.add(job)
            print(
                f"{time.strftime('%H:%M:%S')} end {job.name} (exit {proc.returncode})", flush=True
            )
        late = max_minutes is not None and (time.monotonic() - start) / 60 > max_minutes
        todo = [
            j for j in plan(runs) if finished(j, runs) is None and wanted(j) and j not in running
        ]
        todo = [j for j in todo if j not in failed]
        while todo and len(running) < slots and not late:
            job = todo.pop(0)
            print(f"{time.strftime('%H:%M:%S')} start {job.name}", flush=True)
            running[job] = start_job(job, work, code)
        if not running:
            return 1 if failed else 0
        time.sleep(5)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("action", choices=("list", "run", "report"))
    parser.add_argument("--only", nargs="*", default=None, help="job names to run")
    parser.add_argument("--jobs", type=int, default=2, help="jobs side by side")
    parser.add_argument("--max-minutes", type=float, default=None, help="start no job after")
    parser.add_argument("--work", type=Path, default=WORK, help="folder of the run folders")
    parser.add_argument("--code", type=Path, default=ROOT, help="checkout the jobs run from")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    wanted = (lambda j: True) if args.only is None else (lambda j: j.name in args.only)
    if args.action == "report":
        print(write_report())
        return 0
    if args.action == "list":
        for job in filter(wanted, plan()):
            state = "done" if finished(job) else "todo"
            print(f"{state}  {job.name}  {' '.join(job.overrides())}")
        return 0
    return run_jobs(wanted, args.work, args.code.resolve(), args.jobs, args.max_minutes)


if __name__ == "__main__":
    sys.exit(main())
