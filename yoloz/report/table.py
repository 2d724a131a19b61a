"""Aggregates runs per variant and scale, and writes the report's tables and CSV files.

- ``results.csv``: one row per run (:data:`RESULTS_COLUMNS`).
- ``summary.csv``: one row per (variant, scale): ``n``, then ``<column>_mean`` and
  ``<column>_std`` of every numeric column of ``results.csv``.
- ``report.md``: per scale, each variant's mean ± std (std when n > 1), its difference to the
  baseline with the baseline's seed std, and whether that difference exceeds the noise.
- ``report.md`` opens with the headline: per scale, the baseline against the YOLO-Z recipe
  (the ``yoloz`` family's preset) on every size bin in both frames, with the difference.
- ``ablation.md`` / ``ablation.csv``: the study's table: mAP@0.5, small-object mAP@0.5 and
  inference latency per variant and scale with the ratio to the baseline at the same scale.

Every number is written with 10 significant digits, missing figures as an empty CSV cell or
``-`` in markdown; the order of rows is fixed (scale, baseline first, then by name), so the
same runs always give the same bytes.
"""

from __future__ import annotations

import csv
import io
import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from yoloz.metrics.keys import (
    INPUT_FRAME,
    MAP,
    MAP50,
    MAP50_BY_SIZE,
    MAP50_SMALL,
    MAP50_SMALL_INPUT,
    MAP50_SMALL_SUBSET,
    MAP50_SUBSET,
    SIZE_BINS,
    result_key,
    size_bins_text,
)
from yoloz.report.collect import LATENCY_INFERENCE, LATENCY_TOTAL, Run
from yoloz.report.variants import BASELINE, RECIPE_FAMILY, recipe_membership, scale_order

# The per-run CSV: figures (metrics named by `yoloz.metrics.keys`), then the extra total
# latency, then the run folder.
NUMERIC_COLUMNS = (
    "img_size",
    "epochs",
    "seed",
    MAP50,
    *MAP50_BY_SIZE,
    MAP50_SMALL_INPUT,
    MAP50_SUBSET,
    MAP,
    LATENCY_INFERENCE,
    "params",
    "gflops",
    LATENCY_TOTAL,
)
RESULTS_COLUMNS = ("variant", "scale", *NUMERIC_COLUMNS, "fingerprint", "commit", "run")
# Metrics whose difference to the baseline is judged against the baseline's seed noise.
COMPARED = (MAP50, MAP50_SMALL)
NOISE_FACTOR = 2.0
LABELS = {
    MAP50: "mAP@0.5",
    MAP50_SMALL: "small mAP@0.5",
    MAP50_SMALL_INPUT: "small mAP@0.5 (input px)",
    MAP50_SUBSET: "subset mAP@0.5",
    LATENCY_INFERENCE: "inference ms",
}
# The figures of a scale's table, after the run count: metrics, then the latency.
SCALE_TABLE_METRICS = (MAP50, MAP50_SMALL, MAP50_SMALL_INPUT, MAP50_SUBSET)


