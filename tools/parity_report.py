"""The tables and the plot of ``tools/parity_yolov5.py``: one protocol's runs, both implementations.

Reads ``<report dir>/runs/<impl>-seed<S>/evaluation.json`` (yoloz's evaluator on the test split,
``best`` and ``last`` checkpoints) and the per-epoch ``results.csv`` of each run, and writes:

- ``runs.csv``: one row per run and checkpoint (all-class, yellow+blue and size-bin mAPs, the
  AP50 of every class, the largest anchor);
- ``summary.md``: per implementation the mean and sample standard deviation over seeds, the
  difference yoloz - YOLOv5 in units of YOLOv5's seed σ, whether it lies within two σ, and
  Welch's t of the two samples; then every measured option (``yoloz_<option>`` runs: one
  deviation from YOLOv5 switched on) against the default and YOLOv5;
- ``val_curves.png``: validation mAP@0.5 and box loss by epoch of every run, both
  implementations in one plot (each side's own validation: YOLOv5's val.py, yoloz's COCO mAP).

Importable without the ``yolov5`` package; ``write_report`` is deterministic (same files, same
bytes) for the same inputs.
"""

from __future__ import annotations

import csv
import json
import statistics
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

CLASS_NAMES = ("yellow", "blue", "orange", "large_orange")
HEADLINE = (
    ("map50", "mAP@0.5"),
    ("map", "mAP@.5:.95"),
    ("map50_subset", "yellow+blue mAP@0.5"),
    ("map50_small", "small mAP@0.5"),
    ("map50_small_subset", "yellow+blue small mAP@0.5"),
)
#: Per-epoch columns: (yoloz results.csv, YOLOv5 results.csv).
CURVES = (
    ("map50", "metrics/mAP_0.5", "validation mAP@0.5"),
    ("val/box_loss", "val/box_loss", "validation box loss"),
)
IMPLS = ("yolov5", "yoloz")
#: Metrics of the options table (an option's runs against the default's and YOLOv5's).
OPTION_KEYS = (
    ("map50", "mAP@0.5"),
    ("map", "mAP@.5:.95"),
    ("ap50_large_orange", "AP50 large_orange"),
)
CHECKPOINTS = ("best", "last")


def read_runs(runs_dir: Path) -> list[dict[str, Any]]:
    """One record per finished run: ``impl``, ``seed``, ``evaluation``, ``curves``."""
    records = []
    for folder in sorted(runs_dir.glob("*-seed*")):
        evaluation = folder / "evaluation.json"
        if not evaluation.is_file():
            continue
        impl, seed = folder.name.rsplit("-seed", 1)
        records.append(
            {
                "impl": impl,
                "seed": int(seed),
                "evaluation": json.loads(evaluation.read_text()),
                "curves": read_curves(folder / "results.csv", impl),
            }
        )
    return records


def read_curves(path: Path, impl: str) -> dict[str, list[float]]:
    """Per-epoch validation curves of a run's ``results.csv`` (YOLOv5 pads its headers)."""
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        rows = [{k.strip(): v.strip() for k, v in row.items()} for row in csv.DictReader(f)]
    curves: dict[str, list[float]] = {}
    for ours, theirs, _ in CURVES:
        column = theirs if impl == "yolov5" else ours
        curves[ours] = [float(r[column]) if r.get(column) else float("nan") for r in rows]
    return curves


def metric_row(record: Mapping[str, Any], which: str) -> dict[str, Any]:
    """The flat row of one run's checkpoint."""
    evaluation = record["evaluation"][which]
    metrics = evaluation["metrics"]
    per_class = metrics.get("per_class", {})
    row: dict[str, Any] = {"impl": record["impl"], "seed": record["seed"], "checkpoint": which}
    for key, _ in HEADLINE:
        row[key] = metrics.get(key)
    for name in CLASS_NAMES:
        row[f"ap50_{name}"] = per_class.get(name, {}).get("ap50")
    row["test_box_loss"] = metrics.get("box_loss")
    largest = max(evaluation["anchors"][-1], key=lambda wh: wh[0] * wh[1])
    row["largest_anchor"] = f"{largest[0]:.1f}x{largest[1]:.1f}"
    return row


def _fmt(value: float | None, digits: int = 3) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def compare(rows: Sequence[Mapping[str, Any]], key: str) -> dict[str, Any]:
    """Means, seed σ and the yoloz - YOLOv5 difference of one metric."""
    values = {
        impl: [float(r[key]) for r in rows if r["impl"] == impl and r[key] is not None]
        for impl in IMPLS
    }
    stats: dict[str, Any] = {}
    for impl, vals in values.items():
        stats[impl] = (
            statistics.fmean(vals) if vals else None,
            statistics.stdev(vals) if len(vals) > 1 else None,
            len(vals),
        )
    mean5, sd5, n5 = stats["yolov5"]
    meanz, sdz, nz = stats["yoloz"]
    diff = None if mean5 is None or meanz is None else meanz - mean5
    within = None if diff is None or not sd5 else abs(diff) <= 2 * sd5
    welch = None
    if diff is not None and sd5 is not None and sdz is not None and (sd5 or sdz):
        welch = diff / (sd5**2 / n5 + sdz**2 / nz) ** 0.5
    return {
        "stats": stats,
        "diff": diff,
        "within": within,
        "sigmas": (diff / sd5) if sd5 else None,
        "welch_t": welch,
    }


