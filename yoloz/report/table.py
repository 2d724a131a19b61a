"""Aggregates runs per variant and scale, and writes the report's tables and CSV files.

- ``results.csv``: one row per run (:data:`RESULTS_COLUMNS`, the keys the runs' registered
  metrics published after the numeric columns, `published_keys`).
- ``summary.csv``: one row per (variant, scale): ``n``, then ``<column>_mean`` and
  ``<column>_std`` of every numeric column of ``results.csv``.
- ``report.md``: per setting (scale and training image size), each variant's mean ± std (std
  when n > 1), its difference to the baseline at the same setting with Welch's t, and whether
  that difference exceeds the noise (|t| > 2).
- ``report.md`` opens with the headline: per setting, the baseline against the YOLO-Z recipe
  (the ``yoloz`` family's preset), the class-subset figures first (the paper's metric), then
  every size bin in both frames, with the difference; then, where a scale was trained at
  several image sizes, the recipe's gain against the image size.
- ``report.md`` then sets every layout that drops P5 (``xs_excl``, the YOLO-Z presets) against
  the same model with P5 kept (``xs_excl_keepP5``), where both were trained, with Welch's t.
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
    MetricKey,
    result_key,
    size_bins_text,
)
from yoloz.report.collect import LATENCY_INFERENCE, LATENCY_TOTAL, Run
from yoloz.report.variants import (
    BASELINE,
    LEVEL_NAMES,
    RECIPE_FAMILY,
    describe_changes,
    preset_signature,
    recipe_membership,
    scale_order,
)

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
RESULTS_COLUMNS = (
    "variant",
    "scale",
    *NUMERIC_COLUMNS,
    "latency_source",
    "fingerprint",
    "commit",
    "run",
)
# Metrics whose difference to the baseline is judged against the baseline's seed noise.
COMPARED = (MAP50, MAP50_SMALL)
NOISE_FACTOR = 2.0
LABELS = {
    MAP50: "mAP@0.5",
    MAP50_SMALL: "small mAP@0.5",
    MAP50_SMALL_INPUT: "small mAP@0.5 (input px)",
    MAP50_SUBSET: "subset mAP@0.5",
    MAP50_SMALL_SUBSET: "subset small mAP@0.5",
    LATENCY_INFERENCE: "inference ms",
}
#: Marks a latency measured in the training run's test step rather than re-timed with the rest.
IN_RUN_MARK = "†"
IN_RUN_NOTE = (
    f"{IN_RUN_MARK} latency measured in the training run's own test step (other work may have "
    "shared the cores), not re-timed with the other runs."
)
# The figures of a scale's table, after the run count: metrics, then the latency.
SCALE_TABLE_METRICS = (MAP50_SUBSET, MAP50_SMALL_SUBSET, MAP50, MAP50_SMALL, MAP50_SMALL_INPUT)


@dataclass
class Row:
    """The runs of one variant at one scale, with the mean and seed std of every figure.

    Attributes:
        variant: Variant name.
        scale: Scale letter.
        runs: The runs, ordered by seed then name.
        img_size: The training image size of the runs (0 when unknown).
        mean: Mean of each figure over the runs that have it (NaN when none has).
        std: Sample standard deviation over those runs (NaN with fewer than two).
    """

    variant: str
    scale: str
    runs: list[Run]
    img_size: int = 0
    mean: dict[str, float] = field(default_factory=dict)
    std: dict[str, float] = field(default_factory=dict)

    @property
    def setting(self) -> tuple[str, int]:
        """``(scale, img_size)``: what a variant is compared within."""
        return (self.scale, self.img_size)

    @property
    def in_run_latency(self) -> bool:
        """Whether a run's latency comes from its own test step (not re-timed)."""
        return self.latency_source == "in-run"

    @property
    def latency_source(self) -> str:
        """``in-run`` when any run's latency is, else ``retimed`` if any has one, else ""."""
        sources = {run.latency_source for run in self.runs}
        return next((kind for kind in ("in-run", "retimed") if kind in sources), "")

    @property
    def n(self) -> int:
        """Number of runs."""
        return len(self.runs)

    def count(self, key: str) -> int:
        """Number of runs that have the figure ``key``."""
        return sum(not math.isnan(run.values.get(key, math.nan)) for run in self.runs)