@dataclass
class Row:
    """The runs of one variant at one scale, with the mean and seed std of every figure.

    Attributes:
        variant: Variant name.
        scale: Scale letter.
        runs: The runs, ordered by seed then name.
        mean: Mean of each figure over the runs that have it (NaN when none has).
        std: Sample standard deviation over those runs (NaN with fewer than two).
    """

    variant: str
    scale: str
    runs: list[Run]
    mean: dict[str, float] = field(default_factory=dict)
    std: dict[str, float] = field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of runs."""
        return len(self.runs)

    def count(self, key: str) -> int:
        """Number of runs that have the figure ``key``."""
        return sum(not math.isnan(run.values[key]) for run in self.runs)


def _row_key(variant: str, scale: str) -> tuple[int, str, bool, str]:
    return (scale_order(scale), scale, variant != BASELINE, variant)


def sort_runs(runs: Sequence[Run]) -> list[Run]:
    """Runs in report order: scale, baseline first, variant, seed, run name."""

    def key(run: Run) -> tuple:
        seed = run.values["seed"]
        return (*_row_key(run.variant, run.scale), math.isnan(seed), seed, run.name)

    return sorted(runs, key=key)


def aggregate(runs: Sequence[Run]) -> list[Row]:
    """Groups runs per (variant, scale) and computes each figure's mean and seed std.

    Returns:
        Rows ordered by scale, the baseline first, then variants by name.
    """
    groups: dict[tuple[str, str], list[Run]] = {}
    for run in sort_runs(runs):
        groups.setdefault((run.variant, run.scale), []).append(run)
    rows = []
    for (variant, scale), members in groups.items():
        row = Row(variant=variant, scale=scale, runs=members)
        for key in members[0].values:
            values = [m.values[key] for m in members if not math.isnan(m.values[key])]
            row.mean[key] = statistics.fmean(values) if values else math.nan
            row.std[key] = statistics.stdev(values) if len(values) > 1 else math.nan
        rows.append(row)
    return sorted(rows, key=lambda r: _row_key(r.variant, r.scale))


def ordered_scales(rows: Sequence[Row]) -> list[str]:
    """The scales of ``rows``, N to X (non-standard ones after, by name)."""
    return sorted({row.scale for row in rows}, key=lambda s: (scale_order(s), s))


def baselines(rows: Sequence[Row], baseline: str = BASELINE) -> dict[str, Row]:
    """The baseline row of each scale that has one."""
    return {row.scale: row for row in rows if row.variant == baseline}


def ratio(row: Row, base: Row | None, key: str) -> float:
    """``row.mean[key] / base.mean[key]``; NaN without a baseline or a usable denominator."""
    if base is None or not base.mean[key] or math.isnan(base.mean[key]):
        return math.nan
    return row.mean[key] / base.mean[key]


def difference(row: Row, base: Row | None, key: str) -> float:
    """``row.mean[key] - base.mean[key]``; NaN without a baseline."""
    return math.nan if base is None else row.mean[key] - base.mean[key]


def verdict(diff: float, base: Row | None, key: str, factor: float = NOISE_FACTOR) -> str:
    """Whether a difference to the baseline is larger than the baseline's seed noise.

    Returns:
        ``better`` / ``worse`` when ``|diff| > factor`` × the baseline's seed std, ``within
        noise`` otherwise, ``n/a (1 seed)`` when the baseline has a single run and
        ``n/a (no baseline)`` when the scale has none.
    """
    if base is None:
        return "n/a (no baseline)"
    if math.isnan(diff):
        return "-"
    if base.count(key) < 2:
        return "n/a (1 seed)"
    if abs(diff) > factor * base.std[key]:
        return "better" if diff > 0 else "worse"
    return "within noise"


def csv_cell(value: float | int | str | None) -> str:
    """A CSV cell: text as is, numbers with 10 significant digits, missing as empty."""
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if math.isnan(value):
        return ""
    return f"{value:.10g}"


def _csv_text(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([csv_cell(cell) for cell in row])
    return buffer.getvalue()


def results_csv(runs: Sequence[Run]) -> str:
    """The per-run CSV text: :data:`RESULTS_COLUMNS`, one row per run in report order."""
    records = [
        [
            run.variant,
            run.scale,
            *(run.values[c] for c in NUMERIC_COLUMNS),
            run.fingerprint,
            run.commit,
            run.name,
        ]
        for run in sort_runs(runs)
    ]
    return _csv_text(RESULTS_COLUMNS, records)


def summary_csv(rows: Sequence[Row]) -> str:
    """The per-(variant, scale) CSV text: ``n`` and mean and std of every numeric column."""
    header = ["variant", "scale", "n"]
    for column in NUMERIC_COLUMNS:
        header += [f"{column}_mean", f"{column}_std"]
    records = []
    for row in rows:
        record: list = [row.variant, row.scale, row.n]
        for column in NUMERIC_COLUMNS:
            record += [row.mean[column], row.std[column]]
        records.append(record)
    return _csv_text(header, records)


def _fmt(value: float, digits: int) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def _fmt_mean(row: Row, key: str, digits: int) -> str:
    text = _fmt(row.mean[key], digits)
    if not math.isnan(row.std[key]):
        text += f" ± {row.std[key]:.{digits}f}"
    return text


def _fmt_params(row: Row) -> str:
    return _fmt(row.mean["params"] / 1e6, 2)


def _fmt_gflops(row: Row) -> str:
    return "-" if math.isnan(row.mean["gflops"]) else f"{row.mean['gflops']:.3g}"


def _markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


def _delta_cell(row: Row, base: Row | None, key: str) -> str:
    noise = "" if base is None or math.isnan(base.std[key]) else f" (σ {base.std[key]:.4f})"
    if row is base:
        return f"baseline{noise}"
    diff = difference(row, base, key)
    return "-" if math.isnan(diff) else f"{diff:+.4f}{noise}"


def _distinct(rows: Sequence[Row], key: str) -> str:
    values = sorted(
        {r.values[key] for row in rows for r in row.runs if not math.isnan(r.values[key])}
    )
    return ", ".join(f"{v:g}" for v in values) if values else "?"


def scale_table(rows: Sequence[Row], compared: Sequence[str] = COMPARED) -> str:
    """The report table of one scale's rows (see the module docstring)."""
    base = baselines(rows).get(rows[0].scale) if rows else None
    header = ["variant", "n"]
    header += [LABELS[k] for k in SCALE_TABLE_METRICS]
    header += [LABELS[LATENCY_INFERENCE], "params M", "GFLOPs"]
    for key in compared:
        header += [f"Δ {LABELS[key]} (base σ)", f"{LABELS[key]} vs noise"]
    body = []
    for row in rows:
        cells = [row.variant, str(row.n)]
        cells += [_fmt_mean(row, k, 4) for k in SCALE_TABLE_METRICS]
        cells += [_fmt_mean(row, LATENCY_INFERENCE, 1), _fmt_params(row), _fmt_gflops(row)]
        for key in compared:
            diff = difference(row, base, key)
            cells += [
                _delta_cell(row, base, key),
                "baseline" if row is base else verdict(diff, base, key),
            ]
        body.append(cells)
    return _markdown(header, body)


