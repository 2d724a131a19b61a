"""The report's plots as PNG files, byte-identical for the same rows.

Figures are built on matplotlib's ``Figure`` with the Agg canvas directly (the user's pyplot
backend is never touched) and saved without the ``Software`` metadata, so the bytes depend on
the rows and the matplotlib version only.

A setting is a scale and a training image size (``N 256``).

- ``ablation_bars.png``: per variant, bars of mAP@0.5, small-object mAP@0.5 and inference
  latency (one bar per setting), error bars the std over seeds (a single-seed bar is hatched
  and has none), a dashed line at the baseline.
- ``ablation_family.png``: mAP@0.5 against inference latency, one point per variant and
  setting with error bars; the baseline and the YOLO-Z family highlighted and joined.
- ``ablation_tradeoff.png``: inference latency against small-object mAP@0.5, one line per
  variant through its settings.
- ``ablation_ratios.png``: each variant's ratio to the baseline at the same setting.
- ``headline_curve.png``: the YOLO-Z recipe's gain over the baseline against the training
  image size, ± its standard error (only when a scale was trained at several sizes).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from yoloz.metrics.keys import MAP50, MAP50_SMALL
from yoloz.report.collect import LATENCY_INFERENCE
from yoloz.report.table import (
    CURVE_KEYS,
    NOISE_FACTOR,
    PAPER_GAINS,
    PAPER_LABEL,
    Row,
    as_mapping,
    baselines,
    curve_rows,
    difference,
    has_subset,
    ordered_settings,
    ratio,
    setting_label,
    standard_error,
    subset_label,
)
from yoloz.report.variants import BASELINE, RECIPE_FAMILY, scale_order

# Metadata that would make the bytes depend on more than the figure.
PNG_METADATA = {"Software": None}
DPI = 120
BASELINE_STYLE = {"color": "black", "marker": "s", "markersize": 8, "zorder": 4}
FAMILY_STYLE = {"color": "#d62728", "marker": "*", "markersize": 13, "zorder": 5}
OTHER_MARKERS = ("o", "^", "v", "D", "P", "X", "<", ">")


def _figure(size: tuple[float, float], rows: int = 1, cols: int = 1, **kwargs: Any) -> tuple:
    fig = Figure(figsize=size, dpi=DPI)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False, **kwargs)


def _save(fig: Figure, path: Path, rect: tuple[float, float, float, float] | None = None) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout(rect=rect)
    fig.savefig(path, format="png", dpi=DPI, metadata=PNG_METADATA)
    return path


def _variants(rows: Sequence[Row]) -> list[str]:
    return sorted({r.variant for r in rows}, key=lambda v: (v != BASELINE, v))


def _colour(index: int, count: int) -> Any:
    """Colour ``index`` of ``count``: matplotlib's 10-colour cycle, or tab20 past 10."""
    if count <= 10:
        return f"C{index % 10}"
    return colormaps["tab20"](index % 20)


def _err(value: float) -> float:
    return 0.0 if math.isnan(value) else value


def _finite(values: Sequence[float]) -> list[float]:
    return [v for v in values if not math.isnan(v)]


def _baseline_band(ax: Any, mean: float, std: float, colour: Any) -> None:
    """The baseline's mean as a dashed line and its ± `NOISE_FACTOR` seed σ noise band."""
    ax.axhline(mean, color=colour, ls="--", lw=1)
    if not math.isnan(std) and std > 0:
        band = NOISE_FACTOR * std
        ax.axhspan(mean - band, mean + band, color=colour, alpha=0.15, lw=0)


def _sorted_members(rows: Sequence[Row], variant: str) -> list[Row]:
    members = [r for r in rows if r.variant == variant]
    return sorted(members, key=lambda r: (scale_order(r.scale), r.scale, r.img_size))


