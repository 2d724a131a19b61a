"""Evaluation plots as PNG files: PR and confidence curves, mAP@0.5 by size, confusion matrix.

The confidence curves are YOLOv5's F1_curve.png, P_curve.png and R_curve.png. Inputs are
what :class:`~yoloz.metrics.SizeBinnedMAP` and :class:`~yoloz.metrics.DetectionConfusionMatrix`
compute, so the plots show exactly the reported numbers. Figures are built on matplotlib's
``Figure`` with the Agg canvas directly, so importing this module never changes the user's
pyplot backend.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from torch import Tensor

from yoloz.metrics.keys import AP50_PER_CLASS, MAP50, result_key
from yoloz.viz import class_colors, to_hex

PR_CURVES_PNG = "pr_curves.png"
MAP_BY_SIZE_PNG = "map50_by_size.png"
CONFUSION_PNG = "confusion_matrix.png"
#: Confidence curves: file name, details key and axis label (YOLOv5's names).
CONFIDENCE_CURVES = {
    "F1_curve": ("f1_conf", "F1"),
    "P_curve": ("precision_conf", "Precision"),
    "R_curve": ("recall_conf", "Recall"),
}
#: Classes named in a curve legend at most (more classes: only the mean is named).
MAX_LEGEND_CLASSES = 20


def _colours(class_names: Sequence[str]) -> list[str]:
    """Matplotlib colour per class: `yoloz.viz`'s palette (cone classes in cone colours)."""
    return [to_hex(c) for c in class_colors(class_names)]


def plot_pr_curves(details: Mapping[str, Any], path: str | Path) -> Path:
    """Precision-recall curve per class at IoU 0.5 (COCO's interpolated curve).

    Args:
        details: :attr:`SizeBinnedMAP.details`: ``recall_thresholds [101]``,
            ``precision50 [K, 101]`` (-1 for classes without ground truth), ``class_names``.
        path: PNG file to write.

    Returns:
        The written path.
    """
    recall = np.asarray(details["recall_thresholds"])
    precision = np.asarray(details["precision50"], dtype=float)
    names = list(details["class_names"])
    colours = _colours(names)
    fig, ax = _figure((7, 6))
    valid = []
    for k, name in enumerate(names):
        if (precision[k] < 0).all():
            continue
        valid.append(k)
        ap = precision[k].mean()
        ax.plot(recall, precision[k], lw=1.2, color=colours[k], label=f"{name} {ap:.3f}")
    if valid:
        mean_curve = precision[valid].mean(0)
        ax.plot(
            recall, mean_curve, lw=3, color="black", label=f"all classes {mean_curve.mean():.3f}"
        )
    else:
        ax.text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=ax.transAxes)
    ax.set(xlabel="Recall", ylabel="Precision", xlim=(0, 1), ylim=(0, 1.01))
    ax.set_title("Precision-recall at IoU 0.5 (legend: AP@0.5)")
    ax.grid(alpha=0.3)
    if valid:
        ax.legend(loc="lower left", fontsize=8)
    return _save(fig, path)


def plot_confidence_curve(details: Mapping[str, Any], kind: str, path: str | Path) -> Path:
    """F1, precision or recall against the confidence threshold, per class and their mean.

    Args:
        details: :attr:`SizeBinnedMAP.details`: ``confidence_grid [T]``, the ``kind``'s curve
            ``[K, T]`` (``f1_conf``, ``precision_conf`` or ``recall_conf``: COCO's IoU-0.5
            matches), ``num_gt_per_class [K]``, ``class_names``.
        kind: A key of `CONFIDENCE_CURVES`: ``"F1_curve"``, ``"P_curve"`` or ``"R_curve"``.
        path: PNG file to write.

    Returns:
        The written path. Classes without ground truth are left out; the legend names the
        classes only up to `MAX_LEGEND_CLASSES`. The mean curve's best point is in its label
        (YOLOv5's "all classes 0.62 at 0.31").
    """
    key, label = CONFIDENCE_CURVES[kind]
    grid = np.asarray(details["confidence_grid"], dtype=float)
    curves = np.asarray(details[key], dtype=float)
    names = list(details["class_names"])
    valid = [k for k in range(len(names)) if int(details["num_gt_per_class"][k]) > 0]
    colours = _colours(names)
    fig, ax = _figure((7, 6))
    named = len(valid) <= MAX_LEGEND_CLASSES
    for k in valid:
        ax.plot(grid, curves[k], lw=1, color=colours[k], label=names[k] if named else None)
    if valid:
        mean = curves[valid].mean(0)
        best = int(np.argmax(mean)) if kind != "R_curve" else 0
        text = f"all classes {mean[best]:.2f} at {grid[best]:.3f}"
        ax.plot(grid, mean, lw=3, color="black", label=text)
        ax.legend(loc="lower left" if kind != "P_curve" else "lower right", fontsize=8)
    else:
        ax.text(0.5, 0.5, "no ground truth", ha="center", va="center", transform=ax.transAxes)
    ax.set(xlabel="Confidence", ylabel=label, xlim=(0, 1), ylim=(0, 1.01))
    ax.set_title(f"{label}-confidence at IoU 0.5")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_map_by_size(
    results: Mapping[str, Tensor], details: Mapping[str, Any], path: str | Path
) -> Path:
    """Grouped bars of mAP@0.5 overall and per size bin: all classes, subset, each class.

    Args:
        results: :meth:`SizeBinnedMAP.compute` output.
        details: :attr:`SizeBinnedMAP.details` of the same compute.
        path: PNG file to write.

    Returns:
        The written path. Bins without ground truth show "n/a" instead of a bar.
    """
    bins = ["all", *details["bin_names"]]
    names = list(details["class_names"])
    per_class_all = results[AP50_PER_CLASS].reshape(-1).tolist()
    per_bin = np.asarray(details["ap50_per_class_bin"], dtype=float)

    def by_size(subset: bool) -> list[float]:
        sizes = [None, *bins[1:]]
        return [float(results[result_key(MAP50, size, subset=subset)]) for size in sizes]

    series: list[tuple[str, list[float], str]] = [("all classes", by_size(False), "black")]
    if details.get("subset_indices"):
        subset = ", ".join(names[i] for i in details["subset_indices"])
        series.append((f"subset ({subset})", by_size(True), "0.5"))
    for k, (name, colour) in enumerate(zip(names, _colours(names), strict=True)):
        series.append((name, [per_class_all[k], *per_bin[k].tolist()], colour))

    fig, ax = _figure((max(7, 1.6 * len(bins) * max(1, len(series)) / 3), 5))
    width = 0.8 / len(series)
    x = np.arange(len(bins))
    for j, (label, values, colour) in enumerate(series):
        pos = x - 0.4 + width * (j + 0.5)
        shown = [max(v, 0.0) for v in values]
        ax.bar(pos, shown, width, label=label, color=colour, edgecolor="white")
        for p, v in zip(pos, values, strict=True):
            text = "n/a" if v < 0 else f"{v:.2f}"
            ax.text(p, max(v, 0.0) + 0.01, text, ha="center", va="bottom", fontsize=6, rotation=90)
    ax.set_xticks(x, bins)
    ax.set(ylabel="mAP@0.5", ylim=(0, 1.15), title="mAP@0.5 by object size")
    ax.legend(fontsize=8, ncol=min(4, len(series)), loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, path)