def published_keys(runs: Sequence[Run]) -> tuple[MetricKey, ...]:
    """The keys the runs' registered metrics published, in the order first seen (by name)."""
    found: dict[str, MetricKey] = {}
    for run in runs:
        for key in run.metric_keys:
            found.setdefault(key.name, key)
    return tuple(found.values())


def _runs_of(rows: Sequence[Row]) -> list[Run]:
    return [run for row in rows for run in row.runs]


def _row_key(variant: str, scale: str, img_size: int) -> tuple[int, str, int, bool, str]:
    return (scale_order(scale), scale, img_size, variant != BASELINE, variant)


def img_size_of(run: Run) -> int:
    """The run's training image size (0 when unknown)."""
    size = run.values["img_size"]
    return 0 if math.isnan(size) else int(size)


def sort_runs(runs: Sequence[Run]) -> list[Run]:
    """Runs in report order: scale, image size, baseline first, variant, seed, run name."""

    def key(run: Run) -> tuple:
        seed = run.values["seed"]
        row = _row_key(run.variant, run.scale, img_size_of(run))
        return (*row, math.isnan(seed), seed, run.name)

    return sorted(runs, key=key)


def aggregate(runs: Sequence[Run]) -> list[Row]:
    """Groups runs per (variant, scale, image size); computes each figure's mean and seed std.

    Returns:
        Rows ordered by scale, image size, the baseline first, then variants by name.
    """
    groups: dict[tuple[str, str, int], list[Run]] = {}
    for run in sort_runs(runs):
        groups.setdefault((run.variant, run.scale, img_size_of(run)), []).append(run)
    rows = []
    for (variant, scale, size), members in groups.items():
        row = Row(variant=variant, scale=scale, runs=members, img_size=size)
        names = dict.fromkeys(key for member in members for key in member.values)
        for key in names:
            found = (m.values.get(key, math.nan) for m in members)
            values = [value for value in found if not math.isnan(value)]
            row.mean[key] = statistics.fmean(values) if values else math.nan
            row.std[key] = statistics.stdev(values) if len(values) > 1 else math.nan
        rows.append(row)
    return sorted(rows, key=lambda r: _row_key(r.variant, r.scale, r.img_size))


def ordered_scales(rows: Sequence[Row]) -> list[str]:
    """The scales of ``rows``, N to X (non-standard ones after, by name)."""
    return sorted({row.scale for row in rows}, key=lambda s: (scale_order(s), s))


def ordered_settings(rows: Sequence[Row]) -> list[tuple[str, int]]:
    """The ``(scale, img_size)`` settings of ``rows``: scales N to X, then by image size."""
    return sorted({row.setting for row in rows}, key=lambda s: (scale_order(s[0]), s))


def setting_label(setting: tuple[str, int]) -> str:
    """``N 256`` (``N`` when the image size is unknown)."""
    scale, size = setting
    return f"{scale.upper()} {size}" if size else scale.upper()


def baselines(rows: Sequence[Row], baseline: str = BASELINE) -> dict[tuple[str, int], Row]:
    """The baseline row of each setting (scale, image size) that has one."""
    return {row.setting: row for row in rows if row.variant == baseline}


def ratio(row: Row, base: Row | None, key: str) -> float:
    """``row.mean[key] / base.mean[key]``; NaN without a baseline or a usable denominator."""
    if base is None or not base.mean[key] or math.isnan(base.mean[key]):
        return math.nan
    return row.mean[key] / base.mean[key]


def difference(row: Row, base: Row | None, key: str) -> float:
    """``row.mean[key] - base.mean[key]``; NaN without a baseline."""
    return math.nan if base is None else row.mean[key] - base.mean[key]


