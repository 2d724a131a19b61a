"""Dataset statistics: instances per class, box-size bins per class and split, plots."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from yoloz.data.formats.yolo import SplitIndex
from yoloz.metrics.keys import SIZE_BINS, SIZE_EDGES, size_bins_text


@dataclass
class SplitStats:
    """Boxes of one split in original pixels.

    Attributes:
        split: Split name.
        images: Number of images.
        classes: int64 [N] class of each box.
        xywh: float32 [N, 4] normalised centre and size of each box.
        wh_px: float32 [N, 2] width and height in original pixels.
    """

    split: str
    images: int
    classes: np.ndarray
    xywh: np.ndarray
    wh_px: np.ndarray


def split_stats(index: SplitIndex) -> SplitStats:
    """Collects the boxes of a scanned split."""
    classes, xywh, wh = [], [], []
    for shape, labels in zip(index.shapes, index.labels, strict=True):
        if not len(labels):
            continue
        h0, w0 = float(shape[0]), float(shape[1])
        classes.append(labels[:, 0].astype(np.int64))
        xywh.append(labels[:, 1:5])
        wh.append(labels[:, 3:5] * np.array([w0, h0], np.float32))
    return SplitStats(
        split=index.split,
        images=len(index),
        classes=np.concatenate(classes) if classes else np.zeros(0, np.int64),
        xywh=np.concatenate(xywh) if xywh else np.zeros((0, 4), np.float32),
        wh_px=np.concatenate(wh) if wh else np.zeros((0, 2), np.float32),
    )


def size_bin(wh_px: np.ndarray, edges: Sequence[float] = SIZE_EDGES) -> np.ndarray:
    """Size bin of each box: 0 small (area < edges[0]**2), 1 medium, 2 large (>= edges[1]**2).

    Args:
        wh_px: float [N, 2] width, height in pixels.
        edges: Bin edges as side lengths (COCO's, `yoloz.metrics.keys.SIZE_EDGES`).

    Returns:
        int64 [N].
    """
    area = wh_px[:, 0] * wh_px[:, 1]
    return np.digitize(area, [edge**2 for edge in edges]).astype(np.int64)


def size_table(
    stats: Sequence[SplitStats], names: Sequence[str], edges: Sequence[float] = SIZE_EDGES
) -> np.ndarray:
    """int64 [S, C, B] box counts per split, class and size bin (B = ``len(edges) + 1``)."""
    table = np.zeros((len(stats), len(names), len(edges) + 1), np.int64)
    for s, st in enumerate(stats):
        np.add.at(table[s], (st.classes, size_bin(st.wh_px, edges)), 1)
    return table


def format_report(
    stats: Sequence[SplitStats], names: Sequence[str], edges: Sequence[float] = SIZE_EDGES
) -> str:
    """Plain-text tables: images and boxes per split, then counts per class and size bin."""
    table = size_table(stats, names, edges)
    width = max(12, *(len(n) for n in names))
    lines = [f"size bins (original pixels): {size_bins_text(edges, SIZE_BINS, square='^2')}"]
    for s, st in enumerate(stats):
        total = len(st.classes)
        per_image = total / max(st.images, 1)
        lines.append("")
        lines.append(f"{st.split}: {st.images} images, {total} boxes ({per_image:.1f} per image)")
        lines.append(
            f"  {'class':<{width}} {'boxes':>7} {'share':>7} "
            + " ".join(f"{b:>8}" for b in SIZE_BINS)
            + f" {'median wxh px':>14}"
        )
        for c, name in enumerate(names):
            count = int(table[s, c].sum())
            share = count / max(total, 1)
            wh = st.wh_px[st.classes == c]
            med = f"{np.median(wh[:, 0]):.1f}x{np.median(wh[:, 1]):.1f}" if len(wh) else "-"
            lines.append(
                f"  {name:<{width}} {count:>7} {share:>7.1%} "
                + " ".join(f"{int(v):>8}" for v in table[s, c])
                + f" {med:>14}"
            )
        bins = table[s].sum(0)
        fractions = " ".join(f"{v / max(total, 1):>8.1%}" for v in bins)
        lines.append(f"  {'all':<{width}} {total:>7} {'':>7} {fractions}")
    return "\n".join(lines)


def plot_class_counts(stats: Sequence[SplitStats], names: Sequence[str], path: Path) -> Path:
    """Bar chart of instances per class, one bar group per split."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    x = np.arange(len(names))
    width = 0.8 / max(len(stats), 1)
    for s, st in enumerate(stats):
        counts = np.bincount(st.classes, minlength=len(names))[: len(names)]
        bars = ax.bar(x + (s - (len(stats) - 1) / 2) * width, counts, width, label=st.split)
        ax.bar_label(bars, fontsize=7)
    ax.set_xticks(x, names, rotation=20)
    ax.set_ylabel("instances")
    ax.set_title("Instances per class")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_correlogram(xywh: np.ndarray, path: Path, max_points: int = 200_000) -> Path:
    """Pairwise 2-D histograms of normalised x, y, w, h with 1-D histograms on the diagonal."""
    import matplotlib.pyplot as plt

    data = xywh[:max_points]
    labels = ["x", "y", "width", "height"]
    fig, axes = plt.subplots(4, 4, figsize=(8, 8), dpi=110)
    for i in range(4):
        for j in range(4):
            ax = axes[i, j]
            if i == j:
                ax.hist(data[:, i], bins=50, color="tab:blue")
            elif i > j:
                ax.hist2d(data[:, j], data[:, i], bins=50, cmap="Blues", cmin=1)
            else:
                ax.set_axis_off()
                continue
            if i == 3:
                ax.set_xlabel(labels[j])
            if j == 0 and i > 0:
                ax.set_ylabel(labels[i])
            ax.tick_params(labelsize=6)
    fig.suptitle("Box centre and size correlogram (normalised)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_size_bins(
    stats: Sequence[SplitStats],
    names: Sequence[str],
    path: Path,
    edges: Sequence[float] = SIZE_EDGES,
) -> Path:
    """Stacked bars of small/medium/large counts per class, one panel per split."""
    import matplotlib.pyplot as plt

    table = size_table(stats, names, edges)
    fig, axes = plt.subplots(1, len(stats), figsize=(4 * len(stats), 4), dpi=110, squeeze=False)
    colours = ("tab:red", "tab:orange", "tab:green")
    for s, st in enumerate(stats):
        ax = axes[0, s]
        bottom = np.zeros(len(names))
        for b, bin_name in enumerate(SIZE_BINS):
            ax.bar(names, table[s, :, b], bottom=bottom, color=colours[b], label=bin_name)
            bottom += table[s, :, b]
        ax.set_title(f"{st.split}: box sizes per class")
        ax.tick_params(axis="x", rotation=20)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def write_report(
    indexes: Mapping[str, SplitIndex],
    names: Sequence[str],
    out_dir: Path,
    edges: Sequence[float] = SIZE_EDGES,
) -> dict[str, Path]:
    """Writes ``stats.txt`` and the three PNGs into ``out_dir``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = [split_stats(index) for index in indexes.values()]
    text = format_report(stats, names, edges)
    (out_dir / "stats.txt").write_text(text + "\n")
    all_xywh = np.concatenate([st.xywh for st in stats])
    return {
        "text": out_dir / "stats.txt",
        "classes": plot_class_counts(stats, names, out_dir / "class_counts.png"),
        "correlogram": plot_correlogram(all_xywh, out_dir / "labels_correlogram.png"),
        "sizes": plot_size_bins(stats, names, out_dir / "size_bins.png", edges),
    }


def plot_labels(
    stats: SplitStats, names: Sequence[str], path: Path, edges: Sequence[float] = SIZE_EDGES
) -> Path:
    """YOLOv5's ``labels`` figure for one split: class counts, box sizes, x/y and w/h.

    Four panels of a fixed size (readable and bounded at 80 classes: class names are shown
    up to 30 classes, indices beyond): instances per class; the histogram of box sizes
    (sqrt of the area in original pixels, the size-bin ``edges`` marked); 2-D histograms of the
    normalised centres and of the normalised widths and heights.

    Args:
        stats: The split's boxes (`split_stats`).
        names: Class names, index = class id.
        path: The PNG to write.
        edges: Size-bin edges as side lengths in pixels.

    Returns:
        ``path``.
    """
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(9, 7), dpi=100)
    ax = axes[0, 0]
    counts = np.bincount(stats.classes, minlength=len(names))[: len(names)]
    ax.bar(np.arange(len(names)), counts, color="tab:blue")
    if len(names) <= 30:
        ax.set_xticks(np.arange(len(names)), names, rotation=90 if len(names) > 8 else 20)
    else:
        ax.set_xlabel("class id")
    ax.tick_params(labelsize=7)
    ax.set_ylabel("instances")
    ax.set_title(f"{stats.split}: {len(stats.classes)} boxes in {stats.images} images")
    ax = axes[0, 1]
    side = np.sqrt(np.prod(stats.wh_px, axis=1)) if len(stats.wh_px) else np.zeros(0)
    ax.hist(side, bins=50, color="tab:blue")
    for edge in edges:
        ax.axvline(edge, color="tab:red", linestyle="--", linewidth=1)
    ax.set_xlabel("sqrt(box area), original px")
    ax.set_title(f"box sizes ({' | '.join(SIZE_BINS)})")
    for ax, (i, j), (xl, yl) in (
        (axes[1, 0], (0, 1), ("x", "y")),
        (axes[1, 1], (2, 3), ("width", "height")),
    ):
        if len(stats.xywh):
            ax.hist2d(stats.xywh[:, i], stats.xywh[:, j], bins=50, cmap="Blues", cmin=1)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