#: Largest matrix side (classes + background) whose cells are annotated with their values.
CELL_TEXT_MAX = 16


def plot_confusion_matrix(
    matrix: Tensor | np.ndarray,
    class_names: Sequence[str],
    path: str | Path,
    normalize: bool = True,
) -> Path:
    """Heat map of a detection confusion matrix (rows predicted, columns true, + background).

    Args:
        matrix: ``[nc + 1, nc + 1]`` counts from :class:`DetectionConfusionMatrix`.
        class_names: ``nc`` names.
        path: PNG file to write.
        normalize: divide each column by its total (fraction of each true class).

    Returns:
        The written path.
    """
    counts = np.asarray(matrix, dtype=float)
    labels = [*class_names, "background"]
    values = counts / np.maximum(counts.sum(0, keepdims=True), 1) if normalize else counts
    n = len(labels)
    # Bounded size (at most 14 x 12 inches): cell values are written up to CELL_TEXT_MAX
    # classes, tick labels shrink beyond 20 classes.
    fig, ax = _figure((min(1.2 * n + 3, 14.0), min(1.0 * n + 2.5, 12.0)))
    image = ax.imshow(values, cmap="Blues", vmin=0, vmax=1 if normalize else None)
    fig.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
    if n <= CELL_TEXT_MAX:
        for i in range(n):
            for j in range(n):
                text = f"{values[i, j]:.2f}" if normalize else f"{int(counts[i, j])}"
                dark = values[i, j] > (0.5 if normalize else values.max() / 2)
                ax.text(
                    j,
                    i,
                    text,
                    ha="center",
                    va="center",
                    fontsize=8,
                    color="white" if dark else "black",
                )
    tick_size = 8 if n <= 20 else max(3, int(160 / n))
    rotation, align = (45, "right") if n <= 20 else (90, "center")
    ax.set_xticks(range(n), labels, rotation=rotation, ha=align, fontsize=tick_size)
    ax.set_yticks(range(n), labels, fontsize=tick_size)
    ax.set(xlabel="True", ylabel="Predicted")
    ax.set_title("Confusion matrix" + (" (column-normalised)" if normalize else ""))
    return _save(fig, path)


def save_test_plots(
    results: Mapping[str, Tensor],
    details: Mapping[str, Any],
    confusion: Tensor | np.ndarray,
    out_dir: str | Path,
) -> dict[str, Path]:
    """Writes the test plots into ``out_dir`` (created if needed).

    Returns:
        ``{"pr_curves": path, "map50_by_size": path, "confusion_matrix": path}`` and, when
        ``details`` has the confidence curves, ``"F1_curve"``, ``"P_curve"``, ``"R_curve"``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "pr_curves": plot_pr_curves(details, out / PR_CURVES_PNG),
        "map50_by_size": plot_map_by_size(results, details, out / MAP_BY_SIZE_PNG),
        "confusion_matrix": plot_confusion_matrix(
            confusion, details["class_names"], out / CONFUSION_PNG
        ),
    }
    if "confidence_grid" in details:
        for kind in CONFIDENCE_CURVES:
            paths[kind] = plot_confidence_curve(details, kind, out / f"{kind}.png")
    return paths


def _figure(size: tuple[float, float]) -> tuple[Figure, Any]:
    """A figure on an Agg canvas with one axes."""
    fig = Figure(figsize=size, dpi=120)
    FigureCanvasAgg(fig)
    return fig, fig.subplots()


def _save(fig: Figure, path: str | Path) -> Path:
    """Writes a figure as PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path