def standard_error(row: Row, base: Row, key: str) -> float:
    """The standard error of ``row.mean[key] - base.mean[key]`` (Welch).

    ``sqrt(s_b² / n_b + s_r² / n_r)`` with each row's seed std; a row with a single run takes
    the baseline's std as its own (the seed noise of one training of the same protocol). NaN
    when the baseline has fewer than two runs with the figure.
    """
    n_base, n_row = base.count(key), row.count(key)
    if n_base < 2 or n_row < 1:
        return math.nan
    s_base = base.std[key]
    s_row = row.std[key] if n_row > 1 else s_base
    return welch_error(s_base, n_base, s_row, n_row)


def welch_error(std_a: float, n_a: int, std_b: float, n_b: int) -> float:
    """The standard error of a difference of two means: ``sqrt(s_a² / n_a + s_b² / n_b)``.

    Args:
        std_a: sample std (n - 1) of side a.
        n_a: number of values of side a.
        std_b: sample std of side b.
        n_b: number of values of side b.
    """
    return math.sqrt(std_a**2 / n_a + std_b**2 / n_b)


def welch_t(row: Row, base: Row | None, key: str) -> float:
    """Welch's t of the difference to the baseline (NaN when it cannot be computed)."""
    if base is None or row is base:
        return math.nan
    error = standard_error(row, base, key)
    diff = difference(row, base, key)
    if math.isnan(error) or math.isnan(diff) or error == 0:
        return math.nan
    return diff / error


def verdict(row: Row, base: Row | None, key: str, factor: float = NOISE_FACTOR) -> str:
    """Whether a difference to the baseline is larger than the seed noise.

    Returns:
        ``better`` / ``worse`` when Welch's ``|t| > factor`` (`welch_t`), ``within noise``
        otherwise, ``n/a (1 seed)`` when the baseline has a single run and ``n/a (no
        baseline)`` when the setting has none.
    """
    if base is None:
        return "n/a (no baseline)"
    if math.isnan(difference(row, base, key)):
        return "-"
    if base.count(key) < 2:
        return "n/a (1 seed)"
    t = welch_t(row, base, key)
    if not math.isnan(t) and abs(t) > factor:
        return "better" if t > 0 else "worse"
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
    """The per-run CSV text: :data:`RESULTS_COLUMNS`, one row per run in report order.

    The keys of the runs' registered metrics (`published_keys`) follow the numeric columns.
    """
    numeric = (*NUMERIC_COLUMNS, *(key.name for key in published_keys(runs)))
    header = ("variant", "scale", *numeric, *RESULTS_COLUMNS[2 + len(NUMERIC_COLUMNS) :])
    records = [
        [
            run.variant,
            run.scale,
            *(run.values.get(c, math.nan) for c in numeric),
            run.latency_source,
            run.fingerprint,
            run.commit,
            run.name,
        ]
        for run in sort_runs(runs)
    ]
    return _csv_text(header, records)


def summary_csv(rows: Sequence[Row]) -> str:
    """The per-(variant, scale) CSV text: ``n`` and mean and std of every numeric column.

    ``latency_source`` ends each record: ``in-run`` latencies were timed inside each run's
    test, on a machine shared with whatever else ran; ``retimed`` ones all together. The keys
    of the runs' registered metrics (`published_keys`) follow the numeric columns.
    """
    numeric = (*NUMERIC_COLUMNS, *(key.name for key in published_keys(_runs_of(rows))))
    header = ["variant", "scale", "img_size", "n"]
    for column in numeric:
        header += [f"{column}_mean", f"{column}_std"]
    header.append("latency_source")
    records = []
    for row in rows:
        record: list = [row.variant, row.scale, row.img_size, row.n]
        for column in numeric:
            record += [row.mean.get(column, math.nan), row.std.get(column, math.nan)]
        records.append([*record, row.latency_source])
    return _csv_text(header, records)