# The headline's figures: (key, label, digits), both size frames, then the cost.
HEADLINE_COLUMNS = (
    (MAP50, "mAP@0.5", 3),
    *((result_key(MAP50, size), size, 3) for size in SIZE_BINS),
    *((result_key(MAP50, size, frame=INPUT_FRAME), f"{size} (input px)", 3) for size in SIZE_BINS),
    (MAP50_SUBSET, "subset mAP@0.5", 3),
    (MAP, "mAP@.5:.95", 3),
    (LATENCY_INFERENCE, "inference ms", 2),
)


def _headline_difference(row: Row, base: Row, key: str, digits: int) -> str:
    diff = difference(row, base, key)
    if math.isnan(diff):
        return "-"
    if key == LATENCY_INFERENCE:
        return f"{diff:+.{digits}f} (× {ratio(row, base, key):.3f})"
    return f"{diff:+.{digits}f}"


def headline_markdown(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> str:
    """The headline table: per scale with both, the baseline, the recipe and their difference.

    Columns are mAP@0.5 over every size bin in original-image pixels and again in input pixels,
    the class-subset mAP@0.5, mAP@.5:.95, batch-1 inference ms, parameters and GFLOPs; cells are
    mean ± seed std. Empty text when no scale has both rows.
    """
    table = as_mapping(rows)
    scales = ordered_scales(rows)
    header = ["scale", "model", "runs", *(label for _, label, _ in HEADLINE_COLUMNS)]
    header += ["params M", "GFLOPs"]
    body = []
    for scale in scales:
        base, ours = table.get((BASELINE, scale)), table.get((recipe, scale))
        if base is None or ours is None:
            continue
        for row in (base, ours):
            cells = [scale.upper(), f"{row.variant}_{scale}", str(row.n)]
            cells += [_fmt_mean(row, key, digits) for key, _, digits in HEADLINE_COLUMNS]
            body.append([*cells, _fmt_params(row), _fmt_gflops(row)])
        cells = [scale.upper(), f"Δ {recipe} − {BASELINE}", ""]
        cells += [_headline_difference(ours, base, k, d) for k, _, d in HEADLINE_COLUMNS]
        params = ratio(ours, base, "params")
        body.append([*cells, "-" if math.isnan(params) else f"× {params:.2f}", ""])
    if not body:
        return ""
    return (
        f"## Headline: {recipe} against {BASELINE}\n\nmAP@0.5 per size bin ({size_bins_text()}) "
        "in original-image pixels, then in network-input pixels; mean ± seed std over the "
        "runs.\n\n" + _markdown(header, body)
    )


def report_markdown(rows: Sequence[Row], compared: Sequence[str] = COMPARED) -> str:
    """The report: one section and table per scale, with the rules the verdicts follow."""
    runs = sum(row.n for row in rows)
    parts = [
        f"# Study report: {runs} run{'' if runs == 1 else 's'}\n",
        "Metrics are over all classes; subset mAP@0.5 is the class subset (the study's "
        "yellow + blue average); small mAP@0.5 (input px) bins objects by their size in "
        "network-input pixels. Latency is the batch-1 median of the forward pass alone. "
        f"Values are mean ± std over seeds (std when n > 1). Δ is the difference to "
        f"{BASELINE} at the same scale, with the baseline's seed std σ; a difference is "
        f"better/worse when |Δ| > {NOISE_FACTOR:g} σ, else within noise.\n",
    ]
    headline = headline_markdown(rows)
    if headline:
        parts.append(headline)
    for scale in ordered_scales(rows):
        members = [row for row in rows if row.scale == scale]
        parts.append(
            f"## Scale {scale.upper()}\n\nimage size {_distinct(members, 'img_size')} px, "
            f"{_distinct(members, 'epochs')} epochs, seeds {_distinct(members, 'seed')}.\n\n"
            + scale_table(members, compared)
        )
    return "\n".join(parts)


def ablation_keys(use_subset: bool) -> tuple[str, str, str]:
    """The figures of the ablation table: mAP@0.5, small mAP@0.5 (subset or all), latency."""
    if use_subset:
        return (MAP50_SUBSET, MAP50_SMALL_SUBSET, LATENCY_INFERENCE)
    return (MAP50, MAP50_SMALL, LATENCY_INFERENCE)


def ablation_markdown(rows: Sequence[Row], use_subset: bool) -> str:
    """The study's table: one line per variant and scale, ratios to the baseline."""
    keys = ablation_keys(use_subset)
    base = baselines(rows)
    header = [
        "scale",
        "variant",
        "runs",
        "mAP@0.5",
        "× base",
        "small mAP@0.5",
        "× base",
        "inference ms",
        "× base",
        "params M",
        "GFLOPs",
        "in YOLO-Z's recipe",
    ]
    body = []
    for row in rows:
        ref = base.get(row.scale)
        cells = [row.scale, row.variant, str(row.n)]
        for key, digits in zip(keys, (4, 4, 1), strict=True):
            cells += [_fmt_mean(row, key, digits), _fmt(ratio(row, ref, key), 3)]
        cells += [_fmt_params(row), _fmt_gflops(row), recipe_membership(row.variant, row.scale)]
        body.append(cells)
    return _markdown(header, body)


def ablation_csv(rows: Sequence[Row], use_subset: bool) -> str:
    """The ablation CSV text: per variant and scale, each figure's mean, std and ratio.

    ``map50`` and ``map50_small`` are the class-subset figures when ``use_subset``.
    """
    keys = ablation_keys(use_subset)
    names = ablation_keys(use_subset=False)
    base = baselines(rows)
    header = ["scale", "variant", "runs"]
    for name in names:
        header += [name, f"{name}_std", f"{name}_ratio"]
    header += [LATENCY_TOTAL, f"{LATENCY_TOTAL}_std", "params", "gflops", "in_recipe"]
    header += ["folders"]
    records = []
    for row in rows:
        record: list = [row.scale, row.variant, row.n]
        for key in keys:
            record += [row.mean[key], row.std[key], ratio(row, base.get(row.scale), key)]
        record += [row.mean[LATENCY_TOTAL], row.std[LATENCY_TOTAL]]
        record += [row.mean["params"], row.mean["gflops"]]
        record += [recipe_membership(row.variant, row.scale), ";".join(r.name for r in row.runs)]
        records.append(record)
    return _csv_text(header, records)


def mixed_settings(rows: Sequence[Row]) -> list[str]:
    """Warnings for rows that average runs of different image sizes or epoch counts."""
    warnings = []
    for row in rows:
        for key in ("img_size", "epochs"):
            values = {run.values[key] for run in row.runs if not math.isnan(run.values[key])}
            if len(values) > 1:
                listed = ", ".join(f"{v:g}" for v in sorted(values))
                warnings.append(f"{row.variant} at {row.scale} averages runs with {key} {listed}")
    return warnings


def as_mapping(rows: Sequence[Row]) -> Mapping[tuple[str, str], Row]:
    """Rows keyed by ``(variant, scale)``."""
    return {(row.variant, row.scale): row for row in rows}