def plot_bars(
    rows: Sequence[Row], path: Path, keys: Sequence[str] = (MAP50, MAP50_SMALL), note: str = ""
) -> Path:
    """Bars per variant of mAP@0.5, small-object mAP@0.5 and inference latency (± seed std).

    The baseline of each setting is drawn across as a dashed line with a band of ± 2 seed σ
    (when it has several seeds). A variant with a single run is drawn hatched and without an
    error bar: its seed noise is unknown, not zero.

    Args:
        rows: Aggregated rows.
        path: PNG file to write.
        keys: The mAP@0.5 and small-object mAP@0.5 figures to draw (all classes or a subset).
        note: What the metrics average ("class subset", "all classes"), for the titles.
    """
    variants, settings = _variants(rows), ordered_settings(rows)
    table = as_mapping(rows)
    base = baselines(rows)
    suffix = f" ({note})" if note else ""
    panels = (
        (keys[0], f"mAP@0.5{suffix}"),
        (keys[1], f"small-object mAP@0.5{suffix}"),
        (LATENCY_INFERENCE, "inference latency (ms, batch 1)"),
    )
    fig, axes = _figure((max(7.0, 0.45 * len(variants) * len(settings) + 2.5), 10), 3, 1)
    width = 0.8 / len(settings)
    for ax, (key, title) in zip(axes[:, 0], panels, strict=True):
        for j, setting in enumerate(settings):
            colour = f"C{j % 10}"
            seeded: dict[str, list[float]] = {"x": [], "y": [], "err": []}
            single: dict[str, list[float]] = {"x": [], "y": []}
            for i, variant in enumerate(variants):
                row = table.get((variant, *setting))
                if row is None or math.isnan(row.mean[key]):
                    continue
                x = i + (j - (len(settings) - 1) / 2) * width
                if row.count(key) > 1:
                    seeded["x"].append(x)
                    seeded["y"].append(row.mean[key])
                    seeded["err"].append(_err(row.std[key]))
                else:
                    single["x"].append(x)
                    single["y"].append(row.mean[key])
            label = setting_label(setting)
            ax.bar(
                seeded["x"],
                seeded["y"],
                width=width,
                yerr=seeded["err"],
                capsize=3,
                color=colour,
                label=label if seeded["x"] else None,
            )
            ax.bar(
                single["x"],
                single["y"],
                width=width,
                color=colour,
                alpha=0.55,
                hatch="//",
                edgecolor="white",
                label=f"{label}, 1 run (no error bar)" if single["x"] else None,
            )
            if setting in base and not math.isnan(base[setting].mean[key]):
                _baseline_band(ax, base[setting].mean[key], base[setting].std[key], colour)
        ax.set_title(f"{title}; band: baseline ± {NOISE_FACTOR:g} seed σ")
        ax.grid(axis="y", alpha=0.3)
        ax.set_xticks(range(len(variants)), variants, rotation=40, ha="right", fontsize=8)
        if key != LATENCY_INFERENCE:
            values = [r.mean[key] for r in rows]
            tops = [r.mean[key] + _err(r.std[key]) for r in rows]
            finite, finite_tops = _finite(values), _finite(tops)
            if finite:
                spread = max(finite_tops) - min(finite)
                low = max(0.0, min(finite) - max(0.5 * spread, 0.02))
                ax.set_ylim(low, min(1.0, max(finite_tops) + 0.1 * spread + 0.01))
    handles, labels = axes[0, 0].get_legend_handles_labels()
    if len(settings) > 1 or any("1 run" in label for label in labels):
        axes[0, 0].legend(
            handles, labels, title="setting", fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1)
        )
    return _save(fig, path)