def _fmt(value: float, digits: int) -> str:
    return "-" if math.isnan(value) else f"{value:.{digits}f}"


def _fmt_mean(row: Row, key: str, digits: int) -> str:
    mean, std = row.mean.get(key, math.nan), row.std.get(key, math.nan)
    text = _fmt(mean, digits)
    if not math.isnan(std):
        text += f" ± {std:.{digits}f}"
    return text


def _fmt_latency(row: Row, digits: int) -> str:
    text = _fmt_mean(row, LATENCY_INFERENCE, digits)
    return f"{text} {IN_RUN_MARK}" if text != "-" and row.in_run_latency else text


def _fmt_params(row: Row) -> str:
    return _fmt(row.mean["params"] / 1e6, 2)


def _fmt_gflops(row: Row) -> str:
    return "-" if math.isnan(row.mean["gflops"]) else f"{row.mean['gflops']:.3g}"


def _markdown(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in body]
    return "\n".join(lines) + "\n"


def _delta_cell(row: Row, base: Row | None, key: str) -> str:
    if row is base:
        return "baseline" if math.isnan(base.std[key]) else f"baseline (σ {base.std[key]:.4f})"
    diff = difference(row, base, key)
    if math.isnan(diff):
        return "-"
    t = welch_t(row, base, key)
    return f"{diff:+.4f}" + ("" if math.isnan(t) else f" (t {t:+.1f})")


def _distinct(rows: Sequence[Row], key: str) -> str:
    values = sorted(
        {r.values[key] for row in rows for r in row.runs if not math.isnan(r.values[key])}
    )
    return ", ".join(f"{v:g}" for v in values) if values else "?"


def scale_table(rows: Sequence[Row], compared: Sequence[str] = COMPARED) -> str:
    """The report table of one setting's rows (see the module docstring).

    The keys with a header that the runs' registered metrics published follow the built-in
    figures, printed with their digits.
    """
    base = baselines(rows).get(rows[0].setting) if rows else None
    extra = [key for key in published_keys(_runs_of(rows)) if key.header is not None]
    header = ["variant", "n"]
    header += [LABELS[k] for k in SCALE_TABLE_METRICS]
    header += [str(key.header) for key in extra]
    header += [LABELS[LATENCY_INFERENCE], "params M", "GFLOPs"]
    for key in compared:
        header += [f"Δ {LABELS[key]} (Welch t)", f"{LABELS[key]} vs noise"]
    body = []
    for row in rows:
        cells = [row.variant, str(row.n)]
        cells += [_fmt_mean(row, k, 4) for k in SCALE_TABLE_METRICS]
        cells += [_fmt_mean(row, key.name, key.digits) for key in extra]
        cells += [_fmt_latency(row, 1), _fmt_params(row), _fmt_gflops(row)]
        for key in compared:
            cells += [
                _delta_cell(row, base, key),
                "baseline" if row is base else verdict(row, base, key),
            ]
        body.append(cells)
    return _markdown(header, body)


# The headline's figures: (key, label, digits): the class subset first (the paper's Table 2
# averages yellow and blue), then all classes over both size frames, then the cost.
HEADLINE_SUBSET_COLUMNS = (
    (MAP50_SUBSET, "subset mAP@0.5", 3),
    (MAP50_SMALL_SUBSET, "subset small", 3),
)
HEADLINE_COLUMNS = (
    (MAP50, "mAP@0.5", 3),
    *((result_key(MAP50, size), size, 3) for size in SIZE_BINS),
    *((result_key(MAP50, size, frame=INPUT_FRAME), f"{size} (input px)", 3) for size in SIZE_BINS),
    (MAP, "mAP@.5:.95", 3),
    (LATENCY_INFERENCE, "inference ms", 2),
)
#: The figures the input-size curve follows: (key, label).
CURVE_KEYS = (
    (MAP50_SUBSET, "subset mAP@0.5"),
    (MAP50_SMALL_SUBSET, "subset small mAP@0.5"),
    (MAP50, "mAP@0.5"),
    (MAP50_SMALL, "small mAP@0.5"),
)