def summary_table(rows: Sequence[Mapping[str, Any]], which: str) -> list[str]:
    """Markdown lines: one metric per row, both implementations, the verdict."""
    chosen = [r for r in rows if r["checkpoint"] == which]
    lines = [
        f"| {which} checkpoint, test split | YOLOv5 train.py | yoloz yolov5_n | yoloz - YOLOv5 |"
        " within 2 σ of YOLOv5 | Welch t |",
        "|---|---:|---:|---:|:---:|---:|",
    ]
    keys = [
        *HEADLINE,
        *((f"ap50_{n}", f"AP50 {n}") for n in CLASS_NAMES),
        ("test_box_loss", "test box loss"),
    ]
    for key, label in keys:
        result = compare(chosen, key)
        cells = []
        for impl in IMPLS:
            mean, sd, n = result["stats"][impl]
            cell = _fmt(mean) + (f" ± {sd:.3f}" if sd is not None else "") + f" (n={n})"
            cells.append(cell if mean is not None else "")
        diff = result["diff"]
        sig = result["sigmas"]
        delta = "" if diff is None else f"{diff:+.3f}" + (f" ({sig:+.1f} σ)" if sig else "")
        verdict = {True: "yes", False: "**no**", None: ""}[result["within"]]
        welch = "" if result["welch_t"] is None else f"{result['welch_t']:+.2f}"
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {delta} | {verdict} | {welch} |")
    return lines


def _mean(rows: Sequence[Mapping[str, Any]], impl: str, key: str) -> float | None:
    values = [float(r[key]) for r in rows if r["impl"] == impl and r[key] is not None]
    return statistics.fmean(values) if values else None


def options_table(rows: Sequence[Mapping[str, Any]], which: str = "best") -> list[str]:
    """Markdown lines: each measured option's mean against the default's and YOLOv5's."""
    chosen = [r for r in rows if r["checkpoint"] == which]
    options = sorted({r["impl"] for r in chosen} - set(IMPLS))
    if not options:
        return []
    header = " | ".join(f"{label} (Δ to default)" for _, label in OPTION_KEYS)
    lines = [
        f"Options (one deviation from YOLOv5 each, {which} checkpoint; seeds in brackets):",
        "",
        f"| run | {header} |",
        "|---|" + "---:|" * len(OPTION_KEYS),
    ]
    for impl in ("yolov5", "yoloz", *options):
        seeds = sorted(r["seed"] for r in chosen if r["impl"] == impl)
        cells = []
        for key, _ in OPTION_KEYS:
            mean, default = _mean(chosen, impl, key), _mean(chosen, "yoloz", key)
            delta = "" if impl == "yoloz" or default is None else f" ({mean - default:+.3f})"
            cells.append("" if mean is None else f"{mean:.3f}{delta}")
        lines.append(f"| {impl} {seeds} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def write_runs_csv(rows: Sequence[Mapping[str, Any]], path: Path) -> None:
    """``runs.csv``."""
    if not rows:
        return
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: _fmt(v, 4) if isinstance(v, float) else v for k, v in row.items()})


def plot_curves(records: Sequence[Mapping[str, Any]], path: Path, title: str) -> None:
    """``val_curves.png``: every run's validation curves, YOLOv5 and yoloz in one figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = {"yolov5": "tab:blue", "yoloz": "tab:orange"}
    records = [r for r in records if r["impl"] in colours]
    fig, axes = plt.subplots(1, len(CURVES), figsize=(11, 4), dpi=100)
    for ax, (key, _, label) in zip(axes, CURVES, strict=True):
        for record in records:
            values = record["curves"].get(key)
            if not values:
                continue
            name = "YOLOv5 train.py" if record["impl"] == "yolov5" else "yoloz yolov5_n"
            ax.plot(
                range(len(values)),
                values,
                color=colours[record["impl"]],
                alpha=0.8,
                label=f"{name}, seed {record['seed']}",
            )
        ax.set_xlabel("epoch")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, metadata={"Software": None})
    plt.close(fig)


def write_report(out_dir: Path, protocol: str) -> list[str]:
    """Writes ``runs.csv``, ``summary.md`` and ``val_curves.png`` into ``out_dir``.

    Returns:
        The summary's lines (also printed).
    """
    records = read_runs(out_dir / "runs")
    rows = [metric_row(r, which) for which in CHECKPOINTS for r in records]
    rows.sort(key=lambda r: (r["checkpoint"], r["impl"], r["seed"]))
    write_runs_csv(rows, out_dir / "runs.csv")
    lines = [f"# YOLOv5 parity, protocol `{protocol}`", ""]
    lines += ["Test split, yoloz's evaluator for both (val.py NMS, COCO mAP); mean ± seed σ.", ""]
    for which in CHECKPOINTS:
        lines += [*summary_table(rows, which), ""]
    lines += options_table(rows)
    (out_dir / "summary.md").write_text("\n".join(lines))
    if records:
        plot_curves(records, out_dir / "val_curves.png", f"protocol {protocol}: validation")
    print("\n".join(lines))
    return lines