def _style(variant: str, index: int) -> dict[str, Any]:
    if variant == BASELINE:
        return dict(BASELINE_STYLE)
    if variant == RECIPE_FAMILY:
        return dict(FAMILY_STYLE)
    return {
        "color": _colour(index, 10),
        "marker": OTHER_MARKERS[(index // 10) % len(OTHER_MARKERS)],
        "markersize": 6,
        "alpha": 0.85,
        "zorder": 3,
    }


def plot_family(rows: Sequence[Row], path: Path) -> Path:
    """mAP@0.5 against inference latency: one point per variant and scale, ± seed std.

    The baseline (black squares) and the YOLO-Z family (red stars) are joined across scales.
    """
    variants, settings = _variants(rows), ordered_settings(rows)
    fig, axes = _figure((8.5, 6))
    ax = axes[0, 0]
    for index, variant in enumerate(v for v in variants if v not in (BASELINE, RECIPE_FAMILY)):
        _family_points(ax, rows, variant, _style(variant, index), len(settings) > 1)
    for variant in (BASELINE, RECIPE_FAMILY):
        _family_points(ax, rows, variant, _style(variant, 0), len(settings) > 1, joined=True)
    ax.set_xlabel("inference latency (ms, batch 1)")
    ax.set_ylabel("mAP@0.5")
    ax.set_title(f"{BASELINE} vs {RECIPE_FAMILY} and the ablation variants")
    ax.grid(alpha=0.3)
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return _save(fig, path)


def _family_points(
    ax: Any,
    rows: Sequence[Row],
    variant: str,
    style: dict[str, Any],
    label_scale: bool,
    joined: bool = False,
) -> None:
    """Draws one variant's points (± seed std) on the family plot, labelled next to them."""
    members = [
        r
        for r in _sorted_members(rows, variant)
        if not (math.isnan(r.mean[LATENCY_INFERENCE]) or math.isnan(r.mean[MAP50]))
    ]
    if not members:
        return
    xs = [r.mean[LATENCY_INFERENCE] for r in members]
    ys = [r.mean[MAP50] for r in members]
    ax.errorbar(
        xs,
        ys,
        xerr=[_err(r.std[LATENCY_INFERENCE]) for r in members],
        yerr=[_err(r.std[MAP50]) for r in members],
        ls="-" if joined and len(members) > 1 else "none",
        lw=1.5,
        capsize=3,
        label=variant,
        **style,
    )
    for row, x, y in zip(members, xs, ys, strict=True):
        # A joined series is named by its legend entry; its points only need the setting.
        where = setting_label(row.setting)
        text = variant if not label_scale else where if joined else f"{variant} {where}"
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=6)


def plot_tradeoff(rows: Sequence[Row], path: Path, metric_note: str, key: str) -> Path:
    """Inference latency (x) against small-object mAP@0.5 (y), one line per variant.

    Args:
        rows: Aggregated rows.
        path: PNG file to write.
        metric_note: How the metric was computed ("class subset" or "all classes").
        key: The small-object figure to plot (``map50_small`` or ``map50_small_subset``).
    """
    fig, axes = _figure((7, 5))
    ax = axes[0, 0]
    names = _variants(rows)
    for i, variant in enumerate(names):
        members = _sorted_members(rows, variant)
        xs = [r.mean[LATENCY_INFERENCE] for r in members]
        ys = [r.mean[key] for r in members]
        ax.plot(xs, ys, marker="o", label=variant, color=_colour(i, len(names)))
        for r, x, y in zip(members, xs, ys, strict=True):
            if not (math.isnan(x) or math.isnan(y)):
                ax.annotate(
                    setting_label(r.setting), (x, y), textcoords="offset points", xytext=(4, 4)
                )
    ax.set_xlabel("inference latency (ms, batch 1)")
    ax.set_ylabel(f"small-object mAP@0.5 ({metric_note})")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return _save(fig, path)


def plot_ratios(rows: Sequence[Row], path: Path, keys: Sequence[str]) -> Path:
    """Ratio to the baseline at the same scale: one panel per figure, bars per variant.

    Args:
        rows: Aggregated rows.
        path: PNG file to write.
        keys: The mAP@0.5, small-object mAP@0.5 and latency figures, in that order.
    """
    variants = [v for v in _variants(rows) if v != BASELINE]
    settings = ordered_settings(rows)
    table = as_mapping(rows)
    base = baselines(rows)
    fig, axes = _figure((14, 4.5), 1, 3)
    width = 0.8 / max(len(variants), 1)
    titles = ("mAP@0.5", "small-object mAP@0.5", "inference latency")
    for ax, key, title in zip(axes[0], keys, titles, strict=True):

        def value(variant: str, setting: tuple[str, int], key: str = key) -> float:
            row = table.get((variant, *setting))
            return math.nan if row is None else ratio(row, base.get(setting), key)

        for i, variant in enumerate(variants):
            xs = [j + (i - (len(variants) - 1) / 2) * width for j in range(len(settings))]
            heights = [value(variant, s) - 1.0 for s in settings]
            # Bars grow from 1.0 so a ratio below the baseline points down.
            colour = _colour(i, len(variants))
            ax.bar(xs, heights, bottom=1.0, width=width, label=variant, color=colour)
        ax.axhline(1.0, color="black", lw=1)
        ax.set_xticks(range(len(settings)), [setting_label(s) for s in settings])
        ax.set_title(f"{title} / {BASELINE}")
        ax.grid(axis="y", alpha=0.3)
        finite = _finite([value(v, s) for v in variants for s in settings])
        if finite:
            spread = max(abs(f - 1.0) for f in finite)
            ax.set_ylim(1.0 - 1.3 * spread - 0.01, 1.0 + 1.3 * spread + 0.01)
    if variants:
        axes[0, 2].legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    return _save(fig, path)


def plot_curve(rows: Sequence[Row], path: Path) -> Path | None:
    """The recipe's gain over the baseline against the training image size, ± standard error.

    One panel per figure (the class-subset mAP@0.5 and small-object mAP@0.5 when the runs have
    them, else all classes), one line per scale. A size with a single run on either side has no
    standard error: its point is drawn open and without an error bar. Writes nothing and
    returns None when no scale was trained at several image sizes.
    """
    pairs = curve_rows(rows)
    if not pairs:
        return None
    keys = CURVE_KEYS[:2] if has_subset(rows) else CURVE_KEYS[2:]
    name = subset_label(rows)
    fig, axes = _figure((10, 4.2), 1, len(keys))
    scales = sorted({base.scale for base, _ in pairs}, key=lambda s: (scale_order(s), s))
    for ax, (key, label) in zip(axes[0], keys, strict=True):
        for j, scale in enumerate(scales):
            members = [(b, o) for b, o in pairs if b.scale == scale]
            colour = f"C{j % 10}"
            xs = [b.img_size for b, _ in members]
            ys = [difference(o, b, key) for b, o in members]
            errors = [standard_error(o, b, key) for b, o in members]
            seeded = [k for k, error in enumerate(errors) if not math.isnan(error)]
            single = [k for k, error in enumerate(errors) if math.isnan(error)]
            ax.plot(xs, ys, color=colour, lw=1.5)
            ax.errorbar(
                [xs[k] for k in seeded],
                [ys[k] for k in seeded],
                yerr=[errors[k] for k in seeded],
                marker="o",
                ls="none",
                capsize=4,
                color=colour,
                label=f"{scale.upper()}, this study",
            )
            if single:
                ax.plot(
                    [xs[k] for k in single],
                    [ys[k] for k in single],
                    marker="o",
                    ls="none",
                    markerfacecolor="white",
                    color=colour,
                    label=f"{scale.upper()}, one seed a side (no error bar)",
                )
        ax.axhline(0.0, color="black", lw=1)
        if key in PAPER_GAINS:
            ax.axhline(PAPER_GAINS[key], color="grey", ls="--", lw=1, label=PAPER_LABEL)
        ax.set_xlabel("training image size (px)")
        ax.set_ylabel(f"Δ {label.replace('subset', name)}")
        ax.set_title(f"{RECIPE_FAMILY} − {BASELINE}, ± standard error")
        ax.grid(alpha=0.3)
        ax.set_xticks(sorted({b.img_size for b, _ in pairs}))
    axes[0, -1].legend(fontsize=8)
    return _save(fig, path)