#: YOLOv5 S and YOLO-Z S in the paper's Table 2 (its dataset and protocol; yellow and blue
#: averaged): ``(YOLOv5 S, YOLO-Z S)`` for mAP@0.5 and small-object mAP@0.5.
PAPER_TABLE2 = {MAP50_SUBSET: (0.926, 0.955), MAP50_SMALL_SUBSET: (0.869, 0.925)}
#: YOLO-Z S's gain over YOLOv5 S in the paper's Table 2: .955 - .926 and .925 - .869.
PAPER_GAINS = {key: round(ours - base, 3) for key, (base, ours) in PAPER_TABLE2.items()}
PAPER_LABEL = "the paper, S (its data and protocol)"


def subset_label(rows: Sequence[Row]) -> str:
    """The class subset's names joined by ``+`` (``subset`` when no run names it)."""
    for row in rows:
        for run in row.runs:
            if run.subset_names:
                return "+".join(run.subset_names)
    return "subset"


def has_subset(rows: Sequence[Row]) -> bool:
    """Whether any row has the class-subset mAP@0.5."""
    return any(row.count(MAP50_SUBSET) for row in rows)


def headline_columns(rows: Sequence[Row]) -> tuple[tuple[str, str, int], ...]:
    """The headline's columns: the subset figures (named by the subset) when any row has them."""
    if not has_subset(rows):
        return HEADLINE_COLUMNS
    name = subset_label(rows)
    subset = tuple(
        (key, label.replace("subset", name), d) for key, label, d in HEADLINE_SUBSET_COLUMNS
    )
    return subset + HEADLINE_COLUMNS


def _headline_difference(row: Row, base: Row, key: str, digits: int) -> str:
    diff = difference(row, base, key)
    if math.isnan(diff):
        return "-"
    if key == LATENCY_INFERENCE:
        return f"{diff:+.{digits}f} (× {ratio(row, base, key):.3f})"
    t = welch_t(row, base, key)
    return f"{diff:+.{digits}f}" + ("" if math.isnan(t) else f" (t {t:+.1f})")


def headline_pairs(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> list[tuple[Row, Row]]:
    """``(baseline, recipe)`` rows of every setting that has both, in setting order."""
    table = as_mapping(rows)
    pairs = []
    for scale, size in ordered_settings(rows):
        base, ours = table.get((BASELINE, scale, size)), table.get((recipe, scale, size))
        if base is not None and ours is not None:
            pairs.append((base, ours))
    return pairs


def headline_markdown(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> str:
    """The headline table: per setting with both, the baseline, the recipe and the difference.

    Columns are the class-subset mAP@0.5 and small-object mAP@0.5 (the paper's metric) when
    the runs have them, then mAP@0.5 over every size bin in original-image pixels and again in
    input pixels, mAP@.5:.95, batch-1 inference ms, parameters and GFLOPs; cells are mean ±
    seed std, differences with Welch's t. Empty text when no setting has both rows.
    """
    columns = headline_columns(rows)
    header = ["setting", "model", "runs", *(label for _, label, _ in columns)]
    header += ["params M", "GFLOPs"]
    body = []
    for base, ours in headline_pairs(rows, recipe):
        label = setting_label(base.setting)
        for row in (base, ours):
            cells = [label, f"{row.variant}_{row.scale}", str(row.n)]
            cells += [
                _fmt_latency(row, digits)
                if key == LATENCY_INFERENCE
                else _fmt_mean(row, key, digits)
                for key, _, digits in columns
            ]
            body.append([*cells, _fmt_params(row), _fmt_gflops(row)])
        cells = [label, f"Δ {recipe} − {BASELINE}", ""]
        cells += [_headline_difference(ours, base, k, d) for k, _, d in columns]
        params = ratio(ours, base, "params")
        body.append([*cells, "-" if math.isnan(params) else f"× {params:.2f}", ""])
    if not body:
        return ""
    first = "the class subset, then " if has_subset(rows) else ""
    return (
        f"## Headline: {recipe} against {BASELINE}\n\nSettings are scale and training image "
        f"size. mAP@0.5 over {first}all classes per size bin ({size_bins_text()}) in "
        "original-image pixels, then in network-input pixels; mean ± seed std over the runs; "
        "Δ with Welch's t.\n\n" + _markdown(header, body)
    )


def _difference_cell(diff: float, error: float) -> str:
    """``Δ ± se (t)``; ``Δ`` alone without a usable error, ``-`` without a difference."""
    if math.isnan(diff):
        return "-"
    if math.isnan(error) or error == 0:
        return f"{diff:+.3f}"
    return f"{diff:+.3f} ± {error:.3f} ({diff / error:+.1f})"


def curve_rows(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> list[tuple[Row, Row]]:
    """The headline pairs of the scales trained at more than one image size."""
    pairs = headline_pairs(rows, recipe)
    sizes: dict[str, set[int]] = {}
    for base, _ in pairs:
        sizes.setdefault(base.scale, set()).add(base.img_size)
    return [(base, ours) for base, ours in pairs if len(sizes[base.scale]) > 1]


def curve_markdown(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> str:
    """The recipe's gain against the training image size (empty without two sizes)."""
    pairs = curve_rows(rows, recipe)
    if not pairs:
        return ""
    name = subset_label(rows)
    keys = [(k, label.replace("subset", name)) for k, label in CURVE_KEYS]
    share_keys = [(k, label) for k, label in keys if k in PAPER_TABLE2]
    header = ["scale", "image size", f"runs ({BASELINE} / {recipe})"]
    header += [f"Δ {label} ± se (t)" for _, label in keys]
    header += [f"{label}: miss removed" for _, label in share_keys]
    body = []
    for base, ours in pairs:
        cells = [base.scale.upper(), str(base.img_size), f"{base.n} / {ours.n}"]
        for key, _ in keys:
            cells.append(
                _difference_cell(difference(ours, base, key), standard_error(ours, base, key))
            )
        cells += [_share_cell(miss_removed(ours.mean[k], base.mean[k])) for k, _ in share_keys]
        body.append(cells)
    paper = [f"{PAPER_GAINS[key]:+.3f}" if key in PAPER_GAINS else "" for key, _ in keys]
    paper += [
        _share_cell(miss_removed(PAPER_TABLE2[k][1], PAPER_TABLE2[k][0])) for k, _ in share_keys
    ]
    body.append([PAPER_LABEL, "", "", *paper])
    return (
        f"## {recipe} − {BASELINE} against the training image size\n\nThe difference of the "
        "means with its standard error (Welch) and t; test images are letterboxed to the same "
        "input scale as training, so the objects grow in input pixels with the image size. "
        f"*Miss removed* is the share of {BASELINE}'s missing mAP that {recipe} recovers, "
        f"`Δ / (1 − {BASELINE})`: a gain can be no larger than what the baseline misses, so "
        "near the ceiling this share compares sizes (and the paper) where Δ cannot.\n\n"
        + _markdown(header, body)
    )


def miss_removed(ours: float, base: float) -> float:
    """The share of the baseline's missing score that ours recovers: ``(ours - base) / (1 - base)``.

    NaN when either is NaN or the baseline is perfect.
    """
    if math.isnan(ours) or math.isnan(base) or base >= 1.0:
        return math.nan
    return (ours - base) / (1.0 - base)


def _share_cell(share: float) -> str:
    return "-" if math.isnan(share) else f"{100 * share:.0f} %"


#: The variant parts of P2-P4 with P5 dropped (the paper's exclusive layout) and with it kept.
P5_DROPPED = LEVEL_NAMES[((2, 3, 4), "drop")]
P5_KEPT = LEVEL_NAMES[((2, 3, 4), "keep")]


def kept_counterpart(variant: str, scale: str, recipe: str = RECIPE_FAMILY) -> str | None:
    """The variant that is ``variant`` with P5 kept, or None when it does not drop P5.

    A recipe run (``yoloz``) is read as its preset's components (``densenet+fpn+xs_excl`` at
    N), so its counterpart is ``densenet+fpn+xs_excl_keepP5``.
    """
    parts = variant.split("+")
    if parts[0] == recipe:
        signature = preset_signature(recipe, scale)
        if signature is None:
            return None
        parts = describe_changes(signature) + parts[1:]
    if P5_DROPPED not in parts:
        return None
    return "+".join(P5_KEPT if part == P5_DROPPED else part for part in parts)


def pair_error(a: Row, b: Row, key: str) -> float:
    """The Welch standard error of ``a.mean[key] - b.mean[key]``, NaN with under two seeds.

    A side with a single run takes the other side's seed std as its own; NaN when neither
    side has two runs with the figure.
    """
    n_a, n_b = a.count(key), b.count(key)
    if n_a < 1 or n_b < 1 or max(n_a, n_b) < 2:
        return math.nan
    s_a = a.std[key] if n_a > 1 else b.std[key]
    s_b = b.std[key] if n_b > 1 else a.std[key]
    return welch_error(s_a, n_a, s_b, n_b)


def layout_pairs(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> list[tuple[Row, Row]]:
    """``(P5 dropped, P5 kept)`` rows of the same setting, in the report's row order."""
    table = as_mapping(rows)
    pairs = []
    for row in rows:
        kept = kept_counterpart(row.variant, row.scale, recipe)
        other = None if kept is None else table.get((kept, row.scale, row.img_size))
        if other is not None:
            pairs.append((row, other))
    return pairs


def _pair_difference(dropped: Row, kept: Row, key: str) -> str:
    return _difference_cell(dropped.mean[key] - kept.mean[key], pair_error(dropped, kept, key))


def _pair_verdict(dropped: Row, kept: Row, key: str, factor: float = NOISE_FACTOR) -> str:
    error = pair_error(dropped, kept, key)
    diff = dropped.mean[key] - kept.mean[key]
    if math.isnan(error) or math.isnan(diff) or error == 0:
        return "n/a (1 seed a side)"
    if abs(diff / error) <= factor:
        return "within noise"
    return "dropped better" if diff > 0 else "kept better"


def layout_markdown(rows: Sequence[Row], recipe: str = RECIPE_FAMILY) -> str:
    """P5 dropped against P5 kept for every model trained both ways (empty when none is)."""
    pairs = layout_pairs(rows, recipe)
    if not pairs:
        return ""
    subset = has_subset(rows)
    key, small = (MAP50_SUBSET, MAP50_SMALL_SUBSET) if subset else (MAP50, MAP50_SMALL)
    name = subset_label(rows) + " " if subset else ""
    header = ["setting", "P5 dropped", "P5 kept", "runs", f"Δ {name}mAP@0.5 ± se (t)"]
    header += [f"Δ {name}small mAP@0.5 ± se (t)", f"{name}mAP@0.5 vs noise"]
    header += ["params M", "GFLOPs"]
    body = []
    for dropped, kept in pairs:
        body.append(
            [
                setting_label(dropped.setting),
                dropped.variant,
                kept.variant,
                f"{dropped.n} / {kept.n}",
                _pair_difference(dropped, kept, key),
                _pair_difference(dropped, kept, small),
                _pair_verdict(dropped, kept, key),
                f"{_fmt_params(dropped)} / {_fmt_params(kept)}",
                f"{_fmt_gflops(dropped)} / {_fmt_gflops(kept)}",
            ]
        )
    return (
        "## The exclusive layout: P5 dropped against P5 kept\n\nThe same model on P2-P4 with "
        "P5 computed nowhere (the paper's layout, the YOLO-Z presets') and with P5 computed "
        "in the backbone and the neck's top-down path but given no head. Δ is dropped − kept, "
        "with its Welch standard error (a single-run side takes the other's seed std) and t; "
        "params and GFLOPs are dropped / kept.\n\n" + _markdown(header, body)
    )


def report_markdown(
    rows: Sequence[Row], compared: Sequence[str] = COMPARED, notes: Sequence[str] = ()
) -> str:
    """The report: the headline, the size curve, one table per setting, the P5 layouts, notes."""
    runs = sum(row.n for row in rows)
    parts = [
        f"# Study report: {runs} run{'' if runs == 1 else 's'}\n",
        "Metrics are over all classes unless named by a class subset (the study's yellow + blue "
        "average, the metric of the paper's Table 2); small mAP@0.5 (input px) bins objects by "
        "their size in network-input pixels. Latency is the batch-1 median of the forward pass "
        f"alone. Values are mean ± std over seeds (std when n > 1). Δ is the difference to "
        f"{BASELINE} at the same scale and image size, with Welch's t (a single-run variant "
        f"takes the baseline's seed std as its own); a difference is better/worse when "
        f"|t| > {NOISE_FACTOR:g}, else within noise.\n",
    ]
    for section in (headline_markdown(rows), curve_markdown(rows)):
        if section:
            parts.append(section)
    for setting in ordered_settings(rows):
        members = [row for row in rows if row.setting == setting]
        size = f", {setting[1]} px" if setting[1] else ""
        parts.append(
            f"## Scale {setting[0].upper()}{size}\n\n"
            f"{_distinct(members, 'epochs')} epochs, seeds {_distinct(members, 'seed')}.\n\n"
            + scale_table(members, compared)
        )
    layout = layout_markdown(rows)
    if layout:
        parts.append(layout)
    if any(row.in_run_latency for row in rows):
        parts.append(IN_RUN_NOTE + "\n")
    if notes:
        parts.append("## Pooled runs\n\n" + "\n".join(f"- {note}" for note in notes) + "\n")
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
        "setting",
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
        ref = base.get(row.setting)
        cells = [setting_label(row.setting), row.variant, str(row.n)]
        for key, digits in zip(keys, (4, 4, 1), strict=True):
            mean = (
                _fmt_latency(row, digits)
                if key == LATENCY_INFERENCE
                else _fmt_mean(row, key, digits)
            )
            cells += [mean, _fmt(ratio(row, ref, key), 3)]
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
    header = ["scale", "img_size", "variant", "runs"]
    for name in names:
        header += [name, f"{name}_std", f"{name}_ratio"]
    header += ["latency_source", LATENCY_TOTAL, f"{LATENCY_TOTAL}_std", "params", "gflops"]
    header += ["in_recipe"]
    header += ["folders"]
    records = []
    for row in rows:
        record: list = [row.scale, row.img_size, row.variant, row.n]
        for key in keys:
            record += [row.mean[key], row.std[key], ratio(row, base.get(row.setting), key)]
        record += [row.latency_source]
        record += [row.mean[LATENCY_TOTAL], row.std[LATENCY_TOTAL]]
        record += [row.mean["params"], row.mean["gflops"]]
        record += [recipe_membership(row.variant, row.scale), ";".join(r.name for r in row.runs)]
        records.append(record)
    return _csv_text(header, records)


def mixed_settings(rows: Sequence[Row]) -> list[str]:
    """Warnings for rows that average runs of different epoch counts."""
    warnings = []
    for row in rows:
        for key in ("epochs",):
            values = {run.values[key] for run in row.runs if not math.isnan(run.values[key])}
            if len(values) > 1:
                listed = ", ".join(f"{v:g}" for v in sorted(values))
                warnings.append(f"{row.variant} at {row.scale} averages runs with {key} {listed}")
    return warnings


def as_mapping(rows: Sequence[Row]) -> Mapping[tuple[str, str, int], Row]:
    """Rows keyed by ``(variant, scale, img_size)``."""
    return {(row.variant, row.scale, row.img_size): row for row in rows}
